"""Train the downstream navigation policy (or a baseline): ``vanp-train downstream --config FILE [key=value ...]``.

Examples::

    vanp-train downstream --config training/configs/downstream-cpu.yaml \\
        data.root=data/world model.init=vanp:runs/pretext/checkpoints/encoder.safetensors model.mode=frozen
    vanp-train downstream --config training/configs/downstream-goal-only.yaml data.root=data/world
"""

from __future__ import annotations

import argparse

from training.config import load_config, print_config
from training.downstream.config import DownstreamConfig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--config FILE`` plus dotted overrides."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = __doc__
    parser.add_argument("--config", help="YAML config (training/configs/downstream-*.yaml); defaults if omitted")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run from its last per-epoch checkpoint (exact: same result as uninterrupted)")
    parser.add_argument("--print-config", action="store_true", help="print the resolved config (file + overrides) as YAML and exit")
    parser.add_argument(
        "overrides",
        nargs="*",
        metavar="KEY=VALUE",
        help="dotted overrides, e.g. model.init=vanp:CKPT model.mode=finetune model.frames=single optim.epochs=10",
    )


def run(args: argparse.Namespace) -> int:
    """Load the config, train, print the checkpoint path and its validation scores."""
    from training.downstream.loop import POLICY_FILE, train_downstream

    overrides = list(args.overrides) + (["run.resume=true"] if args.resume else [])
    cfg = load_config(DownstreamConfig, args.config, overrides)
    if args.print_config:
        print_config(cfg)
        return 0
    run_dir = train_downstream(cfg)
    print(run_dir / "checkpoints" / POLICY_FILE)
    return 0
