"""Batch-size autotuning: which micro-batch size is worth its latency on this machine.

At warm-up the service times batch sizes 1, 2, 4, ... ``max_batch`` round-robin and caps the
micro-batcher (:class:`service.predict.MicroBatcher`) at the most efficient one, or at 1 when batching
does not cut the per-sample time by at least ``MIN_BATCH_GAIN`` (small models on CPU often gain nothing),
or when one batch-1 run is shorter than ``MIN_BATCH_RUN_S``: then each request's own decoding and HTTP work
(2-3 ms of Python on 2 cores) is what concurrent requests queue for, not ``session.run``, and batching only
adds waits. The committed small model, whose ``session.run`` alone is cheaper per sample in batches, never had
more throughput than ``max_batch 1`` at concurrency 16 when batched (0.83-1.00x in the runs of ``bench/run.py http``
recorded in docs/benchmarks.md).
"""

from __future__ import annotations

import time
from collections.abc import Callable

#: Batching must cut the per-sample time by at least this fraction to be worth its added latency.
MIN_BATCH_GAIN = 0.10
#: ... and a batch-1 run must take at least this long (seconds) for batching to be considered at all.
MIN_BATCH_RUN_S = 0.005


def candidate_batch_sizes(max_batch: int) -> list[int]:
    """1, 2, 4, ... up to and including ``max_batch``."""
    sizes = [1]
    while sizes[-1] * 2 < max_batch:
        sizes.append(sizes[-1] * 2)
    if max_batch > 1:
        sizes.append(max_batch)
    return sizes


def pick_batch_size(seconds: dict[int, float], min_gain: float = MIN_BATCH_GAIN,
                    min_run_s: float = MIN_BATCH_RUN_S) -> int:
    """Batch size with the lowest per-sample time, or 1 unless it beats batch 1 by ``min_gain`` and a batch-1 run
    takes at least ``min_run_s``."""
    if seconds[1] < min_run_s:
        return 1
    per_sample = {b: t / b for b, t in seconds.items()}
    best = min(per_sample, key=lambda b: (per_sample[b], b))
    if best == 1 or per_sample[best] > (1.0 - min_gain) * per_sample[1]:
        return 1
    return best


def tune_batch_size(
    run_batch: Callable[[int], object], max_batch: int, *, min_rounds: int = 3, max_rounds: int = 30,
    min_seconds: float = 0.05,
) -> tuple[int, dict[int, float]]:
    """Median seconds of ``run_batch(b)`` per candidate size; returns (choice, seconds by size).

    Sizes are timed round-robin (1, 2, 4, ... 1, 2, 4, ...) so a machine that slows down mid-way slows
    every size alike, for at least ``min_rounds`` rounds and until each size has run ``min_seconds``
    (fast models need many repetitions to rise above timer and scheduling noise).
    """
    sizes = candidate_batch_sizes(max_batch)
    for b in sizes:
        run_batch(b)  # first run at a new shape allocates
    times: dict[int, list[float]] = {b: [] for b in sizes}
    for r in range(max_rounds):
        for b in sizes:
            t = time.perf_counter()
            run_batch(b)
            times[b].append(time.perf_counter() - t)
        if r + 1 >= min_rounds and all(sum(ts) >= min_seconds for ts in times.values()):
            break
    seconds = {b: sorted(ts)[len(ts) // 2] for b, ts in times.items()}
    return pick_batch_size(seconds), seconds
