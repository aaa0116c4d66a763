"""Range targets of the pretext's optional auxiliary loss (``loss.range_weight``): how far each image column sees.

VICReg's two terms let a frame encoder succeed on *which world* a frame shows: in the built-in world the
frozen VANP encoder's embeddings identify the world far above chance while a linear probe reads nothing of
the nearest obstacle's range or bearing off them (docs/results.md, "Linear probes"). A policy on such an
encoder cannot see an obstacle. The auxiliary term makes the frame encoder say how far the scene is along
each of :data:`TARGET_COLUMNS` evenly spaced image columns — a range profile, what a 2-D laser scanner
limited to the camera's field of view would report — from each history frame's own embedding.

The targets come from the dataset, not from labels anyone wrote: :func:`frame_ranges` rebuilds each
built-in-world trajectory's static layout from its world seed and the manifest's world config (no pixels,
no pedestrians) and sphere-traces :data:`DENSE_COLUMNS` columns from every frame's ground-truth pose
(:mod:`training.world.rays`), capped at :data:`MAX_RANGE` and divided by it (1 = nothing within 5 m).
A robot with a laser scanner has the same signal for its own bags; reading it from bags is not built.

Augmentation moves the columns: :func:`range_targets` reads the dense profile at the columns a sample's crop
and flip show, so the target always describes the pixels the encoder was given.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import torch

log = logging.getLogger(__name__)

#: Columns of the stored (dense) profile, from the left edge (u = -1) to the right edge (u = +1) of a frame.
DENSE_COLUMNS = 65
#: Columns the encoder predicts: the centres of equal slices of the (cropped) frame's width.
TARGET_COLUMNS = 16
MAX_RANGE = 5.0  # m


def frame_ranges(ds: Any, offsets: dict[str, int], total_frames: int, ids: list[str],
                 height: int, width: int) -> np.ndarray:
    """(total_frames, DENSE_COLUMNS) float32 profiles in [0, 1] for the frames of trajectories ``ids``.

    ``offsets`` maps a trajectory to its first global frame index (the frame cache's layout). Frames of other
    trajectories stay 0. :class:`DatasetError` names the trajectory when it is not a built-in-world run
    (no ground truth or world seed) or when its stored poses do not fit the rebuilt layout.
    """
    from training.world.env import World
    from training.world.layouts import trajectory_layout, world_config_of
    from training.world.rays import column_bearings, frame_half_tan, ray_cast

    out = np.zeros((total_frames, DENSE_COLUMNS), np.float32)
    world = World(world_config_of(ds))
    rel = column_bearings(np.linspace(-1.0, 1.0, DENSE_COLUMNS), frame_half_tan(height, width))  # (C,)
    for tid in ids:
        layout, gt = trajectory_layout(world, ds, tid, "loss.range_weight (set it to 0 for other datasets)")
        depth = ray_cast(layout.static.sdf, gt[:, :2], gt[:, 2:3] + rel[None], MAX_RANGE)  # (n, C) m
        o = offsets[tid]
        out[o : o + len(gt)] = (depth / MAX_RANGE).astype(np.float32)
    return out


def target_positions() -> torch.Tensor:
    """(TARGET_COLUMNS,) horizontal positions in [-1, 1] of the predicted columns in the image the encoder sees."""
    return (torch.arange(TARGET_COLUMNS, dtype=torch.float32) + 0.5) / TARGET_COLUMNS * 2 - 1


def range_targets(dense: torch.Tensor, scale: torch.Tensor | None = None, centre: torch.Tensor | None = None,
                  flip: torch.Tensor | None = None) -> torch.Tensor:
    """Dense profiles (B, τP, DENSE_COLUMNS) -> targets (B, τP, TARGET_COLUMNS) at the columns each frame shows.

    A crop of width fraction ``scale`` centred at ``centre`` (both (B, τP), in the original frame's [-1, 1]
    coordinates, as the augmenter's affine grid uses them), mirrored where ``flip`` (B,), shows original
    column ``centre ± scale · u`` at its own column u. ``None``: the whole, unmirrored frame (u itself).
    """
    b, t = dense.shape[:2]
    u = target_positions().to(dense.device).expand(b, t, -1)  # (B, τP, K)
    if scale is not None and centre is not None:
        sx = scale if flip is None else torch.where(flip[:, None], -scale, scale)  # (B, τP)
        u = centre[..., None] + sx[..., None] * u  # (B, τP, K) positions in the original frame
    x = (u + 1) / 2 * (DENSE_COLUMNS - 1)  # (B, τP, K) fractional dense column
    lo = x.floor().clamp(0, DENSE_COLUMNS - 2)
    frac = x - lo
    idx = lo.long()
    left, right = dense.gather(2, idx), dense.gather(2, idx + 1)
    return left + frac * (right - left)


__all__ = ["DENSE_COLUMNS", "MAX_RANGE", "TARGET_COLUMNS", "frame_ranges", "range_targets", "target_positions"]
