"""Downstream training: history frames + polar goal -> τF normalized (v, ω), MSE, AdamW.

``train_downstream(cfg) -> run_dir`` is the whole run (the CLI is a thin wrapper):

1. open the dataset, build train/val :class:`WindowIndex` es (split by world), derive the contract;
2. build the policy (:func:`build_policy`): encoder initialized randomly, from local ImageNet weights, or
   from a VANP pretext encoder checkpoint; in ``frozen`` mode p_φ and its projection get
   ``requires_grad=False`` and stay in eval mode (BatchNorm statistics untouched), so they are bit-identical
   after training; the history Transformer trains unless ``model.freeze_history``;
3. train for the configured epochs (frozen p_φ: on embeddings computed once per frame), validate each epoch,
   keep the best-validation (or last) weights;
4. write ``<run>/checkpoints/policy.safetensors`` (weights, resolved config, contract, metrics, provenance),
   ``<run>/config.json``, ``<run>/metrics.json`` and TensorBoard scalars under ``<run>/tb``.

The goal-only and mean-trajectory baselines go through the same function (``model.kind``).
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from export import faults
from export.atomic import atomic_write_json
from export.contract import Contract, GoalSpec
from training.checkpoint import Checkpoint, git_revision, load_checkpoint, save_checkpoint
from training.config import config_diff, migrate_keys, to_dict
from training.dataset.contract import dataset_contract
from training.dataset.format import Dataset, manifest_sha256
from training.dataset.loader import make_loader
from training.dataset.windows import FrameCache, WindowConfig, WindowIndex
from training.device import resolve_device
from training.downstream.augment import augment_frames, step_generator
from training.downstream.baselines import constant_policy, mean_trajectory
from training.downstream.config import DownstreamConfig
from training.errors import ConfigError, UserError
from training.evaluation.score import (
    frame_embeddings,
    horizon_labels,
    needed_frames,
    predict_windows,
    summarize,
    trajectory_metrics,
)
from training.models import (
    EncoderConfig,
    PolicyConfig,
    PolicyModel,
    count_parameters,
    halflife_weights,
    multimodal_loss,
    step_weighted_mse,
)
from training.policy_checkpoint import policy_contract, save_policy
from training.pretext.checkpoint import load_encoder
from training.train_state import load_optimizer, optimizer_tensors, restore_rng, rng_tensors

log = logging.getLogger(__name__)

POLICY_FILE = "policy.safetensors"
RESUME_FILE = "last.safetensors"  # training state for --resume (per epoch, and every run.save_every steps)
RESUME_KIND = "downstream-state"


# --------------------------------------------------------------------------------------------
# Data and contract
# --------------------------------------------------------------------------------------------


def check_geometry(contract: Contract, ds: Dataset, what: str) -> None:
    """Refuse a model whose image size or rate differs from the dataset's."""
    m = ds.manifest
    have = (contract.input.height, contract.input.width, contract.input.rate_hz)
    want = (m.image_height, m.image_width, m.rate_hz)
    if have != want:
        raise UserError(
            f"{what} expects {have[0]}x{have[1]} frames at {have[2]:g} Hz but dataset {ds.root} has "
            f"{want[0]}x{want[1]} at {want[2]:g} Hz; train on data with the same geometry"
        )


def make_index(ds: Dataset, split: str, cfg: DownstreamConfig, cache: FrameCache, contract: Contract, train: bool) -> WindowIndex:
    """Windows of one split; validation/test use a fixed goal: the upper end of the horizon range, or the
    lookahead robots are told to send (``data.goal_send_m``)."""
    d = cfg.data
    lo, hi = d.goal_horizon
    wcfg = WindowConfig(
        n_past=d.n_past,
        n_future=d.n_future,
        goal_horizon=(lo, hi) if train else (hi, hi),
        goal=d.goal,
        goal_lookahead_m=d.goal_lookahead_m if train else (d.goal_send_m, d.goal_send_m),
        goal_chord_margin_m=d.goal_chord_margin_m,
        curate=d.curate,
    )
    index = WindowIndex(ds, split, wcfg, contract.actions, cache=cache)
    if cfg.model.velocity_input:
        index.attach_velocity()
    return index


def goal_spec(cfg: DownstreamConfig, definition: str, base: GoalSpec) -> GoalSpec:
    """The contract's goal section for a model trained on ``definition`` goals (``auto`` resolved)."""
    d = cfg.data
    return replace(base, definition=definition, horizon_steps=d.goal_horizon[1], lookahead_m=d.goal_send_m,
                   lookahead_range_m=tuple(d.goal_lookahead_m), chord_margin_m=d.goal_chord_margin_m,
                   normalization="unit" if definition == "reference" else "none")


# --------------------------------------------------------------------------------------------
# Model construction: initialization and freezing
# --------------------------------------------------------------------------------------------


def load_pretext_encoder(path: Path) -> tuple[dict[str, torch.Tensor], EncoderConfig, Contract]:
    """A VANP pretext encoder checkpoint -> (state with ``frame_encoder.*``/``history.*``, sizes, contract)."""
    if not path.is_file():
        raise UserError(f"model.init: pretext encoder checkpoint {path} does not exist")
    state, enc_cfg, contract = load_encoder(path)
    return dict(state), enc_cfg, contract


def _adapt_positions(pos: torch.Tensor, n_tokens: int) -> torch.Tensor:
    """Pretext positions (1, 1 + τP' [+ extra], d) -> (1, 1 + n_tokens, d): the context slot and the last frames.

    A single-frame policy keeps the position of the current frame t (the last history slot).
    """
    pretext_frames = pos.shape[1] - 1
    if n_tokens > pretext_frames:
        raise UserError(f"policy needs {n_tokens} history positions, the pretext encoder has {pretext_frames}")
    return pos if n_tokens == pretext_frames else torch.cat([pos[:, :1], pos[:, 1 + pretext_frames - n_tokens :]], dim=1)


def load_encoder_state(model: PolicyModel, state: dict[str, torch.Tensor], source: str) -> None:
    """Copy ``frame_encoder.*`` and ``history.*`` from ``state`` into ``model``; every such key must be there."""
    own = model.state_dict()
    wanted = [k for k in own if k.startswith(("frame_encoder.", "history."))]
    missing = [k for k in wanted if k not in state]
    if missing:
        raise UserError(f"{source}: encoder state lacks {missing[:3]} ({len(missing)} keys); not a matching encoder")
    new = {}
    for k in wanted:
        v = state[k]
        if k == "history.pos" and v.shape != own[k].shape:
            # positions were learned for the pretext history length; keep context + the newest frames
            n_tok = own[k].shape[1] - 1
            pretext_frames = v.shape[1] - 1
            v = _adapt_positions(v, n_tok) if n_tok <= pretext_frames else v
        if v.shape != own[k].shape:
            raise UserError(f"{source}: {k} has shape {tuple(v.shape)}, the policy needs {tuple(own[k].shape)}")
        new[k] = v
    model.load_state_dict(new, strict=False)


def torchvision_cached_weights(backbone: str) -> Path:
    """Where torchvision keeps its default ImageNet weights for ``backbone`` once downloaded (never downloads)."""
    import torchvision

    enum = {"resnet18": torchvision.models.ResNet18_Weights, "resnet50": torchvision.models.ResNet50_Weights}[backbone]
    return Path(torch.hub.get_dir()) / "checkpoints" / Path(enum.DEFAULT.url).name


def frozen_parts(model: PolicyModel, cfg: DownstreamConfig) -> list[nn.Module]:
    """The modules that must not change during training."""
    if not model.use_images or cfg.model.mode != "frozen":
        return []
    parts: list[nn.Module] = [model.frame_encoder]
    if cfg.model.freeze_history:
        parts.append(model.history)
    return parts


def set_train_mode(model: PolicyModel, frozen: list[nn.Module]) -> None:
    """``model.train()``, with frozen parts kept in eval mode (BatchNorm uses and keeps its running statistics)."""
    model.train()
    for m in frozen:
        m.eval()


def build_policy(cfg: DownstreamConfig, contract: Contract) -> tuple[PolicyModel, Contract, dict[str, Any]]:
    """The policy for ``cfg`` with its encoder initialized and frozen parts marked -> (model, contract, info).

    ``contract`` is the dataset's; with a VANP init the pretext checkpoint's normalization is used and its
    geometry must equal the dataset's. ``info`` records where the weights came from (for provenance).
    """
    mc = cfg.model
    enc_cfg = mc.encoder
    info: dict[str, Any] = {"init": mc.init}
    state = None
    if mc.uses_images and mc.init_kind == "vanp":
        path = mc.init_path
        assert path is not None
        state, enc_cfg, pre_contract = load_pretext_encoder(path)
        h, w, r = pre_contract.input.height, pre_contract.input.width, pre_contract.input.rate_hz
        d = contract.input
        if (h, w, r) != (d.height, d.width, d.rate_hz):
            raise UserError(
                f"pretext checkpoint {path} was trained on {h}x{w} frames at {r:g} Hz but the dataset has "
                f"{d.height}x{d.width} at {d.rate_hz:g} Hz; pre-train on data with the same geometry"
            )
        contract = replace(contract, input=replace(contract.input, mean=pre_contract.input.mean, std=pre_contract.input.std))
        info["pretext_checkpoint"] = str(path)
        info["pretext_sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    elif mc.uses_images and mc.init_kind == "imagenet":
        if enc_cfg.backbone == "small":
            raise ConfigError("model.init=imagenet needs model.encoder.backbone=resnet18 or resnet50 (not small)")
        if not enc_cfg.imagenet_weights:
            enc_cfg = replace(enc_cfg, imagenet_weights=str(torchvision_cached_weights(enc_cfg.backbone)))
        info["imagenet_weights"] = str(enc_cfg.imagenet_weights)
    elif enc_cfg.imagenet_weights and mc.uses_images:
        raise ConfigError(f"model.encoder.imagenet_weights is set but model.init is {mc.init!r}; use model.init=imagenet")
    pcfg = PolicyConfig(
        encoder=enc_cfg,
        n_frames=mc.tau_p,
        horizon=cfg.data.n_future,
        goal_dim=mc.goal_dim,
        head_hidden=mc.head_hidden,
        use_images=mc.uses_images,
        init_seed=cfg.run.seed,  # every baseline's trainable parts start from the same weights
        goal_normalization="unit" if cfg.data.goal == "reference" else "none",
        modes=mc.modes,
        velocity_input=mc.velocity_input,
    )
    model = PolicyModel(pcfg, contract.input)  # imagenet weights load here, from the local file
    # The saved config must rebuild the model without the weights file (the checkpoint holds the weights).
    model.cfg = replace(pcfg, encoder=replace(enc_cfg, imagenet_weights=None))
    if state is not None:
        load_encoder_state(model, state, str(mc.init_path))
    for part in frozen_parts(model, cfg):
        part.requires_grad_(False)
    provisional = cfg.data.goal if cfg.data.goal != "auto" else "paper"  # auto is resolved on the dataset
    contract = replace(policy_contract(model.cfg, contract), goal=goal_spec(cfg, provisional, contract.goal))
    return model, contract, info


# --------------------------------------------------------------------------------------------
# Optimization
# --------------------------------------------------------------------------------------------


def make_optimizer(model: nn.Module, cfg: DownstreamConfig, total_steps: int) -> tuple[torch.optim.Optimizer, Any]:
    """AdamW over the trainable parameters + linear warm-up and cosine decay."""
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    warm, floor = cfg.optim.warmup_steps, cfg.optim.min_lr_ratio

    def factor(step: int) -> float:
        if warm and step < warm:
            return (step + 1) / warm
        t = min(1.0, (step - warm) / max(1, total_steps - warm))
        return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * t))

    return opt, torch.optim.lr_scheduler.LambdaLR(opt, factor)


def training_step(
    model: PolicyModel,
    batch: dict[str, torch.Tensor],
    tau_p: int,
    opt: torch.optim.Optimizer,
    grad_clip: float,
    embeddings: torch.Tensor | None = None,
    device: torch.device | str = "cpu",
    step_weights: torch.Tensor | None = None,
    augment: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> float:
    """One MSE step on a loader batch; frames are the last ``tau_p`` of the window.

    With ``embeddings`` (frozen p_φ) the batch's frames are looked up by global index instead of encoded.
    ``step_weights`` (τF,): each future step's weight in the loss (``optim.step_halflife``; None: uniform).
    ``augment``: applied to the (B, τP, 3, H, W) [0, 1] frames before they are encoded (``training.downstream.augment``).
    """
    goal = batch["goal"].to(device)
    target = batch["actions"].to(device)  # (B, τF, 2) normalized
    if not model.use_images:
        emb = goal.new_zeros((len(goal), tau_p, 0))
    elif embeddings is not None:
        past = batch["center"][:, None] + torch.arange(-tau_p + 1, 1)[None, :]  # (B, τP) global frame indices
        emb = embeddings[past].to(device)  # (B, τP, E)
    else:
        frames = batch["frames"][:, -tau_p:].to(device)  # (B, τP, H, W, 3) uint8
        x = frames.permute(0, 1, 4, 2, 3).float() / 255.0  # (B, τP, 3, H, W) in [0, 1]
        if augment is not None:
            x = augment(x)
        emb = model.embed_float(x)  # (B, τP, E)
    velocity = batch["velocity"].to(device) if model.cfg.velocity_input else None  # (B, τP, 2) normalized
    if model.cfg.modes == 1:
        loss = step_weighted_mse(model.decode(emb, goal, velocity), target, step_weights)  # (B, τF, 2) vs (B, τF, 2)
    else:
        loss = multimodal_loss(*model.decode_modes(emb, goal, velocity), target, step_weights)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    if grad_clip > 0:
        nn.utils.clip_grad_norm_([p for p in model.parameters() if p.requires_grad], grad_clip)
    opt.step()
    return float(loss.detach())


def light_batches(loader: Any, index: WindowIndex, seed: int) -> Any:
    """The loader's batches (same order, same goal-horizon draws) without copying any pixels.

    For training on precomputed frame embeddings and for the image-free baselines.
    """
    for idx in loader.sampler:  # make_loader: a BatchSampler as the sampler, batch_size=None
        rng = np.random.default_rng((seed, int(idx[0]), len(idx)))  # as WindowBatches draws it
        b = index.batch(np.asarray(idx), rng, images=False)
        yield {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in b.items()}


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------


def _resume_identity(cfg: DownstreamConfig) -> dict[str, Any]:
    """What must not change between a run and its resumption: everything but ``run.*`` (except the seed)."""
    d = to_dict(cfg)
    run = d.pop("run")
    d["seed"] = run["seed"]
    return d


def identity_diff(saved: dict[str, Any], cfg: DownstreamConfig, source: str) -> list[str]:
    """Where a resume state's saved identity and ``cfg``'s differ (``[]``: the state may be resumed).

    An identity written under the old key names reads in the new ones (keys that moved into ``run`` drop out).
    """
    saved = migrate_keys(DownstreamConfig, json.loads(json.dumps(saved)), source)
    saved.pop("run", None)
    return config_diff(saved, _resume_identity(cfg))


@dataclass
class Position:
    """Where a downstream run is: the epoch being run, batches of it done, their losses, and the sampler
    generator's state at the start of that epoch (it draws the epoch's order)."""

    epoch: int = 0
    step_in_epoch: int = 0
    step: int = 0  # optimizer steps done in all
    epoch_losses: list[float] = field(default_factory=list)
    loader_state: torch.Tensor | None = None


def _save_state(path: Path, cfg: DownstreamConfig, model: nn.Module, opt: torch.optim.Optimizer, sched: Any,
                pos: Position, history: list[dict[str, float]], best: dict[str, Any]) -> None:
    """Everything an exact resume needs, after an epoch or mid-epoch: weights, AdamW, schedule, batch order,
    every RNG, the epoch's losses so far, the best epoch's weights."""
    state = {f"model.{k}": v.detach().cpu() for k, v in model.state_dict().items()}
    if best["state"] is not None:
        state.update({f"best.{k}": v.detach().cpu() for k, v in best["state"].items()})
    optim, groups = optimizer_tensors(opt)
    rng, rng_extra = rng_tensors()
    state.update(optim)
    state.update(rng)
    assert pos.loader_state is not None
    state["rng.loader"] = pos.loader_state
    sched_state = {k: v for k, v in sched.state_dict().items() if k != "lr_lambdas"}
    save_checkpoint(path, Checkpoint(
        kind=RESUME_KIND, state=state, config={"identity": _resume_identity(cfg)},
        extra={"next_epoch": pos.epoch, "step_in_epoch": pos.step_in_epoch, "epoch_losses": pos.epoch_losses,
               "step": pos.step, "history": history, "best_epoch": best["epoch"],
               "best_val": best["val"] if math.isfinite(best["val"]) else None,
               "optim_param_groups": groups, "sched": sched_state, "rng": rng_extra},
    ))  # fmt: skip


def _restore_state(path: Path, cfg: DownstreamConfig, model: nn.Module, opt: torch.optim.Optimizer,
                   sched: Any) -> tuple[Position, list[dict[str, float]], dict[str, Any]]:
    """Load :func:`_save_state`'s file into the freshly built run -> (position, history, best)."""
    ckpt = load_checkpoint(path, kind=RESUME_KIND)
    diff = identity_diff(ckpt.config.get("identity", {}), cfg, f"resume state {path}")
    if diff:
        raise UserError(f"{path} was written by a different config: {'; '.join(diff[:4])}")
    st, ex = ckpt.state, ckpt.extra
    model.load_state_dict({k[6:]: v for k, v in st.items() if k.startswith("model.")}, strict=True)
    best_state = {k[5:]: v for k, v in st.items() if k.startswith("best.")} or None
    load_optimizer(opt, st, ex["optim_param_groups"])
    sched.load_state_dict({**ex["sched"], "lr_lambdas": [None] * len(opt.param_groups)})
    restore_rng(st, ex.get("rng", {}))
    bv = ex.get("best_val")
    best = {"epoch": int(ex["best_epoch"]), "val": math.inf if bv is None else float(bv), "state": best_state}
    pos = Position(epoch=int(ex["next_epoch"]), step_in_epoch=int(ex.get("step_in_epoch", 0)), step=int(ex["step"]),
                   epoch_losses=[float(x) for x in ex.get("epoch_losses", [])], loader_state=st["rng.loader"])
    return pos, list(ex["history"]), best


def epoch_batches(loader: Any, index: WindowIndex, seed: int, light: bool, skip: int) -> Any:
    """One epoch's batches (the generator must hold the epoch-start state), the first ``skip`` left out.

    ``skip == 0`` with pixels: the DataLoader itself, as in an uninterrupted run. A resumed epoch draws the
    same order from the sampler and calls the dataset directly: no second DataLoader iterator, whose
    creation would draw a base seed from the global RNG the run restored.
    """
    if light:
        batches = light_batches(loader, index, seed)
        for _ in range(skip):
            next(batches, None)
        yield from batches
    elif skip == 0:
        yield from loader
    else:
        order = iter(loader.sampler)
        for _ in range(skip):
            next(order, None)
        for idx in order:
            yield loader.dataset[idx]


def run_dir_of(cfg: DownstreamConfig) -> Path:
    """The run directory: ``run.dir`` or ``<run.runs_dir>/<run.name>`` (:class:`training.base_config.RunConfig`)."""
    return cfg.run.run_dir


def train_downstream(cfg: DownstreamConfig) -> Path:
    """Train (or, for the mean-trajectory baseline, fit) the policy of ``cfg``; returns the run directory."""
    t0 = time.perf_counter()
    if cfg.run.threads > 0:
        torch.set_num_threads(cfg.run.threads)
    torch.manual_seed(cfg.run.seed)
    np.random.seed(cfg.run.seed)  # noqa: NPY002 - torch/numpy internals that read the global state
    device = resolve_device(cfg.run.device)
    run_dir = cfg.run.run_dir
    (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)

    ds = Dataset.open(cfg.data.root)
    cache = FrameCache(ds, Path(cfg.data.cache_dir) if cfg.data.cache_dir else None)
    base = dataset_contract(ds)
    model, contract, init_info = build_policy(cfg, base)
    model.to(device)
    tau_p = cfg.model.tau_p
    train_idx = make_index(ds, cfg.data.train_split, cfg, cache, contract, train=True)
    contract = replace(contract, goal=goal_spec(cfg, train_idx.goal_definition, contract.goal))
    val_idx = make_index(ds, cfg.data.val_split, cfg, cache, contract, train=False) if cfg.data.val_split else None
    log.info("train %s", train_idx.summary())
    if val_idx is not None:
        log.info("val %s", val_idx.summary())
    frozen = frozen_parts(model, cfg)
    log.info(
        "policy kind=%s init=%s mode=%s frames=%s: %d trainable / %d parameters",
        cfg.model.kind, cfg.model.init, cfg.model.mode, cfg.model.frames,
        count_parameters(model), sum(p.numel() for p in model.parameters()),
    )  # fmt: skip

    history: list[dict[str, float]] = []
    best: dict[str, Any] = {"epoch": -1, "val": math.inf, "state": None}
    step = 0
    epochs = cfg.epochs
    if cfg.model.kind == "mean-trajectory":
        model = constant_policy(model.cfg, contract.input, mean_trajectory(train_idx)).to(device)
        epochs = 0
    embeddings = None
    use_cache = bool(frozen) and model.frame_encoder in frozen and cfg.optim.cache_embeddings
    if epochs and use_cache:
        rows = np.arange(len(train_idx))
        frames = needed_frames(train_idx, rows, tau_p)
        if val_idx is not None:
            frames = np.union1d(frames, needed_frames(val_idx, np.arange(len(val_idx)), tau_p))
        log.info("frozen p_φ: embedding %d frames once", len(frames))
        embeddings = frame_embeddings(model, train_idx, frames, cfg.run.eval_batch_size, device, cfg.run.progress)

    # Selection metric: validation position MSE at the full horizon (mse_pos_5s for τF = 20).
    select_key = f"mse_pos_{horizon_labels(cfg.data.n_future, contract.dt)[-1][1]}"
    resume_path = run_dir / "checkpoints" / RESUME_FILE
    if cfg.run.resume and not resume_path.is_file():
        raise UserError(f"nothing to resume: {resume_path} does not exist")
    writer = None
    if epochs:
        from tqdm import tqdm

        generator = torch.Generator().manual_seed(cfg.run.seed)
        loader = make_loader(train_idx, cfg.optim.batch_size, seed=cfg.run.seed, generator=generator)
        per_epoch = len(loader)
        total = per_epoch * epochs if cfg.optim.max_steps is None else min(per_epoch * epochs, cfg.optim.max_steps)
        opt, sched = make_optimizer(model, cfg, total)
        step_weights = halflife_weights(cfg.data.n_future, cfg.optim.step_halflife)
        pos = Position()
        if cfg.run.resume:
            pos, history, best = _restore_state(resume_path, cfg, model, opt, sched)
            assert pos.loader_state is not None
            generator.set_state(pos.loader_state)
            step = pos.step
            log.info("resumed %s at epoch %d, batch %d (step %d)", resume_path, pos.epoch, pos.step_in_epoch, step)
        if cfg.run.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(run_dir / "tb"), purge_step=step + 1 if step else None)
        bar = tqdm(total=total, initial=step, desc=f"downstream {cfg.run.name}", unit="step", disable=not cfg.run.progress)
        for epoch in range(pos.epoch, epochs):
            if step >= total:
                break
            if epoch != pos.epoch or pos.loader_state is None:  # a new epoch (not the resumed one)
                pos = Position(epoch=epoch, step=step)
            pos.loader_state = generator.get_state()  # the epoch-start state that draws this epoch's order
            set_train_mode(model, frozen)
            losses = pos.epoch_losses
            light = embeddings is not None or not model.use_images
            for batch in epoch_batches(loader, train_idx, cfg.run.seed, light, pos.step_in_epoch):
                aug = None
                if cfg.data.augment_shift_px > 0 or cfg.data.augment_color > 0:
                    aug = functools.partial(augment_frames, shift_px=cfg.data.augment_shift_px,
                                            color=cfg.data.augment_color, generator=step_generator(cfg.run.seed, step))
                loss = training_step(model, batch, tau_p, opt, cfg.optim.grad_clip, embeddings, device, step_weights,
                                     aug)
                sched.step()
                losses.append(loss)
                step += 1
                pos.step, pos.step_in_epoch = step, pos.step_in_epoch + 1
                bar.update(1)
                bar.set_postfix(epoch=epoch, loss=f"{loss:.4f}")
                if writer is not None:
                    writer.add_scalar("train/loss", loss, step)
                if cfg.run.save_every and step % cfg.run.save_every == 0 and pos.step_in_epoch < per_epoch:
                    _save_state(resume_path, cfg, model, opt, sched, pos, history, best)
                faults.point("downstream.step", index=step)  # drills: SIGKILL after step N (docs/reliability.md)
                if step >= total:
                    break
            rec = {"epoch": epoch, "train_loss": float(np.mean(losses)) if losses else math.nan}
            if val_idx is not None:
                p = predict_windows(model, val_idx, tau_p, cfg.run.eval_batch_size, embeddings, device)
                vm = trajectory_metrics(p.pred, p.target, contract.actions, contract.dt)
                rec["val_mse_norm"] = vm[select_key.replace("mse_pos_", "mse_norm_")]
                rec[f"val_{select_key}"] = vm[select_key]
                if writer is not None:
                    writer.add_scalar("val/mse_norm", rec["val_mse_norm"], step)
                    writer.add_scalar(f"val/{select_key}", vm[select_key], step)
                if vm[select_key] < best["val"]:
                    best = {"epoch": epoch, "val": vm[select_key], "state": copy.deepcopy(model.state_dict())}
            history.append(rec)
            log.debug("epoch %s", rec)
            # after the epoch: the generator now holds the next epoch's start state
            _save_state(resume_path, cfg, model, opt, sched,
                        Position(epoch=epoch + 1, step=step, loader_state=generator.get_state()), history, best)
        bar.close()
        if writer is not None:
            writer.close()
        if cfg.optim.select == "best" and best["state"] is not None:
            model.load_state_dict(best["state"])
    model.eval()

    metrics: dict[str, Any] = {
        "epochs": len(history),
        "steps": step,
        "best_epoch": best["epoch"] if cfg.optim.select == "best" and best["state"] is not None else len(history) - 1,
        "select": {"rule": cfg.optim.select, "metric": f"val {select_key}" if cfg.optim.select == "best" else None},
        "history": history,
        "windows": {"train": len(train_idx), "val": len(val_idx) if val_idx is not None else 0},
        "curation": {"train": train_idx.report.to_json()},
        "parameters": {"trainable": count_parameters(model), "total": sum(p.numel() for p in model.parameters())},
    }
    if val_idx is not None:
        p = predict_windows(model, val_idx, tau_p, cfg.run.eval_batch_size, embeddings, device)
        metrics["val"] = trajectory_metrics(p.pred, p.target, contract.actions, contract.dt)
        log.info("val: %s", summarize(metrics["val"]))
    metrics["wall_s"] = round(time.perf_counter() - t0, 2)

    resolved = to_dict(cfg)
    resolved["model"]["encoder"] = to_dict(model.cfg.encoder)  # the sizes actually built (vanp: from the ckpt)
    provenance = {
        "git": git_revision(),
        "dataset": str(Path(cfg.data.root).resolve()),
        "dataset_manifest_sha256": manifest_sha256(ds.root),
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "torch": torch.__version__,
        **init_info,
    }
    ckpt_path = run_dir / "checkpoints" / POLICY_FILE
    save_policy(
        ckpt_path, model.cpu(), contract, config={"downstream": resolved}, metrics=metrics, provenance=provenance
    )
    atomic_write_json(run_dir / "config.json", resolved)
    atomic_write_json(run_dir / "metrics.json", {k: v for k, v in metrics.items()})
    log.info("wrote %s (%.1f s)", ckpt_path, metrics["wall_s"])
    return run_dir
