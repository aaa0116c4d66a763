"""Pretext model, VANP objective and augmentations: unit tests on tiny real modules and synthetic data."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch

from export.contract import ActionSpec, denormalize_actions
from tests.synthetic import make_dataset
from training.config import load_config
from training.errors import ConfigError
from training.pretext.augment import Augmenter, mirror_sample, to_device_inputs
from training.pretext.config import AugmentConfig, LossConfig, PretextConfig
from training.pretext.loop import build_run, lr_at, train_step
from training.pretext.loss import mean_correlation, vanp_loss, vicreg

TINY = Path(__file__).resolve().parents[2] / "training" / "configs" / "pretext-tiny.yaml"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("pretext-ds") / "ds", n_traj=6, length=40, seed=0)


def tiny_cfg(dataset: Path, tmp_path: Path, *overrides: str) -> PretextConfig:
    return load_config(
        PretextConfig, TINY, [f"data.root={dataset}", f"run.dir={tmp_path / 'run'}", *overrides]
    )


# ---- the VICReg oracle: the VICReg paper's formulas, transcribed in numpy ----------------------


def oracle_vicreg(z1: np.ndarray, z2: np.ndarray, mu=(25.0, 25.0, 1.0), gamma=1.0, eps=1e-4) -> float:
    """s, v, c as in Bardes et al. 2022, with s averaged over dimensions (the coefficients' convention)."""
    z1, z2 = z1.astype(np.float64), z2.astype(np.float64)
    n, d = z1.shape

    def v(z: np.ndarray) -> float:
        s = np.sqrt(np.var(z, axis=0, ddof=1) + eps)
        return float(np.mean(np.maximum(0.0, gamma - s)))

    def c(z: np.ndarray) -> float:
        zc = z - z.mean(axis=0, keepdims=True)
        cov = zc.T @ zc / (n - 1)
        off = cov - np.diag(np.diag(cov))
        return float((off**2).sum() / d)

    s = float(np.sum((z1 - z2) ** 2) / (n * d))
    return mu[0] * s + mu[1] * (v(z1) + v(z2)) + mu[2] * (c(z1) + c(z2))


def test_vicreg_equals_numpy_oracle() -> None:
    rng = np.random.default_rng(3)
    z1 = rng.normal(size=(32, 24)).astype(np.float32) * 0.7
    z2 = (z1 + rng.normal(size=(32, 24)).astype(np.float32) * 0.3) * np.linspace(0.1, 2, 24, dtype=np.float32)
    got = vicreg(torch.from_numpy(z1), torch.from_numpy(z2), LossConfig())["loss"].item()
    assert got == pytest.approx(oracle_vicreg(z1, z2), rel=1e-5)
    cfg = LossConfig(sim=3.0, var=7.0, cov=0.5, gamma=0.8)
    got = vicreg(torch.from_numpy(z1), torch.from_numpy(z2), cfg)["loss"].item()
    assert got == pytest.approx(oracle_vicreg(z1, z2, (3.0, 7.0, 0.5), gamma=0.8), rel=1e-5)


def test_vanp_loss_weighting_and_lambda_extremes() -> None:
    rng = np.random.default_rng(4)
    zi, zg, za = (rng.normal(size=(16, 12)).astype(np.float32) for _ in range(3))
    ti, tg, ta = map(torch.from_numpy, (zi, zg, za))
    out = vanp_loss(ti, tg, ta, LossConfig(lam=0.7))
    assert out["loss"].item() == pytest.approx(
        0.7 * oracle_vicreg(zi, zg) + 0.3 * oracle_vicreg(zi, za), rel=1e-5
    )
    only_action = vanp_loss(ti, None, ta, LossConfig(lam=0.0))
    assert only_action["loss"].item() == pytest.approx(oracle_vicreg(zi, za), rel=1e-5)
    assert not any(k.startswith("goal/") for k in only_action)
    only_goal = vanp_loss(ti, tg, None, LossConfig(lam=1.0))
    assert only_goal["loss"].item() == pytest.approx(oracle_vicreg(zi, zg), rel=1e-5)
    assert not any(k.startswith("action/") for k in only_goal)
    with pytest.raises(ValueError, match="action"):
        vanp_loss(ti, tg, None, LossConfig(lam=0.5))


def test_mean_correlation_and_where_vicreg_balances() -> None:
    # Two unit-variance embeddings with per-dimension correlation rho, scaled together by s: the correlation monitor
    # reads rho at any scale, and the VICReg loss over s is lowest at 1 / (2 (1 - rho)) (docs/training.md, "Why the
    # std stays below 1"), which is why a weakly predictive pretext sits at a std near 0.5.
    rng = np.random.default_rng(5)
    x, y = rng.standard_normal((2, 8192, 8))
    for rho in (0.0, 0.2, 0.4):
        z1 = torch.from_numpy(x).float()
        z2 = torch.from_numpy(rho * x + np.sqrt(1 - rho**2) * y).float()
        assert mean_correlation(3.0 * z1, 0.5 * z2).item() == pytest.approx(rho, abs=0.03)
        scales = np.arange(0.2, 1.3, 0.01)
        losses = [vicreg(s * z1, s * z2, LossConfig())["loss"].item() for s in scales]
        assert scales[int(np.argmin(losses))] == pytest.approx(1 / (2 * (1 - rho)), abs=0.03)
    out = vanp_loss(z1, z2, z2, LossConfig(lam=0.5))
    assert out["corr/goal"].item() == pytest.approx(out["corr/action"].item())


@pytest.mark.parametrize("lam,branches", [(0.0, {"image", "action"}), (1.0, {"image", "goal"})])
def test_lambda_extremes_build_one_branch(
    dataset: Path, tmp_path: Path, lam: float, branches: set[str]
) -> None:
    run = build_run(tiny_cfg(dataset, tmp_path, f"loss.lam={lam}"))
    batch = run.index.batch(np.arange(8))
    x = to_device_inputs({k: torch.from_numpy(v) for k, v in batch.items()}, run.device)
    emb = run.model(x["frames"], x["goal_image"], x["actions"])
    assert set(emb) - {"repr_image", "frame_tokens"} == branches
    terms = train_step(run, {k: torch.from_numpy(v) for k, v in batch.items()}, 0)
    key = "goal/loss" if lam == 1.0 else "action/loss"
    assert terms["loss"].item() == pytest.approx(terms[key].item(), rel=1e-6)


# ---- one optimizer step ------------------------------------------------------------------------


def _cpu_batch(run, n: int = 8, start: int = 0) -> dict[str, torch.Tensor]:
    b = run.index.batch(np.arange(start, start + n))
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in b.items()}


def test_backbone_is_trained(dataset: Path, tmp_path: Path) -> None:
    run = build_run(tiny_cfg(dataset, tmp_path))
    backbone = dict(run.core.frame_encoder.backbone.named_parameters())
    in_optim = {id(p) for g in run.optimizer.param_groups for p in g["params"]}
    assert backbone and all(id(p) in in_optim for p in backbone.values()), (
        "backbone missing from the optimizer"
    )
    assert all(p.requires_grad for p in backbone.values())
    assert {id(p) for p in run.core.parameters()} == in_optim  # every parameter is optimized, once
    before = {k: p.detach().clone() for k, p in backbone.items()}
    train_step(run, _cpu_batch(run), 0)
    changed = [k for k, p in backbone.items() if not torch.equal(p, before[k])]
    assert changed == list(backbone), (
        f"backbone params unchanged after one step: {set(backbone) - set(changed)}"
    )


@pytest.mark.parametrize(
    "overrides", [(), ("model.goal_mode=in", "loss.lam=0"), ("model.shared_projector=true",)]
)
def test_every_trainable_parameter_gets_a_gradient(
    dataset: Path, tmp_path: Path, overrides: tuple[str, ...]
) -> None:
    run = build_run(tiny_cfg(dataset, tmp_path, *overrides))
    train_step(run, _cpu_batch(run), 0)
    missing = [
        n
        for n, p in run.core.named_parameters()
        if p.requires_grad and (p.grad is None or not p.grad.abs().sum() > 0)
    ]
    assert not missing, f"no gradient for {missing}"
    assert all(torch.isfinite(p.grad).all() for p in run.core.parameters())


def test_gradients_are_zeroed_between_steps(dataset: Path, tmp_path: Path) -> None:
    cfg = tiny_cfg(dataset, tmp_path)
    a, b = build_run(cfg), build_run(cfg)
    train_step(a, _cpu_batch(a), 0)
    train_step(b, _cpu_batch(b), 0)
    for p in b.core.parameters():  # leftover junk that a missing zero_grad would add to the next step
        p.grad = torch.full_like(p, 1e3)
    train_step(a, _cpu_batch(a, start=8), 1)
    train_step(b, _cpu_batch(b, start=8), 1)
    for (name, pa), pb in zip(a.core.named_parameters(), b.core.parameters(), strict=True):
        assert torch.equal(pa.grad, pb.grad), name
        assert torch.equal(pa, pb), name


def test_gradient_accumulation_runs_and_differs(dataset: Path, tmp_path: Path) -> None:
    one = build_run(tiny_cfg(dataset, tmp_path))
    acc = build_run(tiny_cfg(dataset, tmp_path, "optim.accumulate=2"))
    l1 = train_step(one, _cpu_batch(one), 0)["loss"].item()
    l2 = train_step(acc, _cpu_batch(acc), 0)["loss"].item()
    assert np.isfinite(l2) and l1 != pytest.approx(l2)  # statistics over 4, not 8: not the same objective


def test_lr_schedule_warmup_then_cosine() -> None:
    lrs = [lr_at(s, 100, 10, 1e-3, 0.01) for s in range(100)]
    assert lrs[0] == pytest.approx(1e-4) and lrs[9] == pytest.approx(1e-3)
    assert all(x >= y for x, y in zip(lrs[9:], lrs[10:], strict=False))
    assert lrs[-1] == pytest.approx(1e-5, rel=0.05)


# ---- augmentations -----------------------------------------------------------------------------


def test_flip_mirrors_whole_sample(dataset: Path, tmp_path: Path) -> None:
    run = build_run(tiny_cfg(dataset, tmp_path))
    batch = _cpu_batch(run)
    spec: ActionSpec = run.contract.actions
    mask = torch.tensor([True, False] * 4)
    out = mirror_sample(batch, mask, spec)
    phys, phys0 = (
        denormalize_actions(out["actions"].numpy(), spec),
        denormalize_actions(batch["actions"].numpy(), spec),
    )
    m = mask.numpy()
    np.testing.assert_allclose(phys[m, :, 1], -phys0[m, :, 1], atol=1e-5)  # ω negated
    np.testing.assert_allclose(phys[:, :, 0], phys0[:, :, 0], atol=1e-6)  # v unchanged
    np.testing.assert_allclose(phys[~m], phys0[~m], atol=1e-6)
    np.testing.assert_allclose(out["goal"][m, 1].numpy(), -batch["goal"][m, 1].numpy(), atol=1e-6)  # bearing
    np.testing.assert_array_equal(out["goal"][:, 0].numpy(), batch["goal"][:, 0].numpy())  # distance
    assert torch.equal(out["frames"][m], batch["frames"][m].flip(3))  # every history frame, left-right
    assert torch.equal(out["goal_image"][m], batch["goal_image"][m].flip(2))
    assert torch.equal(out["frames"][~m], batch["frames"][~m])
    back = mirror_sample(out, mask, spec)
    np.testing.assert_allclose(back["actions"].numpy(), batch["actions"].numpy(), atol=1e-5)

    # The device augmenter does the same with only the flip switched on.
    flip_only = AugmentConfig(crop=False, jitter_p=0, grayscale_p=0, blur_p=0, solarize_p=0, flip_p=1.0)
    x = Augmenter(flip_only, spec, torch.device("cpu"))(batch, seed=1)
    ref = to_device_inputs(mirror_sample(batch, torch.ones(8, dtype=torch.bool), spec), torch.device("cpu"))
    for k in ("frames", "goal_image", "actions", "goal"):
        assert torch.equal(x[k], ref[k]), k


def test_augmentations_are_batchwise_seeded_and_switchable(dataset: Path, tmp_path: Path) -> None:
    run = build_run(tiny_cfg(dataset, tmp_path))
    batch = _cpu_batch(run)
    spec, cpu = run.contract.actions, torch.device("cpu")
    aug = Augmenter(AugmentConfig(), spec, cpu)
    a, b, c = aug(batch, seed=5), aug(batch, seed=5), aug(batch, seed=6)
    plain = to_device_inputs(batch, cpu)
    assert a["frames"].shape == plain["frames"].shape == (8, 3, 3, 98, 126)
    assert a["frames"].dtype == torch.float32 and a["frames"].min() >= 0 and a["frames"].max() <= 1
    assert torch.equal(a["frames"], b["frames"]) and not torch.equal(a["frames"], c["frames"])
    assert not torch.equal(a["frames"], plain["frames"])
    off = Augmenter(AugmentConfig(enabled=False), spec, cpu)(batch, seed=5)
    for k in plain:
        assert torch.equal(off[k], plain[k]), k
    # A rank's slice of a global draw equals the same rows of the whole batch augmented at once.
    half = {k: v[4:] for k, v in batch.items()}
    part = aug(half, seed=5, rows=slice(4, 8), total=8)
    assert torch.allclose(part["frames"], a["frames"][4:], atol=1e-6)
    # Per-frame vs per-sample crops: identical frames stay identical only with one crop per sample.
    same = dict(batch, frames=batch["frames"][:, :1].expand(-1, 3, -1, -1, -1).contiguous())
    geo = {"jitter_p": 0, "grayscale_p": 0, "blur_p": 0, "solarize_p": 0, "flip_p": 0}
    per_sample = Augmenter(AugmentConfig(crop_per_frame=False, **geo), spec, cpu)(same, seed=2)["frames"]
    per_frame = Augmenter(AugmentConfig(crop_per_frame=True, **geo), spec, cpu)(same, seed=2)["frames"]
    assert torch.equal(per_sample[:, 0], per_sample[:, 2])
    assert not torch.equal(per_frame[:, 0], per_frame[:, 2])
    for name in ("jitter_p", "grayscale_p", "blur_p", "solarize_p"):  # each switch alone changes the pixels
        only = {**geo, name: 1.0}
        y = Augmenter(AugmentConfig(crop=False, **only), spec, cpu)(batch, seed=3)["frames"]
        assert not torch.equal(y, plain["frames"]), name


def test_config_refuses_inconsistent_sizes(dataset: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="backbone"):
        tiny_cfg(dataset, tmp_path, "model.encoder.backbone=vgg16")
    with pytest.raises(ConfigError, match="divisible"):
        tiny_cfg(dataset, tmp_path, "model.encoder.embed_dim=15")
    with pytest.raises(ConfigError, match="action.width"):
        tiny_cfg(dataset, tmp_path, "model.action.width=15")
    with pytest.raises(ConfigError, match="lam=0"):
        tiny_cfg(dataset, tmp_path, "model.goal_mode=in")
    with pytest.raises(ConfigError, match="micro-batches"):
        tiny_cfg(dataset, tmp_path, "optim.accumulate=3")


@pytest.mark.gpu
def test_bf16_autocast_step_on_gpu(dataset: Path, tmp_path: Path) -> None:
    run = build_run(tiny_cfg(dataset, tmp_path, "run.device=cuda"))
    terms = train_step(run, _cpu_batch(run), 0)
    assert torch.isfinite(terms["loss"])
    assert all(p.dtype == torch.float32 and p.grad.dtype == torch.float32 for p in run.core.parameters())
    cpu = build_run(tiny_cfg(dataset, tmp_path, "run.device=cpu"))
    ref = train_step(cpu, _cpu_batch(cpu), 0)["loss"].item()
    assert terms["loss"].item() == pytest.approx(ref, rel=0.05)  # bf16 is close, not equal


def test_copy_is_independent(dataset: Path, tmp_path: Path) -> None:
    """Sanity for the other tests: two runs from one config start from identical weights."""
    cfg = tiny_cfg(dataset, tmp_path)
    a, b = build_run(cfg), build_run(copy.deepcopy(cfg))
    for pa, pb in zip(a.core.parameters(), b.core.parameters(), strict=True):
        assert torch.equal(pa, pb)


def test_kaiming_normal_everywhere(dataset: Path, tmp_path: Path) -> None:
    """The paper: all deep networks Kaiming-normal (std sqrt(2 / fan_in)), Transformers included."""
    cfg = tiny_cfg(dataset, tmp_path, "model.encoder.embed_dim=64", "model.encoder.ff_dim=256", "model.projector=[128,128]")
    run = build_run(cfg)
    checked = 0
    for name, p in run.core.named_parameters():
        if p.ndim == 2 and p.shape[1] >= 16 and (name.endswith("weight")) and "norm" not in name:
            expected = (2.0 / p.shape[1]) ** 0.5
            assert p.std().item() == pytest.approx(expected, rel=0.15), name
            checked += 1
    assert checked >= 10
