"""int8 vs fp32 speed on this CPU class, the previous int8 recipe beside the shipped one, with where the time goes.

For the default model (``artifacts/default.work``'s trained checkpoint, or ``$VANP_DEFAULT_WORK``;
skipped when absent: small backbone width 8, E = 64) and the small backbone of bench/bench_export.py
(random weights, width 32, E = 512), each exported to fp32 ``policy.onnx`` and quantized twice from
the same 32 train windows:

- ``qdq-u8s8-w7`` — the previous recipe: Conv/MatMul/Gemm quantized, the normalization in float
  (its constants broadcast to whole frames), ReLUs left between Dequantize and Quantize;
- ``qdq-u8s8-w7-fold`` — ``export.quantize.INT8_SCHEME``, what ``vanp-export --int8`` ships:
  the normalization folded into the first conv (uint8 pixels straight into it where it is int8),
  ReLUs folded into their convs.

Accuracy on 16 held-out test windows against PyTorch (the export check's quantity, limit 0.1 for a
trained model; the random-weight small backbone is only for speed). Timing: 1 thread, interleaved
shuffled rounds of fp32 / old / new at batch 1 and 8, medians of the calling thread's CPU time
(``time.thread_time``: onnxruntime with one intra-op thread runs on the caller; on a shared machine
this is steadier than wall time, which is reported too). Per op type: onnxruntime's profile at batch
8 (``bench/ort_profile.py --by-op``), fp32 vs the shipped int8.
"""

from __future__ import annotations

import os
import random
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import median, table

ROOT = Path(__file__).resolve().parent.parent
OLD = {"fold": False, "op_types": ["Conv", "MatMul", "Gemm"]}  # qdq-u8s8-w7: to_int8_static options


def _default_work() -> Path:
    return Path(os.environ.get("VANP_DEFAULT_WORK", ROOT / "artifacts" / "default.work"))


def _models(tmp: Path) -> list[tuple[str, Any, Any, Path]]:
    """(name, torch model, contract, dataset dir) for the default model (if built) and the small backbone."""
    import torch

    from export.contract import Contract
    from tests.synthetic import make_dataset
    from training.models import EncoderConfig, PolicyConfig, PolicyModel
    from training.policy_checkpoint import load_policy, policy_contract

    out = []
    from training.default_model import FULL

    # The served policy is the plan's last DAgger round's (behaviour cloning's when it has none).
    run = f"policy-dagger{FULL.dagger_rounds}" if FULL.dagger_rounds else "policy"
    ckpt = _default_work() / "runs" / run / "checkpoints" / "policy.safetensors"
    if ckpt.is_file() and (_default_work() / "data").is_dir():
        model, contract, _ = load_policy(ckpt)
        out.append(("default", model.eval(), contract, _default_work() / "data"))
    else:
        print(f"default model: skipped (no {ckpt}; set VANP_DEFAULT_WORK)", flush=True)
    torch.manual_seed(0)
    cfg = PolicyConfig(encoder=EncoderConfig(backbone="small"))
    contract = policy_contract(cfg, Contract())
    data = make_dataset(tmp / "data", n_traj=6, length=40, seed=0)
    out.append(("small", PolicyModel(cfg, contract.input).eval(), contract, data))
    return out


def _by_op(path: Path, batch: int, runs: int) -> dict[str, float]:
    from bench.ort_profile import profile

    per_op: dict[str, float] = defaultdict(float)
    for op, _, ms in profile(path, runs, 1, batch):
        per_op[op] += ms
    return dict(per_op)


def bench_model(name: str, model: Any, contract: Any, data: Path, work: Path, rounds: int) -> dict[str, Any]:
    """Export, quantize both ways, check accuracy, time and profile."""

    from export.checks import accuracy, load_windows, run_policy, session, torch_reference
    from export.onnx_export import export_policy
    from export.quantize import INT8_SCHEME, qdq_reference_session, to_int8_static

    out = work / name
    out.mkdir()
    fp32 = export_policy(model, contract, out)
    calib = load_windows(data, contract, "train", 32)
    held = load_windows(data, contract, "test", 16)
    paths = {
        "fp32": fp32,
        "qdq-u8s8-w7": to_int8_static(fp32, out / "old.onnx", calib, contract, out, **OLD),
        INT8_SCHEME: to_int8_static(fp32, out / "new.onnx", calib, contract, out),
    }
    sess = {k: session(p, threads=1) for k, p in paths.items()}
    ref = torch_reference(model, held.frames, held.goal, velocity=held.velocity, contract=contract)
    vel = held.velocity  # (N, τP, 2) odometry for a model that takes it (the default), else None
    acc_ref = accuracy(ref, held.actions)
    schemes: dict[str, dict[str, Any]] = {}
    for k in paths:
        got = run_policy(sess[k], contract, held.frames, held.goal, velocity=vel)
        schemes[k] = {
            "max_abs_vs_torch": float(np.abs(got - ref).max()),
            "mse_5s_change": accuracy(got, held.actions)["mse_5s"] / acc_ref["mse_5s"] - 1.0,
        }
        if k != "fp32":
            qdq = run_policy(qdq_reference_session(paths[k]), contract, held.frames, held.goal, velocity=vel)
            schemes[k]["qdq_reference_max_abs_vs_torch"] = float(np.abs(qdq - ref).max())

    eight = np.arange(8) % len(held)
    f1, g1, v1 = held.frames[:1], held.goal[:1], None if vel is None else vel[:1]
    f8, g8, v8 = held.frames[eight], held.goal[eight], None if vel is None else vel[eight]
    reps = {1: 10, 8: 2}  # runs per timed call, so one timing is not a single ~1 ms call
    calls = {
        (k, b): (lambda s=s, f=f, g=g, v=v, b=b: [run_policy(s, contract, f, g, batch=b, velocity=v) for _ in range(reps[b])])
        for k, s in sess.items()
        for b, f, g, v in ((1, f1, g1, v1), (8, f8, g8, v8))
    }
    for fn in calls.values():  # warm-up
        fn()
    cpu: dict[tuple[str, int], list[float]] = {key: [] for key in calls}
    wall: dict[tuple[str, int], list[float]] = {key: [] for key in calls}
    order, rng = list(calls), random.Random(0)
    for _ in range(rounds):
        rng.shuffle(order)
        for key in order:
            c, w = time.thread_time(), time.perf_counter()
            calls[key]()
            cpu[key].append((time.thread_time() - c) / reps[key[1]])
            wall[key].append((time.perf_counter() - w) / reps[key[1]])
    for k in paths:
        for b in (1, 8):
            schemes[k][f"cpu ms b{b}"] = median(cpu[(k, b)]) * 1e3
            schemes[k][f"wall ms b{b}"] = median(wall[(k, b)]) * 1e3
            if k != "fp32":
                schemes[k][f"int8/fp32 b{b}"] = median(cpu[(k, b)]) / median(cpu[("fp32", b)])
                schemes[k][f"int8/fp32 wall b{b}"] = median(wall[(k, b)]) / median(wall[("fp32", b)])
    profile = {k: _by_op(paths[k], 8, max(5, rounds // 2)) for k in ("fp32", INT8_SCHEME)}
    return {"model": name, "schemes": schemes, "profile_b8_ms": profile, "held_out_windows": len(held)}


def run(quick: bool = False) -> dict[str, Any]:
    """The default model (if built) and the small backbone (quick: fewer rounds)."""
    import logging

    import torch

    from export.contract import cpu_class
    from export.quantize import INT8_SCHEME

    torch.set_num_threads(1)
    logging.getLogger().setLevel(logging.ERROR)  # quantize_static's pre-processing advice, per model
    rounds = 8 if quick else 30
    results = []
    with tempfile.TemporaryDirectory(prefix="vanp-bench-int8-speed-") as tmp:
        for name, model, contract, data in _models(Path(tmp)):
            results.append(bench_model(name, model, contract, data, Path(tmp), rounds))
            print(f"{name}: done", flush=True)
    rows = [{"model": r["model"], "graph": k, **v} for r in results for k, v in r["schemes"].items()]
    print(f"\nCPU class {cpu_class()}; 1 thread; {rounds} rounds; times are medians of thread CPU time (wall beside)\n")
    print(table(rows, ["model", "graph", "max_abs_vs_torch", "qdq_reference_max_abs_vs_torch", "mse_5s_change",
                       "cpu ms b1", "cpu ms b8", "int8/fp32 b1", "int8/fp32 b8", "int8/fp32 wall b1", "int8/fp32 wall b8"]))
    for r in results:
        p32, p8 = r["profile_b8_ms"]["fp32"], r["profile_b8_ms"][INT8_SCHEME]
        t32, t8 = sum(p32.values()), sum(p8.values())
        ops = sorted(set(p32) | set(p8), key=lambda op: -max(p32.get(op, 0.0), p8.get(op, 0.0)))
        prof = [{"op": op, "fp32 ms": p32.get(op, 0.0), "fp32 %": 100 * p32.get(op, 0.0) / t32,
                 "int8 ms": p8.get(op, 0.0), "int8 %": 100 * p8.get(op, 0.0) / t8} for op in ops[:14]]
        prof.append({"op": "all nodes", "fp32 ms": t32, "fp32 %": 100.0, "int8 ms": t8, "int8 %": 100.0})
        print(f"\n{r['model']}: onnxruntime profile at batch 8, per op type (fp32 vs {INT8_SCHEME})\n")
        print(table(prof, ["op", "fp32 ms", "fp32 %", "int8 ms", "int8 %"]))
    return {"rounds": rounds, "threads": 1, "timer": "thread_time (wall too)", "results": results}
