"""Local-goal definitions on hand-built trajectories, the planner's static-map-only view, and old-version reads.

Every trajectory here is integrated exactly (constant commands), so each definition's point is
known in closed form: ``planner`` (L along a logged route), ``path-distance`` (L along the driven
path), ``paper`` (odometry τF steps ahead) and ``reference`` (a drawn horizon, polar as sent).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from export.contract import ActionSpec, Contract, ContractError, GoalSpec, integrate_unicycle
from training.dataset.format import Dataset, DatasetWriter
from training.dataset.windows import WindowConfig, WindowIndex
from training.errors import DatasetError

DT = 0.25
N = 60  # steps per hand-built trajectory
STEP = 0.25  # route arclength step


def _trajectory(v: np.ndarray, w: np.ndarray) -> np.ndarray:
    way = integrate_unicycle(np.stack([v, w], -1), DT)
    return np.concatenate([[[0.0, 0.0, 0.0]], way[:-1]], axis=0).astype(np.float64)  # pose before each command


def _write(root: Path, trajs: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]]) -> Dataset:
    """trajs: id -> (v, w, route (n, K, 2) robot frame or None)."""
    rng = np.random.default_rng(0)
    with DatasetWriter(root, source={"kind": "test"}, action_min=(0.0, -1.0), action_max=(1.5, 1.0),
                       velocity_source="expert", provenance={"local_goal": {"route_step_m": STEP}}) as wr:
        for tid, (v, w, route) in trajs.items():
            pose = _trajectory(v, w)
            n = len(v)
            arrays = {"t": np.arange(n) * DT, "x": pose[:, 0], "y": pose[:, 1], "yaw": pose[:, 2], "v": v, "w": w}
            if route is not None:
                arrays |= {"far_x": route[:, -1, 0], "far_y": route[:, -1, 1],
                           "route_x": route[:, :, 0], "route_y": route[:, :, 1]}
            frames = [rng.integers(0, 255, (98, 126, 3), dtype=np.uint8) for _ in range(n)]
            wr.add(tid, frames, arrays, group=tid)
    return Dataset.open(root)


def _index(ds: Dataset, **kw) -> WindowIndex:  # noqa: ANN003
    return WindowIndex(ds, "all", WindowConfig(curate=False, **kw), ActionSpec(action_min=(0.0, -1.0),
                                                                               action_max=(1.5, 1.0)))


def _goal_at(ix: WindowIndex, traj_offset: int, t: int) -> np.ndarray:
    pos = int(np.flatnonzero(ix.centers == traj_offset + t)[0])
    return ix.batch(np.array([pos]), images=False)["goal"][0]


def _straight_route(n: int, k: int, far: float) -> np.ndarray:
    """Route straight ahead, ending at a far goal ``far`` metres ahead (padded with it)."""
    s = np.minimum(np.arange(k) * STEP, far)
    return np.broadcast_to(np.stack([s, np.zeros(k)], -1), (n, k, 2)).copy()


@pytest.fixture(scope="module")
def ds(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    ones = np.ones(N)
    stop = np.where(np.arange(N) < 30, 1.0, 0.0)  # drives 30 steps (7.5 m), then stands
    return _write(tmp_path_factory.mktemp("goals") / "d", {
        "a_straight": (ones, np.zeros(N), _straight_route(N, 41, 100.0)),
        "b_arc": (ones, 0.5 * ones, _straight_route(N, 41, 100.0)),
        "c_stop": (stop, np.zeros(N), _straight_route(N, 41, 2.0)),  # far goal 2 m ahead: less than L remains
    })


def _offset(ix: WindowIndex, tid: str) -> int:
    return ix.cache.offsets[tid]


def test_planner_goal_is_l_metres_along_the_route_or_the_far_goal(ds: Dataset) -> None:
    ix = _index(ds, goal="planner", goal_lookahead_m=(5.0, 5.0))
    assert ix.goal_definition == "planner" and ix.report.goal == "planner"
    np.testing.assert_allclose(_goal_at(ix, _offset(ix, "a_straight"), 10), [5.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(_goal_at(ix, _offset(ix, "c_stop"), 10), [2.0, 0.0], atol=1e-5)  # route < L
    b = ix.batch(np.arange(3), images=False)
    np.testing.assert_allclose(b["goal_param"], 5.0)
    drawn = _index(ds, goal="planner", goal_lookahead_m=(3.0, 8.0)).batch(np.arange(len(ix)), np.random.default_rng(0),
                                                                           images=False)
    assert 3.0 <= drawn["goal_param"].min() < drawn["goal_param"].max() <= 8.0
    straight = drawn["goal"][: 60 - 25]  # the straight trajectory's windows: distance = the drawn L
    np.testing.assert_allclose(straight[:, 0], drawn["goal_param"][: 60 - 25], atol=1e-4)


def test_path_distance_goal_on_straight_arc_and_stop(ds: Dataset) -> None:
    ix = _index(ds, goal="path-distance", goal_lookahead_m=(2.0, 2.0))
    np.testing.assert_allclose(_goal_at(ix, _offset(ix, "a_straight"), 8), [2.0, 0.0], atol=1e-4)
    # Arc of radius 2 m: 2 m of path turns 1 rad; chord 4 sin(0.5), bearing 0.5 rad.
    g = _goal_at(ix, _offset(ix, "b_arc"), 8)
    np.testing.assert_allclose(g, [4 * math.sin(0.5), 0.5], atol=2e-3)
    # Stop: from t = 28 only 0.5 m of path remain (30 driven steps end at 7.5 m): the last pose, counted.
    g = _goal_at(ix, _offset(ix, "c_stop"), 28)
    np.testing.assert_allclose(g, [0.5, 0.0], atol=1e-4)
    assert ix.report.goal_short == int(np.sum(np.arange(5, 40) >= 23))  # windows with < 2 m of path left


def test_paper_and_reference_goals_are_odometry_steps_ahead(ds: Dataset) -> None:
    ix = _index(ds, goal="paper")
    np.testing.assert_allclose(_goal_at(ix, _offset(ix, "a_straight"), 8), [5.0, 0.0], atol=1e-4)
    np.testing.assert_allclose(_goal_at(ix, _offset(ix, "c_stop"), 20), [2.5, 0.0], atol=1e-4)  # stops at step 30
    g = _goal_at(ix, _offset(ix, "b_arc"), 8)  # 20 steps on the 2 m circle: 2.5 rad
    np.testing.assert_allclose(g, [4 * math.sin(1.25), 1.25], atol=1e-4)
    ref = _index(ds, goal="reference", goal_horizon=(11, 20))
    b = ref.batch(np.arange(len(ref)), np.random.default_rng(1), images=False)
    h = b["goal_param"]
    assert 11 <= h.min() < h.max() <= 20
    straight = b["goal"][: 60 - 25]
    np.testing.assert_allclose(straight[:, 0], h[: 60 - 25] * 0.25, atol=1e-4)  # raw polar metres, not normalized


def test_auto_reads_a_dataset_without_plans_as_paper_and_planner_refuses_it(tmp_path: Path) -> None:
    ones = np.ones(N)
    old = _write(tmp_path / "old", {"x": (ones, np.zeros(N), None)})
    assert _index(old).goal_definition == "paper"
    with pytest.raises(DatasetError, match="planner"):
        _index(old, goal="planner")
    assert _index(old, goal="path-distance").goal_definition == "path-distance"


# ---- the planner plans on the static map only ---------------------------------------------------


def test_planner_ignores_pedestrians_and_unmapped_obstacles() -> None:
    from training.world.env import World
    from training.world.local_goal import plan_point, route_planner

    world = World()
    for seed in range(20, 60):
        world.reset(seed)
        if len(world.layout.unmapped_cylinders):
            break
    u = world.layout.unmapped_cylinders[0]
    episode = world.episode
    i = next(k for k, r in enumerate(episode.routes) if np.min(np.hypot(*(r - u[:2]).T)) < u[2] + 0.4)
    start = episode.routes[i][0]
    goal = episode.goals[i]
    pose = np.array([start[0], start[1], 0.0])
    before = plan_point(world, pose, goal, 8.0)
    world.crowd.pos[:] = u[:2] + np.array([0.6, 0.0])  # everyone stands on the route
    assert np.array_equal(plan_point(world, pose, goal, 8.0), before)
    assert np.array_equal(before, plan_point(world.layout.planner_map, pose, goal, 8.0))
    # The planner's route runs through the unmapped obstacle; a planner that saw it would go round.
    line = route_planner(world).polyline(start, goal)
    assert float(world.layout.static.sdf(line).min()) < 0.1
    seeing = route_planner(world.layout.static).polyline(start, goal)
    assert float(world.layout.static.sdf(seeing).min()) > world.limits.radius


def test_visible_point_pulls_a_corner_cutting_plan_point_back_to_a_clear_chord() -> None:
    """A wall across the way: the route rounds its end, and the straight line to the point 6 m along it passes
    within the robot's radius of the wall's end; the visible point is the farthest route point whose chord clears
    the wall by the robot's radius + margin. With nothing in the way the two are the same point."""
    from training.world.local_goal import ROUTE_STEP_M, RoutePlanner, resample, route_planner
    from training.world.scene import StaticMap

    wall = np.array([[-0.5, 3.0, 2.5, 0.2, 1.0, 0.0]])  # x in [-3, 2], y in [2.8, 3.2]
    smap = StaticMap(np.zeros((0, 4)), wall, 12.0)
    planner = RoutePlanner(smap)
    start, far = np.array([0.0, 0.0]), np.array([0.0, 6.0])
    margin, lookahead = 0.1, 6.0
    plan = planner.plan_point(start, far, lookahead)
    seen = planner.visible_point(start, far, lookahead, margin)

    def chord_clearance(p: np.ndarray) -> float:
        t = np.linspace(0.0, 1.0, 401)[:, None]
        return float(smap.sdf(start + t * (p - start)).min())

    assert chord_clearance(plan) < planner.radius  # a robot on the plain point's chord grazes the wall's end
    assert chord_clearance(seen) >= planner.radius + margin - 0.02  # (the check samples chords every 0.1 m)
    # The visible point is a route sample short of the plain one, and one sample farther is not clear.
    line = planner.polyline(start, far)
    arclengths = np.arange(lookahead, 0.0, -ROUTE_STEP_M)
    k = int(np.argmin(np.hypot(*(resample(line, arclengths) - seen).T)))
    assert np.allclose(resample(line, arclengths[k : k + 1])[0], seen)
    assert 1.0 < arclengths[k] < lookahead - 0.5
    farther = resample(line, arclengths[k : k + 1] + ROUTE_STEP_M)[0]
    assert chord_clearance(farther) < planner.radius + margin
    # Nothing in the way: the same point as plan_point.
    empty = route_planner(StaticMap(np.zeros((0, 4)), np.zeros((0, 6)), 12.0))
    assert np.allclose(empty.visible_point(start, far, 4.0, margin), empty.plan_point(start, far, 4.0))


# ---- contract: the goal definition travels; version 1 reads as paper ---------------------------------


def test_contract_records_the_goal_and_reads_version_1_as_paper() -> None:
    c = Contract(goal=GoalSpec(definition="planner", lookahead_m=5.0, lookahead_range_m=(3.0, 8.0)))
    back = Contract.from_metadata(c.to_metadata())
    assert back == c and back.version == 2 and back.goal.definition == "planner"
    v1 = c.to_dict()
    v1["version"] = 1
    for k in ("definition", "lookahead_m", "lookahead_range_m", "normalization"):
        del v1["goal"][k]
    old = Contract.from_dict(v1)
    assert old.goal.definition == "paper" and old.goal.normalization == "none" and old.version == 1
    with pytest.raises(ContractError, match="goal.definition"):
        GoalSpec(definition="somewhere")
    with pytest.raises(ContractError, match="lookahead"):
        GoalSpec(lookahead_m=9.0, lookahead_range_m=(3.0, 8.0))


def test_a_real_version_1_artifacts_metadata_reads_as_paper() -> None:
    # Recorded from the tiny artifact as committed before its regeneration (contract version 1, no goal
    # definition): artifacts of that age are on robots and must keep loading with their old meaning.
    recorded = Path(__file__).resolve().parents[1] / "artifacts" / "contract-v1-metadata.json"
    meta = json.loads(recorded.read_text())["metadata"]
    assert json.loads(meta["vanp.contract.version"]) == 1
    assert "vanp.contract.goal.definition" not in meta
    contract = Contract.from_metadata(meta)
    assert contract.goal.definition == "paper" and contract.goal.normalization == "none"


def test_the_committed_tiny_artifact_names_its_goal() -> None:
    import onnx

    root = Path(__file__).resolve().parents[1] / "artifacts" / "tiny"
    meta = {p.key: p.value for p in onnx.load(str(root / "policy.onnx"), load_external_data=False).metadata_props}
    contract = Contract.from_metadata(meta)
    assert json.loads(meta["vanp.contract.version"]) == contract.version >= 2
    assert json.loads(meta["vanp.contract.goal.definition"]) == contract.goal.definition


def test_reference_goal_is_normalized_inside_the_model() -> None:
    import torch

    from export.contract import InputSpec
    from training.models import EncoderConfig, PolicyConfig, PolicyModel

    enc = EncoderConfig(backbone="small", small_width=8, embed_dim=16, n_layers=1, n_heads=2, ff_dim=16)
    torch.manual_seed(0)
    unit = PolicyModel(PolicyConfig(encoder=enc, use_images=False, goal_normalization="unit"), InputSpec()).eval()
    plain = PolicyModel(PolicyConfig(encoder=enc, use_images=False), InputSpec()).eval()
    frames = torch.zeros((2, 6, 98, 126, 3), dtype=torch.uint8)
    goal = torch.tensor([[2.0, 0.3], [4.0, 0.6]])  # the same direction in (r, θ) space, twice as long
    with torch.no_grad():
        a, b = unit(frames, goal)
        c, d = plain(frames, goal)
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)  # sees only the unit vector: polar in, unit inside
    assert not torch.allclose(c, d)


def test_a_version_1_contract_survives_metadata_round_trips() -> None:
    v1 = Contract().to_dict()
    v1["version"] = 1
    old = Contract.from_dict(v1)  # what the service shows on /metadata for an old artifact ...
    assert Contract.from_dict(old.to_dict()) == old  # ... reads back the same
    v1["goal"]["definition"] = "planner"
    with pytest.raises(ContractError, match="version 1"):
        Contract.from_dict(v1)


# ---- the line-of-sight goal in training (data.goal_chord_margin_m) -----------------------------------


def test_line_of_sight_training_goal_is_the_drive_harness_visible_point(world_dataset: Path) -> None:
    """Training's ``goal_chord_margin_m`` goal, read off the logged route and the rebuilt planner map, is the point
    ``vanp-eval drive --goal-chord-margin`` hands a robot in the same state; some windows' goals move, the rest
    equal the plain planner point."""
    from training.evaluation.drive.goals import planner_local_goal
    from training.world.env import World
    from training.world.layouts import trajectory_layout, world_config_of

    data = Dataset.open(world_dataset)
    spec = ActionSpec()
    plain = WindowIndex(data, "train", WindowConfig(goal="planner", goal_lookahead_m=(4.0, 4.0)), spec)
    seen = WindowIndex(data, "train", WindowConfig(goal="planner", goal_lookahead_m=(4.0, 4.0),
                                                   goal_chord_margin_m=0.1), spec, cache=plain.cache)
    g_plain, g_seen = plain._goal(plain.centers, None)[0], seen._goal(seen.centers, None)[0]
    moved = np.abs(g_plain - g_seen).max(axis=1) > 1e-4
    assert 0 < moved.sum() < len(moved)
    world = World(world_config_of(data))
    checked = agree = 0
    for tid in data.split_ids("train"):
        _, gt = trajectory_layout(world, data, tid, "test")
        traj, o = data.trajectory(tid), seen.cache.offsets[tid]
        visible = planner_local_goal(world, 4.0, 0.1)
        for pos in np.flatnonzero((seen.centers >= o) & (seen.centers < o + len(gt))):
            k = int(seen.centers[pos] - o)
            fx, fy = traj.far_goal[k]  # robot frame at k -> world
            c, s = np.cos(gt[k, 2]), np.sin(gt[k, 2])
            far = np.array([gt[k, 0] + c * fx - s * fy, gt[k, 1] + s * fx + c * fy])
            checked += 1
            agree += int(np.abs(visible(gt[k], far) - g_seen[pos]).max() < 1e-3)
    # Chords are checked at points spaced by their own length's rule on either side (<= 0.1 m apart): a chord
    # grazing the margin within that spacing may be judged differently; nearly all agree.
    assert checked == len(seen.centers) and agree >= 0.98 * checked, (agree, checked)


def test_line_of_sight_goal_is_refused_where_it_cannot_be_made(ds: Dataset) -> None:
    """No world to rebuild (a dataset with routes but no world seeds), a goal that is not the planner's, a negative
    margin: each refused, naming the option."""
    from training.downstream.config import DataConfig
    from training.errors import ConfigError

    with pytest.raises(DatasetError, match="goal_chord_margin_m"):
        _index(ds, goal="planner", goal_chord_margin_m=0.1)
    with pytest.raises(DatasetError, match="goal_chord_margin_m"):
        WindowConfig(goal="paper", goal_chord_margin_m=0.1)
    with pytest.raises(DatasetError, match="goal_chord_margin_m"):
        WindowConfig(goal="planner", goal_chord_margin_m=-0.1)
    with pytest.raises(ConfigError, match="data.goal_chord_margin_m"):
        DataConfig(goal_chord_margin_m=-1.0)
    with pytest.raises(ConfigError, match="data.goal_chord_margin_m"):
        DataConfig(goal="path-distance", goal_chord_margin_m=0.1)


def test_contract_carries_the_chord_margin_only_when_set() -> None:
    """A model trained on the line-of-sight goal says so in its contract (robots must send that point); one trained
    without writes no such field, so its metadata reads as before; a bad value is refused."""
    plain = Contract(goal=GoalSpec(definition="planner"))
    assert "chord_margin_m" not in plain.to_dict()["goal"]
    assert Contract.from_metadata(plain.to_metadata()).goal.chord_margin_m is None
    seen = Contract(goal=GoalSpec(definition="planner", chord_margin_m=0.1))
    assert Contract.from_metadata(seen.to_metadata()).goal.chord_margin_m == 0.1
    with pytest.raises(ContractError, match="chord_margin_m"):
        GoalSpec(definition="paper", chord_margin_m=0.1)
    with pytest.raises(ContractError, match="chord_margin_m"):
        GoalSpec(definition="planner", chord_margin_m=-0.5)
    tampered = seen.to_dict()
    tampered["goal"]["chord_margin_m"] = "wide"
    with pytest.raises(ContractError, match="chord_margin_m"):
        Contract.from_dict(tampered)
