"""Downstream metrics: MSE at 3 s / 5 s in normalized velocity space and as position error of the trajectories.

For N windows with predicted and ground-truth normalized actions ``(N, τF, 2)``:

- ``mse_norm_{3s,5s}``: mean over windows, the first 12 (3 s) or all 20 (5 s) steps and both channels of the
  squared error of the normalized (v, ω) — the training loss, unitless.
- ``mse_pos_{3s,5s}`` (the headline, the authors' quantity): both action sequences are mapped to m/s and rad/s
  with the model's limits and integrated as a unicycle from the robot frame (``export.contract.integrate_unicycle``,
  dt = 1 / rate); the value is ``F.mse_loss`` over the first 12 / all 20 waypoints *and both coordinates*, i.e.
  the mean of the squared x and y errors, in m² — what the authors' code reports as the paper's Table 1.
- ``mse_pos_sum_{3s,5s}``: the same with x² + y² summed per waypoint (``|p̂_k - p_k|²``): exactly 2x the
  headline. (vanp reported this one as ``mse_pos`` before; it keeps its own name now.)
- ``fde_5s``: mean distance (m) between the last predicted and true waypoints.

:func:`predict_windows` runs a policy over a :class:`~training.dataset.windows.WindowIndex` the way the
exported graph does (uint8 frames through ``encode``, then ``decode``), computing each frame's embedding once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from export.contract import ActionSpec, denormalize_actions, integrate_unicycle
from training.dataset.windows import WindowIndex
from training.models import PolicyModel

#: (steps, label) of the two reported horizons at 4 Hz.
HORIZONS = ((12, "3s"), (20, "5s"))


def horizon_labels(horizon: int, dt: float) -> list[tuple[int, str]]:
    """The reported (steps, label) pairs that fit a τF-step prediction; labels are seconds at ``dt``."""
    out = []
    for steps, _ in HORIZONS:
        if steps <= horizon:
            out.append((steps, f"{steps * dt:g}s"))
    if not out:
        out.append((horizon, f"{horizon * dt:g}s"))
    return out


def trajectory_metrics(pred: np.ndarray, target: np.ndarray, spec: ActionSpec, dt: float) -> dict[str, float]:
    """(N, τF, 2) normalized predictions and targets -> the metrics named in the module docstring."""
    pred = np.asarray(pred, np.float64)
    target = np.asarray(target, np.float64)
    if pred.shape != target.shape or pred.ndim != 3 or pred.shape[-1] != 2:
        raise ValueError(f"pred and target must both be (N, τF, 2), got {pred.shape} and {target.shape}")
    sq = (pred - target) ** 2  # (N, τF, 2)
    pos_pred = integrate_unicycle(denormalize_actions(pred, spec), dt)[..., :2].astype(np.float64)  # (N, τF, 2) m
    pos_true = integrate_unicycle(denormalize_actions(target, spec), dt)[..., :2].astype(np.float64)
    d2 = ((pos_pred - pos_true) ** 2).sum(axis=-1)  # (N, τF) m², x² + y²
    out: dict[str, float] = {}
    for steps, label in horizon_labels(pred.shape[1], dt):
        out[f"mse_norm_{label}"] = float(sq[:, :steps].mean())
        out[f"mse_v_norm_{label}"] = float(sq[:, :steps, 0].mean())
        out[f"mse_w_norm_{label}"] = float(sq[:, :steps, 1].mean())
        out[f"mse_pos_{label}"] = float(d2[:, :steps].mean() / 2.0)  # mean over both coordinates (F.mse_loss)
        out[f"mse_pos_sum_{label}"] = float(d2[:, :steps].mean())
    out[f"fde_{pred.shape[1] * dt:g}s"] = float(np.sqrt(d2[:, -1]).mean())
    return out


def window_errors(pred: np.ndarray, target: np.ndarray, spec: ActionSpec, dt: float, steps: int | None = None) -> np.ndarray:
    """(N,) per-window position MSE (the authors' convention: mean over waypoints and both coordinates, m²).

    ``steps`` limits the waypoints (12 = 3 s); the mean of the result over windows is ``mse_pos_<h>``. The
    world-clustered bootstrap (:mod:`training.evaluation.bootstrap`) resamples these.
    """
    pos_pred = integrate_unicycle(denormalize_actions(np.asarray(pred, np.float64), spec), dt)[..., :2]
    pos_true = integrate_unicycle(denormalize_actions(np.asarray(target, np.float64), spec), dt)[..., :2]
    sq = (pos_pred.astype(np.float64) - pos_true.astype(np.float64)) ** 2  # (N, τF, 2)
    return sq[:, : steps or sq.shape[1]].mean(axis=(1, 2))


def window_groups(index: WindowIndex) -> np.ndarray:
    """(N,) the group (world / bag) of every window of ``index``, from the manifest, as strings."""
    offsets = sorted((o, tid) for tid, o in index.cache.offsets.items())
    starts = np.array([o for o, _ in offsets])
    which = np.searchsorted(starts, index.centers, side="right") - 1  # trajectory holding each window's t
    group = {r.id: r.group for r in index.ds.manifest.trajectories}
    return np.array([group[offsets[i][1]] for i in which])


def needed_frames(index: WindowIndex, window_idx: np.ndarray, tau_p: int) -> np.ndarray:
    """Global frame indices of the last ``tau_p`` frames of the given windows, unique and sorted."""
    c = index.centers[np.asarray(window_idx, np.int64)]  # (W,)
    past = c[:, None] + np.arange(-tau_p + 1, 1)[None, :]  # (W, τP)
    return np.unique(past)


@torch.no_grad()
def frame_embeddings(
    model: PolicyModel,
    index: WindowIndex,
    frames: np.ndarray,
    batch_size: int = 256,
    device: str = "cpu",
    progress: bool = False,
) -> torch.Tensor:
    """p_φ + projection on the listed global frames -> (N_frames_total, E) float32, zero where not listed.

    The frame encoder runs in eval mode (BatchNorm running statistics), exactly as in the exported graph.
    """
    from tqdm import tqdm

    enc = model.frame_encoder
    was_training = enc.training
    enc.eval()
    total = index.cache.frames.shape[0]
    out = torch.zeros(total, model.cfg.encoder.embed_dim, dtype=torch.float32)
    chunks = range(0, len(frames), batch_size)
    for s in tqdm(chunks, desc="embedding frames", unit="batch", disable=not progress, leave=False):
        idx = frames[s : s + batch_size]
        x = torch.from_numpy(np.asarray(index.cache.frames[idx])).to(device)  # (b, H, W, 3) uint8
        out[torch.from_numpy(idx)] = enc.forward_uint8(x).float().cpu()
    enc.train(was_training)
    return out


@dataclass
class Predictions:
    """Normalized predictions and targets of one model over one split's windows, in index order."""

    pred: np.ndarray  # (N, τF, 2)
    target: np.ndarray  # (N, τF, 2)
    goal: np.ndarray  # (N, 2) polar goal fed to the model


@torch.no_grad()
def predict_windows(
    model: PolicyModel,
    index: WindowIndex,
    tau_p: int,
    batch_size: int = 256,
    embeddings: torch.Tensor | None = None,
    device: str = "cpu",
    progress: bool = False,
) -> Predictions:
    """Run ``model`` (eval mode) over every window of ``index``; frames are the last ``tau_p`` of each window.

    ``embeddings`` (from :func:`frame_embeddings`) skips the frame encoder; otherwise it is computed here.
    """
    was_training = model.training
    model.eval()
    n = len(index)
    all_idx = np.arange(n)
    if model.use_images and embeddings is None:
        embeddings = frame_embeddings(model, index, needed_frames(index, all_idx, tau_p), batch_size, device, progress)
    preds, targets, goals = [], [], []
    for s in range(0, n, batch_size):
        b = index.batch(all_idx[s : s + batch_size], images=False)
        goal = torch.from_numpy(b["goal"]).to(device)
        if model.use_images:
            assert embeddings is not None
            past = b["center"][:, None] + np.arange(-tau_p + 1, 1)[None, :]  # (B, τP) global frame indices
            emb = embeddings[torch.from_numpy(past)].to(device)  # (B, τP, E)
        else:
            emb = goal.new_zeros((len(goal), tau_p, 0))
        velocity = torch.from_numpy(b["velocity"]).to(device) if model.cfg.velocity_input else None  # (B, τP, 2)
        preds.append(model.decode(emb, goal, velocity).cpu().numpy())
        targets.append(b["actions"])
        goals.append(b["goal"])
    model.train(was_training)
    return Predictions(pred=np.concatenate(preds), target=np.concatenate(targets), goal=np.concatenate(goals))


def summarize(metrics: dict[str, Any]) -> str:
    """One log line."""
    keys = [k for k in metrics if k.startswith(("mse_norm_", "mse_pos_"))]
    return " ".join(f"{k}={metrics[k]:.4f}" for k in keys)
