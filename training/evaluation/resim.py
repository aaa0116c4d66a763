"""Re-simulating a built-in-world run from its seed, without pixels: the privileged state behind a dataset.

A built-in-world dataset stores frames, poses and commands, not the world's state (obstacles, pedestrians).
Evaluation code that needs that state (the linear probes' labels, the privileged-MLP baseline's inputs)
replays the world: :func:`replay` rebuilds world ``meta.world_seed`` with the default
:class:`~training.world.scene.WorldConfig` (what ``vanp-data synth`` uses), drives the expert exactly as
:func:`training.world.run.run_world` does, and yields the world at every tick *before* the expert acts
(the instant frame k was taken). The replayed ground-truth pose must equal the stored one at every tick,
else the world code has changed since the dataset was made and the replay refuses (a clear error, never
silently wrong privileged state).

Depth rays on the static map are :func:`training.world.rays.ray_cast`.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

from training.errors import DatasetError

POSE_ATOL = 1e-6  # m / rad: replayed vs stored ground-truth pose


def replay(world_seed: int, length: int, gt: np.ndarray | None) -> Iterator[Any]:
    """Yield the :class:`~training.world.env.World` of ``world_seed`` at ticks 0 .. ``length`` - 1 (read it, don't step it).

    ``gt`` (T, 3) is the dataset's stored ground-truth pose; each replayed pose must match it
    (:class:`DatasetError` naming the tick otherwise). ``None`` skips the check (no stored ground truth).
    """
    from training.world.env import World
    from training.world.expert import Expert

    if gt is not None and len(gt) < length:
        raise DatasetError(f"world seed {world_seed}: {length} ticks asked, the stored ground truth has {len(gt)}")
    world = World()
    world.reset(world_seed)
    expert = Expert.for_world(world)  # as training.world.run.run_world drives it
    for k in range(length):
        pose = world.gt_pose
        if gt is not None and not np.allclose(pose, gt[k], atol=POSE_ATOL):
            raise DatasetError(
                f"world seed {world_seed}: re-simulated pose at tick {k} {pose.round(4).tolist()} differs from the "
                f"dataset's {np.round(gt[k], 4).tolist()}: the world changed since this dataset was made; re-synthesize it"
            )
        yield world
        v, w = expert.act()
        world.step(v, w)
