"""Exported policies: onnxruntime vs PyTorch eager, int8 vs fp32, streaming vs full policy, FLOP floor.

For the small backbone, ResNet-18 and ResNet-50 (random Kaiming weights; paper sizes otherwise:
E = 512, a 4-layer Transformer), at 1 thread unless said, interleaved per round with a matmul reference:

- onnxruntime fp32 ``policy.onnx`` vs PyTorch eager at batch 1 and 8 (target ≤ 0.7x), at 1 thread and
  again with every core (the service's setting), in a second interleaved pass;
- fp16 vs fp32 at batch 1 on the CPU execution provider (for docs/edge.md: fp16 is a GPU variant);
- static QDQ int8 vs fp32 at batch 1 and 8 (target ≤ 0.6x), calibrated on synthetic dataset windows,
  with the 5 s MSE of each against the windows' ground truth (random weights: the relative change is
  what matters; the default model's numbers come from its artifact report when ``artifacts/default`` exists);
- one streaming decision (``encoder.onnx`` on one new frame + ``head.onnx`` on τP cached embeddings)
  vs the full ``policy.onnx`` on τP frames (target ≤ 0.3x for ResNet-50);
- per-frame encoder time (τP frames batched) against the FLOP floor: the backbone's FLOPs per frame
  divided by the matmul GFLOP/s measured in the same rounds.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import interleave, matmul_gflops, median, table

ROOT = Path(__file__).resolve().parent.parent


def _frame_flops(model: Any, h: int, w: int) -> float:
    """FLOPs (2 x MACs, convs and matmuls) of the frame encoder on one frame."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    x = torch.zeros(1, h, w, 3, dtype=torch.uint8)
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model.encode(x)
    return float(counter.get_total_flops())


def _default_model_int8() -> dict[str, Any] | None:
    """The default model's int8 accuracy cost from its artifact report, if one was exported with --int8."""
    rep_path = ROOT / "artifacts" / "default" / "report.json"
    if not rep_path.is_file():
        return None
    rep = json.loads(rep_path.read_text())
    v = rep.get("variants", {})
    if "int8" not in v:
        return None
    return {"artifact": str(rep_path.relative_to(ROOT)), "fp32": v["fp32"], "int8": v["int8"]}


def bench_backbone(backbone: str, data: Path, work: Path, rounds: int) -> dict[str, Any]:
    """Export one random-weight policy and time its variants; returns medians and ratios."""
    import torch

    from export.checks import accuracy, load_windows, run_policy, run_streaming, session
    from export.contract import Contract
    from export.onnx_export import export_graphs
    from export.quantize import to_fp16, to_int8_static
    from training.models import EncoderConfig, PolicyConfig, PolicyModel
    from training.policy_checkpoint import policy_contract

    torch.manual_seed(0)
    cfg = PolicyConfig(encoder=EncoderConfig(backbone=backbone))
    contract = policy_contract(cfg, Contract())
    model = PolicyModel(cfg, contract.input).eval()
    out = work / backbone
    out.mkdir()
    paths = export_graphs(model, contract, out)
    calib = load_windows(data, contract, "train", 16)
    held = load_windows(data, contract, "test", 16)
    int8_path = to_int8_static(paths["policy"], out / "policy.int8.onnx", calib, contract, out)
    fp16_path = to_fp16(paths["policy"], out / "policy.fp16.onnx")
    sess = {k: session(p, threads=1) for k, p in {**paths, "int8": int8_path, "fp16": fp16_path}.items()}
    io, t = contract.io, contract.input.n_frames

    # Accuracy of int8 vs fp32 on held-out windows (random weights: relative change only).
    fp32_out = run_policy(sess["policy"], contract, held.frames, held.goal)
    int8_out = run_policy(sess["int8"], contract, held.frames, held.goal)
    acc32, acc8 = accuracy(fp32_out, held.actions), accuracy(int8_out, held.actions)

    rng = np.random.default_rng(0)
    f1 = held.frames[:1]
    g1 = held.goal[:1]
    f8 = held.frames[np.arange(8) % len(held)]
    g8 = held.goal[np.arange(8) % len(held)]
    tf1, tg1, tf8, tg8 = (torch.from_numpy(a) for a in (f1, g1, f8, g8))
    emb_cache = rng.standard_normal((1, t, io.embed_dim)).astype(np.float32)  # (1, τP, E) already cached
    frames_tp = held.frames[0]  # (τP, H, W, 3): one decision's frames, batched through the encoder

    def torch_run(f: torch.Tensor, g: torch.Tensor) -> Any:
        with torch.no_grad():
            return model(f, g)

    variants = {
        "torch b1": lambda: torch_run(tf1, tg1),
        "ort fp32 b1": lambda: run_policy(sess["policy"], contract, f1, g1, batch=1),
        "ort int8 b1": lambda: run_policy(sess["int8"], contract, f1, g1, batch=1),
        "ort fp16 b1": lambda: run_policy(sess["fp16"], contract, f1, g1, batch=1),
        "torch b8": lambda: torch_run(tf8, tg8),
        "ort fp32 b8": lambda: run_policy(sess["policy"], contract, f8, g8, batch=8),
        "ort int8 b8": lambda: run_policy(sess["int8"], contract, f8, g8, batch=8),
        "streaming decision": lambda: sess["head"].run(
            None,
            {
                io.embeddings_name: np.concatenate(
                    [emb_cache[:, 1:], sess["encoder"].run(None, {io.frame_name: f1[:, -1]})[0][:, None]], axis=1
                ),
                io.goal_name: g1,
            },
        ),
        "encoder tauP frames": lambda: sess["encoder"].run(None, {io.frame_name: frames_tp}),
    }
    # Sanity: the streaming path is the real computation (composes to the policy on real frames).
    assert np.abs(run_streaming(sess["encoder"], sess["head"], contract, f1, g1) - fp32_out[:1]).max() < 1e-4
    times = interleave(variants, rounds=rounds, warmup=1)
    med = {k: median(v) for k, v in times.items()}
    # The same comparison with every core (how the service runs: intra-op threads = cores), in its own
    # interleaved pass so PyTorch's global thread count changes only once.
    cores = os.cpu_count() or 1
    torch.set_num_threads(cores)
    try:
        pol_all = session(paths["policy"], threads=cores)
        times_all = interleave({
            "torch b1 all cores": lambda: torch_run(tf1, tg1),
            "ort fp32 b1 all cores": lambda: run_policy(pol_all, contract, f1, g1, batch=1),
            "torch b8 all cores": lambda: torch_run(tf8, tg8),
            "ort fp32 b8 all cores": lambda: run_policy(pol_all, contract, f8, g8, batch=8),
        }, rounds=rounds, warmup=1)
    finally:
        torch.set_num_threads(1)
    med.update({k: median(v) for k, v in times_all.items() if k != "matmul"})
    gflops = 2.0 * 1024**3 * 3 / med["matmul"] / 1e9  # bench.common.matmul_seconds: 3 x 1024^3 matmuls
    flops = _frame_flops(model, contract.input.height, contract.input.width)
    per_frame = med["encoder tauP frames"] / t
    floor = flops / (gflops * 1e9)
    return {
        "backbone": backbone,
        "median_s": med,
        "matmul_gflops": gflops,
        "ratios": {
            "ort/torch b1": med["ort fp32 b1"] / med["torch b1"],
            "ort/torch b8": med["ort fp32 b8"] / med["torch b8"],
            "ort/torch b1 all cores": med["ort fp32 b1 all cores"] / med["torch b1 all cores"],
            "ort/torch b8 all cores": med["ort fp32 b8 all cores"] / med["torch b8 all cores"],
            "int8/fp32 b1": med["ort int8 b1"] / med["ort fp32 b1"],
            "int8/fp32 b8": med["ort int8 b8"] / med["ort fp32 b8"],
            "fp16/fp32 b1": med["ort fp16 b1"] / med["ort fp32 b1"],
            "streaming/full b1": med["streaming decision"] / med["ort fp32 b1"],
            "per-frame/floor": per_frame / floor,
        },
        "frame_gflop": flops / 1e9,
        "per_frame_ms": per_frame * 1e3,
        "floor_ms": floor * 1e3,
        "cores": cores,
        "mse_5s": {"fp32": acc32["mse_5s"], "int8": acc8["mse_5s"]},
        "int8_mse_5s_change": acc8["mse_5s"] / acc32["mse_5s"] - 1.0,
        "int8_max_abs_vs_fp32": float(np.abs(int8_out - fp32_out).max()),
        "fp16_max_abs_vs_fp32": float(np.abs(run_policy(sess["fp16"], contract, held.frames, held.goal) - fp32_out).max()),
        "policy_mb": paths["policy"].stat().st_size / 2**20,
        "int8_mb": int8_path.stat().st_size / 2**20,
    }


def run(quick: bool = False) -> dict[str, Any]:
    """All three backbones (quick: fewer rounds)."""
    import torch

    from tests.synthetic import make_dataset

    torch.set_num_threads(1)
    rounds = 3 if quick else 8
    results = []
    with tempfile.TemporaryDirectory(prefix="vanp-bench-export-") as tmp:
        data = make_dataset(Path(tmp) / "data", n_traj=6, length=40, seed=0)
        for backbone in ("small", "resnet18", "resnet50"):
            work = Path(tmp) / "onnx"
            work.mkdir(exist_ok=True)
            results.append(bench_backbone(backbone, data, work, rounds))
            print(f"{backbone}: done", flush=True)
    rows = []
    for r in results:
        ms = {k: v * 1e3 for k, v in r["median_s"].items()}
        rows.append(
            {
                "backbone": r["backbone"],
                "torch b1 ms": ms["torch b1"],
                "ort b1 ms": ms["ort fp32 b1"],
                "ort/torch b1": r["ratios"]["ort/torch b1"],
                "torch b8 ms": ms["torch b8"],
                "ort b8 ms": ms["ort fp32 b8"],
                "ort/torch b8": r["ratios"]["ort/torch b8"],
                "int8/fp32 b1": r["ratios"]["int8/fp32 b1"],
                "int8/fp32 b8": r["ratios"]["int8/fp32 b8"],
                "fp16/fp32 b1": r["ratios"]["fp16/fp32 b1"],
                "stream ms": ms["streaming decision"],
                "stream/full": r["ratios"]["streaming/full b1"],
            }
        )
    core_rows = [
        {
            "backbone": r["backbone"],
            "threads": r["cores"],
            "torch b1 ms": r["median_s"]["torch b1 all cores"] * 1e3,
            "ort b1 ms": r["median_s"]["ort fp32 b1 all cores"] * 1e3,
            "ort/torch b1": r["ratios"]["ort/torch b1 all cores"],
            "torch b8 ms": r["median_s"]["torch b8 all cores"] * 1e3,
            "ort b8 ms": r["median_s"]["ort fp32 b8 all cores"] * 1e3,
            "ort/torch b8": r["ratios"]["ort/torch b8 all cores"],
        }
        for r in results
    ]
    cols = list(rows[0])
    print(table(rows, cols))
    print()
    print(table(core_rows, list(core_rows[0])))
    acc_rows = [
        {
            "backbone": r["backbone"],
            "frame GFLOP": r["frame_gflop"],
            "per-frame ms": r["per_frame_ms"],
            "floor ms": r["floor_ms"],
            "per-frame/floor": r["ratios"]["per-frame/floor"],
            "matmul GFLOP/s": r["matmul_gflops"],
            "MSE 5s fp32": r["mse_5s"]["fp32"],
            "MSE 5s int8": r["mse_5s"]["int8"],
            "int8 5s change": r["int8_mse_5s_change"],
            "int8 max abs": r["int8_max_abs_vs_fp32"],
            "fp16 max abs": r["fp16_max_abs_vs_fp32"],
            "policy MB": r["policy_mb"],
            "int8 MB": r["int8_mb"],
        }
        for r in results
    ]
    print()
    print(table(acc_rows, list(acc_rows[0])))
    default = _default_model_int8()
    if default:
        change = default["int8"]["mse_5s"] / default["fp32"]["mse_5s"] - 1.0
        print(f"\ndefault model ({default['artifact']}): int8 5 s MSE change {change:+.2%}")
    else:
        print("\ndefault model: no artifacts/default/report.json with an int8 variant; random-weight numbers only")
    print(f"matmul now: {matmul_gflops():.0f} GFLOP/s")
    return {"rounds": rounds, "threads": 1, "results": results, "default_model_int8": default}
