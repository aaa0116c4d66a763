"""The one predict path of HTTP and Zenoh: decode -> infer (through the micro-batcher) -> encode.

- **decode**: a ``/predict`` JSON body (bytes or dict) or multipart parts -> :class:`PredictInputs`
  (:mod:`service.decode`, with the limits of :class:`~service.settings.Settings`).
- **infer**: through :class:`MicroBatcher`, which coalesces concurrent requests, whatever their
  transport (HTTP requests, Zenoh queries and observations), into one ``Engine.predict`` run.
- **encode**: normalized actions + model + timing -> the answer dict (``linear``, ``angular``, ``dt``,
  ``waypoints``, ``model``, ``request_id``, ``timing_ms``), and the stream's stop answer.

:class:`Predictor` strings them together: :meth:`Predictor.answer` blocks (Zenoh's worker threads),
:meth:`Predictor.answer_async` awaits (HTTP; decoding runs in a worker thread, except for a lone request to a
fast model, which :mod:`service.inline` lets run on the event loop).

Micro-batching: requests go into a thread-safe queue; worker threads take the first waiting request,
gather more until ``max_batch`` or until the first one has waited ``max_wait_s``, stack them, run the
model once and resolve every request's future. A worker only waits for company while there is load
(the previous batch had company, or more requests are queued): a lone request at low traffic runs at
once instead of paying ``max_wait_s``. With ``max_wait_s = 0`` a worker takes whatever is already
queued and never waits (Triton's default). A thread that has just decoded a request may run it
itself (:meth:`MicroBatcher.run_if_idle`) when nothing is queued and a run slot is free: the request
then costs no hand-off to a worker and back, and batches form only from what queues up while a run
is in progress. Worker batches and such direct runs share ``workers`` run slots.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import anyio.to_thread
import numpy as np

from export.contract import Contract, ModelInfo, denormalize_actions, integrate_unicycle
from service.decode import inputs_from_parts, parse_predict_json, validate_goal
from service.errors import QueueFullError
from service.inline import InlineGate
from service.schemas import PredictInputs
from service.settings import Settings

if TYPE_CHECKING:
    from anyio import CapacityLimiter

    from service.engine import Engine
    from service.metrics import ServiceMetrics

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------
# encode: actions -> the answer
# --------------------------------------------------------------------------------------------


def answer_from_velocities(vel: np.ndarray, contract: Contract, model: ModelInfo, request_id: str | None = None,
                           timing_ms: dict[str, float] | None = None) -> dict[str, Any]:
    """(τF, 2) physical (v m/s, ω rad/s) -> the ``/predict`` answer (linear, angular, dt, waypoints, model, ...)."""
    waypoints = integrate_unicycle(vel, contract.dt)  # (τF, 3) x, y, yaw
    # 6 decimals: below float32's resolution at these magnitudes, and readable JSON. Rounded in
    # float64 so each value prints as its short decimal, not float32's 17-digit expansion.
    vel64 = np.round(vel.astype(np.float64), 6)  # (τF, 2)
    return {
        "linear": vel64[:, 0].tolist(),
        "angular": vel64[:, 1].tolist(),
        "dt": float(contract.dt),
        "waypoints": np.round(np.asarray(waypoints, np.float64), 6).tolist(),  # (τF, 3)
        "model": model.to_dict(),
        "request_id": request_id,
        "timing_ms": timing_ms,
    }


def encode_answer(actions_norm: np.ndarray, contract: Contract, model: ModelInfo, request_id: str | None = None,
                  timing_ms: dict[str, float] | None = None) -> dict[str, Any]:
    """(τF, 2) normalized actions -> the ``/predict`` answer, in the model's own units (the contract's functions)."""
    a = np.asarray(actions_norm, np.float32)
    horizon = contract.actions.horizon
    if a.shape != (horizon, 2):
        raise ValueError(f"actions must be ({horizon}, 2), got {a.shape}")
    vel = denormalize_actions(a, contract.actions)  # (τF, 2) m/s, rad/s
    return answer_from_velocities(vel, contract, model, request_id, timing_ms)


def stop_answer(contract: Contract, model: ModelInfo) -> dict[str, Any]:
    """The answer shape with every velocity and waypoint 0 (the stream watchdog's stop)."""
    zeros = np.zeros((contract.actions.horizon, 2), np.float32)  # (τF, 2)
    return answer_from_velocities(zeros, contract, model)


def timing_ms(arrived: float, decoding: float, decoded: float, result: BatchResult, done: float) -> dict[str, float]:
    """``timing_ms`` of an answer (perf_counter seconds in): decode, queue (before decoding + in the batcher),
    inference (the batch's run), batch_size, total (arrival to answer)."""
    return {
        "decode": round((decoded - decoding) * 1e3, 3),
        "queue": round((decoding - arrived) * 1e3 + result.queue_ms, 3),
        "inference": round(result.inference_ms, 3),
        "batch_size": float(result.batch_size),
        "total": round((done - arrived) * 1e3, 3),
    }


# --------------------------------------------------------------------------------------------
# The path: decode -> infer -> encode
# --------------------------------------------------------------------------------------------


class Predictor:
    """One engine behind one micro-batcher, answering ``/predict`` bodies for every transport."""

    def __init__(self, engine: Engine, settings: Settings, *, max_batch: int | None = None,
                 metrics: ServiceMetrics | None = None) -> None:
        self.engine = engine
        self.contract = engine.contract
        self.settings = settings
        # The path counter's two children, bound once rather than looked up by label on every request.
        self._path_counts = None if metrics is None else {
            inline: metrics.predict_path.labels(path="inline" if inline else "thread") for inline in (True, False)}
        fast = engine.run_ms is not None and engine.run_ms <= settings.inline_max_ms
        self.inline = InlineGate(enabled=settings.inline_max_ms > 0 and fast)
        self.batcher = MicroBatcher(
            engine.predict, max_batch=max_batch or settings.max_batch, max_wait_s=settings.max_wait_ms / 1e3,
            workers=settings.workers, max_queue=settings.max_queue, metrics=metrics,
        )

    def close(self) -> None:
        """Finish queued work and stop the batcher's workers."""
        self.batcher.close()

    # ---- decode --------------------------------------------------------------------------------

    def decode_json(self, body: bytes | str | dict[str, Any]) -> PredictInputs:
        """A ``/predict`` JSON body -> inputs (InputError names the field)."""
        s = self.settings
        return parse_predict_json(body, self.contract, max_pixels=s.max_image_pixels,
                                  max_image_bytes=s.max_image_bytes)

    def decode_parts(self, images: Sequence[bytes], distance: Any, bearing: Any, request_id: str | None,
                     velocity: Any = None) -> PredictInputs:
        """Multipart parts (τP image files, goal fields, the velocity as parsed JSON) -> inputs (InputError names
        the field)."""
        return inputs_from_parts(images, distance, bearing, request_id, self.contract,
                                 max_pixels=self.settings.max_image_pixels, velocity=velocity)

    def decode_goal(self, distance: Any, bearing: Any) -> np.ndarray:
        """A goal's two fields -> (2,) float32 (InputError names ``goal.distance`` / ``goal.bearing``)."""
        return validate_goal(distance, bearing, self.contract)

    # ---- infer + encode ------------------------------------------------------------------------

    def _decode_then_run_if_idle(self, parse: Callable[[], PredictInputs]
                                 ) -> tuple[PredictInputs, float, float, BatchResult | None]:
        """Decode, then run at once if the batcher is idle -> (inputs, decode start, decoded at, result or None)."""
        decoding = time.perf_counter()
        inputs = parse()
        decoded = time.perf_counter()
        return inputs, decoding, decoded, self.batcher.run_if_idle(inputs.frames, inputs.goal, inputs.velocity)

    def answer(self, parse: Callable[[], PredictInputs], arrived: float | None = None) -> dict[str, Any]:
        """Blocking: decode (``parse``), infer, encode; ``arrived`` (perf_counter) starts ``timing_ms.total``."""
        inputs, decoding, decoded, result = self._decode_then_run_if_idle(parse)
        if result is None:
            result = self.batcher.submit(inputs.frames, inputs.goal, inputs.velocity).result()
        return self._encode(inputs, result, decoding if arrived is None else arrived, decoding, decoded)

    def answer_json(self, body: bytes | None, arrived: float | None = None) -> dict[str, Any]:
        """Blocking answer to a ``/predict`` JSON body (Zenoh queries and observations)."""
        return self.answer(functools.partial(self.decode_json, body or b""), arrived)

    async def answer_async(self, parse: Callable[[], PredictInputs], limiter: CapacityLimiter,
                           arrived: float | None = None, body_bytes: int | None = None) -> dict[str, Any]:
        """Awaitable: one thread hop decodes (and runs, when the batcher is idle); otherwise await the batch.
        A lone, small (``body_bytes``) request to a fast model decodes and runs on the event loop instead
        (:mod:`service.inline`; the caller counts the request in flight with ``self.inline.track()``)."""
        arrived = time.perf_counter() if arrived is None else arrived
        gate = self.inline  # the route counts this request in flight (InlineGate.track)
        inline = gate.allows(body_bytes)
        if inline:
            await asyncio.sleep(0)  # requests that came with this one count themselves first
            inline = gate.allows(body_bytes)
        if self._path_counts is not None:
            self._path_counts[inline].inc()
        if inline:
            inputs, decoding, decoded, result = self._decode_then_run_if_idle(parse)
        else:
            inputs, decoding, decoded, result = await anyio.to_thread.run_sync(
                self._decode_then_run_if_idle, parse, limiter=limiter)
        if result is None:
            result = await asyncio.wrap_future(self.batcher.submit(inputs.frames, inputs.goal, inputs.velocity))
        return self._encode(inputs, result, arrived, decoding, decoded)

    async def infer_async(self, frames: np.ndarray, goal: np.ndarray, velocity: np.ndarray | None = None) -> BatchResult:
        """One sample, (τP, H, W, 3) uint8 + (2,) float32 [+ (τP, 2)], through the batcher (OIP's decoded tensors)."""
        return await asyncio.wrap_future(self.batcher.submit(frames, goal, velocity))

    def _encode(self, inputs: PredictInputs, result: BatchResult, arrived: float, decoding: float,
                decoded: float) -> dict[str, Any]:
        vel = denormalize_actions(result.actions, self.contract.actions)  # (τF, 2) m/s, rad/s
        timing = timing_ms(arrived, decoding, decoded, result, time.perf_counter())
        return answer_from_velocities(vel, self.contract, self.engine.model_info, inputs.request_id, timing)


# --------------------------------------------------------------------------------------------
# infer: the micro-batcher
# --------------------------------------------------------------------------------------------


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
    velocity: np.ndarray | None = None  # (τP, 2) float32 odometry, for a model that takes it


_STOP = object()


class MicroBatcher:
    """Coalesces single requests into batches for ``run_batch(frames (B, τP, H, W, 3), goal (B, 2)) -> (B, τF, 2)``
    (``run_batch(frames, goal, velocity (B, τP, 2))`` when the samples carry the robot's velocity)."""

    def __init__(
        self,
        run_batch: Callable[..., np.ndarray],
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
        self._lock = threading.Lock()  # closing vs queueing: nothing is queued behind the stop sentinels
        self._busy = False  # the last batch had company: traffic is high enough to wait for more
        self._slots = threading.BoundedSemaphore(workers)  # one per concurrent run (worker batch or direct)
        for t in self._threads:
            t.start()

    def submit(self, frames: np.ndarray, goal: np.ndarray, velocity: np.ndarray | None = None) -> Future[BatchResult]:
        """Queue one sample, (τP, H, W, 3) uint8 + (2,) float32 [+ (τP, 2) float32 velocity]; the future resolves to
        its BatchResult.

        After :meth:`close` (a hot reload retired this model while the request was on its way) the
        sample still runs on this batcher's model, alone on a thread of its own: a request finishes on
        the model it started with.
        """
        if self._queue.qsize() >= self.max_queue:
            raise QueueFullError(f"{self.max_queue} requests already waiting")
        item = _Item(frames, goal, Future(), time.perf_counter(), velocity)
        with self._lock:  # never queued behind the stop sentinels, where no worker would take it
            late = self._closed
            if not late:
                self._queue.put(item)
        if late and item.future.set_running_or_notify_cancel():
            threading.Thread(target=self._run, args=([item],), name="vanp-infer-late", daemon=True).start()
        if self.metrics is not None:
            self.metrics.queue_depth.set(self._queue.qsize())
        return item.future

    def run_if_idle(self, frames: np.ndarray, goal: np.ndarray, velocity: np.ndarray | None = None) -> BatchResult | None:
        """Run one sample in the caller's thread if nothing is queued and a run slot is free, else None.

        None means "submit it": a run is in progress (requests that arrive meanwhile batch up behind it)
        or others are already waiting. Inference errors propagate to the caller as through the future.
        """
        if self._closed or not self._queue.empty():
            return None
        if not self._slots.acquire(blocking=False):
            return None
        item = _Item(frames, goal, Future(), time.perf_counter(), velocity)
        item.future.set_running_or_notify_cancel()
        try:
            self._run([item])
        finally:
            self._slots.release()
        return item.future.result()

    def close(self, timeout: float = 10.0) -> None:
        """Finish queued work, then stop the workers."""
        with self._lock:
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
            if batch[0].velocity is None:  # one model per batcher: every sample carries a velocity or none does
                out = self.run_batch(frames, goal)  # (B, τF, 2)
            else:
                out = self.run_batch(frames, goal, np.stack([it.velocity for it in batch]).astype(np.float32))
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
