"""Downstream policy training: freezing, gradients, every init x frames variant, baselines, checkpoint, bad input."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from export.contract import Contract
from tests.synthetic import make_dataset
from training.checkpoint import Checkpoint, save_checkpoint
from training.cli import train as train_cli
from training.config import load_config, to_dict
from training.dataset.format import Dataset
from training.dataset.loader import make_loader
from training.dataset.windows import FrameCache
from training.downstream.baselines import mean_trajectory
from training.downstream.config import DownstreamConfig
from training.downstream.loop import (
    build_policy,
    dataset_contract,
    frozen_parts,
    make_index,
    make_optimizer,
    set_train_mode,
    train_downstream,
    training_step,
)
from training.models import EncoderConfig, FrameEncoder, HistoryEncoder
from training.policy_checkpoint import load_policy

TINY = [
    "model.encoder.backbone=small",
    "model.encoder.small_width=4",
    "model.encoder.embed_dim=16",
    "model.encoder.n_heads=2",
    "model.encoder.n_layers=1",
    "model.encoder.ff_dim=32",
    "model.encoder.dropout=0.0",
    "model.goal_dim=8",
    "model.head_hidden=16",
    "optim.batch_size=8",
    "run.progress=false",
    "run.tensorboard=false",
    "data.curate=false",
]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("ds") / "data", n_traj=6, length=34, seed=3)


def tiny_cfg(data_dir: Path, out: Path, *overrides: str) -> DownstreamConfig:
    return load_config(DownstreamConfig, None, [f"data.root={data_dir}", f"run.runs_dir={out}", *TINY, *overrides])


def save_encoder(path: Path, data_dir: Path, *, height: int | None = None, seed: int = 7) -> tuple[Path, dict]:
    """A hand-made pretext encoder checkpoint in the pretext room's format (kind 'encoder', config['encoder'])."""
    from training.pretext.loop import ENCODER_KIND

    torch.manual_seed(seed)
    enc = EncoderConfig(backbone="small", small_width=4, embed_dim=16, n_heads=2, n_layers=1, ff_dim=32, dropout=0.0)
    contract = dataset_contract(Dataset.open(data_dir))
    if height is not None:
        contract = replace(contract, input=replace(contract.input, height=height))
    fe, hist = FrameEncoder(enc, contract.input), HistoryEncoder(enc, 6)
    with torch.no_grad():  # non-trivial BatchNorm statistics, so a change would show
        for m in fe.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
    state = {f"frame_encoder.{k}": v for k, v in fe.state_dict().items()}
    state |= {f"history.{k}": v for k, v in hist.state_dict().items()}
    save_checkpoint(path, Checkpoint(kind=ENCODER_KIND, state=state, config={"encoder": to_dict(enc)}, contract=contract.to_dict()))
    return path, state


def one_batch(cfg: DownstreamConfig) -> tuple:
    ds = Dataset.open(cfg.data.root)
    model, contract, _ = build_policy(cfg, dataset_contract(ds))
    idx = make_index(ds, "train", cfg, FrameCache(ds), contract, train=True)
    batch = next(iter(make_loader(idx, cfg.optim.batch_size, seed=0)))
    return model, contract, idx, batch


# --------------------------------------------------------------------------------------------
# Freezing and gradients
# --------------------------------------------------------------------------------------------


def test_frozen_mode_leaves_p_phi_bit_identical(data_dir: Path, tmp_path: Path) -> None:
    enc_path, enc_state = save_encoder(tmp_path / "encoder.safetensors", data_dir)
    # Run the frame encoder every step (no embedding cache): the freezing itself must hold.
    cfg = tiny_cfg(data_dir, tmp_path, f"model.init=vanp:{enc_path}", "model.mode=frozen", "optim.cache_embeddings=false")
    model, _, _, batch = one_batch(cfg)
    frozen = frozen_parts(model, cfg)
    opt, _ = make_optimizer(model, cfg, 10)
    hist_before = {k: v.clone() for k, v in model.history.state_dict().items()}
    for _ in range(3):
        set_train_mode(model, frozen)
        training_step(model, batch, cfg.model.tau_p, opt, 1.0)
    after = model.state_dict()
    fe_keys = [k for k in enc_state if k.startswith("frame_encoder.")]
    assert any("running_mean" in k for k in fe_keys)
    for k in fe_keys:
        assert torch.equal(after[k], enc_state[k]), k
    # ... while the history Transformer (initialized from pre-training) did train.
    assert any(not torch.equal(model.history.state_dict()[k], v) for k, v in hist_before.items())


def test_frozen_training_run_keeps_encoder_and_cache_matches_direct(data_dir: Path, tmp_path: Path) -> None:
    enc_path, enc_state = save_encoder(tmp_path / "encoder.safetensors", data_dir)
    common = [f"model.init=vanp:{enc_path}", "optim.epochs=2", "model.frames=multi"]
    a = train_downstream(tiny_cfg(data_dir, tmp_path, *common, "run.name=cached"))
    b = train_downstream(tiny_cfg(data_dir, tmp_path, *common, "run.name=direct", "optim.cache_embeddings=false"))
    ma, _, ca = load_policy(a / "checkpoints" / "policy.safetensors")
    mb, _, _ = load_policy(b / "checkpoints" / "policy.safetensors")
    sa, sb = ma.state_dict(), mb.state_dict()
    for k in enc_state:
        if k.startswith("frame_encoder."):
            assert torch.equal(sa[k], enc_state[k]), k
    # Cached embeddings are the same computation as running the frozen p_φ every step.
    for k in sa:
        torch.testing.assert_close(sa[k], sb[k], rtol=1e-4, atol=1e-5, msg=k)
    assert ca.provenance["pretext_checkpoint"] == str(enc_path)


@pytest.mark.parametrize(
    ("overrides", "frozen_prefixes"),
    [
        (["model.mode=frozen"], ("frame_encoder.",)),
        (["model.mode=frozen", "model.freeze_history=true"], ("frame_encoder.", "history.")),
        (["model.mode=finetune"], ()),
        (["model.kind=goal-only"], ()),
    ],
    ids=["frozen", "frozen-history", "finetune", "goal-only"],
)
def test_gradients_reach_every_trainable_part(data_dir: Path, tmp_path: Path, overrides: list[str], frozen_prefixes: tuple) -> None:
    cfg = tiny_cfg(data_dir, tmp_path, *overrides)
    model, _, _, batch = one_batch(cfg)
    set_train_mode(model, frozen_parts(model, cfg))
    goal, target = batch["goal"], batch["actions"]
    frames = batch["frames"][:, -cfg.model.tau_p :].permute(0, 1, 4, 2, 3).float() / 255.0  # (B, τP, 3, H, W)
    loss = torch.nn.functional.mse_loss(model.decode(model.embed_float(frames), goal), target)
    loss.backward()
    names = [n for n, _ in model.named_parameters()]
    assert any(n.startswith("goal_mlp.") for n in names) and any(n.startswith("head.") for n in names)
    for name, p in model.named_parameters():
        if name.startswith(frozen_prefixes):
            assert not p.requires_grad and p.grad is None, name
        else:
            assert p.requires_grad, name
            assert p.grad is not None and float(p.grad.abs().sum()) > 0, name
    if "model.kind=goal-only" in overrides:
        assert not hasattr(model, "frame_encoder")


# --------------------------------------------------------------------------------------------
# Every initialization x frames builds and trains a step
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def imagenet_file(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    import torchvision

    torch.manual_seed(11)
    net = torchvision.models.resnet18(weights=None)
    path = tmp_path_factory.mktemp("weights") / "resnet18-imagenet.pth"
    torch.save(net.state_dict(), path)
    return path, net.state_dict()


@pytest.mark.parametrize("frames", ["single", "multi"])
@pytest.mark.parametrize("init", ["random", "imagenet", "vanp"])
def test_init_and_frames_build_and_train_a_step(
    data_dir: Path, tmp_path: Path, imagenet_file: tuple[Path, dict], init: str, frames: str
) -> None:
    over = [f"model.frames={frames}", "model.mode=finetune", "optim.max_steps=1", "optim.epochs=1", "optim.batch_size=2"]
    if init == "imagenet":
        over += ["model.init=imagenet", "model.encoder.backbone=resnet18", f"model.encoder.imagenet_weights={imagenet_file[0]}"]
    elif init == "vanp":
        enc_path, enc_state = save_encoder(tmp_path / "encoder.safetensors", data_dir)
        over += [f"model.init=vanp:{enc_path}"]
    cfg = tiny_cfg(data_dir, tmp_path, *over)
    model, contract, _, batch = one_batch(cfg)
    assert contract.input.n_frames == (1 if frames == "single" else 6)
    sd = model.state_dict()
    if init == "imagenet":
        ref = imagenet_file[1]
        assert torch.equal(sd["frame_encoder.backbone.conv1.weight"], ref["conv1.weight"])
        assert torch.equal(sd["frame_encoder.backbone.layer4.1.bn2.running_var"], ref["layer4.1.bn2.running_var"])
        assert model.cfg.encoder.imagenet_weights is None  # the checkpoint rebuilds without the file
    if init == "vanp":
        assert torch.equal(sd["frame_encoder.backbone.0.weight"], enc_state["frame_encoder.backbone.0.weight"])
        pos = enc_state["history.pos"]
        want = pos if frames == "multi" else torch.cat([pos[:, :1], pos[:, -1:]], dim=1)  # context + frame t
        assert torch.equal(sd["history.pos"], want)
    before = {k: v.clone() for k, v in sd.items()}
    opt, _ = make_optimizer(model, cfg, 1)
    set_train_mode(model, frozen_parts(model, cfg))
    loss = training_step(model, batch, cfg.model.tau_p, opt, 1.0)
    assert np.isfinite(loss)
    changed = [k for k, v in model.state_dict().items() if not torch.equal(v, before[k])]
    assert any(k.startswith("frame_encoder.") for k in changed) and any(k.startswith("head.") for k in changed)


def test_missing_imagenet_weights_say_how_to_provide_them(data_dir: Path, tmp_path: Path, capsys) -> None:
    rc = train_cli(
        ["downstream", f"data.root={data_dir}", f"run.runs_dir={tmp_path}", "model.init=imagenet",
         "model.encoder.backbone=resnet18", f"model.encoder.imagenet_weights={tmp_path}/none.pth"]
    )  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert "never downloads" in err and "model.encoder.imagenet_weights" in err


# --------------------------------------------------------------------------------------------
# Baselines, schedule, checkpoint, CLI
# --------------------------------------------------------------------------------------------


def test_epoch_defaults_follow_the_paper(data_dir: Path, tmp_path: Path) -> None:
    assert tiny_cfg(data_dir, tmp_path, "model.mode=finetune").epochs == 100  # end-to-end
    assert tiny_cfg(data_dir, tmp_path, "model.mode=frozen").epochs == 50
    assert tiny_cfg(data_dir, tmp_path, "model.mode=finetune", "model.init=imagenet").epochs == 50
    assert tiny_cfg(data_dir, tmp_path, "model.kind=goal-only", "model.mode=finetune").epochs == 50


def test_mean_trajectory_baseline_predicts_the_training_mean(data_dir: Path, tmp_path: Path) -> None:
    run = train_downstream(tiny_cfg(data_dir, tmp_path, "model.kind=mean-trajectory"))
    model, contract, ckpt = load_policy(run / "checkpoints" / "policy.safetensors")
    cfg = tiny_cfg(data_dir, tmp_path)
    ds = Dataset.open(data_dir)
    idx = make_index(ds, "train", cfg, FrameCache(ds), contract, train=True)
    b = idx.batch(np.arange(len(idx)))
    want = b["actions"].mean(axis=0)
    np.testing.assert_allclose(mean_trajectory(idx), want, atol=1e-6)
    frames = torch.zeros((3, 6, 98, 126, 3), dtype=torch.uint8)
    out = model(frames, torch.tensor([[3.0, 0.2], [1.0, -1.0], [9.0, 2.0]]))
    np.testing.assert_allclose(out.detach().numpy(), np.broadcast_to(want, (3, *want.shape)), atol=1e-5)
    assert ckpt.metrics["steps"] == 0 and "val" in ckpt.metrics


def test_policy_checkpoint_round_trips(data_dir: Path, tmp_path: Path) -> None:
    run = train_downstream(tiny_cfg(data_dir, tmp_path, "optim.epochs=1", "model.frames=single", "model.mode=finetune"))
    path = run / "checkpoints" / "policy.safetensors"
    model, contract, ckpt = load_policy(path)
    # weights, resolved config, contract, metrics, provenance
    assert ckpt.kind == "policy"
    assert ckpt.config["downstream"]["model"]["frames"] == "single"
    assert ckpt.config["policy"]["n_frames"] == 1 and contract.input.n_frames == 1
    assert contract.actions.horizon == 20 and contract.input.rate_hz == 4.0
    m = Dataset.open(data_dir).manifest
    assert contract.actions.action_min == tuple(m.action_min) and contract.actions.action_max == tuple(m.action_max)
    assert (contract.input.height, contract.input.width) == (m.image_height, m.image_width)
    assert contract.io.embed_dim == 16
    assert {"val", "epochs", "steps", "wall_s", "windows"} <= set(ckpt.metrics)
    assert {"git", "dataset", "dataset_manifest_sha256", "created"} <= set(ckpt.provenance)
    assert json.loads((run / "config.json").read_text()) == ckpt.config["downstream"]
    assert Contract.from_dict(contract.to_dict()) == contract
    # same outputs after a second save/load cycle
    from training.policy_checkpoint import save_policy

    save_policy(tmp_path / "again.safetensors", model, contract, config=ckpt.config, metrics=ckpt.metrics, provenance=ckpt.provenance)
    model2, contract2, ckpt2 = load_policy(tmp_path / "again.safetensors")
    frames = torch.randint(0, 255, (2, 1, 98, 126, 3), dtype=torch.uint8)
    goal = torch.tensor([[4.0, 0.3], [2.0, -0.5]])
    torch.testing.assert_close(model(frames, goal), model2(frames, goal), rtol=0, atol=0)
    assert contract2 == contract and ckpt2.metrics == ckpt.metrics and ckpt2.provenance == ckpt.provenance


def test_cli_trains_and_prints_the_checkpoint(data_dir: Path, tmp_path: Path, capsys) -> None:
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text("model:\n  kind: goal-only\noptim:\n  epochs: 1\n")
    rc = train_cli(["downstream", "--config", str(cfg_file), f"data.root={data_dir}", f"run.runs_dir={tmp_path}", *TINY])
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 0 and Path(out[-1]).is_file()


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("model.mode=thawed", "model.mode"),
        ("model.frames=some", "model.frames"),
        ("model.init=vanp", "model.init"),
        ("model.init=dino", "model.init"),
        ("model.kind=oracle", "model.kind"),
        ("optim.select=median", "optim.select"),
        ("optim.step_halflife=0", "optim.step_halflife"),
        ("optim.step_halflife=-2", "optim.step_halflife"),
        ("data.augment_shift_px=-1", "data.augment_shift_px"),
        ("data.augment_color=1.5", "data.augment_color"),
        ("data.augment_shift_px=4", "optim.cache_embeddings=false"),  # frozen, cached: the augmented frames are never seen
        ("data.augment_color=0.2 model.kind=goal-only", "image policy"),
    ],
)
def test_unknown_modes_exit_2_with_one_line(data_dir: Path, tmp_path: Path, capsys, override: str, needle: str) -> None:
    rc = train_cli(["downstream", f"data.root={data_dir}", f"run.runs_dir={tmp_path}", *TINY, *override.split()])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and needle in err, err


def test_pretext_geometry_mismatch_exits_2(data_dir: Path, tmp_path: Path, capsys) -> None:
    enc_path, _ = save_encoder(tmp_path / "encoder.safetensors", data_dir, height=64)
    rc = train_cli(["downstream", f"data.root={data_dir}", f"run.runs_dir={tmp_path}", *TINY, f"model.init=vanp:{enc_path}"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert "64x126" in err and "98x126" in err and str(enc_path) in err


def test_missing_pretext_checkpoint_exits_2(data_dir: Path, tmp_path: Path, capsys) -> None:
    rc = train_cli(["downstream", f"data.root={data_dir}", f"run.runs_dir={tmp_path}", *TINY, f"model.init=vanp:{tmp_path}/x.safetensors"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "x.safetensors" in err


def test_imagenet_weights_found_in_the_torchvision_cache(data_dir: Path, tmp_path: Path, imagenet_file: tuple[Path, dict], capsys) -> None:
    import shutil

    from training.downstream.loop import torchvision_cached_weights

    old = torch.hub.get_dir()
    torch.hub.set_dir(str(tmp_path / "hub"))
    try:
        over = ["model.init=imagenet", "model.encoder.backbone=resnet18", "model.frames=single"]
        # not there yet: one line saying where vanp looked and how to provide the file
        rc = train_cli(["downstream", f"data.root={data_dir}", f"run.runs_dir={tmp_path}", *TINY, *over])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and len(err.splitlines()) == 1 and str(tmp_path / "hub") in err
        target = torchvision_cached_weights("resnet18")
        target.parent.mkdir(parents=True)
        shutil.copy(imagenet_file[0], target)
        model, _, _, _ = one_batch(tiny_cfg(data_dir, tmp_path, *over))
        assert torch.equal(model.state_dict()["frame_encoder.backbone.conv1.weight"], imagenet_file[1]["conv1.weight"])
    finally:
        torch.hub.set_dir(old)


# --------------------------------------------------------------------------------------------
# Several trajectory hypotheses (model.modes)
# --------------------------------------------------------------------------------------------


def test_multimodal_loss_matches_a_hand_computed_case() -> None:
    from training.models import MODE_SCORE_WEIGHT, WTA_EPSILON, multimodal_loss

    target = torch.zeros(1, 20, 2)
    trajs = torch.stack([torch.ones(1, 20, 2), torch.zeros(1, 20, 2)], dim=1)  # (1, 2, 20, 2): errors 1 and 0
    scores = torch.zeros(1, 2, requires_grad=True)
    loss = multimodal_loss(trajs, scores, target)
    # the winner (hypothesis 1) has error 0; the relaxed share spreads eps over the mean error 0.5; CE = log 2
    expected = (1 - WTA_EPSILON) * 0.0 + WTA_EPSILON * 0.5 + MODE_SCORE_WEIGHT * float(np.log(2.0))
    assert float(loss.detach()) == pytest.approx(expected, rel=1e-6)
    loss.backward()
    assert scores.grad[0, 1] < 0 < scores.grad[0, 0]  # the winner's score is pushed up, the loser's down


def _fit_bimodal(modes: int, steps: int = 300) -> tuple[torch.Tensor, torch.Tensor]:
    """Goal-only policy fit to targets whose ω is +0.8 or -0.8 by a coin the inputs do not show."""
    from training.models import PolicyConfig, PolicyModel, multimodal_loss

    torch.manual_seed(0)
    model = PolicyModel(PolicyConfig(use_images=False, goal_dim=16, head_hidden=32, modes=modes), Contract().input)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    empty = torch.zeros(64, 6, 0)
    for _ in range(steps):
        goal = torch.from_numpy(rng.uniform([2.0, -0.5], [6.0, 0.5], (64, 2)).astype(np.float32))
        target = torch.zeros(64, 20, 2)
        target[..., 0] = 0.5
        target[..., 1] = torch.from_numpy(rng.choice([-0.8, 0.8], 64).astype(np.float32))[:, None]
        if modes == 1:
            loss = torch.nn.functional.mse_loss(model.decode(empty, goal), target)
        else:
            loss = multimodal_loss(*model.decode_modes(empty, goal), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    goal = torch.tensor([[4.0, 0.0], [3.0, 0.3]])
    with torch.no_grad():
        return model.decode(empty[:2], goal), model.decode_modes(empty[:2], goal)[0]


def test_several_hypotheses_keep_both_modes_where_one_regression_averages_them() -> None:
    one, _ = _fit_bimodal(modes=1)
    answer, hypotheses = _fit_bimodal(modes=2)
    assert float(one[..., 1].abs().mean()) < 0.2  # one regressed trajectory: the mean of left and right, ~0
    assert float(answer[..., 1].abs().mean()) > 0.6  # the answer commits to one side
    # the two hypotheses are the two sides (one turns left, the other right), for every goal
    omega = hypotheses[..., 1].mean(dim=2)  # (2, K)
    assert bool(((omega.max(dim=1).values > 0.6) & (omega.min(dim=1).values < -0.6)).all()), omega


def test_multimodal_policy_trains_round_trips_and_exports_its_best_hypothesis(data_dir: Path, tmp_path: Path) -> None:
    import onnxruntime as ort

    from export.onnx_export import export_policy

    run = train_downstream(tiny_cfg(data_dir, tmp_path, "optim.epochs=1", "model.modes=3"))
    model, contract, ckpt = load_policy(run / "checkpoints" / "policy.safetensors")
    assert ckpt.config["policy"]["modes"] == 3 and ckpt.config["downstream"]["model"]["modes"] == 3
    frames = torch.randint(0, 255, (4, 6, 98, 126, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(1))
    goal = torch.tensor([[4.0, 0.3], [2.0, -0.5], [6.0, 1.0], [1.0, 0.0]])
    with torch.no_grad():
        answer = model(frames, goal)
        emb = model.encode(frames.flatten(0, 1)).view(4, 6, -1)
        trajs, scores = model.decode_modes(emb, goal)
    torch.testing.assert_close(answer, trajs[torch.arange(4), scores.argmax(dim=1)], rtol=0, atol=0)
    (tmp_path / "onnx").mkdir()
    path = export_policy(model, contract, tmp_path / "onnx")
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]
    (got,) = sess.run(None, dict(zip(names, [frames.numpy(), goal.numpy()], strict=True)))
    np.testing.assert_allclose(got, answer.numpy(), atol=1e-4)


def test_modes_below_one_exit_2_naming_the_key(data_dir: Path, tmp_path: Path, capsys) -> None:
    rc = train_cli(["downstream", f"data.root={data_dir}", f"run.runs_dir={tmp_path}", *TINY, "model.modes=0"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "model.modes" in err and len(err.splitlines()) == 1, err


def test_a_checkpoint_config_with_modes_below_one_is_a_user_error() -> None:
    from training.errors import UserError
    from training.policy_checkpoint import policy_config_from_dict

    assert policy_config_from_dict({"modes": 2}).modes == 2
    with pytest.raises(UserError, match="modes must be >= 1"):
        policy_config_from_dict({"modes": 0})


# --------------------------------------------------------------------------------------------
# Near steps weighted (optim.step_halflife)
# --------------------------------------------------------------------------------------------


def test_step_halflife_weighs_the_near_future_and_none_is_plain_mse() -> None:
    """The same error on the first and on the last of 20 steps costs 2 ** (19 / h) times more on the first;
    without a half-life the loss is ``F.mse_loss`` itself, bit for bit."""
    import torch

    from training.models import halflife_weights, multimodal_loss, step_weighted_mse

    w = halflife_weights(20, 4.0)
    assert w.shape == (20,) and float(w.mean()) == pytest.approx(1.0, abs=1e-6)
    assert float(w[0] / w[4]) == pytest.approx(2.0) and halflife_weights(20, None) is None
    target = torch.zeros(1, 20, 2)
    first, last = target.clone(), target.clone()
    first[0, 0, 0], last[0, 19, 0] = 1.0, 1.0
    ratio = step_weighted_mse(first, target, w) / step_weighted_mse(last, target, w)
    assert float(ratio) == pytest.approx(2.0 ** (19 / 4.0), rel=1e-5)
    g = torch.Generator().manual_seed(0)
    pred, tgt = torch.randn(4, 20, 2, generator=g), torch.randn(4, 20, 2, generator=g)
    assert torch.equal(step_weighted_mse(pred, tgt, None), torch.nn.functional.mse_loss(pred, tgt))
    # With several hypotheses, the weights decide which one is closest: A misses step 0 by 1, B misses step 19
    # by 1.5. Unweighted, A is closer; with a half-life of 4 steps, B is (its error is on a step that barely counts).
    a, b = target.clone(), target.clone()
    a[0, 0, 0], b[0, 19, 0] = 1.0, 1.5
    trajs, logits = torch.stack([a[0], b[0]])[None], torch.zeros(1, 2)
    for weights, winner in ((None, 0), (w, 1)):
        trajs_ = trajs.clone().requires_grad_(True)
        multimodal_loss(trajs_, logits, target, weights).backward()
        grads = trajs_.grad.abs().sum(dim=(2, 3))[0]  # (K,): the winner takes most of the gradient
        assert int(grads.argmax()) == winner, (weights, grads)


def test_the_halflife_reaches_training_and_its_absence_changes_nothing(data_dir: Path, tmp_path: Path, capsys) -> None:
    """Same seed, same data: a run with a half-life ends with other weights; a run that sets it to null is the
    plain run bit for bit."""
    from safetensors.torch import load_file

    def weights(name: str, *extra: str) -> dict[str, torch.Tensor]:
        rc = train_cli(["downstream", f"data.root={data_dir}", f"run.runs_dir={tmp_path}", *TINY, "optim.epochs=1",
                        "model.kind=goal-only", f"run.name={name}", *extra])
        captured = capsys.readouterr()
        assert rc == 0, captured.err
        return load_file(captured.out.strip().splitlines()[-1])

    plain, null, near = weights("plain"), weights("unset", "optim.step_halflife=null"), weights("near", "optim.step_halflife=3")
    assert plain.keys() == near.keys() == null.keys()
    assert all(torch.equal(plain[k], null[k]) for k in plain)
    assert any(not torch.equal(plain[k], near[k]) for k in plain)


# --------------------------------------------------------------------------------------------
# Training-only augmentation (data.augment_shift_px, data.augment_color)
# --------------------------------------------------------------------------------------------


def test_augmentation_shifts_and_jitters_each_window_as_one() -> None:
    """Every frame of a window gets the same shift and the same jitter (the motion between them is kept); windows
    differ; the draws are a function of the generator's seed; values stay in [0, 1]."""
    from training.downstream.augment import augment_frames, step_generator

    g = torch.Generator().manual_seed(0)
    base = torch.rand(5, 1, 3, 20, 24, generator=g)
    x = base.expand(5, 3, 3, 20, 24).clone()  # three identical frames per window
    x[:, 1] = torch.roll(base[:, 0], 1, dims=-1)  # frame 1: the scene one pixel to the right
    out = augment_frames(x, 3, 0.0, step_generator(7, 11))
    assert out.shape == x.shape
    for i in range(5):  # frame 1 is still frame 0 moved by one pixel, away from the replicated edges
        torch.testing.assert_close(out[i, 1, :, 4:-4, 5:-4], out[i, 0, :, 4:-4, 4:-5])
        torch.testing.assert_close(out[i, 2], out[i, 0])
    found = []
    for i in range(5):  # each window is its input translated by an offset in [-3, 3]^2
        hits = [(dy, dx) for dy in range(-3, 4) for dx in range(-3, 4)
                if torch.equal(out[i, 0, :, 3:-3, 3:-3], base[i, 0, :, 3 + dy : 17 + dy, 3 + dx : 21 + dx])]
        assert len(hits) == 1
        found.append(hits[0])
    assert len(set(found)) > 1  # not one offset for the whole batch
    torch.testing.assert_close(augment_frames(x, 3, 0.0, step_generator(7, 11)), out)  # same seed, same draws
    assert not torch.equal(augment_frames(x, 3, 0.0, step_generator(7, 12)), out)
    jit = augment_frames(x, 0, 0.4, step_generator(7, 11))
    assert jit.min() >= 0 and jit.max() <= 1 and not torch.equal(jit, x)
    assert torch.allclose(jit[:, 2], jit[:, 0])  # identical frames of a window stay identical: one jitter each
    assert torch.equal(augment_frames(x, 0, 0.0, step_generator(7, 11)), x)  # off: the frames as they are


def test_augmented_finetuning_trains_reproducibly_and_differs_from_plain(data_dir: Path, tmp_path: Path) -> None:
    """A finetuning run with augmentation, as a user starts it (``vanp-train downstream ... data.augment_*``), is the
    same run twice (draws seeded by run seed and step) and a different one from the run without (the encoder saw
    other pixels)."""

    def weights(name: str, *extra: str) -> dict[str, torch.Tensor]:
        assert train_cli(["downstream", f"data.root={data_dir}", f"run.runs_dir={tmp_path}", *TINY, "model.mode=finetune",
                          "optim.epochs=1", "optim.max_steps=3", f"run.name={name}", *extra]) == 0
        return load_policy(tmp_path / name / "checkpoints" / "policy.safetensors")[0].state_dict()

    aug = ("data.augment_shift_px=2", "data.augment_color=0.2")
    a, b, plain = weights("a", *aug), weights("b", *aug), weights("plain")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], plain[k]) for k in a if k.startswith("frame_encoder."))
