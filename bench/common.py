"""Benchmark helpers: interleaved timing of compared variants with a matmul reference per round.

The development VMs switch between a fast and a contended regime for minutes at a time, so a
benchmark runs its variants A B A B … in one process, times a fixed matmul in every round (the
machine's speed at that moment) and reports medians and ratios, never single timings.
"""

from __future__ import annotations

import json
import random
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def matmul_seconds(n: int = 1024, reps: int = 3) -> float:
    """Seconds for ``reps`` float32 n x n matmuls (numpy BLAS): the per-round speed reference."""
    a = np.random.default_rng(0).standard_normal((n, n), dtype=np.float32)
    a @ a  # warm-up
    t = time.perf_counter()
    for _ in range(reps):
        a @ a
    return time.perf_counter() - t


def matmul_gflops(n: int = 1024, reps: int = 3) -> float:
    """The machine's float32 matmul rate right now (GFLOP/s)."""
    return 2.0 * n**3 * reps / matmul_seconds(n, reps) / 1e9


def interleave(
    variants: dict[str, Callable[[], Any]], rounds: int = 10, warmup: int = 2, *, shuffle_seed: int | None = None,
    settle: Callable[[], Any] | None = None,
) -> dict[str, list[float]]:
    """Run each variant once per round, plus the matmul reference; seconds per call.

    The order is fixed, or shuffled every round when ``shuffle_seed`` is given (so that what runs
    after what, e.g. a server left idle for longer, averages out instead of favouring one variant).
    ``settle`` runs untimed right after each round's matmul, whose 4 MB matrices evict the caches.
    Returns ``{name: [seconds per round]}`` with an extra ``"matmul"`` entry.
    """
    for _ in range(warmup):
        for fn in variants.values():
            fn()
    rng = random.Random(shuffle_seed)
    names = list(variants)
    out: dict[str, list[float]] = {name: [] for name in variants}
    out["matmul"] = []
    for _ in range(rounds):
        out["matmul"].append(matmul_seconds())
        if settle is not None:
            settle()
        if shuffle_seed is not None:
            rng.shuffle(names)
        for name in names:
            fn = variants[name]
            t = time.perf_counter()
            fn()
            out[name].append(time.perf_counter() - t)
    return out


def median(xs: list[float]) -> float:
    """Median of a list of timings."""
    return float(statistics.median(xs))


def percentile(xs: list[float], q: float) -> float:
    """q-th percentile (0..100)."""
    return float(np.percentile(np.asarray(xs), q))


def paired_round_ratio(
    a: list[list[float]], b: list[list[float]], stat: Callable[[list[float]], float], *, n_boot: int = 2000,
    level: float = 0.95, seed: int = 0,
) -> tuple[float, float, float]:
    """stat(A) / stat(B) with a bootstrap interval that resamples *rounds*, paired between A and B.

    ``a[r]`` / ``b[r]`` are what round r measured of each variant (e.g. the latencies of one burst). A draw picks
    rounds with replacement, the same for both, pools their values and takes the ratio of ``stat``: rounds, not
    single requests, are the unit, because the machine's speed drifts from round to round and both variants met
    the same drift within one. Returns (ratio on all rounds, lower, upper) at ``level``.
    """
    if len(a) != len(b) or not a:
        raise ValueError(f"need the same number (>= 1) of rounds for both, got {len(a)} and {len(b)}")

    def ratio(idx: np.ndarray) -> float:
        return stat([x for i in idx for x in a[i]]) / stat([x for i in idx for x in b[i]])

    rng = np.random.default_rng(seed)
    n = len(a)
    draws = np.sort([ratio(rng.integers(0, n, n)) for _ in range(n_boot)])
    tail = (1.0 - level) / 2.0
    lo, hi = np.quantile(draws, [tail, 1.0 - tail])
    return ratio(np.arange(n)), float(lo), float(hi)


def non_inferiority(throughput: tuple[float, float, float], p99: tuple[float, float, float],
                    margin: float = 0.10) -> str:
    """Verdict on "B does not hurt against A" from (ratio, lower, upper) of throughput and p99 (B / A).

    ``worse``: an interval lies wholly on the wrong side of 1 (lower throughput or higher p99, beyond noise);
    ``not worse``: both intervals exclude a loss larger than ``margin`` (throughput lower bound >= 1 - margin,
    p99 upper bound <= 1 + margin); otherwise ``inconclusive`` (the rounds cannot tell).
    """
    if throughput[2] < 1.0 or p99[1] > 1.0:
        return "worse"
    if throughput[1] >= 1.0 - margin and p99[2] <= 1.0 + margin:
        return "not worse"
    return "inconclusive"


def table(rows: list[dict[str, Any]], columns: list[str]) -> str:
    """A markdown table from dict rows."""
    def fmt(v: Any) -> str:
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def save_result(topic: str, result: dict[str, Any]) -> Path:
    """Write ``bench/results/<topic>.json``, with the CPU class the numbers were measured on."""
    from export.contract import cpu_class

    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    path = RESULTS_DIR / f"{topic}.json"
    result = {"cpu_class": cpu_class(), **result}
    path.write_text(json.dumps(result, indent=2, default=float) + "\n")
    return path
