"""A model that takes the robot's odometry velocity (contract version 3, ``io.velocity_name``), on every path.

The default model takes one (docs/api.md, "The robot's velocity"): the robot sends τP [v, ω] pairs, oldest first,
with each request (HTTP JSON and multipart, Zenoh queries, OIP tensors) and with each goal message of the live
stream. These tests use the export room's ``tiny_velocity_artifact`` through real uvicorn and Zenoh processes.
"""

from __future__ import annotations

import base64
import contextlib
import json
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from export.contract import BASE_CONTRACT_VERSION, Contract, ContractError, window_velocity
from tests.fixtures_service import start_server, stop_server, window_requests

# The drive test renders with MuJoCo's EGL context, and the velocity fixture trains (AdamW imports torch._dynamo): a
# process importing torch._dynamo after an EGL context segfaults, so it is imported first (as tests/training/test_drive.py).
with contextlib.suppress(ImportError):
    import torch._dynamo  # noqa: F401


def _engine(artifact: Path) -> Any:
    from service.engine import Engine
    from service.settings import Settings

    return Engine.load(artifact, Settings(intra_op_threads=1, warmup=False))


def _frames(body: dict[str, Any], contract: Contract) -> np.ndarray:
    from service.decode import decode_image

    spec = contract.input
    return np.stack([decode_image(base64.b64decode(f), spec.height, spec.width, field="frames") for f in body["frames"]])


def test_the_contract_names_the_velocity_input_only_in_version_3() -> None:
    plain = Contract()
    assert not plain.takes_velocity and plain.version == BASE_CONTRACT_VERSION
    assert "velocity_name" not in plain.to_dict()["io"]  # a version-2 reader still reads every other model
    vel = plain.with_velocity()
    assert vel.takes_velocity and vel.version == 3 and Contract.from_metadata(vel.to_metadata()) == vel
    forged = vel.to_dict()
    forged["version"] = 2
    with pytest.raises(ContractError, match="velocity_name needs contract version 3"):
        Contract.from_dict(forged)


def test_window_velocity_pads_the_rows_before_the_run_began() -> None:
    """τP+1 poses: every row has its predecessor; fewer: the run's first pose is at rest, earlier rows are 0."""
    poses = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.3, 0.0, 0.0], [0.6, 0.0, 0.0]])
    np.testing.assert_allclose(window_velocity(poses, 3, 0.25), [[0.4, 0], [0.8, 0], [1.2, 0]], atol=1e-12)
    np.testing.assert_allclose(window_velocity(poses[:2], 3, 0.25), [[0, 0], [0, 0], [0.4, 0]], atol=1e-12)
    with pytest.raises(ValueError, match="1 to 4 poses"):
        window_velocity(np.zeros((5, 3)), 3, 0.25)


def test_the_exported_graphs_take_the_velocity_and_answer_with_it(tiny_velocity_artifact: Path) -> None:
    """policy.onnx and head.onnx have the third input; the export's checks (vs PyTorch, streaming) passed on
    windows with their real odometry; the answer changes with the velocity; the engine refuses a call without."""
    engine = _engine(tiny_velocity_artifact)
    c = engine.contract
    assert c.version == 3 and c.io.velocity_name == "velocity"
    assert {i.name for i in engine.policy.get_inputs()} == {"frames", "goal", "velocity"}
    assert {i.name for i in engine.head_session.get_inputs()} == {"embeddings", "goal", "velocity"}
    report = json.loads((tiny_velocity_artifact / "report.json").read_text())
    assert report["passed"] and any("streaming" in ch["name"] for ch in report["checks"])
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, (2, *c.frames_shape), dtype=np.uint8)
    goal = np.array([[4.0, 0.2], [4.0, 0.2]], np.float32)
    moving = np.stack([np.zeros((6, 2)), np.tile([[0.8, 0.4]], (6, 1))]).astype(np.float32)  # at rest / turning
    out = engine.predict(frames[[0, 0]], goal, moving)
    assert float(np.abs(out[0] - out[1]).max()) > 1e-4
    emb = engine.encode(frames[0])[None]  # (1, τP, E)
    np.testing.assert_allclose(engine.decode(emb, goal[:1], moving[1:]), out[1:], atol=1e-5)
    with pytest.raises(ValueError, match="velocity is required"):
        engine.predict(frames, goal)
    with pytest.raises(ValueError, match=r"velocity must be \(2, 6, 2\)"):
        engine.predict(frames, goal, np.zeros((2, 5, 2), np.float32))


@pytest.fixture(scope="module")
def velocity_server(tiny_velocity_artifact: Path, tmp_path_factory: pytest.TempPathFactory) -> Any:
    server = start_server(tiny_velocity_artifact, tmp_path_factory.mktemp("velocity-http") / "server.log",
                          env={"VANP_INTRA_OP_THREADS": "1", "VANP_BATCH_AUTOTUNE": "false"})
    yield server
    stop_server(server)


def test_http_json_multipart_and_oip_carry_the_velocity(velocity_server: Any, tiny_velocity_artifact: Path,
                                                        tiny_artifact_data: Path) -> None:
    """The answer equals the engine's on the same inputs for JSON, multipart and OIP; a request without the
    velocity, or with the wrong number of pairs, is a 4xx naming the field."""
    url = velocity_server.url
    engine = _engine(tiny_velocity_artifact)
    c = engine.contract
    req = window_requests(tiny_artifact_data, 1)[0]
    body = req.body
    assert "velocity" in body  # vanp-data request writes the window's odometry
    velocity = np.asarray(body["velocity"], np.float32)
    want = engine.velocities(engine.predict(_frames(body, c)[None], np.asarray(
        [[body["goal"]["distance"], body["goal"]["bearing"]]], np.float32), velocity[None]))[0]  # (τF, 2)

    r = httpx.post(url + "/predict", json=body, timeout=30)
    assert r.status_code == 200, r.text
    np.testing.assert_allclose(np.stack([r.json()["linear"], r.json()["angular"]], -1), want, atol=1e-5)
    files = [("frames", (f"f{i}.jpg", base64.b64decode(f), "image/jpeg")) for i, f in enumerate(body["frames"])]
    form = {"distance": str(body["goal"]["distance"]), "bearing": str(body["goal"]["bearing"]),
            "velocity": json.dumps(body["velocity"])}
    r = httpx.post(url + "/predict", files=files, data=form, timeout=30)
    assert r.status_code == 200, r.text
    np.testing.assert_allclose(np.stack([r.json()["linear"], r.json()["angular"]], -1), want, atol=1e-5)

    for bad, field in ((None, "velocity"), (body["velocity"][:5], "velocity"), ([[0.1, "x"]] * 6, "velocity"),
                       ([[0.1, 0.0, 0.0]] + body["velocity"][1:], "velocity[0]")):
        b = {k: v for k, v in body.items() if k != "velocity"}
        if bad is not None:
            b["velocity"] = bad
        r = httpx.post(url + "/predict", json=b, timeout=30)
        assert r.status_code == 422 and r.json()["field"].startswith(field), (bad, r.text)
    r = httpx.post(url + "/predict", files=files, data={**form, "velocity": "[[1, 2]"}, timeout=30)
    assert r.status_code == 422 and r.json()["field"] == "velocity", r.text

    frames = _frames(body, c)[None]
    goal = np.asarray([[body["goal"]["distance"], body["goal"]["bearing"]]], np.float32)
    inputs = [{"name": "frames", "datatype": "UINT8", "shape": list(frames.shape), "data": frames.ravel().tolist()},
              {"name": "goal", "datatype": "FP32", "shape": [1, 2], "data": goal.ravel().tolist()}]
    vel_tensor = {"name": "velocity", "datatype": "FP32", "shape": [1, 6, 2], "data": velocity.ravel().tolist()}
    r = httpx.post(url + "/v2/models/vanp/infer", json={"inputs": [*inputs, vel_tensor]}, timeout=30)
    assert r.status_code == 200, r.text
    out = {o["name"]: np.asarray(o["data"], np.float32).reshape(o["shape"]) for o in r.json()["outputs"]}
    np.testing.assert_allclose(out["velocities"][0], want, atol=1e-5)
    r = httpx.post(url + "/v2/models/vanp/infer", json={"inputs": inputs}, timeout=30)
    assert r.status_code == 400 and "velocity" in r.json()["error"], r.text


def test_a_model_without_the_input_ignores_a_velocity_sent_anyway(tiny_artifact_data: Path) -> None:
    """Robots may always send their odometry: a version-2 model answers exactly as without it."""
    from service.decode import parse_predict_json
    from tests.fixtures_export import COMMITTED_TINY

    engine = _engine(COMMITTED_TINY)
    body = window_requests(tiny_artifact_data, 1)[0].body
    with_vel = parse_predict_json(body, engine.contract)
    without = parse_predict_json({k: v for k, v in body.items() if k != "velocity"}, engine.contract)
    assert with_vel.velocity is None and without.velocity is None
    np.testing.assert_array_equal(engine.predict(with_vel.frames[None], with_vel.goal[None]),
                                  engine.predict(without.frames[None], without.goal[None]))


def test_a_velocity_model_drives_alike_through_zenoh_http_and_in_process(tiny_velocity_artifact: Path,
                                                                           tmp_path: Path) -> None:
    """Lockstep over the live Zenoh stream (the velocity sent with each slot's goal) and over HTTP: the same commands
    within 1e-4 over 40 ticks (in process: its first answers). A goal message without the velocity is refused naming the
    field; predict and goal queries carry it."""
    pytest.importorskip("zenoh")
    from service.client import HttpClient, VanpError, ZenohClient
    from training.evaluation.drive.goals import expert_reference
    from training.evaluation.drive.harness import DriveConfig, drive
    from training.evaluation.drive.transports import (
        HttpDriver,
        InprocDriver,
        ZenohDriver,
        read_contract,
        start_http_server,
        start_zenoh_node,
    )

    contract = read_contract(tiny_velocity_artifact)
    node = start_zenoh_node(tiny_velocity_artifact, tmp_path / "zenoh.log")
    try:
        http = start_http_server(tiny_velocity_artifact, tmp_path / "http.log")
        try:
            ref = expert_reference(900001, 20.0)
            cfg = DriveConfig(seconds=11.5)  # 46 slots: 41 answered once the 6-slot window is full
            runs = {}
            for name, make in (("zenoh", lambda: ZenohDriver(node.address, contract, timeout_s=20.0)),
                               ("http", lambda: HttpDriver(http.address, contract)),
                               ("inproc", lambda: InprocDriver(tiny_velocity_artifact))):
                d = make()
                try:
                    runs[name] = drive(900001, d, ref, cfg)
                finally:
                    d.close()
            z = runs["zenoh"]
            assert z.missed == 0 and z.stale == 0 and len(z.commands) >= 40
            cmds = {k: np.asarray([x[1:] for x in r.commands]) for k, r in runs.items()}
            np.testing.assert_allclose(cmds["http"], cmds["zenoh"], atol=1e-4)
            # In process the plan is not rounded to the answer's 6 decimals, so its path drifts from the others' in
            # closed loop; its first answers, before any drift, agree.
            np.testing.assert_allclose(cmds["inproc"][:6], cmds["zenoh"][:6], atol=1e-4)
            assert np.abs(cmds["zenoh"][:, 0]).max() > 0.05  # the robot moved: velocities were not all zero

            with ZenohClient("no-velocity", connect=[node.address], mode="client") as client:
                client.send_goal(3.0, 0.1)
                err = client.next_error(timeout=20.0)
                # The query paths, as a robot's client calls them: a predict query with the velocity answers as
                # HTTP does, one without is refused naming it; a goal query with the velocity is acknowledged.
                jpegs = [jpeg for _, jpeg, _ in z.observations[:6]]
                vel = [[0.0, 0.0], [0.3, 0.1], [0.5, 0.1], [0.6, 0.0], [0.6, -0.1], [0.6, 0.0]]
                by_query = client.predict(jpegs, (3.0, 0.1), velocity=vel)
                with HttpClient(http.address) as hc:
                    by_http = hc.predict(jpegs, (3.0, 0.1), velocity=vel)
                np.testing.assert_allclose(by_query.linear, by_http.linear, atol=1e-6)
                with pytest.raises(VanpError) as refused:
                    client.predict(jpegs, (3.0, 0.1))
                assert refused.value.field == "velocity"
                ack = client.set_goal(3.0, 0.1, velocity=vel)
            assert err["field"] == "goal.velocity" and "velocity" in err["detail"], err
            assert ack["goal"]["distance"] == 3.0 and abs(ack["goal"]["bearing"] - 0.1) < 1e-6  # float32 goal
        finally:
            http.stop()
    finally:
        node.stop()


def test_int8_keeps_the_velocity_inputs_first_layer_in_float(tiny_velocity_artifact: Path, tiny_artifact_data: Path,
                                                             tmp_path: Path) -> None:
    """The odometry's first layer is not quantized (``export.quantize.input_layers``): its weights reach it without a
    DequantizeLinear, while the frames' convolutions are int8. (Quantized, it took the default model's int8 check
    from 0.097 to 0.16 max abs on x86-64-avx512-vnni: docs/edge.md.)"""
    import onnx

    from export.checks import load_windows
    from export.quantize import input_layers, to_int8_static

    engine = _engine(tiny_velocity_artifact)
    contract = engine.contract
    calib = load_windows(tiny_artifact_data, contract, "train", 8)
    assert calib.velocity is not None and calib.velocity.shape == (len(calib), 6, 2)
    src = tiny_velocity_artifact / "policy.onnx"
    first = input_layers(onnx.load(str(src)), "velocity")
    assert first  # the velocity MLP's first linear layer
    out = to_int8_static(src, tmp_path / "policy.int8.onnx", calib, contract, tmp_path)
    g = onnx.load(str(out)).graph
    dequantized = {o for n in g.node if n.op_type == "DequantizeLinear" for o in n.output}
    by_name = {n.name: n for n in g.node}
    assert all(name in by_name and not set(by_name[name].input) & dequantized for name in first)
    assert any(n.op_type == "Conv" and set(n.input) & dequantized for n in g.node)  # the rest is int8


def test_vanp_data_request_writes_the_velocity_training_computes(tiny_artifact_data: Path) -> None:
    """The request file's ``velocity`` is the window's own (``WindowIndex.attach_velocity``, in m/s and rad/s), to
    its 6 written decimals, at a window whose history starts at the trajectory's first frame and at a later one."""
    from export.contract import ActionSpec, denormalize_actions
    from training.dataset.format import Dataset
    from training.dataset.request import build_request
    from training.dataset.windows import WindowConfig, WindowIndex

    ds = Dataset.open(tiny_artifact_data)
    tid = ds.ids[0]
    spec = ActionSpec(action_min=tuple(ds.manifest.action_min), action_max=tuple(ds.manifest.action_max))
    index = WindowIndex(ds, "all", WindowConfig(n_past=6, n_future=20, curate=False), spec)
    index.attach_velocity()
    for step in (5, 11):
        body, _ = build_request(tiny_artifact_data, split="all", trajectory=tid, step=step)
        center = index.cache.offsets[tid] + step
        row = int(np.flatnonzero(index.centers == center)[0])
        want = denormalize_actions(index.batch(np.array([row]), images=False)["velocity"][0], spec)  # (τP, 2)
        np.testing.assert_allclose(np.asarray(body["velocity"]), want, atol=2e-6)
        assert np.abs(want).max() > 0.05  # real motion, not the zeros of a robot at rest


def test_a_ros2_goal_message_is_refused_by_a_velocity_model_naming_the_field(tiny_velocity_artifact: Path,
                                                                             tiny_artifact: Path) -> None:
    """A ``geometry_msgs`` goal carries no velocity: the live stream of a velocity model refuses it (the bridge's
    goal reply names ``goal.velocity``); a model without the input takes the same message."""
    import time

    from service import ros2
    from service.errors import InputError
    from service.settings import Settings
    from service.stream_worker import Raw, StreamWorker
    from service.zenoh_settings import ZenohSettings
    from service.zenoh_workers import GOAL

    zs = ZenohSettings()
    payload = ros2.encode_point_stamped(2.0, 0.5, stamp=1.0, frame_id=zs.ros2_frame_id)

    def parse(artifact: Path) -> Any:
        worker = StreamWorker(_engine(artifact), zs, Settings(), publisher=None, stats={}, mappings={})  # type: ignore[arg-type]
        return worker.parse(Raw(GOAL, "r1", payload, time.monotonic(), time.time(), ros2=True))

    with pytest.raises(InputError) as refused:
        parse(tiny_velocity_artifact)
    assert refused.value.field == "goal.velocity" and "velocity" in str(refused.value)
    taken = parse(tiny_artifact)
    assert taken.velocity is None
    np.testing.assert_allclose(taken.goal, [np.hypot(2.0, 0.5), np.arctan2(0.5, 2.0)], rtol=1e-6)
