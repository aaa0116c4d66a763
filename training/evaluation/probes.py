"""Linear probes on frozen frame embeddings: what does an encoder see? (and does it cheat by world identity?)

Labels per window (current step t of a built-in-world trajectory):

- ``ego_v``, ``ego_w``: the command in force while frames t-1 -> t were taken (from ``arrays.npz``).
- ``obstacle_range``, ``obstacle_bearing``: the nearest static surface (obstacle — mapped or not — or wall) in the camera's
  field of view: 33 rays over the horizontal FOV, sphere-traced on the world's signed-distance map from
  the ground-truth pose, capped at ``MAX_RANGE``. Bearing is probed only on windows with a hit.
- ``ped_side``: nearest pedestrian in view (within the FOV, <= ``PED_RANGE`` m, not hidden behind a static
  surface): 0 none, 1 left, 2 right.
- ``world``: which world the window comes from (a shortcut detector: an encoder that identifies worlds by
  their colours can fit a world's trajectory without seeing obstacles).

The dataset stores poses and commands, not the world's privileged state, so the obstacle and pedestrian
labels are **recomputed by re-simulating** each world from its seed (``meta.world_seed``) without
rendering; the re-simulated ground-truth poses must equal the stored ones, else the world has changed
since the dataset was made and the probe refuses (a clear error, never silently wrong labels).

Probes are closed-form ridge regressions on standardized features (α fixed at ``ALPHA``, not tuned), and a
ridge classifier (least squares on one-hot targets, argmax) for the classes. Features: the frozen frame
embeddings of frames t-1 and t, concatenated (two frames, so motion is visible). Fit on the fit split's
windows, scored on other worlds (world identity: on the later 30 % of each fit world's windows).
Scores: R² for regressions, accuracy beside the majority-class rate for classes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from training.dataset.format import Dataset
from training.dataset.windows import FrameCache, WindowConfig, WindowIndex
from training.errors import UserError
from training.evaluation.resim import replay
from training.world.rays import ray_cast

log = logging.getLogger(__name__)

MAX_RANGE = 5.0  # m: obstacle rays are capped here
PED_RANGE = 4.0  # m: a pedestrian farther away counts as "none"
N_RAYS = 33
ALPHA = 1e-2  # ridge strength per sample, on standardized features (fixed before any probe was run)
LABELS = ("ego_v", "ego_w", "obstacle_range", "obstacle_bearing", "ped_side", "world")
CLASSES = ("ped_side", "world")


# --------------------------------------------------------------------------------------------
# Privileged labels by re-simulation
# --------------------------------------------------------------------------------------------


def simulate_labels(world_seed: int, length: int, gt: np.ndarray | None) -> dict[str, np.ndarray]:
    """Re-run world ``world_seed`` for ``length`` ticks (no pixels) -> per-tick privileged labels.

    ``gt`` (T, 3) is the dataset's stored ground-truth pose; the re-simulation must reproduce it
    (:func:`training.evaluation.resim.replay` refuses otherwise).
    """
    from training.world.render import CAMERA_HFOV_DEG

    half = np.radians(CAMERA_HFOV_DEG) / 2
    rel = np.linspace(-half, half, N_RAYS)  # (R,) ray bearings in the robot frame, CCW positive (left)
    out = {k: np.zeros(length) for k in ("obstacle_range", "obstacle_bearing", "ped_side")}
    for k, world in enumerate(replay(world_seed, length, gt)):
        sdf = world.layout.static.sdf
        pose = world.gt_pose
        hits = ray_cast(sdf, pose[:2], pose[2] + rel, MAX_RANGE)
        i = int(np.argmin(hits))
        out["obstacle_range"][k] = hits[i]
        out["obstacle_bearing"][k] = rel[i] if hits[i] < MAX_RANGE else np.nan
        side = 0
        if world.crowd.n:
            d = world.crowd.pos - pose[:2]  # (P, 2) world frame
            rng = np.hypot(d[:, 0], d[:, 1])
            bear = np.arctan2(d[:, 1], d[:, 0]) - pose[2]
            bear = (bear + np.pi) % (2 * np.pi) - np.pi
            seen = (np.abs(bear) <= half) & (rng <= PED_RANGE)
            if seen.any():
                # not hidden behind a static surface
                free = ray_cast(sdf, pose[:2], pose[2] + bear[seen], PED_RANGE) >= rng[seen] - 0.3
                if free.any():
                    j = np.flatnonzero(seen)[free][np.argmin(rng[seen][free])]
                    side = 1 if bear[j] > 0 else 2
        out["ped_side"][k] = side
    return out


@dataclass
class ProbeData:
    """Windows of one split with their labels and the global frame indices of frames t-1 and t."""

    frames: np.ndarray  # (N, 2) global frame indices (t-1, t)
    labels: dict[str, np.ndarray]  # name -> (N,)
    order: np.ndarray  # (N,) position of the window within its world, in [0, 1)
    cache: FrameCache


def probe_data(data: Path | str, split: str) -> ProbeData:
    """Every window (t >= 1) of ``split`` of a built-in-world dataset, with the labels of the module docstring."""
    ds = Dataset.open(data)
    if ds.manifest.source.get("kind") != "sim":
        raise UserError(f"{data}: probes need a built-in-world dataset (its privileged state is re-simulated)")
    cache = FrameCache(ds)
    from export.contract import ActionSpec

    spec = ActionSpec(action_min=ds.manifest.action_min, action_max=ds.manifest.action_max)
    index = WindowIndex(ds, split, WindowConfig(n_past=2, n_future=1, goal_horizon=(1, 1), curate=False), spec, cache=cache)
    records = {r.id: r for r in ds.manifest.trajectories}
    frames, order, labels = [], [], {k: [] for k in LABELS}
    for tid in ds.split_ids(split):
        rec = records[tid]
        tr = ds.trajectory(tid)
        seed = rec.meta.get("world_seed")
        if seed is None:
            raise UserError(f"{data}: trajectory {tid} has no meta.world_seed; cannot re-simulate its labels")
        sim = simulate_labels(int(seed), len(tr), tr.gt)
        o = cache.offsets[tid]
        ts = np.arange(1, len(tr) - 1)  # windows with a previous frame and a next command
        frames.append(np.stack([o + ts - 1, o + ts], -1))
        order.append(ts / len(tr))
        labels["ego_v"].append(tr.v[ts - 1])
        labels["ego_w"].append(tr.w[ts - 1])
        for k in ("obstacle_range", "obstacle_bearing", "ped_side"):
            labels[k].append(sim[k][ts])
        labels["world"].append(np.full(len(ts), rec.group))
    del index  # built only to validate the split / frame cache
    return ProbeData(
        frames=np.concatenate(frames), labels={k: np.concatenate(v) for k, v in labels.items()},
        order=np.concatenate(order), cache=cache,
    )  # fmt: skip


# --------------------------------------------------------------------------------------------
# Encoders and embeddings
# --------------------------------------------------------------------------------------------


def load_frame_encoder(spec: str) -> tuple[str, torch.nn.Module, bool]:
    """``label=path/to/encoder.safetensors`` or ``imagenet=resnet18:/path.pth`` -> (label, frame encoder, raw).

    ``raw`` (ImageNet) means: probe the backbone's pooled features (its 512-d map would be random).
    """
    from training.models import EncoderConfig, FrameEncoder

    label, _, arg = spec.partition("=")
    if not arg:
        raise UserError(f"--encoder must be LABEL=PATH (or imagenet=BACKBONE:WEIGHTS), got {spec!r}")
    if label == "imagenet":
        backbone, _, weights = arg.partition(":")
        if backbone not in ("resnet18", "resnet50") or not weights:
            raise UserError(f"--encoder imagenet=resnet18|resnet50:/path/to/weights.pth, got {spec!r}")
        from export.contract import InputSpec

        fe = FrameEncoder(EncoderConfig(backbone=backbone, imagenet_weights=weights), InputSpec())
        return label, fe.eval(), True
    from training.pretext.checkpoint import load_encoder

    state, enc, contract = load_encoder(arg)
    fe = FrameEncoder(enc, contract.input)
    fe.load_state_dict({k[len("frame_encoder.") :]: v for k, v in state.items() if k.startswith("frame_encoder.")})
    return label, fe.eval(), False


@torch.no_grad()
def embed(fe: torch.nn.Module, cache: FrameCache, frames: np.ndarray, raw: bool, batch: int = 256) -> np.ndarray:
    """(N, 2) global frame indices -> (N, 2·F) features: the embeddings of frames t-1 and t, concatenated."""
    uniq, inv = np.unique(frames, return_inverse=True)
    feats = []
    for s in range(0, len(uniq), batch):
        x = torch.from_numpy(np.asarray(cache.frames[uniq[s : s + batch]])).permute(0, 3, 1, 2).float() / 255.0
        if raw:
            x = (x - fe.mean) / fe.std
            feats.append(fe.pool(fe.backbone(x)).numpy())
        else:
            feats.append(fe(x).numpy())
    f = np.concatenate(feats)[inv.reshape(frames.shape)]  # (N, 2, F)
    return f.reshape(len(frames), -1)


# --------------------------------------------------------------------------------------------
# Probes
# --------------------------------------------------------------------------------------------


def ridge_fit(x: np.ndarray, y: np.ndarray, alpha: float = ALPHA) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Standardize x, solve (XᵀX + α·n·I) W = Xᵀ(y − ȳ) -> (mean, std, W with the intercept as last row)."""
    mu, sd = x.mean(0), x.std(0) + 1e-6
    z = (x - mu) / sd
    y2 = y.reshape(len(y), -1)  # (N, K)
    ym = y2.mean(0)
    n, f = z.shape
    w = np.linalg.solve(z.T @ z + alpha * n * np.eye(f), z.T @ (y2 - ym))  # (F, K)
    w = np.vstack([w, ym[None]])  # (F + 1, K): intercept last
    return mu, sd, w if y.ndim > 1 else w[:, 0]


def ridge_predict(model: tuple[np.ndarray, np.ndarray, np.ndarray], x: np.ndarray) -> np.ndarray:
    """Predictions of :func:`ridge_fit`'s model."""
    mu, sd, w = model
    return ((x - mu) / sd) @ w[:-1] + w[-1]


def r2(y: np.ndarray, p: np.ndarray) -> float:
    """Coefficient of determination (1 = perfect, 0 = the mean, < 0 worse than the mean)."""
    return float(1.0 - ((y - p) ** 2).sum() / max(((y - y.mean()) ** 2).sum(), 1e-12))


def probe_scores(x_fit: np.ndarray, fit: ProbeData, x_eval: np.ndarray, ev: ProbeData) -> dict[str, dict[str, float]]:
    """Every probe: fit on ``fit``, score on ``ev`` (world identity: time split within ``fit``)."""
    out: dict[str, dict[str, float]] = {}
    for name in ("ego_v", "ego_w", "obstacle_range", "obstacle_bearing"):
        yf, ye = fit.labels[name].astype(np.float64), ev.labels[name].astype(np.float64)
        mf, me = np.isfinite(yf), np.isfinite(ye)
        model = ridge_fit(x_fit[mf], yf[mf])
        out[name] = {"r2": r2(ye[me], ridge_predict(model, x_eval[me])), "n_eval": int(me.sum())}
    out["ped_side"] = _classify(x_fit, fit.labels["ped_side"], x_eval, ev.labels["ped_side"])
    early = fit.order < 0.7
    out["world"] = _classify(x_fit[early], fit.labels["world"][early], x_fit[~early], fit.labels["world"][~early])
    return out


def _classify(xf: np.ndarray, yf: np.ndarray, xe: np.ndarray, ye: np.ndarray) -> dict[str, float]:
    classes = np.unique(yf)
    onehot = (yf[:, None] == classes[None]).astype(np.float64)  # (N, K)
    pred = classes[np.argmax(ridge_predict(ridge_fit(xf, onehot), xe), axis=1)]
    majority = classes[np.argmax(onehot.sum(0))]
    return {"accuracy": float((pred == ye).mean()), "majority": float((ye == majority).mean()),
            "classes": int(len(classes)), "n_eval": int(len(ye))}  # fmt: skip


def run_probes(encoders: list[str], data: Path | str, fit_split: str = "train", eval_data: Path | str | None = None,
               eval_split: str = "val") -> dict[str, Any]:
    """Every encoder x every probe -> a JSON-able report."""
    fit = probe_data(data, fit_split)
    ev = probe_data(eval_data or data, eval_split)
    report: dict[str, Any] = {
        "data": str(data), "fit_split": fit_split, "eval_data": str(eval_data or data), "eval_split": eval_split,
        "windows": {"fit": int(len(fit.frames)), "eval": int(len(ev.frames))},
        "label_stats": {"ped_side_counts_eval": np.bincount(ev.labels["ped_side"].astype(int), minlength=3).tolist(),
                        "obstacle_hit_fraction_eval": float(np.isfinite(ev.labels["obstacle_bearing"]).mean())},
        "alpha": ALPHA, "encoders": {},
    }  # fmt: skip
    for spec in encoders:
        label, fe, raw = load_frame_encoder(spec)
        xf, xe = embed(fe, fit.cache, fit.frames, raw), embed(fe, ev.cache, ev.frames, raw)
        report["encoders"][label] = {"features": int(xf.shape[1]), "scores": probe_scores(xf, fit, xe, ev)}
        log.info("probe %s: %s", label, report["encoders"][label]["scores"])
    return report


def probe_markdown(rep: dict[str, Any]) -> str:
    """One row per encoder: R² of the four regressions, accuracy (majority rate) of the two classes."""
    lines = [
        "| encoder | features | ego v R² | ego ω R² | obstacle range R² | obstacle bearing R² | pedestrian side acc. (majority) | world id acc. (majority) |",
        "|---|--:|--:|--:|--:|--:|--:|--:|",
    ]
    for label, e in rep["encoders"].items():
        s = e["scores"]
        lines.append(
            f"| {label} | {e['features']} | {s['ego_v']['r2']:.2f} | {s['ego_w']['r2']:.2f} | {s['obstacle_range']['r2']:.2f} | "
            f"{s['obstacle_bearing']['r2']:.2f} | {s['ped_side']['accuracy']:.2f} ({s['ped_side']['majority']:.2f}) | "
            f"{s['world']['accuracy']:.2f} ({s['world']['majority']:.2f}) |"
        )
    return "\n".join(lines) + "\n"
