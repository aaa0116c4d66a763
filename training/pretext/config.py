"""The typed pretext config: ``PretextConfig{data, model, loss, augment, optim, run}``.

Loaded with :func:`training.config.load_config` from ``training/configs/pretext-*.yaml`` plus dotted
overrides. Every field carries its unit/meaning; ``__post_init__`` refuses inconsistent sizes with a
:class:`~training.errors.ConfigError` naming the key. Input geometry is *not* configured here: it comes
from the dataset manifest (the contract); ``data.image_height``/``image_width``/``rate_hz`` are only
expectations that a dataset must meet.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from training import base_config as base
from training.errors import ConfigError
from training.models import EncoderConfig

GOAL_MODES = ("out", "in")
OBJECTIVES = ("vicreg", "barlowtwins")


@dataclass
class DataConfig(base.DataConfig):
    """Which dataset and which windows (root, splits, n_past, n_future, curate: :mod:`training.base_config`)."""

    num_workers: int = 0  # DataLoader worker processes (batches are assembled from a memmap: cheap)
    # Expectations on the dataset (None = accept what the manifest says). A mismatch is refused.
    image_height: int | None = None  # pixels
    image_width: int | None = None  # pixels
    rate_hz: float | None = None  # frame cadence

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.num_workers < 0:
            raise ConfigError(f"data.num_workers must be >= 0, got {self.num_workers}")


@dataclass
class ActionEncoderConfig:
    """f_ξ: the action TransformerEncoder over the τF future (v, ω) pairs."""

    width: int = 512  # Transformer width (paper: Z^a in R^512); projected to encoder.embed_dim if different
    n_layers: int = 4  # paper: 4
    n_heads: int = 4  # paper: 4
    ff_dim: int = 2048  # feed-forward width
    dropout: float = 0.1

    def __post_init__(self) -> None:
        if self.width <= 0 or self.n_heads <= 0 or self.width % self.n_heads != 0:
            raise ConfigError(
                f"model.action.width ({self.width}) must be positive and divisible by "
                f"model.action.n_heads ({self.n_heads})"
            )
        if self.n_layers < 1 or self.ff_dim < 1:
            raise ConfigError("model.action.n_layers and model.action.ff_dim must be >= 1")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"model.action.dropout must be in [0, 1), got {self.dropout}")


@dataclass
class PretextModelConfig:
    """Sizes of the pretext model; the vision side is the same EncoderConfig the policy uses."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    action: ActionEncoderConfig = field(default_factory=ActionEncoderConfig)
    # Projector (expander) widths after the 512-d embedding: 3 linear layers -> 1024 (paper).
    projector: tuple[int, ...] = (1024, 1024, 1024)
    projector_bn: bool = True  # BatchNorm between projector layers (VICReg's expander)
    shared_projector: bool = False  # one projector for all branches (the reference code) vs one per branch
    # "out": the goal image is only a target Z^g (GoalOut, paper default); "in": it is an extra token of
    # the image Transformer (GoalIn ablation) and therefore cannot also be a target (needs loss.lam = 0).
    goal_mode: str = "out"

    def __post_init__(self) -> None:
        if self.goal_mode not in GOAL_MODES:
            raise ConfigError(f"model.goal_mode must be one of {GOAL_MODES}, got {self.goal_mode!r}")
        if len(self.projector) < 1 or min(self.projector) < 1:
            raise ConfigError(f"model.projector must list >= 1 positive widths, got {list(self.projector)}")


@dataclass
class LossConfig:
    """L = lam * J(Z^i, Z^g) + (1 - lam) * J(Z^i, Z^a), J = VICReg (default) or BarlowTwins."""

    lam: float = 0.7  # λ: weight of the goal-image term (reference configuration's weighting)
    # J: "vicreg" (the paper's choice; sim/var/cov/gamma/eps below) or "barlowtwins" (Zbontar et al. 2021,
    # the comparison of the paper's Table 2; lambda_offdiag and bt_eps below, sim/var/cov unused).
    objective: str = "vicreg"
    lambda_offdiag: float = 5e-3  # BarlowTwins' λ on the squared off-diagonal cross-correlations (its paper)
    bt_eps: float = 1e-5  # BarlowTwins: added to the per-dimension batch variance before standardizing
    sim: float = 25.0  # μ1 invariance
    var: float = 25.0  # μ2 variance
    cov: float = 1.0  # μ3 covariance
    gamma: float = 1.0  # target standard deviation of every embedding dimension
    eps: float = 1e-4  # inside the sqrt of the variance term
    # Weight of the auxiliary range term (training.pretext.ranges): each history frame's embedding predicts how
    # far the static scene is along 16 image columns (built-in-world data only). 0 = the paper's objective.
    range_weight: float = 0.0

    def __post_init__(self) -> None:
        if not self.range_weight >= 0.0:
            raise ConfigError(f"loss.range_weight must be >= 0, got {self.range_weight}")
        if not 0.0 <= self.lam <= 1.0:
            raise ConfigError(f"loss.lam must be in [0, 1], got {self.lam}")
        if self.objective not in OBJECTIVES:
            raise ConfigError(f"loss.objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if self.lambda_offdiag < 0 or self.bt_eps <= 0:
            raise ConfigError("loss.lambda_offdiag must be >= 0 and loss.bt_eps > 0")
        if min(self.sim, self.var, self.cov) < 0 or self.eps <= 0 or self.gamma <= 0:
            raise ConfigError("loss.sim/var/cov must be >= 0 and loss.eps, loss.gamma > 0")


@dataclass
class AugmentConfig:
    """VICReg-style augmentations, batch-wise on the device; each switchable (probability 0 = off)."""

    enabled: bool = True  # master switch
    crop: bool = True  # random resized crop, keeping the frame's aspect ratio
    crop_scale: tuple[float, float] = (0.5, 1.0)  # area fraction of the crop
    # One crop per sample (default): the same window of every history frame, so the motion between frames
    # — what the action term must explain — survives. True = an independent crop per frame (the reference
    # code's behaviour), which adds inter-frame variation but scrambles that motion.
    crop_per_frame: bool = False
    jitter_p: float = 0.8  # colour jitter probability
    brightness: float = 0.4
    contrast: float = 0.4
    saturation: float = 0.2
    hue: float = 0.1  # fraction of a full turn, rotated in YIQ space
    grayscale_p: float = 0.2
    blur_p: float = 0.5  # VICReg uses 1.0 / 0.1 for its two views; one view here, so the mean
    blur_sigma: tuple[float, float] = (0.1, 2.0)  # pixels
    blur_kernel: int = 9  # odd; ~10 % of the image height as in VICReg (23 px at 224)
    solarize_p: float = 0.1  # VICReg: 0.0 / 0.2 for its two views
    photometric_per_frame: bool = False  # independent jitter/gray/blur/solarize per history frame
    flip_p: float = (
        0.5  # horizontal flip of the WHOLE sample: frames, goal image, ω and goal bearing mirrored
    )

    def __post_init__(self) -> None:
        for name in ("jitter_p", "grayscale_p", "blur_p", "solarize_p", "flip_p"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(
                    f"augment.{name} must be a probability in [0, 1], got {getattr(self, name)}"
                )
        lo, hi = self.crop_scale
        if not 0.0 < lo <= hi <= 1.0:
            raise ConfigError(
                f"augment.crop_scale must satisfy 0 < lo <= hi <= 1, got {list(self.crop_scale)}"
            )
        if self.blur_kernel < 1 or self.blur_kernel % 2 == 0:
            raise ConfigError(f"augment.blur_kernel must be a positive odd number, got {self.blur_kernel}")
        if not 0.0 < self.blur_sigma[0] <= self.blur_sigma[1]:
            raise ConfigError(f"augment.blur_sigma must satisfy 0 < lo <= hi, got {list(self.blur_sigma)}")


@dataclass
class OptimConfig(base.OptimConfig):
    """AdamW with linear warm-up and cosine decay, per optimizer step (shared fields: :mod:`training.base_config`)."""

    min_lr_ratio: float = 0.01  # cosine floor, as a fraction of lr
    weight_decay: float = 0.03  # on weight matrices/kernels only (not biases, norms, tokens)
    betas: tuple[float, float] = (0.9, 0.999)
    warmup_epochs: float = 5.0  # linear warm-up length, in epochs (fractions allowed)
    epochs: int = 200  # paper: 200
    batch_size: int = 2048  # GLOBAL samples per optimizer step, over all ranks (paper: 2048)
    # Split each rank's batch into this many micro-batches and accumulate gradients. NOT equivalent to a
    # larger batch: VICReg's variance/covariance statistics then come from each micro-batch only.
    accumulate: int = 1
    grad_clip: float = 1.0  # max global gradient norm; 0 = off

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.lr <= 0 or self.epochs < 1 or self.accumulate < 1:
            raise ConfigError("optim.lr must be > 0 and optim.epochs, optim.accumulate >= 1")
        if self.batch_size < 2:
            raise ConfigError(
                f"optim.batch_size must be >= 2 (VICReg needs batch statistics), got {self.batch_size}"
            )
        if self.batch_size % self.accumulate != 0 or self.batch_size // self.accumulate < 2:
            raise ConfigError(
                f"optim.batch_size ({self.batch_size}) must split into optim.accumulate ({self.accumulate}) "
                f"micro-batches of >= 2 samples"
            )
        if self.grad_clip < 0 or self.warmup_epochs < 0 or not 0 <= self.min_lr_ratio <= 1:
            raise ConfigError(
                "optim.grad_clip, optim.warmup_epochs must be >= 0 and optim.min_lr_ratio in [0, 1]"
            )


@dataclass
class StopConfig:
    """When the pretext stops before its step budget (checked after each epoch's validation).

    The budget itself is ``optim.epochs`` (capped by ``run.max_steps``). Whichever criterion fires first is
    logged (``stop`` in metrics.jsonl, ``stop.json``, the checkpoint) and a resumed run does not go on.
    """

    # Stop when the validation std of the projected history embedding (VICReg's variance target is 1)
    # reaches this: the embedding has left the collapsed regime. None = off.
    val_std: float | None = None
    # Stop when the validation loss changed by less than this fraction over the last plateau_epochs epochs.
    plateau: float | None = None
    plateau_epochs: int = 2

    def __post_init__(self) -> None:
        if self.val_std is not None and self.val_std <= 0:
            raise ConfigError(f"stop.val_std must be > 0 or null, got {self.val_std}")
        if self.plateau is not None and self.plateau <= 0:
            raise ConfigError(f"stop.plateau must be > 0 or null, got {self.plateau}")
        if self.plateau_epochs < 1:
            raise ConfigError(f"stop.plateau_epochs must be >= 1, got {self.plateau_epochs}")


@dataclass
class RunConfig(base.RunConfig):
    """Where results go and how the run behaves (name, runs_dir, dir, seed, device, progress, resume, save_every:
    :mod:`training.base_config`; the run directory is ``run.dir`` or ``<run.runs_dir>/<run.name>``)."""

    name: str = "pretext"
    amp: bool = True  # bf16 autocast on CUDA; ignored on CPU (always float32 there)
    log_every: int = 10  # optimizer steps between TensorBoard / metrics.jsonl scalars
    save_every: int = 0  # optimizer steps between checkpoints; 0 = at the end of every epoch
    max_steps: int | None = (
        None  # stop after this many optimizer steps (smoke tests); the schedule is unchanged
    )
    overwrite: bool = False  # allow starting fresh in a run directory that already has a checkpoint

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.log_every < 1 or self.save_every < 0:
            raise ConfigError("run.log_every must be >= 1 and run.save_every >= 0")
        if self.max_steps is not None and self.max_steps < 1:
            raise ConfigError(f"run.max_steps must be >= 1 or null, got {self.max_steps}")


@dataclass
class PretextConfig:
    """Everything a pretext run needs."""

    # Old key -> new key (training.config.migrate_keys): pretext's run.out_dir named the run directory itself.
    RENAMED: ClassVar[dict[str, str]] = {"run.out_dir": "run.dir"}

    data: DataConfig = field(default_factory=DataConfig)
    model: PretextModelConfig = field(default_factory=PretextModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    stop: StopConfig = field(default_factory=StopConfig)
    run: RunConfig = field(default_factory=RunConfig)

    def __post_init__(self) -> None:
        if self.model.goal_mode == "in" and self.loss.lam != 0.0:
            raise ConfigError(
                "model.goal_mode='in' feeds the goal image into the image Transformer, so it cannot "
                "also be the "
                f"target Z^g: set loss.lam=0 (got {self.loss.lam})"
            )
