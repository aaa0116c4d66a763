"""HTTP service benchmark: overhead over a bare ``session.run``, batching at concurrency 16, RSS.

For two models (the committed tiny small-backbone artifact and a random-weight ResNet-50 policy
exported with ``export.onnx_export``), a real ``vanp-serve`` process is started and measured against
an in-process onnxruntime session with the same thread settings:

1. latency at concurrency 1: ``POST /predict`` (JSON, six base64 JPEGs: decode + crop/resize + run +
   answer) vs ``session.run`` on the already-decoded frames, interleaved A B A B with a matmul
   reference per round (``bench.common.interleave``). Two request bodies: six frames of the built-in
   world (the ``vanp-data request`` file a robot's camera resembles, ~4 KB per JPEG) and six JPEGs
   of uniform noise (the entropy decoder's worst case, ~16 KB each). Two clients: the standard
   library's ``http.client`` on a keep-alive connection sending the pre-encoded body (the service's
   own overhead, as load generators such as wrk or perf_analyzer measure it) and ``httpx`` with
   ``json=body`` (the project's robot-side client, its JSON encoding included). The stdlib client also
   posts, in the same rounds, to a server with ``VANP_INLINE_MAX_MS=0`` (every request decoded in a worker
   thread): the side-by-side baseline of inline answering (``service/inline.py``);
2. concurrency 16: bursts of requests against three servers, interleaved burst by burst (in a new random
   order every round): the default
   (the service's settings: max batch 8 with warm-up autotuning, 1 ms wait), batching forced to 8 (autotune off), and no
   batching (max batch 1); throughput, p50/p99, and the worst ``/healthz`` latency during the bursts
   (the event loop must never block). Each batched server's throughput and p99 against max batch 1 come with
   a 95 % interval from a bootstrap over rounds, paired (``bench.common.paired_round_ratio``), and a verdict:
   "not worse" when both intervals exclude a loss beyond 10 %, "worse" when one lies wholly on the losing
   side of 1, else "inconclusive";
3. RSS (VmRSS / VmHWM) of every server process;
4. first, in-process: what decoding one request's frames costs (base64, six JPEG decodes through the
   service's decoder and through Pillow alone, the whole ``parse_predict_json``), for both bodies.

Run: ``python bench/run.py http`` (or ``--quick``).
"""

from __future__ import annotations

import asyncio
import base64
import http.client
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.common import (  # noqa: E402
    interleave,
    median,
    non_inferiority,
    paired_round_ratio,
    percentile,
    save_result,
    table,
)

TINY = ROOT / "tests" / "artifacts" / "tiny"
CACHE = Path(os.environ.get("VANP_BENCH_CACHE", Path.home() / ".cache" / "vanp" / "bench"))
THREADS = 2  # intra-op threads, in the server and the direct session alike (the machine has 2 cores)
MARGIN = 0.10  # "batching never hurts", tested as non-inferiority: no loss beyond 10 % inside the 95 % interval


def resnet50_artifact() -> Path:
    """A random-weight ResNet-50 policy (policy.onnx only), exported once and cached."""
    out = CACHE / "resnet50-policy"
    if (out / "policy.onnx").is_file():
        return out
    import torch

    from export.contract import Contract
    from export.onnx_export import (
        config_sha256,
        export_onnx,
        provenance_metadata,
        set_metadata,
        weights_sha256,
    )
    from training.models import EncoderConfig, PolicyConfig, PolicyModel
    from training.policy_checkpoint import policy_contract

    torch.manual_seed(0)
    cfg = PolicyConfig(encoder=EncoderConfig(backbone="resnet50", dropout=0.0))
    contract = policy_contract(cfg, Contract())
    model = PolicyModel(cfg, contract.input).eval()
    CACHE.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".resnet50-", dir=CACHE))
    frames = torch.randint(0, 256, (2, *contract.frames_shape), dtype=torch.uint8)  # (B, τP, H, W, 3)
    goal = torch.tensor([[3.0, 0.2], [7.5, -1.0]])
    with torch.no_grad():
        export_onnx(model, (frames, goal), tmp / "policy.onnx", ["frames", "goal"], ["actions"])
    meta = provenance_metadata(contract, weights_sha256(model.state_dict()), config_sha256({"bench": "resnet50"}), {})
    set_metadata(tmp / "policy.onnx", meta, "policy", "fp32")
    os.replace(tmp, out)
    return out


def world_request(contract: Any) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
    """A /predict body made by ``vanp-data request``'s function from a one-world dataset (rendered once, cached)."""
    from service.decode import decode_frames
    from training.dataset.request import build_request

    data = CACHE / "world-request-dataset"
    if not (data / "manifest.json").is_file():
        from training.world.synth import synthesize

        CACHE.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".world-", dir=CACHE))
        synthesize(tmp / "d", 1, 40, 7, workers=1, progress=False)
        os.replace(tmp / "d", data)
        tmp.rmdir()
    body, jpegs = build_request(data, split="all", step=10)
    frames = decode_frames(jpegs, contract)[None]  # (1, τP, H, W, 3)
    goal = np.asarray([[body["goal"]["distance"], body["goal"]["bearing"]]], np.float32)  # type: ignore[index]
    return body, frames, goal


def _stdlib_poster(url: str, raw: bytes) -> Any:
    """POST /predict with a pre-encoded body on one keep-alive ``http.client`` connection."""
    host, port = url.removeprefix("http://").rsplit(":", 1)
    conn = http.client.HTTPConnection(host, int(port), timeout=120)
    headers = {"Content-Type": "application/json"}

    def post() -> None:
        conn.request("POST", "/predict", body=raw, headers=headers)
        resp = conn.getresponse()
        data = resp.read()
        if resp.status != 200:
            raise RuntimeError(f"HTTP {resp.status}: {data[:200]!r}")

    return post


def _request(contract: Any, seed: int) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
    """A /predict body of six 98x126 JPEGs of uniform noise and the decoded frames the server will see."""
    from PIL import Image

    from service.decode import decode_frames

    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (contract.input.height, contract.input.width + 60, 3), dtype=np.uint8)
    jpegs = []
    for t in range(contract.input.n_frames):
        buf = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(base[:, 10 * t : 10 * t + contract.input.width])).save(
            buf, format="JPEG", quality=90)
        jpegs.append(buf.getvalue())
    frames = decode_frames(jpegs, contract)[None]  # (1, τP, H, W, 3)
    goal = np.asarray([[4.0, 0.3]], np.float32)
    body = {"frames": [base64.b64encode(j).decode() for j in jpegs], "goal": {"distance": 4.0, "bearing": 0.3}}
    return body, frames, goal


def _rss(pid: int) -> dict[str, float]:
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key = line.split(":")[0]
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(line.split()[1]) / 1024  # MiB
    return out


async def _burst(url: str, body: dict[str, Any], n: int, concurrency: int) -> tuple[list[float], float, float]:
    """n requests, `concurrency` in flight; returns (latencies s, wall s, worst /healthz s)."""
    import httpx

    lat: list[float] = []
    health: list[float] = [0.0]
    done = asyncio.Event()
    limits = httpx.Limits(max_connections=concurrency + 2)
    async with httpx.AsyncClient(base_url=url, timeout=120.0, limits=limits) as client:
        queue: asyncio.Queue[int] = asyncio.Queue()
        for i in range(n):
            queue.put_nowait(i)

        async def worker() -> None:
            while not queue.empty():
                queue.get_nowait()
                t = time.perf_counter()
                r = await client.post("/predict", json=body)
                r.raise_for_status()
                lat.append(time.perf_counter() - t)

        async def probe() -> None:
            while not done.is_set():
                t = time.perf_counter()
                (await client.get("/healthz")).raise_for_status()
                health.append(time.perf_counter() - t)
                await asyncio.sleep(0.05)

        t0 = time.perf_counter()
        prober = asyncio.create_task(probe())
        await asyncio.gather(*(worker() for _ in range(concurrency)))
        wall = time.perf_counter() - t0
        done.set()
        await prober
    return lat, wall, max(health)


def _decode_costs(contract: Any, body: dict[str, Any], rounds: int) -> dict[str, float]:
    """Median ms of base64, six JPEG decodes (service decoder, Pillow alone) and the whole parse of one body."""
    from service import decode as images
    from service.decode import decode_base64, parse_predict_json

    raw = json.dumps(body).encode()
    jpegs = [decode_base64(f, "f", 1 << 24) for f in body["frames"]]
    h, w = contract.input.height, contract.input.width
    fast = images.simplejpeg

    def pillow_decode() -> None:
        images.simplejpeg = None  # the Pillow path, as on an install without simplejpeg
        try:
            for j in jpegs:
                images.decode_image(j, h, w, field="f")
        finally:
            images.simplejpeg = fast

    times = interleave({
        "base64 x6": lambda: [decode_base64(f, "f", 1 << 24) for f in body["frames"]],
        "jpeg x6 (service)": lambda: [images.decode_image(j, h, w, field="f") for j in jpegs],
        "jpeg x6 (pillow)": pillow_decode,
        "parse_predict_json": lambda: parse_predict_json(raw, contract),
    }, rounds=rounds, warmup=20, shuffle_seed=0)
    return {"JPEG KB each": sum(map(len, jpegs)) / len(jpegs) / 1024,
            **{f"{k} ms": median(v) * 1e3 for k, v in times.items() if k != "matmul"}}


def decode_breakdown(contract: Any, rounds: int) -> list[dict[str, Any]]:
    """In-process cost of the service's work on one request's frames, for the world and the noise body."""
    from service import decode as images

    decoder = "simplejpeg" if images.simplejpeg is not None else "pillow"
    bodies = {"world": world_request(contract)[0], "noise": _request(contract, 0)[0]}
    return [{"frames": kind, **_decode_costs(contract, body, rounds), "decoder": decoder}
            for kind, body in bodies.items()]


def bench_model(name: str, artifact: Path, quick: bool) -> dict[str, Any]:
    """All measurements for one model."""
    import httpx
    import onnxruntime as ort

    from service.decode import parse_predict_json
    from service.engine import Engine
    from service.predict import encode_answer
    from service.settings import Settings
    from tests.fixtures_service import start_server, stop_server

    engine = Engine.load(artifact, Settings(intra_op_threads=THREADS))
    so = ort.SessionOptions()
    so.intra_op_num_threads = THREADS
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    sess = ort.InferenceSession(str(artifact / "policy.onnx"), so, providers=["CPUExecutionProvider"])
    inputs = {"world": world_request(engine.contract), "noise": _request(engine.contract, 0)}
    body = inputs["world"][0]  # the concurrency bursts send world frames
    heavy = "resnet" in name
    env = {"VANP_INTRA_OP_THREADS": str(THREADS), "VANP_LOG_LEVEL": "warning"}
    logs = Path(tempfile.mkdtemp(prefix=f"bench-http-{name.split()[0]}-"))
    servers = {
        # The service's own batching defaults (service.settings: max batch 8, autotuned, 1 ms wait), not a copy of them.
        "auto": start_server(artifact, logs / "auto.log", env=env),
        "forced": start_server(artifact, logs / "forced.log", env={**env, "VANP_BATCH_AUTOTUNE": "false"}),
        "single": start_server(artifact, logs / "single.log", env={**env, "VANP_MAX_BATCH": "1", "VANP_MAX_WAIT_MS": "0"}),
    }
    # The baseline of inline answering (service/inline.py), timed in the same shuffled rounds: every request
    # decoded in a worker thread, as before it existed. Latency rounds only.
    threaded = start_server(artifact, logs / "threaded.log", env={**env, "VANP_INLINE_MAX_MS": "0"})
    batched = servers["auto"]
    try:
        client = httpx.Client(base_url=batched.url, timeout=120.0)
        rounds = (15 if heavy else 60) if quick else (40 if heavy else 300)
        variants: dict[str, Any] = {}
        for kind, (b, frames, goal) in inputs.items():
            raw = json.dumps(b).encode()
            feeds = {"frames": frames, "goal": goal}

            def decode_and_run(raw: bytes = raw) -> None:  # the service's own work without HTTP
                parsed = parse_predict_json(raw, engine.contract)
                out = sess.run(["actions"], {"frames": parsed.frames[None], "goal": parsed.goal[None]})[0]
                encode_answer(out[0], engine.contract, engine.model_info)

            variants[f"{kind} decode+run"] = decode_and_run
            variants[f"{kind} http stdlib"] = _stdlib_poster(batched.url, raw)
            variants[f"{kind} http stdlib threaded"] = _stdlib_poster(threaded.url, raw)
            if kind == "world":  # one direct run per round serves both bodies: same graph, same shapes
                variants["direct"] = lambda feeds=feeds: sess.run(["actions"], feeds)
            variants[f"{kind} http httpx"] = lambda b=b: client.post("/predict", json=b).raise_for_status()
            # The served answer equals the direct run (same inputs, same graph).
            ans = client.post("/predict", json=b).json()
            direct = encode_answer(sess.run(["actions"], feeds)[0][0], engine.contract, engine.model_info)
            assert np.allclose(ans["linear"], direct["linear"], atol=1e-4), "HTTP answer differs from session.run"
        # Shuffled every round: a server left idle longer answers slower on these VMs, and a fixed order
        # would hand that cost to whichever variant follows the longest in-process work. The untimed
        # settle run absorbs the caches the round's matmul evicted (~0.5 ms on the next call).
        settle_feeds = {"frames": inputs["world"][1], "goal": inputs["world"][2]}
        times = interleave(variants, rounds=rounds, warmup=3, shuffle_seed=0,
                           settle=lambda: sess.run(["actions"], settle_feeds))
        client.close()
        latency: dict[str, Any] = {"rounds": rounds, "matmul_ms": median(times["matmul"]) * 1e3}
        for kind, (b, _, _) in inputs.items():
            d50, d99 = median(times["direct"]), percentile(times["direct"], 99)
            dr50 = median(times[f"{kind} decode+run"])
            row: dict[str, Any] = {"body_bytes": len(json.dumps(b)), "direct_p50_ms": d50 * 1e3,
                                   "direct_p99_ms": d99 * 1e3, "decode_run_p50_ms": dr50 * 1e3}
            for cl in ("stdlib", "httpx"):
                t = times[f"{kind} http {cl}"]
                h50 = median(t)
                row[cl] = {"http_p50_ms": h50 * 1e3, "http_p99_ms": percentile(t, 99) * 1e3,
                           "overhead_p50_ms": (h50 - d50) * 1e3, "overhead_p50_pct": 100 * (h50 - d50) / d50,
                           "http_stack_p50_ms": (h50 - dr50) * 1e3}
            t50 = median(times[f"{kind} http stdlib threaded"])
            row["stdlib"]["threaded_http_p50_ms"] = t50 * 1e3  # VANP_INLINE_MAX_MS=0, same rounds
            row["stdlib"]["threaded_overhead_p50_ms"] = (t50 - d50) * 1e3
            latency[kind] = row
        # Concurrency 16, bursts interleaved between the three servers.
        n = (24 if heavy else 48) if quick else (48 if heavy else 160)
        # Enough rounds for the round bootstrap below to mean something (8 small / 4 ResNet-50 bursts before).
        bursts = (3 if heavy else 4) if quick else (12 if heavy else 16)
        bursts = int(os.environ.get("VANP_BENCH_HTTP_BURSTS", bursts))  # more rounds narrow the intervals
        conc: dict[str, dict[str, list[Any]]] = {k: {"lat": [], "rps": [], "health": []} for k in servers}
        # The servers' order is shuffled every round, as the latency variants are: in a fixed order the default
        # server always went first and measured 0.83-0.95x its identically configured twin.
        order = np.random.default_rng(0)
        for _ in range(bursts):
            for key in order.permutation(list(servers)):
                server = servers[str(key)]
                lat, wall, health = asyncio.run(_burst(server.url, body, n, 16))
                conc[str(key)]["lat"].append(lat)  # one list per round: the bootstrap below resamples rounds
                conc[str(key)]["rps"].append(n / wall)
                conc[str(key)]["health"].append(health)
        concurrency = {
            key: {
                "throughput_rps": median(v["rps"]),
                "p50_ms": median([x for burst in v["lat"] for x in burst]) * 1e3,
                "p99_ms": percentile([x for burst in v["lat"] for x in burst], 99) * 1e3,
                "worst_healthz_ms": max(v["health"]) * 1e3,
            }
            for key, v in conc.items()
        }
        for key in ("auto", "forced"):
            concurrency[key]["max_batch_in_use"] = httpx.get(servers[key].url + "/metadata").json()["service"][
                "max_batch_effective"]
            concurrency[f"{key}_throughput_ratio"] = concurrency[key]["throughput_rps"] / concurrency["single"][
                "throughput_rps"]
            concurrency[f"{key}_p99_ratio"] = concurrency[key]["p99_ms"] / concurrency["single"]["p99_ms"]
            # "Batching never hurts" as a paired comparison over rounds (bench.common.paired_round_ratio): the ratio
            # of this server to max_batch 1 with a 95 % interval, and the non-inferiority verdict at a 10 % margin.
            tput = paired_round_ratio([[r] for r in conc[key]["rps"]], [[r] for r in conc["single"]["rps"]], median)
            p99 = paired_round_ratio(conc[key]["lat"], conc["single"]["lat"], lambda xs: percentile(xs, 99))
            concurrency[f"{key}_throughput_ci"] = list(tput[1:])
            concurrency[f"{key}_p99_ci"] = list(p99[1:])
            concurrency[f"{key}_verdict"] = non_inferiority(tput, p99, MARGIN)
        rss = {key: _rss(server.proc.pid) for key, server in servers.items()}
    finally:
        for server in (*servers.values(), threaded):
            stop_server(server)
    return {"latency": latency, "concurrency16": concurrency, "rss_mib": rss, "requests_per_burst": n,
            "bursts": bursts}


def _ci(bounds: list[float] | None) -> str:
    """The interval as "[lo, hi]" for the table; empty for the baseline's own row."""
    return "" if bounds is None else f"[{bounds[0]:.2f}, {bounds[1]:.2f}]"


def run(quick: bool) -> dict[str, Any]:
    """Both models; prints the tables and returns the JSON-able result."""
    # VANP_BENCH_HTTP_MODELS=small (or resnet50) runs one of them only.
    only = os.environ.get("VANP_BENCH_HTTP_MODELS", "small,resnet50").split(",")
    models = {}
    if "small" in only:
        models["small (tests/artifacts/tiny)"] = TINY
    if "resnet50" in only:
        models["resnet50 (random weights)"] = resnet50_artifact()
    from bench.common import matmul_gflops
    from export.contract import Contract

    result: dict[str, Any] = {"threads": THREADS, "quick": quick, "models": {}, "matmul_gflops_start": matmul_gflops()}
    result["decode_breakdown"] = decode_breakdown(Contract(), 100 if quick else 400)
    print(table(result["decode_breakdown"], list(result["decode_breakdown"][0])))
    print()
    for name, path in models.items():
        result["models"][name] = bench_model(name, path, quick)
    rows, crows = [], []
    for name, r in result["models"].items():
        for kind in ("world", "noise"):
            lat = r["latency"][kind]
            for cl in ("stdlib", "httpx"):
                h = lat[cl]
                rows.append({"model": name, "frames": kind, "client": cl, "direct p50 ms": lat["direct_p50_ms"],
                             "HTTP p50 ms": h["http_p50_ms"], "direct p99 ms": lat["direct_p99_ms"],
                             "HTTP p99 ms": h["http_p99_ms"], "overhead p50 ms": h["overhead_p50_ms"],
                             "overhead %": h["overhead_p50_pct"], "decode+run p50 ms": lat["decode_run_p50_ms"],
                             "HTTP stack p50 ms": h["http_stack_p50_ms"],
                             "RSS MiB": r["rss_mib"]["auto"]["VmRSS"], "peak RSS MiB": r["rss_mib"]["auto"]["VmHWM"]})
        c = r["concurrency16"]
        labels = {"auto": "max_batch 8, autotuned (default)", "forced": "max_batch 8, forced", "single": "max_batch 1"}
        for key, label in labels.items():
            crows.append({"model": name, "server": label, "batch in use": c[key].get("max_batch_in_use", 1),
                          "req/s": c[key]["throughput_rps"], "p50 ms": c[key]["p50_ms"], "p99 ms": c[key]["p99_ms"],
                          "req/s vs max_batch 1": c.get(f"{key}_throughput_ratio", 1.0),
                          "req/s 95 % CI": _ci(c.get(f"{key}_throughput_ci")),
                          "p99 vs max_batch 1": c.get(f"{key}_p99_ratio", 1.0),
                          "p99 95 % CI": _ci(c.get(f"{key}_p99_ci")),
                          f"verdict (margin {MARGIN:.0%})": c.get(f"{key}_verdict", ""),
                          "worst /healthz ms": c[key]["worst_healthz_ms"]})
    result["matmul_gflops_end"] = matmul_gflops()
    refs = []
    for name, r in result["models"].items():
        r["matmul_gflops"] = 2 * 1024**3 * 3 / (r["latency"]["matmul_ms"] / 1e3) / 1e9
        refs.append(f"{name.split()[0]} {r['matmul_gflops']:.0f}")
    print(table(rows, list(rows[0])))
    print(f"matmul reference during the latency rounds (GFLOP/s): {', '.join(refs)}")
    print()
    inl = [{"model": name, "frames": kind, "HTTP p50 ms (default)": r["latency"][kind]["stdlib"]["http_p50_ms"],
            "HTTP p50 ms (VANP_INLINE_MAX_MS=0)": r["latency"][kind]["stdlib"]["threaded_http_p50_ms"],
            "overhead p50 ms (default)": r["latency"][kind]["stdlib"]["overhead_p50_ms"],
            "overhead p50 ms (VANP_INLINE_MAX_MS=0)": r["latency"][kind]["stdlib"]["threaded_overhead_p50_ms"]}
           for name, r in result["models"].items() for kind in ("world", "noise")]
    print(table(inl, list(inl[0])))
    print()
    print(table(crows, list(crows[0])))
    return result


if __name__ == "__main__":
    res = run("--quick" in sys.argv)
    save_result("http", res)
    print(json.dumps(res, indent=2, default=float)[:2000])
