"""Micro-batching: concurrent submissions coalesce into batches and every caller gets its own answer."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from service.engine import Engine
from service.errors import QueueFullError
from service.metrics import ServiceMetrics
from service.predict import MicroBatcher
from service.settings import Settings
from tests.fixtures_service import ServedModel


@pytest.fixture(scope="module")
def engine(served_model: ServedModel) -> Engine:
    return Engine.load(served_model.artifact, Settings(intra_op_threads=1))


def _inputs(engine: Engine, n: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(3)
    frames = rng.integers(0, 256, (n, *engine.contract.frames_shape), dtype=np.uint8)  # (N, τP, H, W, 3)
    goal = np.stack([rng.uniform(0.5, 10, n), rng.uniform(-3, 3, n)], -1).astype(np.float32)  # (N, 2)
    return frames, goal


def test_concurrent_submissions_are_batched_and_correct(engine: Engine) -> None:
    frames, goal = _inputs(engine, 24)
    expected = engine.predict(frames, goal)
    metrics = ServiceMetrics()
    batches: list[int] = []

    def run(f: np.ndarray, g: np.ndarray) -> np.ndarray:
        batches.append(f.shape[0])
        return engine.predict(f, g)

    batcher = MicroBatcher(run, max_batch=8, max_wait_s=0.05, metrics=metrics)
    results: dict[int, np.ndarray] = {}
    barrier = threading.Barrier(24)

    def client(i: int) -> None:
        barrier.wait()
        results[i] = batcher.submit(frames[i], goal[i]).result(timeout=30).actions

    threads = [threading.Thread(target=client, args=(i,)) for i in range(24)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    batcher.close()
    assert sorted(results) == list(range(24))
    for i in range(24):
        np.testing.assert_allclose(results[i], expected[i], atol=1e-5)
    assert sum(batches) == 24 and max(batches) > 1 and max(batches) <= 8
    assert b"vanp_batch_size_count" in metrics.render()


def test_max_batch_one_never_batches_and_errors_reach_every_caller(engine: Engine) -> None:
    frames, goal = _inputs(engine, 4)
    sizes: list[int] = []

    def run(f: np.ndarray, g: np.ndarray) -> np.ndarray:
        sizes.append(f.shape[0])
        return engine.predict(f, g)

    b1 = MicroBatcher(run, max_batch=1, max_wait_s=0.01)
    futs = [b1.submit(frames[i], goal[i]) for i in range(4)]
    assert all(f.result(10).batch_size == 1 for f in futs) and sizes == [1, 1, 1, 1]
    b1.close()

    def boom(f: np.ndarray, g: np.ndarray) -> np.ndarray:
        raise RuntimeError("device lost")

    b2 = MicroBatcher(boom, max_batch=4, max_wait_s=0.01)
    futs = [b2.submit(frames[i], goal[i]) for i in range(3)]
    for f in futs:
        with pytest.raises(RuntimeError, match="device lost"):
            f.result(10)
    b2.close()


def test_queue_limit_refuses_instead_of_growing(engine: Engine) -> None:
    release = threading.Event()

    def slow(f: np.ndarray, g: np.ndarray) -> np.ndarray:
        release.wait(10)
        return np.zeros((f.shape[0], engine.contract.actions.horizon, 2), np.float32)

    frames, goal = _inputs(engine, 1)
    batcher = MicroBatcher(slow, max_batch=1, max_wait_s=0, max_queue=2)
    first = batcher.submit(frames[0], goal[0])
    time.sleep(0.1)  # the worker holds the first one
    queued = [batcher.submit(frames[0], goal[0]) for _ in range(2)]
    with pytest.raises(QueueFullError):
        batcher.submit(frames[0], goal[0])
    release.set()
    assert first.result(10).actions.shape == (engine.contract.actions.horizon, 2)
    assert all(q.result(10).batch_size == 1 for q in queued)
    batcher.close()


def test_batch_size_choice() -> None:
    from service.batching import candidate_batch_sizes, pick_batch_size

    assert candidate_batch_sizes(1) == [1] and candidate_batch_sizes(8) == [1, 2, 4, 8]
    assert candidate_batch_sizes(6) == [1, 2, 4, 6]
    # Per-sample time flat or worse with batching (a small CNN on CPU): stay at 1.
    assert pick_batch_size({1: 1.0, 2: 2.0, 4: 4.4, 8: 9.0}) == 1
    assert pick_batch_size({1: 1.0, 2: 1.95, 4: 3.8}) == 1  # a 5 % gain is not worth the latency
    # A GPU-like curve: the most efficient size wins.
    assert pick_batch_size({1: 1.0, 2: 1.1, 4: 1.3, 8: 2.8}) == 4
    # The same curve for a model whose run takes 1 ms: per-request Python, not session.run, is the bottleneck.
    assert pick_batch_size({1: 0.001, 2: 0.0011, 4: 0.0013, 8: 0.0028}) == 1
    assert pick_batch_size({1: 0.001, 2: 0.0011, 4: 0.0013, 8: 0.0028}, min_run_s=0.0) == 4
    assert pick_batch_size({1: 0.04, 2: 0.07, 4: 0.13, 8: 0.25}) == 8  # ResNet-50-like: 40 ms a run, a 22 % gain


def test_engine_tunes_within_its_limit(engine: Engine) -> None:
    choice, seconds = engine.tune_batch(4, min_rounds=1, max_rounds=2)
    assert sorted(seconds) == [1, 2, 4] and choice in seconds
    assert all(t > 0 for t in seconds.values())


def test_idle_requests_run_in_the_callers_thread_and_busy_ones_batch_behind_the_run(engine: Engine) -> None:
    """run_if_idle: at idle the decoding thread runs inference itself; during a run, newcomers queue and batch."""
    frames, goal = _inputs(engine, 6)
    expected = engine.predict(frames, goal)
    ran_in: list[str] = []
    sizes: list[int] = []
    release = threading.Event()

    def run(f: np.ndarray, g: np.ndarray) -> np.ndarray:
        ran_in.append(threading.current_thread().name)
        sizes.append(f.shape[0])
        if len(sizes) == 1:
            release.wait(10)  # hold the first (direct) run so others arrive while it is in progress
        return engine.predict(f, g)

    metrics = ServiceMetrics()
    batcher = MicroBatcher(run, max_batch=8, max_wait_s=0.0, metrics=metrics)
    first: dict[str, object] = {}
    direct = threading.Thread(target=lambda: first.update(r=batcher.run_if_idle(frames[0], goal[0])), name="decoder-0")
    direct.start()
    deadline = time.monotonic() + 10
    while not sizes and time.monotonic() < deadline:
        time.sleep(0.001)
    # A run is in progress: no second direct run; the others queue up behind it.
    assert batcher.run_if_idle(frames[1], goal[1]) is None
    futures = [batcher.submit(frames[i], goal[i]) for i in range(1, 6)]
    assert batcher.run_if_idle(frames[1], goal[1]) is None  # others are waiting: submit, keep FIFO
    release.set()
    direct.join(10)
    got = [f.result(timeout=30).actions for f in futures]
    batcher.close()
    result = first["r"]
    assert result is not None and ran_in[0] == "decoder-0"  # the caller's own thread, no hand-off
    np.testing.assert_allclose(result.actions, expected[0], atol=1e-5)  # type: ignore[attr-defined]
    assert result.batch_size == 1 and result.queue_ms < 5.0  # type: ignore[attr-defined]
    for i, a in enumerate(got, start=1):
        np.testing.assert_allclose(a, expected[i], atol=1e-5)
    assert ran_in[1].startswith("vanp-infer") and sizes[1:] == [5]  # one batch of everything that waited
    assert b"vanp_batch_size_count 2.0" in metrics.render()  # both runs observed


def test_direct_run_errors_reach_the_caller(engine: Engine) -> None:
    def broken(f: np.ndarray, g: np.ndarray) -> np.ndarray:
        raise RuntimeError("onnxruntime exploded")

    batcher = MicroBatcher(broken, max_batch=4)
    frames, goal = _inputs(engine, 1)
    with pytest.raises(RuntimeError, match="exploded"):
        batcher.run_if_idle(frames[0], goal[0])
    # The slot was given back: the worker still runs (and reports) the next request.
    with pytest.raises(RuntimeError, match="exploded"):
        batcher.submit(frames[0], goal[0]).result(timeout=10)
    batcher.close()
