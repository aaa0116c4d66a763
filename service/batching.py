"""Dynamic micro-batching: concurrent requests coalesce into one onnxruntime run, off the event loop.

Requests go into a thread-safe queue; worker threads take the first waiting request, gather more
until ``max_batch`` or until the first one has waited ``max_wait_s``, stack them, run the model once
and resolve every request's future. A worker only waits for company while there is load (the
previous batch had company, or more requests are queued): a lone request at low traffic runs at once
instead of paying ``max_wait_s``. With ``max_wait_s = 0`` a worker takes whatever is already queued
and never waits (Triton's default). HTTP awaits the futures with ``asyncio.wrap_future``;
the Zenoh node can block on them from its own threads.

A thread that has just decoded a request may run it itself (:meth:`MicroBatcher.run_if_idle`) when
nothing is queued and a run slot is free: the request then costs no hand-off to a worker and back,
and batches form only from what queues up while a run is in progress (the batch size then follows
the load). Worker batches and such direct runs share ``workers`` run slots, so no more runs overlap
than with workers alone.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass

import numpy as np

from service.metrics import ServiceMetrics

log = logging.getLogger(__name__)


#: Batching must cut the per-sample time by at least this fraction to be worth its added latency.
MIN_BATCH_GAIN = 0.10


def candidate_batch_sizes(max_batch: int) -> list[int]:
    """1, 2, 4, ... up to and including ``max_batch``."""
    sizes = [1]
    while sizes[-1] * 2 < max_batch:
        sizes.append(sizes[-1] * 2)
    if max_batch > 1:
        sizes.append(max_batch)
    return sizes


def pick_batch_size(seconds: dict[int, float], min_gain: float = MIN_BATCH_GAIN) -> int:
    """Batch size with the lowest per-sample time, or 1 unless it beats batch 1 by ``min_gain``."""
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


class QueueFullError(RuntimeError):
    """More requests are waiting than ``max_queue``; the caller should answer 503 and let the client retry."""


@dataclass(frozen=True)
class BatchResult:
    """One request's share of a batch run."""

    actions: np.ndarray  # (τF, 2) normalized
    queue_ms: float  # waited in the queue before its batch started
    inference_ms: float  # the batch's session.run time
    batch_size: int


@dataclass
class _Item:
    frames: np.ndarray  # (τP, H, W, 3) uint8
    goal: np.ndarray  # (2,) float32
    future: Future[BatchResult]
    enqueued: float


_STOP = object()


class MicroBatcher:
    """Coalesces single requests into batches for ``run_batch(frames (B, τP, H, W, 3), goal (B, 2)) -> (B, τF, 2)``."""

    def __init__(
        self,
        run_batch: Callable[[np.ndarray, np.ndarray], np.ndarray],
        *,
        max_batch: int = 8,
        max_wait_s: float = 0.001,
        workers: int = 1,
        max_queue: int = 256,
        metrics: ServiceMetrics | None = None,
    ) -> None:
        if max_batch < 1 or workers < 1 or max_wait_s < 0:
            raise ValueError("max_batch and workers must be >= 1 and max_wait_s >= 0")
        self.run_batch = run_batch
        self.max_batch = max_batch
        self.max_wait_s = max_wait_s
        self.max_queue = max_queue
        self.metrics = metrics
        self._queue: queue.Queue[_Item | object] = queue.Queue()
        self._threads = [
            threading.Thread(target=self._worker, name=f"vanp-infer-{i}", daemon=True) for i in range(workers)
        ]
        self._closed = False
        self._busy = False  # the last batch had company: traffic is high enough to wait for more
        self._slots = threading.BoundedSemaphore(workers)  # one per concurrent run (worker batch or direct)
        for t in self._threads:
            t.start()

    def submit(self, frames: np.ndarray, goal: np.ndarray) -> Future[BatchResult]:
        """Queue one sample, (τP, H, W, 3) uint8 + (2,) float32; the future resolves to its BatchResult."""
        if self._closed:
            raise RuntimeError("the batcher is closed")
        if self._queue.qsize() >= self.max_queue:
            raise QueueFullError(f"{self.max_queue} requests already waiting")
        fut: Future[BatchResult] = Future()
        self._queue.put(_Item(frames, goal, fut, time.perf_counter()))
        if self.metrics is not None:
            self.metrics.queue_depth.set(self._queue.qsize())
        return fut

    def run_if_idle(self, frames: np.ndarray, goal: np.ndarray) -> BatchResult | None:
        """Run one sample in the caller's thread if nothing is queued and a run slot is free, else None.

        None means "submit it": a run is in progress (requests that arrive meanwhile batch up behind it)
        or others are already waiting. Inference errors propagate to the caller as through the future.
        """
        if self._closed or not self._queue.empty():
            return None
        if not self._slots.acquire(blocking=False):
            return None
        item = _Item(frames, goal, Future(), time.perf_counter())
        item.future.set_running_or_notify_cancel()
        try:
            self._run([item])
        finally:
            self._slots.release()
        return item.future.result()

    def close(self, timeout: float = 10.0) -> None:
        """Finish queued work, then stop the workers."""
        if self._closed:
            return
        self._closed = True
        for _ in self._threads:
            self._queue.put(_STOP)
        for t in self._threads:
            t.join(timeout)

    # ---- worker ------------------------------------------------------------------------------

    def _gather(self, first: _Item) -> tuple[list[_Item], bool]:
        """First item + whatever joins before the deadline; (batch, saw_stop)."""
        batch = [first]
        wait = self.max_wait_s if (self._busy or not self._queue.empty()) else 0.0
        deadline = first.enqueued + wait
        while len(batch) < self.max_batch:
            remaining = deadline - time.perf_counter()
            try:
                nxt = self._queue.get(timeout=remaining) if remaining > 0 else self._queue.get_nowait()
            except queue.Empty:
                break
            if nxt is _STOP:
                return batch, True
            assert isinstance(nxt, _Item)
            batch.append(nxt)
        return batch, False

    def _worker(self) -> None:
        while True:
            first = self._queue.get()
            if first is _STOP:
                return
            assert isinstance(first, _Item)
            # The slot first: requests that arrive while a direct run finishes join this batch.
            with self._slots:
                batch, stop = self._gather(first)
                self._busy = len(batch) > 1
                # Requests whose caller gave up (client disconnected) are dropped before running.
                batch = [it for it in batch if it.future.set_running_or_notify_cancel()]
                if batch:
                    self._run(batch)
            if stop:
                return

    def _run(self, batch: list[_Item]) -> None:
        start = time.perf_counter()
        if self.metrics is not None:
            self.metrics.queue_depth.set(self._queue.qsize())
        try:
            frames = np.stack([it.frames for it in batch])  # (B, τP, H, W, 3)
            goal = np.stack([it.goal for it in batch]).astype(np.float32)  # (B, 2)
            out = self.run_batch(frames, goal)  # (B, τF, 2)
        except Exception as exc:  # resolve every waiter; the caller decides what status it is
            log.exception("inference failed for a batch of %d", len(batch))
            for it in batch:
                it.future.set_exception(exc)
            return
        seconds = time.perf_counter() - start
        if self.metrics is not None:
            self.metrics.inference.observe(seconds)
            self.metrics.batch_size.observe(len(batch))
        for i, it in enumerate(batch):
            wait = start - it.enqueued
            if self.metrics is not None:
                self.metrics.queue_wait.observe(wait)
            it.future.set_result(BatchResult(out[i], wait * 1e3, seconds * 1e3, len(batch)))
