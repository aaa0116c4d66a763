"""What int8 calibration costs: wall time and peak memory of ``export.quantize.to_int8_static`` on N windows.

``vanp-export --int8`` calibrates on ``--n-calib`` training windows (default ``export.checks.N_CALIB``).
onnxruntime's MinMax calibrator reduces every tensor to its min / max per batch, so more windows should
cost time, not memory; this measures both for any fp32 ``policy.onnx`` whose input geometry matches the
dataset's frames, e.g. the random-weight ResNet-50 of ``bench/bench_zenoh.py``:

    .venv/bin/python bench/calib_cost.py --model artifacts/bench-zenoh/resnet50-fp32 \
        --data artifacts/default.work/data --n 512

onnxruntime's calibration session uses its default threads (every core). Prints one JSON line (windows,
seconds, peak RSS in MiB, CPU class). Not part of ``bench/run.py``: it
needs a trained model's dataset and a model directory that the other benchmarks make.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, required=True, help="artifact directory holding policy.onnx (fp32)")
    ap.add_argument("--data", type=Path, required=True, help="dataset whose train split gives the windows")
    ap.add_argument("--n", type=int, default=512, help="calibration windows (default 512)")
    args = ap.parse_args(argv)

    from export.checks import load_windows
    from export.contract import cpu_class
    from export.quantize import to_int8_static
    from service.engine import Engine

    contract = Engine.load(args.model).contract
    windows = load_windows(args.data, contract, "train", args.n)
    rss_windows = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        to_int8_static(args.model / "policy.onnx", Path(d) / "policy.int8.onnx", windows, contract, Path(d))
    print(json.dumps({
        "model": str(args.model), "windows": len(windows), "calibration_s": round(time.perf_counter() - t, 1),
        "rss_after_loading_windows_mib": round(rss_windows), "peak_rss_mib": round(
            resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024), "cpu_class": cpu_class(),
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
