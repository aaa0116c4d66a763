"""A served artifact as a driver: over Zenoh (the live camera stream), over HTTP, or the service engine in-process.

- **zenoh**: the simulated robot publishes every camera frame on ``<prefix>/<robot>/camera`` as a CDR
  ``sensor_msgs/msg/CompressedImage`` whose header stamp is the *simulation* time, and its local goal on
  ``<prefix>/<robot>/goal``; the node samples the stream into 4 Hz slots by those stamps, keeps the
  window itself and publishes one trajectory per slot. Lockstep: after a slot's frame the run waits
  (up to ``timeout_s``) for *that slot's* trajectory; a slot without one is missed. Goal and camera
  are different keys whose messages the node may take in either order, so each goal is acknowledged
  before the frame goes out (a refused goal sent right after it comes back as an error once the node
  has taken the real one: same key, same queue, in order).
- **http**: ``POST /predict`` with the τP slot frames (the same JPEG bytes) and the goal.
- **inproc**: ``service.engine.Engine`` on the decoded window (no transport; the service's numbers).

:func:`start_zenoh_node` / :func:`start_http_server` run ``vanp-zenoh`` / ``vanp-serve`` as child
processes on 127.0.0.1 (multicast scouting off) when no running one is named.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import shutil
import socket
import subprocess
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from export.contract import Contract, denormalize_actions, integrate_unicycle
from training.errors import UserError
from training.evaluation.drive.drivers import DriverStats, Frame, OdometryWindow, Plan

#: Sim time 0 must not be stamp 0 (the node reads a zero stamp as "no stamp" and falls back to arrival time).
STAMP_EPOCH = 1000.0


def read_contract(artifact: Path | str) -> Contract:
    """The contract in an artifact's ``policy.onnx`` metadata (no inference session)."""
    import onnx

    path = Path(artifact)
    policy = path / "policy.onnx" if path.is_dir() else path
    if not policy.is_file():
        raise UserError(f"--model {artifact}: no policy.onnx there (an artifact directory or its policy.onnx)")
    model = onnx.load(str(policy), load_external_data=False)
    return Contract.from_metadata({p.key: p.value for p in model.metadata_props})


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_STREAM)) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _console(name: str) -> list[str]:
    """A console script of this install (next to the running interpreter), else ``python -m`` its module."""
    exe = Path(sys.executable).parent / name
    if exe.exists():
        return [str(exe)]
    found = shutil.which(name)
    if found:
        return [found]
    return [sys.executable, "-m", {"vanp-zenoh": "service.zenoh_cli", "vanp-serve": "service.cli"}[name]]


@dataclass
class ChildService:
    """A ``vanp-zenoh`` or ``vanp-serve`` child process."""

    proc: subprocess.Popen[bytes]
    address: str  # zenoh endpoint or http base URL
    log_path: Path

    def log(self) -> str:
        """What it wrote so far."""
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def stop(self, timeout: float = 15.0) -> int:
        """SIGTERM, wait, SIGKILL as a last resort."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=timeout)
        return int(self.proc.returncode)


def _service_env(threads: int) -> dict[str, str]:
    # One ORT thread by default: the simulation shares the cores, and lockstep makes answers serial anyway.
    # No load shedding: the drive is lockstep (the simulation waits for each answer), so a frame that waited
    # in the node's queue on a busy machine is still the one to answer; shedding it would make results
    # depend on machine speed.
    return {**os.environ, "VANP_INTRA_OP_THREADS": str(threads), "OMP_NUM_THREADS": str(threads),
            "VANP_ZENOH_STREAM_MAX_AGE_S": "60",
            "VANP_LOG_LEVEL": os.environ.get("VANP_LOG_LEVEL", "warning")}


def start_zenoh_node(artifact: Path | str, log_path: Path, *, threads: int = 1, watchdog_s: float = 1.0,
                     timeout: float = 90.0) -> ChildService:
    """``vanp-zenoh`` listening on a free loopback port, multicast scouting off; returns once it answers health."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    argv = [*_console("vanp-zenoh"), "--model", str(artifact), "--mode", "peer", "--listen", endpoint,
            "--no-multicast-scouting", "--watchdog", str(watchdog_s)]
    log_file = open(log_path, "wb")  # noqa: SIM115 - kept open for the child's lifetime
    proc = subprocess.Popen(argv, stdout=log_file, stderr=subprocess.STDOUT, env=_service_env(threads))
    child = ChildService(proc, endpoint, log_path)
    from service.client import ZenohClient

    deadline = time.monotonic() + timeout
    last = "not started"
    while time.monotonic() < deadline and proc.poll() is None:
        try:  # a client session cannot open before the node listens: retry until it does
            with ZenohClient("drive-probe", connect=[endpoint], mode="client") as probe:
                if probe.wait_for_node(timeout=2.0).get("ready"):
                    return child
        except Exception as exc:  # zenoh raises its own ZError while the port is closed
            last = f"{type(exc).__name__}: {exc}"
        time.sleep(0.2)
    child.stop()
    raise RuntimeError(f"vanp-zenoh at {endpoint} did not become ready ({last}); its log:\n{child.log()[-3000:]}")


def start_http_server(artifact: Path | str, log_path: Path, *, threads: int = 1, timeout: float = 90.0) -> ChildService:
    """``vanp-serve`` on a free 127.0.0.1 port; returns once ``/readyz`` is 200."""
    import httpx

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    argv = [*_console("vanp-serve"), "--model", str(artifact), "--host", "127.0.0.1", "--port", str(port)]
    log_file = open(log_path, "wb")  # noqa: SIM115 - kept open for the child's lifetime
    proc = subprocess.Popen(argv, stdout=log_file, stderr=subprocess.STDOUT, env=_service_env(threads))
    child = ChildService(proc, url, log_path)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            break
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(url + "/readyz", timeout=2.0).status_code == 200:
                return child
        time.sleep(0.1)
    child.stop()
    raise RuntimeError(f"vanp-serve did not become ready; its log:\n{child.log()[-3000:]}")


def compressed_image_cdr(jpeg: bytes, stamp: float, frame_id: str = "camera") -> bytes:
    """JPEG -> CDR ``sensor_msgs/msg/CompressedImage`` with ``stamp`` (s) in its header (rosbags' typestore)."""
    from rosbags.typesys import Stores, get_typestore

    ts = _typestore(get_typestore, Stores)
    types = ts.types
    sec = int(np.floor(stamp))
    nsec = int(round((stamp - sec) * 1e9))
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    header = types["std_msgs/msg/Header"](stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                          frame_id=frame_id)
    msg = types["sensor_msgs/msg/CompressedImage"](header=header, format="jpeg", data=np.frombuffer(jpeg, np.uint8))
    return bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/CompressedImage"))


_TS: list[Any] = []


def _typestore(get_typestore: Any, stores: Any) -> Any:
    if not _TS:
        _TS.append(get_typestore(stores.ROS2_HUMBLE))
    return _TS[0]


class ZenohDriver:
    """A served artifact over the live Zenoh stream (camera + goal in, trajectory per slot out), in lockstep."""

    vision = True
    all_frames = True

    def __init__(self, endpoint: str, contract: Contract, *, name: str = "model", prefix: str = "vanp",
                 timeout_s: float = 10.0) -> None:
        import zenoh

        self._zenoh = zenoh
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.contract, self.name, self.prefix, self.timeout_s = contract, name, prefix, timeout_s
        self.stats = DriverStats()
        self.client: Any = None
        self._runs = 0
        # A velocity model: the robot's odometry velocity goes with every goal (one goal per slot, as a robot would).
        self._odom = OdometryWindow(contract.input.n_frames, contract.dt) if contract.takes_velocity else None

    def start(self, run_id: str) -> None:  # noqa: D102 - see drivers.Driver
        from service.client import ZenohClient

        if self.client is not None:
            self.client.close()
        self._runs += 1
        # A fresh robot id per run: a fresh window on the node, and nothing left over from the last world.
        robot = f"drive-{os.getpid()}-{self._runs}-{run_id}".replace("_", "-")
        self.client = ZenohClient(robot, prefix=self.prefix, session=self.session)
        self.stats = DriverStats()
        self._first_slot: int | None = None
        if self._odom is not None:
            self._odom.clear()

    def _put(self, suffix: str, payload: bytes, encoding: Any) -> None:
        # BLOCK: a lockstep run never wants Zenoh's transmission queue to drop one of its messages.
        self.session.put(self.client.key(suffix), payload, encoding=encoding,
                         congestion_control=self._zenoh.CongestionControl.BLOCK)

    def _send_goal(self, goal: np.ndarray, velocity: np.ndarray | None = None) -> None:
        from service.client import goal_body

        z = self._zenoh
        self._put("goal", json.dumps(goal_body(float(goal[0]), float(goal[1]), velocity)).encode(),
                  z.Encoding.APPLICATION_JSON)
        self._put("goal", b"{}", z.Encoding.APPLICATION_JSON)  # refused: its error acknowledges the goal before it
        deadline = time.monotonic() + self.timeout_s
        while True:
            try:
                err = self.client.next_error(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise TimeoutError(f"the node did not acknowledge goal {goal} within {self.timeout_s} s") from None
            if err.get("source") == "goal" and err.get("field") == "goal":
                return

    def frame(self, frame: Frame) -> Plan | None:  # noqa: D102 - see drivers.Driver
        assert frame.jpeg is not None
        if frame.slot is not None:
            assert frame.goal is not None
            self._send_goal(frame.goal, None if self._odom is None else self._odom.push(frame.odom))
            if self._first_slot is None:
                self._first_slot = frame.slot
        self._put("camera", compressed_image_cdr(frame.jpeg, STAMP_EPOCH + frame.t),
                  self._zenoh.Encoding.APPLICATION_CDR)
        if frame.slot is None or frame.slot - (self._first_slot or 0) < self.contract.input.n_frames - 1:
            return None  # a frame inside an open slot, or the window is not full yet: no answer comes
        self.stats.slots += 1
        t0 = time.perf_counter()
        deadline = time.monotonic() + self.timeout_s
        while True:
            try:
                traj = self.client.next_trajectory(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                self.stats.missed += 1
                return None
            if traj.stale:
                self.stats.stale += 1
                continue
            if traj.slot is None or traj.slot < frame.slot:
                continue  # a late answer to an earlier slot
            if traj.slot > frame.slot:
                self.stats.missed += 1
                return None
            self.stats.held += int(traj.raw.get("held", 0) or 0)
            self.stats.wall_s.append(time.perf_counter() - t0)
            return Plan.from_answer(traj.raw)

    def close(self) -> None:  # noqa: D102 - see drivers.Driver
        if self.client is not None:
            self.client.close()
            self.client = None
        self.session.close()


class _WindowDriver:
    """Keeps the last τP slot frames (JPEG bytes); subclasses answer a full window."""

    vision = True
    all_frames = False

    def __init__(self, contract: Contract, name: str) -> None:
        self.contract, self.name = contract, name
        self.stats = DriverStats()
        self._window: deque[bytes] = deque(maxlen=contract.input.n_frames)
        self._odom = OdometryWindow(contract.input.n_frames, contract.dt) if contract.takes_velocity else None

    def start(self, run_id: str) -> None:  # noqa: D102 - see drivers.Driver
        self.stats = DriverStats()
        self._window.clear()
        if self._odom is not None:
            self._odom.clear()

    def frame(self, frame: Frame) -> Plan | None:  # noqa: D102 - see drivers.Driver
        if frame.slot is None:
            return None
        assert frame.jpeg is not None and frame.goal is not None
        self._window.append(frame.jpeg)
        velocity = None if self._odom is None else self._odom.push(frame.odom)  # (τP, 2) m/s, rad/s
        if len(self._window) < self.contract.input.n_frames:
            return None
        self.stats.slots += 1
        t0 = time.perf_counter()
        try:
            plan = self._answer(list(self._window), frame.goal, velocity)
        except Exception:  # a refused or failed request is a missed slot, as on a robot
            self.stats.missed += 1
            return None
        self.stats.wall_s.append(time.perf_counter() - t0)
        return plan

    def _answer(self, jpegs: list[bytes], goal: np.ndarray, velocity: np.ndarray | None) -> Plan:
        raise NotImplementedError

    def close(self) -> None:  # noqa: D102 - see drivers.Driver
        pass


class HttpDriver(_WindowDriver):
    """``POST /predict`` per slot."""

    def __init__(self, url: str, contract: Contract, *, name: str = "model", token: str | None = None,
                 timeout_s: float = 10.0) -> None:
        from service.client import HttpClient

        super().__init__(contract, name)
        self.client = HttpClient(url, token=token, timeout=timeout_s)

    def _answer(self, jpegs: list[bytes], goal: np.ndarray, velocity: np.ndarray | None) -> Plan:
        traj = self.client.predict(jpegs, (float(goal[0]), float(goal[1])), velocity=velocity)
        return Plan.from_answer(traj.raw)

    def close(self) -> None:  # noqa: D102 - see drivers.Driver
        self.client.close()


class InprocDriver(_WindowDriver):
    """``service.engine.Engine`` in this process: the service's decode + onnxruntime, no transport."""

    def __init__(self, artifact: Path | str, *, name: str = "model", threads: int = 1) -> None:
        from service.engine import Engine
        from service.settings import Settings

        self.engine = Engine.load(artifact, Settings(intra_op_threads=threads))
        super().__init__(self.engine.contract, name)

    def _answer(self, jpegs: list[bytes], goal: np.ndarray, velocity: np.ndarray | None) -> Plan:
        decode_image = _service_decoder()
        spec = self.contract.input
        frames = np.stack([decode_image(j, spec.height, spec.width, field=f"frames[{i}]")
                           for i, j in enumerate(jpegs)])[None]  # (1, τP, H, W, 3)
        vel_in = None if velocity is None else np.asarray(velocity, np.float32)[None]  # (1, τP, 2)
        actions = self.engine.predict(frames, np.asarray(goal, np.float32)[None], vel_in)  # (1, τF, 2) normalized
        # The /predict answer's arithmetic, from the contract (docs/api.md): denormalize, integrate.
        vel = denormalize_actions(actions[0], self.contract.actions).astype(np.float64)  # (τF, 2) m/s, rad/s
        dt = self.contract.dt
        return Plan(vel[:, 0], vel[:, 1], dt, integrate_unicycle(vel, dt))


def _service_decoder() -> Any:
    """The service's JPEG decode + crop/resize (``service.decode`` since the service split, ``service.images`` before)."""
    try:
        from service.decode import decode_image
    except ImportError:
        from service.images import decode_image  # type: ignore[no-redef]
    return decode_image
