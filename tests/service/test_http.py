"""The HTTP service end to end: a real uvicorn process, real JPEG bytes from the world's dataset."""

from __future__ import annotations

import base64
import concurrent.futures
import io
import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from PIL import Image

from export.contract import Contract, normalize_actions
from tests.fixtures_service import (
    TEST_MAX_BODY,
    TEST_TOKEN,
    ServedModel,
    ServerProcess,
    WindowRequest,
    pile_up,
    start_server,
    stop_server,
    wait_ready,
    window_requests,
)

AUTH = {"Authorization": f"Bearer {TEST_TOKEN}"}


@pytest.fixture(scope="module")
def windows(served_model: ServedModel) -> list[WindowRequest]:
    return window_requests(served_model.data, 8)


@pytest.fixture(scope="module")
def contract(served_model: ServedModel) -> Contract:
    import onnxruntime as ort

    sess = ort.InferenceSession(str(served_model.artifact / "policy.onnx"), providers=["CPUExecutionProvider"])
    return Contract.from_metadata(dict(sess.get_modelmeta().custom_metadata_map))


@pytest.fixture(scope="module")
def client(http_server: ServerProcess) -> Any:
    with httpx.Client(base_url=http_server.url, timeout=30.0) as c:
        yield c


def _normalized(answer: dict[str, Any], contract: Contract) -> np.ndarray:
    return normalize_actions(np.stack([answer["linear"], answer["angular"]], -1), contract.actions)  # (τF, 2)


def _multipart(w: WindowRequest) -> dict[str, Any]:
    files = [("frames", (f"frame_{i}.jpg", data, "image/jpeg")) for i, data in enumerate(w.jpegs)]
    data = {"distance": str(w.body["goal"]["distance"]), "bearing": str(w.body["goal"]["bearing"])}
    return {"files": files, "data": data}


def _pytorch(served_model: ServedModel, reqs: list[WindowRequest]) -> np.ndarray:
    import torch

    from training.dataset.format import decode_image
    from training.policy_checkpoint import load_policy

    model, contract, _ = load_policy(served_model.checkpoint)
    frames = np.stack([[decode_image(b) for b in r.jpegs] for r in reqs])  # (B, τP, H, W, 3), dataset geometry
    assert frames.shape[1:] == contract.frames_shape
    goal = np.stack([r.goal for r in reqs]).astype(np.float32)
    with torch.no_grad():
        return model(torch.from_numpy(frames), torch.from_numpy(goal)).numpy()  # (B, τF, 2)


# ---- correctness ---------------------------------------------------------------------------------


def test_predict_equals_the_pytorch_checkpoint(client: httpx.Client, windows: list[WindowRequest],
                                               served_model: ServedModel, contract: Contract) -> None:
    """HTTP answer for world JPEGs == the PyTorch policy on the same frames (≤ 1e-4 normalized)."""
    expected = _pytorch(served_model, windows[:4])
    for w, exp in zip(windows[:4], expected, strict=True):
        r = client.post("/predict", json=w.body, headers=AUTH)
        assert r.status_code == 200, r.text
        ans = r.json()
        np.testing.assert_allclose(_normalized(ans, contract), exp, atol=1e-4, rtol=0)
        assert len(ans["linear"]) == len(ans["angular"]) == len(ans["waypoints"]) == contract.actions.horizon
        assert ans["dt"] == pytest.approx(contract.dt)
        assert ans["request_id"] == w.body["request_id"]
        assert ans["model"]["name"] == contract.model_name and len(ans["model"]["sha256"]) == 64
        assert set(ans["timing_ms"]) >= {"decode", "queue", "inference", "total"}
    assert np.abs(expected[0] - expected[1]).max() > 1e-3  # the windows give different answers


def test_json_and_multipart_give_the_same_answer(client: httpx.Client, windows: list[WindowRequest]) -> None:
    for w in windows[:2]:
        a = client.post("/predict", json=w.body, headers=AUTH)
        b = client.post("/predict", headers=AUTH, **_multipart(w))
        assert a.status_code == b.status_code == 200, (a.text, b.text)
        for key in ("linear", "angular", "waypoints", "dt", "model"):
            assert a.json()[key] == b.json()[key], key


def test_open_inference_protocol(client: httpx.Client, windows: list[WindowRequest], served_model: ServedModel,
                                 contract: Contract) -> None:
    from training.dataset.format import decode_image

    assert client.get("/v2/health/live").json() == {"live": True}
    assert client.get("/v2/health/ready").json() == {"ready": True}
    name = contract.model_name
    meta = client.get(f"/v2/models/{name}", headers=AUTH).json()
    assert meta["platform"] == "onnxruntime_onnx"
    assert {i["name"]: i["shape"] for i in meta["inputs"]} == {"frames": [-1, *contract.frames_shape], "goal": [-1, 2]}
    assert [o["name"] for o in meta["outputs"]] == ["actions", "velocities"]
    assert client.get(f"/v2/models/{name}/ready", headers=AUTH).json() == {"name": name, "ready": True}
    reqs = windows[:2]
    frames = np.stack([[decode_image(b) for b in r.jpegs] for r in reqs])  # (2, τP, H, W, 3)
    goal = np.stack([r.goal for r in reqs])
    body = {"id": "oip-1", "inputs": [
        {"name": "frames", "datatype": "UINT8", "shape": list(frames.shape), "data": frames.ravel().tolist()},
        {"name": "goal", "datatype": "FP32", "shape": [2, 2], "data": goal.tolist()},
    ]}
    r = client.post(f"/v2/models/{name}/infer", json=body, headers=AUTH)
    assert r.status_code == 200, r.text
    out = {o["name"]: o for o in r.json()["outputs"]}
    assert r.json()["id"] == "oip-1" and r.json()["model_name"] == name
    actions = np.asarray(out["actions"]["data"], np.float32).reshape(out["actions"]["shape"])
    np.testing.assert_allclose(actions, _pytorch(served_model, reqs), atol=1e-4)
    velocities = np.asarray(out["velocities"]["data"]).reshape(out["velocities"]["shape"])
    http = client.post("/predict", json=reqs[0].body, headers=AUTH).json()
    np.testing.assert_allclose(velocities[0, :, 0], http["linear"], atol=1e-5)
    only = client.post(f"/v2/models/{name}/infer", json={**body, "outputs": [{"name": "velocities"}]}, headers=AUTH)
    assert [o["name"] for o in only.json()["outputs"]] == ["velocities"]


def test_32_concurrent_clients_all_get_their_own_answer(http_server: ServerProcess, client: httpx.Client,
                                                        windows: list[WindowRequest]) -> None:
    reference = {i: client.post("/predict", json=w.body, headers=AUTH).json() for i, w in enumerate(windows)}
    health_ms: list[float] = []
    stop = threading.Event()

    def probe() -> None:
        with httpx.Client(base_url=http_server.url, timeout=30.0) as c:
            while not stop.is_set():
                t = time.perf_counter()
                assert c.get("/healthz").status_code == 200
                health_ms.append((time.perf_counter() - t) * 1e3)
                time.sleep(0.02)

    # Every client is built before any sends: building one (an SSL context, even for http) takes milliseconds of
    # CPU, and 32 built one after another let each request be served alone before the next arrived.
    ready = threading.Barrier(32, timeout=60)

    def one(i: int) -> tuple[int, dict[str, Any]]:
        w = windows[i % len(windows)]
        with httpx.Client(base_url=http_server.url, timeout=60.0) as c:
            ready.wait()
            r = c.post("/predict", json=w.body, headers=AUTH) if i % 2 else c.post("/predict", headers=AUTH,
                                                                                   **_multipart(w))
            assert r.status_code == 200, r.text
            return i, r.json()

    # Coalescing is a property of load, so it is checked on requests that surely arrive together (pile_up: all
    # written back to back): client threads on a busy machine can send so slowly that each request is served
    # before the next arrives, and then every one rightly runs alone (inline, service/inline.py). A pile-up can
    # still, now and then, be decoded and run one at a time on 2 shared cores, so it is repeated (each one fully
    # checked) until one has coalesced; five served one by one would mean the batcher never batches HTTP requests.
    prober = threading.Thread(target=probe)
    prober.start()
    bursts: list[tuple[float, float]] = []  # (requests, batches) per pile-up
    try:
        with concurrent.futures.ThreadPoolExecutor(32) as pool:
            answers = list(pool.map(one, range(32)))
        assert len(answers) == 32
        for i, ans in answers:
            ref = reference[i % len(windows)]
            np.testing.assert_allclose(ans["linear"], ref["linear"], atol=1e-5)
            np.testing.assert_allclose(ans["angular"], ref["angular"], atol=1e-5)
        body = json.dumps(windows[0].body).encode()
        before = _metric(client, "vanp_batch_size_count"), _metric(client, "vanp_batch_size_sum")
        for _ in range(5):
            piled = pile_up(http_server.url, body, 32, AUTH)
            assert [status for status, _ in piled] == [200] * 32
            for _, raw in piled:
                np.testing.assert_allclose(json.loads(raw)["linear"], reference[0]["linear"], atol=1e-5)
            count = _metric(client, "vanp_batch_size_count") - before[0]
            total = _metric(client, "vanp_batch_size_sum") - before[1]
            before = before[0] + count, before[1] + total
            bursts.append((total, count))
            assert total == 32, f"every request is run exactly once: {bursts}"
            if count < total:
                break
    finally:
        stop.set()
        prober.join(30)
    assert bursts[-1][1] < bursts[-1][0], f"concurrent requests should have been coalesced into batches: {bursts}"
    # Liveness never waits behind inference (generous bound: 2 shared cores, other tests running).
    assert health_ms and max(health_ms) < 2000, health_ms


def _metric(client: httpx.Client, name: str, labels: str = "") -> float:
    text = client.get("/metrics").text
    total = 0.0
    for line in text.splitlines():
        if line.startswith(name) and (line[len(name)] in " {") and labels in line:
            total += float(line.rsplit(" ", 1)[1])
    return total


# ---- bad input: every case is a 4xx with a message naming the problem ------------------------------


def _png(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG")
    return buf.getvalue()


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def _bomb() -> bytes:
    from tests.service.test_engine import _bomb_png

    return _bomb_png(30000, 30000)


def _bad_cases(w: WindowRequest, name: str) -> list[tuple[str, dict[str, Any], int, str]]:
    """(case, httpx kwargs, expected status, substring of the message)."""
    body = w.body
    frames = body["frames"]
    jpeg = w.jpegs[0]

    def with_frames(fs: Any) -> dict[str, Any]:
        return {"json": {**body, "frames": fs}, "headers": AUTH}

    def with_goal(g: Any) -> dict[str, Any]:
        return {"json": {**body, "goal": g}, "headers": AUTH}

    raw = {"headers": {**AUTH, "Content-Type": "application/json"}}
    mp = _multipart(w)
    gif = io.BytesIO()
    Image.new("RGB", (8, 8)).save(gif, format="GIF")
    cases: list[tuple[str, dict[str, Any], int, str]] = [
        ("5 frames", with_frames(frames[:5]), 422, "exactly 6 frames"),
        ("7 frames", with_frames([*frames, frames[0]]), 422, "exactly 6 frames"),
        ("no frames", with_frames([]), 422, "exactly 6 frames"),
        ("empty frame", with_frames(["", *frames[1:]]), 422, "frames[0]: empty image"),
        ("not base64", with_frames([frames[0], "!!notbase64!!", *frames[2:]]), 422, "frames[1]: not valid base64"),
        ("not an image", with_frames([*frames[:2], _b64(b"hello, world"), *frames[3:]]), 422, "frames[2]"),
        ("truncated JPEG", with_frames([*frames[:3], _b64(jpeg[: len(jpeg) // 2]), *frames[4:]]), 422,
         "frames[3]: image data is corrupt or truncated"),
        ("decompression bomb", with_frames([*frames[:5], _b64(_bomb())]), 422, "frames[5]: image is"),
        ("GIF", with_frames([_b64(gif.getvalue()), *frames[1:]]), 422, "format GIF is not accepted"),
        ("frame is a number", with_frames([1, *frames[1:]]), 422, "frames[0]"),
        ("frames is a string", with_frames(frames[0]), 422, "frames"),
        ("NaN distance", {"content": json.dumps({**body, "goal": {"distance": float("nan"), "bearing": 0.0}}),
                          **raw}, 422, "goal.distance"),
        ("infinite bearing", {"content": json.dumps({**body, "goal": {"distance": 1.0, "bearing": float("inf")}}),
                              **raw}, 422, "goal.bearing"),
        ("distance as text", with_goal({"distance": "far", "bearing": 0.0}), 422, "goal.distance"),
        ("negative distance", with_goal({"distance": -1.0, "bearing": 0.0}), 422, "goal.distance: must be in"),
        ("distance too far", with_goal({"distance": 1e6, "bearing": 0.0}), 422, "goal.distance: must be in"),
        ("bearing out of range", with_goal({"distance": 1.0, "bearing": 4.0}), 422, "goal.bearing: must be in"),
        ("goal missing", {"json": {"frames": frames}, "headers": AUTH}, 422, "goal: required field is missing"),
        ("goal is a list", with_goal([1.0, 0.0]), 422, "goal"),
        ("unknown field", {"json": {**body, "extra": 1}, "headers": AUTH}, 422, "extra: unknown field"),
        ("request_id too long", {"json": {**body, "request_id": "x" * 500}, "headers": AUTH}, 422, "request_id"),
        ("not JSON", {"content": b"{frames: nope", **raw}, 400, "not valid JSON"),
        ("JSON array", {"json": [1, 2, 3], "headers": AUTH}, 422, "expected a JSON object"),
        ("empty body", {"content": b"", **raw}, 400, "empty body"),
        ("wrong content type", {"content": b"hello", "headers": {**AUTH, "Content-Type": "text/plain"}}, 415,
         "Content-Type"),
        ("oversize body", {"content": b"x" * (TEST_MAX_BODY + 10), **raw}, 413, "above the limit"),
        ("oversize chunked body", {"content": iter([b"x" * 65536] * (TEST_MAX_BODY // 65536 + 2)), **raw}, 413,
         "above the limit"),
        ("no token", {"json": body}, 401, "bearer token"),
        ("wrong token", {"json": body, "headers": {"Authorization": "Bearer wrong-token-000"}}, 401, "bearer token"),
        ("basic auth", {"json": body, "headers": {"Authorization": "Basic dXNlcjpwYXNz"}}, 401, "bearer token"),
        ("multipart 5 frames", {"files": mp["files"][:5], "data": mp["data"], "headers": AUTH}, 422,
         "exactly 6 frames"),
        ("multipart no distance", {"files": mp["files"], "data": {"bearing": "0.1"}, "headers": AUTH}, 422,
         "distance: required"),
        ("multipart distance text", {"files": mp["files"], "data": {**mp["data"], "distance": "abc"},
                                     "headers": AUTH}, 422, "goal.distance: expected a number"),
        ("multipart NaN bearing", {"files": mp["files"], "data": {**mp["data"], "bearing": "nan"},
                                   "headers": AUTH}, 422, "goal.bearing: must be finite"),
        ("multipart unknown field", {"files": mp["files"], "data": {**mp["data"], "speed": "1"}, "headers": AUTH},
         422, "speed: unknown form field"),
        ("multipart truncated", {"files": [*mp["files"][:5], ("frames", ("x.jpg", jpeg[:100], "image/jpeg"))],
                                 "data": mp["data"], "headers": AUTH}, 422, "frames[5]"),
    ]
    return [(c, {"url": "/predict", **kw}, s, m) for c, kw, s, m in cases] + _oip_cases(name)


def _oip_cases(name: str) -> list[tuple[str, dict[str, Any], int, str]]:
    good_goal = {"name": "goal", "datatype": "FP32", "shape": [1, 2], "data": [1.0, 0.0]}

    def frames(shape: list[int], fill: int = 0, dtype: str = "UINT8") -> dict[str, Any]:
        return {"name": "frames", "datatype": dtype, "shape": shape, "data": [fill] * int(np.prod(shape))}

    url = f"/v2/models/{name}/infer"
    full = [1, 6, 98, 126, 3]
    return [
        ("oip unknown model", {"url": "/v2/models/nope/infer", "json": {"inputs": []}, "headers": AUTH}, 404,
         "unknown model"),
        ("oip wrong datatype", {"url": url, "json": {"inputs": [frames(full, dtype="FP32"), good_goal]},
                                "headers": AUTH}, 400, "datatype must be UINT8"),
        ("oip wrong shape", {"url": url, "json": {"inputs": [frames([1, 6, 10, 10, 3]), good_goal]},
                             "headers": AUTH}, 400, "shape must be"),
        ("oip pixel out of range", {"url": url, "json": {"inputs": [frames(full, fill=300), good_goal]},
                                    "headers": AUTH}, 400, "integers in [0, 255]"),
        ("oip missing goal", {"url": url, "json": {"inputs": [frames(full)]}, "headers": AUTH}, 400,
         "missing input 'goal'"),
        ("oip no token", {"url": url, "json": {"inputs": []}}, 401, "bearer token"),
    ]


def test_bad_input_matrix(client: httpx.Client, http_server: ServerProcess, windows: list[WindowRequest],
                          contract: Contract) -> None:
    cases = _bad_cases(windows[0], contract.model_name)
    assert len(cases) >= 20
    before_500 = _metric(client, "vanp_http_requests_total", 'status="500"')
    failures = []
    for case, kwargs, status, message in cases:
        r = client.post(**kwargs)
        try:
            body = r.json()
        except ValueError:
            body = {}
        text = body.get("error") if kwargs["url"].startswith("/v2") else body.get("detail")
        if r.status_code != status or not isinstance(text, str) or message not in text:
            failures.append(f"{case}: {r.status_code} {r.text[:300]} (expected {status} with {message!r})")
    assert not failures, "\n".join(failures)
    # The server is still healthy, never answered 500, and logged no traceback.
    assert client.post("/predict", json=windows[0].body, headers=AUTH).status_code == 200
    assert _metric(client, "vanp_http_requests_total", 'status="500"') == before_500
    assert "Traceback" not in http_server.log()


# ---- probes, metadata, metrics, docs ------------------------------------------------------------


def test_probes_metadata_metrics_and_docs(client: httpx.Client, contract: Contract, windows: list[WindowRequest]) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz")
    assert ready.status_code == 200 and ready.json()["status"] == "ready"
    assert client.get("/metadata").status_code == 401  # model routes are behind the token
    meta = client.get("/metadata", headers=AUTH).json()
    assert Contract.from_dict(meta["contract"]) == contract
    assert meta["streaming"] is True and meta["providers"][-1] == "CPUExecutionProvider"
    assert meta["service"]["max_batch"] == 8 and meta["service"]["auth"] is True
    assert "vanp.weights_sha256" in meta["provenance"]
    client.post("/predict", json=windows[0].body, headers=AUTH)
    text = client.get("/metrics").text
    for needle in ('vanp_http_requests_total{method="POST",route="/predict",status="200"}',
                   'vanp_http_request_duration_seconds_bucket{le="0.05",route="/predict"}',
                   "vanp_batch_size_bucket", "vanp_inference_duration_seconds_count", "vanp_model_load_seconds ",
                   "vanp_model_ready 1.0", 'vanp_model_info{name="vanp"'):
        assert needle in text, needle
    assert "<title>" in client.get("/docs").text
    spec = client.get("/openapi.json").json()
    content = spec["paths"]["/predict"]["post"]["requestBody"]["content"]
    assert set(content) == {"application/json", "multipart/form-data"}
    assert {"/healthz", "/readyz", "/metadata", "/metrics", "/v2/models/{name}/infer"} <= set(spec["paths"])


def test_readyz_is_503_until_the_model_arrives(served_model: ServedModel, tmp_path: Path) -> None:
    """A model volume filled later: probes answer at once, /readyz 503, then 200 once it is loaded and warmed."""
    target = tmp_path / "models" / "tiny"
    server = start_server(target, tmp_path / "server.log", env={"VANP_MODEL_WAIT_S": "120"}, ready=False)
    try:
        with httpx.Client(base_url=server.url, timeout=10.0) as c:
            r = c.get("/readyz")
            assert r.status_code == 503 and r.json()["status"] == "waiting"
            assert c.get("/v2/health/ready").status_code == 503
            assert c.get("/healthz").status_code == 200
            p = c.post("/predict", json={})
            assert p.status_code == 503 and "not ready" in p.json()["detail"] and p.headers["Retry-After"] == "1"
            staging = tmp_path / "models" / ".tiny.partial"
            shutil.copytree(served_model.artifact, staging)
            staging.rename(target)  # atomic arrival, as a trainer or volume sync would do
            wait_ready(server.url, timeout=60, proc=server.proc)
            assert c.get("/readyz").json()["status"] == "ready"
            assert c.get("/v2/health/ready").json() == {"ready": True}
    finally:
        assert stop_server(server) in (0, -15, 143), server.log()[-3000:]
    assert "waiting up to 120 s for a model" in server.log()


def test_service_never_imports_torch(http_server: ServerProcess) -> None:
    code = (
        "import sys, service.http, service.engine, service.cli, service.batching, service.schemas\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'torchvision', 'training'))\n"
        "assert not bad, bad\n"
        "from service.http import create_app; create_app()\n"
        "assert 'torch' not in sys.modules\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    # And the running server process never loaded libtorch.
    maps = Path(f"/proc/{http_server.proc.pid}/maps")
    if maps.exists():
        assert "libtorch" not in maps.read_text()


def test_cli_refuses_bad_arguments_in_one_line(tmp_path: Path) -> None:
    for argv, needle in (
        (["--model", str(tmp_path / "nope")], "no model at"),
        (["--model", str(tmp_path), "--port", "70000"], "port"),
    ):
        proc = subprocess.run([sys.executable, "-m", "service.cli", *argv], capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], proc.stderr


def test_vanp_data_request_writes_a_request_the_server_accepts(client: httpx.Client, served_model: ServedModel,
                                                               tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from training.cli import data

    out, jpgs = tmp_path / "request.json", tmp_path / "frames"
    assert data(["request", "--dataset", str(served_model.data), "--out", str(out), "--jpeg-dir", str(jpgs)]) == 0
    printed = capsys.readouterr().out
    assert "curl -s -H 'Content-Type: application/json' --data @" in printed and "-F frames=@" in printed
    body = json.loads(out.read_text())
    files = sorted(jpgs.glob("frame_*.jpg"))
    assert len(body["frames"]) == len(files) == 6
    assert [base64.b64decode(f) for f in body["frames"]] == [p.read_bytes() for p in files]
    a = client.post("/predict", content=out.read_bytes(), headers={**AUTH, "Content-Type": "application/json"})
    form = {"files": [("frames", (p.name, p.read_bytes(), "image/jpeg")) for p in files],
            "data": {"distance": str(body["goal"]["distance"]), "bearing": str(body["goal"]["bearing"])}}
    b = client.post("/predict", headers=AUTH, **form)
    assert a.status_code == b.status_code == 200 and a.json()["linear"] == b.json()["linear"]
    assert a.json()["request_id"] == body["request_id"]
    # The two printed curl lines, as a user pastes them (this server's URL and token put in), give the same answer.
    curl_lines = [ln.strip() for ln in printed.splitlines() if ln.strip().startswith("curl ")]
    assert len(curl_lines) == 2, printed
    if shutil.which("curl"):  # the curl binary is the user's tool, not a dependency of vanp
        for line in curl_lines:
            line = line.replace("http://127.0.0.1:8000", str(client.base_url).rstrip("/"))
            line = line.replace("curl -s ", f"curl -s -H 'Authorization: Bearer {TEST_TOKEN}' ", 1)
            ran = subprocess.run(line, shell=True, capture_output=True, text=True, timeout=60, cwd=tmp_path)
            assert ran.returncode == 0, (line, ran.stderr)
            assert json.loads(ran.stdout)["linear"] == a.json()["linear"], (line, ran.stdout[:500])
    # Bad arguments: one line, exit 2.
    assert data(["request", "--dataset", str(served_model.data), "--out", str(out), "--step", "100000"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--step must be in" in err[0]


def test_vanp_serve_zenoh_flag_runs_the_node_in_the_same_process(served_model: ServedModel, tmp_path: Path) -> None:
    from tests.fixtures_service import free_port

    env = {"VANP_ZENOH_LISTEN": f"tcp/127.0.0.1:{free_port()}", "VANP_ZENOH_MULTICAST_SCOUTING": "false"}
    server = start_server(served_model.artifact, tmp_path / "server.log", env=env,
                          command=[sys.executable, "-m", "service.cli", "--zenoh"])
    try:
        deadline = time.monotonic() + 30
        while "Zenoh node" not in server.log() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert "serving" in server.log() and "Zenoh node" in server.log(), server.log()[-2000:]
        assert httpx.get(server.url + "/readyz").status_code == 200
    finally:
        rc = stop_server(server)
    assert rc in (0, -15, 143), server.log()[-3000:]
    assert "closed" in server.log()  # the node's session is closed at shutdown (no hang at exit)
