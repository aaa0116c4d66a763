"""VICReg-style augmentations, batch-wise on the training device, each switchable.

Order as in VICReg's ``TrainTransform``: random resized crop -> horizontal flip -> colour jitter
(p 0.8) -> grayscale (p 0.2) -> Gaussian blur -> solarization. Differences, on purpose:

- Crops keep the frame's aspect ratio (98:126), the geometry used at validation and inference.
- One crop per sample by default: every history frame gets the same window, so the motion between
  frames (what the action term explains) is kept; ``crop_per_frame=true`` draws one per frame (the
  reference code; more inter-frame variation, motion scrambled). Photometric changes are per sample
  by default (one look for the whole history); ``photometric_per_frame`` switches.
- The goal image gets its own crop and photometric draws (it is the other "view").
- A horizontal flip is ONE decision per sample: every history frame and the goal image are mirrored,
  and so is the trajectory — angular velocity ω and the goal bearing change sign
  (:func:`mirror_sample`; the affine action normalization is undone and redone with the contract's
  functions, so asymmetric ω limits are handled).
- Colour jitter applies brightness, contrast, saturation, hue in that fixed order (torchvision draws a
  random order); hue is a rotation of the chroma plane in YIQ space.

Random parameters are drawn on the CPU from a generator seeded by (run seed, step), for the *global*
batch; a rank uses its slice. So a DDP run augments exactly like one process on the combined batch,
and a resumed run exactly like the uninterrupted one.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from export.contract import ActionSpec, denormalize_actions, normalize_actions, wrap_angle
from training.pretext.config import AugmentConfig
from training.pretext.ranges import range_targets

Batch = dict[str, torch.Tensor]
_LUMA = (0.299, 0.587, 0.114)  # ITU-R 601, as torchvision's rgb_to_grayscale


def to_float_images(x: torch.Tensor) -> torch.Tensor:
    """(..., H, W, 3) uint8 -> (..., 3, H, W) float32 in [0, 1]."""
    return x.movedim(-1, -3).float().div_(255.0)


def mirror_sample(batch: Batch, mask: torch.Tensor, spec: ActionSpec, images: bool = True) -> Batch:
    """Mirror the samples where ``mask`` (B,) is true: images left-right, ω -> −ω, bearing -> −bearing.

    Works on the loader's CPU batch (frames (B, τP, H, W, 3), goal_image (B, H, W, 3), actions (B, τF, 2)
    normalized, goal (B, 2) polar). ``images=False`` leaves the pictures to the device-side augmenter.
    """
    out = dict(batch)
    m = mask.cpu().numpy().astype(bool)
    if not m.any():
        return out
    acts = batch["actions"].cpu().numpy().copy()
    phys = denormalize_actions(acts[m], spec)  # (k, τF, 2) m/s, rad/s
    phys[..., 1] = -phys[..., 1]
    acts[m] = normalize_actions(phys, spec)
    out["actions"] = torch.from_numpy(acts.astype(np.float32))
    if "goal" in batch:
        goal = batch["goal"].cpu().numpy().copy()
        goal[m, 1] = wrap_angle(-goal[m, 1])
        out["goal"] = torch.from_numpy(goal.astype(np.float32))
    if images:
        mt = torch.from_numpy(m)
        for key, width_axis in (("frames", 3), ("goal_image", 2)):
            if key in batch:
                x = batch[key].clone()
                x[mt] = x[mt].flip(width_axis)  # (k, ...) keeps the axis layout
                out[key] = x
    return out


@dataclass
class AugmentParams:
    """Random draws for a global batch of ``n`` samples, ``t`` history frames + 1 goal image each."""

    flip: torch.Tensor  # (n,) bool
    crop: torch.Tensor  # (n, t+1, 3): area scale, centre x, centre y in [0, 1]
    jitter: torch.Tensor  # (n, t+1, 4): brightness, contrast, saturation factors, hue turn fraction
    gray: torch.Tensor  # (n, t+1) bool
    blur: torch.Tensor  # (n, t+1) sigma in pixels, 0 = no blur
    solarize: torch.Tensor  # (n, t+1) bool

    def rows(self, sl: slice) -> AugmentParams:
        """This rank's slice of the global draws."""
        return AugmentParams(
            *(getattr(self, f)[sl] for f in ("flip", "crop", "jitter", "gray", "blur", "solarize"))
        )


class Augmenter:
    """Callable ``(cpu batch, step seed, rows) -> device batch`` of float images in [0, 1]."""

    def __init__(self, cfg: AugmentConfig, spec: ActionSpec, device: torch.device) -> None:
        self.cfg, self.spec, self.device = cfg, spec, device

    # ---- random draws ----------------------------------------------------------------------

    def draw(self, n: int, t: int, seed: int) -> AugmentParams:
        """Parameters for ``n`` samples of ``t`` frames, from a CPU generator seeded with ``seed``."""
        c = self.cfg
        g = torch.Generator().manual_seed(seed)

        def u(*shape: int, lo: float = 0.0, hi: float = 1.0) -> torch.Tensor:
            return torch.rand(*shape, generator=g) * (hi - lo) + lo

        def per_frame(x: torch.Tensor, independent: bool) -> torch.Tensor:
            # x: (n, t+1, ...) -> history columns share column 0 unless drawn per frame; goal keeps its own
            if independent:
                return x
            return torch.cat([x[:, :1].expand(-1, t, *x.shape[2:]), x[:, t:]], dim=1)

        flip = u(n) < c.flip_p
        scale = u(n, t + 1, lo=c.crop_scale[0], hi=c.crop_scale[1])
        crop = per_frame(torch.stack([scale, u(n, t + 1), u(n, t + 1)], dim=-1), c.crop_per_frame)
        jit_on = (u(n, t + 1) < c.jitter_p)[..., None]
        factors = torch.stack(
            [
                u(n, t + 1, lo=1 - c.brightness, hi=1 + c.brightness),
                u(n, t + 1, lo=1 - c.contrast, hi=1 + c.contrast),
                u(n, t + 1, lo=1 - c.saturation, hi=1 + c.saturation),
                u(n, t + 1, lo=-c.hue, hi=c.hue),
            ],
            dim=-1,
        )
        identity = torch.tensor([1.0, 1.0, 1.0, 0.0])
        jitter = torch.where(jit_on, factors, identity)
        gray = u(n, t + 1) < c.grayscale_p
        sigma = u(n, t + 1, lo=c.blur_sigma[0], hi=c.blur_sigma[1])
        blur = torch.where(u(n, t + 1) < c.blur_p, sigma, torch.zeros(()))
        solarize = u(n, t + 1) < c.solarize_p
        pf = c.photometric_per_frame
        return AugmentParams(
            flip=flip,
            crop=crop,
            jitter=per_frame(jitter, pf),
            gray=per_frame(gray, pf),
            blur=per_frame(blur, pf),
            solarize=per_frame(solarize, pf),
        )

    # ---- application -----------------------------------------------------------------------

    def __call__(self, batch: Batch, seed: int, rows: slice | None = None, total: int | None = None) -> Batch:
        """Augment a CPU batch: draw for ``total`` samples (default: this batch), use ``rows`` of them."""
        b, t = batch["frames"].shape[:2]
        total = total if total is not None else b
        rows = rows if rows is not None else slice(0, b)
        if not self.cfg.enabled:
            return to_device_inputs(batch, self.device)
        p = self.draw(total, t, seed).rows(rows)
        # The trajectory side of the flip, on the CPU with the contract's action maps.
        batch = mirror_sample(batch, p.flip, self.spec, images=False)
        dense = batch.pop("ranges", None)
        out = to_device_inputs(batch, self.device)
        if dense is not None:  # the range columns this sample's crop and flip show (training.pretext.ranges)
            crop = p.crop[:, :t] if self.cfg.crop else torch.tensor([1.0, 0.5, 0.5]).expand(b, t, 3)  # (B, τP, 3)
            side = crop[..., 0].sqrt()  # as _geometry places the crop
            centre = (crop[..., 1] * 2 - 1) * (1 - side)
            out["ranges"] = range_targets(dense.float(), side, centre, p.flip).to(self.device)
        h, w = out["frames"].shape[-2:]
        images = torch.cat([out["frames"], out["goal_image"][:, None]], dim=1)  # (B, τP+1, 3, H, W)
        images = images.flatten(0, 1)  # (B*(τP+1), 3, H, W)
        flip = p.flip[:, None].expand(b, t + 1).reshape(-1).to(self.device)  # (B*(τP+1),)
        images = self._geometry(images, p.crop.reshape(-1, 3).to(self.device), flip)
        images = self._photometric(
            images,
            p.jitter.reshape(-1, 4).to(self.device),
            p.gray.reshape(-1).to(self.device),
            p.blur.reshape(-1).to(self.device),
            p.solarize.reshape(-1).to(self.device),
        )
        images = images.view(b, t + 1, 3, h, w)  # (B, τP+1, 3, H, W)
        out["frames"], out["goal_image"] = images[:, :t].contiguous(), images[:, t].contiguous()
        return out

    def _geometry(self, x: torch.Tensor, crop: torch.Tensor, flip: torch.Tensor) -> torch.Tensor:
        """Aspect-preserving random resized crop (bilinear, back to H x W) with the flip folded in."""
        if not self.cfg.crop:
            if flip.any():
                x[flip] = x[flip].flip(-1)  # x is the augmenter's own tensor
            return x
        n = x.shape[0]
        side = crop[:, 0].sqrt()  # same fraction of width and height: aspect kept
        cx = (crop[:, 1] * 2 - 1) * (1 - side)  # centre in [-1, 1], crop inside the image
        cy = (crop[:, 2] * 2 - 1) * (1 - side)
        sx = torch.where(flip, -side, side)
        theta = torch.zeros(n, 2, 3, device=x.device)
        theta[:, 0, 0], theta[:, 0, 2] = sx, cx
        theta[:, 1, 1], theta[:, 1, 2] = side, cy
        grid = F.affine_grid(theta, list(x.shape), align_corners=False)  # (N, H, W, 2)
        return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)

    def _photometric(
        self,
        x: torch.Tensor,
        jitter: torch.Tensor,
        gray: torch.Tensor,
        blur: torch.Tensor,
        solarize: torch.Tensor,
    ) -> torch.Tensor:
        # ``x`` is the augmenter's own fresh tensor (from cat / grid_sample), so it is modified in place.
        luma = torch.tensor(_LUMA, device=x.device).view(1, 3, 1, 1)
        on = (jitter != torch.tensor([1.0, 1.0, 1.0, 0.0], device=x.device)).any(dim=1)  # (N,) jitter drawn
        if on.any():
            x[on] = _color_jitter(x[on], jitter[on], luma)
        if gray.any():
            x[gray] = (x[gray] * luma).sum(1, keepdim=True).expand(-1, 3, -1, -1)
        on = blur > 0
        if on.any():
            x[on] = _gaussian_blur(x[on], blur[on], self.cfg.blur_kernel)
        if solarize.any():
            sub = x[solarize]
            x[solarize] = torch.where(sub >= 0.5, 1.0 - sub, sub)
        return x


def _color_jitter(x: torch.Tensor, jitter: torch.Tensor, luma: torch.Tensor) -> torch.Tensor:
    """Brightness, contrast, saturation, hue (fixed order) with per-image factors ``jitter`` (N, 4)."""

    def v(col: int) -> torch.Tensor:
        return jitter[:, col].view(-1, 1, 1, 1)

    # ``x`` is a fresh copy (the caller's masked selection), so the in-place ops are safe and save memory passes.
    x.mul_(v(0)).clamp_(0, 1)  # brightness
    mean = (x * luma).sum(1, keepdim=True).mean(dim=(2, 3), keepdim=True)
    x.sub_(mean).mul_(v(1)).add_(mean).clamp_(0, 1)  # contrast: towards the mean grey
    g = (x * luma).sum(1, keepdim=True)
    x.sub_(g).mul_(v(2)).add_(g).clamp_(0, 1)  # saturation: towards the pixel's grey
    return _hue_rotate(x, jitter[:, 3] * 2 * math.pi).clamp_(0, 1)


def to_device_inputs(batch: Batch, device: torch.device) -> Batch:
    """Un-augmented path: move to ``device``; uint8 pictures -> float (…, 3, H, W) in [0, 1]."""
    out = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
    out["frames"] = to_float_images(out["frames"])  # (B, τP, 3, H, W)
    if "ranges" in out:  # dense profiles -> the predicted columns of the whole frame
        out["ranges"] = range_targets(out["ranges"].float())  # (B, τP, K)
    if "goal_image" in out:
        out["goal_image"] = to_float_images(out["goal_image"])  # (B, 3, H, W)
    return out


_RGB2YIQ = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
_YIQ2RGB = torch.linalg.inv(_RGB2YIQ)


def _hue_rotate(x: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotate each image's chroma (I, Q) by ``angle`` (N,) radians."""
    m = _RGB2YIQ.to(x.device)
    cos, sin = angle.cos(), angle.sin()
    rot = torch.zeros(len(angle), 3, 3, device=x.device)
    rot[:, 0, 0] = 1
    rot[:, 1, 1], rot[:, 1, 2], rot[:, 2, 1], rot[:, 2, 2] = cos, -sin, sin, cos
    full = _YIQ2RGB.to(x.device) @ rot @ m  # (N, 3, 3) RGB -> RGB
    return torch.einsum("nij,njhw->nihw", full, x)


def _gaussian_blur(x: torch.Tensor, sigma: torch.Tensor, k: int) -> torch.Tensor:
    """Separable Gaussian blur with a per-image sigma (N,), reflect padding."""
    n, c, h, w = x.shape
    r = torch.arange(k, device=x.device, dtype=x.dtype) - k // 2
    kern = torch.exp(-(r[None] ** 2) / (2 * sigma[:, None] ** 2))  # (N, k)
    kern = (kern / kern.sum(1, keepdim=True)).repeat_interleave(c, dim=0)  # (N*C, k)
    y = x.reshape(1, n * c, h, w)  # one group per channel of every image
    y = F.conv2d(F.pad(y, (k // 2, k // 2, 0, 0), mode="reflect"), kern.view(n * c, 1, 1, k), groups=n * c)
    y = F.conv2d(F.pad(y, (0, 0, k // 2, k // 2), mode="reflect"), kern.view(n * c, 1, k, 1), groups=n * c)
    return y.view(n, c, h, w)


def make_augment(
    cfg: AugmentConfig | None = None, spec: ActionSpec | None = None, seed: int = 0
) -> Callable[[Batch], Batch]:
    """A DataLoader ``transform`` that augments each CPU batch in the loader (a fresh draw per call).

    The training loop does not use this: it augments on the device with per-step seeds (exact resume,
    DDP = one process). This is for loaders elsewhere (e.g. ``bench/bench_loader.py``) that want the
    same augmentations as a CPU transform.
    """
    aug = Augmenter(cfg or AugmentConfig(), spec or ActionSpec(), torch.device("cpu"))
    calls = iter(range(2**62))

    def transform(batch: Batch) -> Batch:
        return aug(batch, seed=seed * 1_000_003 + next(calls))

    return transform
