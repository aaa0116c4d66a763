"""The config sections pretext and downstream share: ``data``, ``optim``, ``run`` — one name per idea.

:class:`DataConfig`, :class:`OptimConfig` and :class:`RunConfig` hold the fields both trainings mean the
same way (the dataset directory ``data.root``, the window ``data.n_past`` / ``data.n_future``, the run
directory rule, the device, ...); ``training.pretext.config`` and ``training.downstream.config`` extend
them with what only one of them has, and may give a field another default (the paper's batch size differs
between the two trainings, for instance). Names that changed are listed in each top-level config's
``RENAMED`` table and migrated on load (:func:`training.config.migrate_keys`). Torch-free: configs are
loaded and checked before torch is imported.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from training.errors import ConfigError

DEVICES = "auto, cpu, cuda or cuda:N"


@dataclass
class DataConfig:
    """Which dataset and which windows of it."""

    root: str = "data/sim"  # dataset directory (manifest.json + splits.json)
    train_split: str = "train"
    val_split: str | None = "val"  # held-out split (validation loss / model selection); null or "" = none
    n_past: int = 6  # τP: history frames every window spans
    n_future: int = 20  # τF: future (v, ω) steps every window spans (and the policy predicts)
    curate: bool = True  # drop static / standstill / reverse windows (training.dataset.windows)

    def __post_init__(self) -> None:
        if self.n_past < 1 or self.n_future < 1:
            raise ConfigError(f"data.n_past and data.n_future must be >= 1, got {self.n_past}, {self.n_future}")


@dataclass
class OptimConfig:
    """AdamW with a warm-up and a cosine decay to ``lr * min_lr_ratio``."""

    lr: float = 5e-4  # peak learning rate (paper, both trainings)
    weight_decay: float = 0.01
    batch_size: int = 64
    min_lr_ratio: float = 0.1  # cosine floor, as a fraction of lr
    grad_clip: float = 1.0  # max global gradient norm; 0 = off

    def __post_init__(self) -> None:
        if self.lr <= 0 or self.batch_size < 1:
            raise ConfigError(f"optim.lr must be > 0 and optim.batch_size >= 1, got {self.lr}, {self.batch_size}")
        if self.grad_clip < 0 or not 0 <= self.min_lr_ratio <= 1:
            raise ConfigError(
                f"optim.grad_clip must be >= 0 and optim.min_lr_ratio in [0, 1], got {self.grad_clip}, "
                f"{self.min_lr_ratio}"
            )


@dataclass
class RunConfig:
    """Where a run's results go and how it runs.

    The run directory (one rule for every training): ``run.dir`` when set, else ``<run.runs_dir>/<run.name>``.
    """

    name: str = "run"
    runs_dir: str = "runs"  # the directory holding runs: the run lands in <runs_dir>/<name>/ ...
    dir: str | None = None  # ... unless this names the run directory itself
    seed: int = 0
    device: str = "auto"  # auto (cuda if available, else cpu) | cpu | cuda | cuda:N
    progress: bool = True  # tqdm progress bars
    # Continue from <run>/checkpoints/last.safetensors (CLI --resume): the result is the uninterrupted run's.
    resume: bool = False
    save_every: int = 0  # optimizer steps between resume states within an epoch; 0 = after each epoch only

    def __post_init__(self) -> None:
        if self.save_every < 0:
            raise ConfigError(f"run.save_every must be >= 0, got {self.save_every}")
        kind, _, index = self.device.partition(":")
        if kind not in ("auto", "cpu", "cuda") or (index and (kind != "cuda" or not index.isdigit())):
            raise ConfigError(f"run.device must be {DEVICES}, got {self.device!r}")

    @property
    def run_dir(self) -> Path:
        """``run.dir``, else ``<run.runs_dir>/<run.name>``."""
        return Path(self.dir) if self.dir else Path(self.runs_dir) / self.name
