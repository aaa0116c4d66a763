"""``run.device`` (auto | cpu | cuda | cuda:N) -> a ``torch.device``, for every training loop."""

from __future__ import annotations

import torch

from training.base_config import DEVICES
from training.errors import ConfigError


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``auto`` -> cuda (this rank's GPU) when CUDA is available, else cpu; ``cuda`` -> cuda:<local_rank>."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(f"run.device={name!r} but no CUDA device is available")
        dev = torch.device(name if ":" in name else f"cuda:{local_rank}")
        torch.cuda.set_device(dev)
        return dev
    if name != "cpu":
        raise ConfigError(f"run.device must be {DEVICES}, got {name!r}")
    return torch.device("cpu")
