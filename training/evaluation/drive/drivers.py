"""What decides in a closed-loop run: the driver interface, goal-only pure pursuit, an in-process checkpoint,
the privileged MLP.

A driver sees what a robot's local policy sees — camera frames and the planner's local goal — never the
world's state. The one exception is the privileged-MLP baseline (:class:`PrivilegedDriver`), handed at each
slot what perfect perception would report (:class:`PrivilegedView`): it measures how far the learning recipe
gets when seeing is not the problem.

Every camera frame is offered (:meth:`Driver.frame`); a frame that opens a new 4 Hz slot also carries the slot
index and the local goal at that instant, and the driver answers it with a :class:`Plan` (τF commands ``dt``
apart, the ``/predict`` answer) or ``None`` (no answer: the window is not full yet, or the answer did not come).
The served-artifact drivers live in :mod:`.transports`.
"""

from __future__ import annotations

import io
import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from export.contract import (
    crop_resize,
    denormalize_actions,
    integrate_unicycle,
    normalize_actions,
    window_velocity,
)
from training.world.robot import RobotLimits


@dataclass(frozen=True)
class Plan:
    """One answer: commands from the slot's frame time on (m/s, rad/s), ``dt`` apart."""

    linear: np.ndarray  # (τF,)
    angular: np.ndarray  # (τF,)
    dt: float
    waypoints: np.ndarray  # (τF, 3) robot frame at the slot's frame
    stale: bool = False  # the node's watchdog stop

    def command_at(self, elapsed: float) -> tuple[float, float]:
        """The command for ``elapsed`` s after the slot's frame; a stop once the plan has run out."""
        i = int(math.floor(elapsed / self.dt + 1e-9))
        if i < 0 or i >= len(self.linear):
            return 0.0, 0.0
        return float(self.linear[i]), float(self.angular[i])

    @classmethod
    def from_answer(cls, body: dict) -> Plan:
        """The ``/predict`` answer JSON -> Plan."""
        return cls(np.asarray(body["linear"], np.float64), np.asarray(body["angular"], np.float64), float(body["dt"]),
                   np.asarray(body["waypoints"], np.float64).reshape(-1, 3), bool(body.get("stale", False)))


@dataclass
class Frame:
    """One camera frame as the driver gets it."""

    t: float  # simulation time, s since reset
    jpeg: bytes | None  # JPEG (q90) of the native camera frame; None for drivers without vision
    slot: int | None = None  # the 4 Hz slot this frame opens (None: a frame within an already open slot)
    goal: np.ndarray | None = None  # (2,) local goal (distance m, bearing rad) at t, for slot frames
    view: PrivilegedView | None = None  # the world's state at t, for slot frames of privileged drivers only
    odom: np.ndarray | None = None  # (3,) the robot's odometry pose (x, y, yaw) at t, for slot frames


@dataclass(frozen=True)
class PrivilegedView:
    """What perfect perception reports at one instant (:func:`training.evaluation.privileged.tick_features`)."""

    vel: np.ndarray  # (2,) the robot's true (v, ω)
    rays: np.ndarray  # (N_RAYS,) m, depth on the static map across the camera's field of view
    peds: np.ndarray  # (N_PEDS * PED_FIELDS,) nearest pedestrians, robot frame


@dataclass
class DriverStats:
    """Transport bookkeeping of one run."""

    slots: int = 0  # slots that should have been answered (window full)
    missed: int = 0  # ... and got no answer within the timeout
    stale: int = 0  # watchdog stops received
    held: int = 0  # slots the node filled by holding the previous frame
    wall_s: list[float] = field(default_factory=list)  # wall time per answered slot


class Driver(Protocol):
    """A local policy under test."""

    name: str
    vision: bool  # needs camera frames (False: no rendering at all)
    all_frames: bool  # wants every camera frame, not only those that open a slot (a live stream)
    stats: DriverStats

    def start(self, run_id: str) -> None:
        """A new run (world) begins; state from the previous one is dropped."""

    def frame(self, frame: Frame) -> Plan | None:
        """Offer one camera frame; a slot frame is answered (or None)."""

    def close(self) -> None:
        """Release processes and sessions."""


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    """(H, W, 3) uint8 -> JPEG bytes (PIL, what the robot-side client does)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb, "RGB").save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def pursuit_command(goal: np.ndarray, limits: RobotLimits) -> tuple[float, float]:
    """Pure pursuit on a polar local goal: the arc through it, at the speed the turn-rate limit allows.

    Goals more than 90° off the heading are turned to on the spot (the robot does not reverse).
    """
    d, bearing = float(goal[0]), float(goal[1])
    if abs(bearing) > math.pi / 2:
        return 0.0, math.copysign(limits.w_max, bearing)
    curvature = 2.0 * math.sin(bearing) / max(d, 1e-3)  # the circle through the robot and the goal
    v = limits.v_max
    if abs(curvature) * v > limits.w_max:
        v = limits.w_max / abs(curvature)
    return v, curvature * v


class PursuitDriver:
    """Goal-only pure pursuit: no camera, constant-curvature arcs to the local goal (the no-vision baseline)."""

    vision = False
    all_frames = False

    def __init__(self, limits: RobotLimits | None = None, horizon: int = 20, dt: float = 0.25,
                 name: str = "pursuit") -> None:
        self.limits = limits or RobotLimits()
        self.horizon, self.dt, self.name = horizon, dt, name
        self.stats = DriverStats()

    def start(self, run_id: str) -> None:  # noqa: D102 - see Driver
        self.stats = DriverStats()

    def frame(self, frame: Frame) -> Plan | None:  # noqa: D102 - see Driver
        if frame.slot is None:
            return None
        assert frame.goal is not None
        self.stats.slots += 1
        v, w = pursuit_command(frame.goal, self.limits)
        vel = np.tile([v, w], (self.horizon, 1))  # (τF, 2)
        return Plan(vel[:, 0], vel[:, 1], self.dt, integrate_unicycle(vel, self.dt))

    def close(self) -> None:  # noqa: D102 - see Driver
        pass


def decode_jpeg(data: bytes, height: int, width: int) -> np.ndarray:
    """JPEG -> (height, width, 3) uint8 with the contract's crop/resize (the service's geometry)."""
    from PIL import Image

    rgb = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
    return crop_resize(rgb, height, width)


class OdometryWindow:
    """The robot's odometry velocity over its last τP slots (:func:`~export.contract.window_velocity` of the slot
    poses), as training computes it (``WindowIndex.attach_velocity``). What a robot sends a model whose contract
    names ``io.velocity_name``."""

    def __init__(self, n_frames: int, dt: float) -> None:
        self.n, self.dt = n_frames, dt
        self._poses: deque[np.ndarray] = deque(maxlen=n_frames + 1)

    def clear(self) -> None:
        """A new run."""
        self._poses.clear()

    def push(self, odom: np.ndarray | None) -> np.ndarray:
        """The slot's odometry pose (x, y, yaw) -> (τP, 2) physical (v m/s, ω rad/s), oldest first."""
        if odom is None:
            raise ValueError("this policy takes the robot's velocity: the harness must give each slot frame its odometry")
        self._poses.append(np.asarray(odom, np.float64))
        return window_velocity(np.stack(self._poses), self.n, self.dt)


class CheckpointDriver:
    """A policy checkpoint (``.safetensors``) run in this process with torch: for models that are not exported,
    such as the learned goal-only policy (its ONNX export is refused: it has no image path)."""

    all_frames = False

    def __init__(self, checkpoint: Path | str, name: str | None = None, threads: int = 1) -> None:
        import torch

        from training.policy_checkpoint import load_policy

        self._torch = torch
        # Answers are computed with this many torch threads whatever the process is set to: another count changes
        # the float bits, which a closed loop amplifies into another path, so a DAgger round run after a training
        # stage in one process (the downstream config sets 1 thread) would drive other worlds than the same round
        # run alone from cached stages.
        self.threads = threads
        self.model, self.contract, _ = load_policy(checkpoint)
        self.vision = bool(self.model.use_images)
        self.tau_p = self.contract.input.n_frames if self.vision else 1
        self.name = name or Path(checkpoint).stem
        self.stats = DriverStats()
        self._window: deque[np.ndarray] = deque(maxlen=self.tau_p)
        self.velocity_input = bool(self.model.cfg.velocity_input)
        self._odom = OdometryWindow(self.contract.input.n_frames, self.contract.dt)

    def start(self, run_id: str) -> None:  # noqa: D102 - see Driver
        self.stats = DriverStats()
        self._window.clear()
        self._odom.clear()

    def _velocity(self, frame: Frame) -> Any:
        """(1, τP, 2) normalized, as the model was trained on it."""
        vel = normalize_actions(self._odom.push(frame.odom), self.contract.actions)
        return self._torch.from_numpy(vel.astype(np.float32)[None])

    def frame(self, frame: Frame) -> Plan | None:  # noqa: D102 - see Driver
        if frame.slot is None:
            return None
        assert frame.goal is not None
        spec = self.contract.input
        velocity = self._velocity(frame) if self.velocity_input else None
        if self.vision:
            assert frame.jpeg is not None
            self._window.append(decode_jpeg(frame.jpeg, spec.height, spec.width))
            if len(self._window) < self.tau_p:
                return None
            frames = np.stack(self._window)[None]  # (1, τP, H, W, 3)
        else:
            frames = np.zeros((1, spec.n_frames, spec.height, spec.width, 3), np.uint8)
        self.stats.slots += 1
        torch = self._torch
        prev = torch.get_num_threads()
        if prev != self.threads:
            torch.set_num_threads(self.threads)
        try:
            with torch.no_grad():
                out = self.model(torch.from_numpy(frames), torch.from_numpy(np.asarray(frame.goal, np.float32)[None]),
                                 velocity)
        finally:
            if prev != self.threads:
                torch.set_num_threads(prev)
        vel = denormalize_actions(out[0].numpy(), self.contract.actions).astype(np.float64)  # (τF, 2)
        dt = self.contract.dt
        return Plan(vel[:, 0], vel[:, 1], dt, integrate_unicycle(vel, dt))

    def close(self) -> None:  # noqa: D102 - see Driver
        pass


class PrivilegedDriver:
    """The privileged MLP of ``vanp-eval privileged`` (``privileged-mlp.safetensors``), driven in this process.

    It gets no camera; at each slot the harness hands it :class:`PrivilegedView` (``privileged = True``), and
    it keeps the last τP true velocities itself, so its inputs are laid out exactly as in training
    (:func:`training.evaluation.privileged.slot_inputs`).
    """

    vision = False
    all_frames = False
    privileged = True

    def __init__(self, checkpoint: Path | str, name: str | None = None, threads: int = 1) -> None:
        import torch

        from training.evaluation.privileged import load_privileged

        self._torch = torch
        self.threads = threads  # as CheckpointDriver: answers with a fixed thread count
        self.model, self.contract, self.tau_p = load_privileged(checkpoint)
        self.name = name or "privileged-mlp"
        self.stats = DriverStats()
        self._vel: deque[np.ndarray] = deque(maxlen=self.tau_p)

    def start(self, run_id: str) -> None:  # noqa: D102 - see Driver
        self.stats = DriverStats()
        self._vel.clear()

    def frame(self, frame: Frame) -> Plan | None:  # noqa: D102 - see Driver
        from training.evaluation.privileged import slot_inputs

        if frame.slot is None:
            return None
        if frame.view is None or frame.goal is None:
            raise ValueError("PrivilegedDriver needs the harness's privileged view at every slot frame")
        self._vel.append(np.asarray(frame.view.vel, np.float64))
        if len(self._vel) < self.tau_p:
            return None
        self.stats.slots += 1
        x = slot_inputs(frame.goal, np.stack(self._vel), frame.view.rays, frame.view.peds)  # (1, F)
        torch = self._torch
        prev = torch.get_num_threads()
        if prev != self.threads:
            torch.set_num_threads(self.threads)
        try:
            with torch.no_grad():
                out = self.model(torch.from_numpy(x))  # (1, τF, 2) normalized
        finally:
            if prev != self.threads:
                torch.set_num_threads(prev)
        vel = denormalize_actions(out[0].numpy(), self.contract.actions).astype(np.float64)  # (τF, 2)
        dt = self.contract.dt
        return Plan(vel[:, 0], vel[:, 1], dt, integrate_unicycle(vel, dt))

    def close(self) -> None:  # noqa: D102 - see Driver
        pass
