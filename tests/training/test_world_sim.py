"""The simulated world without pixels: determinism, expert quality, command integration, closed-loop API."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from export.contract import integrate_unicycle, wrap_angle
from training.world.env import CONTACT_KINDS, World
from training.world.quality import expert_quality
from training.world.run import run_world
from training.world.scene import StaticMap, WorldConfig, generate_layout

REPO = Path(__file__).resolve().parents[2]
_HASH_SNIPPET = (
    "import hashlib, sys; from training.world.run import run_world; r = run_world(int(sys.argv[1]), 80, render=False); "
    "print(hashlib.sha256(r.cmd.tobytes() + r.odom.tobytes() + r.gt.tobytes()).hexdigest())"
)


def _digest(seed: int) -> str:
    r = run_world(seed, 80, render=False)
    return hashlib.sha256(r.cmd.tobytes() + r.odom.tobytes() + r.gt.tobytes()).hexdigest()


def test_same_seed_same_actions_and_odometry_across_processes() -> None:
    outs = []
    for _ in range(2):
        proc = subprocess.run([sys.executable, "-c", _HASH_SNIPPET, "17"], cwd=REPO, capture_output=True, text=True,
                              timeout=120, check=True)
        outs.append(proc.stdout.strip().splitlines()[-1])
    assert outs[0] == outs[1] == _digest(17)
    assert _digest(18) != outs[0]  # and the seed matters


def test_rendering_does_not_change_the_trajectory() -> None:
    # The renderer draws no random numbers: pixels on or off, the run is the same.
    a = run_world(5, 30, render=False)
    b = run_world(5, 30, render=True)
    np.testing.assert_array_equal(a.cmd, b.cmd)
    np.testing.assert_array_equal(a.odom, b.odom)


def test_expert_quality_over_a_batch_of_worlds() -> None:
    q = expert_quality(range(1000, 1008), 150)
    assert q["collisions"] == 0
    assert q["goals_reached"] + q["goals_failed"] >= 16  # enough goals for the rate to mean something
    assert q["goal_success"] >= 0.9
    assert q["mean_v"] >= 0.6
    assert q["standstill_fraction"] <= 0.10
    # The expert turns (the world is not a straight corridor) and steers smoothly.
    assert q["median_yaw_change_5s"] > 0.3
    assert q["w_lag1_autocorrelation"] > 0.6
    # The default world needs the camera: the goal alone leaves most 5 s paths unexplained (docs/world.md).
    assert q["vision_needed_rate"] >= 0.3


def test_default_world_has_unmapped_obstacles_on_routes_and_pedestrian_roles() -> None:
    world = World()
    counts = []
    for seed in range(1000, 1008):
        world.reset(seed)
        layout, crowd = world.layout, world.crowd
        n_unmapped = len(layout.unmapped_cylinders) + len(layout.unmapped_boxes)
        counts.append(n_unmapped)
        centres = np.concatenate([layout.unmapped_cylinders[:, :2], layout.unmapped_boxes[:, :2]])
        for c in centres:  # each sits on (within 0.4 m of) a planned route
            assert min(float(np.min(np.hypot(*(r - c).T))) for r in world.episode.routes) < 0.4
        assert crowd.non_yielding.any() or crowd.crossing.any()
    assert np.mean(counts) >= 5


def test_commands_stay_inside_the_manifest_limits() -> None:
    r = run_world(1009, 120, render=False)
    lim = r.limits
    assert r.cmd[:, 0].min() >= lim.v_min and r.cmd[:, 0].max() <= lim.v_max
    assert np.abs(r.cmd[:, 1]).max() <= lim.w_max
    assert (lim.v_min, -lim.w_max, lim.v_max, lim.w_max) == (0.0, -0.9, 1.2, 0.9)


def test_integrated_commands_track_ground_truth() -> None:
    """Stated tolerance (docs/world.md): over 5 s (20 steps, ~5 m) the unicycle integral of the logged
    commands ends within 0.25 m of the true pose in median and 0.6 m at the 95th percentile, yaw within
    0.35 rad at the 95th percentile (one swerve, ω from -0.9 to +0.9 rad/s, spoils 20 windows of the 190); the gap is the robot's actuator lag and acceleration limits (larger
    since the expert brakes and swerves for unmapped obstacles and pedestrians who do not yield)."""
    errs, yaw_errs = [], []
    for seed in (3, 4):
        r = run_world(seed, 120, render=False)
        for t in range(len(r.t) - 20):
            way = integrate_unicycle(r.cmd[t : t + 20], 0.25, start=tuple(r.gt[t]))  # (20, 3)
            errs.append(np.hypot(*(way[-1, :2] - r.gt[t + 20, :2])))
            yaw_errs.append(abs(float(wrap_angle(way[-1, 2] - r.gt[t + 20, 2]))))
    assert np.median(errs) < 0.25
    assert np.percentile(errs, 95) < 0.6
    assert np.percentile(yaw_errs, 95) < 0.35


def test_odometry_drifts_but_stays_close() -> None:
    r = run_world(6, 150, render=False)
    g = r.gt - r.gt[0]
    c, s = np.cos(-r.gt[0, 2]), np.sin(-r.gt[0, 2])
    gt_local = np.stack([c * g[:, 0] - s * g[:, 1], s * g[:, 0] + c * g[:, 1]], -1)  # gt in the odom frame
    drift = np.hypot(*(gt_local - r.odom[:, :2]).T)
    assert drift[0] == 0.0
    assert 0.005 < drift[-1] < 1.5  # it drifts (not the ground truth) but like odometry, not garbage


def test_closed_loop_world_counts_and_blocks_collisions() -> None:
    world = World()
    world.reset(42)
    hits = 0
    for _ in range(200):  # drive straight at full speed: sooner or later a wall or an obstacle
        info = world.step(2.0, 0.0)  # clipped to v_max
        hits += info.collisions
        assert world.layout.static.sdf(world.gt_pose[:2]) >= world.limits.radius - 1e-9  # never inside
        if hits:
            assert info.collided_with in CONTACT_KINDS
            break
    assert hits > 0 and world.collisions == hits
    assert world.t == pytest.approx(world.tick * 0.25)


def test_contact_names_what_the_robot_touched() -> None:
    """The wall, an obstacle on the planner's map, one only the camera sees, a pedestrian; and nothing."""
    world = World(WorldConfig(n_cylinders=(0, 0), n_boxes=(0, 0), n_pedestrians=(1, 1), unmapped_per_route=(0, 0)))
    world.reset(7)
    lay, r = world.layout, world.limits.radius
    world.crowd.pos[:] = [[-8.0, -8.0]]
    mapped, unmapped = np.array([[3.0, 0.0, 0.5, 1.0]]), np.array([[-3.0, 0.0, 0.5, 1.0]])
    lay.planner_map = StaticMap(mapped, lay.boxes, lay.config.arena_half)
    lay.static = StaticMap(np.concatenate([mapped, unmapped]), lay.boxes, lay.config.arena_half)
    where = {None: (0.0, 5.0), "wall": (lay.config.arena_half - r + 0.05, 5.0), "mapped": (3.0 - 0.5 - r + 0.05, 0.0),
             "unmapped": (-3.0 + 0.5 + r - 0.05, 0.0), "pedestrian": (-8.0 + r, -8.0)}
    for kind, xy in where.items():
        world.robot.pose[:2] = xy
        assert world.contact() == kind, (kind, xy)


def _pressed(config: WorldConfig) -> World:
    """World 42 with the robot driven straight until a move is blocked, then pushed on until flush."""
    world = World(config)
    world.reset(42)
    for _ in range(200):
        if world.step(2.0, 0.0).collisions:
            for _ in range(8):  # creep closer: from rest, the first substep's move is shorter than the gap left
                world.step(0.5, 0.0)
            return world
    raise AssertionError("never blocked")


def test_a_blocked_robot_still_turns_and_can_drive_away() -> None:
    """A move blocked by an overlap undoes only the translation: the robot (a disc) turns on the spot while
    pressed, each blocked substep still counted, and once it faces away it drives off. ``blocked_turn=False``
    (the legacy world) undoes the turn too, so a pressed robot commanded to turn while pushing stays as it is."""
    world = _pressed(WorldConfig())
    xy, yaw = world.gt_pose[:2].copy(), float(world.gt_pose[2])
    before = world.collisions
    info = world.step(0.5, 1.5)  # push forward while turning left
    assert info.collisions > 0 and world.collisions > before  # still counted
    assert float(world.gt_pose[2]) > yaw + 0.05  # it turned (and, facing along the surface, may slip off)
    assert world.layout.static.sdf(world.gt_pose[:2]) >= world.limits.radius - 1e-9  # never inside
    for _ in range(12):  # keep turning on the spot (~3 s) until it faces away, then drive off
        world.step(0.0, 1.5)
    moved = [world.step(0.5, 0.0).collisions for _ in range(4)]
    assert moved[-1] == 0 and np.hypot(*(world.gt_pose[:2] - xy)) > 0.1

    legacy = _pressed(WorldConfig(blocked_turn=False))
    pose = legacy.gt_pose.copy()
    assert legacy.step(0.5, 1.5).collisions > 0
    assert np.array_equal(legacy.gt_pose, pose)  # the whole move undone, turn included
    assert WorldConfig.legacy().blocked_turn is False and WorldConfig().blocked_turn is True


def test_layouts_keep_passages_and_differ_by_seed() -> None:
    cfg = WorldConfig()
    a = generate_layout(cfg, np.random.default_rng(1), np.random.default_rng(2))
    b = generate_layout(cfg, np.random.default_rng(3), np.random.default_rng(4))
    assert not np.array_equal(a.cylinders, b.cylinders)
    for lay in (a, b):
        assert len(lay.cylinders) >= 8 and len(lay.boxes) >= 5
        # Landmarks are outside the arena (never obstacles), obstacles inside with the wall margin.
        assert np.all(np.max(np.abs(lay.landmarks[:, :2]), axis=1) > cfg.arena_half)
        assert np.all(np.abs(lay.cylinders[:, :2]) < cfg.arena_half - cfg.wall_margin)


def test_goal_sampling_falls_back_to_any_reachable_cell() -> None:
    """When every 'ahead' draw is unusable (here: all land far outside the arena) a reachable cell is chosen."""
    from training.world.expert import Expert

    class FarRng:
        def __init__(self) -> None:
            self._real = np.random.default_rng(0)

        def uniform(self, lo: float, hi: float) -> float:  # every drawn distance/angle -> 100 m away
            return 100.0

        def integers(self, n: int) -> int:
            return int(self._real.integers(n))

    world = World()
    world.reset(8)
    expert = Expert(world.layout.static, world.robot, world.crowd, FarRng())  # type: ignore[arg-type]
    goal = expert.goal
    assert np.all(np.abs(goal) < world.config.arena_half)
    assert world.layout.static.sdf(goal) >= world.limits.radius + 0.5
    assert expert.field is not None and expert.field.reachable_from(world.gt_pose[:2])
    for _ in range(8):  # and it drives towards it
        world.step(*expert.act())
    assert world.collisions == 0


def _min_clearance(seed: int, ticks: int, **margins: float) -> tuple[float, int, int]:
    """Drive the expert (with ``margins``) -> (least static clearance m, collisions, goals reached)."""
    from training.world.expert import Expert

    world = World()
    world.reset(seed)
    expert = Expert.for_world(world, **margins)
    least, hits = float("inf"), 0
    for _ in range(ticks):
        hits += world.step(*expert.act()).collisions
        least = min(least, float(world.layout.static.sdf(world.gt_pose[:2])) - world.limits.radius)
    return least, hits, expert.stats.goals_reached


def test_a_cautious_expert_keeps_its_margin_and_reaches_about_as_many_goals() -> None:
    """``Expert(static_margin=...)`` (bench/privileged_dagger.py --expert-margin): more room, about as many goals."""
    from training.world.synth import world_seed

    default = [_min_clearance(world_seed(3, i), 160) for i in range(4)]
    cautious = [_min_clearance(world_seed(3, i), 160, static_margin=0.2, ped_margin=0.2) for i in range(4)]
    assert min(c for c, _, _ in default) < 0.08, default  # the default passes obstacles at about its 5 cm margin
    assert min(c for c, _, _ in cautious) > 0.12, cautious  # about 0.2 m (narrower passages: the default margin)
    assert all(h == 0 for _, h, _ in default + cautious)
    assert sum(g for _, _, g in cautious) >= sum(g for _, _, g in default) - 1  # about as many (11 and 12 here)
