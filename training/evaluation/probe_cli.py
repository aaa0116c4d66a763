"""Linear probes on frozen frame embeddings: ``vanp-eval probe --data DIR --encoder vanp=ENC [--encoder ...]``.

Each ``--encoder`` is ``LABEL=PATH`` (a pretext ``encoder.safetensors``, e.g. ``vanp=runs/p/checkpoints/encoder.safetensors``
or ``random=runs/p/checkpoints/encoder-init.safetensors``) or ``imagenet=resnet18:/path/to/resnet18-f37072fd.pth``
(local torchvision weights; nothing is downloaded). Probes: ego v and ω, range and bearing of the nearest obstacle in
view, which side a pedestrian is on, world identity. Fit on ``--fit-split`` of ``--data``, scored on
``--eval-split`` of ``--eval-data`` (default: the same dataset). Writes ``--out``/probes.json and probes.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``vanp-eval probe``."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = __doc__
    parser.add_argument("--data", required=True, help="built-in-world dataset to fit the probes on")
    parser.add_argument("--encoder", action="append", required=True, help="LABEL=encoder.safetensors or imagenet=BACKBONE:WEIGHTS")
    parser.add_argument("--fit-split", default="train")
    parser.add_argument("--eval-data", default=None, help="dataset to score on (default: --data)")
    parser.add_argument("--eval-split", default="val")
    parser.add_argument("--out", required=True, help="output directory")


def run(args: argparse.Namespace) -> int:
    """Probe, write, print the table."""
    from export.atomic import atomic_write_bytes, atomic_write_json
    from training.evaluation.probes import probe_markdown, run_probes

    rep = run_probes(args.encoder, args.data, args.fit_split, args.eval_data, args.eval_split)
    out = Path(args.out)
    md = probe_markdown(rep)
    atomic_write_json(out / "probes.json", rep)
    atomic_write_bytes(out / "probes.md", md.encode())
    print(md)
    print(f"wrote {out / 'probes.json'} and {out / 'probes.md'}")
    return 0
