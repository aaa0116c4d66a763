"""Synthesize a vanp dataset (and optionally ROS bags) from many seeded worlds, in parallel.

World ``i`` of a dataset with seed ``S`` is ``World.reset(S * 100_000 + i)``: one expert run of
``ticks`` 4 Hz steps, one trajectory (id ``world<i>``, group = the same id, so splits never divide
a world). Workers (one process per core, each with its own MuJoCo renderer) write trajectories
directly through :func:`training.dataset.format.write_trajectory` and, when asked, a bag under
``out/bags/``; the parent only collects the records and writes ``splits.json`` and
``manifest.json`` last.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from export import atomic, faults
from training.dataset.format import Manifest, TrajectoryRecord, make_splits, write_manifest, write_trajectory
from training.errors import UserError
from training.world.robot import RobotLimits
from training.world.scene import SEGMENT_LABELS, WorldConfig

if TYPE_CHECKING:
    from training.world.run import RunResult

log = logging.getLogger(__name__)

SEED_STRIDE = 100_000  # world i of dataset seed S has world seed S * SEED_STRIDE + i
MIN_TICKS = 26  # one training window: 6 past frames + 20 future commands


def world_seed(seed: int, index: int) -> int:
    """The world seed of trajectory ``index`` in a dataset made with ``seed``."""
    return seed * SEED_STRIDE + index


def trajectory_id(index: int) -> str:
    """Trajectory (and group) id of world ``index``."""
    return f"world{index:05d}"


@dataclass(frozen=True)
class _Job:
    out: str
    index: int
    seed: int
    ticks: int
    bags: str | None
    segmentation: bool


def _run_job(job: _Job) -> tuple[TrajectoryRecord, dict[str, Any]]:
    """Worker: one world -> one trajectory directory (+ bag). Returns the manifest record and stats."""
    from training.world.run import run_world

    t0, c0 = time.perf_counter(), time.process_time()
    run = run_world(world_seed(job.seed, job.index), job.ticks, render=True, segmentation=job.segmentation)
    rec, stats = write_run(Path(job.out), job.index, run, (job.bags,) if job.bags else ())
    stats["seconds"] = time.perf_counter() - t0
    stats["cpu_seconds"] = time.process_time() - c0  # this worker's CPU, for benchmarks on shared machines
    return rec, stats


def write_run(out: Path, index: int, run: RunResult, bags: Sequence[str] = ()) -> tuple[TrajectoryRecord, dict[str, Any]]:
    """One rendered run -> trajectory ``world<index>`` under ``out`` (+ one bag per kind under ``out/bags``)."""
    from training.world.bags import bag_name, write_bag

    traj_id = trajectory_id(index)
    bag_paths = []
    for kind in bags:
        rel = f"bags/{bag_name(traj_id, kind)}"
        write_bag(run, out / rel, kind)
        bag_paths.append(rel)
    stats: dict[str, Any] = {
        "world_seed": run.seed,
        "collisions": run.collisions,
        "goals_reached": run.stats.goals_reached,
        "goals_failed": run.stats.goals_failed,
        "mean_v": float(run.cmd[:, 0].mean()),
        "standstill": run.standstill_fraction,
    }
    extras = {"segmentation": run.segmentation} if run.segmentation is not None else None
    rec = write_trajectory(
        out, traj_id, run.dataset_frames(), run.dataset_arrays(), group=traj_id, extras=extras,
        meta={**stats, "index": index, "bags": bag_paths},
    )
    return rec, stats


def dataset_manifest(records: list[TrajectoryRecord], *, seed: int, worlds: int, ticks: int,
                     bags: Sequence[str] = (), segmentation: bool = False,
                     extra: dict[str, Any] | None = None) -> Manifest:
    """The manifest of a world dataset (limits, velocity source, camera and world provenance)."""
    from training.world.render import CAMERA_HFOV_DEG, CAMERA_SIZE

    limits = RobotLimits()
    return Manifest(
        source={"kind": "sim", "generator": "training.world", "seed": seed, "worlds": worlds, "ticks": ticks,
                "world_seed": f"seed * {SEED_STRIDE} + index"},
        action_min=limits.action_min,
        action_max=limits.action_max,
        velocity_source="cmd_vel",
        rate_hz=4.0,
        image_height=98,
        image_width=126,
        provenance={
            "git": _git_revision(),
            "world_config": asdict(WorldConfig()),
            "robot_limits": asdict(limits),
            "camera": {"native_size": list(CAMERA_SIZE), "hfov_deg": CAMERA_HFOV_DEG,
                       "dataset_frames": "export.contract.crop_resize of the native frame"},
            "bags": list(bags),
            "segmentation_labels": list(SEGMENT_LABELS) if segmentation else None,
            "local_goal": local_goal_provenance(),
            **(extra or {}),
        },
        trajectories=sorted(records, key=lambda r: r.id),
    )


def local_goal_provenance() -> dict[str, Any]:
    """What the per-step plan arrays (far_x/y, route_x/y) of a world dataset mean (``manifest.provenance``)."""
    from training.world.local_goal import ROUTE_STEP_M
    from training.world.run import PLAN_LOOKAHEAD_M, ROUTE_MAX_M

    return {"definitions": ["planner", "path-distance", "paper", "reference"],
            "route_step_m": ROUTE_STEP_M, "route_max_m": ROUTE_MAX_M, "plan_lookahead_m": PLAN_LOOKAHEAD_M,
            "map": "walls and mapped obstacles only (no pedestrians, no unmapped obstacles)",
            "frame": "robot frame of the ground-truth pose at each step: x forward, y left"}


def _check(worlds: int, ticks: int, seed: int, bags: str | None, workers: int | None) -> None:
    if not isinstance(worlds, int) or worlds < 1 or worlds >= SEED_STRIDE:
        raise UserError(f"--worlds must be an integer in [1, {SEED_STRIDE - 1}], got {worlds!r}")
    if not isinstance(ticks, int) or ticks < MIN_TICKS:
        raise UserError(f"--ticks must be an integer >= {MIN_TICKS} (one 6 + 20 step window), got {ticks!r}")
    if not isinstance(seed, int) or seed < 0:
        raise UserError(f"--seed must be a non-negative integer, got {seed!r}")
    if bags not in (None, "ros1", "ros2"):
        raise UserError(f"--bags must be ros1 or ros2, got {bags!r}")
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise UserError(f"--workers must be an integer >= 1, got {workers!r}")


def synthesize(
    out: Path,
    worlds: int,
    ticks: int,
    seed: int,
    bags: str | None = None,
    workers: int | None = None,
    save_segmentation: bool = False,
    progress: bool = True,
) -> Manifest:
    """Write a dataset of ``worlds`` expert runs of ``ticks`` steps to ``out`` (an empty or new directory)."""
    _check(worlds, ticks, seed, bags, workers)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        raise UserError(f"--out {out}: directory is not empty (synth writes a new dataset; choose a new path)")
    # Built in a hidden sibling (.NAME.tmp-PID-*) and renamed to ``out`` once the manifest is written: a
    # killed or out-of-disk synth leaves no directory that looks like a dataset, and a rerun starts clean.
    stage = atomic.staging_dir(out)
    try:
        manifest = _synthesize_into(stage, worlds, ticks, seed, bags, workers, save_segmentation, progress)
        atomic.publish_dir(stage, out, fault="synth")
    finally:
        if stage.exists():
            shutil.rmtree(stage, ignore_errors=True)
    log.info("synth: %d worlds x %d ticks -> %s (%.1f s, %d workers; %s)", worlds, ticks, out,
             manifest.provenance["seconds"], manifest.provenance["workers"], manifest.provenance["expert"])
    return manifest


def _synthesize_into(out: Path, worlds: int, ticks: int, seed: int, bags: str | None, workers: int | None,
                     save_segmentation: bool, progress: bool) -> Manifest:
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    n_workers = min(worlds, workers or cores)
    jobs = [_Job(str(out), i, seed, ticks, bags, save_segmentation) for i in range(worlds)]
    records: list[TrajectoryRecord] = []
    totals = {"collisions": 0, "goals_reached": 0, "goals_failed": 0}
    cpu = [0.0]
    from tqdm import tqdm

    t0 = time.perf_counter()
    bar = tqdm(total=worlds, desc="synth", unit="world", disable=not progress)
    try:
        if n_workers == 1:
            results = map(_run_job, jobs)
            _collect(results, records, totals, bar, cpu)
        else:
            # forkserver: workers fork from a clean, preloaded server process, never from a parent that
            # may hold a GL context or torch threads (fork would copy those).
            # One BLAS thread per worker: workers already use every core, and threaded BLAS on contended
            # cores made crop_resize ~20x slower. The server inherits this environment when it starts.
            for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
                os.environ.setdefault(var, "1")
            os.environ.setdefault("MUJOCO_GL", "egl")
            ctx = mp.get_context("forkserver")
            ctx.set_forkserver_preload(["training.world.synth", "training.world.run", "training.world.render"])
            with ctx.Pool(n_workers) as pool:
                _collect(pool.imap_unordered(_run_job, jobs), records, totals, bar, cpu)
    finally:
        bar.close()
    manifest = dataset_manifest(
        records, seed=seed, worlds=worlds, ticks=ticks, bags=(bags,) if bags else (), segmentation=save_segmentation,
        extra={"expert": totals, "seconds": round(time.perf_counter() - t0, 2), "workers": n_workers,
               "worker_cpu_seconds": round(cpu[0], 2)},
    )
    write_manifest(out, manifest, make_splits(manifest.trajectories, seed=seed))
    return manifest


def _git_revision() -> str:
    """HEAD commit of the checkout (``-dirty`` when modified); ``unknown`` outside git. (Torch-free.)"""
    import subprocess

    root = Path(__file__).resolve().parents[2]
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=5,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return rev + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _collect(results: Any, records: list[TrajectoryRecord], totals: dict[str, int], bar: Any,
             cpu: list[float]) -> None:
    for rec, stats in results:
        records.append(rec)
        cpu[0] += float(stats["cpu_seconds"])
        for k in totals:
            totals[k] += int(stats[k])
        bar.update(1)
        faults.point("synth.trajectory")  # drills: SIGKILL after N trajectories (docs/reliability.md)
        bar.set_postfix(collisions=totals["collisions"], goals=f"{totals['goals_reached']}/"
                        f"{totals['goals_reached'] + totals['goals_failed']}")
