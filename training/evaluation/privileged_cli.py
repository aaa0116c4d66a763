"""The privileged-MLP baseline beside goal-only: ``vanp-eval privileged --data TRAIN --test TEST --out DIR``.

Trains the goal-only baseline (the downstream loop, ``--config`` + ``--set`` overrides, ``model.kind=goal-only``)
and an MLP given the goal, the true (v, ω) history, 16 depth rays across the camera's field of view and the
nearest 3 pedestrians (all re-simulated from the built-in world's seeds; see
``training/evaluation/privileged.py``) on the train / val splits of ``--data``, scores both on ``--test-split``
of ``--test`` (position MSE at 3 s / 5 s, the authors' convention), and reports the ratio goal-only / privileged
at 5 s with a world-clustered 95 % bootstrap interval (issue 15's target: >= 2). Writes ``--out``/privileged.json
and privileged.md (plus the goal-only run and ``privileged-mlp.safetensors``) and prints the table.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``vanp-eval privileged``."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = __doc__
    parser.add_argument("--data", required=True, help="built-in-world dataset with train and val splits")
    parser.add_argument("--test", required=True, help="built-in-world dataset holding the test windows")
    parser.add_argument("--test-split", default="test", help="split of --test to score (default: test)")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--config", default="downstream-cpu.yaml",
                        help="downstream config for both (packaged name or path; default downstream-cpu.yaml)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="dotted downstream-config override for both (repeatable), e.g. optim.epochs=30")
    parser.add_argument("--hidden", type=int, default=256, help="hidden width of the privileged MLP (default 256)")
    parser.add_argument("--inputs", default="goal,velocity,rays,pedestrians",
                        help="the MLP's input groups, comma-separated (an ablation leaves some out; goal is required)")
    parser.add_argument("--n-boot", type=int, default=10_000, help="bootstrap draws of the test worlds (default 10000)")


def run(args: argparse.Namespace) -> int:
    """Train both, score, write, print the table."""
    from training.errors import UserError
    from training.evaluation.privileged import run_privileged

    for flag in ("data", "test"):
        if not Path(getattr(args, flag)).is_dir():
            raise UserError(f"--{flag} {getattr(args, flag)} is not a dataset directory")
    bad = [s for s in args.set if "=" not in s]
    if bad:
        raise UserError(f"--set must be KEY=VALUE, got {bad[0]!r}")
    report = run_privileged(args.data, args.test, args.out, config=args.config, overrides=args.set,
                            test_split=args.test_split, hidden=args.hidden, n_boot=args.n_boot,
                            inputs=tuple(g.strip() for g in args.inputs.split(",") if g.strip()))  # fmt: skip
    out = Path(args.out)
    print((out / "privileged.md").read_text())
    print(f"wrote {out / 'privileged.json'} and {out / 'privileged.md'} (target holds={report['ratio_5s']['holds']})")
    return 0
