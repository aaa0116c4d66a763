"""One predict path: which project files a request passes through, the rooms' sizes, HTTP and Zenoh in one batch.

- A frame's path from arrival to answer, recorded with ``sys.setprofile`` / ``threading.setprofile``
  for one HTTP ``/predict`` request (in-process app) and one Zenoh query (in-process node, real
  loopback session): at most 5 project files, none entered twice except the contract's pure
  reference functions (crop/resize at decode, units at encode). The HTTP path is counted from the
  route handler: the ASGI middleware (body limit, request metrics) wraps every route as uvicorn does,
  and never touches a frame.
- No module of ``service/`` over 400 lines; no function of ``service/`` or ``export/`` over 80 lines.
- ``vanp-serve --zenoh`` (one process): Zenoh queries batch together with concurrent HTTP requests,
  and a batched answer equals the unbatched one within 1e-6.
"""

from __future__ import annotations

import ast
import concurrent.futures
import inspect
import json
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
import pytest

from export.contract import POLICY_FILE
from service.engine import Engine
from service.settings import Settings
from tests.fixtures_service import REPO, ServedModel, free_port, start_server, stop_server, window_requests

pytestmark = pytest.mark.timeout(300)
MAX_FILES = 5
CONTRACT = "export/contract.py"  # pure reference functions: the one file a request enters at decode and at encode
PROJECT_DIRS = ("service", "export")
SETTINGS = Settings(intra_op_threads=1, batch_autotune=False, max_batch=4, warmup=False)


class PathRecorder:
    """Records, across threads, each call that crosses from one file into a project file (in order).

    Each crossing is kept with its thread's root: the outermost project file on that thread's stack
    (the Zenoh request worker's loop, the batcher's worker, the event loop's middleware).
    """

    def __init__(self) -> None:
        self.recording = False
        self.crossings: list[tuple[str, str]] = []  # (root file, entered file)
        self._started: set[FrameType] = set()  # coroutine frames: a resumption is not a new entry
        self._roots = tuple(str(REPO / d) + "/" for d in PROJECT_DIRS)

    def _file(self, frame: FrameType | None) -> str | None:
        name = frame.f_code.co_filename if frame is not None else ""
        return str(Path(name).relative_to(REPO)) if name.startswith(self._roots) else None

    def profile(self, frame: FrameType, event: str, arg: Any) -> None:
        if event != "call" or not self.recording or frame in self._started:
            return
        if frame.f_code.co_flags & (inspect.CO_COROUTINE | inspect.CO_GENERATOR | inspect.CO_ASYNC_GENERATOR):
            self._started.add(frame)
        callee = self._file(frame)
        if callee is None or callee == self._file(frame.f_back):
            return
        root, f = callee, frame.f_back
        while f is not None:
            root = self._file(f) or root
            f = f.f_back
        self.crossings.append((root, callee))

    def path(self, roots: set[str] | None = None, start: str | None = None, skip: tuple[str, ...] = ()) -> list[str]:
        """The first kept thread's root, then the files entered (only from ``roots`` threads, without ``skip``),
        from the first entry of ``start``, consecutive repeats collapsed."""
        kept = [(r, f) for r, f in self.crossings if (roots is None or r in roots) and f not in skip]
        files = [kept[0][0], *(f for _, f in kept)] if kept else []
        if start is not None:
            files = files[files.index(start):]
        return [f for i, f in enumerate(files) if i == 0 or files[i - 1] != f]


@pytest.fixture()
def recorder() -> Iterator[PathRecorder]:
    rec = PathRecorder()
    threading.setprofile(rec.profile)  # threads started from now on (the app's, the node's, anyio's)
    sys.setprofile(rec.profile)
    try:
        yield rec
    finally:
        sys.setprofile(None)
        threading.setprofile(None)  # type: ignore[arg-type]


def assert_one_pass(path: list[str], what: str) -> None:
    files = set(path)
    assert len(files) <= MAX_FILES, f"{what} crosses {len(files)} files: {path}"
    twice = sorted({f for f in path if path.count(f) > 1} - {CONTRACT})
    assert not twice, f"{what} enters {twice} more than once: {path}"


@pytest.fixture(scope="module")
def engine(served_model: ServedModel) -> Engine:
    return Engine.load(served_model.artifact, SETTINGS)


def test_http_request_crosses_at_most_five_files_once(engine: Engine, served_model: ServedModel,
                                                      recorder: PathRecorder) -> None:
    from fastapi.testclient import TestClient

    from service.http import create_app

    body = window_requests(served_model.data, 1)[0].body
    with TestClient(create_app(SETTINGS, engine)) as http:
        deadline = time.monotonic() + 30
        while http.get("/readyz").status_code != 200 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert http.post("/predict", json=body).status_code == 200  # warm: imports, first-run allocations
        recorder.recording = True
        answer = http.post("/predict", json=body)
        recorder.recording = False
    assert answer.status_code == 200 and len(answer.json()["linear"]) == engine.contract.actions.horizon
    # Bookkeeping that never touches a frame: the request metrics and the inline gate's in-flight count.
    path = recorder.path(start="service/routes.py",
                         skip=("service/middleware.py", "service/metrics.py", "service/inline.py"))
    assert path[:3] == ["service/routes.py", "service/predict.py", "service/decode.py"], path
    assert "service/engine.py" in path and path[-1] == CONTRACT, path  # ... the answer's units last
    print("HTTP path:", path)
    assert_one_pass(path, "an HTTP /predict request")


def test_zenoh_query_crosses_at_most_five_files_once(engine: Engine, served_model: ServedModel,
                                                     recorder: PathRecorder) -> None:
    from service.client import ZenohClient
    from service.zenoh_node import ZenohNode
    from service.zenoh_settings import ZenohSettings

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    w = window_requests(served_model.data, 1)[0]
    payload = json.dumps(w.body)
    with ZenohNode(engine, ZenohSettings(listen=[endpoint], multicast_scouting=False), SETTINGS) as node, \
            ZenohClient("path", connect=[endpoint]) as client:
        client.wait_for_node(10)

        def get() -> list[Any]:
            return list(client.session.get(client.key("predict"), payload=payload, timeout=10))

        get()  # warm
        recorder.recording = True
        (reply,) = get()
        recorder.recording = False
        assert reply.ok is not None and node.stats["queries"] == 2
    path = recorder.path(roots={"service/zenoh_workers.py", "service/predict.py"})  # the request's threads
    assert path[0] == "service/zenoh_workers.py" and "service/engine.py" in path, path
    print("Zenoh path:", path)
    assert_one_pass(path, "a Zenoh predict query")


def _sources(room: str) -> list[Path]:
    return sorted((REPO / room).glob("*.py"))


def test_service_modules_and_functions_stay_small() -> None:
    big = {p.name: n for p in _sources("service") if (n := len(p.read_text().splitlines())) > 400}
    assert not big, f"service/ modules over 400 lines: {big}"
    long = {}
    for room in PROJECT_DIRS:
        for p in _sources(room):
            for node in ast.walk(ast.parse(p.read_text())):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    n = node.end_lineno - node.lineno + 1  # type: ignore[operator]
                    if n > 80:
                        long[f"{room}/{p.name}:{node.name}"] = n
    assert not long, f"functions over 80 lines: {long}"


def test_artifact_layout_and_model_info_are_declared_once() -> None:
    """File names and ModelInfo come from the contract; no other module spells them."""
    offenders = []
    for room in ("service", "export"):
        for p in _sources(room):
            if p.name == "contract.py":
                continue
            tree = ast.parse(p.read_text())
            for node in ast.walk(tree):
                if isinstance(node, ast.Assign) and isinstance(node.value, ast.Constant) and \
                        node.value.value in (POLICY_FILE, "encoder.onnx", "head.onnx", "report.json"):
                    offenders.append(f"{room}/{p.name}:{node.lineno}")
                if isinstance(node, ast.ClassDef) and node.name == "ModelInfo":
                    offenders.append(f"{room}/{p.name}:{node.name}")
    assert not offenders, offenders


def test_zenoh_queries_batch_with_http_requests_in_one_process(served_model: ServedModel, tmp_path: Path) -> None:
    """``vanp-serve --zenoh``: with one Zenoh request worker, a Zenoh answer of batch size > 1 shared its batch
    with HTTP requests; batched answers equal the unbatched ones within 1e-6."""
    import httpx

    from service.client import ZenohClient

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {"VANP_ZENOH": "true", "VANP_ZENOH_LISTEN": endpoint, "VANP_ZENOH_MULTICAST_SCOUTING": "false",
           "VANP_ZENOH_REQUEST_WORKERS": "1", "VANP_INTRA_OP_THREADS": "1", "VANP_BATCH_AUTOTUNE": "false",
           "VANP_MAX_BATCH": "8", "VANP_MAX_WAIT_MS": "250", "VANP_WORKERS": "1",
           # Batching across transports is the thread path's: on a busy machine a burst's HTTP requests can arrive
           # one by one and run inline (service/inline.py, tested in test_inline.py), never queueing with the query.
           "VANP_INLINE_MAX_MS": "0"}
    server = start_server(served_model.artifact, tmp_path / "serve.log", env=env)
    windows = window_requests(served_model.data, 2)
    try:
        solo = [httpx.post(server.url + "/predict", json=w.body, timeout=30).json() for w in windows]
        assert solo[0]["timing_ms"]["batch_size"] == 1.0
        with ZenohClient("mixed", connect=[endpoint]) as z, \
                concurrent.futures.ThreadPoolExecutor(16) as pool, httpx.Client(base_url=server.url, timeout=60) as c:
            z.wait_for_node(20)
            zenoh_answers: list[dict[str, Any]] = []
            for _ in range(40):  # bounded: each round is one burst of HTTP requests with a query among them
                burst = [pool.submit(c.post, "/predict", json=windows[0].body) for _ in range(16)]
                # The query goes once the burst is being served: a query that finds the batcher idle runs at
                # once on its own (by design), so sent first it would never share. Once a batch has had
                # company the worker holds its run slot for up to max_wait (250 ms) gathering more, and the
                # query must join that batch. A fast machine serves a burst in a few ms; a slow one in many.
                concurrent.futures.wait(burst, return_when=concurrent.futures.FIRST_COMPLETED, timeout=30)
                (reply,) = list(z.session.get(z.key("predict"), payload=json.dumps(windows[1].body), timeout=30))
                assert reply.ok is not None, reply.err.payload.to_bytes()
                zenoh_answers.append(json.loads(reply.ok.payload.to_bytes()))
                http_answers = [f.result().json() for f in burst]
                if max(a["timing_ms"]["batch_size"] for a in zenoh_answers) > 1:
                    break
        assert max(a["timing_ms"]["batch_size"] for a in zenoh_answers) > 1, "no Zenoh query shared a batch"
        for got, ref in [*((a, solo[1]) for a in zenoh_answers), *((a, solo[0]) for a in http_answers)]:
            for key in ("linear", "angular", "waypoints"):
                np.testing.assert_allclose(got[key], ref[key], atol=1e-6 + 1e-9, rtol=0)
            assert got["model"] == ref["model"]
    finally:
        rc = stop_server(server)
    assert rc in (0, -15, 143), server.log()[-3000:]
