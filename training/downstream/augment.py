"""Image augmentation for downstream training: a random shift and a brightness/contrast jitter per window.

Behaviour cloning from a few dozen worlds lets a policy that fine-tunes its encoder fit each world's look
(colours, textures, where things sit in the frame) instead of what transfers. The standard remedy in visual
control (random shift: Laskin et al., RAD, 2020; Yarats et al., DrQ, 2021) perturbs what the encoder sees
while keeping what the action depends on:

- ``shift_px``: the frames are padded by ``shift_px`` pixels (edge replicated) and cropped back at an offset
  drawn per window — the same offset for every frame of a window, so the motion between them is kept;
- ``color``: each window's frames are scaled in contrast about their mean and in brightness by factors drawn
  in ``[1 - color, 1 + color]``, the same for all its frames.

Draws come from a generator seeded by ``(run seed, step)``: the same run makes the same draws, also when
resumed. Applied in training steps only; validation, test and serving see the frames as they are.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def step_generator(seed: int, step: int) -> torch.Generator:
    """The augmentation draws of one optimizer step (a fixed function of the run seed and the step)."""
    return torch.Generator().manual_seed((int(seed) * 1_000_003 + int(step)) % (2**63))


def augment_frames(x: torch.Tensor, shift_px: int, color: float, generator: torch.Generator) -> torch.Tensor:
    """(B, τP, 3, H, W) float in [0, 1] -> the same shape, each window shifted and jittered as one."""
    b, t, c, h, w = x.shape
    out = x
    if shift_px > 0:
        s = int(shift_px)
        padded = F.pad(x.reshape(b * t, c, h, w), (s, s, s, s), mode="replicate").reshape(b, t, c, h + 2 * s, w + 2 * s)
        off = torch.randint(0, 2 * s + 1, (b, 2), generator=generator)  # (B, 2) top, left in the padded frame
        out = torch.stack([padded[i, :, :, int(dy) : int(dy) + h, int(dx) : int(dx) + w]
                           for i, (dy, dx) in enumerate(off.tolist())])  # (B, τP, 3, H, W)
    if color > 0:
        lo, hi = 1.0 - float(color), 1.0 + float(color)
        contrast = torch.empty(b, 1, 1, 1, 1).uniform_(lo, hi, generator=generator)
        bright = torch.empty(b, 1, 1, 1, 1).uniform_(lo, hi, generator=generator)
        mean = out.mean(dim=(1, 2, 3, 4), keepdim=True)  # (B, 1, 1, 1, 1): one mean per window
        out = (((out - mean) * contrast + mean) * bright).clamp(0.0, 1.0)
    return out
