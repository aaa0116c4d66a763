"""Streaming capacity of ``vanp-zenoh`` node processes, old and new stream threading side by side in one run.

Each variant is a real ``vanp-zenoh`` process (``python -m service.zenoh_cli``) started once with its
settings; a separate "fleet" process publishes N robots' JPEG camera frames at 4 Hz (phases staggered)
plus their goals to one node at a time, alternating the variants at each fleet size so both see the
same machine. A fleet size is *served* when >= 95 % of the due slots got a trajectory and the p95
latency from frame send to trajectory receipt is <= 0.25 s (one slot); each variant grows N until it
fails. The node's CPU is sampled from ``/proc/<pid>/stat`` (all its threads) during the sending
window only, minus its idle rate: ``cores`` is how many cores the node kept busy.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from bench.common import matmul_gflops, median, percentile

ROOT = Path(__file__).resolve().parent.parent
log = logging.getLogger("bench.zenoh")
SLOT_S = 0.25  # the model rate: one frame per robot per slot
FILL = 5  # frames before a robot's window is full (its first answer comes with the 6th)

#: The node's stream threading, compared in one run: the same code with one switch (``--stream-workers``).
VARIANTS: dict[str, dict[str, int]] = {
    "old: 1 model thread": {"stream_workers": 1, "intra_op_threads": 2},
    "new: 2 model threads": {"stream_workers": 2, "intra_op_threads": 2},
}
#: The full run adds the new threading with one onnxruntime thread per run (the two runs fill the cores).
FULL_VARIANTS = {**VARIANTS, "new: 2 model threads, 1 ORT thread": {"stream_workers": 2, "intra_op_threads": 1}}

# The robots: one process, N publishers at 4 Hz with staggered phases, one subscriber for all answers.
FLEET = textwrap.dedent("""
    import json, sys, time, zenoh
    ep, prefix, tag, n, duration, frames_path, out = sys.argv[1:8]
    n, duration = int(n), float(duration)
    frames = [bytes.fromhex(f) for f in json.load(open(frames_path))]
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps([ep]))
    got = []
    with zenoh.open(c) as s:
        def on_answer(sample):
            body = json.loads(sample.payload.to_bytes())
            if not body.get("stale"):
                got.append((time.time(), body["robot"], body["stamp"], body["slot"], body["timing_ms"]))
        sub = s.declare_subscriber(f"{prefix}/*/trajectory", on_answer)
        robots = [f"{tag}-{i}" for i in range(n)]
        pubs = [s.declare_publisher(f"{prefix}/{r}/camera", encoding=zenoh.Encoding.IMAGE_JPEG) for r in robots]
        for r in robots:
            s.put(f"{prefix}/{r}/goal", json.dumps({"distance": 4.0, "bearing": 0.3}))
        time.sleep(0.3)
        start = time.monotonic() + 0.1
        sent = [0] * n
        k = 0
        while True:
            tick = start + 0.25 * k
            if tick - start >= duration:
                break
            for i, pub in enumerate(pubs):   # robot i's frame k at tick + i/n of a slot
                at = tick + 0.25 * i / n
                delay = at - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                pub.put(frames[(k + i) % len(frames)])
                sent[i] += 1
            k += 1
        end = time.monotonic()
        time.sleep(1.0)   # answers still in flight
        sub.undeclare()
    json.dump({"sent": sent, "answers": got, "start": start, "end": end}, open(out, "w"))
""")


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process so far (all its threads)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class NodeProcess:
    """One ``vanp-zenoh`` child with its settings, a health client, and a 10 Hz CPU sampler."""

    def __init__(self, model_dir: Path, name: str, settings: dict[str, int], prefix: str, log_dir: Path) -> None:
        from tests.fixtures_service import free_port

        self.name, self.settings, self.prefix = name, settings, prefix
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        argv = [sys.executable, "-m", "service.zenoh_cli", "--model", str(model_dir), "--listen", self.endpoint,
                "--no-multicast-scouting", "--prefix", prefix, "--watchdog", "1.0",
                "--intra-op-threads", str(settings["intra_op_threads"]),
                "--stream-workers", str(settings["stream_workers"])]
        env = {**os.environ, "VANP_BATCH_AUTOTUNE": "false", "VANP_ZENOH_STREAM_MAX_BATCH": "32",
               "VANP_LOG_LEVEL": "error", "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
        self.log_path = log_dir / f"{prefix}.log"
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - open for the child's lifetime
        self.proc = subprocess.Popen(argv, stdout=self._log, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
        self.samples: list[tuple[float, float]] = []  # (monotonic, cpu seconds)
        self._stop = threading.Event()
        self.client: Any = None

    def wait_ready(self, timeout: float = 180.0) -> None:
        """Until the node answers its health query (model loaded and warm)."""
        from service.client import ZenohClient

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"{self.name} exited {self.proc.returncode}: {self.log_path.read_text()[-2000:]}")
            try:
                client = ZenohClient("bench-probe", prefix=self.prefix, connect=[self.endpoint], mode="client")
            except Exception:  # the node does not listen yet
                time.sleep(0.3)
                continue
            try:
                client.wait_for_node(timeout=max(1.0, deadline - time.monotonic()))
            except TimeoutError:
                client.close()
                raise
            self.client = client
            threading.Thread(target=self._sample, name=f"cpu-{self.prefix}", daemon=True).start()
            return
        raise TimeoutError(f"{self.name} did not become ready within {timeout:g} s")

    def _sample(self) -> None:
        while not self._stop.wait(0.1):
            try:
                self.samples.append((time.monotonic(), _cpu_seconds(self.proc.pid)))
            except OSError:
                return

    def cores(self, start: float, end: float) -> float:
        """Mean cores busy between two monotonic times (from the sampler)."""
        inside = [s for s in self.samples if start <= s[0] <= end]
        if len(inside) < 2:
            return 0.0
        return (inside[-1][1] - inside[0][1]) / (inside[-1][0] - inside[0][0])

    def stats(self) -> dict[str, int]:
        """The node's counters (its health reply)."""
        return dict(self.client.wait_for_node(timeout=10.0)["stats"])

    def close(self) -> None:
        """Stop sampling, SIGTERM the node, wait."""
        self._stop.set()
        if self.client is not None:
            self.client.close()
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=20)
        self._log.close()


def _fleet(node: NodeProcess, tag: str, n: int, duration: float, frames_path: Path, out: Path) -> dict[str, Any]:
    subprocess.run([sys.executable, "-c", FLEET, node.endpoint, node.prefix, tag, str(n), str(duration),
                    str(frames_path), str(out)], check=True, timeout=duration + 120, cwd=ROOT)
    return json.loads(out.read_text())


def score(n: int, res: dict[str, Any], stats: dict[str, int], cores: float, idle: float) -> dict[str, Any]:
    """One trial: answered share of the due slots, latency percentiles, served or not, the node's CPU."""
    # The first FILL frames of a robot fill its window. A frame the starved fleet process sent so late that the
    # next one landed in the same slot is merged by design (frames_dropped), not the node's failure; frames
    # the node shed because they waited too long (frames_late) do count against it.
    expected = sum(max(0, s - FILL) for s in res["sent"]) - stats["frames_dropped"]
    answers = res["answers"]
    latency = [recv - stamp for recv, _, stamp, _, _ in answers]
    steps = {(t["total"], t["batch_frames"], t["decode"]): t for *_, t in answers}.values()  # each step once
    n_frames = sum(t["batch_frames"] for t in steps) or 1.0
    p95 = percentile(latency, 95) if latency else float("inf")
    ratio = len(answers) / expected if expected else 0.0
    busy = max(0.0, cores - idle)
    return {
        "robots": n, "expected": expected, "answered": len(answers), "answered_ratio": round(ratio, 3),
        "latency_p50_ms": round(median(latency) * 1e3, 1) if latency else None,
        "latency_p95_ms": round(p95 * 1e3, 1) if latency else None,
        "served": bool(ratio >= 0.95 and p95 <= SLOT_S),
        "node_cores": round(busy, 2),
        "cpu_ms_per_frame": round(busy * (res["end"] - res["start"]) * 1e3 / max(1, stats["frames_taken"]), 2),
        "decode_ms_per_frame": round(sum(t["decode"] for t in steps) / n_frames, 2),
        "encoder_ms_per_frame": round(sum(t["encoder"] for t in steps) / n_frames, 2),
        "frames_per_step": round(n_frames / max(1, len(steps)), 2),
        "frames_taken": stats["frames_taken"], "frames_dropped": stats["frames_dropped"],
        "frames_late": stats["frames_late"], "overflow": stats["overflow"],
    }


def side_by_side(model_dir: Path, sizes: list[int], duration: float, jpegs: list[bytes],
                 variants: dict[str, dict[str, int]] | None = None) -> list[dict[str, Any]]:
    """Largest fleet each variant serves at 4 Hz, trials alternating between the variants at each size."""
    variants = variants or VARIANTS
    results: dict[str, dict[str, Any]] = {name: {"model": model_dir.name, "node": name, "settings": s, "trials": []} for name, s in variants.items()}
    with tempfile.TemporaryDirectory() as tmp, ExitStack() as stack:
        frames_path = Path(tmp) / "frames.json"
        frames_path.write_text(json.dumps([j.hex() for j in jpegs]))
        nodes = []
        for i, (name, s) in enumerate(variants.items()):
            node = NodeProcess(model_dir, name, s, f"bench{i}", Path(tmp))
            stack.callback(node.close)
            nodes.append(node)
        idle: dict[str, float] = {}
        for node in nodes:
            node.wait_ready()
            _fleet(node, "warm", 4, 2.0, frames_path, Path(tmp) / "warm.json")  # first runs at new batch shapes
            t0 = time.monotonic()
            time.sleep(2.0)
            idle[node.name] = node.cores(t0, time.monotonic())
        going = {node.name for node in nodes}
        for k, n in enumerate(sizes):
            for node in nodes if k % 2 == 0 else nodes[::-1]:  # alternate who goes first
                if node.name not in going:
                    continue
                gflops, load = matmul_gflops(), os.getloadavg()[0]
                before = node.stats()
                res = _fleet(node, f"t{k}", n, duration, frames_path, Path(tmp) / f"fleet-{k}.json")
                after = node.stats()
                cores = node.cores(res["start"] + FILL * SLOT_S, res["end"])  # the sending window, windows full
                trial = score(n, res, {key: after[key] - before[key] for key in after}, cores, idle[node.name])
                trial.update(matmul_gflops=round(gflops, 1), load_avg_1min=round(load, 1))
                results[node.name]["trials"].append(trial)
                log.info("%s, %s: %d robots -> %s", model_dir.name, node.name, n, trial)
                if not trial["served"]:
                    going.discard(node.name)
                time.sleep(1.5)  # its backlog drains; the watchdog stops the fleet's robots
            if not going:
                break
    out = []
    for name, r in results.items():
        served = [t for t in r["trials"] if t["served"]]
        r["max_robots"] = max((t["robots"] for t in served), default=0)
        r["idle_cores"] = round(idle.get(name, 0.0), 3)
        out.append(r)
    return out


def rows(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The printed table: per model and node, the largest served fleet and the first one it failed."""
    table = []
    for r in results:
        best = next((t for t in reversed(r["trials"]) if t["served"]), None)
        failed = next((t for t in r["trials"] if not t["served"]), None)
        table.append({
            "model": r["model"], "node": r["node"], "max_robots_4hz": r["max_robots"],
            "p95_ms": best["latency_p95_ms"] if best else None, "answered": best["answered_ratio"] if best else None,
            "cores": best["node_cores"] if best else None, "cpu_ms/frame": best["cpu_ms_per_frame"] if best else None,
            "frames/step": best["frames_per_step"] if best else None,
            "next_size": f"{failed['robots']}: p95 {failed['latency_p95_ms']} ms, answered {failed['answered_ratio']}, "
                         f"cores {failed['node_cores']}" if failed else "not reached",
            "load_avg": best["load_avg_1min"] if best else None,
        })
    return table
