"""Pretext loop end to end on tiny data: learning, checkpoints, exact resume, 2-process DDP, CLI errors."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from tests.synthetic import make_dataset
from training import cli
from training.checkpoint import load_checkpoint
from training.config import load_config
from training.dataset.format import Dataset, manifest_sha256
from training.errors import UserError
from training.models import PolicyConfig, PolicyModel
from training.pretext import loop
from training.pretext.config import PretextConfig
from training.pretext.loop import load_encoder, train_pretext

TINY = Path(__file__).resolve().parents[2] / "training" / "configs" / "pretext-tiny.yaml"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("pretext-loop-ds") / "ds", n_traj=6, length=40, seed=0)


def tiny_cfg(dataset: Path, out: Path, *overrides: str) -> PretextConfig:
    return load_config(PretextConfig, TINY, [f"data.root={dataset}", f"run.dir={out}", *overrides])


def metrics(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def train_losses(run_dir: Path) -> dict[int, float]:
    return {m["step"]: m["loss"] for m in metrics(run_dir) if "loss" in m}


@pytest.fixture(scope="module")
def trained(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """3 epochs (45 steps) of the tiny config; shared by the learning and checkpoint tests."""
    out = tmp_path_factory.mktemp("pretext-run") / "run"
    return train_pretext(tiny_cfg(dataset, out, "optim.epochs=3"))


def test_loss_decreases_on_tiny_data_and_held_out(trained: Path) -> None:
    losses = train_losses(trained)
    steps = sorted(losses)
    assert steps == list(range(1, 46))
    first, last = np.mean([losses[s] for s in steps[:8]]), np.mean([losses[s] for s in steps[-8:]])
    assert last < 0.85 * first, (first, last)
    val = [m for m in metrics(trained) if "val/loss" in m]
    assert [m["step"] for m in val] == [0, 15, 30, 45]  # untrained baseline, then every epoch
    assert val[-1]["val/loss"] < 0.6 * val[0]["val/loss"], [m["val/loss"] for m in val]
    for m in val:
        assert {"val/goal/inv", "val/goal/var", "val/goal/cov", "val/action/inv", "val/std/image"} <= set(m)
    assert any((trained / "tb").iterdir())  # TensorBoard event file


def test_checkpoints_carry_config_contract_provenance(trained: Path, dataset: Path) -> None:
    last = load_checkpoint(trained / "checkpoints" / "last.safetensors", kind="pretext")
    assert last.extra["position"] == {"step": 45, "epoch": 3, "step_in_epoch": 0}
    assert any(k.startswith("optim.") and k.endswith("exp_avg_sq") for k in last.state)
    assert last.config["pretext"]["model"]["encoder"]["backbone"] == "small"
    state, enc, contract = load_encoder(trained)  # a run directory works too
    assert enc.embed_dim == 16 and enc.backbone == "small"
    assert {k.split(".")[0] for k in state} == {"frame_encoder", "history"}
    man = Dataset.open(dataset).manifest
    assert contract.actions.action_min == man.action_min and contract.actions.action_max == man.action_max
    assert (contract.input.n_frames, contract.actions.horizon) == (3, 8)
    assert (contract.input.height, contract.input.width, contract.input.rate_hz) == (98, 126, 4.0)
    ckpt = load_checkpoint(trained / "checkpoints" / "encoder.safetensors")
    assert ckpt.provenance["dataset_manifest_sha256"] == manifest_sha256(dataset)
    assert ckpt.provenance["git_revision"]
    assert ckpt.config["n_frames"] == 3 and ckpt.config["encoder"]["imagenet_weights"] is None
    # The downstream policy takes these weights as they are.
    policy = PolicyModel(PolicyConfig(encoder=enc, n_frames=3, horizon=8), contract.input)
    missing, unexpected = policy.load_state_dict(state, strict=False)
    assert not unexpected and all(k.startswith(("goal_mlp.", "head.")) for k in missing)
    for k, v in state.items():
        assert torch.equal(policy.state_dict()[k], v), k
    with pytest.raises(UserError, match="'pretext' checkpoint, expected 'encoder'"):
        load_encoder(trained / "checkpoints" / "last.safetensors")


def test_resume_after_a_kill_reproduces_the_next_losses(dataset: Path, tmp_path: Path, monkeypatch) -> None:
    # Dropout on, augmentation on, crossing an epoch boundary (15 steps/epoch) after resuming mid-epoch.
    extra = ("model.encoder.dropout=0.1", "model.action.dropout=0.1", "run.max_steps=20", "run.save_every=4")
    full = train_pretext(tiny_cfg(dataset, tmp_path / "full", *extra))
    ref = train_losses(full)

    real_step = loop.train_step

    def dies_at_step_10(run, batch, step):  # killed after step 10 was logged, before the next checkpoint
        if step == 10:
            raise KeyboardInterrupt
        return real_step(run, batch, step)

    monkeypatch.setattr(loop, "train_step", dies_at_step_10)
    with pytest.raises(KeyboardInterrupt):
        train_pretext(tiny_cfg(dataset, tmp_path / "killed", *extra))
    assert max(train_losses(tmp_path / "killed")) == 10
    monkeypatch.setattr(loop, "train_step", real_step)
    resumed = train_pretext(tiny_cfg(dataset, tmp_path / "killed", *extra, "run.resume=true"))
    got = train_losses(resumed)
    assert sorted(got) == list(range(1, 21))  # stale steps 9, 10 were dropped and recomputed
    for s in range(9, 21):
        assert got[s] == ref[s], (s, got[s], ref[s])
    a = load_checkpoint(full / "checkpoints" / "last.safetensors").state
    b = load_checkpoint(resumed / "checkpoints" / "last.safetensors").state
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_checkpoint_of_another_config_or_dataset_is_refused(
    trained: Path, dataset: Path, tmp_path: Path
) -> None:
    with pytest.raises(
        UserError, match=r"different config: model\.encoder\.embed_dim: 16 \(checkpoint\) vs 32"
    ):
        train_pretext(
            tiny_cfg(dataset, trained, "optim.epochs=3", "model.encoder.embed_dim=32", "run.resume=true")
        )
    other = make_dataset(tmp_path / "other", n_traj=6, length=40, seed=1)
    with pytest.raises(UserError, match="another dataset"):
        train_pretext(tiny_cfg(other, trained, "optim.epochs=3", "run.resume=true"))
    with pytest.raises(UserError, match="already holds a checkpoint"):
        train_pretext(tiny_cfg(dataset, trained))


def test_goal_in_encoder_loads_into_the_policy(dataset: Path, tmp_path: Path) -> None:
    out = train_pretext(
        tiny_cfg(dataset, tmp_path / "goalin", "model.goal_mode=in", "loss.lam=0", "run.max_steps=2")
    )
    state, enc, contract = load_encoder(out / "checkpoints" / "encoder.safetensors")
    assert state["history.pos"].shape == (1, 4, 16)  # context + τP frames; the goal position is cut
    policy = PolicyModel(PolicyConfig(encoder=enc, n_frames=3, horizon=8), contract.input)
    _, unexpected = policy.load_state_dict(state, strict=False)
    assert not unexpected


# ---- DDP: 2 CPU processes (gloo) == 1 process on the combined batch --------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, cfg: PretextConfig) -> None:
    torch.set_num_threads(1)
    os.environ.update(
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
        RANK=str(rank),
        WORLD_SIZE=str(world),
        LOCAL_RANK=str(rank),
    )
    train_pretext(cfg)


def test_ddp_two_gloo_processes_match_one_process(dataset: Path, tmp_path: Path) -> None:
    extra = ("run.max_steps=3", "optim.batch_size=8")
    single_dir = train_pretext(tiny_cfg(dataset, tmp_path / "single", *extra))
    single = train_losses(single_dir)
    cfg = tiny_cfg(dataset, tmp_path / "ddp", *extra)
    mp.spawn(_ddp_worker, args=(2, _free_port(), cfg), nprocs=2, join=True)
    ddp = train_losses(tmp_path / "ddp")
    assert sorted(ddp) == [1, 2, 3]
    # Same batch statistics (gathered embeddings, synced BatchNorm) -> the same loss.
    assert ddp[1] == pytest.approx(single[1], rel=1e-5)
    # The same gradient after DDP's averaging; then the same updates. Only the float reduction order
    # differs (measured: ~2e-6 relative).
    runs = (single_dir, tmp_path / "ddp")
    norms = [{m["step"]: m["grad_norm"] for m in metrics(d) if "grad_norm" in m} for d in runs]
    assert norms[1][1] == pytest.approx(norms[0][1], rel=1e-4)
    for s in (2, 3):
        assert ddp[s] == pytest.approx(single[s], rel=1e-4)
    meta = load_checkpoint(tmp_path / "ddp" / "checkpoints" / "last.safetensors")
    assert meta.provenance["world_size"] == 2
    # The encoder's weights and BatchNorm running statistics after 3 steps agree too.
    ref = load_checkpoint(single_dir / "checkpoints" / "last.safetensors").state
    encoder_keys = [k for k in ref if k.startswith("model.frame_encoder.")]
    assert any(k.endswith("running_var") for k in encoder_keys)
    for k in encoder_keys:
        torch.testing.assert_close(meta.state[k], ref[k], rtol=1e-3, atol=1e-4, msg=k)
    # Elsewhere a few parameters have an exactly-zero gradient (e.g. the LayerNorm bias in front of a
    # projector's BatchNorm, attention key biases): there Adam turns float noise into steps of up to
    # lr, so only that bound holds.
    for k in ref:
        if k.startswith("model."):
            assert (meta.state[k].float() - ref[k].float()).abs().max() <= 3 * 2e-3 + 1e-4, k


# ---- CLI: one line, exit 2 ------------------------------------------------------------------


@pytest.mark.parametrize(
    "args,needle",
    [
        (["model.encoder.backbone=vgg16"], "model.backbone must be one of"),
        (["model.encoder.embed_dim=15"], "divisible"),
        (["data.image_height=64"], "image_height=98, the config expects data.image_height=64"),
        (["--resume"], "nothing to resume"),
        (["optim.batch_size=4096"], "fewer than optim.batch_size"),
        (["data.root=/nonexistent/ds"], "does not exist"),
        (["loss.range_weight=-1"], "loss.range_weight must be >= 0"),
        (["loss.range_weight=1"], "needs built-in-world data"),  # synthetic data: no world seed, no ground truth
    ],
)
def test_cli_bad_input_exits_2_with_one_line(dataset: Path, tmp_path: Path, capsys, args, needle) -> None:
    argv = ["pretext", "--config", str(TINY), f"data.root={dataset}", f"run.dir={tmp_path / 'r'}", *args]
    if "--resume" in args:
        argv = [a for a in argv if a != "--resume"] + ["--resume"]
    assert cli.train(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err


def test_pretext_on_the_simulated_world(world_dataset: Path, tmp_path: Path) -> None:
    """A few steps on the built-in world's dataset (curation on): the encoder is written and loads."""
    out = train_pretext(tiny_cfg(world_dataset, tmp_path / "world", "data.curate=true", "run.max_steps=3"))
    assert sorted(train_losses(out)) == [1, 2, 3]
    assert all(np.isfinite(v) for v in train_losses(out).values())
    _, _, contract = load_encoder(out)
    man = Dataset.open(world_dataset).manifest
    assert contract.actions.action_max == man.action_max and contract.input.rate_hz == man.rate_hz
