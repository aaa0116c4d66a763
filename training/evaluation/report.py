"""Scoring checkpoints into one report: JSON, markdown tables shaped like the paper's Table 1.

:func:`score_checkpoints` loads each policy checkpoint, scores it on one split of a dataset (all models on
the very same windows) and returns a JSON-able report; :func:`markdown_table` renders it. One row per
(type, method, weight, frames); a frozen and a fine-tuned checkpoint of the same row fill its two halves.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from export.contract import Contract
from training.dataset.format import Dataset, manifest_sha256
from training.dataset.windows import FrameCache, WindowConfig, WindowIndex
from training.errors import UserError
from training.evaluation.score import HORIZONS, Predictions, predict_windows, trajectory_metrics
from training.models import PolicyModel

log = logging.getLogger(__name__)

BACKBONE_NAMES = {"small": "SmallCNN", "resnet18": "ResNet-18", "resnet50": "ResNet-50"}
DEFINITIONS = {
    "mse_pos_3s / mse_pos_5s": "m², the authors' convention (F.mse_loss): mean over windows, the first 12 / all 20 "
    "waypoints and both coordinates of the squared position error, both trajectories integrated as a unicycle "
    "from the model's (v, ω) at dt = 1/rate",
    "mse_pos_sum_3s / mse_pos_sum_5s": "m²: the same with x² + y² summed per waypoint (|p̂_k - p_k|²), 2x mse_pos",
    "mse_norm_3s / mse_norm_5s": "unitless: mean squared error of the normalized (v, ω) over the first 12 / 20 steps",
    "fde_5s": "m: mean distance between the last predicted and true waypoints",
}


def resolve_checkpoint(path: Path | str) -> Path:
    """A policy checkpoint file, or a run directory holding ``checkpoints/policy.safetensors``."""
    p = Path(path)
    if p.is_dir():
        cand = p / "checkpoints" / "policy.safetensors"
        if not cand.is_file():
            raise UserError(f"{p} is a directory without checkpoints/policy.safetensors")
        return cand
    if not p.is_file():
        raise UserError(f"checkpoint {p} does not exist")
    return p


@dataclass
class ScoredModel:
    """One checkpoint's identity, metrics and predictions."""

    checkpoint: str
    label: str
    description: dict[str, Any]
    metrics: dict[str, float]
    predictions: Predictions
    contract: Contract


def describe(model: PolicyModel, ckpt_config: dict[str, Any], contract: Contract) -> dict[str, Any]:
    """Table-1 style identity of a checkpoint: kind, init, mode, frames, method name, type."""
    ds_cfg = ckpt_config.get("downstream", {}).get("model", {})
    kind = ds_cfg.get("kind", "policy" if model.use_images else "goal-only")
    init = str(ds_cfg.get("init", "random")).partition(":")[0]
    mode = ds_cfg.get("mode", "frozen")
    single = contract.input.n_frames == 1
    if kind != "policy":
        return {
            "kind": kind, "init": "-", "mode": "-", "frames": "-", "type": "Baseline",
            "method": "Goal-only MLP" if kind == "goal-only" else "Mean trajectory", "weight": "-",
        }  # fmt: skip
    backbone = BACKBONE_NAMES.get(model.cfg.encoder.backbone, model.cfg.encoder.backbone)
    typ = {
        "random": "End-to-End" if mode == "finetune" else "Backbone Random",
        "imagenet": "Backbone Supervised",
        "vanp": "Backbone Self-Supervised",
    }.get(init, init)
    method = backbone if single else f"{backbone}Transformer"
    if ds_cfg.get("freeze_history") and mode == "frozen" and not single:
        method += " (Transformer frozen)"  # its own row: only the goal MLP and the head trained
    return {
        "kind": kind,
        "init": init,
        "mode": mode,
        "frames": "single" if single else "multi",
        "type": typ,
        "method": method,
        "weight": {"random": "Random", "imagenet": "ImageNet", "vanp": "VANP"}.get(init, init),
    }


def score_checkpoints(
    checkpoints: list[Path | str],
    data: Path | str,
    split: str = "test",
    history: int = 6,
    batch_size: int = 256,
    labels: list[str] | None = None,
    progress: bool = False,
) -> tuple[dict[str, Any], list[ScoredModel]]:
    """Score every checkpoint on the same windows of ``data``/``split`` -> (report, scored models)."""
    from training.policy_checkpoint import load_policy

    ds = Dataset.open(data)
    cache = FrameCache(ds)
    loaded = []
    for i, c in enumerate(checkpoints):
        path = resolve_checkpoint(c)
        model, contract, ckpt = load_policy(path)
        m = ds.manifest
        have = (contract.input.height, contract.input.width, contract.input.rate_hz)
        if have != (m.image_height, m.image_width, m.rate_hz):
            raise UserError(
                f"{path} expects {have[0]}x{have[1]} frames at {have[2]:g} Hz but dataset {ds.root} has "
                f"{m.image_height}x{m.image_width} at {m.rate_hz:g} Hz"
            )
        label = labels[i] if labels and i < len(labels) else path.parent.parent.name
        loaded.append((path, label, model, contract, ckpt))
    # Every model sees the same windows: the longest history any of them needs, the common horizon, and the
    # curation the first checkpoint was trained with.
    tau_max = max([history] + [c.input.n_frames for _, _, _, c, _ in loaded])
    horizons = {c.actions.horizon for _, _, _, c, _ in loaded}
    # The local goal as each model was trained to receive it (contract.goal; a version-1 contract is paper).
    goal_h = {(c.goal.definition, c.goal.horizon_steps, c.goal.lookahead_m, c.goal.chord_margin_m)
              for _, _, _, c, _ in loaded}
    if len(horizons) != 1 or len(goal_h) != 1:
        raise UserError(f"checkpoints predict different horizons {sorted(horizons)} / goals {sorted(goal_h, key=str)}")
    horizon, (goal_def, gh, look, margin) = horizons.pop(), goal_h.pop()
    curate = bool(loaded[0][4].config.get("downstream", {}).get("data", {}).get("curate", True))
    wcfg = WindowConfig(n_past=tau_max, n_future=horizon, goal_horizon=(gh, gh), goal=goal_def,
                        goal_lookahead_m=(look, look), goal_chord_margin_m=margin, curate=curate)
    scored: list[ScoredModel] = []
    for path, label, model, contract, ckpt in loaded:
        index = WindowIndex(ds, split, wcfg, contract.actions, cache=cache)
        p = predict_windows(model, index, contract.input.n_frames, batch_size, progress=progress)
        metrics = trajectory_metrics(p.pred, p.target, contract.actions, contract.dt)
        desc = describe(model, ckpt.config, contract)
        log.info("%s: %s", label, " ".join(f"{k}={v:.4f}" for k, v in metrics.items()))
        scored.append(ScoredModel(str(path), label, desc, metrics, p, contract))
    report = {
        "data": str(Path(data).resolve()),
        "dataset_manifest_sha256": manifest_sha256(ds.root),
        "split": split,
        "trajectories": len(ds.split_ids(split)),
        "windows": len(scored[0].predictions.pred),
        "window": {"n_past": tau_max, "n_future": horizon, "goal": goal_def, "goal_horizon": gh,
                   "goal_lookahead_m": look, "goal_chord_margin_m": margin, "curate": curate},
        "definitions": DEFINITIONS,
        "models": [
            {"label": s.label, "checkpoint": s.checkpoint, **s.description, "metrics": s.metrics} for s in scored
        ],
    }
    return report, scored


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"


def markdown_table(report: dict[str, Any], metric: str = "mse_pos") -> str:
    """Table 1 layout: Type | Method | Weight | Single | Multi | Frozen 3s 5s | Fine-tuned 3s 5s.

    ``metric`` is ``mse_pos`` (m², the paper's quantity) or ``mse_norm`` (normalized velocity space).
    Baselines have no encoder: their numbers fill both halves.
    """
    labels = [lab for _, lab in HORIZONS]
    rows: dict[tuple[str, str, str, str], dict[str, float]] = {}
    for m in report["models"]:
        key = (m["type"], m["method"], m["weight"], m["frames"])
        row = rows.setdefault(key, {})
        halves = ("frozen", "finetune") if m["kind"] != "policy" else (m["mode"],)
        for half in halves:
            for lab in labels:
                val = m["metrics"].get(f"{metric}_{lab}")
                if val is not None:
                    row[f"{half}_{lab}"] = val
    unit = "m²" if metric == "mse_pos" else "normalized"
    head = (
        f"| Type | Method | Weight | Single-frame | Multiple-frame | Frozen {labels[0]} ({unit}) | "
        f"Frozen {labels[1]} | Fine-tuned {labels[0]} | Fine-tuned {labels[1]} |"
    )
    lines = [head, "|---|---|---|:-:|:-:|--:|--:|--:|--:|"]
    for (typ, method, weight, frames), row in rows.items():
        single = "✓" if frames == "single" else "✗"
        multi = "✓" if frames == "multi" else "✗"
        cells = [_fmt(row.get(f"{h}_{lab}")) for h in ("frozen", "finetune") for lab in labels]
        lines.append(f"| {typ} | {method} | {weight} | {single} | {multi} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def markdown_report(report: dict[str, Any]) -> str:
    """Both tables plus the definitions and what was scored."""
    out = [
        f"Scored on split `{report['split']}` of `{report['data']}`: {report['trajectories']} trajectories, "
        f"{report['windows']} windows (same windows for every model).",
        "",
        "Position MSE of the integrated trajectories (m²):",
        "",
        markdown_table(report, "mse_pos"),
        "",
        "MSE in normalized velocity space (unitless):",
        "",
        markdown_table(report, "mse_norm"),
        "",
    ]
    out += [f"- `{k}`: {v}" for k, v in report["definitions"].items()]
    return "\n".join(out) + "\n"


def pick_examples(n_windows: int, k: int) -> np.ndarray:
    """``k`` evenly spaced window positions (deterministic)."""
    return np.unique(np.linspace(0, max(n_windows - 1, 0), num=min(k, n_windows)).round().astype(int))
