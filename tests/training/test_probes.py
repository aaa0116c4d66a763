"""Linear probes: the ridge maths on hand cases, labels re-simulated from the world, the CLI table."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.training.test_downstream import save_encoder
from training.cli import evaluate as eval_cli
from training.dataset.format import Dataset
from training.errors import DatasetError
from training.evaluation.probes import _classify, probe_data, r2, ridge_fit, ridge_predict, simulate_labels


def test_ridge_recovers_a_linear_map_and_r2_is_the_textbook_one() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 5))
    y = x @ np.array([1.0, -2.0, 0.0, 0.5, 3.0]) + 4.0
    model = ridge_fit(x, y, alpha=1e-8)
    assert r2(y, ridge_predict(model, x)) == pytest.approx(1.0, abs=1e-6)
    assert r2(y, np.full_like(y, y.mean())) == pytest.approx(0.0, abs=1e-12)
    assert r2(np.array([0.0, 2.0]), np.array([1.0, 1.0])) == pytest.approx(0.0)  # hand: 1 - 2/2
    labels = np.where(x[:, 0] > 0, "left", "right")
    acc = _classify(x[:300], labels[:300], x[300:], labels[300:])
    assert acc["accuracy"] > 0.95 and acc["classes"] == 2


def test_labels_come_from_the_world_and_a_changed_world_is_refused(three_worlds: Path) -> None:
    ds = Dataset.open(three_worlds)
    d = probe_data(three_worlds, "all")
    tid = ds.ids[0]
    tr = ds.trajectory(tid)
    first = d.labels["world"] == ds.manifest.trajectories[0].group
    assert np.allclose(d.labels["ego_v"][first], tr.v[:-2])  # command in force over frames t-1 -> t
    assert np.all((d.labels["obstacle_range"] > 0) & (d.labels["obstacle_range"] <= 5.0))
    b = d.labels["obstacle_bearing"]
    assert np.all(np.abs(b[np.isfinite(b)]) <= np.radians(45) + 1e-9)
    assert set(np.unique(d.labels["ped_side"])) <= {0.0, 1.0, 2.0}
    seed = ds.manifest.trajectories[0].meta["world_seed"]
    wrong = tr.gt.copy()
    wrong[3, 0] += 0.5
    with pytest.raises(DatasetError, match="re-synthesize"):
        simulate_labels(seed, len(tr), wrong)


def test_probe_cli_writes_the_table(three_worlds: Path, tmp_path: Path, capsys) -> None:
    a, _ = save_encoder(tmp_path / "a.safetensors", three_worlds, seed=1)
    b, _ = save_encoder(tmp_path / "b.safetensors", three_worlds, seed=2)
    rc = eval_cli(["probe", "--data", str(three_worlds), "--fit-split", "all", "--eval-split", "all",
                   "--encoder", f"vanp={a}", "--encoder", f"random={b}", "--out", str(tmp_path / "p")])  # fmt: skip
    assert rc == 0
    rep = json.loads((tmp_path / "p" / "probes.json").read_text())
    assert set(rep["encoders"]) == {"vanp", "random"}
    s = rep["encoders"]["vanp"]["scores"]
    assert set(s) == {"ego_v", "ego_w", "obstacle_range", "obstacle_bearing", "ped_side", "world"}
    assert s["world"]["classes"] == 3
    assert "| vanp | 32 |" in capsys.readouterr().out  # 2 frames x 16-d embeddings
