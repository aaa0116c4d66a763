"""Inline answering (service/inline.py): a lone request to a fast model runs on the event loop, with the same answer.

- The gate: one request in flight passes; a second in flight closes it for the cooldown; it reopens after.
- The predictor enables it only for a model whose warm batch-1 run is within ``inline_max_ms``, never with 0.
- Real uvicorn processes: lone requests are answered inline (``vanp_http_predict_path_total``) with answers
  bit-identical to a server whose inline answering is off; a lone request with a large body, and a concurrent
  burst, go to the worker threads.
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import httpx
import pytest

from service.inline import COOLDOWN_S, MAX_BODY_BYTES, InlineGate
from tests.fixtures_service import (
    TEST_TOKEN,
    ServedModel,
    ServerProcess,
    pile_up,
    start_server,
    stop_server,
    window_requests,
)

AUTH = {"Authorization": f"Bearer {TEST_TOKEN}"}


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_gate_opens_for_a_lone_request_and_closes_for_the_cooldown_after_overlap(monkeypatch: pytest.MonkeyPatch
                                                                                ) -> None:
    clock = Clock()
    monkeypatch.setattr("service.inline.time.monotonic", clock)
    small = 40_000
    gate = InlineGate(enabled=True)
    gate.enter()
    assert gate.allows(small)
    assert gate.allows(MAX_BODY_BYTES) and not gate.allows(MAX_BODY_BYTES + 1), "large bodies decode in a thread"
    assert not gate.allows(None), "a body of undeclared size decodes in a thread"
    gate.enter()  # a second request while the first is in flight
    assert not gate.allows(small)
    gate.leave()
    assert not gate.allows(small), "alone again, but traffic was concurrent a moment ago"
    clock.now += COOLDOWN_S * 0.9
    assert not gate.allows(small)
    clock.now += COOLDOWN_S * 0.2
    assert gate.allows(small)
    gate.leave()
    assert gate.in_flight == 0
    off = InlineGate(enabled=False)
    off.enter()
    assert not off.allows(small)


@pytest.mark.parametrize(("run_ms", "inline_max_ms", "enabled"),
                         [(1.0, 5.0, True), (5.0, 5.0, True), (60.0, 5.0, False), (None, 5.0, False), (1.0, 0.0, False)])
def test_predictor_enables_inline_only_for_a_timed_fast_model(engine, run_ms: float | None, inline_max_ms: float,  # noqa: ANN001
                                                              enabled: bool) -> None:
    from service.predict import Predictor
    from service.settings import Settings

    engine.run_ms = run_ms
    predictor = Predictor(engine, Settings(inline_max_ms=inline_max_ms, batch_autotune=False))
    try:
        assert predictor.inline.enabled is enabled
    finally:
        predictor.close()
        engine.run_ms = None


def test_engine_times_a_warm_single_run(engine) -> None:  # noqa: ANN001
    ms = engine.time_single(runs=3)
    assert engine.run_ms == ms and 0.0 < ms < 10_000.0


def _paths(client: httpx.Client) -> dict[str, float]:
    text = client.get("/metrics").text
    return {k: float(v) for k, v in re.findall(r'vanp_http_predict_path_total\{path="(\w+)"\} (\S+)', text)}


def test_lone_requests_run_inline_with_the_thread_paths_answers(http_server: ServerProcess, served_model: ServedModel,
                                                                 tmp_path: Path) -> None:
    windows = window_requests(served_model.data, 6)
    env = {"VANP_INLINE_MAX_MS": "0", "VANP_INTRA_OP_THREADS": "1", "VANP_BATCH_AUTOTUNE": "false"}
    off = start_server(served_model.artifact, tmp_path / "off.log", env=env)
    try:
        with httpx.Client(base_url=http_server.url, timeout=30.0) as on_c, \
                httpx.Client(base_url=off.url, timeout=30.0) as off_c:
            time.sleep(COOLDOWN_S * 1.1)  # a burst of an earlier test on the shared server sends requests to threads
            before_on, before_off = _paths(on_c), _paths(off_c)
            for w in windows:
                a = on_c.post("/predict", json=w.body, headers=AUTH)
                b = off_c.post("/predict", json=w.body)
                assert a.status_code == 200 and b.status_code == 200, (a.text, b.text)
                for key in ("linear", "angular", "waypoints"):
                    assert a.json()[key] == b.json()[key], key  # same session settings: bit-identical
            on, off_paths = _paths(on_c), _paths(off_c)
    finally:
        stop_server(off)
    assert on.get("inline", 0) - before_on.get("inline", 0) == len(windows), (before_on, on)
    assert on.get("thread", 0) - before_on.get("thread", 0) == 0, (before_on, on)
    assert off_paths.get("inline", 0) == before_off.get("inline", 0) == 0, off_paths
    assert off_paths.get("thread", 0) - before_off.get("thread", 0) == len(windows), (before_off, off_paths)


def test_a_concurrent_burst_goes_to_the_worker_threads(http_server: ServerProcess, served_model: ServedModel) -> None:
    body = json.dumps(window_requests(served_model.data, 1)[0].body).encode()
    with httpx.Client(base_url=http_server.url, timeout=30.0) as c:
        reference = c.post("/predict", content=body, headers={**AUTH, "Content-Type": "application/json"}).json()
        before = _paths(c)
        answers = pile_up(http_server.url, body, 16, AUTH)
        after = _paths(c)
    assert [status for status, _ in answers] == [200] * 16
    assert all(json.loads(a)["linear"] == reference["linear"] for _, a in answers)
    threaded = after.get("thread", 0) - before.get("thread", 0)
    inline = after.get("inline", 0) - before.get("inline", 0)
    assert threaded + inline == 16
    # Once two requests have been in flight together every later one takes the threads: at most the first
    # of a pile-up (served before the server read the others) runs inline.
    assert threaded >= 8, (threaded, inline)


def test_a_lone_large_request_goes_to_a_worker_thread(http_server: ServerProcess, served_model: ServedModel) -> None:
    body = window_requests(served_model.data, 1)[0].body
    small = json.dumps(body).encode()
    large = small[:-1] + b" " * (MAX_BODY_BYTES + 1 - len(small)) + small[-1:]  # the same JSON, padded
    with httpx.Client(base_url=http_server.url, timeout=30.0) as c:
        headers = {**AUTH, "Content-Type": "application/json"}
        time.sleep(COOLDOWN_S * 1.1)  # as above
        before = _paths(c)
        a = c.post("/predict", content=large, headers=headers)
        mid = _paths(c)
        b = c.post("/predict", content=small, headers=headers)
        after = _paths(c)
    assert a.status_code == 200 and b.status_code == 200, (a.text, b.text)
    assert a.json()["linear"] == b.json()["linear"]
    assert mid.get("thread", 0) - before.get("thread", 0) == 1 and mid.get("inline", 0) == before.get("inline", 0)
    assert after.get("inline", 0) - mid.get("inline", 0) == 1, "the small one, alone, runs inline"


def test_the_warm_up_times_the_model_and_a_fast_one_is_unbatched_and_answers_inline(engine) -> None:  # noqa: ANN001
    """The service's own warm-up (``prepare_engine`` with the default settings, autotuning on): the committed-size
    tiny model runs in well under 5 ms, so it gets batch 1 (``service.batching.MIN_BATCH_RUN_S``) and inline answers."""
    from service.batching import MIN_BATCH_RUN_S
    from service.predict import Predictor
    from service.reload import prepare_engine
    from service.settings import Settings

    settings = Settings(intra_op_threads=1)
    try:
        max_batch = prepare_engine(engine, settings)
        assert engine.run_ms is not None and engine.run_ms > 0
        if engine.run_ms < MIN_BATCH_RUN_S * 1e3 / 2:  # clearly fast on this machine (a slow CI machine may not be)
            assert max_batch == 1
        predictor = Predictor(engine, settings, max_batch=max_batch)
        try:
            assert predictor.inline.enabled is (engine.run_ms <= settings.inline_max_ms)
        finally:
            predictor.close()
    finally:
        engine.run_ms = None
