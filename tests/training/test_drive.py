"""``vanp-eval drive``: closed-loop runs through a real Zenoh node and a real HTTP server, goal bookkeeping.

The served runs use the committed tiny artifact (``tests/artifacts/tiny``, a toy: what it does with the
world does not matter, only that every path gives it the same inputs and carries its answers back).
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

import numpy as np
import pytest

from tests.fixtures_export import COMMITTED_TINY

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
# These tests render with MuJoCo's EGL context; a process that imports torch._dynamo *after* one segfaults
# (in libc; AdamW's constructor imports it). Importing it at collection keeps later training tests safe.
with contextlib.suppress(ImportError):
    import torch._dynamo  # noqa: F401

from training.evaluation.drive.drivers import DriverStats, Frame, Plan, PursuitDriver, pursuit_command  # noqa: E402
from training.evaluation.drive.goals import (  # noqa: E402
    CENSORED,
    REACHED,
    TIMEOUT,
    GoalRecord,
    Reference,
    expert_reference,
)  # fmt: skip
from training.evaluation.drive.harness import DriveConfig, SlotSampler, drive, reference_log  # noqa: E402
from training.evaluation.drive.metrics import aggregate, contact_table, mean_ci, world_metrics  # noqa: E402
from training.evaluation.privileged import N_PEDS, N_RAYS, PED_FIELDS  # noqa: E402
from training.world.env import World  # noqa: E402
from training.world.robot import RobotLimits  # noqa: E402
from training.world.scene import WorldConfig  # noqa: E402

SEED = 900_000  # world 0 of the held-out evaluation seed 9
EMPTY = WorldConfig(n_cylinders=(0, 0), n_boxes=(0, 0), n_pedestrians=(0, 0), n_far_goals=0,
                    unmapped_per_route=(0, 0))  # an empty arena: hand-built situations only


# ---- hand-built situations ------------------------------------------------------------------------


class Scripted:
    """No vision; answers every slot with a constant command (or ``plan_of(slot)``)."""

    vision = False
    all_frames = False

    def __init__(self, v: float = 1.0, w: float = 0.0, plan_of=None) -> None:  # noqa: ANN001
        self.v, self.w, self.plan_of, self.name = v, w, plan_of, "scripted"
        self.stats = DriverStats()

    def start(self, run_id: str) -> None:
        self.stats = DriverStats()

    def frame(self, frame: Frame) -> Plan | None:
        if frame.slot is None:
            return None
        self.stats.slots += 1
        if self.plan_of is not None:
            return self.plan_of(frame.slot)
        return Plan(np.full(20, self.v), np.full(20, self.w), 0.25, np.zeros((20, 3)))

    def close(self) -> None:
        pass


def hand_reference(seed: int, goals: list[tuple[np.ndarray, float]], config: WorldConfig = EMPTY) -> Reference:
    """A reference whose expert 'reached' each goal in the given seconds."""
    recs, t = [], 0.0
    for i, (xy, seconds) in enumerate(goals):
        recs.append(GoalRecord(i, np.asarray(xy, float), t, np.zeros(2), t + seconds, REACHED, path_m=seconds))
        t += seconds
    return Reference(seed, recs, np.zeros((1, 3)), np.zeros(0, bool), np.zeros((1, 0, 2)), np.zeros(0))


def start_pose(seed: int, config: WorldConfig = EMPTY) -> np.ndarray:
    w = World(config)
    w.reset(seed)
    return w.gt_pose


def ahead(pose: np.ndarray, d: float) -> np.ndarray:
    return pose[:2] + d * np.array([np.cos(pose[2]), np.sin(pose[2])])


def test_goal_reached_then_wall_collision_then_timeout() -> None:
    """Straight ahead: the 2 m goal is reached, then the robot presses into the arena wall (one contact event,
    many contact ticks) and the goal behind it times out at 3x the expert's time."""
    pose = start_pose(SEED)
    behind = ahead(pose, -1.0)
    ref = hand_reference(SEED, [(ahead(pose, 2.0), 3.0), (behind, 4.0), (behind, 4.0)])
    log = drive(SEED, Scripted(1.0, 0.0), ref, DriveConfig(seconds=60.0, world=EMPTY))
    first, second = log.goals[0], log.goals[1]
    assert first.outcome == REACHED and first.collisions == 0
    assert 1.3 < first.path_m < 2.3
    assert second.outcome == TIMEOUT
    assert second.seconds == pytest.approx(12.0, abs=0.26)  # 3 x 4 s
    assert second.collisions == 1 and second.contact_ticks > 5  # one event: pressed against the wall
    assert log.goals[2].outcome == TIMEOUT
    m = world_metrics(log, None)
    assert m["success"] == pytest.approx(1 / 3) and m["collision_goals"] > 0 and m["collisions_per_100m"] > 0
    # The third goal starts against the wall and spends all its ticks pressed there: a stall. The second
    # drove most of its time and touched the wall for its last seconds only: a failure, not a stall.
    third = log.goals[2]
    assert third.contact_ticks == pytest.approx(third.seconds * 4, abs=1) and second.contact_ticks < second.seconds * 2
    assert m["stalled_goals"] == pytest.approx(1 / 3)
    # What was touched: the wall, on every contact tick; the stall is counted for it.
    assert second.contact_by == {"wall": second.contact_ticks} and third.contact_by == {"wall": third.contact_ticks}
    assert m["stalled_by"] == {"wall": 1, "mapped": 0, "unmapped": 0, "pedestrian": 0}
    assert m["contact_by"]["wall"] == first.contact_ticks + second.contact_ticks + third.contact_ticks
    # ... and tick by tick, for the top-down picture's marks.
    assert len(log.contact_kind) == len(log.contact)
    assert {k for k, c in zip(log.contact_kind, log.contact, strict=True) if c} == {"wall"}
    assert all(k is None for k, c in zip(log.contact_kind, log.contact, strict=True) if not c)


def test_stop_on_collision_and_censoring() -> None:
    pose = start_pose(SEED)
    behind = ahead(pose, -1.0)
    ref = hand_reference(SEED, [(behind, 100.0), (behind, 100.0)])
    log = drive(SEED, Scripted(1.0, 0.0), ref, DriveConfig(seconds=60.0, stop_on_collision=True, world=EMPTY))
    assert [g.outcome for g in log.goals] == ["collision", "collision"]  # the second one starts against the wall
    assert log.goals[0].contact_ticks == 1
    log = drive(SEED, Scripted(1.0, 0.0), ref, DriveConfig(seconds=20.0, world=EMPTY))
    assert [g.outcome for g in log.goals] == [CENSORED]  # the run ended first: not scored
    assert world_metrics(log, None)["goals"] == 0


def test_latency_executes_the_answer_late_at_its_elapsed_step() -> None:
    """With 100 ms latency, the previous plan's step-1 command holds for two 50 ms substeps after each slot's
    frame, then the new plan starts at its step 0 (the elapsed time within it)."""
    pose = start_pose(SEED)

    def plan_of(slot: int) -> Plan:  # step i of slot k's plan turns at (k + i / 100) rad/s
        w = (slot + np.arange(20) / 100.0) * 1e-3
        return Plan(np.full(20, 0.2), w, 0.25, np.zeros((20, 3)))

    world_ref = hand_reference(SEED, [(ahead(pose, -3.0), 100.0)])
    cfg = DriveConfig(seconds=3.0, latency_s=0.1, camera_hz=20.0, world=EMPTY)  # frames on the slot grid: slot k at substep 5k
    world = drive(SEED, Scripted(plan_of=plan_of), world_ref, cfg)
    assert world.slots == 12
    # Re-run to read the per-substep commands the robot got (World.log.cmd is the command in force).
    w = World(EMPTY)
    w.reset(SEED)
    from training.evaluation.drive import harness

    seen: list[tuple[float, float]] = []
    orig = harness.World

    class Spy(orig):  # type: ignore[misc, valid-type]
        def step_with(self, controller):  # noqa: ANN001, ANN202
            info = super().step_with(controller)
            seen.extend(self.log.cmd[-5:])
            return info

    harness.World = Spy
    try:
        drive(SEED, Scripted(plan_of=plan_of), world_ref, cfg)
    finally:
        harness.World = orig
    w_cmd = np.asarray([c[1] for c in seen]) * 1e3  # (substeps,)
    k = 4  # slot 4's frame is at substep 20
    assert w_cmd[20] == pytest.approx(k - 1 + 0.01) and w_cmd[21] == pytest.approx(k - 1 + 0.01)
    assert w_cmd[22] == pytest.approx(k + 0.0)
    assert w_cmd[0] == 0.0 and w_cmd[1] == 0.0  # nothing in force before the first answer


def test_slot_sampler_takes_the_first_frame_of_each_quarter_second() -> None:
    s = SlotSampler()
    got = [s.claim(0.1 * i) for i in range(11)]  # a 10 Hz camera
    assert got == [0, None, None, 1, None, 2, None, None, 3, None, 4]


def test_pursuit_turns_on_the_spot_behind_and_respects_limits() -> None:
    lim = RobotLimits()
    v, w = pursuit_command(np.array([2.0, 2.5]), lim)
    assert v == 0.0 and w == pytest.approx(lim.w_max)
    v, w = pursuit_command(np.array([1.5, 0.6]), lim)
    assert abs(w) <= lim.w_max + 1e-9 and 0 < v <= lim.v_max
    assert pursuit_command(np.array([3.0, 0.0]), lim) == (lim.v_max, 0.0)


def test_expert_reference_and_pursuit_on_the_same_goals() -> None:
    legacy = WorldConfig.legacy()  # no unmapped obstacles: pursuit on the planner's route arrives cleanly
    ref = expert_reference(SEED, 30.0, legacy)
    assert ref.finished() and all(g.outcome in (REACHED, "failed") for g in ref.finished())
    log = drive(SEED, PursuitDriver(), ref, DriveConfig(seconds=20.0, lookahead_m=1.5, world=legacy))
    expert = reference_log(ref, 20.0)
    m = world_metrics(log, expert)
    assert m["goals"] >= 1 and m["success"] == 1.0
    assert 0.5 < m["time_vs_expert"] < 2.0 and 0.8 < m["path_vs_expert"] < 1.5


def test_mean_ci() -> None:
    assert mean_ci([1.0, 1.0, 1.0]) == {"mean": 1.0, "lo": 1.0, "hi": 1.0, "n": 3}
    ci = mean_ci([0.0, 1.0, float("nan"), 0.5])
    assert ci["n"] == 3 and ci["lo"] < 0.5 < ci["hi"]
    clipped = mean_ci([0.0, 1.0, 0.5], bounds=(0.0, 1.0))
    assert clipped["lo"] == 0.0 and clipped["hi"] == 1.0 and clipped["mean"] == 0.5


# ---- served: a real Zenoh node and a real HTTP server on loopback ----------------------------------


@pytest.fixture(scope="module")
def services(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201
    pytest.importorskip("zenoh")
    from training.evaluation.drive.transports import start_http_server, start_zenoh_node

    logs = tmp_path_factory.mktemp("drive-services")
    node = start_zenoh_node(COMMITTED_TINY, logs / "zenoh.log")
    try:
        http = start_http_server(COMMITTED_TINY, logs / "http.log")
    except Exception:
        node.stop()
        raise
    yield node, http
    node.stop()
    http.stop()


def test_zenoh_twice_identical_and_http_agrees_over_40_ticks(services) -> None:  # noqa: ANN001
    from service.client import HttpClient
    from training.evaluation.drive.transports import HttpDriver, ZenohDriver, read_contract

    node, http = services
    contract = read_contract(COMMITTED_TINY)
    ref = expert_reference(SEED, 20.0)
    cfg = DriveConfig(seconds=11.5)  # 46 slots: 41 answered once the 6-slot window is full
    runs = []
    for _ in range(2):
        z = ZenohDriver(node.address, contract, name="tiny", timeout_s=20.0)
        try:
            runs.append(drive(SEED, z, ref, cfg))
        finally:
            z.close()
    a, b = runs
    assert a.missed == 0 and a.stale == 0 and len(a.commands) >= 40
    assert a.commands == b.commands  # same world, same path: identical commands
    # The same frames and goals, replayed through HTTP, give the same answers.
    obs = {slot: (jpeg, goal) for slot, jpeg, goal in a.observations}
    n = contract.input.n_frames
    with HttpClient(http.address) as client:
        for slot, answer in a.answers[:40]:
            jpegs = [obs[s][0] for s in range(slot - n + 1, slot + 1)]
            goal = obs[slot][1]
            traj = client.predict(jpegs, (float(goal[0]), float(goal[1])))
            np.testing.assert_allclose(np.stack([traj.linear, traj.angular], -1), answer, atol=1e-4)
    # And closed loop over HTTP drives the same path.
    h = HttpDriver(http.address, contract, name="tiny")
    try:
        c = drive(SEED, h, ref, cfg)
    finally:
        h.close()
    assert c.missed == 0
    np.testing.assert_allclose(np.asarray([x[1:] for x in c.commands]), np.asarray([x[1:] for x in a.commands]),
                               atol=1e-4)


def test_cli_bad_arguments_exit_2_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from training.cli import evaluate

    for argv in (["--worlds", "0", "--baselines", "expert"], ["--model", str(tmp_path / "nope")],
                 ["--camera-hz", "7", "--baselines", "pursuit"], ["--baselines", "bogus"],
                 ["--goal-chord-margin", "-0.1", "--baselines", "pursuit"],
                 ["--goal-chord-margin", "far", "--baselines", "pursuit"]):
        assert evaluate(["drive", *argv, "--out", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("vanp-eval drive: error:")
    with pytest.raises(SystemExit) as exc:  # argparse's own refusals: one line too
        evaluate(["drive", "--via", "carrier-pigeon"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--via" in err[0]
    with pytest.raises(SystemExit) as exc:
        evaluate(["drive", "--blocked-turn", "maybe", "--baselines", "pursuit"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--blocked-turn" in err[0]


def test_cli_blocked_turn_off_is_the_old_collision_response_and_is_recorded(tmp_path: Path) -> None:
    """``--blocked-turn off`` reproduces the tables measured before the collision response changed: pursuit pressed
    against what it ran into can no longer turn off it, so it drives differently, and drive.json says which ran."""
    import json

    from training.cli import evaluate

    reports = {}
    for flag in ("on", "off"):
        out = tmp_path / flag
        assert evaluate(["drive", "--baselines", "pursuit", "--worlds", "1", "--minutes", "0.5", "--pictures", "0",
                         "--blocked-turn", flag, "--out", str(out)]) == 0
        reports[flag] = json.loads((out / "drive.json").read_text())
    assert reports["on"]["config"]["blocked_turn"] is True and reports["off"]["config"]["blocked_turn"] is False
    paths = {f: r["drivers"]["pursuit-1.5m"]["goals"] for f, r in reports.items()}
    assert paths["on"] != paths["off"]  # the response reached the world


def test_cli_goal_chord_margin_reaches_the_drivers_and_is_recorded(tmp_path: Path) -> None:
    """``--goal-chord-margin`` as a user runs it: pursuit aims at another point (its paths change), drive.json and
    drive.md say which local goal ran, and drive.md says what the contacts were with."""
    import json

    from training.cli import evaluate

    reports = {}
    for margin in (None, "0.1"):
        out = tmp_path / str(margin)
        flag = [] if margin is None else ["--goal-chord-margin", margin]
        assert evaluate(["drive", "--baselines", "pursuit", "--pursuit-lookahead-m", "4", "--worlds", "1", "--minutes",
                         "1", "--pictures", "0", *flag, "--out", str(out)]) == 0
        reports[margin] = (json.loads((out / "drive.json").read_text()), (out / "drive.md").read_text())
    (plain, plain_md), (chord, chord_md) = reports[None], reports["0.1"]
    assert plain["config"]["goal_chord_margin_m"] == {"pursuit-4m": None}  # default 'model': a baseline's is plain
    assert chord["config"]["goal_chord_margin_m"] == {"pursuit-4m": 0.1}
    assert "pulled back to a chord clear of the map: pursuit-4m 0.1 m" in chord_md and "pulled back" not in plain_md
    assert plain["drivers"]["pursuit-4m"]["goals"] != chord["drivers"]["pursuit-4m"]["goals"]
    assert "What the drivers touched" in plain_md  # pursuit at 4 m grazes this world's obstacles


def test_cli_end_to_end_inproc(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from training.cli import evaluate

    out = tmp_path / "drive"
    rc = evaluate(["drive", "--model", str(COMMITTED_TINY), "--worlds", "1", "--minutes", "0.15", "--via", "inproc",
                   "--pictures", "1", "--out", str(out)])
    assert rc == 0
    import json

    report = json.loads((out / "drive.json").read_text())
    assert set(report["drivers"]) == {"expert", "pursuit-1.5m", "tiny"}
    assert report["drivers"]["expert"]["aggregate"]["worlds"] == 1
    assert report["config"]["world"] == "default" and report["config"]["blocked_turn"] is True
    # The committed artifact's contract names no chord margin: under the default 'model', the plain point for all.
    assert report["config"]["goal_chord_margin"] == "model"
    assert report["config"]["goal_chord_margin_m"] == {"pursuit-1.5m": None, "tiny": None}
    assert (out / "tiny" / "world900000.png").is_file() and (out / "tiny" / "world900000.gif").is_file()
    assert (out / "expert" / "world900000.png").is_file()
    assert "| expert" in (out / "drive.md").read_text()


# ---- DAgger ------------------------------------------------------------------------------------------


def test_dagger_labels_are_the_experts_command_in_each_visited_state() -> None:
    """A deliberately bad policy (it circles) drives; every visited state is labelled with what the expert,
    called directly on that state, commands — not with the policy's command, nor the expert's own run's."""
    from training.evaluation.drive.dagger import dagger_run
    from training.world.expert import Expert
    from training.world.run import run_world

    ticks = 30
    run, stats = dagger_run(SEED, ticks, Scripted(0.3, 0.8), beta=0.0)
    assert stats["policy_ticks"] == ticks
    np.testing.assert_allclose(stats["executed"], np.tile([0.3, 0.8], (ticks, 1)))
    world = World()
    world.reset(SEED)
    expert = Expert.for_world(world)
    for k in range(ticks):
        np.testing.assert_allclose(world.gt_pose, run.gt[k])  # the state the bad policy drove into
        assert expert.act() == pytest.approx(tuple(run.cmd[k]))  # the expert's command there
        world.step(*stats["executed"][k])
    assert np.abs(run.cmd[:, 1] - 0.8).max() > 0.3  # the labels correct the policy
    own = run_world(SEED, ticks, render=False)
    assert np.abs(own.gt[-1, :2] - run.gt[-1, :2]).max() > 0.5  # states the expert alone never visits
    mixed, mstats = dagger_run(SEED, ticks, Scripted(0.3, 0.8), beta=0.5)
    assert 0 < mstats["policy_ticks"] < ticks


def test_dagger_runs_log_the_planner_route_as_expert_runs_do() -> None:
    """The default model trains on the ``planner`` goal, read off each tick's logged route: a DAgger run must
    log it exactly as ``run_world`` does (with beta = 1 the expert drives every tick: the same run)."""
    from training.evaluation.drive.dagger import dagger_run
    from training.world.run import run_world

    ticks = 12
    run, _ = dagger_run(SEED, ticks, Scripted(0.3, 0.8), beta=1.0)
    own = run_world(SEED, ticks, render=False)
    assert run.route is not None and run.far_goal is not None and run.plan is not None
    np.testing.assert_allclose(run.gt, own.gt)
    np.testing.assert_allclose(run.route, own.route)
    np.testing.assert_allclose(run.far_goal, own.far_goal)
    np.testing.assert_allclose(run.plan, own.plan)
    bad, _ = dagger_run(SEED, ticks, Scripted(0.3, 0.8), beta=0.0)
    assert bad.route is not None and bad.route.shape == own.route.shape
    assert np.abs(bad.route - own.route).max() > 0.1  # the route from where the bad policy took the robot


def test_dagger_hands_a_line_of_sight_trained_policy_the_line_of_sight_goal() -> None:
    """A policy trained with ``data.goal_chord_margin_m`` is driven, in its DAgger round, with the goal it was trained
    on: at every tick the goal it is given is the harness's visible point (``planner_local_goal`` with the margin),
    which differs from the plain plan point where the chord to it cuts a mapped obstacle."""
    from training.evaluation.drive.dagger import dagger_run
    from training.evaluation.drive.goals import planner_local_goal

    class Recording(Scripted):
        def __init__(self) -> None:
            super().__init__(0.8, 0.0)  # straight ahead: in this world, past a mapped obstacle's corner
            self.goals: list[np.ndarray] = []

        def frame(self, frame: Frame) -> Plan | None:
            self.goals.append(np.asarray(frame.goal, np.float64))
            return super().frame(frame)

    ticks, seed = 40, SEED + 2
    seen, plain = Recording(), Recording()
    run, _ = dagger_run(seed, ticks, seen, beta=0.0, chord_margin_m=0.1)
    dagger_run(seed, ticks, plain, beta=0.0)
    world = World()
    world.reset(seed)
    visible, plan = planner_local_goal(world, 4.0, 0.1), planner_local_goal(world, 4.0)
    far = run.far_goal  # (T, 2) world frame, as the expert held it at each tick
    assert far is not None
    want = np.asarray([visible(run.gt[k], far[k]) for k in range(ticks)])
    np.testing.assert_allclose(np.asarray(seen.goals), want, atol=1e-5)
    np.testing.assert_allclose(np.asarray(plain.goals), [plan(run.gt[k], far[k]) for k in range(ticks)], atol=1e-5)
    assert (np.abs(np.asarray(seen.goals) - np.asarray(plain.goals)).max(axis=1) > 1e-3).any()


def test_a_policy_trained_on_the_line_of_sight_goal_is_driven_with_it(three_worlds: Path, tmp_path: Path) -> None:
    """``data.goal_chord_margin_m`` travels from training to driving: the checkpoint's contract records it, and
    ``vanp-eval drive`` (default ``--goal-chord-margin model``) drives that model with it, recorded per driver;
    ``off`` drives it with the plain point."""
    import json

    from training.cli import evaluate, train
    from training.policy_checkpoint import load_policy

    runs = tmp_path / "runs"
    assert train(["downstream", "--config", "training/configs/downstream-goal-only.yaml", f"data.root={three_worlds}",
                  "data.goal=planner", "data.goal_chord_margin_m=0.1", "data.curate=false", "optim.epochs=1",
                  "optim.batch_size=4", f"run.runs_dir={runs}", "run.name=los"]) == 0
    ckpt = runs / "los" / "checkpoints" / "policy.safetensors"
    assert load_policy(ckpt)[1].goal.chord_margin_m == 0.1
    margins = {}
    for flag in ("model", "off"):
        out = tmp_path / flag
        assert evaluate(["drive", "--model", str(ckpt), "--label", "los", "--baselines", "pursuit", "--worlds", "1",
                         "--minutes", "0.1", "--pictures", "0", "--gifs", "0", "--goal-chord-margin", flag,
                         "--out", str(out)]) == 0
        margins[flag] = json.loads((out / "drive.json").read_text())["config"]["goal_chord_margin_m"]
    assert margins == {"model": {"pursuit-1.5m": None, "los": 0.1}, "off": {"pursuit-1.5m": None, "los": None}}


def test_dagger_synth_writes_a_dataset(tmp_path: Path) -> None:
    import argparse

    from training.dataset.format import Dataset
    from training.world.cli import run as synth_run

    args = argparse.Namespace(out=tmp_path / "d", worlds=1, ticks=26, seed=4, bags=None, workers=1, segmentation=False,
                              no_progress=True, policy=str(COMMITTED_TINY), beta=0.25)
    assert synth_run(args) == 0
    ds = Dataset.open(tmp_path / "d")
    assert len(ds.ids) == 1
    assert ds.manifest.provenance["dagger"]["beta"] == 0.25
    assert ds.trajectory(ds.ids[0]).route is not None  # trainable with data.goal=planner (the default model's)


def test_dagger_aggregate_adds_train_worlds_and_keeps_held_out_splits(tmp_path: Path) -> None:
    from tests.synthetic import make_dataset
    from training.dataset.format import Dataset
    from training.evaluation.drive.dagger import aggregate_dagger

    base = make_dataset(tmp_path / "base", n_traj=6, length=30, seed=0)
    before = Dataset.open(base)
    aggregate_dagger(base, tmp_path / "agg", str(COMMITTED_TINY), beta=0.5, worlds=1, ticks=26, seed=7, tag="dagger1")
    after = Dataset.open(tmp_path / "agg")
    assert after.splits["val"] == before.splits["val"] and after.splits["test"] == before.splits["test"]
    assert set(after.splits["train"]) - set(before.splits["train"]) == {"dagger1-world00000"}
    assert len(after.trajectory("dagger1-world00000")) == 26
    assert after.manifest.provenance["dagger_rounds"][0]["beta"] == 0.5


# ---- vision must matter: an obstacle the planner's map does not have ----------------------------------


def unmapped_wall(distance: float = 3.5):  # noqa: ANN201
    """A scenario: a 3 m wide box across the robot's heading, ``distance`` ahead, missing from the planner's map."""
    from training.world.scene import StaticMap

    def edit(world: World) -> None:
        lay, pose = world.layout, world.gt_pose
        mid = ahead(pose, distance)
        box = np.array([[mid[0], mid[1], 0.25, 1.5, 1.0, pose[2]]])  # half-x along the heading, half-y across it
        lay.planner_map = lay.static  # what the robot's global planner knows: no box
        lay.boxes = np.vstack([lay.boxes, box])
        lay.static = StaticMap(lay.cylinders, lay.boxes, lay.config.arena_half)  # what the robot bumps into
        world.crowd.static = lay.static

    return edit


def test_pursuit_hits_an_unmapped_obstacle_across_its_route_and_the_expert_does_not() -> None:
    """The collision metric can fail: goal-only pursuit follows the planner's straight route into a box the
    map lacks; the expert (privileged: it sees the box) drives around it to the same goal."""
    seed = next(s for s in range(SEED, SEED + 50) if _room(s))  # a start with 8 m of room ahead and around
    pose = start_pose(seed)
    goal = ahead(pose, 7.0)
    scenario = unmapped_wall()
    ref = expert_reference(seed, 40.0, EMPTY, scenario=scenario, first_goal=goal)
    first = ref.goals[0]
    assert first.outcome == REACHED and first.collisions == 0 and first.contact_ticks == 0
    log = drive(seed, PursuitDriver(), ref, DriveConfig(seconds=40.0, lookahead_m=1.5, world=EMPTY), scenario=scenario)
    assert log.goals[0].contact_ticks > 0 and log.goals[0].collisions >= 1
    assert log.goals[0].contact_by == {"unmapped": log.goals[0].contact_ticks}  # the box the map lacks
    m = world_metrics(log, reference_log(ref, 40.0))
    assert m["collision_goals"] > 0
    agg = aggregate([m])
    table = contact_table({"pursuit": agg})
    per_100m = 100.0 * log.goals[0].contact_ticks / agg["distance_m"]
    assert f"| pursuit | {log.goals[0].contact_ticks} | 0 % (0) | 0 % (0) | 100 % ({per_100m:.0f}) | 0 % (0) |" in table
    # Without the box both arrive cleanly: the contact is the unmapped obstacle's doing.
    clean = drive(seed, PursuitDriver(), expert_reference(seed, 40.0, EMPTY, first_goal=goal),
                  DriveConfig(seconds=40.0, lookahead_m=1.5, world=EMPTY))
    assert clean.goals[0].outcome == REACHED and clean.goals[0].contact_ticks == 0


def _room(seed: int) -> bool:
    w = World(EMPTY)
    w.reset(seed)
    pose = w.gt_pose
    pts = np.stack([ahead(pose, d) + off for d in np.linspace(0, 8.5, 18)
                    for off in (np.array([-np.sin(pose[2]), np.cos(pose[2])]) * s for s in (-2.5, 0.0, 2.5))])
    return bool((w.layout.static.sdf(pts) > 0.6).all())


def test_checkpoint_driver_answers_with_its_own_thread_count(tiny_policy_checkpoint: Path) -> None:
    """A checkpoint's answers are computed with the driver's torch thread count whatever the process is set to
    (a training stage before it in one process leaves 1 thread), and the process's count is given back: a DAgger
    round must drive the same worlds whether the stages before it ran in this process or came from the cache."""
    import torch

    from training.evaluation.drive.drivers import CheckpointDriver, encode_jpeg

    driver = CheckpointDriver(tiny_policy_checkpoint, threads=1)
    seen: list[int] = []
    forward = driver.model.forward
    driver.model.forward = lambda *a, **k: (seen.append(torch.get_num_threads()), forward(*a, **k))[1]  # type: ignore[method-assign]
    spec = driver.contract.input
    rng = np.random.default_rng(0)
    jpegs = [encode_jpeg(rng.integers(0, 256, (spec.height, spec.width, 3), dtype=np.uint8)) for _ in range(spec.n_frames)]
    before = torch.get_num_threads()
    answers = []
    try:
        for process_threads in (2, 1):
            torch.set_num_threads(process_threads)
            driver.start("t")
            plan = None
            for k, j in enumerate(jpegs):
                plan = driver.frame(Frame(t=k / 4, jpeg=j, slot=k, goal=np.array([3.0, 0.2])))
            assert plan is not None and torch.get_num_threads() == process_threads  # given back
            answers.append(plan.angular.copy())
    finally:
        torch.set_num_threads(before)
    assert seen == [1, 1]  # one answer per pass, each computed with the driver's 1 thread
    np.testing.assert_array_equal(answers[0], answers[1])


# ---- the privileged MLP in closed loop: the recipe's reach when seeing is solved ---------------------


@pytest.fixture(scope="module")
def privileged_mlp(three_worlds: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny ``vanp-eval privileged`` run on the three-world dataset -> its ``privileged-mlp.safetensors``."""
    from training.cli import evaluate as eval_cli

    out = tmp_path_factory.mktemp("privileged") / "p"
    assert eval_cli(["privileged", "--data", str(three_worlds), "--test", str(three_worlds), "--test-split", "all",
                     "--out", str(out), "--set", "optim.epochs=2", "--set", "optim.batch_size=4",
                     "--set", "model.head_hidden=16", "--set", "model.goal_dim=8", "--hidden", "16",
                     "--n-boot", "50"]) == 0  # fmt: skip
    return out / "privileged-mlp.safetensors"


def test_slot_inputs_lay_out_a_closed_loop_instant_as_training_windows_do() -> None:
    from training.evaluation.privileged import Privileged, slot_inputs, window_inputs

    rng = np.random.default_rng(3)
    n, tau_p = 12, 6
    priv = Privileged(rng.normal(size=(n, 2)), rng.uniform(0, 5, (n, N_RAYS)), rng.normal(size=(n, N_PEDS * PED_FIELDS)),
                      np.ones(n, bool))  # fmt: skip
    goal = np.array([[4.2, -0.3]], np.float32)
    k = 9
    want = window_inputs(priv, np.array([k]), goal, tau_p)
    got = slot_inputs(goal[0], priv.vel[k - tau_p + 1 : k + 1], priv.rays[k], priv.peds[k])
    np.testing.assert_array_equal(got, want)


def test_privileged_driver_sees_an_unmapped_obstacle_the_planner_map_lacks(privileged_mlp: Path) -> None:
    """The harness hands a privileged driver the live world's state: its rays end on the box the planner's map
    lacks, its velocities are the robot's true ones, and it answers once it has τP of them."""
    from training.evaluation.drive.drivers import PrivilegedDriver

    class Recording(PrivilegedDriver):
        def __init__(self, path: Path) -> None:
            super().__init__(path)
            self.views: list = []

        def frame(self, frame: Frame) -> Plan | None:
            if frame.slot is not None:
                self.views.append(frame.view)
            return super().frame(frame)

    seed = next(s for s in range(SEED, SEED + 50) if _room(s))
    pose = start_pose(seed)
    scenario = unmapped_wall(3.5)
    ref = expert_reference(seed, 20.0, EMPTY, scenario=scenario, first_goal=ahead(pose, 7.0))
    driver = Recording(privileged_mlp)
    log = drive(seed, driver, ref, DriveConfig(seconds=3.0, world=EMPTY), scenario=scenario)
    first = driver.views[0]
    mid = first.rays[N_RAYS // 2 - 1 : N_RAYS // 2 + 1]  # the two rays either side of the heading
    assert np.all(np.abs(mid * np.cos(np.radians(3.0)) - 3.25) < 0.05)  # the box's near face, 3.5 - 0.25 m ahead
    assert np.allclose(first.vel, 0.0)  # at rest before the first answer
    assert len(log.commands) == len(driver.views) - driver.tau_p + 1  # answers once τP velocities are in
    assert driver.stats.slots == len(log.commands)


def test_cli_drives_a_privileged_mlp_and_refuses_one_without_a_contract(privileged_mlp: Path, tmp_path: Path,
                                                                         capsys: pytest.CaptureFixture[str]) -> None:
    from training.checkpoint import load_checkpoint, save_checkpoint
    from training.cli import evaluate as eval_cli

    out = tmp_path / "d"
    assert eval_cli(["drive", "--model", str(privileged_mlp), "--label", "priv", "--baselines", "none", "--worlds", "1",
                     "--minutes", "0.25", "--via", "inproc", "--pictures", "0", "--gifs", "0", "--out", str(out)]) == 0
    summary = json.loads((out / "drive.json").read_text())
    assert summary["drivers"]["priv"]["via"] == "inproc (torch)"
    assert "privileged MLP: true rays" in (out / "drive.md").read_text()
    capsys.readouterr()
    old = load_checkpoint(privileged_mlp)
    old.contract = None  # as `vanp-eval privileged` wrote it before it stored the contract
    bare = save_checkpoint(tmp_path / "old" / "privileged-mlp.safetensors", old)
    assert eval_cli(["drive", "--model", str(bare), "--baselines", "none", "--worlds", "1", "--minutes", "0.25",
                     "--via", "inproc", "--goal-chord-margin", "off", "--out", str(tmp_path / "d2")]) == 2
    err = capsys.readouterr().err
    assert "saved without its contract" in err and "rerun `vanp-eval privileged`" in err and "Traceback" not in err


def test_privileged_dagger_bench_labels_each_tick_with_the_experts_next_commands(tiny_policy_checkpoint: Path,
                                                                                 tmp_path: Path, capsys) -> None:
    """``bench/privileged_dagger.py``: an expert run's windows are its true state at t -> the expert's own
    commands at t .. t+19 (checked against the expert driven directly), and the command writes one drivable
    checkpoint per stage; bad arguments exit 2."""
    from bench.privileged_dagger import HORIZON, TAU_P, main, run_world
    from export.contract import normalize_actions
    from training.checkpoint import load_checkpoint
    from training.evaluation.drive.drivers import PrivilegedDriver
    from training.world.expert import Expert

    spec = load_checkpoint(tiny_policy_checkpoint).contract_obj().actions
    x, y = run_world(SEED, 30, spec)
    world = World()
    world.reset(SEED)
    expert = Expert.for_world(world)
    cmds, vels = [], []
    for _ in range(30):
        vels.append(world.robot.vel.copy())
        cmds.append(expert.act())
        world.step(*cmds[-1])
    want = normalize_actions(np.asarray(cmds, np.float32), spec)
    assert x.shape[0] == y.shape[0] == 30 - HORIZON - TAU_P + 2  # t = 5 .. 10
    np.testing.assert_allclose(y[0], want[TAU_P - 1 : TAU_P - 1 + HORIZON], atol=1e-6)
    np.testing.assert_allclose(y[-1], want[-HORIZON:], atol=1e-6)
    np.testing.assert_allclose(x[0, 3 : 3 + 2 * TAU_P], np.stack(vels[:TAU_P]).reshape(-1), atol=1e-6)  # true (v, ω)

    out = tmp_path / "pd"
    assert main(["--contract-from", str(tiny_policy_checkpoint), "--out", str(out), "--bc-worlds", "1", "--val-worlds", "1",
                 "--dagger-worlds", "1", "--rounds", "1", "--epochs", "1", "--ticks", "30"]) == 0
    stages = [json.loads(line)["stage"] for line in capsys.readouterr().out.splitlines()]
    assert stages == ["bc", "dagger1"]
    for stage in stages:
        PrivilegedDriver(out / stage / "privileged-mlp.safetensors")  # loads: contract and τP recorded
    assert main(["--contract-from", str(tiny_policy_checkpoint), "--out", str(out), "--ticks", "10"]) == 2
    assert main(["--contract-from", str(tmp_path / "none.safetensors"), "--out", str(out)]) == 2
    assert "--contract-from" in capsys.readouterr().err


def test_privileged_dagger_bench_labels_with_the_cautious_expert_it_is_given(tiny_policy_checkpoint: Path) -> None:
    """``--expert-margin`` (``run_world(margins=...)``): the labels are that expert's commands, not the default's."""
    from bench.privileged_dagger import HORIZON, TAU_P, run_world
    from export.contract import normalize_actions
    from training.checkpoint import load_checkpoint
    from training.world.expert import Expert

    spec = load_checkpoint(tiny_policy_checkpoint).contract_obj().actions
    margins = {"static_margin": 0.3, "ped_margin": 0.3}
    _, y = run_world(SEED, 40, spec, margins=margins)
    _, y_default = run_world(SEED, 40, spec)

    def commands(**kw: float) -> np.ndarray:
        world = World()
        world.reset(SEED)
        expert = Expert.for_world(world, **kw)
        cmds = []
        for _ in range(40):
            cmds.append(expert.act())
            world.step(*cmds[-1])
        return normalize_actions(np.asarray(cmds, np.float32), spec)

    want = commands(**margins)
    np.testing.assert_allclose(y[0], want[TAU_P - 1 : TAU_P - 1 + HORIZON], atol=1e-6)
    np.testing.assert_allclose(y[-1], want[-HORIZON:], atol=1e-6)
    assert not np.allclose(y, y_default), "the cautious expert drove this world exactly as the default one"


def test_privileged_dagger_bench_keeps_the_best_validation_epoch_or_the_last() -> None:
    """``train(select=...)``: validation targets opposite to the training ones get worse as training fits, so
    ``val`` keeps an early epoch and ``last`` the last one (the two picks can be told apart)."""
    from bench.privileged_dagger import HORIZON, train

    rng = np.random.default_rng(0)
    x = rng.normal(size=(256, 12)).astype(np.float32)
    y = np.repeat(np.tanh(x[:, :2])[:, None, :], HORIZON, axis=1).astype(np.float32)  # (N, τF, 2)
    _, by_val = train(x, y, x, -y, epochs=6, select="val")
    _, by_last = train(x, y, x, -y, epochs=6, select="last")
    assert by_last["best_epoch"] == 5
    assert by_val["best_epoch"] < 5 and by_val["val_mse_norm"] < by_last["val_mse_norm"]


def test_privileged_dagger_bench_ablation_reads_only_its_input_groups(tiny_policy_checkpoint: Path, tmp_path: Path,
                                                                       capsys) -> None:
    """``--inputs goal,rays`` from the command line (with ``--select last``, whose pick the test above tells apart):
    the saved MLP picks the goal and ray columns of the full driver row, so changing the velocity and pedestrian
    columns changes nothing and changing a ray does; a bad group exits 2."""
    import torch

    from bench.privileged_dagger import TAU_P, main
    from training.evaluation.privileged import GOAL_FEATURES, N_PEDS, N_RAYS, PED_FIELDS, load_privileged

    out = tmp_path / "pd"
    args = ["--contract-from", str(tiny_policy_checkpoint), "--out", str(out), "--bc-worlds", "1", "--val-worlds", "1",
            "--rounds", "0", "--epochs", "2", "--ticks", "30"]
    assert main([*args, "--inputs", "goal,rays", "--select", "last"]) == 0
    model, _, _ = load_privileged(out / "bc" / "privileged-mlp.safetensors")
    rays = np.arange(GOAL_FEATURES + 2 * TAU_P, GOAL_FEATURES + 2 * TAU_P + N_RAYS)
    assert model.columns.tolist() == [*range(GOAL_FEATURES), *rays]
    width = GOAL_FEATURES + 2 * TAU_P + N_RAYS + N_PEDS * PED_FIELDS  # a whole slot_inputs row
    x = torch.from_numpy(np.random.default_rng(1).normal(size=(4, width)).astype(np.float32))
    others = x.clone()
    others[:, GOAL_FEATURES : GOAL_FEATURES + 2 * TAU_P] += 5.0  # velocity
    others[:, rays[-1] + 1 :] += 5.0  # pedestrians
    ray = x.clone()
    ray[:, rays[0]] += 5.0
    with torch.no_grad():
        assert torch.equal(model(x), model(others)) and not torch.equal(model(x), model(ray))
    capsys.readouterr()
    assert main([*args, "--inputs", "rays"]) == 2
    assert "including goal" in capsys.readouterr().err


# ---- the robot's own velocity as a policy input ------------------------------------------------------


def test_odometry_velocity_is_each_periods_motion_in_the_frame_it_started_from() -> None:
    """Straight at 0.8 m/s on a heading of 2 rad, then turning on the spot through ±π: v and ω per 0.25 s period
    come back exactly (the heading change wrapped), and the first pose, with nothing before it, gives 0."""
    from export.contract import odometry_velocity

    dt = 0.25
    yaw = 2.0
    straight = [(k * 0.2 * np.cos(yaw), k * 0.2 * np.sin(yaw), yaw) for k in range(4)]
    x, y = straight[-1][:2]
    spin = [(x, y, np.pi - 0.1 + 0.3 * k) for k in range(1, 4)]  # crosses +π: 3.34 and 3.64 wrap below -2.6
    spin = [(a, b, (c + np.pi) % (2 * np.pi) - np.pi) for a, b, c in spin]
    vel = odometry_velocity(np.array(straight + spin), dt)
    np.testing.assert_allclose(vel[0], [0.0, 0.0])
    np.testing.assert_allclose(vel[1:4], [[0.8, 0.0]] * 3, atol=1e-12)
    np.testing.assert_allclose(vel[4], [0.0, (np.pi + 0.2 - yaw) / dt], atol=1e-12)
    np.testing.assert_allclose(vel[5:], [[0.0, 1.2]] * 2, atol=1e-9)


def test_a_velocity_policy_drives_on_the_velocity_it_was_trained_on(three_worlds: Path, tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """``model.velocity_input``: the checkpoint drives a DAgger run; at every answered slot the velocity the driver
    fed the model equals, to float32 rounding, the ``velocity`` a training window centred on that tick of the
    written run carries (``WindowIndex.attach_velocity``): training and driving compute the input alike. The
    policy's answer depends on it, and a call without it is refused."""
    import torch

    from training.cli import train
    from training.dataset.format import Dataset, write_manifest
    from training.dataset.windows import WindowConfig, WindowIndex
    from training.evaluation.drive.dagger import dagger_run
    from training.evaluation.drive.drivers import CheckpointDriver
    from training.world.synth import dataset_manifest, write_run

    runs = tmp_path / "runs"
    assert train(["downstream", "--config", "training/configs/downstream-goal-only.yaml", f"data.root={three_worlds}",
                  "data.goal=planner", "data.curate=false", "model.velocity_input=true", "optim.epochs=1",
                  "optim.batch_size=4", f"run.runs_dir={runs}", "run.name=vel"]) == 0
    driver = CheckpointDriver(runs / "vel" / "checkpoints" / "policy.safetensors")
    assert driver.velocity_input and driver.model.cfg.velocity_input
    fed: dict[int, np.ndarray] = {}
    velocity_of = driver._velocity

    def record(frame: Frame) -> torch.Tensor:
        v = velocity_of(frame)
        fed[int(frame.slot)] = v[0].numpy().copy()
        return v

    monkeypatch.setattr(driver, "_velocity", record)
    run, stats = dagger_run(900004, 40, driver, beta=0.5)
    assert stats["policy_ticks"] > 0 and len(fed) == 40
    out = tmp_path / "d"
    rec, _ = write_run(out, 0, run)
    write_manifest(out, dataset_manifest([rec], seed=0, worlds=1, ticks=40),
                   {"train": [rec.id], "val": [], "test": [], "seed": 0, "fractions": [1.0, 0.0, 0.0]})
    ds = Dataset.open(out)
    index = WindowIndex(ds, "train", WindowConfig(n_past=6, n_future=20, goal="planner", curate=False),
                        driver.contract.actions)
    index.attach_velocity()
    b = index.batch(np.arange(len(index)), images=False)
    for center, vel in zip(b["center"], b["velocity"], strict=True):
        np.testing.assert_allclose(fed[int(center)], vel, atol=1e-6)  # (τP, 2) normalized, oldest first
    assert np.abs(b["velocity"]).max() > 0.1  # the robot moved: the check compared real motion, not zeros

    model = driver.model
    frames = torch.zeros((1, 6, 98, 126, 3), dtype=torch.uint8)
    goal = torch.tensor([[3.0, 0.2]])
    with torch.no_grad():
        still = model(frames, goal, torch.zeros((1, 6, 2)))
        moving = model(frames, goal, torch.from_numpy(b["velocity"][-1:]))
    assert float((still - moving).abs().max()) > 1e-4
    with pytest.raises(ValueError, match="velocity"):
        model(frames, goal)
