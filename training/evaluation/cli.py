"""Score policy checkpoints on held-out data: ``vanp-eval score --checkpoint CKPT --data DIR [--split test]``.

Writes ``score.json`` (all metrics), ``score.md`` (tables shaped like the paper's Table 1, position MSE in m²
and normalized-velocity MSE) and ``trajectories.png`` (predicted vs ground truth) to ``--out`` (default:
``<first checkpoint's run>/eval-<split>``) and prints the markdown. ``--checkpoint`` may repeat: all models
are scored on the same windows and share one table.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``vanp-eval score``."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = __doc__
    parser.add_argument("--checkpoint", action="append", required=True, help="policy checkpoint or run dir (repeatable)")
    parser.add_argument("--label", action="append", help="row label per --checkpoint (default: the run name)")
    parser.add_argument("--data", required=True, help="dataset directory")
    parser.add_argument("--split", default="test", help="train | val | test | all (default: test)")
    parser.add_argument("--out", help="output directory (default: <run>/eval-<split>)")
    parser.add_argument("--history", type=int, default=6, help="window history length, so single- and multi-frame "
                        "models are scored on the same windows (default: 6)")  # fmt: skip
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--examples", type=int, default=6, help="windows drawn in trajectories.png")


def run(args: argparse.Namespace) -> int:
    """Score, write the three files, print the markdown."""
    from export.atomic import atomic_write_bytes, atomic_write_json
    from training.errors import UserError
    from training.evaluation.plots import trajectory_figure
    from training.evaluation.report import markdown_report, resolve_checkpoint, score_checkpoints

    if args.history < 1 or args.batch_size < 1:
        raise UserError("--history and --batch-size must be >= 1")
    report, scored = score_checkpoints(
        args.checkpoint, args.data, args.split, args.history, args.batch_size, args.label, progress=True
    )
    out = Path(args.out) if args.out else resolve_checkpoint(args.checkpoint[0]).parent.parent / f"eval-{args.split}"
    md = markdown_report(report)
    atomic_write_json(out / "score.json", report)
    atomic_write_bytes(out / "score.md", md.encode())
    trajectory_figure(scored, out / "trajectories.png", args.examples)
    print(md)
    print(f"wrote {out / 'score.json'}, {out / 'score.md'}, {out / 'trajectories.png'}")
    return 0
