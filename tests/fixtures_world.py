"""Session fixtures of the world room (built lazily, only when a test asks for them).

- ``world_dataset``: a small synthesized dataset (10 worlds x 60 ticks, seed 123, two workers) —
  the real ``vanp-data synth`` path, so ``Dataset.open`` / ``WindowIndex`` see what users get.
- ``three_worlds``: 3 worlds x 32 ticks (seed 7, one worker), one world per split: the smallest dataset
  that replays worlds (the privileged baseline, the linear probes).
- ``world_bags``: two worlds (60 ticks each) written three ways from the *same* runs: the direct
  dataset and, for every world, a ROS 1 ``.bag`` and a ROS 2 mcap bag (for the ingest tests)::

      {"dataset": Path, "ros1": Path, "ros2": Path,            # first world's bags
       "ros1_bags": [Path, ...], "ros2_bags": [Path, ...],     # one per world, dataset order
       "ids": ["world00000", "world00001"], "ticks": 60, "seeds": [...]}
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

WORLD_DATASET = {"worlds": 10, "ticks": 60, "seed": 123}
WORLD_BAGS = {"worlds": 2, "ticks": 60, "seed": 321}
THREE_WORLDS = {"worlds": 3, "ticks": 32, "seed": 7}


@pytest.fixture(scope="session")
def world_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Directory of a small world dataset (train/val/test split by world)."""
    from training.world.synth import synthesize

    out = tmp_path_factory.mktemp("world") / "dataset"
    synthesize(out, WORLD_DATASET["worlds"], WORLD_DATASET["ticks"], WORLD_DATASET["seed"], workers=2, progress=False)
    return out


@pytest.fixture(scope="session")
def three_worlds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """3 worlds x 32 ticks: one each in train / val / test (split by world)."""
    from training.world.synth import synthesize

    out = tmp_path_factory.mktemp("three-worlds") / "sim"
    synthesize(out, THREE_WORLDS["worlds"], THREE_WORLDS["ticks"], THREE_WORLDS["seed"], workers=1, progress=False)
    return out


@pytest.fixture(scope="session")
def world_bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """ROS 1 and ROS 2 bags plus the direct dataset, all from the same two world runs."""
    from training.dataset.format import make_splits, write_manifest
    from training.world.run import run_world
    from training.world.synth import dataset_manifest, world_seed, write_run

    out = tmp_path_factory.mktemp("world-bags") / "dataset"
    out.mkdir(parents=True)
    n, ticks, seed = WORLD_BAGS["worlds"], WORLD_BAGS["ticks"], WORLD_BAGS["seed"]
    records, seeds = [], []
    for i in range(n):
        run = run_world(world_seed(seed, i), ticks, render=True)
        rec, _ = write_run(out, i, run, bags=("ros1", "ros2"))
        records.append(rec)
        seeds.append(run.seed)
    manifest = dataset_manifest(records, seed=seed, worlds=n, ticks=ticks, bags=("ros1", "ros2"))
    write_manifest(out, manifest, make_splits(manifest.trajectories, seed=seed))
    ros1 = [out / r.meta["bags"][0] for r in manifest.trajectories]
    ros2 = [out / r.meta["bags"][1] for r in manifest.trajectories]
    return {"dataset": out, "ros1": ros1[0], "ros2": ros2[0], "ros1_bags": ros1, "ros2_bags": ros2,
            "ids": [r.id for r in manifest.trajectories], "ticks": ticks, "seeds": seeds}
