"""Console entry points ``vanp-data``, ``vanp-train`` and ``vanp-eval``: thin dispatchers.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> int``;
this file only wires them up, turns :class:`~training.errors.UserError` (and the contract's
``ContractError``) into one line on stderr with exit code 2, a full disk (ENOSPC / EFBIG / EDQUOT) into one
line with exit code 74, and keeps tracebacks for real bugs.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from export.atomic import EXIT_DISK_FULL, disk_full_message, is_disk_full
from export.contract import ContractError, version_string
from export.errors import ExportError
from training.errors import UserError

# subcommand -> module; a module that does not import (missing optional piece) is left out of --help.
DATA_COMMANDS = {
    "synth": "training.world.cli",
    "ingest": "training.ingest.cli",
    "inspect": "training.dataset.inspect",
    "import-gnm": "training.ingest.gnm_cli_import",
    "export-gnm": "training.ingest.gnm_cli_export",
    "request": "training.dataset.request",
}
TRAIN_COMMANDS = {
    "pretext": "training.pretext.cli",
    "downstream": "training.downstream.cli",
    "default-model": "training.default_model",
}
EVAL_COMMANDS = {
    "score": "training.evaluation.cli",
    "claim": "training.evaluation.claim_cli",
    "probe": "training.evaluation.probe_cli",
    "privileged": "training.evaluation.privileged_cli",
    "drive": "training.evaluation.drive.cli",
    "explain": "training.evaluation.explain_cli",
    "reproduce": "training.evaluation.reproduce_cli",
}


def _dispatch(prog: str, commands: dict[str, str], argv: Sequence[str] | None) -> int:
    parser = argparse.ArgumentParser(prog=prog)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("--version", action="version", version=version_string(prog))
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    argv = list(sys.argv[1:] if argv is None else argv)
    # Import only the chosen subcommand's module (they pull in torch, mujoco, ...); all of them for --help.
    chosen = [a for a in argv if a in commands][:1]
    for name, module_name in commands.items():
        if chosen and name != chosen[0]:
            sub.add_parser(name)
            continue
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name and (exc.name == module_name or module_name.startswith(exc.name + ".")):
                continue  # this subcommand is not built (yet)
            raise
        p = sub.add_parser(name, help=(module.__doc__ or "").strip().splitlines()[0] if module.__doc__ else None)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        return int(args._run(args) or 0)
    except (UserError, ContractError, ExportError) as exc:
        print(f"{prog} {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog} {args.command}: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:
        if not is_disk_full(exc):
            raise
        print(f"{prog} {args.command}: error: {disk_full_message(exc)}", file=sys.stderr)
        return EXIT_DISK_FULL


def data(argv: Sequence[str] | None = None) -> int:
    """``vanp-data``: synth, ingest, inspect, GNM import/export, request files."""
    return _dispatch("vanp-data", DATA_COMMANDS, argv)


def train(argv: Sequence[str] | None = None) -> int:
    """``vanp-train``: pretext, downstream, default-model."""
    return _dispatch("vanp-train", TRAIN_COMMANDS, argv)


def evaluate(argv: Sequence[str] | None = None) -> int:
    """``vanp-eval``: score, claim (the learning-claim protocol), probe (linear probes on frozen embeddings), drive."""
    return _dispatch("vanp-eval", EVAL_COMMANDS, argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(data())
