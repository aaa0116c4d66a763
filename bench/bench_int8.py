"""int8 schemes side by side on this CPU class: accuracy against fp32 and the graph's own QDQ arithmetic, and speed.

For the small backbone, ResNet-18 and ResNet-50, each policy trained a few steps on the synthetic
dataset (as the tiny test policy is, so its outputs are a trained policy's, not random weights'),
exported to fp32 and quantized twice from the same calibration windows:

- ``qdq-u8s8`` — full-range s8 weights (vanp's recipe before the 7-bit scheme);
- ``qdq-u8s8-w7`` — 7-bit weights (what ``vanp-export --int8`` ships).

Both use the rest of ``export.quantize.INT8_SCHEME`` (``qdq-u8s8-w7-fold``: the frames' normalization
and the ReLUs folded); they differ only in the weights' range, the part that depends on the CPU class.
bench/bench_int8_speed.py compares the recipe with and without the folds.

Per scheme, on held-out windows: max abs vs fp32 (the export check's quantity), max abs vs the QDQ
reference (graph optimizations off: the graph's arithmetic in float, the same on every CPU — what
is left is this CPU's kernels), the 5 s MSE change against fp32, and int8/fp32 time at batch 1 and 8
(1 thread, interleaved rounds with the matmul reference). The CPU class is in the JSON result and
printed; full-range weights deviate from the QDQ reference on AVX2-only x86-64 (int16 saturation) and
much less on VNNI/AMX or ARM64.
"""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import interleave, median, table

SCHEMES = {"qdq-u8s8": False, "qdq-u8s8-w7": True}  # scheme -> reduce_range
BACKBONES = ("small", "resnet18", "resnet50")


def _quantize(src: Path, dst: Path, calib: Any, contract: Any, reduce_range: bool) -> Path:
    """``export.quantize.to_int8_static`` (the shipped recipe: folds, exclusions) with the scheme's weight range."""
    from export.quantize import to_int8_static

    return to_int8_static(src, dst, calib, contract, dst.parent, reduce_range=reduce_range)


def bench_backbone(backbone: str, data: Path, work: Path, steps: int, rounds: int) -> dict[str, Any]:
    """Train, export and quantize one backbone's policy under both schemes; accuracy and timing."""
    from export.checks import accuracy, load_windows, run_policy, session
    from export.contract import Contract
    from export.onnx_export import export_artifact
    from export.quantize import qdq_reference_session
    from tests.artifacts.regenerate import build_tiny_policy

    ckpt = build_tiny_policy(data, work / f"{backbone}.safetensors", steps=steps, policy={"encoder": {"backbone": backbone}})
    art = work / backbone
    export_artifact(ckpt, data, art, n_check=4)
    fp32_path = art / "policy.onnx"
    fp32 = session(fp32_path)
    contract = Contract.from_metadata(fp32.get_modelmeta().custom_metadata_map)
    calib = load_windows(data, contract, "train", 32)
    held = load_windows(data, contract, "test", 32)
    fp32_out = run_policy(fp32, contract, held.frames, held.goal)
    acc32 = accuracy(fp32_out, held.actions)
    io_ = contract.io
    feeds = {b: {io_.frames_name: held.frames[np.arange(b) % len(held)], io_.goal_name: held.goal[np.arange(b) % len(held)]}
             for b in (1, 8)}
    sessions = {"fp32": fp32}
    out: dict[str, Any] = {"backbone": backbone, "train_steps": steps, "held_out_windows": len(held),
                           "fp32_mse_5s": acc32["mse_5s"], "schemes": {}}
    for scheme, rr in SCHEMES.items():
        path = _quantize(fp32_path, art / f"policy.{scheme}.onnx", calib, contract, rr)
        sessions[scheme] = session(path)
        q_out = run_policy(sessions[scheme], contract, held.frames, held.goal)
        ref_out = run_policy(qdq_reference_session(path), contract, held.frames, held.goal)
        acc = accuracy(q_out, held.actions)
        out["schemes"][scheme] = {
            "max_abs_vs_fp32": float(np.abs(q_out - fp32_out).max()),
            "max_abs_vs_qdq_reference": float(np.abs(q_out - ref_out).max()),
            "qdq_reference_max_abs_vs_fp32": float(np.abs(ref_out - fp32_out).max()),
            "mse_5s_change": acc["mse_5s"] / acc32["mse_5s"] - 1.0,
        }
    variants = {f"{name} b{b}": (lambda s=s, f=f: s.run(None, f)) for name, s in sessions.items() for b, f in feeds.items()}
    times = interleave(variants, rounds=rounds, warmup=1, shuffle_seed=0)
    med = {k: median(v) for k, v in times.items()}
    out["median_s"] = med
    for scheme in SCHEMES:
        for b in (1, 8):
            out["schemes"][scheme][f"int8/fp32 b{b}"] = med[f"{scheme} b{b}"] / med[f"fp32 b{b}"]
    return out


def run(quick: bool = False) -> dict[str, Any]:
    """Every backbone (quick: fewer training steps and timing rounds)."""
    import torch

    from export.contract import cpu_class
    from tests.synthetic import make_dataset

    torch.set_num_threads(1)
    logging.getLogger().setLevel(logging.ERROR)  # quantize_static's pre-processing advice, per model
    steps, rounds = (10, 5) if quick else (30, 12)
    results = []
    with tempfile.TemporaryDirectory(prefix="vanp-bench-int8-") as tmp:
        data = make_dataset(Path(tmp) / "data", n_traj=6, length=40, seed=0)
        for backbone in BACKBONES:
            results.append(bench_backbone(backbone, data, Path(tmp), steps, rounds))
            print(f"{backbone}: done", flush=True)
    rows = [
        {"backbone": r["backbone"], "scheme": scheme, **{k: v for k, v in s.items()}}
        for r in results
        for scheme, s in r["schemes"].items()
    ]
    print(f"\nCPU class {cpu_class()}; policies trained {steps} steps; {results[0]['held_out_windows']} held-out windows; 1 thread\n")
    print(table(rows, ["backbone", "scheme", "max_abs_vs_fp32", "max_abs_vs_qdq_reference", "qdq_reference_max_abs_vs_fp32",
                       "mse_5s_change", "int8/fp32 b1", "int8/fp32 b8"]))
    return {"steps": steps, "rounds": rounds, "threads": 1, "results": results}
