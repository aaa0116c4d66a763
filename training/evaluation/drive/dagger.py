"""DAgger data: the policy drives, the expert labels the states the policy visits (``vanp-data synth --policy``).

Behaviour cloning only ever sees the expert's own states; once a policy drives, its small errors take
it where the expert never was, and it has no data there. DAgger (Ross et al., 2011) drives with the
current policy — mixed with the expert: at each tick the expert's command is executed with probability
``beta`` — records every state visited (the frame, odometry, ground truth), and labels each with the
command the expert would give *in that state* from its privileged view (``Expert.act`` on the world
as it is). The run is written like an expert run (``training.world.synth.write_run``): the dataset's
``v``/``w`` are the expert's labels, the poses are where the mixture actually drove, so training
windows pair the policy's states with the expert's corrections.

The policy sees what it sees at serving time: the camera frame at each 4 Hz tick and the planner's local
goal towards the expert's current far goal (``training.world.local_goal``) — pulled back to a clear chord
when the policy's contract says it was trained so (``goal.chord_margin_m``); until its window of τP
frames is full the expert drives.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from training.evaluation.drive.drivers import Driver, Frame, encode_jpeg
from training.evaluation.drive.goals import planner_local_goal
from training.world.env import World
from training.world.expert import Expert
from training.world.local_goal import ROUTE_STEP_M, resample, route_planner
from training.world.robot import LOG_HZ
from training.world.run import PLAN_LOOKAHEAD_M, ROUTE_MAX_M, RunResult, _to_robot
from training.world.scene import WorldConfig

log = logging.getLogger(__name__)

#: torch threads a policy checkpoint drives a DAgger round with, whatever the process is set to.
DAGGER_THREADS = 2


def dagger_run(seed: int, ticks: int, driver: Driver, beta: float, *, lookahead_m: float = 4.0,
               config: WorldConfig | None = None, chord_margin_m: float | None = None) -> tuple[RunResult, dict[str, Any]]:
    """One world driven by the policy/expert mixture; returns the run (labels in ``cmd``) and its stats.

    ``chord_margin_m``: the policy's local goal is the line-of-sight point (``RoutePlanner.visible_point``).
    """
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"beta must be in [0, 1], got {beta}")
    world = World(config)
    world.reset(seed)
    expert = Expert.for_world(world)  # its far goals, as when it makes datasets
    # The mixture's coin: its own stream, so the world and the expert draw exactly what they would otherwise.
    coin = np.random.default_rng(np.random.SeedSequence([int(seed), 0xDA66E2]))
    driver.start(f"dagger{seed}")
    # The planner's route per tick, logged as run_world logs it: the `planner` goal the policy trains on is
    # read off it (a run without it cannot be trained on with data.goal=planner).
    planner = route_planner(world)
    local_goal = planner_local_goal(world, lookahead_m, chord_margin_m)  # what the drive harness hands a model
    arclengths = np.arange(int(round(ROUTE_MAX_M / ROUTE_STEP_M)) + 1) * ROUTE_STEP_M
    odom, labels, executed, gt, frames, far, routes = [], [], [], [], [], [], []
    by_policy = 0
    for k in range(ticks):
        odom.append(world.odom_pose)
        gt.append(world.gt_pose)
        rgb = world.render()
        frames.append(rgb)
        label = expert.act()  # the expert's command in this very state (also keeps its goal bookkeeping)
        far.append(expert.goal.copy())
        routes.append(resample(planner.polyline(gt[-1][:2], expert.goal), arclengths))
        goal = local_goal(world.gt_pose, expert.goal)
        plan = driver.frame(Frame(t=k / LOG_HZ, jpeg=encode_jpeg(rgb) if driver.vision else None, slot=k, goal=goal,
                                  odom=odom[-1]))
        use_expert = plan is None or coin.random() < beta
        cmd = label if use_expert else plan.command_at(0.0)
        by_policy += int(not use_expert)
        labels.append(label)
        executed.append(cmd)
        world.step(*cmd)
    wl = world.log
    gt_arr, route_world = np.asarray(gt), np.asarray(routes)  # (T, 3), (T, K, 2) world frame
    run = RunResult(
        seed=int(seed), limits=world.limits, t=np.arange(ticks) / LOG_HZ, odom=np.asarray(odom),
        cmd=np.asarray(labels, np.float64), gt=np.asarray(gt), hi_t=np.asarray(wl.t), hi_odom=np.asarray(wl.odom),
        hi_odom_vel=np.asarray(wl.odom_vel), hi_cmd=np.asarray(wl.cmd, np.float64), frames=np.stack(frames),
        segmentation=None, collisions=world.collisions, stats=expert.stats, far_goal=np.asarray(far),
        route=_to_robot(gt_arr, route_world), plan=route_world[:, int(round(PLAN_LOOKAHEAD_M / ROUTE_STEP_M))].copy(),
    )  # fmt: skip
    stats = {"policy_ticks": by_policy, "ticks": ticks, "beta": beta,
             "executed": np.asarray(executed, np.float64)}
    return run, stats


def synthesize_dagger(out: Path, policy: str, *, beta: float, worlds: int, ticks: int, seed: int,
                      lookahead_m: float = 4.0, progress: bool = True) -> Any:
    """``vanp-data synth --policy``: ``worlds`` DAgger runs written as a dataset (manifest + splits last)."""
    from training.dataset.format import make_splits, write_manifest
    from training.errors import UserError
    from training.world.synth import MIN_TICKS, dataset_manifest, world_seed, write_run

    if ticks < MIN_TICKS or worlds < 1:
        raise UserError(f"--worlds >= 1 and --ticks >= {MIN_TICKS} are required")
    if not 0.0 <= beta <= 1.0:
        raise UserError(f"--beta must be in [0, 1], got {beta}")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise UserError(f"--out {out}: exists and is not empty")
    out.mkdir(parents=True, exist_ok=True)
    driver = policy_driver(policy)
    margin = trained_chord_margin(driver)
    t0 = time.perf_counter()
    records, policy_ticks = [], 0
    totals = {"collisions": 0, "goals_reached": 0, "goals_failed": 0}
    try:
        for i in range(worlds):
            run, stats = dagger_run(world_seed(seed, i), ticks, driver, beta, lookahead_m=lookahead_m,
                                    chord_margin_m=margin)
            rec, _ = write_run(out, i, run)
            records.append(rec)
            policy_ticks += stats["policy_ticks"]
            totals["collisions"] += run.collisions
            totals["goals_reached"] += run.stats.goals_reached
            totals["goals_failed"] += run.stats.goals_failed
            if progress:
                log.info("dagger world %d/%d: %d/%d ticks driven by the policy", i + 1, worlds, stats["policy_ticks"], ticks)
    finally:
        driver.close()
    manifest = dataset_manifest(records, seed=seed, worlds=worlds, ticks=ticks, extra={
        "expert": totals, "labels": "Expert.act in each state the policy/expert mixture visited",
        "dagger": {"policy": str(policy), "beta": beta, "policy_ticks": policy_ticks, "lookahead_m": lookahead_m,
                   "chord_margin_m": margin},
        "seconds": round(time.perf_counter() - t0, 1)})  # fmt: skip
    write_manifest(out, manifest, make_splits(manifest.trajectories, seed=seed))
    return manifest


def trained_chord_margin(driver: Driver) -> float | None:
    """The chord margin of the local goal a policy driver's model was trained on (its contract; None: plain)."""
    contract = getattr(driver, "contract", None)
    return None if contract is None else contract.goal.chord_margin_m


def policy_driver(policy: str) -> Driver:
    """An artifact (directory / policy.onnx: the service engine in-process) or a checkpoint (.safetensors: torch)."""
    from training.errors import UserError
    from training.evaluation.drive.drivers import CheckpointDriver

    p = Path(policy)
    if not p.exists():
        raise UserError(f"--policy {policy}: no such file or directory")
    if p.suffix == ".safetensors":
        # A fixed thread count, not the process's: see CheckpointDriver. 2 is the two-core machine's count, with
        # which the committed default model's DAgger round was driven.
        return CheckpointDriver(p, name="policy", threads=DAGGER_THREADS)
    from training.evaluation.drive.transports import InprocDriver

    return InprocDriver(p, name="policy")


def aggregate_dagger(base: Path, out: Path, policy: str, *, beta: float, worlds: int, ticks: int, seed: int,
                     tag: str, lookahead_m: float = 4.0) -> Any:
    """DAgger's aggregation: ``out`` = the ``base`` dataset plus ``worlds`` new DAgger runs (train split only).

    The new trajectories are ``<tag>-world<i>`` (their own groups, world seeds ``seed * 100000 + i``); the
    base's val and test splits are kept as they are, so every round is validated on the same held-out worlds.
    """
    import shutil

    from training.dataset.format import Dataset, write_manifest
    from training.world.synth import world_seed, write_run

    base, out = Path(base), Path(out)
    if out.exists():
        shutil.rmtree(out)  # an interrupted round: start it again
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    shutil.copytree(base, tmp, ignore=shutil.ignore_patterns("manifest.json", "splits.json", "*.partial"))
    ds = Dataset.open(base)
    (tmp / "_new").mkdir()
    driver = policy_driver(policy)
    margin = trained_chord_margin(driver)
    t0 = time.perf_counter()
    new, policy_ticks = [], 0
    try:
        for i in range(worlds):
            run, stats = dagger_run(world_seed(seed, i), ticks, driver, beta, lookahead_m=lookahead_m,
                                    chord_margin_m=margin)
            rec, _ = write_run(tmp / "_new", i, run)
            # write_run names it world<i>: move it under a round-specific id so it never collides with the base's.
            rec.id = rec.group = f"{tag}-{rec.id}"
            (tmp / "_new" / f"world{i:05d}").rename(tmp / rec.id)
            new.append(rec)
            policy_ticks += stats["policy_ticks"]
    finally:
        driver.close()
    shutil.rmtree(tmp / "_new", ignore_errors=True)
    manifest = ds.manifest
    rounds = list(manifest.provenance.get("dagger_rounds", []))
    rounds.append({"tag": tag, "policy": str(policy), "beta": beta, "worlds": worlds, "ticks": ticks, "seed": seed,
                   "policy_ticks": policy_ticks, "chord_margin_m": margin,
                   "seconds": round(time.perf_counter() - t0, 1)})
    manifest.provenance = {**manifest.provenance, "dagger_rounds": rounds}
    manifest.trajectories = [*manifest.trajectories, *new]
    splits = {**ds.splits, "train": [*ds.splits["train"], *[r.id for r in new]]}
    write_manifest(tmp, manifest, splits)
    tmp.rename(out)
    return manifest
