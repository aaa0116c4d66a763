"""Checkpoints: safetensors weights + JSON metadata in one file, written atomically, loaded without pickle.

One ``.safetensors`` file per checkpoint. Its string metadata holds ``vanp.kind`` (``pretext``,
``policy``, ``backbone``, ``encoder``, ...) and ``vanp.meta``: a JSON object with the resolved config,
the contract fields, metrics, provenance (git revision, dataset manifest sha256) and any extra state
(e.g. the optimizer step for resuming). Loading validates the kind and says clearly what is wrong.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from export.atomic import atomic_write_with
from export.contract import Contract, ContractError
from training.errors import UserError

CHECKPOINT_FORMAT = 1


@dataclass
class Checkpoint:
    """A loaded (or to-be-saved) checkpoint."""

    kind: str
    state: dict[str, torch.Tensor]
    config: dict[str, Any] = field(default_factory=dict)
    contract: dict[str, Any] | None = None  # Contract.to_dict()
    metrics: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    def contract_obj(self) -> Contract:
        """The checkpoint's contract; a clear error when it has none."""
        if self.contract is None:
            raise UserError(f"{self.kind} checkpoint carries no contract")
        return Contract.from_dict(self.contract)


def save_checkpoint(path: Path | str, ckpt: Checkpoint) -> Path:
    """Write ``ckpt`` to ``path`` atomically and durably (:func:`export.atomic.atomic_write_with`)."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "format": CHECKPOINT_FORMAT,
        "config": ckpt.config,
        "contract": ckpt.contract,
        "metrics": ckpt.metrics,
        "provenance": ckpt.provenance,
        "extra": ckpt.extra,
    }
    # safetensors refuses shared/non-contiguous storage: clone to contiguous tensors.
    tensors = {k: v.detach().contiguous().clone() for k, v in ckpt.state.items()}
    metadata = {"vanp.kind": ckpt.kind, "vanp.meta": json.dumps(meta)}

    def write(tmp: Path) -> None:
        from safetensors import SafetensorError

        try:
            save_file(tensors, str(tmp), metadata=metadata)
        except SafetensorError as exc:  # the Rust writer's I/O errors (a full disk) as the OSError they are
            code = re.search(r"os error (\d+)", str(exc))
            if code is None:
                raise
            raise OSError(int(code.group(1)), os.strerror(int(code.group(1))), str(path)) from None

    # temp file + fsync + rename + fsync(dir): a kill at any point leaves the previous checkpoint intact
    return atomic_write_with(path, write, fault="checkpoint")


def load_checkpoint(path: Path | str, kind: str | tuple[str, ...] | None = None) -> Checkpoint:
    """Load a checkpoint; ``kind`` restricts which kinds are accepted. Raises :class:`UserError`."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if not path.is_file():
        raise UserError(f"checkpoint {path} does not exist")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta_raw = f.metadata() or {}
            state = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 - safe_open has no items()
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise UserError(f"checkpoint {path} is not a readable safetensors file ({exc})") from None
    got = meta_raw.get("vanp.kind")
    if got is None:
        raise UserError(f"checkpoint {path} is not a vanp checkpoint (no vanp.kind metadata)")
    kinds = (kind,) if isinstance(kind, str) else kind
    if kinds is not None and got not in kinds:
        raise UserError(f"checkpoint {path} is a {got!r} checkpoint, expected {' or '.join(map(repr, kinds))}")
    try:
        meta = json.loads(meta_raw.get("vanp.meta", "{}"))
    except json.JSONDecodeError:
        raise UserError(f"checkpoint {path} has corrupt metadata") from None
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise UserError(f"checkpoint {path} has format {meta.get('format')!r}, this vanp reads {CHECKPOINT_FORMAT}")
    if meta.get("contract") is not None:
        try:
            Contract.from_dict(meta["contract"])
        except ContractError as exc:
            raise UserError(f"checkpoint {path}: {exc}") from None
    return Checkpoint(
        kind=got,
        state=state,
        config=meta.get("config", {}),
        contract=meta.get("contract"),
        metrics=meta.get("metrics", {}),
        provenance=meta.get("provenance", {}),
        extra=meta.get("extra", {}),
    )


def git_revision() -> str:
    """The repository's HEAD commit (with ``-dirty``), or ``unknown`` outside a git checkout."""
    root = Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True, text=True, timeout=5
        ).stdout.strip()
        return rev + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
