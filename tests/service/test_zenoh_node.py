"""The Zenoh node on real loopback peers (free TCP port, multicast scouting off).

Proves: query answer == HTTP answer == the PyTorch checkpoint's; pub/sub path; streaming
trajectory == full-window policy (≤ 1e-4), sampled at 4 Hz by header stamp and by arrival time;
two interleaved robots keep separate windows; malformed input gets errors and the node lives on;
the watchdog's stop; ROS 2 CDR in -> CDR TwistStamped + Path out (deserialized with rosbags); the node
inside the HTTP process; shutdown does not hang.
"""

from __future__ import annotations

import base64
import json
import queue
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from export.contract import integrate_unicycle, polar_goal
from service import ros2
from service.client import Trajectory, VanpError, ZenohClient
from service.decode import decode_frames
from service.engine import Engine
from service.settings import Settings
from service.zenoh_node import ZenohNode
from service.zenoh_settings import ZenohSettings
from tests.fixtures_service import REPO, TEST_TOKEN, ServedModel, WindowRequest, free_port, window_requests

# Generous: the first test also builds the shared session fixtures (training + export); every wait inside has its own timeout.
pytestmark = pytest.mark.timeout(300)
SETTINGS = Settings(intra_op_threads=1)
ROS_ROBOT, ROS_NS = "rosbot", "robot7"
WATCHDOG_S = 1.2  # long enough that a loaded CI machine's pauses never fire it by accident


@pytest.fixture(scope="module")
def windows(served_model: ServedModel) -> list[WindowRequest]:
    return window_requests(served_model.data, 3)


@pytest.fixture(scope="module")
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture(scope="module")
def node(engine: Engine, endpoint: str) -> Iterator[ZenohNode]:
    # No load shedding here (stream_max_age_s): a loaded CI machine must not turn exact checks into held frames.
    zs = ZenohSettings(listen=[endpoint], multicast_scouting=False, watchdog_s=WATCHDOG_S, ros2={ROS_ROBOT: ROS_NS},
                       stream_max_age_s=60.0)
    n = ZenohNode(engine, zs, SETTINGS).start()
    yield n
    t = time.monotonic()
    n.close()
    assert time.monotonic() - t < 5.0, "closing the node took too long"
    assert not any(th.is_alive() for th in n._threads)


def connect(robot: str, endpoint: str) -> ZenohClient:
    client = ZenohClient(robot, connect=[endpoint])
    client.wait_for_node(10.0)
    # Handshake: a refused goal comes back on the error key once the node routes to this client's
    # subscribers (declared with the trajectory one); without it a loaded machine can lose the first answer.
    client.session.put(client.key("goal"), b"{}")
    assert client.next_error(timeout=10)["source"] == "goal"
    return client


@pytest.fixture
def client(node: ZenohNode, endpoint: str, request: pytest.FixtureRequest) -> Iterator[ZenohClient]:
    # One robot id per test: windows and goals of earlier tests never leak in.
    c = connect(f"r-{request.node.name[5:30].replace('_', '-')}", endpoint)
    yield c
    c.close()


def expected_actions(engine: Engine, jpegs: list[bytes], goal: np.ndarray) -> np.ndarray:
    frames = decode_frames(jpegs, engine.contract)[None]  # (1, τP, H, W, 3)
    return engine.predict(frames, np.asarray(goal, np.float32)[None])[0]  # (τF, 2)


def assert_answer_matches(traj: Trajectory, engine: Engine, actions: np.ndarray, atol: float = 1e-4) -> None:
    vel = engine.velocities(actions)  # (τF, 2)
    np.testing.assert_allclose(traj.linear, vel[:, 0], atol=atol, rtol=0)
    np.testing.assert_allclose(traj.angular, vel[:, 1], atol=atol, rtol=0)
    np.testing.assert_allclose(traj.waypoints, integrate_unicycle(vel, engine.contract.dt), atol=10 * atol, rtol=0)


def strip_timing(answer: dict) -> dict:
    return {k: v for k, v in answer.items() if k != "timing_ms"}


# ---- query and pub/sub --------------------------------------------------------------------------


def test_query_equals_http_and_pytorch(engine: Engine, client: ZenohClient, windows: list[WindowRequest],
                                       served_model: ServedModel, http_server) -> None:
    """The same body over Zenoh and over a real uvicorn server gives the same answer; both equal the checkpoint."""
    import httpx
    import torch

    from training.policy_checkpoint import load_policy

    model, _, _ = load_policy(served_model.checkpoint)
    for w in windows[:2]:
        payload = json.dumps(w.body)
        replies = list(client.session.get(client.key("predict"), payload=payload, timeout=10))
        assert len(replies) == 1 and replies[0].ok is not None
        zen = json.loads(replies[0].ok.payload.to_bytes())
        http = httpx.post(http_server.url + "/predict", json=w.body, timeout=10,
                          headers={"Authorization": f"Bearer {TEST_TOKEN}"}).json()
        assert set(zen) == set(http)
        assert zen["model"] == http["model"] and zen["request_id"] == http["request_id"] == w.body["request_id"]
        assert zen["dt"] == http["dt"] and set(zen["timing_ms"]) == set(http["timing_ms"])
        for key in ("linear", "angular", "waypoints"):
            np.testing.assert_allclose(zen[key], http[key], atol=1e-5, rtol=0)
        frames = decode_frames(w.jpegs, engine.contract)[None]
        with torch.no_grad():
            ref = model(torch.from_numpy(frames), torch.from_numpy(w.goal[None])).numpy()[0]
        assert_answer_matches(Trajectory.from_answer(zen), engine, ref)


def test_observation_pubsub(engine: Engine, client: ZenohClient, windows: list[WindowRequest]) -> None:
    w = windows[1]
    client.publish_observation(w.jpegs, (float(w.goal[0]), float(w.goal[1])), request_id="obs-1")
    traj = client.next_trajectory(timeout=10)
    assert traj.source == "observation" and traj.stale is False and traj.request_id == "obs-1"
    assert traj.robot == client.robot
    assert_answer_matches(traj, engine, expected_actions(engine, w.jpegs, w.goal))


def test_malformed_messages_get_errors_and_node_lives_on(engine: Engine, client: ZenohClient,
                                                         windows: list[WindowRequest]) -> None:
    s = client.session
    cases = {
        b"{not json": "body",
        json.dumps({"frames": ["aGk="] * 5, "goal": {"distance": 1, "bearing": 0}}).encode(): "frames",
        json.dumps({**windows[0].body, "goal": {"distance": -1, "bearing": 0}}).encode(): "goal.distance",
        json.dumps({**windows[0].body, "frames": ["!!"] * 6}).encode(): "frames[0]",
    }
    for payload, field in cases.items():
        (reply,) = list(s.get(client.key("predict"), payload=payload, timeout=10))
        assert reply.ok is None
        err = json.loads(reply.err.payload.to_bytes())
        assert err["field"] == field and err["detail"].startswith(field), err
    with pytest.raises(VanpError, match="frames"):
        client.predict(windows[0].jpegs[:5], (1.0, 0.0))
    # Pub/sub: every malformed message becomes one error message naming its source.
    s.put(client.key("observation"), b"\xff\xfe")
    s.put(client.key("camera"), b"not an image")
    s.put(client.key("camera"), b"\x00\x01\x00\x00\x01")  # a truncated CDR message
    s.put(client.key("goal"), b'{"distance": "far"}')
    s.put(client.key("goal"), json.dumps({"distance": 1.0, "bearing": 9.0}))
    errors = [client.next_error(timeout=10) for _ in range(5)]
    assert sorted(e["source"] for e in errors) == ["camera", "camera", "goal", "goal", "observation"]
    assert all(e["detail"] and e["robot"] == client.robot for e in errors)
    assert any(e["field"] == "goal.bearing" for e in errors)
    # ... and the node still answers.
    traj = client.predict(windows[0].jpegs, (float(windows[0].goal[0]), float(windows[0].goal[1])))
    assert_answer_matches(traj, engine, expected_actions(engine, windows[0].jpegs, windows[0].goal))


# ---- the live stream ------------------------------------------------------------------------------


def send_goal_blocking(client: ZenohClient, distance: float, bearing: float) -> None:
    """Send a goal and return once the node holds it.

    Goal and camera are different keys, so the node's two subscribers may hand their messages over in
    either order; a refused goal sent right after on the same key comes back as an error only once the
    node has processed the real one before it (same subscriber, same queue, in order).
    """
    block = zenoh.CongestionControl.BLOCK
    client.session.put(client.key("goal"), json.dumps({"distance": distance, "bearing": bearing}),
                       encoding=zenoh.Encoding.APPLICATION_JSON, congestion_control=block)
    client.session.put(client.key("goal"), b"{}", congestion_control=block)
    assert client.next_error(timeout=10)["source"] == "goal"


def send_cdr(client: ZenohClient, jpeg: bytes, stamp: float) -> None:
    # BLOCK, not the publisher default DROP: a test's burst of frames (far faster than a camera) must
    # not lose messages in Zenoh's transmission queue, or the window this test checks never fills.
    client.session.put(client.key("camera"), ros2.encode_compressed_image(jpeg, stamp),
                       encoding=zenoh.Encoding.APPLICATION_CDR, congestion_control=zenoh.CongestionControl.BLOCK)


def test_stream_equals_full_window_policy_sampled_by_header_stamp(engine: Engine, client: ZenohClient,
                                                                    windows: list[WindowRequest]) -> None:
    """A 20 Hz CDR stream: only every 5th frame (one per 0.25 s of header time) enters the window."""
    w, other = windows[0], windows[1]
    send_goal_blocking(client, float(w.goal[0]), float(w.goal[1]))
    t0 = 1000.0
    for i in range(26):  # stamps 0.05 s apart; i % 5 == 0 are the window's frames, the rest distractors
        jpeg = w.jpegs[i // 5] if i % 5 == 0 else other.jpegs[i % 6]
        send_cdr(client, jpeg, t0 + 0.05 * i)
    traj = client.next_trajectory(timeout=10)
    assert traj.source == "stream" and traj.stale is False and traj.slot == 5
    assert traj.stamp == pytest.approx(t0 + 1.25)
    assert_answer_matches(traj, engine, expected_actions(engine, w.jpegs, w.goal))
    # Exactly one trajectory per slot: the window became full at slot 5 and no frame opened slot 6.
    with pytest.raises(queue.Empty):
        client.next_trajectory(timeout=0.3)
    # The next slot's frame shifts the window by one.
    send_cdr(client, other.jpegs[0], t0 + 1.5)
    traj = client.next_trajectory(timeout=10)
    assert traj.slot == 6
    assert_answer_matches(traj, engine, expected_actions(engine, [*w.jpegs[1:], other.jpegs[0]], w.goal))


def test_stream_sampled_by_arrival_time(engine: Engine, client: ZenohClient, windows: list[WindowRequest]) -> None:
    """Plain JPEG frames published at 4 Hz: one trajectory once six have arrived, equal to the policy's."""
    w = windows[2]
    send_goal_blocking(client, float(w.goal[0]), float(w.goal[1]))
    start = time.monotonic()
    for i, jpeg in enumerate(w.jpegs):
        time.sleep(max(0.0, start + 0.25 * i - time.monotonic()))
        client.send_frame(jpeg)
    traj = client.next_trajectory(timeout=10)
    assert traj.source == "stream" and traj.slot == 5 and traj.raw["held"] == 0
    assert_answer_matches(traj, engine, expected_actions(engine, w.jpegs, w.goal))


def test_two_robots_interleaved_keep_separate_windows(engine: Engine, node: ZenohNode, endpoint: str,
                                                      windows: list[WindowRequest]) -> None:
    a, b = connect("twin-a", endpoint), connect("twin-b", endpoint)
    try:
        wa, wb = windows[0], windows[1]
        send_goal_blocking(a, float(wa.goal[0]), float(wa.goal[1]))
        send_goal_blocking(b, float(wb.goal[0]), float(wb.goal[1]))
        for i in range(6):  # interleaved, with the same stamps: only the robot id separates them
            send_cdr(a, wa.jpegs[i], 50.0 + 0.25 * i)
            send_cdr(b, wb.jpegs[i], 50.0 + 0.25 * i)
        ta, tb = a.next_trajectory(timeout=10), b.next_trajectory(timeout=10)
        assert ta.robot == "twin-a" and tb.robot == "twin-b"
        ea, eb = expected_actions(engine, wa.jpegs, wa.goal), expected_actions(engine, wb.jpegs, wb.goal)
        assert np.abs(ea - eb).max() > 1e-3  # the two robots' answers must differ to prove anything
        assert_answer_matches(ta, engine, ea)
        assert_answer_matches(tb, engine, eb)
    finally:
        a.close()
        b.close()


def test_watchdog_publishes_stale_stop(engine: Engine, client: ZenohClient, windows: list[WindowRequest]) -> None:
    w = windows[0]
    send_goal_blocking(client, float(w.goal[0]), float(w.goal[1]))
    for i, jpeg in enumerate(w.jpegs):
        send_cdr(client, jpeg, 10.0 + 0.25 * i)
    assert client.next_trajectory(timeout=10).stale is False
    stop = client.next_trajectory(timeout=WATCHDOG_S + 5)
    assert stop.stale is True and stop.source == "stream"
    assert stop.raw["silent_s"] >= WATCHDOG_S  # the node's own measure of the silence
    assert not stop.linear.any() and not stop.angular.any() and not stop.waypoints.any()
    assert len(stop.linear) == engine.contract.actions.horizon
    # Fired once per silence, and the window restarted: the next frames must refill it first.
    with pytest.raises(queue.Empty):
        client.next_trajectory(timeout=WATCHDOG_S * 1.2)
    send_cdr(client, w.jpegs[0], 20.0)
    with pytest.raises(queue.Empty):
        client.next_trajectory(timeout=0.3)


# ---- ROS 2 interop -------------------------------------------------------------------------------


def test_ros2_cdr_in_twist_and_path_out(engine: Engine, node: ZenohNode, endpoint: str,
                                        windows: list[WindowRequest]) -> None:
    """CDR CompressedImage + PointStamped under the bridge namespace -> CDR TwistStamped (the default) and Path."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)  # a different distribution's store than the node's: same wire format
    w = windows[1]
    x, y = (float(v) for v in w.goal[0] * np.array([np.cos(w.goal[1]), np.sin(w.goal[1])]))
    got: dict[str, queue.Queue[bytes]] = {k: queue.Queue() for k in ("cmd_vel", "path", "json", "error")}
    with zenoh.open(_client_config(endpoint)) as s:
        subs = [
            s.declare_subscriber(f"{ROS_NS}/cmd_vel", lambda smp: got["cmd_vel"].put(smp.payload.to_bytes())),
            s.declare_subscriber(f"{ROS_NS}/vanp/path", lambda smp: got["path"].put(smp.payload.to_bytes())),
            s.declare_subscriber(f"vanp/{ROS_ROBOT}/trajectory", lambda smp: got["json"].put(smp.payload.to_bytes())),
            s.declare_subscriber(f"vanp/{ROS_ROBOT}/error", lambda smp: got["error"].put(smp.payload.to_bytes())),
        ]
        block = zenoh.CongestionControl.BLOCK  # a test's burst must not lose frames (see send_cdr)
        goal_key = f"{ROS_NS}/vanp/local_goal"
        # Handshake (see connect()): malformed CDR on the goal key comes back as an error for the robot.
        s.put(goal_key, b"\x00\x01\x00\x00junk", congestion_control=block)
        assert json.loads(got["error"].get(timeout=10))["source"] == "goal"
        s.put(goal_key, ros2.encode_point_stamped(x, y, 7.0), congestion_control=block)
        # The node holds the goal once a malformed one sent after it comes back (see send_goal_blocking):
        # goal and camera are different keys, handed over in either order.
        s.put(goal_key, b"\x00\x01\x00\x00junk", congestion_control=block)
        assert json.loads(got["error"].get(timeout=10))["source"] == "goal"
        for i, jpeg in enumerate(w.jpegs):
            s.put(f"{ROS_NS}/camera/image_raw/compressed", ros2.encode_compressed_image(jpeg, 7.0 + 0.25 * i),
                  congestion_control=block)
        cmd = ts.deserialize_cdr(got["cmd_vel"].get(timeout=10), "geometry_msgs/msg/TwistStamped")
        twist = cmd.twist
        path = ts.deserialize_cdr(got["path"].get(timeout=10), "nav_msgs/msg/Path")
        answer = json.loads(got["json"].get(timeout=10))
        # The goal round trip: (x, y) in the robot frame -> the same polar goal the JSON path uses.
        goal = polar_goal(np.zeros(3), np.array([x, y]))
        np.testing.assert_allclose(goal, w.goal, atol=1e-5)
        actions = expected_actions(engine, w.jpegs, goal)
        vel = engine.velocities(actions)
        assert twist.linear.x == pytest.approx(float(vel[0, 0]), abs=1e-4)
        assert twist.angular.z == pytest.approx(float(vel[0, 1]), abs=1e-4)
        assert path.header.frame_id == "base_link" and cmd.header.frame_id == "base_link"
        assert (cmd.header.stamp.sec, cmd.header.stamp.nanosec) == (8, 250_000_000)  # the newest frame's stamp
        assert path.header.stamp.sec == 8 and path.header.stamp.nanosec == 250_000_000  # the newest frame's stamp
        wp = integrate_unicycle(vel, engine.contract.dt)
        assert len(path.poses) == len(wp)
        xy = np.array([[p.pose.position.x, p.pose.position.y] for p in path.poses])
        yaw = np.array([2 * np.arctan2(p.pose.orientation.z, p.pose.orientation.w) for p in path.poses])
        np.testing.assert_allclose(xy, wp[:, :2], atol=1e-3)
        np.testing.assert_allclose(np.angle(np.exp(1j * (yaw - wp[:, 2]))), 0.0, atol=1e-3)
        assert answer["source"] == "stream" and answer["robot"] == ROS_ROBOT
        # Silence: the watchdog's zero Twist and an empty Path.
        stop = ts.deserialize_cdr(got["cmd_vel"].get(timeout=WATCHDOG_S + 5), "geometry_msgs/msg/TwistStamped").twist
        assert stop.linear.x == 0.0 and stop.angular.z == 0.0
        assert len(ts.deserialize_cdr(got["path"].get(timeout=5), "nav_msgs/msg/Path").poses) == 0
        for sub in subs:
            sub.undeclare()


def _client_config(endpoint: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return conf


# ---- in the HTTP process, and shutdown --------------------------------------------------------------


def test_node_inside_http_process_shares_the_engine(engine: Engine, windows: list[WindowRequest]) -> None:
    """``vanp-serve --zenoh``: the app's ready hook starts the node with the app's engine and closes it on exit."""
    from fastapi.testclient import TestClient

    from service.http import create_app
    from service.zenoh_node import start_in_process

    ep = f"tcp/127.0.0.1:{free_port()}"
    handles: list[ZenohNode] = []

    def hook(eng: Engine, settings: Settings) -> ZenohNode:
        handles.append(start_in_process(eng, settings, ZenohSettings(listen=[ep], multicast_scouting=False)))
        return handles[-1]

    app = create_app(SETTINGS, engine, on_ready=[hook])
    w = windows[2]
    with TestClient(app) as http:
        deadline = time.monotonic() + 20
        while http.get("/readyz").status_code != 200 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert handles and handles[0].engine is engine  # one model in memory
        http_answer = http.post("/predict", json=w.body).json()
        with ZenohClient("inproc", connect=[ep]) as z:
            z.wait_for_node(10)
            (reply,) = list(z.session.get(z.key("predict"), payload=json.dumps(w.body), timeout=10))
            zen = json.loads(reply.ok.payload.to_bytes())
        assert strip_timing(zen).keys() == strip_timing(http_answer).keys()
        np.testing.assert_allclose(zen["linear"], http_answer["linear"], atol=1e-5)
    assert handles[0]._closed and not any(t.is_alive() for t in handles[0]._threads)


def test_interpreter_exits_after_close(served_model: ServedModel, tmp_path: Path) -> None:
    """A process that used the node (callbacks, queries, streams) exits promptly after close()."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    body = tmp_path / "body.json"
    w = window_requests(served_model.data, 1)[0]
    body.write_text(json.dumps(w.body))
    script = textwrap.dedent(f"""
        import json, sys
        from service.engine import Engine
        from service.zenoh_node import ZenohNode
        from service.zenoh_settings import ZenohSettings
        from service.client import ZenohClient
        node = ZenohNode(Engine.load({str(served_model.artifact)!r}),
                         ZenohSettings(listen=[{ep!r}], multicast_scouting=False)).start()
        c = ZenohClient("exit", connect=[{ep!r}])
        c.wait_for_node(10)
        body = json.loads(open({str(body)!r}).read())
        frames = [__import__("base64").b64decode(f) for f in body["frames"]]
        c.predict(frames, (1.0, 0.0))
        c.send_goal(1.0, 0.0)
        for f in frames:
            c.send_frame(f)
        c.close()
        node.close()
        print("closed", flush=True)
    """)
    t = time.monotonic()
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, timeout=45)
    assert proc.returncode == 0, proc.stderr.decode()[-2000:]
    assert b"closed" in proc.stdout
    assert time.monotonic() - t < 40


def test_service_modules_import_without_torch() -> None:
    code = ("import sys; import service.zenoh_node, service.zenoh_cli, service.client, service.stream, service.ros2;"
            "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'training', 'torchvision')];"
            "print(bad); sys.exit(1 if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, timeout=60)
    assert proc.returncode == 0, proc.stdout.decode() + proc.stderr.decode()


def test_base64_body_helper_round_trips(windows: list[WindowRequest]) -> None:
    from service.client import predict_body

    body = predict_body(windows[0].jpegs, (1.5, -0.25), "x")
    assert [base64.b64decode(f) for f in body["frames"]] == windows[0].jpegs
    assert body["goal"] == {"distance": 1.5, "bearing": -0.25} and body["request_id"] == "x"


def test_liveliness_token_and_health_announce_the_node(node: ZenohNode, client: ZenohClient) -> None:
    tokens = [str(r.ok.key_expr) for r in client.session.liveliness().get("vanp/_nodes/*", timeout=5) if r.ok]
    assert f"vanp/_nodes/{node.zid}" in tokens
    health = client.wait_for_node(5)
    assert health["ready"] is True and health["node"] == node.zid and health["streaming"] is True
    assert health["model"] == node.engine.model_info.to_dict()


def test_overload_sheds_frames_that_waited_too_long(engine: Engine, windows: list[WindowRequest]) -> None:
    """A frame older than stream_max_age_s when the worker reaches it is dropped (counted), never answered late."""
    from service.stream_worker import Raw as _Raw
    from service.zenoh_workers import CAMERA, GOAL

    node = ZenohNode(engine, ZenohSettings(stream_max_age_s=0.5), SETTINGS)  # not started: no session needed
    now, wall = time.monotonic(), time.time()
    goal = _Raw(GOAL, "busy", json.dumps({"distance": 2.0, "bearing": 0.0}).encode(), now - 5, wall - 5)
    old = [_Raw(CAMERA, "busy", j, now - 2.0, wall - 2.0) for j in windows[0].jpegs]
    node.stream_step([goal, *old])
    assert node.stats["frames_late"] == 6 and node.stats["frames_taken"] == 0
    assert node.processor.windows["busy"].goal is not None  # goals are never shed
    fresh = [_Raw(CAMERA, "busy", j, time.monotonic(), time.time()) for j in windows[0].jpegs]
    node.stream_step(fresh)
    assert node.stats["frames_taken"] == 1  # arrival times within one slot: only the first opens it
