"""The privileged-MLP baseline: features on hand-built scenes, a changed world refused, the command end to end."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from training.cli import evaluate as eval_cli
from training.dataset.format import Dataset
from training.dataset.windows import FrameCache
from training.errors import DatasetError
from training.evaluation.privileged import (
    N_PEDS,
    N_RAYS,
    PED_FIELDS,
    RAY_RANGE,
    group_columns,
    privileged_state,
    ray_bearings,
    tick_features,
)
from training.evaluation.resim import replay


def wall_y(y0: float):  # noqa: ANN201 - an sdf callable
    """Signed distance to the half-plane y >= y0 (a wall along x at y = y0)."""
    return lambda p: y0 - np.asarray(p)[..., 1]


def test_a_wall_ahead_gives_the_expected_rays_and_a_pedestrian_on_the_left_its_robot_frame_offset() -> None:
    # Robot at (5, 5) facing +y (yaw 90°), driving at 1 m/s; a wall 3 m ahead (y = 8).
    pose = np.array([5.0, 5.0, math.pi / 2])
    peds = np.array([[3.0, 6.0], [5.0, 15.0]])  # 1 m ahead and 2 m to the left; 10 m straight ahead
    ped_vel = np.array([[0.0, 0.0], [0.0, -1.0]])
    rays, feat = tick_features(wall_y(8.0), pose, np.array([1.0, 0.0]), peds, ped_vel)
    b = ray_bearings()
    assert rays.shape == (N_RAYS,) and b[0] == pytest.approx(-math.pi / 4) and b[-1] == pytest.approx(math.pi / 4)
    # 16 rays: the two central ones are ±(FOV / 15) / 2 off the axis; a plane 3 m ahead is 3 / cos(bearing) away
    centre = [N_RAYS // 2 - 1, N_RAYS // 2]
    assert rays[centre] == pytest.approx(3.0 / np.cos(b[centre]), abs=0.03)
    assert rays == pytest.approx(np.minimum(3.0 / np.cos(b), RAY_RANGE), abs=0.03)
    p = feat.reshape(N_PEDS, PED_FIELDS)
    assert p[0] == pytest.approx([1.0, 2.0, -1.0, 0.0, 1.0])  # (x fwd, y left), rel. velocity: it comes closer at 1 m/s
    assert p[1] == pytest.approx([10.0, 0.0, -2.0, 0.0, 1.0])  # walking towards the robot: closing at 2 m/s
    assert p[2] == pytest.approx([0.0] * PED_FIELDS)  # only two pedestrians: zeros and mask 0
    # Facing away from the wall: nothing within range, every ray at the cap.
    rays, _ = tick_features(wall_y(8.0), np.array([5.0, 5.0, -math.pi / 2]), np.zeros(2), np.zeros((0, 2)), np.zeros((0, 2)))
    assert rays == pytest.approx(np.full(N_RAYS, RAY_RANGE))


def test_the_replay_reproduces_the_stored_poses_and_a_changed_world_is_refused(three_worlds: Path) -> None:
    ds = Dataset.open(three_worlds)
    priv = privileged_state(ds, FrameCache(ds), ["val"])
    tid = ds.split_ids("val")[0]
    o, n = FrameCache(ds).offsets[tid], ds.record(tid).length
    assert priv.replayed[o : o + n].all() and not priv.replayed.all()
    assert np.all((priv.rays[o : o + n] > 0) & (priv.rays[o : o + n] <= RAY_RANGE))
    tr = ds.trajectory(tid)
    assert np.abs(priv.vel[o + 1 : o + n, 0] - tr.v[: n - 1]).mean() < 0.2  # the true speed follows the command
    wrong = tr.gt.copy()
    wrong[5, 1] += 0.2
    with pytest.raises(DatasetError, match="tick 5 .*re-synthesize"):
        for _ in replay(ds.record(tid).meta["world_seed"], n, wrong):
            pass


def test_privileged_command_trains_both_and_writes_the_table(three_worlds: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "p"
    # Scored on every window (all 3 worlds; a smoke test, not a held-out score): in one world the far goal changes.
    rc = eval_cli(["privileged", "--data", str(three_worlds), "--test", str(three_worlds), "--test-split", "all", "--out", str(out),
                   "--set", "optim.epochs=2", "--set", "optim.batch_size=4", "--set", "model.head_hidden=16",
                   "--set", "model.goal_dim=8", "--hidden", "16", "--n-boot", "200"])  # fmt: skip
    assert rc == 0
    rep = json.loads((out / "privileged.json").read_text())
    assert set(rep["models"]) == {"goal-only", "privileged-mlp"}
    assert rep["sizes"]["test_worlds"] == 3 and rep["sizes"]["train_worlds"] == 1
    assert rep["features"]["inputs"] == 3 + 2 * 6 + N_RAYS + N_PEDS * PED_FIELDS
    for name in ("goal-only", "privileged-mlp"):
        assert rep["models"][name]["fit_mse_pos_5s"] > 0 and rep["models"][name]["val_mse_pos_5s"] > 0
    g, m = rep["models"]["goal-only"]["mse_pos_5s"], rep["models"]["privileged-mlp"]["mse_pos_5s"]
    assert rep["ratio_5s"]["point"] == pytest.approx(g / m)
    assert rep["ratio_5s"]["lower"] <= rep["ratio_5s"]["point"] <= rep["ratio_5s"]["upper"]
    b = rep["far_goal_breakdown"]
    assert 0 < b["far_goal_switch_share"] < 1
    n = rep["sizes"]["test_windows"]
    assert b["ratio_5s_no_switch"]["windows"] == pytest.approx(n * (1 - b["far_goal_switch_share"]))
    share = b["far_goal_switch_share"]
    mean = share * b["mse_pos_5s"]["goal-only"]["switch"] + (1 - share) * b["mse_pos_5s"]["goal-only"]["no_switch"]
    assert mean == pytest.approx(g)
    assert (out / "privileged-mlp.safetensors").is_file() and (out / "goal-only" / "checkpoints" / "policy.safetensors").is_file()
    printed = capsys.readouterr().out
    assert "| privileged-mlp |" in printed and "Ratio goal-only / privileged at 5 s" in printed
    assert (out / "privileged.md").read_text() in printed


def test_privileged_command_bad_input_exits_2(three_worlds: Path, tmp_path: Path, capsys) -> None:
    assert eval_cli(["privileged", "--data", str(tmp_path / "nope"), "--test", str(three_worlds), "--out", str(tmp_path)]) == 2
    assert "--data" in capsys.readouterr().err
    assert eval_cli(["privileged", "--data", str(three_worlds), "--test", str(three_worlds), "--out", str(tmp_path),
                     "--set", "optim.epochs"]) == 2  # fmt: skip
    assert "KEY=VALUE" in capsys.readouterr().err
    assert eval_cli(["privileged", "--data", str(three_worlds), "--test", str(three_worlds), "--out", str(tmp_path),
                     "--hidden", "0"]) == 2  # fmt: skip
    assert "--hidden" in capsys.readouterr().err
    assert eval_cli(["privileged", "--data", str(three_worlds), "--test", str(three_worlds), "--out", str(tmp_path),
                     "--inputs", "rays,lidar"]) == 2  # fmt: skip
    assert "--inputs must name distinct groups" in capsys.readouterr().err
    assert not (tmp_path / "goal-only").exists()


def test_privileged_command_refuses_a_dataset_its_world_no_longer_reproduces(three_worlds: Path, tmp_path: Path,
                                                                             capsys) -> None:
    import shutil

    data = tmp_path / "changed"
    shutil.copytree(three_worlds, data, ignore=shutil.ignore_patterns(".cache"))
    manifest = json.loads((data / "manifest.json").read_text())
    test_id = Dataset.open(three_worlds).split_ids("test")[0]
    for r in manifest["trajectories"]:
        if r["id"] == test_id:
            r["meta"]["world_seed"] += 1  # another world than the one that made these poses
    (data / "manifest.json").write_text(json.dumps(manifest))
    out = tmp_path / "p"
    assert eval_cli(["privileged", "--data", str(three_worlds), "--test", str(data), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "re-simulated pose at tick 0" in err and "re-synthesize" in err and "Traceback" not in err
    assert not (out / "goal-only").exists()  # refused before anything trained


def test_input_groups_select_their_columns() -> None:
    assert group_columns(("goal",), 6).tolist() == [0, 1, 2]
    cols = group_columns(("pedestrians", "goal"), 6)  # any order: columns stay in window_inputs' order
    assert cols.tolist() == [0, 1, 2, *range(3 + 12 + N_RAYS, 3 + 12 + N_RAYS + N_PEDS * PED_FIELDS)]
    assert len(group_columns(("goal", "velocity", "rays", "pedestrians"), 6)) == 3 + 12 + N_RAYS + N_PEDS * PED_FIELDS
