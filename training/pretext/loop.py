"""The pretext training loop: one CPU or many GPUs (``torchrun``), resumable exactly, read top to bottom.

:func:`train_pretext` opens the dataset, derives the contract from its manifest, builds the model,
AdamW and the warm-up + cosine schedule, and runs epochs of optimizer steps:

    batch (this rank's slice of the global batch) -> augment (seeded by step) -> forward
    -> gather embeddings of all ranks (with gradients) -> VANP loss -> backward -> clip -> AdamW step

Everything random is a function of (seed, epoch, step): the epoch's sample order, the augmentation
draws and the dropout RNG (reseeded every step). So a run killed after a checkpoint and resumed with
``--resume`` produces the same next losses as the uninterrupted run, and DDP over W ranks x b samples
computes the same loss as one process on W x b samples (BatchNorm statistics are synchronized too).

Outputs in ``<run>/`` (rank 0 writes, atomically): ``config.json``, ``contract.json``, ``metrics.jsonl``
(one JSON object per logged step / validation), ``tb/`` (TensorBoard scalars) and ``checkpoints/``:
``last.safetensors`` (kind ``pretext``: model + optimizer state + position, for ``--resume``) and
``encoder.safetensors`` (kind ``encoder``: ``frame_encoder.*`` + ``history.*``, the downstream artifact).
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Iterator
from contextlib import nullcontext
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader, Sampler

from export import faults
from export.atomic import atomic_write_bytes, atomic_write_json
from export.contract import ActionSpec, Contract, GoalSpec, InputSpec, IOSpec
from training.checkpoint import Checkpoint, git_revision, load_checkpoint, save_checkpoint
from training.config import config_diff, migrate_keys, to_dict
from training.dataset.contract import dataset_contract
from training.dataset.format import Dataset, manifest_sha256
from training.dataset.loader import WindowBatches
from training.dataset.windows import WindowConfig, WindowIndex
from training.device import resolve_device
from training.errors import ConfigError, DatasetError, UserError
from training.pretext.augment import Augmenter, to_device_inputs
from training.pretext.checkpoint import (  # noqa: F401 - re-exported: the loop's checkpoint names
    ENCODER_INIT_NAME,
    ENCODER_KIND,
    ENCODER_NAME,
    LAST_NAME,
    PRETEXT_KIND,
    load_encoder,
)
from training.pretext.config import PretextConfig
from training.pretext.distributed import (
    DistInfo,
    barrier,
    cleanup_distributed,
    convert_sync_batchnorm,
    gather_with_grad,
    setup_distributed,
)
from training.pretext.loss import embedding_stats, vanp_loss
from training.pretext.model import PretextModel
from training.pretext.ranges import TARGET_COLUMNS, frame_ranges
from training.train_state import load_optimizer, optimizer_tensors, restore_rng, rng_tensors

log = logging.getLogger(__name__)



# --------------------------------------------------------------------------------------------
# Small pure pieces: seeds, schedule, sampler, contract
# --------------------------------------------------------------------------------------------


def mix_seed(*parts: int) -> int:
    """A well-mixed 63-bit seed from integers (seed, step, salt, ...)."""
    return int(
        np.random.SeedSequence([int(p) for p in parts]).generate_state(2, np.uint64)[0] >> np.uint64(1)
    )


def lr_at(step: int, total: int, warmup: int, lr: float, min_ratio: float) -> float:
    """LR of optimizer step ``step`` (0-based): linear warm-up, then cosine down to lr·min_ratio."""
    if warmup > 0 and step < warmup:
        return lr * (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return lr * (min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


class EpochBatches(Sampler[list[int]]):
    """This rank's slice of every global batch of an epoch; the order depends only on (seed, epoch).

    ``start`` skips the first batches (resuming mid-epoch) without loading them. The last incomplete
    global batch is dropped, so every step has the same batch statistics size.
    """

    def __init__(
        self, n: int, global_batch: int, dist: DistInfo, seed: int, epoch: int, start: int = 0
    ) -> None:
        self.n, self.global_batch, self.dist = n, global_batch, dist
        self.seed, self.epoch, self.start = seed, epoch, start
        self.per_rank = global_batch // dist.world_size

    def __len__(self) -> int:
        return max(0, self.n // self.global_batch - self.start)

    def __iter__(self) -> Iterator[list[int]]:
        g = torch.Generator().manual_seed(mix_seed(self.seed, self.epoch, 7))
        perm = torch.randperm(self.n, generator=g)
        lo = self.dist.rank * self.per_rank
        for i in range(self.start, self.n // self.global_batch):
            batch = perm[i * self.global_batch : (i + 1) * self.global_batch]
            yield batch[lo : lo + self.per_rank].tolist()


def pretext_contract(ds: Dataset, cfg: PretextConfig) -> Contract:
    """The contract of a run: geometry, rate and action limits from the manifest; τP, τF, d from the config.

    Raises :class:`ConfigError` when the manifest does not meet the config's expectations.
    """
    d = cfg.data
    base = Contract(
        input=InputSpec(n_frames=d.n_past),
        actions=ActionSpec(horizon=d.n_future),
        goal=GoalSpec(horizon_steps=d.n_future),
        io=IOSpec(embed_dim=cfg.model.encoder.embed_dim),
    )
    expect = {"data.image_height": d.image_height, "data.image_width": d.image_width, "data.rate_hz": d.rate_hz}
    return dataset_contract(ds, base, expect)


def param_groups(model: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """AdamW groups: decay on matrices/kernels; none on biases, norms, context tokens, positions."""
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (no_decay if p.ndim < 2 or name.endswith((".context", ".pos")) else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


# --------------------------------------------------------------------------------------------
# The run: everything a step needs
# --------------------------------------------------------------------------------------------


@dataclass
class PretextRun:
    """A built pretext run (model, optimizer, data) and its position."""

    cfg: PretextConfig
    dist: DistInfo
    device: torch.device
    contract: Contract
    dataset: Dataset
    manifest_sha: str
    index: WindowIndex
    val_index: WindowIndex | None
    core: PretextModel  # the unwrapped model (checkpoints, encoder export)
    model: nn.Module  # the model the step calls (DDP-wrapped under torchrun)
    optimizer: torch.optim.Optimizer
    augmenter: Augmenter
    run_dir: Path
    steps_per_epoch: int
    total_steps: int
    warmup_steps: int
    step: int = 0  # optimizer steps done
    epoch: int = 0  # current epoch
    step_in_epoch: int = 0  # batches of the current epoch done
    last_metrics: dict[str, float] = field(default_factory=dict)
    val_losses: list[float] = field(default_factory=list)  # val loss after each finished epoch (stop.plateau)
    stopped: str | None = None  # the stop criterion that fired (see stop_reason), once one has

    @property
    def ckpt_dir(self) -> Path:
        """``<run>/checkpoints``."""
        return self.run_dir / "checkpoints"

    @property
    def per_rank_batch(self) -> int:
        """Samples per rank and step."""
        return self.cfg.optim.batch_size // self.dist.world_size


def _window_index(ds: Dataset, split: str, cfg: PretextConfig, contract: Contract) -> WindowIndex:
    n, f = cfg.data.n_past, cfg.data.n_future
    wcfg = WindowConfig(n_past=n, n_future=f, goal_horizon=(f, f), curate=cfg.data.curate)
    index = WindowIndex(ds, split, wcfg, contract.actions)
    if cfg.loss.range_weight > 0:  # the auxiliary term's targets, per frame of this split (training.pretext.ranges)
        spec = contract.input
        index.frame_extras["ranges"] = frame_ranges(ds, index.cache.offsets, index.cache.frames.shape[0],
                                                    ds.split_ids(split), spec.height, spec.width)
    return index


def build_run(cfg: PretextConfig, dist: DistInfo | None = None) -> PretextRun:
    """Open data, build model and optimizer, and (with ``run.resume``) restore the last checkpoint."""
    dist = dist or DistInfo()
    device = resolve_device(cfg.run.device, dist.local_rank)
    o = cfg.optim
    if (
        o.batch_size % (dist.world_size * o.accumulate) != 0
        or o.batch_size // (dist.world_size * o.accumulate) < 1
    ):
        raise ConfigError(
            f"optim.batch_size ({o.batch_size}) must be divisible by world size ({dist.world_size}) x "
            f"optim.accumulate ({o.accumulate})"
        )
    if o.batch_size // o.accumulate < 2:
        raise ConfigError("each (gathered) micro-batch needs >= 2 samples for VICReg statistics")
    run_dir = cfg.run.run_dir
    last = run_dir / "checkpoints" / LAST_NAME
    if cfg.run.resume and not last.is_file():
        raise UserError(f"nothing to resume: checkpoint {last} does not exist")
    if not cfg.run.resume and last.is_file() and not cfg.run.overwrite:
        raise UserError(
            f"{run_dir} already holds a checkpoint ({last.name}); pass --resume to continue it, "
            "run.overwrite=true to start over, or another run.name"
        )

    ds = Dataset.open(cfg.data.root)
    contract = pretext_contract(ds, cfg)
    # Rank 0 decodes the frame cache first; the others then find it on disk.
    if dist.is_main:
        index = _window_index(ds, cfg.data.train_split, cfg, contract)
    barrier()
    if not dist.is_main:
        index = _window_index(ds, cfg.data.train_split, cfg, contract)
    val_index = None
    if cfg.data.val_split:
        try:
            val_index = _window_index(ds, cfg.data.val_split, cfg, contract)
            if len(val_index) < 2 * dist.world_size:
                raise DatasetError(f"split {cfg.data.val_split!r} has only {len(val_index)} windows")
        except DatasetError as exc:
            log.warning("no validation loss: %s", exc)
            val_index = None
    steps_per_epoch = len(index) // o.batch_size
    if steps_per_epoch == 0:
        raise DatasetError(
            f"{ds.root}: split {cfg.data.train_split!r} has {len(index)} windows, "
            f"fewer than optim.batch_size={o.batch_size}"
        )

    torch.manual_seed(mix_seed(cfg.run.seed, 0, 1))  # initialization is identical on every rank
    use_goal, use_action = cfg.loss.lam > 0, cfg.loss.lam < 1
    core = PretextModel(cfg.model, contract.input, contract.actions.horizon, use_goal, use_action,
                        range_columns=TARGET_COLUMNS if cfg.loss.range_weight > 0 else 0).to(device)
    model: nn.Module = core
    if dist.enabled:
        convert_sync_batchnorm(core)
        model = nn.parallel.DistributedDataParallel(
            core, device_ids=[device.index] if device.type == "cuda" else None
        )
    fused = device.type == "cuda"
    optimizer = torch.optim.AdamW(param_groups(core, o.weight_decay), lr=o.lr, betas=o.betas, fused=fused)
    run = PretextRun(
        cfg=cfg,
        dist=dist,
        device=device,
        contract=contract,
        dataset=ds,
        manifest_sha=manifest_sha256(ds.root),
        index=index,
        val_index=val_index,
        core=core,
        model=model,
        optimizer=optimizer,
        augmenter=Augmenter(cfg.augment, contract.actions, device),
        run_dir=run_dir,
        steps_per_epoch=steps_per_epoch,
        total_steps=steps_per_epoch * o.epochs,
        warmup_steps=round(o.warmup_epochs * steps_per_epoch),
    )
    if cfg.run.resume:
        _restore(run, last)
    return run


# --------------------------------------------------------------------------------------------
# One optimizer step, validation
# --------------------------------------------------------------------------------------------


def _autocast(run: PretextRun) -> Any:
    if run.device.type == "cuda" and run.cfg.run.amp:
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return nullcontext()


def _loss_of(run: PretextRun, x: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Forward one (micro-)batch, gather every rank's embeddings, VANP loss on the whole batch."""
    with _autocast(run):
        emb = run.model(x["frames"], x.get("goal_image"), x["actions"])
    z_i = gather_with_grad(emb["image"].float())
    z_g = gather_with_grad(emb["goal"].float()) if "goal" in emb else None
    z_a = gather_with_grad(emb["action"].float()) if "action" in emb else None
    terms = vanp_loss(z_i, z_g, z_a, run.cfg.loss)
    if "ranges" in emb:  # the auxiliary range term; its targets were read at the columns each frame shows
        mse = F.mse_loss(emb["ranges"].float(), x["ranges"])
        terms["range/mse"] = mse.detach()
        terms["loss"] = terms["loss"] + run.cfg.loss.range_weight * mse
    terms["repr_std/image"] = gather_with_grad(emb["repr_image"].detach().float()).std(dim=0).mean()
    # p_φ's frame embeddings (every history frame of the batch) and the history output Z^i: per-dimension
    # std and effective rank, the collapse monitors the downstream encoder actually inherits.
    frames = gather_with_grad(emb["frame_tokens"].float()).flatten(0, 1)  # (B·τP, d)
    terms.update(embedding_stats(frames, "frames"))
    terms.update(embedding_stats(gather_with_grad(emb["repr_image"].detach().float()), "repr"))
    return terms


def train_step(run: PretextRun, batch: dict[str, torch.Tensor], step: int) -> dict[str, torch.Tensor]:
    """One optimizer step on this rank's slice of global step ``step``; returns detached scalar tensors."""
    cfg, o = run.cfg, run.cfg.optim
    run.model.train()
    # Dropout RNG: a function of the step, so a resumed run draws the same masks.
    torch.manual_seed(mix_seed(cfg.run.seed, step, 1000 + run.dist.rank))
    b = run.per_rank_batch
    rows = slice(run.dist.rank * b, (run.dist.rank + 1) * b)
    x = run.augmenter(batch, mix_seed(cfg.run.seed, step, 2), rows=rows, total=o.batch_size)
    lr = lr_at(step, run.total_steps, run.warmup_steps, o.lr, o.min_lr_ratio)
    for group in run.optimizer.param_groups:
        group["lr"] = lr
    run.optimizer.zero_grad(set_to_none=True)  # the optimizer we step is the one we zero
    micro = b // o.accumulate
    sums: dict[str, torch.Tensor] = {}
    for k in range(o.accumulate):
        part = {key: v[k * micro : (k + 1) * micro] for key, v in x.items()}
        sync = k == o.accumulate - 1 or not run.dist.enabled
        with nullcontext() if sync else run.model.no_sync():  # type: ignore[operator]
            terms = _loss_of(run, part)
            (terms["loss"] / o.accumulate).backward()
        for key, v in terms.items():
            sums[key] = sums.get(key, 0) + v.detach() / o.accumulate
    params = [p for g in run.optimizer.param_groups for p in g["params"]]
    if o.grad_clip > 0:
        sums["grad_norm"] = torch.nn.utils.clip_grad_norm_(params, o.grad_clip).detach()
    run.optimizer.step()
    sums["lr"] = torch.tensor(lr)
    return sums


@torch.no_grad()
def evaluate(run: PretextRun) -> dict[str, float]:
    """Mean VANP loss terms on the validation split (eval mode, no augmentation, fixed batches).

    With the range term also ``val/range/r2``: 1 − its MSE / the MSE of predicting each column's mean range
    over the same validation frames (0 = no better than the mean, 1 = exact).
    """
    if run.val_index is None:
        return {}
    run.model.eval()
    n = len(run.val_index)
    gb = min(run.cfg.optim.batch_size, n - n % run.dist.world_size)
    b = gb // run.dist.world_size
    totals: dict[str, float] = {}
    targets: list[torch.Tensor] = []
    count = 0
    ds = WindowBatches(run.val_index, seed=run.cfg.run.seed)
    for i in range(n // gb):
        lo = i * gb + run.dist.rank * b
        x = to_device_inputs(ds[list(range(lo, lo + b))], run.device)
        terms = _loss_of(run, x)
        for k, v in terms.items():
            totals[k] = totals.get(k, 0.0) + float(v)
        if "ranges" in x:
            targets.append(x["ranges"].flatten(0, 1))  # (B·τP, K)
        count += 1
    out = {f"val/{k}": v / count for k, v in totals.items()}
    if targets:
        spread = float(torch.cat(targets).var(dim=0, unbiased=False).mean())
        out["val/range/r2"] = 1.0 - out["val/range/mse"] / spread if spread > 0 else math.nan
    return out


# --------------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------------


def _provenance(run: PretextRun) -> dict[str, Any]:
    return {
        "git_revision": git_revision(),
        "dataset_root": str(run.dataset.root),
        "dataset_manifest_sha256": run.manifest_sha,
        "torch": torch.__version__,
        "world_size": run.dist.world_size,
        "device": str(run.device),
        "saved_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def _encoder_config_dict(cfg: PretextConfig) -> dict[str, Any]:
    # The weights are in the file; a downstream rebuild must not try to load ImageNet weights again.
    return to_dict(replace(cfg.model.encoder, imagenet_weights=None))


def save(run: PretextRun) -> None:
    """Write ``last.safetensors`` (resume) and ``encoder.safetensors`` (downstream) atomically; rank 0."""
    if not run.dist.is_main:
        return
    cfg = run.cfg
    state = {f"model.{k}": v.detach().cpu() for k, v in run.core.state_dict().items()}
    optim, groups = optimizer_tensors(run.optimizer)
    rng, rng_extra = rng_tensors()  # every draw is reseeded per step; saved so nothing else can drift
    state.update(optim)
    state.update(rng)
    config = {"pretext": to_dict(cfg), "encoder": _encoder_config_dict(cfg), "n_frames": cfg.data.n_past}
    position = {"step": run.step, "epoch": run.epoch, "step_in_epoch": run.step_in_epoch}
    provenance = _provenance(run)
    save_checkpoint(
        run.ckpt_dir / LAST_NAME,
        Checkpoint(
            kind=PRETEXT_KIND,
            state=state,
            config=config,
            contract=run.contract.to_dict(),
            metrics=run.last_metrics,
            provenance=provenance,
            extra={
                "position": position,
                "optim_param_groups": groups,
                "steps_per_epoch": run.steps_per_epoch,
                "val_losses": run.val_losses,
                "stopped": run.stopped,
                "rng": rng_extra,
            },
        ),
    )
    save_encoder(run, ENCODER_NAME, config, provenance)


def save_encoder(run: PretextRun, name: str, config: dict[str, Any] | None = None,
                 provenance: dict[str, Any] | None = None) -> None:
    """Write the policy-compatible encoder (kind ``encoder``) as ``checkpoints/<name>``; rank 0."""
    if not run.dist.is_main:
        return
    cfg = run.cfg
    config = config or {"pretext": to_dict(cfg), "encoder": _encoder_config_dict(cfg), "n_frames": cfg.data.n_past}
    provenance = provenance or _provenance(run)
    position = {"step": run.step, "epoch": run.epoch, "step_in_epoch": run.step_in_epoch}
    save_checkpoint(
        run.ckpt_dir / name,
        Checkpoint(
            kind=ENCODER_KIND,
            state={k: v.detach().cpu() for k, v in run.core.encoder_state().items()},
            config={**config, "goal_mode": cfg.model.goal_mode},
            contract=run.contract.to_dict(),
            metrics=run.last_metrics,
            provenance=provenance,
            extra={"position": position},
        ),
    )


def _restore(run: PretextRun, path: Path) -> None:
    """Load model, optimizer, position from ``last.safetensors``; refuse another config or dataset."""
    ckpt = load_checkpoint(path, kind=PRETEXT_KIND)
    saved = migrate_keys(PretextConfig, dict(ckpt.config.get("pretext", {})), f"checkpoint {path}")
    now = to_dict(run.cfg)
    # The run section, the dataset's location and the worker count may change; the dataset itself may not
    # (checked by its manifest hash below).
    for d in (saved, now):
        d.pop("run", None)
        d.get("data", {}).pop("root", None)
        d.get("data", {}).pop("num_workers", None)
    diff = config_diff(saved, now)
    if diff:
        raise UserError(f"checkpoint {path} was written by a different config: {'; '.join(diff[:4])}")
    sha = ckpt.provenance.get("dataset_manifest_sha256")
    if sha != run.manifest_sha:
        raise UserError(
            f"checkpoint {path} was trained on another dataset (manifest sha256 {str(sha)[:12]}…, "
            f"{run.dataset.root} has {run.manifest_sha[:12]}…)"
        )
    model_state = {k[len("model.") :]: v for k, v in ckpt.state.items() if k.startswith("model.")}
    run.core.load_state_dict(model_state, strict=True)
    load_optimizer(run.optimizer, ckpt.state, ckpt.extra["optim_param_groups"], run.device)
    restore_rng(ckpt.state, ckpt.extra.get("rng", {}))
    pos = ckpt.extra["position"]
    run.step, run.epoch, run.step_in_epoch = int(pos["step"]), int(pos["epoch"]), int(pos["step_in_epoch"])
    run.last_metrics = dict(ckpt.metrics)
    run.val_losses = [float(x) for x in ckpt.extra.get("val_losses", [])]
    run.stopped = ckpt.extra.get("stopped")
    if run.stopped and run.stopped.startswith("step_budget"):
        run.stopped = None  # the budget (run.max_steps) may be raised on resume; a criterion's stop is final
    log.info("resumed %s at step %d (epoch %d, batch %d)", path, run.step, run.epoch, run.step_in_epoch)


# --------------------------------------------------------------------------------------------
# Logging
# --------------------------------------------------------------------------------------------


class _Logger:
    """metrics.jsonl + TensorBoard on rank 0; on resume, entries past the checkpoint are dropped."""

    def __init__(self, run: PretextRun) -> None:
        self.enabled = run.dist.is_main
        self.path = run.run_dir / "metrics.jsonl"
        self.tb = None
        if not self.enabled:
            return
        if self.path.is_file():
            keep = [
                ln
                for ln in self.path.read_text().splitlines()
                if ln and json.loads(ln).get("step", 0) <= run.step
            ]
            atomic_write_bytes(
                self.path, "".join(ln + "\n" for ln in keep).encode() if run.cfg.run.resume else b""
            )
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run.run_dir / "tb"), purge_step=run.step + 1 if run.step else None)
        except ImportError:  # tensorboard is in the train extra; metrics.jsonl still works
            log.warning("tensorboard is not installed: scalars go to metrics.jsonl only")

    def write(self, step: int, epoch: int, scalars: dict[str, float]) -> None:
        if not self.enabled:
            return
        with self.path.open("a") as f:
            f.write(json.dumps({"step": step, "epoch": epoch, **scalars}) + "\n")
        if self.tb is not None:
            for k, v in scalars.items():
                self.tb.add_scalar(k if "/" in k else f"train/{k}", v, step)

    def stop(self, step: int, epoch: int, reason: str) -> None:
        """Record which stop criterion ended the run (a ``stop`` line in metrics.jsonl, TensorBoard text)."""
        if not self.enabled:
            return
        log.info("pretext stops at step %d (epoch %d): %s", step, epoch, reason)
        with self.path.open("a") as f:
            f.write(json.dumps({"step": step, "epoch": epoch, "stop": reason}) + "\n")
        if self.tb is not None:
            self.tb.add_text("stop", reason, step)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------


def stop_reason(cfg: PretextConfig, val: dict[str, float], val_losses: list[float]) -> str | None:
    """The early-stop criterion that fires after an epoch's validation, or None (see ``StopConfig``).

    ``val_losses`` holds the validation loss after every finished epoch, this one last.
    """
    st = cfg.stop
    if st.val_std is not None and val.get("val/std/image", 0.0) >= st.val_std:
        return f"val_std: validation std/image {val['val/std/image']:.3f} >= {st.val_std}"
    k = st.plateau_epochs
    if st.plateau is not None and len(val_losses) > k:
        old, new = val_losses[-1 - k], val_losses[-1]
        change = abs(new - old) / max(abs(old), 1e-12)
        if change < st.plateau:
            return f"plateau: validation loss changed {change:.2%} over {k} epochs (< {st.plateau:.0%})"
    return None


def budget_reason(run: PretextRun, max_steps: int) -> str:
    """Why a run that no criterion stopped ended: its epochs or its step cap."""
    if run.cfg.run.max_steps is not None and run.step >= run.cfg.run.max_steps and run.step < run.total_steps:
        return f"step_budget: run.max_steps={run.cfg.run.max_steps} reached"
    return f"step_budget: optim.epochs={run.cfg.optim.epochs} done ({run.step} steps)"


def make_epoch_loader(run: PretextRun, epoch: int, start: int = 0) -> DataLoader:
    """This rank's batches of ``epoch`` from batch ``start`` on (uint8 CPU tensors; augmented on-device)."""
    sampler = EpochBatches(len(run.index), run.cfg.optim.batch_size, run.dist, run.cfg.run.seed, epoch, start)
    ds = WindowBatches(run.index, seed=mix_seed(run.cfg.run.seed, epoch, 3))
    return DataLoader(
        ds,
        batch_size=None,
        sampler=sampler,
        num_workers=run.cfg.data.num_workers,
        pin_memory=run.device.type == "cuda",
    )


def train_pretext(cfg: PretextConfig) -> Path:
    """Train (or, with ``cfg.run.resume``, continue) a pretext run; returns its run directory."""
    wants_cuda = cfg.run.device.startswith("cuda") or (cfg.run.device == "auto" and torch.cuda.is_available())
    dist = setup_distributed("cuda" if wants_cuda else "cpu")  # nccl on GPUs, gloo on CPUs
    try:
        return _train(cfg, dist)
    finally:
        cleanup_distributed()


def _train(cfg: PretextConfig, dist: DistInfo) -> Path:
    from tqdm import tqdm

    if torch.cuda.is_available():
        torch.backends.cudnn.benchmark = True
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    run = build_run(cfg, dist)
    if dist.is_main:
        run.run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(run.run_dir / "config.json", to_dict(cfg))
        atomic_write_json(run.run_dir / "contract.json", run.contract.to_dict())
        log.info(
            "pretext run %s: %s windows=%d batch=%d steps/epoch=%d epochs=%d world=%d device=%s",
            run.run_dir,
            run.index.summary(),
            len(run.index),
            cfg.optim.batch_size,
            run.steps_per_epoch,
            cfg.optim.epochs,
            dist.world_size,
            run.device,
        )
    logger = _Logger(run)
    max_steps = min(run.total_steps, cfg.run.max_steps or run.total_steps)
    bar = tqdm(
        total=max_steps, initial=run.step, desc="pretext", disable=not (dist.is_main and cfg.run.progress)
    )
    t_data, t_step, n_timed = 0.0, 0.0, 0
    saved_at = -1
    try:
        if run.step == 0:
            save_encoder(run, ENCODER_INIT_NAME)  # the untrained encoder: the random baseline's weights
            if run.val_index is not None:  # the untrained baseline, for the learning curve
                logger.write(0, 0, evaluate(run))
        while run.stopped is None and run.step < max_steps and run.epoch < cfg.optim.epochs:
            loader = make_epoch_loader(run, run.epoch, run.step_in_epoch)
            t0 = time.perf_counter()
            for batch in loader:
                t1 = time.perf_counter()
                terms = train_step(run, batch, run.step)
                run.step += 1
                run.step_in_epoch += 1
                t2 = time.perf_counter()
                t_data, t_step, n_timed = t_data + (t1 - t0), t_step + (t2 - t0), n_timed + 1
                if run.step % cfg.run.log_every == 0 or run.step == max_steps:
                    scalars = {k: float(v) for k, v in terms.items()}
                    scalars["time/data_fraction"] = t_data / max(t_step, 1e-9)
                    scalars["time/step_s"] = t_step / n_timed
                    t_data, t_step, n_timed = 0.0, 0.0, 0
                    run.last_metrics = scalars
                    logger.write(run.step, run.epoch, scalars)
                    bar.set_postfix(loss=f"{scalars['loss']:.3f}", lr=f"{scalars['lr']:.2e}")
                bar.update(1)
                if cfg.run.save_every and run.step % cfg.run.save_every == 0:
                    save(run)
                    saved_at = run.step
                faults.point("pretext.step", index=run.step)  # drills: SIGKILL after step N (docs/reliability.md)
                if run.step >= max_steps:
                    break
                t0 = time.perf_counter()
            if run.step_in_epoch >= run.steps_per_epoch:  # the epoch is complete
                run.epoch += 1
                run.step_in_epoch = 0
                val = evaluate(run)
                if val:
                    run.last_metrics = {**run.last_metrics, **val}
                    logger.write(run.step, run.epoch, val)
                    log.info("epoch %d: val loss %.4f", run.epoch, val["val/loss"])
                    run.val_losses.append(val["val/loss"])
                    run.stopped = stop_reason(cfg, val, run.val_losses)
                    if run.stopped is not None:
                        logger.stop(run.step, run.epoch, run.stopped)
                if not cfg.run.save_every:
                    save(run)
                    saved_at = run.step
        if run.stopped is None and (run.step >= max_steps or run.epoch >= cfg.optim.epochs):
            run.stopped = budget_reason(run, max_steps)
            logger.stop(run.step, run.epoch, run.stopped)
            saved_at = -1  # the checkpoint must record why the run ended
        if saved_at != run.step:
            save(run)
        if dist.is_main and run.stopped is not None:
            atomic_write_json(run.run_dir / "stop.json", {"reason": run.stopped, "step": run.step, "epoch": run.epoch})
    finally:
        bar.close()
        logger.close()
    barrier()
    return run.run_dir
