"""Where each encoder looks: Grad-CAM of the predicted trajectory, and the *measured* share of it per class.

Grad-CAM (Selvaraju et al. 2017) on the encoder's last convolutional stage A (C, h, w) of the newest
history frame, for a scalar S of the policy's normalized prediction:

    α_c = mean_{x,y} ∂S/∂A_c,   CAM = Σ_c α_c A_c   (h, w), before any ReLU

with S = Σ_k ω̂_k (the turning the model predicts over its τF steps) or S = Σ_k v̂_k (its speed). The
plain activation is mean_c A_c. Maps are bilinearly upsampled onto the frame (98 × 126).

Measured attention: M = ReLU(CAM) upsampled; for each segmentation class c of the built-in world
(:data:`training.world.scene.SEGMENT_LABELS`) share_c = Σ_{pixels of c} M / Σ M, per window, next to the
class's pixel share in that window. Means over test windows come with percentile bootstrap intervals
resampled by *world* (windows of one world are not independent), overall and on the windows flagged
vision-needed (:mod:`training.dataset.vision_needed`: the expert departs > 0.5 m from goal-only pure
pursuit, computed here from the dataset's poses, commands and logged planner route).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from training.errors import UserError
from training.models import FrameEncoder, PolicyModel

TARGETS = ("omega", "v")  # Σ ω̂ (index 1 of the action pair) and Σ v̂ (index 0)


# Derived rows of the attention table: what the paper's activation maps claim VANP looks at (people and
# obstacles, mapped or not), as one share per window.
GROUPS: dict[str, tuple[str, ...]] = {"pedestrians + obstacles": ("pedestrian", "obstacle", "unmapped")}


def cam_layer(encoder: FrameEncoder) -> nn.Module:
    """The last convolutional stage of p_φ: the ResNet's ``layer4``, or the small CNN's last ReLU."""
    bb = encoder.backbone
    net = getattr(bb, "net", bb)  # ResNetTrunk wraps the torchvision net
    if hasattr(net, "layer4"):
        return net.layer4
    if isinstance(bb, nn.Sequential):
        relus = [m for m in bb if isinstance(m, nn.ReLU)]
        if relus:
            return relus[-1]
    raise UserError(f"no convolutional stage found in the encoder backbone {type(bb).__name__}")


@dataclass
class CamMaps:
    """Maps of a batch of windows on the newest frame, at the feature map's (h, w)."""

    cam: dict[str, np.ndarray]  # target -> (B, h, w) Grad-CAM before ReLU
    activation: np.ndarray  # (B, h, w) channel-mean of the last stage
    pred: np.ndarray  # (B, τF, 2) normalized prediction


def grad_cams(model: PolicyModel, frames: np.ndarray, goal: np.ndarray) -> CamMaps:
    """Grad-CAM of Σ ω̂ and Σ v̂ for (B, τP, H, W, 3) uint8 frames + (B, 2) polar goals (model in eval mode)."""
    if not model.use_images:
        raise UserError("the goal-only model has no encoder to explain")
    was = model.training
    model.eval()
    store: dict[str, torch.Tensor] = {}

    def hook(_m: nn.Module, _i: Any, out: torch.Tensor) -> torch.Tensor:
        # A fresh leaf: gradients reach it whether or not the (possibly frozen) encoder's weights need them.
        a = out.detach().requires_grad_(True)
        store["a"] = a
        return a

    handle = cam_layer(model.frame_encoder).register_forward_hook(hook)
    try:
        with torch.enable_grad():
            pred = model(torch.from_numpy(np.ascontiguousarray(frames)), torch.from_numpy(goal.astype(np.float32)))
            a = store["a"]  # (B*τP, C, h, w)
            b, t = frames.shape[:2]
            newest = a.view(b, t, *a.shape[1:])[:, -1]  # (B, C, h, w)
            cams = {}
            for name, k in (("omega", 1), ("v", 0)):
                (g,) = torch.autograd.grad(pred[..., k].sum(), a, retain_graph=True)
                g = g.view(b, t, *g.shape[1:])[:, -1]  # (B, C, h, w): the newest frame
                alpha = g.mean(dim=(2, 3), keepdim=True)  # (B, C, 1, 1)
                cams[name] = (alpha * newest).sum(dim=1).detach().numpy()  # (B, h, w)
            act = newest.mean(dim=1).detach().numpy()  # (B, h, w)
    finally:
        handle.remove()
        model.train(was)
    return CamMaps(cam=cams, activation=act, pred=pred.detach().numpy())


def upsample(maps: np.ndarray, height: int, width: int) -> np.ndarray:
    """(B, h, w) -> (B, height, width), bilinear (half-pixel centres)."""
    x = torch.from_numpy(np.asarray(maps, np.float32))[:, None]  # (B, 1, h, w)
    return F.interpolate(x, size=(height, width), mode="bilinear", align_corners=False)[:, 0].numpy()


def class_shares(m: np.ndarray, labels: np.ndarray, n_classes: int) -> tuple[np.ndarray, np.ndarray]:
    """(B, H, W) non-negative maps + (B, H, W) labels -> ((B, C) attention share, (B, C) pixel share).

    A window whose map is all zero gets NaN attention shares (it attends nowhere; left out of the means).
    """
    b = len(m)
    flat_l = labels.reshape(b, -1).astype(np.int64)
    flat_m = m.reshape(b, -1).astype(np.float64)
    att = np.zeros((b, n_classes))
    pix = np.zeros((b, n_classes))
    for i in range(b):
        att[i] = np.bincount(flat_l[i], weights=flat_m[i], minlength=n_classes)[:n_classes]
        pix[i] = np.bincount(flat_l[i], minlength=n_classes)[:n_classes]
    tot = att.sum(axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        att = np.where(tot > 0, att / tot, np.nan)
    return att, pix / flat_l.shape[1]


def clustered_mean_ci(x: np.ndarray, groups: np.ndarray, n_boot: int = 2000, level: float = 0.95,
                      seed: int = 0) -> dict[str, float]:
    """Mean of (N,) values (NaNs dropped) with a percentile bootstrap interval resampling whole groups (worlds)."""
    x, groups = np.asarray(x, np.float64), np.asarray(groups)
    ok = ~np.isnan(x)
    x, groups = x[ok], groups[ok]
    if len(x) == 0:
        return {"mean": float("nan"), "lower": float("nan"), "upper": float("nan"), "n": 0}
    worlds, inv = np.unique(groups, return_inverse=True)
    sums = np.bincount(inv, weights=x, minlength=len(worlds))
    counts = np.bincount(inv, minlength=len(worlds)).astype(np.float64)
    rng = np.random.default_rng(seed)
    draw = rng.integers(0, len(worlds), size=(n_boot, len(worlds)))  # (n_boot, G)
    boot = sums[draw].sum(axis=1) / counts[draw].sum(axis=1)
    a = (1.0 - level) / 2
    return {"mean": float(x.mean()), "lower": float(np.quantile(boot, a)), "upper": float(np.quantile(boot, 1 - a)),
            "n": int(len(x))}  # fmt: skip


# --------------------------------------------------------------------------------------------
# Windows of a dataset: frames, goals, labels, vision-needed flags
# --------------------------------------------------------------------------------------------


@dataclass
class ExplainWindows:
    """Test windows with what the explanation needs, in index order."""

    frames: np.ndarray  # (N, τP, H, W, 3) uint8, oldest first
    goal: np.ndarray  # (N, 2) polar goal
    labels: np.ndarray | None  # (N, H, W) uint8 segmentation of the newest frame, or None (no --segmentation)
    label_names: tuple[str, ...]
    vision_needed: np.ndarray | None  # (N,) bool, or None (no planner route in the dataset)
    groups: np.ndarray  # (N,) world (trajectory group) of each window
    centers: np.ndarray  # (N,) global frame index of t


def load_windows(ds: Any, index: Any, positions: np.ndarray) -> ExplainWindows:
    """Windows ``positions`` of a :class:`~training.dataset.windows.WindowIndex` over ``ds`` (a Dataset)."""
    from training.dataset.vision_needed import vision_needed
    from training.dataset.windows import window_steps
    from training.world.local_goal import ROUTE_STEP_M
    from training.world.robot import RobotLimits
    from training.world.run import PLAN_LOOKAHEAD_M
    from training.world.scene import SEGMENT_LABELS

    b = index.batch(np.asarray(positions, np.int64))
    centers = b["center"]
    offsets = index.cache.offsets
    starts = sorted((o, tid) for tid, o in offsets.items())
    first = np.array([s for s, _ in starts])
    tids = [starts[int(np.searchsorted(first, c, side="right")) - 1][1] for c in centers]
    names = tuple(ds.manifest.provenance.get("segmentation_labels") or SEGMENT_LABELS)
    labels: np.ndarray | None = np.zeros((len(centers), *b["frames"].shape[2:4]), np.uint8)
    flags: np.ndarray | None = np.zeros(len(centers), bool)
    seg_cache: dict[str, np.ndarray | None] = {}
    vn_cache: dict[str, dict[int, bool] | None] = {}
    for i, (c, tid) in enumerate(zip(centers, tids, strict=True)):
        t = int(c - offsets[tid])
        if tid not in seg_cache:
            p = Path(ds.root) / tid / "extras.npz"
            seg = None
            if p.is_file():
                with np.load(p, allow_pickle=False) as z:
                    seg = z["segmentation"] if "segmentation" in z.files else None
            seg_cache[tid] = seg
            traj = ds.trajectory(tid)
            if traj.route is not None:
                steps = window_steps(len(traj), index.cfg.n_past, index.cfg.n_future)
                pose = traj.gt if traj.gt is not None else traj.pose
                vn = vision_needed(pose, traj.actions, traj.route, steps, lookahead_m=PLAN_LOOKAHEAD_M,
                                   route_step_m=float(getattr(index, "route_step", ROUTE_STEP_M)),
                                   n_future=index.cfg.n_future, limits=RobotLimits())  # fmt: skip
                vn_cache[tid] = dict(zip(vn.steps.tolist(), vn.needed().tolist(), strict=True))
            else:
                vn_cache[tid] = None
        seg, vn = seg_cache[tid], vn_cache[tid]
        if seg is None:
            labels = None
        elif labels is not None:
            labels[i] = seg[t]
        if vn is None:
            flags = None
        elif flags is not None:
            flags[i] = vn.get(t, False)
    groups = np.array([ds.record(t).group for t in tids])
    return ExplainWindows(frames=b["frames"], goal=b["goal"], labels=labels, label_names=names,
                          vision_needed=flags, groups=groups, centers=centers)  # fmt: skip


# --------------------------------------------------------------------------------------------
# Measured attention over many windows, and the figure
# --------------------------------------------------------------------------------------------


def explain_model(model: PolicyModel, n_frames: int, win: ExplainWindows, batch_size: int = 32) -> dict[str, np.ndarray]:
    """Every window: upsampled ReLU(CAM) per target and the upsampled activation -> {name: (N, H, W)}."""
    h, w = win.frames.shape[2:4]
    out: dict[str, list[np.ndarray]] = {k: [] for k in (*TARGETS, "activation")}
    for s in range(0, len(win.frames), batch_size):
        maps = grad_cams(model, win.frames[s : s + batch_size, -n_frames:], win.goal[s : s + batch_size])
        for k in TARGETS:
            out[k].append(np.maximum(upsample(maps.cam[k], h, w), 0.0))
        out["activation"].append(upsample(maps.activation, h, w))
    return {k: np.concatenate(v) for k, v in out.items()}


def measure_attention(maps: dict[str, dict[str, np.ndarray]], win: ExplainWindows, n_boot: int = 2000) -> dict[str, Any]:
    """Per encoder and target: per-class attention share vs pixel share, mean + world-clustered CI, on all
    windows and on the vision-needed ones."""
    if win.labels is None:
        raise UserError("the dataset has no segmentation (make it with `vanp-data synth --segmentation`)")
    names = win.label_names
    subsets = {"all": np.ones(len(win.groups), bool)}
    if win.vision_needed is not None:
        subsets["vision_needed"] = win.vision_needed
    out: dict[str, Any] = {"classes": list(names), "groups": {g: list(m) for g, m in GROUPS.items() if set(m) <= set(names)},
                           "windows": {k: int(v.sum()) for k, v in subsets.items()},
                           "worlds": int(len(np.unique(win.groups))), "encoders": {}}  # fmt: skip
    for enc, by_target in maps.items():
        out["encoders"][enc] = {}
        for target in TARGETS:
            att, pix = class_shares(by_target[target], win.labels, len(names))
            # The derived rows (e.g. "pedestrians + obstacles") are per-window sums of class shares, bootstrapped
            # as a whole: a sum of the per-class intervals would not be an interval of the sum.
            cols = {c: j for j, c in enumerate(names)}
            parts = {g: [cols[c] for c in members] for g, members in GROUPS.items() if all(c in cols for c in members)}
            res: dict[str, Any] = {}
            for sub, mask in subsets.items():
                res[sub] = {
                    c: {"attention": clustered_mean_ci(att[mask, j], win.groups[mask], n_boot),
                        "pixels": clustered_mean_ci(pix[mask, j], win.groups[mask], n_boot)}
                    for j, c in enumerate(names)
                }  # fmt: skip
                for g, js in parts.items():
                    res[sub][g] = {"attention": clustered_mean_ci(att[mask][:, js].sum(1), win.groups[mask], n_boot),
                                   "pixels": clustered_mean_ci(pix[mask][:, js].sum(1), win.groups[mask], n_boot)}
            out["encoders"][enc][target] = res
    return out


def attention_markdown(rep: dict[str, Any], na: dict[str, str] | None = None) -> str:
    """The measured-attention tables: per target and window subset, one row per class, the pixel share and
    each encoder's attention share [95 % CI]; encoders in ``na`` (name -> reason) get a column saying why."""
    encs = list(rep["encoders"])
    na = na or {}
    lines = [f"{rep['worlds']} test worlds.", ""]
    for target, sym in (("omega", "Σ ω̂"), ("v", "Σ v̂")):
        for sub, n in rep["windows"].items():
            lines += [f"**Grad-CAM of {sym}, {sub.replace('_', '-')} windows** (n = {n}; mean share over windows, "
                      "95 % CI resampled by world)", "",
                      "| class | pixel share | " + " | ".join(f"{e}" for e in [*encs, *na]) + " |",
                      "|---|--:|" + "--:|" * (len(encs) + len(na))]  # fmt: skip
            if n == 0:
                lines += ["| (no windows) |" + " |" * (len(encs) + len(na) + 1), ""]
                continue
            for c in [*rep["classes"], *rep.get("groups", {})]:
                pix = rep["encoders"][encs[0]][target][sub][c]["pixels"] if encs else {"mean": float("nan")}
                cells = []
                for e in encs:
                    a = rep["encoders"][e][target][sub][c]["attention"]
                    cells.append(f"{a['mean']:.1%} [{a['lower']:.1%}, {a['upper']:.1%}]")
                cells += [na[e] for e in na]
                lines.append(f"| {c} | {pix['mean']:.1%} | " + " | ".join(cells) + " |")
            lines.append("")
    return "\n".join(lines)


def figure(win: ExplainWindows, maps: dict[str, Any], rows: np.ndarray, path: Path) -> None:
    """PNG grid: one row per window; per encoder three panels (Grad-CAM Σω̂, Grad-CAM Σv̂, activation) over the
    frame, jet at 50 % as in the paper's figure. An encoder given as a string ("n/a: no weights") gets blank
    panels saying so."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from export.atomic import atomic_write_bytes

    kinds = (("omega", "Grad-CAM Σω̂"), ("v", "Grad-CAM Σv̂"), ("activation", "activation"))
    ncol = len(maps) * len(kinds) + 1
    fig, axes = plt.subplots(len(rows), ncol, figsize=(1.9 * ncol, 1.55 * len(rows)), squeeze=False)
    for r, i in enumerate(rows):
        frame = win.frames[i, -1]
        axes[r, 0].imshow(frame)
        if r == 0:
            axes[r, 0].set_title("frame", fontsize=8)
        col = 1
        for enc, m in maps.items():
            for k, title in kinds:
                ax = axes[r, col]
                col += 1
                if isinstance(m, str):
                    ax.text(0.5, 0.5, m, ha="center", va="center", fontsize=7, transform=ax.transAxes)
                else:
                    x = m[k][i]
                    x = (x - x.min()) / (x.max() - x.min() + 1e-12)
                    ax.imshow(frame)
                    ax.imshow(x, cmap="jet", alpha=0.5, vmin=0, vmax=1)
                if r == 0:
                    ax.set_title(f"{enc}\n{title}", fontsize=8)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout(pad=0.3)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
