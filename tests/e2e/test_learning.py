"""On held-out built-in worlds, a trained image policy predicts the future better than the mean trajectory.

The real pipeline at CI size: the world room's ``world_dataset`` (worlds split train/val/test), the
downstream loop (small CNN + history Transformer, frozen random p_φ, so it trains in seconds), and
``vanp-eval score`` on the test worlds, which no stage saw.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from training.cli import evaluate as eval_cli
from training.config import load_config
from training.downstream.config import DownstreamConfig
from training.downstream.loop import train_downstream

SMALL = [
    "model.encoder.backbone=small", "model.encoder.small_width=8", "model.encoder.embed_dim=32",
    "model.encoder.n_heads=2", "model.encoder.n_layers=1", "model.encoder.ff_dim=64", "model.goal_dim=32",
    "model.head_hidden=64", "optim.batch_size=32", "optim.lr=1e-3", "run.progress=false", "run.tensorboard=false",
]  # fmt: skip


@pytest.mark.slow
def test_trained_policy_beats_mean_trajectory_on_held_out_worlds(world_dataset: Path, tmp_path: Path, capsys) -> None:
    splits = json.loads((world_dataset / "splits.json").read_text())
    assert splits["test"] and not set(splits["test"]) & set(splits["train"])  # held-out worlds
    # The paper goal (odometry position 5 s ahead) on purpose: at CI size (8 training worlds) it is what
    # makes "the pipeline learns" decisive. With the planner goal (the default) this policy still beats the
    # mean by > 20 % in position MSE but not in normalized-action MSE (v: 0.25 vs 0.16 at 3 s): the goal
    # no longer gives the answer away, and whether vision makes up for it is the evaluation protocol's job.
    common = [f"data.root={world_dataset}", f"run.runs_dir={tmp_path}", "data.goal=paper", *SMALL]
    policy = train_downstream(
        load_config(DownstreamConfig, None, [*common, "run.name=policy", "model.mode=frozen", "optim.epochs=30"])
    )
    mean = train_downstream(load_config(DownstreamConfig, None, [*common, "run.name=mean", "model.kind=mean-trajectory"]))
    out = tmp_path / "eval"
    rc = eval_cli(["score", "--checkpoint", str(policy), "--checkpoint", str(mean), "--data", str(world_dataset),
                   "--split", "test", "--out", str(out)])  # fmt: skip
    assert rc == 0
    report = json.loads((out / "score.json").read_text())
    assert report["windows"] >= 10
    got = {m["label"]: m["metrics"] for m in report["models"]}
    p, m = got["policy"], got["mean"]
    # A clear margin, in both spaces: the policy uses the goal and the frames, the baseline uses nothing.
    assert p["mse_pos_5s"] < 0.8 * m["mse_pos_5s"], (p, m)
    assert p["mse_norm_5s"] < m["mse_norm_5s"], (p, m)
    assert (out / "trajectories.png").stat().st_size > 5000
