"""The downstream training config: ``DownstreamConfig{data, model, optim, run}``.

Loaded with :func:`training.config.load_config` from ``training/configs/downstream-*.yaml`` plus dotted
overrides (``model.init=vanp:runs/pretext/checkpoints/encoder.safetensors model.mode=frozen``).
Every value is validated in ``__post_init__``; a bad one raises :class:`ConfigError` naming the key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

from training import base_config as base
from training.errors import ConfigError
from training.models import EncoderConfig

KINDS = ("policy", "goal-only", "mean-trajectory")
MODES = ("frozen", "finetune")
FRAMES = ("single", "multi")
INIT_KINDS = ("random", "imagenet", "vanp")
SELECT = ("best", "last")


@dataclass
class DataConfig(base.DataConfig):
    """Where the windows come from (root, splits, n_past, n_future, curate: :mod:`training.base_config`).

    Windows always span ``n_past`` past frames, also for the single-frame policy (which sees only the last
    one), so single and multi are trained and scored on the same samples; ``n_future`` is the policy's τF.
    """

    # The local goal (docs/training.md, "Local goal"): auto = planner on a dataset with the planner's routes
    # (the built-in world), paper on one without (older datasets); or planner | path-distance | paper | reference.
    goal: str = "auto"
    goal_horizon: tuple[int, int] = (20, 20)  # paper / reference: steps ahead, sampled in [lo, hi] in training
    goal_lookahead_m: tuple[float, float] = (3.0, 8.0)  # planner / path-distance: L, sampled in training
    goal_send_m: float = 5.0  # planner / path-distance: the L robots are told to send; validation and test use it
    # planner: pull the point back to the farthest route sample whose straight chord keeps the robot's radius plus
    # this margin (m) from the planner's map — the line-of-sight goal (built-in-world datasets); null: the plain point.
    goal_chord_margin_m: float | None = None
    # Training-only image augmentation per window (training.downstream.augment): a random shift of up to this many
    # pixels, and brightness/contrast factors in [1 - c, 1 + c]; 0 = off (the paper). Needs the encoder to see the
    # frames each step (finetune, or frozen with optim.cache_embeddings=false).
    augment_shift_px: int = 0
    augment_color: float = 0.0
    cache_dir: str | None = None  # frame-cache directory; None = <dataset>/.cache

    def __post_init__(self) -> None:
        super().__post_init__()
        from training.dataset.windows import GOAL_CHOICES

        if self.goal not in GOAL_CHOICES:
            raise ConfigError(f"data.goal must be one of {list(GOAL_CHOICES)}, got {self.goal!r}")
        lo, hi = self.goal_lookahead_m
        if not (0 < lo <= self.goal_send_m <= hi):
            raise ConfigError(f"data.goal_send_m ({self.goal_send_m}) must lie in data.goal_lookahead_m "
                              f"{list(self.goal_lookahead_m)} with 0 < low")
        if self.augment_shift_px < 0 or not 0.0 <= self.augment_color < 1.0:
            raise ConfigError(f"data.augment_shift_px must be >= 0 (pixels) and data.augment_color in [0, 1), got "
                              f"{self.augment_shift_px} and {self.augment_color}")
        if self.goal_chord_margin_m is not None:
            if not self.goal_chord_margin_m >= 0:
                raise ConfigError(f"data.goal_chord_margin_m must be >= 0 (metres) or null, got {self.goal_chord_margin_m}")
            if self.goal not in ("auto", "planner"):
                raise ConfigError(f"data.goal_chord_margin_m needs data.goal=planner (or auto on a dataset with plans), "
                                  f"not {self.goal!r}")


@dataclass
class DownstreamModelConfig:
    """Which policy, how its encoder starts and what trains."""

    kind: str = "policy"  # policy | goal-only (no images) | mean-trajectory (a constant prediction)
    init: str = "random"  # random | imagenet (model.encoder.imagenet_weights = local .pth) | vanp:<encoder ckpt>
    mode: str = "frozen"  # frozen: p_φ and its projection fixed | finetune: everything trains
    frames: str = "multi"  # single: last frame only (τP = 1 in the contract) | multi: τP = n_frames
    n_frames: int = 6  # τP of the multi-frame policy (<= data.n_past; τF is data.n_future)
    # Frozen mode: the history Transformer starts from pre-training and trains (the paper); set true to
    # freeze it as well (then only the goal MLP and the head train).
    freeze_history: bool = False
    goal_dim: int = 64  # goal MLP width
    head_hidden: int = 256  # head MLP hidden width
    # Trajectory hypotheses: 1 = one regressed trajectory (the paper); K > 1 = K scored hypotheses trained
    # winner-takes-all, the best-scored one answered (training.models.PolicyConfig.modes).
    modes: int = 1
    # The robot's odometry (v, ω) over the τP history frames as a third input (PolicyConfig.velocity_input).
    velocity_input: bool = False
    # Sizes of p_φ + history Transformer for random/imagenet init (default: the paper's ResNet-50; the CPU
    # configs pick the small CNN); with vanp:<ckpt> they come from the checkpoint (these are then ignored,
    # and the resolved sizes are written to the run's config).
    encoder: EncoderConfig = field(default_factory=EncoderConfig)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"model.kind must be one of {list(KINDS)}, got {self.kind!r}")
        if self.mode not in MODES:
            raise ConfigError(f"model.mode must be one of {list(MODES)}, got {self.mode!r}")
        if self.modes < 1:
            raise ConfigError(f"model.modes must be an integer >= 1, got {self.modes!r}")
        if self.frames not in FRAMES:
            raise ConfigError(f"model.frames must be one of {list(FRAMES)}, got {self.frames!r}")
        kind, _, arg = self.init.partition(":")
        if kind not in INIT_KINDS or (kind == "vanp") != bool(arg):
            raise ConfigError(
                f"model.init must be random, imagenet or vanp:<path to a pretext encoder checkpoint>, got {self.init!r}"
            )
        if self.n_frames < 1:
            raise ConfigError(f"model.n_frames must be >= 1, got {self.n_frames}")
        if self.goal_dim < 1 or self.head_hidden < 1:
            raise ConfigError("model.goal_dim and model.head_hidden must be >= 1")

    @property
    def init_kind(self) -> str:
        """random | imagenet | vanp."""
        return self.init.partition(":")[0]

    @property
    def init_path(self) -> Path | None:
        """The pretext encoder checkpoint of ``vanp:<path>``."""
        arg = self.init.partition(":")[2]
        return Path(arg).expanduser() if arg else None

    @property
    def tau_p(self) -> int:
        """Frames the policy sees."""
        return 1 if self.frames == "single" else self.n_frames

    @property
    def uses_images(self) -> bool:
        """False for the goal-only and mean-trajectory baselines."""
        return self.kind == "policy"


@dataclass
class OptimConfig(base.OptimConfig):
    """AdamW on MSE over normalized actions (paper: lr 5e-4; 50 epochs, end-to-end 100).

    lr, weight_decay, batch_size, min_lr_ratio, grad_clip: :mod:`training.base_config`.
    """

    # None = the paper's schedule: 100 epochs for end-to-end (random init, finetune), else 50.
    epochs: int | None = None
    max_steps: int | None = None  # stop after this many optimizer steps (tests, smoke runs)
    warmup_steps: int = 0  # linear warm-up, then cosine decay to lr * min_lr_ratio
    # best: keep the weights of the epoch with the lowest validation position MSE at the full horizon
    # (mse_pos_5s for τF = 20, the reported metric); last: the last epoch's.
    select: str = "best"
    # Frozen p_φ gives the same embedding for a frame every epoch: compute each frame's embedding once and
    # train on those. Bit-for-bit the same model as running p_φ every step, far faster on CPU.
    cache_embeddings: bool = True
    # None: every future step weighs the same in the MSE (the paper). A number h: step t (0-based) weighs
    # 0.5 ** (t / h), the weights scaled to mean 1 — a robot executes only each answer's first steps before
    # the next one replaces it, so the near future is what the closed loop feels.
    step_halflife: float | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.step_halflife is not None and not self.step_halflife > 0:
            raise ConfigError(f"optim.step_halflife must be > 0 (future steps) or null, got {self.step_halflife}")
        if self.epochs is not None and self.epochs < 1:
            raise ConfigError(f"optim.epochs must be >= 1 (or null for the paper's default), got {self.epochs}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ConfigError(f"optim.max_steps must be >= 1, got {self.max_steps}")
        if self.select not in SELECT:
            raise ConfigError(f"optim.select must be one of {list(SELECT)}, got {self.select!r}")


@dataclass
class RunConfig(base.RunConfig):
    """Where the run goes and how it runs (name, runs_dir, dir, seed, device, progress, resume, save_every:
    :mod:`training.base_config`; the run directory is ``run.dir`` or ``<run.runs_dir>/<run.name>``).

    ``run.resume`` continues from <run>/checkpoints/last.safetensors (written after every epoch and every
    save_every steps); the result is bit-identical to the uninterrupted run: weights, optimizer, schedule,
    batch order (mid-epoch too) and every RNG resume.
    """

    name: str = "downstream"
    threads: int = 0  # torch intra-op threads; 0 = leave torch's default
    tensorboard: bool = True
    eval_batch_size: int = 256


@dataclass
class DownstreamConfig:
    """The whole downstream run."""

    # Old key -> new key (training.config.migrate_keys): the names pretext and downstream now share.
    RENAMED: ClassVar[dict[str, str]] = {
        "data.path": "data.root",
        "data.window_past": "data.n_past",
        "model.horizon": "data.n_future",
        "run.out_dir": "run.runs_dir",  # downstream's out_dir was the directory holding runs
    }

    data: DataConfig = field(default_factory=DataConfig)
    model: DownstreamModelConfig = field(default_factory=DownstreamModelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    run: RunConfig = field(default_factory=RunConfig)

    def __post_init__(self) -> None:
        if self.model.tau_p > self.data.n_past:
            raise ConfigError(f"model.n_frames ({self.model.tau_p}) must be <= data.n_past ({self.data.n_past})")
        if self.data.n_future < self.data.goal_horizon[1]:
            raise ConfigError(
                f"data.goal_horizon {list(self.data.goal_horizon)} must not exceed data.n_future ({self.data.n_future})"
            )
        augmenting = self.data.augment_shift_px > 0 or self.data.augment_color > 0
        if augmenting and not self.model.uses_images:
            raise ConfigError(f"data.augment_shift_px / data.augment_color need an image policy, not model.kind="
                              f"{self.model.kind}")
        if augmenting and self.model.mode == "frozen" and self.optim.cache_embeddings:
            raise ConfigError("data.augment_shift_px / data.augment_color with model.mode=frozen need "
                              "optim.cache_embeddings=false (cached embeddings are of the frames as they are)")

    @property
    def epochs(self) -> int:
        """Resolved epoch count."""
        if self.optim.epochs is not None:
            return self.optim.epochs
        end_to_end = self.model.init_kind == "random" and self.model.mode == "finetune" and self.model.uses_images
        return 100 if end_to_end else 50
