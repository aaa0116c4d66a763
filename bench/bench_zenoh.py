"""Zenoh node: query round trip vs a direct engine call; streaming robots served at 4 Hz on 2 cores.

1. **Query round trip.** The same ``/predict`` JSON body answered (a) directly in-process by
   ``ZenohNode.predict_answer`` (JSON parse, JPEG decode, ``policy.onnx``, answer), and (b) by a
   Zenoh ``get`` on ``vanp/<robot>/predict`` through the running node (the same work plus the
   transport, queueing and the worker hand-off), interleaved A B A B with a matmul reference.
2. **CPU cost per stream frame** by stage (JPEG decode + crop/resize, encoder, head), in process CPU time.
3. **Streaming capacity, old and new node side by side** (:mod:`bench.zenoh_stream`): ``vanp-zenoh``
   processes with one model thread (the node before encoder runs overlapped) and with two, each fed
   by a separate "fleet" process publishing N robots' JPEG frames at 4 Hz plus their goals, trials
   alternating between the two at each N. "Served" = >= 95 % of the due slots answered and p95
   latency from frame send to trajectory receipt <= 0.25 s (one slot); N grows until a node fails.
   The table gives each node's largest served N, its p95 there and the cores it kept busy.
   ``--quick``: ResNet-50 int8 only (the issue's target); the full run: ResNet-18/50, fp32 and int8.

Models are exported once into ``artifacts/bench-zenoh/`` (git-ignored) and reused.
Run: ``.venv/bin/python bench/run.py --quick zenoh`` (or ``-m bench.bench_zenoh [--quick]``).
"""

from __future__ import annotations

import os

# As vanp-zenoh does (service/zenoh_cli.py): one OpenBLAS thread for the crop/resize matmuls.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from bench.common import interleave, median, percentile, save_result, table  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CACHE = ROOT / "artifacts" / "bench-zenoh"
log = logging.getLogger("bench.zenoh")

def single_thread_blas(threads: int = 1) -> bool:
    """Set OpenBLAS's thread count even when numpy was imported before this module (``bench/run.py``)."""
    import ctypes

    with open("/proc/self/maps") as maps:
        libs = sorted({line.split()[-1] for line in maps if "openblas" in line.lower() and line.strip().endswith(".so")})
    for path in libs:
        lib = ctypes.CDLL(path)
        for name in ("scipy_openblas_set_num_threads64_", "openblas_set_num_threads64_", "openblas_set_num_threads"):
            if hasattr(lib, name):
                getattr(lib, name)(threads)
                return True
    return False


# ---- models ------------------------------------------------------------------------------------


def _calibration_frames(contract: Any, n: int) -> np.ndarray:
    """(n, H, W, 3) uint8 frames from a synthetic dataset (the int8 encoder's calibration set)."""
    from export.checks import load_windows
    from tests.synthetic import make_dataset

    with tempfile.TemporaryDirectory() as tmp:
        data = make_dataset(Path(tmp) / "data", n_traj=6, length=40, seed=0)
        windows = load_windows(data, contract, "train", max(1, n // contract.input.n_frames))
    h, w = contract.input.height, contract.input.width
    return windows.frames.reshape(-1, h, w, 3)[:n]  # (N·τP, H, W, 3) -> (n, H, W, 3)


def _quantize_encoder(src: Path, dst: Path, frames: np.ndarray, contract: Any, work: Path) -> None:
    """Static int8 copy of ``encoder.onnx`` with the shipped recipe (``export.quantize.to_int8_static``:
    ``INT8_SCHEME``, normalization folded, uint8 pixels into the first conv), calibrated on ``frames``."""
    from export.quantize import to_int8_static

    feeds = [{contract.io.frame_name: frames[i : i + 4]} for i in range(0, len(frames), 4)]  # (≤4, H, W, 3) each
    to_int8_static(src, dst, feeds, contract, work)


def build_models(backbones: list[str]) -> dict[str, Path]:
    """``{"<backbone>-fp32": dir, "<backbone>-int8": dir}`` artifact directories (exported once, cached)."""
    import torch

    from export.contract import Contract
    from export.onnx_export import export_graphs, set_metadata
    from export.quantize import INT8_SCHEME
    from training.models import EncoderConfig, PolicyConfig, PolicyModel
    from training.policy_checkpoint import policy_contract

    out: dict[str, Path] = {}
    for backbone in backbones:
        fp32, int8 = CACHE / f"{backbone}-fp32", CACHE / f"{backbone}-int8-{INT8_SCHEME}"  # a new recipe, a new copy
        if not (fp32 / "head.onnx").is_file():
            log.info("exporting a random-weight %s policy (once)", backbone)
            torch.manual_seed(0)
            cfg = PolicyConfig(encoder=EncoderConfig(backbone=backbone))
            contract = policy_contract(cfg, Contract())
            model = PolicyModel(cfg, contract.input).eval()
            tmp = CACHE / f".{backbone}-fp32.tmp"
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir(parents=True)
            paths = export_graphs(model, contract, tmp)
            meta = {**contract.to_metadata(), "vanp.model_name": json.dumps(f"bench-{backbone}")}
            for graph, path in paths.items():
                set_metadata(path, meta, graph, "fp32")
            shutil.rmtree(fp32, ignore_errors=True)
            tmp.rename(fp32)
        if not (int8 / "encoder.onnx").is_file():
            from service.engine import Engine

            log.info("quantizing the %s encoder to static int8 (once)", backbone)
            contract = Engine.load(fp32).contract
            tmp = CACHE / f".{backbone}-int8.tmp"
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir(parents=True)
            _quantize_encoder(fp32 / "encoder.onnx", tmp / "encoder.onnx", _calibration_frames(contract, 32),
                              contract, tmp)
            import onnx

            meta = {p.key: p.value for p in onnx.load(str(fp32 / "head.onnx"), load_external_data=False).metadata_props
                    if p.key.startswith("vanp.contract.") or p.key == "vanp.model_name"}
            set_metadata(tmp / "encoder.onnx", meta, "encoder", "int8")
            for name in ("policy.onnx", "head.onnx"):  # the head stays fp32 (a few % of the time)
                os.link(fp32 / name, tmp / name)
            shutil.rmtree(int8, ignore_errors=True)
            tmp.rename(int8)
        out[f"{backbone}-fp32"], out[f"{backbone}-int8"] = fp32, int8
    return out


# ---- frames ------------------------------------------------------------------------------------


def camera_jpegs(n: int, height: int, width: int, seed: int = 0) -> list[bytes]:
    """``n`` different smooth JPEG frames at camera resolution (about the size a real camera's would be)."""
    import io

    from PIL import Image

    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    out = []
    for _ in range(n):
        fx, fy, ph = rng.uniform(0.01, 0.05, 3)
        base = 127 + 60 * np.sin(fx * xx + ph)[..., None] * np.cos(fy * yy)[..., None] * rng.uniform(0.5, 1, 3)
        img = np.clip(base + rng.normal(0, 12, (height, width, 3)), 0, 255).astype(np.uint8)
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="JPEG", quality=85)
        out.append(buf.getvalue())
    return out


# ---- 1. query round trip -------------------------------------------------------------------------


def bench_query(model_dir: Path, rounds: int) -> dict[str, Any]:
    """Zenoh ``get`` round trip vs ``predict_answer`` in-process, same body, interleaved."""
    from service.client import ZenohClient, predict_body
    from service.engine import Engine
    from service.settings import Settings
    from service.zenoh_node import ZenohNode
    from service.zenoh_settings import ZenohSettings
    from tests.fixtures_service import free_port

    settings = Settings(intra_op_threads=2)
    engine = Engine.load(model_dir, settings)
    engine.warmup()
    ep = f"tcp/127.0.0.1:{free_port()}"
    body = json.dumps(predict_body(camera_jpegs(6, 240, 320), (4.0, 0.3), "bench")).encode()
    with ZenohNode(engine, ZenohSettings(listen=[ep], multicast_scouting=False), settings) as node, \
            ZenohClient("bench", connect=[ep]) as client:
        client.wait_for_node(10)

        def zenoh_get() -> None:
            (reply,) = list(client.session.get(client.key("predict"), payload=body, timeout=10))
            assert reply.ok is not None

        times = interleave({"direct": lambda: node.predict_answer(body), "zenoh": zenoh_get}, rounds=rounds)
    d, z = median(times["direct"]) * 1e3, median(times["zenoh"]) * 1e3
    return {
        "model": model_dir.name, "payload_kb": round(len(body) / 1024, 1), "rounds": rounds,
        "direct_ms": d, "zenoh_ms": z, "overhead_ms": z - d, "ratio": z / d,
        "zenoh_p90_ms": percentile(times["zenoh"], 90) * 1e3,
        "matmul_gflops": 2.0 * 1024**3 * 3 / median(times["matmul"]) / 1e9,
    }


# ---- 2. CPU cost per frame (contention-robust) ----------------------------------------------------


def bench_cost(model_dir: Path, jpegs: list[bytes], rounds: int) -> dict[str, Any]:
    """CPU milliseconds per stream frame by stage: JPEG decode + crop/resize, encoder, head (batch 1 and 16).

    CPU time (``time.process_time``: every thread of this process, ORT's included) rather than wall
    time, because on a shared machine the wall clock mostly measures the neighbours. The CPU-bound
    fleet size on 2 dedicated cores is 2 / (4 Hz x per-frame CPU seconds).
    """
    from service.decode import decode_image
    from service.engine import Engine
    from service.settings import Settings

    engine = Engine.load(model_dir, Settings(intra_op_threads=2))
    engine.warmup((1, 16))
    c = engine.contract
    frames = np.stack([decode_image(j, c.input.height, c.input.width, field="f") for j in jpegs[:4]])
    batch16 = np.concatenate([frames] * 4)  # (16, H, W, 3)
    emb1 = engine.encode(frames[:1])  # (1, E)
    win1 = np.repeat(emb1[:, None], c.input.n_frames, axis=1)  # (1, τP, E)
    win16 = np.repeat(win1, 16, axis=0)  # (16, τP, E)
    g1, g16 = np.array([[4.0, 0.3]], np.float32), np.tile(np.array([[4.0, 0.3]], np.float32), (16, 1))

    def cpu(fn: Any, n: int = 1) -> float:
        t = time.process_time()
        for _ in range(n):
            fn()
        return (time.process_time() - t) / n * 1e3

    per: dict[str, list[float]] = {k: [] for k in ("decode", "encoder_b1", "encoder_b16", "head_b1", "head_b16")}
    for r in range(rounds):
        jpeg = jpegs[r % len(jpegs)]
        per["decode"].append(cpu(lambda j=jpeg: decode_image(j, c.input.height, c.input.width, field="f"), 4))
        per["encoder_b1"].append(cpu(lambda: engine.encode(frames[:1]), 2))
        per["encoder_b16"].append(cpu(lambda: engine.encode(batch16)) / 16)
        per["head_b1"].append(cpu(lambda: engine.decode(win1, g1), 2))
        per["head_b16"].append(cpu(lambda: engine.decode(win16, g16)) / 16)
    # The same decode with OpenBLAS's default (one thread per core): why vanp-zenoh pins it to one.
    per["decode_blas_all_cores"] = []
    if single_thread_blas(os.cpu_count() or 1):
        for r in range(rounds):
            jpeg = jpegs[r % len(jpegs)]
            per["decode_blas_all_cores"].append(
                cpu(lambda j=jpeg: decode_image(j, c.input.height, c.input.width, field="f"), 4))
        single_thread_blas(1)
    else:
        del per["decode_blas_all_cores"]
    med = {k: round(median(v), 2) for k, v in per.items()}
    frame_cost = med["decode"] + med["encoder_b16"] + med["head_b16"]
    return {"model": model_dir.name, **{f"{k}_cpu_ms": v for k, v in med.items()},
            "frame_cpu_ms_batched": round(frame_cost, 2),
            "cpu_bound_robots_2cores": int(2000.0 / (4.0 * frame_cost)), "rounds": rounds}


# ---- 3. streaming capacity: bench/zenoh_stream.py (old and new node side by side) ---------------------


# ---- entry points --------------------------------------------------------------------------------


def run(quick: bool = False) -> dict[str, Any]:
    """The benchmarks; prints the tables; returns a JSON-able dict.

    ``quick`` (the one-line check, a few minutes once the models are exported): the query round trip on the
    tiny model, the per-stage CPU cost and the old-vs-new streaming capacity of ResNet-50 int8 only.
    """
    from bench.zenoh_stream import FULL_VARIANTS, VARIANTS, rows, side_by_side

    logging.getLogger("service").setLevel(logging.WARNING)
    blas_single = single_thread_blas() if Path("/proc/self/maps").exists() else False
    names = ["resnet50-int8"] if quick else ["resnet18-fp32", "resnet18-int8", "resnet50-fp32", "resnet50-int8"]
    models = build_models(sorted({n.split("-")[0] for n in names}))
    query = [bench_query(ROOT / "tests" / "artifacts" / "tiny", rounds=30 if quick else 80)]
    if not quick:
        query.append(bench_query(models["resnet18-fp32"], rounds=30))
    jpegs = camera_jpegs(12, 240, 320)
    sizes = [8, 16, 20, 24, 28, 32, 40, 48, 56] if quick else [1, 2, 4, 8, 12, 16, 20, 24, 28, 32, 40, 48, 56, 64]
    duration = 4.0 if quick else 8.0
    cost = [bench_cost(models[name], jpegs, rounds=5 if quick else 15) for name in names]
    variants = VARIANTS if quick else FULL_VARIANTS
    stream = [r for name in names for r in side_by_side(models[name], sizes, duration, jpegs, variants)]
    print("\nQuery round trip (six 320x240 JPEGs, ms; median of interleaved rounds):")
    print(table(query, ["model", "payload_kb", "direct_ms", "zenoh_ms", "overhead_ms", "ratio", "zenoh_p90_ms",
                          "matmul_gflops"]))
    print("\nCPU ms per stream frame by stage (process CPU time, 2 ORT threads; batched = encoder and head at 16):")
    print(table(cost, list(cost[0])))
    printed = rows(stream)
    print(f"\nStreaming robots at 4 Hz on {os.cpu_count()} cores, old and new node side by side (vanp-zenoh processes; "
          f"320x240 JPEG cameras, {duration:g} s per fleet size; served = >= 95 % of slots answered, p95 <= 250 ms; "
          "cores = the node's CPU above idle while the fleet sent, at the largest served size; next_size = the first "
          "size it failed):")
    print(table(printed, list(printed[0])))
    return {"query": query, "cost": cost, "stream": stream, "stream_table": printed, "quick": quick,
            "load_avg_1min": os.getloadavg()[0], "blas_single_thread": blas_single, "cores": os.cpu_count(),
            "camera": [240, 320], "duration_s": duration}


def main(argv: list[str] | None = None) -> int:
    """``python -m bench.bench_zenoh [--quick]``."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    result = run(args.quick)
    print(f"\nwrote {save_result('zenoh', result)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
