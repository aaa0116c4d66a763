"""PNG of predicted vs ground-truth trajectories for a few windows (matplotlib, Agg backend, atomic write)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from export.atomic import atomic_write_bytes
from export.contract import denormalize_actions, integrate_unicycle, polar_to_xy
from training.evaluation.report import ScoredModel, pick_examples


def trajectory_figure(scored: list[ScoredModel], path: Path | str, n_examples: int = 6) -> Path:
    """Grid of windows: ground truth (black), each model's prediction (coloured), the local goal (star)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first = scored[0]
    idx = pick_examples(len(first.predictions.pred), n_examples)
    cols = min(3, len(idx))
    rows = int(np.ceil(len(idx) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 4 * rows), squeeze=False)
    dt = first.contract.dt
    for ax, i in zip(axes.flat, idx, strict=False):
        gt = integrate_unicycle(denormalize_actions(first.predictions.target[i], first.contract.actions), dt)
        # Robot frame: x forward drawn upwards, y left drawn to the left.
        ax.plot(-gt[:, 1], gt[:, 0], "k-o", ms=3, lw=2, label="ground truth")
        for s in scored:
            pr = integrate_unicycle(denormalize_actions(s.predictions.pred[i], s.contract.actions), dt)
            ax.plot(-pr[:, 1], pr[:, 0], "-", marker=".", ms=3, label=s.label)
        g = polar_to_xy(first.predictions.goal[i])
        ax.plot(-g[1], g[0], "*", color="gold", mec="k", ms=12, label="local goal")
        ax.plot(0, 0, "^", color="grey", ms=8)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"window {i}", fontsize=9)
        ax.set_xlabel("left ← y (m)")
        ax.set_ylabel("x forward (m)")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(idx) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7, loc="best")
    fig.suptitle(f"predicted vs ground-truth trajectories ({len(first.predictions.pred)} windows scored)", fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path
