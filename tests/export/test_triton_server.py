"""A real tritonserver serving the model repository of the committed tiny artifact, called with tritonclient.

One server per module (the ``nvidia-pytriton`` wheel's binary, see ``tests/export/tritonserver.py``),
bound to 127.0.0.1, killed with its python-backend stubs at the end. The tensor model is served
through its python-backend flavour (``--backend python``: that binary has no onnxruntime backend);
``NAME_raw`` is the same model.py a stock Triton runs. Every answer is compared with vanp's own
engine (``service.engine.Engine``) on the same artifact and, for raw frames, with vanp-serve's own
decoding (``service.decode.decode_frames``), to 1e-4, over HTTP and over gRPC.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from export.contract import crop_resize
from export.triton import RepositoryOptions, write_model_repository
from tests.artifacts.regenerate import expected_inputs
from tests.export.tritonserver import TritonServer, TritonUnavailableError, tritonserver

httpclient = pytest.importorskip("tritonclient.http")
grpcclient = pytest.importorskip("tritonclient.grpc")
from tritonclient.utils import InferenceServerException  # noqa: E402

TOL = 1e-4
pytestmark = pytest.mark.timeout(180)


#: The velocity model's name in the same repository (tests/fixtures_export.py's ``tiny_velocity_artifact``).
VEL = "vanpvel"


@pytest.fixture(scope="module")
def server(committed_tiny_artifact: Path, request: pytest.FixtureRequest,
           tmp_path_factory: pytest.TempPathFactory) -> Iterator[TritonServer]:
    work = tmp_path_factory.mktemp("tritonserver")
    write_model_repository(committed_tiny_artifact, work / "repo", RepositoryOptions(backend="python"))
    try:  # the model that also takes the robot's velocity (it needs torch to train; torch-free installs go without)
        velocity_artifact = request.getfixturevalue("tiny_velocity_artifact")
    except pytest.skip.Exception:
        velocity_artifact = None
    if velocity_artifact is not None:
        write_model_repository(velocity_artifact, work / "repo-vel", RepositoryOptions(backend="python", name=VEL))
        for model in (VEL, VEL + "_raw"):
            (work / "repo-vel" / model).rename(work / "repo" / model)
    try:
        with tritonserver(work / "repo", work) as srv:
            yield srv
    except TritonUnavailableError as exc:
        pytest.skip(str(exc))


@pytest.fixture(scope="module")
def engine(committed_tiny_artifact: Path):
    from service.engine import Engine

    return Engine.load(committed_tiny_artifact)


def _reference(engine, frames: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    actions = engine.predict(frames, goal)
    return actions, engine.velocities(actions)


def _infer(client_mod, url: str, model: str, tensors: dict[str, np.ndarray], datatypes: dict[str, str]):
    """One request with ``client_mod`` (tritonclient.http or .grpc); returns the InferResult."""
    client = client_mod.InferenceServerClient(url)
    try:
        inputs = []
        for name, value in tensors.items():
            t = client_mod.InferInput(name, list(value.shape), datatypes[name])
            t.set_data_from_numpy(value)
            inputs.append(t)
        outputs = [client_mod.InferRequestedOutput(n) for n in ("actions", "velocities")]
        return client.infer(model, inputs, outputs=outputs)
    finally:
        client.close()


CLIENTS = pytest.mark.parametrize("proto", ["http", "grpc"])


def _client(proto: str, server: TritonServer):
    return (httpclient, server.http_url) if proto == "http" else (grpcclient, server.grpc_url)


def _encode(frame: np.ndarray, fmt: str) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format=fmt, **({"quality": 90} if fmt == "JPEG" else {}))
    return buf.getvalue()


def _camera_frames(batch: int, height: int = 240, width: int = 320) -> np.ndarray:
    """(B, τP, h, w, 3) uint8 frames of another size and aspect than the model's, smooth enough for JPEG."""
    b, t, y, x, c = np.meshgrid(np.arange(batch), np.arange(6), np.arange(height), np.arange(width), np.arange(3), indexing="ij")
    img = 127 + 100 * np.sin(x / 17.0 + t * 0.7 + c) * np.cos(y / 23.0 - b)
    return np.clip(img, 0, 255).astype(np.uint8)


@CLIENTS
def test_tensor_model_answers_as_vanps_engine(proto: str, server: TritonServer, engine) -> None:
    frames, goal = expected_inputs(batch=3)
    mod, url = _client(proto, server)
    res = _infer(mod, url, "vanp", {"frames": frames, "goal": goal}, {"frames": "UINT8", "goal": "FP32"})
    actions, vel = _reference(engine, frames, goal)
    assert res.as_numpy("actions").shape == (3, 20, 2)
    assert np.max(np.abs(res.as_numpy("actions") - actions)) <= TOL
    assert np.max(np.abs(res.as_numpy("velocities") - vel)) <= TOL


@CLIENTS
def test_raw_model_decodes_jpeg_and_png_as_vanp_serve(proto: str, server: TritonServer, engine) -> None:
    from service.decode import decode_frames

    raw = _camera_frames(batch=2)
    goal = np.array([[4.0, 0.3], [12.0, -2.0]], np.float32)
    mod, url = _client(proto, server)
    for fmt in ("PNG", "JPEG"):
        files = [[_encode(raw[b, t], fmt) for t in range(6)] for b in range(2)]
        images = np.array(files, dtype=np.object_)  # (B, τP) encoded files
        res = _infer(mod, url, "vanp_raw", {"images": images, "goal": goal}, {"images": "BYTES", "goal": "FP32"})
        decoded = np.stack([decode_frames(files[b], engine.contract) for b in range(2)])  # vanp-serve's path
        _, vel = _reference(engine, decoded, goal)
        assert np.max(np.abs(res.as_numpy("velocities") - vel)) <= TOL, fmt


@CLIENTS
def test_raw_model_takes_uint8_frames_of_any_size(proto: str, server: TritonServer, engine) -> None:
    raw = _camera_frames(batch=2, height=120, width=200)
    grey = raw[..., :1].copy()  # (B, τP, h, w, 1): grey frames are made RGB as vanp does
    goal = np.array([[3.0, 0.0], [7.0, 1.0]], np.float32)
    mod, url = _client(proto, server)
    for sent in (raw, grey):
        res = _infer(mod, url, "vanp_raw", {"frames": sent, "goal": goal}, {"frames": "UINT8", "goal": "FP32"})
        ref = np.stack([[crop_resize(sent[b, t], 98, 126) for t in range(6)] for b in range(2)])
        _, vel = _reference(engine, ref, goal)
        assert np.max(np.abs(res.as_numpy("velocities") - vel)) <= TOL
    # Frames already in the model's geometry pass through unchanged: the tensor model's answer.
    frames, goal = expected_inputs()
    res = _infer(mod, url, "vanp_raw", {"frames": frames, "goal": goal}, {"frames": "UINT8", "goal": "FP32"})
    assert np.max(np.abs(res.as_numpy("velocities") - _reference(engine, frames, goal)[1])) <= TOL


@CLIENTS
def test_bad_requests_are_refused_naming_the_field(proto: str, server: TritonServer) -> None:
    mod, url = _client(proto, server)
    goal = np.array([[4.0, 0.3]], np.float32)
    good = _encode(_camera_frames(1, 60, 80)[0, 0], "PNG")
    corrupt = np.array([[good, good, b"not an image", good, good, good]], dtype=np.object_)
    with pytest.raises(InferenceServerException, match=r"images\[0\]\[2\]: not a decodable image"):
        _infer(mod, url, "vanp_raw", {"images": corrupt, "goal": goal}, {"images": "BYTES", "goal": "FP32"})
    frames = _camera_frames(1, 60, 80)
    with pytest.raises(InferenceServerException, match=r"goal\[0\]: distance must be in \[0, 50"):
        far = np.array([[500.0, 0.0]], np.float32)
        _infer(mod, url, "vanp_raw", {"frames": frames, "goal": far}, {"frames": "UINT8", "goal": "FP32"})
    with pytest.raises(InferenceServerException, match="exactly one of images"):
        _infer(mod, url, "vanp_raw", {"goal": goal}, {"goal": "FP32"})
    with pytest.raises(InferenceServerException, match=r"frames\[0\]\[0\]"):  # 2 channels: not grey, RGB or RGBA
        two = np.zeros((1, 6, 10, 10, 2), np.uint8)
        _infer(mod, url, "vanp_raw", {"frames": two, "goal": goal}, {"frames": "UINT8", "goal": "FP32"})
    # The server still answers afterwards.
    frames, goal = expected_inputs(batch=1)
    assert _infer(mod, url, "vanp", {"frames": frames, "goal": goal}, {"frames": "UINT8", "goal": "FP32"}).as_numpy("velocities").shape == (1, 20, 2)


@CLIENTS
def test_a_velocity_model_takes_the_velocity_tensor_on_both_models(proto: str, server: TritonServer,
                                                                   tiny_velocity_artifact: Path) -> None:
    """The tensor and raw models of a velocity artifact answer as vanp's engine with the odometry given, and the raw
    model refuses a request without it, naming the input."""
    from service.engine import Engine

    vel_engine = Engine.load(tiny_velocity_artifact)
    frames, goal = expected_inputs(batch=2)
    velocity = np.stack([np.zeros((6, 2)), np.tile([[0.8, 0.3]], (6, 1))]).astype(np.float32)  # (B, τP, 2)
    want = vel_engine.velocities(vel_engine.predict(frames, goal, velocity))
    mod, url = _client(proto, server)
    types = {"frames": "UINT8", "goal": "FP32", "velocity": "FP32"}
    for model in (VEL, VEL + "_raw"):
        res = _infer(mod, url, model, {"frames": frames, "goal": goal, "velocity": velocity}, types)
        assert np.max(np.abs(res.as_numpy("velocities") - want)) <= TOL, model
    with pytest.raises(InferenceServerException, match="velocity"):
        _infer(mod, url, VEL + "_raw", {"frames": frames, "goal": goal}, types)


def test_concurrent_requests_are_batched_and_answered_each(server: TritonServer, engine) -> None:
    """Concurrent requests (the dynamic batcher may merge them into one execute) each get their own answer."""
    client = httpclient.InferenceServerClient(server.http_url, concurrency=8)
    try:
        frames, goal = expected_inputs(batch=8)
        pending = []
        for b in range(8):
            inputs = [httpclient.InferInput("frames", [1, 6, 98, 126, 3], "UINT8"), httpclient.InferInput("goal", [1, 2], "FP32")]
            inputs[0].set_data_from_numpy(frames[b : b + 1])
            inputs[1].set_data_from_numpy(goal[b : b + 1])
            pending.append(client.async_infer("vanp", inputs))
        got = np.concatenate([p.get_result().as_numpy("velocities") for p in pending])
    finally:
        client.close()
    assert np.max(np.abs(got - _reference(engine, frames, goal)[1])) <= TOL


def test_served_config_carries_the_contract(server: TritonServer, engine) -> None:
    from export.contract import Contract

    client = grpcclient.InferenceServerClient(server.grpc_url)
    try:
        for model in ("vanp", "vanp_raw"):
            cfg = client.get_model_config(model).config  # Triton's own ModelConfig message
            assert Contract.from_metadata({k: v.string_value for k, v in cfg.parameters.items()}) == engine.contract
            assert cfg.max_batch_size == 8 and cfg.dynamic_batching.max_queue_delay_microseconds == 2000
        meta = client.get_model_metadata("vanp_raw")
        assert [i.name for i in meta.inputs] == ["images", "frames", "goal"]
    finally:
        client.close()
