"""Grad-CAM pictures and measured attention: ``vanp-eval explain --checkpoint LABEL=CKPT ... --data DIR``.

Each ``--checkpoint`` is a policy checkpoint (or run directory) with its column label, e.g.
``--checkpoint random=runs/ds-random --checkpoint vanp=runs/ds-vanp``. Without an ``imagenet=`` one the
ImageNet column reads "n/a: no weights" (vanp never downloads weights). Writes to ``--out``:

- ``explain.png``: ``--rows`` test windows; per encoder Grad-CAM of Σ ω̂, of Σ v̂, and the last-stage activation;
- ``attention.json`` / ``attention.md``: per segmentation class, the share of ReLU(Grad-CAM) on its pixels
  beside its pixel share, per encoder, with world-clustered 95 % CIs, on all windows and on the
  vision-needed ones (needs a dataset made with ``vanp-data synth --segmentation``).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

NO_WEIGHTS = "n/a: no weights"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``vanp-eval explain``."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = __doc__
    parser.add_argument("--checkpoint", action="append", required=True, metavar="LABEL=CKPT",
                        help="policy checkpoint or run dir with its column label (repeatable)")  # fmt: skip
    parser.add_argument("--data", required=True, help="dataset directory (with segmentation for the attention table)")
    parser.add_argument("--split", default="test", help="split to explain (default: test)")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--windows", type=int, default=400, help="at most this many windows, evenly spaced (default 400)")
    parser.add_argument("--rows", type=int, default=4, help="windows drawn in explain.png (default 4)")
    parser.add_argument("--n-boot", type=int, default=2000, help="bootstrap draws of the CIs (default 2000)")


def parse_checkpoints(items: list[str]) -> dict[str, str]:
    """``["LABEL=PATH", ...]`` -> {label: path}; a malformed item is a one-line error naming the flag."""
    from training.errors import UserError

    out: dict[str, str] = {}
    for it in items:
        label, sep, path = it.partition("=")
        if not sep or not label or not path:
            raise UserError(f"--checkpoint must be LABEL=PATH, got {it!r}")
        if label in out:
            raise UserError(f"--checkpoint label {label!r} given twice")
        out[label] = path
    return out


def explain_checkpoints(checkpoints: dict[str, str], data: Path | str, out: Path | str, split: str = "test",
                        windows: int = 400, rows: int = 4, n_boot: int = 2000) -> dict[str, Any]:
    """Load every checkpoint, explain the same windows, write the picture and the attention table -> report."""
    from export.atomic import atomic_write_bytes, atomic_write_json
    from training.dataset.format import Dataset
    from training.dataset.windows import FrameCache, WindowConfig, WindowIndex
    from training.errors import UserError
    from training.evaluation import explain as ex
    from training.evaluation.report import resolve_checkpoint
    from training.policy_checkpoint import load_policy

    out = Path(out)
    ds = Dataset.open(data)
    loaded = {}
    for label, c in checkpoints.items():
        model, contract, ckpt = load_policy(resolve_checkpoint(c))
        if not model.use_images:
            raise UserError(f"--checkpoint {label}: a goal-only model has no encoder to explain")
        loaded[label] = (model, contract, ckpt)
    first = next(iter(loaded.values()))
    contract = first[1]
    tau = max(c.input.n_frames for _, c, _ in loaded.values())
    g = contract.goal
    curate = bool(first[2].config.get("downstream", {}).get("data", {}).get("curate", True))
    wcfg = WindowConfig(n_past=max(tau, 1), n_future=contract.actions.horizon, goal_horizon=(g.horizon_steps, g.horizon_steps),
                        goal=g.definition, goal_lookahead_m=(g.lookahead_m, g.lookahead_m),
                        goal_chord_margin_m=g.chord_margin_m, curate=curate)  # fmt: skip
    index = WindowIndex(ds, split, wcfg, contract.actions, cache=FrameCache(ds))
    n = len(index)
    pos = np.unique(np.linspace(0, n - 1, min(windows, n)).round().astype(np.int64))
    win = ex.load_windows(ds, index, pos)
    maps: dict[str, Any] = {}
    for label, (model, c, _) in loaded.items():
        maps[label] = ex.explain_model(model, c.input.n_frames, win)
    na = {} if "imagenet" in loaded else {"imagenet": NO_WEIGHTS}
    # Columns in the paper's order (Random, ImageNet, VANP), then any other label; ImageNet says why it is missing.
    drawn: dict[str, Any] = {**maps, **na}
    drawn = {k: drawn[k] for k in sorted(drawn, key=lambda k: (["random", "imagenet", "vanp"] + [k]).index(k))}
    order = {k: v for k, v in drawn.items() if not isinstance(v, str)}
    sel = np.unique(np.linspace(0, len(pos) - 1, min(rows, len(pos))).round().astype(np.int64))
    ex.figure(win, drawn, sel, out / "explain.png")
    report: dict[str, Any] = {"data": str(data), "split": split, "windows_explained": int(len(pos)),
                              "checkpoints": checkpoints, "not_available": na, "figure": str(out / "explain.png")}  # fmt: skip
    if win.labels is not None:
        att = ex.measure_attention(order, win, n_boot=n_boot)
        report["attention"] = att
        atomic_write_bytes(out / "attention.md", ex.attention_markdown(att, na).encode())
    else:
        report["attention"] = None
        report["attention_missing"] = "the dataset has no segmentation (vanp-data synth --segmentation)"
    atomic_write_json(out / "attention.json", report)
    return report


def run(args: argparse.Namespace) -> int:
    """Explain, write, print the table."""
    from training.errors import UserError

    if args.windows < 1 or args.rows < 1 or args.n_boot < 1:
        raise UserError("--windows, --rows and --n-boot must be >= 1")
    rep = explain_checkpoints(parse_checkpoints(args.checkpoint), args.data, args.out, args.split, args.windows,
                              args.rows, args.n_boot)  # fmt: skip
    out = Path(args.out)
    if rep["attention"] is not None:
        print((out / "attention.md").read_text())
    else:
        print(rep["attention_missing"])
    print(f"wrote {out / 'explain.png'}, {out / 'attention.json'}" + (", attention.md" if rep["attention"] else ""))
    return 0
