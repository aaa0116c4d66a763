"""The pretext's checkpoint files and the encoder loader: what downstream and evaluation read of a pretext run.

``<run>/checkpoints/`` holds ``last.safetensors`` (kind ``pretext``: model + optimizer + position, for
``--resume``), ``encoder.safetensors`` (kind ``encoder``: ``frame_encoder.*`` + ``history.*``, the
downstream artifact) and ``encoder-init.safetensors`` (the encoder before any pretext step).
:func:`load_encoder` reads an encoder file; it needs torch but not the training loop, so
``training.downstream`` and ``training.evaluation`` import this module, never ``training.pretext.loop``.
"""

from __future__ import annotations

from pathlib import Path

import torch

from export.contract import Contract
from training.checkpoint import load_checkpoint
from training.errors import UserError
from training.models import EncoderConfig

PRETEXT_KIND = "pretext"
ENCODER_KIND = "encoder"
LAST_NAME = "last.safetensors"
ENCODER_NAME = "encoder.safetensors"
# The encoder as initialized, before any pretext step: the "random encoder" baseline that starts exactly
# where VANP started (same p_φ and history-Transformer weights), so the two differ only by pre-training.
ENCODER_INIT_NAME = "encoder-init.safetensors"


def load_encoder(path: Path | str) -> tuple[dict[str, torch.Tensor], EncoderConfig, Contract]:
    """Read a pretext ``encoder.safetensors`` (or a run / checkpoints directory holding one).

    Returns the state dict (keys ``frame_encoder.*`` / ``history.*`` as in PolicyModel), the
    EncoderConfig it was built with and the contract it was trained under. Other kinds are refused.
    """
    p = Path(path)
    for cand in (p / "checkpoints" / ENCODER_NAME, p / ENCODER_NAME):
        if p.is_dir() and cand.is_file():
            p = cand
            break
    ckpt = load_checkpoint(p, kind=ENCODER_KIND)
    try:
        enc = EncoderConfig(**ckpt.config["encoder"])
    except (KeyError, TypeError) as exc:
        raise UserError(f"encoder checkpoint {p} has no valid config['encoder'] ({exc})") from None
    return ckpt.state, enc, ckpt.contract_obj()
