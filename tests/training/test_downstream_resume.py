"""Downstream: exact --resume, best-epoch selection on validation position MSE, one initialization for every arm."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import training.downstream.loop as loop
from tests.training.test_downstream import TINY, data_dir, tiny_cfg  # noqa: F401 - data_dir is a fixture
from training.cli import train as train_cli
from training.dataset.format import Dataset
from training.downstream.loop import build_policy, dataset_contract, train_downstream


class KilledError(Exception):
    """Stands for SIGKILL after a checkpoint was written."""


def _run(data: Path, out: Path, name: str, *extra: str) -> Path:
    return train_downstream(tiny_cfg(data, out, f"run.name={name}", *extra))


def _weights(run: Path) -> dict[str, torch.Tensor]:
    return load_file(str(run / "checkpoints" / "policy.safetensors"))


@pytest.mark.parametrize("arm", [["model.init=random", "model.mode=frozen", "model.encoder.dropout=0.2"],
                                 ["model.init=random", "model.mode=finetune", "model.encoder.dropout=0.2"],
                                 ["model.init=random", "model.mode=finetune", "data.augment_shift_px=3",
                                  "data.augment_color=0.3"]],
                         ids=["frozen-cached", "finetune-pixels", "finetune-augmented"])  # fmt: skip
def test_resume_after_a_kill_is_bit_identical(data_dir: Path, tmp_path: Path, monkeypatch, arm: list[str]) -> None:  # noqa: F811
    common = [*arm, "optim.epochs=3", "run.seed=4"]
    whole = _run(data_dir, tmp_path, "whole", *common)

    real = loop._save_state
    calls = {"n": 0}

    def save_then_die(*a, **kw):  # noqa: ANN002, ANN003
        real(*a, **kw)
        calls["n"] += 1
        if calls["n"] == 2:  # killed right after the 2nd epoch's checkpoint
            raise KilledError

    monkeypatch.setattr(loop, "_save_state", save_then_die)
    with pytest.raises(KilledError):
        _run(data_dir, tmp_path, "killed", *common)
    monkeypatch.setattr(loop, "_save_state", real)
    assert not (tmp_path / "killed" / "checkpoints" / "policy.safetensors").exists()
    resumed = _run(data_dir, tmp_path, "killed", *common, "run.resume=true")

    a, b = _weights(whole), _weights(resumed)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    ma = json.loads((whole / "metrics.json").read_text())
    mb = json.loads((resumed / "metrics.json").read_text())
    assert ma["history"] == mb["history"] and ma["best_epoch"] == mb["best_epoch"] and ma["steps"] == mb["steps"]


def test_resume_refuses_a_missing_state_or_another_config(data_dir: Path, tmp_path: Path, capsys) -> None:  # noqa: F811
    base = [f"data.root={data_dir}", f"run.runs_dir={tmp_path}", *TINY, "model.kind=goal-only", "optim.epochs=1"]
    rc = train_cli(["downstream", *base, "run.name=none", "--resume"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "nothing to resume" in err and len(err.splitlines()) == 1
    assert train_cli(["downstream", *base, "run.name=one"]) == 0
    capsys.readouterr()
    rc = train_cli(["downstream", *base, "run.name=one", "optim.lr=0.1", "--resume"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "different config" in err and "lr" in err, err


def test_best_epoch_is_picked_on_validation_position_mse(data_dir: Path, tmp_path: Path) -> None:  # noqa: F811
    run = _run(data_dir, tmp_path, "sel", "model.kind=goal-only", "optim.epochs=4", "optim.lr=0.02")
    m = json.loads((run / "metrics.json").read_text())
    assert m["select"] == {"rule": "best", "metric": "val mse_pos_5s"}
    vals = [h["val_mse_pos_5s"] for h in m["history"]]
    assert m["best_epoch"] == vals.index(min(vals))
    # The kept weights are that epoch's: the final validation score equals the best epoch's.
    assert m["val"]["mse_pos_5s"] == pytest.approx(min(vals), rel=1e-6)


def test_every_arm_starts_from_the_same_trainable_weights(data_dir: Path, tmp_path: Path) -> None:  # noqa: F811
    contract = dataset_contract(Dataset.open(data_dir))
    image, _, _ = build_policy(tiny_cfg(data_dir, tmp_path, "model.init=random", "run.seed=3"), contract)
    other, _, _ = build_policy(tiny_cfg(data_dir, tmp_path, "model.init=random", "model.mode=finetune", "run.seed=3"), contract)
    goal, _, _ = build_policy(tiny_cfg(data_dir, tmp_path, "model.kind=goal-only", "run.seed=3"), contract)
    seed4, _, _ = build_policy(tiny_cfg(data_dir, tmp_path, "model.init=random", "run.seed=4"), contract)
    si, sg, so = image.state_dict(), goal.state_dict(), other.state_dict()
    for k in sg:
        if k == "head.0.weight":  # goal-only's first head layer = the goal columns of the image policy's
            d = image.cfg.encoder.embed_dim
            assert torch.equal(sg[k], si[k][:, d:])
        else:
            assert torch.equal(sg[k], si[k]), k
    for k in si:
        assert torch.equal(si[k], so[k]), k  # frozen vs finetune: the same start
    assert not torch.equal(si["goal_mlp.0.weight"], seed4.state_dict()["goal_mlp.0.weight"])
    # The history Transformer starts Kaiming-normal, as the pretext model's does (not PyTorch's Xavier).
    w = image.history.transformer.layers[0].self_attn.in_proj_weight
    assert w.std().item() == pytest.approx((2.0 / w.shape[1]) ** 0.5, rel=0.15)
