"""The robot: a unicycle with first-order actuator lag, velocity/acceleration limits, and drifting odometry.

Commands arrive at 4 Hz (the logging rate); the body is integrated at 20 Hz. Each 20 Hz substep
moves the actual (v, ω) towards the command with time constant ``lag_s``, clipped by the
acceleration limits, then follows the exact constant-curvature arc. Odometry integrates the
*actual* velocities multiplied by (1 + per-run bias + per-step noise), so its pose drifts away
from the ground truth like wheel odometry does; it starts at (0, 0, 0) in its own frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

PHYSICS_HZ = 20.0
LOG_HZ = 4.0
SUBSTEPS = int(round(PHYSICS_HZ / LOG_HZ))  # 5 physics steps per logged tick


@dataclass(frozen=True)
class RobotLimits:
    """Jackal-like limits; ``v_min``..``w_max`` are the action limits written into the dataset manifest."""

    v_min: float = 0.0  # m/s (the expert never reverses)
    v_max: float = 1.2  # m/s
    w_max: float = 0.9  # rad/s, symmetric
    a_v: float = 2.0  # m/s^2, linear acceleration limit
    a_w: float = 4.0  # rad/s^2, angular acceleration limit
    lag_s: float = 0.15  # s, first-order actuator time constant
    radius: float = 0.3  # m, collision disc

    @property
    def action_min(self) -> tuple[float, float]:
        """(v, ω) lower limits."""
        return (self.v_min, -self.w_max)

    @property
    def action_max(self) -> tuple[float, float]:
        """(v, ω) upper limits."""
        return (self.v_max, self.w_max)

    def clip(self, v: float, w: float) -> tuple[float, float]:
        """A command clipped to the limits."""
        return (min(max(float(v), self.v_min), self.v_max), min(max(float(w), -self.w_max), self.w_max))


def arc_step(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, v: np.ndarray, w: np.ndarray, dt: float):
    """Exact unicycle step for constant (v, ω) over ``dt``; vectorized over any matching shapes."""
    dth = w * dt
    small = np.abs(dth) < 1e-9
    safe_w = np.where(small, 1.0, w)
    yaw1 = yaw + dth
    dx = np.where(small, v * dt * np.cos(yaw), v / safe_w * (np.sin(yaw1) - np.sin(yaw)))
    dy = np.where(small, v * dt * np.sin(yaw), -v / safe_w * (np.cos(yaw1) - np.cos(yaw)))
    return x + dx, y + dy, yaw1


def lag_step(current: np.ndarray, command: np.ndarray, lag_s: float, accel: float, dt: float) -> np.ndarray:
    """First-order lag towards ``command`` with an acceleration limit (vectorized)."""
    rate = np.minimum(np.maximum((command - current) / lag_s, -accel), accel)
    step = rate * dt
    # Never overshoot the command (the lag alone cannot, a coarse dt could).
    return np.where(np.abs(step) > np.abs(command - current), command, current + step)


def _lag_scalar(current: float, command: float, lag_s: float, accel: float, dt: float) -> float:
    """:func:`lag_step` for plain floats (the 20 Hz body loop; numpy scalars are slower)."""
    step = min(max((command - current) / lag_s, -accel), accel) * dt
    return command if abs(step) > abs(command - current) else current + step


def _arc_scalar(x: float, y: float, yaw: float, v: float, w: float, dt: float) -> tuple[float, float, float]:
    """:func:`arc_step` for plain floats."""
    dth = w * dt
    yaw1 = yaw + dth
    if abs(dth) < 1e-9:
        return x + v * dt * math.cos(yaw), y + v * dt * math.sin(yaw), yaw1
    return x + v / w * (math.sin(yaw1) - math.sin(yaw)), y - v / w * (math.cos(yaw1) - math.cos(yaw)), yaw1


class Robot:
    """Ground-truth body state plus the drifting odometry estimate."""

    def __init__(self, limits: RobotLimits, start: np.ndarray, odom_rng: np.random.Generator,
                 noise: float = 0.01, bias: float = 0.01) -> None:
        self.limits = limits
        self.pose = np.asarray(start, np.float64).copy()  # ground truth (x, y, yaw), world frame, yaw unwrapped
        self.vel = np.zeros(2)  # actual (v, ω)
        self.odom = np.zeros(3)  # odometry pose in the odom frame (starts at the origin)
        self.odom_vel = np.zeros(2)  # velocities as the odometry measures them
        self._rng = odom_rng
        self._noise = noise
        self._bias = odom_rng.normal(0.0, bias, 2)  # per-run wheel-radius / track-width error

    def substep(self, command: tuple[float, float], dt: float = 1.0 / PHYSICS_HZ) -> np.ndarray:
        """Advance one physics step under ``command``; returns the previous ground-truth pose."""
        lim = self.limits
        prev = self.pose.copy()
        v = _lag_scalar(float(self.vel[0]), float(command[0]), lim.lag_s, lim.a_v, dt)
        w = _lag_scalar(float(self.vel[1]), float(command[1]), lim.lag_s, lim.a_w, dt)
        self.vel[:] = (v, w)
        self.pose[:] = _arc_scalar(*(float(c) for c in self.pose), v, w, dt)
        scale = 1.0 + self._bias + self._rng.normal(0.0, self._noise, 2)
        self.odom_vel[:] = (v * scale[0], w * scale[1])
        self.odom[:] = _arc_scalar(*(float(c) for c in self.odom), float(self.odom_vel[0]), float(self.odom_vel[1]), dt)
        return prev

    def block(self, prev_pose: np.ndarray, keep_turn: bool = True) -> None:
        """Undo a substep that would have overlapped something: the body stops where it was.

        ``keep_turn``: only the translation is undone; the heading and turn rate the substep reached stay
        (the footprint is a disc, so a turn cannot cause the overlap). Otherwise the whole move is undone.
        """
        if keep_turn:
            self.pose[:2] = prev_pose[:2]
            self.vel[0] = 0.0
        else:
            self.pose[:] = prev_pose
            self.vel[:] = 0.0


def yaw_to_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """Rotation about z as (x, y, z, w)."""
    return (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))
