"""Robot-side client for the vanp service, over HTTP or Zenoh. Small and importable without torch.

Module-level imports are the standard library and numpy only; ``httpx`` (HTTP), ``zenoh`` (Zenoh)
and ``PIL`` (encoding numpy frames as JPEG) are imported when first needed, so a robot installs
only what it uses. Both clients answer with the same :class:`Trajectory`.

HTTP::

    with HttpClient("http://planner:8000") as c:
        traj = c.predict(frames, goal=(4.0, 0.3))          # 6 JPEG bytes or (H, W, 3) uint8 arrays
        v, w = traj.first_command

Zenoh (query, pub/sub, or the live stream where the node keeps the window)::

    with ZenohClient("robot1", connect=["tcp/router:7447"]) as z:   # or tls/...: tls_root_ca=, tls_cert=, tls_key=
        traj = z.predict(frames, goal=(4.0, 0.3))          # vanp/robot1/predict
        z.send_goal(4.0, 0.3)                             # vanp/robot1/goal (latest holds)
        z.send_frame(jpeg)                                # vanp/robot1/camera, at the camera's rate
        traj = z.next_trajectory(timeout=2.0)             # vanp/robot1/trajectory
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import queue
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

Frame = bytes | np.ndarray  # JPEG/PNG bytes, or an (H, W, 3) RGB uint8 array (JPEG-encoded before sending)


class VanpError(RuntimeError):
    """The service refused a request: ``detail`` says why, ``field`` names the offending input."""

    def __init__(self, detail: str, field: str | None = None, status: int | None = None) -> None:
        super().__init__(detail if status is None else f"{status}: {detail}")
        self.detail = detail
        self.field = field
        self.status = status


@dataclass(frozen=True)
class Trajectory:
    """One answer: τF velocity commands (m/s, rad/s), dt apart, and the integrated waypoints."""

    linear: np.ndarray  # (τF,) m/s
    angular: np.ndarray  # (τF,) rad/s
    dt: float  # s between steps
    waypoints: np.ndarray  # (τF, 3) x m, y m, yaw rad in the robot frame at the newest frame
    model: dict[str, str]
    request_id: str | None = None
    timing_ms: dict[str, float] | None = None
    source: str | None = None  # observation | stream (pub/sub answers); None for query/HTTP answers
    stale: bool = False  # True: the node's watchdog fired; this is a stop command
    robot: str | None = None
    slot: int | None = None  # stream answers: the 4 Hz slot index
    stamp: float | None = None  # stream answers: the newest frame's time (header stamp or arrival)
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_answer(cls, body: dict[str, Any]) -> Trajectory:
        """The ``/predict`` answer JSON (HTTP, query reply or trajectory message) -> Trajectory."""
        return cls(
            linear=np.asarray(body["linear"], np.float64),
            angular=np.asarray(body["angular"], np.float64),
            dt=float(body["dt"]),
            waypoints=np.asarray(body["waypoints"], np.float64).reshape(-1, 3),
            model=dict(body.get("model") or {}),
            request_id=body.get("request_id"),
            timing_ms=body.get("timing_ms"),
            source=body.get("source"),
            stale=bool(body.get("stale", False)),
            robot=body.get("robot"),
            slot=body.get("slot"),
            stamp=body.get("stamp"),
            raw=body,
        )

    @property
    def first_command(self) -> tuple[float, float]:
        """(v m/s, ω rad/s) to execute now."""
        return float(self.linear[0]), float(self.angular[0])


def encode_frame(frame: Frame, quality: int = 90) -> bytes:
    """JPEG/PNG bytes pass through; an (H, W, 3) RGB uint8 array is JPEG-encoded (PIL)."""
    if isinstance(frame, bytes | bytearray):
        return bytes(frame)
    arr = np.asarray(frame)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"frames must be JPEG/PNG bytes or (H, W, 3) uint8 RGB arrays, got {arr.shape} {arr.dtype}")
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(arr, "RGB").save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def predict_body(frames: Sequence[Frame], goal: tuple[float, float], request_id: str | None = None,
                 velocity: Sequence[Sequence[float]] | None = None) -> dict[str, Any]:
    """The ``/predict`` JSON body: base64 frames (oldest first), the polar goal (distance m, bearing rad) and, for a
    model that takes it, the robot's odometry velocity (τP [v m/s, ω rad/s] pairs, oldest first)."""
    body: dict[str, Any] = {
        "frames": [base64.b64encode(encode_frame(f)).decode("ascii") for f in frames],
        "goal": {"distance": float(goal[0]), "bearing": float(goal[1])},
    }
    if request_id is not None:
        body["request_id"] = request_id
    if velocity is not None:
        body["velocity"] = _velocity_list(velocity)
    return body


def _velocity_list(velocity: Sequence[Sequence[float]]) -> list[list[float]]:
    return [[float(v), float(w)] for v, w in velocity]


def goal_body(distance: float, bearing: float, velocity: Sequence[Sequence[float]] | None = None) -> dict[str, Any]:
    """A goal message: ``{"distance", "bearing"}`` (+ ``"velocity"`` for a model that takes it)."""
    body: dict[str, Any] = {"distance": float(distance), "bearing": float(bearing)}
    if velocity is not None:
        body["velocity"] = _velocity_list(velocity)
    return body


def _error_of(payload: bytes, status: int | None = None) -> VanpError:
    try:
        body = json.loads(payload)
        detail = body.get("detail") or body.get("error") or payload.decode(errors="replace")
        return VanpError(str(detail), body.get("field"), status)
    except (json.JSONDecodeError, AttributeError):
        return VanpError(payload.decode(errors="replace"), None, status)


class HttpClient:
    """``POST /predict`` and friends over HTTP (httpx)."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", token: str | None = None, timeout: float = 10.0,
                 transport: Any = None, verify: Any = True) -> None:
        """``transport`` lets tests pass an ``httpx`` transport (e.g. a WSGI/ASGI one).

        ``verify`` (``https://`` URLs, docs/security.md): True for the system's CAs, or an ``ssl.SSLContext``
        trusting your CA, e.g. ``ssl.create_default_context(cafile="ca.pem")``, with the robot's certificate
        loaded into it (``ctx.load_cert_chain("r1.pem", "r1.key")``) when the server asks for one.
        """
        import httpx

        headers = {"Authorization": f"Bearer {token}"} if token else {}
        kwargs: dict[str, Any] = {"base_url": base_url, "headers": headers, "timeout": timeout, "verify": verify}
        if transport is not None:
            kwargs["transport"] = transport
        self._http = httpx.Client(**kwargs)

    def predict(self, frames: Sequence[Frame], goal: tuple[float, float], request_id: str | None = None,
                velocity: Sequence[Sequence[float]] | None = None) -> Trajectory:
        """Frames (oldest first) + goal [+ velocity] -> Trajectory; VanpError with the server's detail on 4xx/5xx."""
        r = self._http.post("/predict", json=predict_body(frames, goal, request_id, velocity))
        if r.status_code != 200:
            raise _error_of(r.content, r.status_code)
        return Trajectory.from_answer(r.json())

    def ready(self) -> bool:
        """True when ``/readyz`` says the model is loaded and warmed."""
        try:
            return self._http.get("/readyz").status_code == 200
        except Exception:
            return False

    def metadata(self) -> dict[str, Any]:
        """``GET /metadata``: the contract and provenance."""
        r = self._http.get("/metadata")
        if r.status_code != 200:
            raise _error_of(r.content, r.status_code)
        return dict(r.json())

    def close(self) -> None:
        """Close the connection pool."""
        self._http.close()

    def __enter__(self) -> HttpClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ZenohClient:
    """One robot's side of the vanp Zenoh keys; close it (or use ``with``) so the process can exit."""

    def __init__(
        self,
        robot: str,
        connect: Sequence[str] | None = ("tcp/127.0.0.1:7447",),
        *,
        prefix: str = "vanp",
        mode: str = "client",
        listen: Sequence[str] | None = None,
        config: str | None = None,
        multicast_scouting: bool = False,
        session: Any = None,
        tls_root_ca: str | None = None,
        tls_cert: str | None = None,
        tls_key: str | None = None,
        tls_verify_name: bool = True,
    ) -> None:
        """Open a session (or use ``session``, which the caller then closes) and subscribe to the robot's answers.

        ``tls_*`` (PEM paths) are for ``tls/HOST:PORT`` endpoints: the CA the node's certificate chains to,
        and this robot's certificate and key, whose common name the node's ACL maps to ``robot``
        (docs/security.md).
        """
        import os

        import zenoh

        from service.zenoh_security import tls_entries

        self.robot = robot
        self.prefix = prefix.strip("/")
        self._own = session is None
        if session is None:
            conf = zenoh.Config.from_file(config) if config else zenoh.Config()
            conf.insert_json5("mode", json.dumps(mode))
            conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
            if connect:
                conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
            if listen:
                conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
            ca, cert, key_file = (os.path.abspath(p) if p else None for p in (tls_root_ca, tls_cert, tls_key))
            for key, value in tls_entries(ca, cert, key_file, mtls=True, verify_name=tls_verify_name).items():
                conf.insert_json5(key, json.dumps(value))
            session = zenoh.open(conf)
        self.session = session
        self._trajectories: queue.Queue[Trajectory] = queue.Queue()
        self._errors: queue.Queue[dict[str, Any]] = queue.Queue()
        self._subs = [
            session.declare_subscriber(self.key("trajectory"), self._on_trajectory),
            session.declare_subscriber(self.key("error"), self._on_error),
        ]
        self._pubs: dict[str, Any] = {}
        self._lock = threading.Lock()

    def key(self, suffix: str) -> str:
        """``<prefix>/<robot>/<suffix>``."""
        return f"{self.prefix}/{self.robot}/{suffix}"

    def _on_trajectory(self, sample: Any) -> None:
        try:
            self._trajectories.put(Trajectory.from_answer(json.loads(sample.payload.to_bytes())))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            self._errors.put({"detail": "unreadable trajectory message", "source": "client"})

    def _on_error(self, sample: Any) -> None:
        try:
            self._errors.put(json.loads(sample.payload.to_bytes()))
        except json.JSONDecodeError:
            self._errors.put({"detail": sample.payload.to_string(), "source": "unknown"})

    def _put(self, suffix: str, payload: bytes, encoding: Any) -> None:
        with self._lock:
            pub = self._pubs.get(suffix)
            if pub is None:
                pub = self._pubs[suffix] = self.session.declare_publisher(self.key(suffix), encoding=encoding)
        pub.put(payload)

    def wait_for_node(self, timeout: float = 10.0) -> dict[str, Any]:
        """Block until a vanp node answers its health query; returns its status (TimeoutError otherwise)."""
        import time

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for r in self.session.get(f"{self.prefix}/_nodes/*/health", timeout=0.5):
                if r.ok is not None:
                    return dict(json.loads(r.ok.payload.to_bytes()))
            time.sleep(0.05)
        raise TimeoutError(f"no vanp node answered under {self.prefix!r} within {timeout:g} s")

    def predict(self, frames: Sequence[Frame], goal: tuple[float, float], request_id: str | None = None,
                timeout: float = 10.0, velocity: Sequence[Sequence[float]] | None = None) -> Trajectory:
        """Query ``<prefix>/<robot>/predict``; VanpError on an error reply, TimeoutError when nobody answers."""
        import zenoh

        payload = json.dumps(predict_body(frames, goal, request_id, velocity))
        # MONOTONIC hands over the first replica's reply at once; the default consolidation would hold
        # it until every replica behind the router had answered (tests/docker/test_scaling.py).
        for reply in self.session.get(self.key("predict"), payload=payload, encoding=zenoh.Encoding.APPLICATION_JSON,
                                      timeout=timeout, consolidation=zenoh.ConsolidationMode.MONOTONIC):
            if reply.ok is not None:
                return Trajectory.from_answer(json.loads(reply.ok.payload.to_bytes()))
            raise _error_of(reply.err.payload.to_bytes())
        raise TimeoutError(f"no vanp node answered {self.key('predict')} within {timeout:g} s")

    def publish_observation(self, frames: Sequence[Frame], goal: tuple[float, float],
                            request_id: str | None = None) -> None:
        """Publish on ``<prefix>/<robot>/observation``; the answer arrives on the trajectory key."""
        import zenoh

        self._put("observation", json.dumps(predict_body(frames, goal, request_id)).encode(),
                  zenoh.Encoding.APPLICATION_JSON)

    def send_frame(self, frame: Frame | bytes) -> None:
        """One camera frame on ``<prefix>/<robot>/camera`` (JPEG, or CDR CompressedImage bytes as they are)."""
        import zenoh

        data = encode_frame(frame)
        self._put("camera", data, zenoh.Encoding.IMAGE_JPEG)

    def send_goal(self, distance: float, bearing: float, velocity: Sequence[Sequence[float]] | None = None) -> None:
        """The local goal (m, rad; robot frame) on ``<prefix>/<robot>/goal``; it holds until the next one. A model
        that takes the robot's velocity needs it with every goal (τP [v, ω] pairs, oldest first): send one per slot."""
        import zenoh

        self._put("goal", json.dumps(goal_body(distance, bearing, velocity)).encode(), zenoh.Encoding.APPLICATION_JSON)

    def set_goal(self, distance: float, bearing: float, timeout: float = 10.0,
                 velocity: Sequence[Sequence[float]] | None = None) -> dict[str, Any]:
        """The local goal as a query on ``<prefix>/<robot>/goal``: returns once every node holds it.

        The reply is ``{"robot", "goal", "slot"}``; ``slot`` is not null when the goal answered a full
        window that waited for a goal (that slot's trajectory is on the trajectory key). VanpError for
        a refused goal, TimeoutError when no node answers.
        """
        import zenoh

        body = json.dumps(goal_body(distance, bearing, velocity))
        acks = []
        for reply in self.session.get(self.key("goal"), payload=body, encoding=zenoh.Encoding.APPLICATION_JSON,
                                      timeout=timeout, target=zenoh.QueryTarget.ALL):
            if reply.ok is None:
                raise _error_of(reply.err.payload.to_bytes())
            acks.append(json.loads(reply.ok.payload.to_bytes()))
        if not acks:
            raise TimeoutError(f"no vanp node acknowledged {self.key('goal')} within {timeout:g} s")
        return acks[0]

    def next_trajectory(self, timeout: float | None = None) -> Trajectory:
        """The next answer published on the trajectory key (queue.Empty after ``timeout``)."""
        return self._trajectories.get(timeout=timeout)

    def next_error(self, timeout: float | None = None) -> dict[str, Any]:
        """The next message on the error key (queue.Empty after ``timeout``)."""
        return self._errors.get(timeout=timeout)

    def drain(self) -> tuple[list[Trajectory], list[dict[str, Any]]]:
        """Everything received so far and not yet taken."""
        trajs, errs = [], []
        while not self._trajectories.empty():
            trajs.append(self._trajectories.get_nowait())
        while not self._errors.empty():
            errs.append(self._errors.get_nowait())
        return trajs, errs

    def close(self) -> None:
        """Undeclare and close the session (if this client opened it)."""
        if self._own:
            self.session.close()
        else:
            for ent in [*self._subs, *self._pubs.values()]:
                with contextlib.suppress(Exception):  # already undeclared / session closed
                    ent.undeclare()

    def __enter__(self) -> ZenohClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
