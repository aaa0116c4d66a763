"""``vanp-export``: policy checkpoint -> checked ONNX artifact directory (thin wrapper over export_artifact).

``vanp-export ... --triton`` also writes the artifact's Triton/KServe model repository into
``OUT/triton``; ``vanp-export triton ARTIFACT [--out DIR]`` writes it for an existing artifact
(torch-free, :mod:`export.triton`).

Exit codes: 0 written; 2 bad input (missing/corrupt checkpoint, dataset, flags) with one line on
stderr; 1 an export check failed (one line naming the check), nothing written in either case.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from export.contract import ContractError, version_string


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line + exit 2, as every vanp command
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (also used for --help)."""
    p = _Parser(prog="vanp-export", description=(__doc__ or "").splitlines()[0])
    p.add_argument("--checkpoint", required=True, type=Path, help="policy checkpoint (.safetensors)")
    p.add_argument("--data", required=True, type=Path, help="dataset directory for parity and calibration windows")
    p.add_argument("--out", required=True, type=Path, help="artifact directory to write, e.g. artifacts/default")
    p.add_argument("--fp16", action="store_true", help="also write policy.fp16.onnx (max abs diff <= 1e-2)")
    p.add_argument("--int8", action="store_true", help="also write policy.int8.onnx (static QDQ, calibrated)")
    p.add_argument("--split", default="test", help="held-out split for the parity checks (default: test)")
    p.add_argument("--calib-split", default="train", help="split for int8 calibration windows (default: train)")
    p.add_argument("--n-check", type=int, default=16, help="held-out windows for the checks (default 16)")
    p.add_argument("--n-calib", type=int, default=512,  # export.checks.N_CALIB (that module imports torch)
                   help="int8 calibration windows (default 512, fewer if the split has fewer)")
    p.add_argument("--int8-tolerance", type=float, default=0.1, help="max abs diff allowed for int8 (default 0.1)")
    p.add_argument("--name", default=None, help="model name recorded in the contract (default: the checkpoint's)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads for the checks (default 1)")
    p.add_argument(
        "--triton", action="store_true", help="also write OUT/triton, a Triton/KServe model repository (see vanp-export triton -h)"
    )
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.add_argument("--version", action="version", version=version_string("vanp-export"))
    return p


def build_triton_parser() -> argparse.ArgumentParser:
    """The parser of ``vanp-export triton`` (an existing artifact -> a Triton model repository)."""
    p = _Parser(
        prog="vanp-export triton",
        description="Write the Triton/KServe model repository of an existing vanp artifact (no torch needed).",
    )
    p.add_argument("artifact", type=Path, help="artifact directory (with policy.onnx), e.g. artifacts/default")
    p.add_argument("--out", type=Path, default=None, help="repository directory to write (default: ARTIFACT/triton)")
    p.add_argument("--name", default=None, help="Triton model name (default: the contract's model_name)")
    p.add_argument(
        "--backend",
        choices=("onnxruntime", "python"),
        default="onnxruntime",
        help="tensor model: onnxruntime_onnx platform (stock Triton images, default) or a python-backend "
        "model.py running onnxruntime (servers with the python backend only, e.g. the nvidia-pytriton wheel)",
    )
    p.add_argument(
        "--no-raw",
        action="store_true",
        help="omit NAME_raw (its python backend needs numpy, onnxruntime and Pillow in the server's Python)",
    )
    p.add_argument("--max-batch-size", type=int, default=8, help="max_batch_size of both models (default 8)")
    p.add_argument("--instances", type=int, default=1, help="instance_group count, KIND_CPU (default 1)")
    p.add_argument("--max-queue-delay-us", type=int, default=2000, help="dynamic batching queue delay (default 2000)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads per python-backend instance (default 1)")
    return p


def triton_main(argv: Sequence[str]) -> int:
    """``vanp-export triton ARTIFACT [--out DIR]``."""
    args = build_triton_parser().parse_args(argv)
    from export.triton import RepositoryOptions, TritonExportError, write_model_repository

    try:
        preferred = tuple(b for b in (4, 8) if b <= args.max_batch_size) or (args.max_batch_size,)
        opts = RepositoryOptions(
            name=args.name,
            max_batch_size=args.max_batch_size,
            preferred_batch_sizes=preferred,
            max_queue_delay_us=args.max_queue_delay_us,
            instances=args.instances,
            intra_op_threads=args.threads,
            backend=args.backend,
            raw=not args.no_raw,
        )
        out = args.out or (args.artifact / "triton")
        models = write_model_repository(args.artifact, out, opts)
    except (TritonExportError, ContractError) as exc:
        print(f"vanp-export triton: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out}: models {', '.join(models)} (start: tritonserver --model-repository {out})")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``vanp-export``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["triton"]:  # subcommand: needs neither torch nor a checkpoint
        return triton_main(argv[1:])
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    from export.errors import ExportCheckError, ExportError
    from training.errors import UserError  # the checkpoint and dataset readers are training's

    try:
        from export.onnx_export import export_artifact

        rep = export_artifact(
            args.checkpoint,
            args.data,
            args.out,
            fp16=args.fp16,
            int8=args.int8,
            split=args.split,
            n_check=args.n_check,
            n_calib=args.n_calib,
            calib_split=args.calib_split,
            int8_tolerance=args.int8_tolerance,
            name=args.name,
            threads=args.threads,
        )
    except ExportCheckError as exc:
        print(f"vanp-export: {exc}", file=sys.stderr)
        return 1
    except (ExportError, UserError, ContractError) as exc:
        print(f"vanp-export: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vanp-export: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:
        from export.atomic import EXIT_DISK_FULL, disk_full_message, is_disk_full

        if not is_disk_full(exc):
            raise
        print(f"vanp-export: error: {disk_full_message(exc)}", file=sys.stderr)
        return EXIT_DISK_FULL
    if args.triton:
        status = triton_main([str(args.out), "--threads", str(args.threads)])
        if status:
            return status
    worst = {c["name"]: c["value"] for c in rep["checks"]}
    print(f"wrote {args.out} ({rep['model']['name']} {rep['model']['version']}); {len(worst)} checks passed")
    for name, v in rep["variants"].items():
        if name != "torch":
            print(f"  {name}: MSE 5 s {v['mse_5s']:.4g}, 5 s MSE vs fp32 {v['mse_5s_vs_fp32']:.3g}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
