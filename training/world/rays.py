"""Depth rays on the built-in world's static geometry, and the camera's per-column range profile.

:func:`ray_cast` sphere-traces rays on a :class:`~training.world.scene.StaticMap`'s signed distance (walls,
mapped and unmapped obstacles; no pedestrians). :func:`column_bearings` gives the robot-frame bearing of a
horizontal position in a dataset frame (the native camera image centre-cropped to the contract's aspect by
``export.contract.crop_resize``), so a *range profile* — one depth per image column, what a 2-D laser
scanner restricted to the camera's field of view would report — lines up with the pixels a model sees.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

#: Sphere-tracing stops on a ray within this distance of a surface (m).
HIT_EPS = 0.02


def ray_cast(sdf: Any, origin: np.ndarray, bearings: np.ndarray, max_range: float) -> np.ndarray:
    """Sphere-trace rays (world-frame bearings) on ``sdf`` -> hit distance, ``max_range`` where none.

    ``origin`` (2,) with ``bearings`` (R,) -> (R,); or a batch: ``origin`` (N, 2) with ``bearings`` (N, R) -> (N, R).
    """
    origin = np.asarray(origin, np.float64)
    bearings = np.asarray(bearings, np.float64)
    dirs = np.stack([np.cos(bearings), np.sin(bearings)], axis=-1)  # (..., R, 2)
    t = np.zeros(bearings.shape)
    hit = np.zeros(bearings.shape, bool)
    for _ in range(64):
        d = sdf(origin[..., None, :] + t[..., None] * dirs)  # (..., R)
        hit |= d < HIT_EPS
        # a ray that has hit stays where it is while the others (grazing ones converge slowly) go on
        t = np.where(hit, t, np.minimum(t + np.maximum(d, 0.01), max_range))
        if np.all(hit | (t >= max_range)):
            break
    return np.minimum(t, max_range)


def frame_half_tan(height: int = 98, width: int = 126) -> float:
    """tan(half the horizontal field of view) of a ``height`` x ``width`` dataset frame.

    The world's camera renders :data:`~training.world.render.CAMERA_SIZE` at
    :data:`~training.world.render.CAMERA_HFOV_DEG`; ``crop_resize`` keeps the centre ``w`` of its columns.
    """
    from export.contract import center_crop_box
    from training.world.render import CAMERA_HFOV_DEG, CAMERA_SIZE

    native_h, native_w = CAMERA_SIZE
    _, _, _, w = center_crop_box(native_h, native_w, height, width)
    return math.tan(math.radians(CAMERA_HFOV_DEG) / 2) * w / native_w


def column_bearings(u: np.ndarray, half_tan: float) -> np.ndarray:
    """Horizontal image positions ``u`` in [-1, 1] (left edge -1) -> robot-frame bearings (rad, left positive)."""
    return np.arctan(-np.asarray(u, np.float64) * half_tan)


__all__ = ["HIT_EPS", "column_bearings", "frame_half_tan", "ray_cast"]
