"""The static layout a built-in-world dataset's trajectory was made in, rebuilt from its world seed.

A dataset written by ``vanp-data synth`` stores each trajectory's world seed and, in its manifest, the world
config. Training code that needs what the world looked like beyond the pixels — the pretext's range targets
(:mod:`training.pretext.ranges`), the line-of-sight local goal (``data.goal_chord_margin_m``,
:mod:`training.dataset.windows`) — rebuilds the layout here instead of storing it, and refuses a dataset
whose stored poses do not fit the rebuilt layout (the world code changed since it was made).
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any

import numpy as np

from training.errors import DatasetError

#: A stored pose this far inside an obstacle means the rebuilt layout is not the dataset's world.
LAYOUT_TOLERANCE_M = 0.02


def world_config_of(ds: Any) -> Any:
    """The :class:`~training.world.scene.WorldConfig` a dataset's manifest records (the default when absent)."""
    from training.world.scene import WorldConfig

    stored = ds.manifest.provenance.get("world_config")
    if not isinstance(stored, dict):
        return WorldConfig()
    known = {f.name for f in fields(WorldConfig)}
    kwargs: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in stored.items() if k in known}
    return WorldConfig(**kwargs)


def trajectory_layout(world: Any, ds: Any, tid: str, needed_by: str) -> tuple[Any, np.ndarray]:
    """Reset ``world`` (a :class:`~training.world.env.World` of :func:`world_config_of`) to trajectory ``tid``'s seed.

    Returns ``(layout, gt)``: the rebuilt :class:`~training.world.scene.Layout` and the trajectory's (n, 3)
    ground-truth poses. :class:`DatasetError` names ``needed_by`` (the option that asked) for a trajectory
    that is not a built-in-world run, and the tick of a pose that lies inside a rebuilt obstacle.
    """
    from training.world.robot import RobotLimits

    seed = ds.record(tid).meta.get("world_seed")
    traj = ds.trajectory(tid)
    if seed is None or traj.gt is None:
        raise DatasetError(f"{ds.root / tid}: {needed_by} needs built-in-world data (a world seed and "
                           "ground-truth poses)")
    world.reset(int(seed))
    gt = np.asarray(traj.gt, np.float64)  # (n, 3)
    inside = world.layout.static.sdf(gt[:, :2]) < RobotLimits().radius - LAYOUT_TOLERANCE_M
    if inside.any():
        k = int(np.argmax(inside))
        raise DatasetError(f"{ds.root / tid}: its pose at tick {k} lies inside an obstacle of world seed {seed} "
                           "as rebuilt now: the world code changed since this dataset was made; re-synthesize it")
    return world.layout, gt
