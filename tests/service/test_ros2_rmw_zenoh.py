"""The node with ROS 2 robots on real Zenoh peers (loopback, multicast scouting off), no bridge and no ROS.

rmw_zenoh transport: a "robot" session publishes CDR CompressedImage / raw Image frames and
PoseStamped / PointStamped goals under rmw_zenoh's typed keys with attachments, as rmw_zenoh_cpp
would; it subscribes to the exact typed keys an rmw_zenoh subscription of TwistStamped and Path would
declare and gets the node's answers with attachments; the node's liveliness tokens are in the
``@ros2_lv`` graph. Bridge transport: raw Image frames on an untyped ``.../image_raw`` key and the
``Twist`` cmd_vel type. Trajectories equal the policy on the same pixels (≤ 1e-4).
"""

from __future__ import annotations

import io
import json
import queue
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import zenoh
from PIL import Image

from export.contract import crop_resize, polar_goal
from service import rmw_zenoh, ros2
from service.engine import Engine
from service.settings import Settings
from service.zenoh_node import ZenohNode
from service.zenoh_settings import ZenohSettings
from tests.fixtures_service import ServedModel, WindowRequest, free_port, window_requests

pytestmark = pytest.mark.timeout(300)
SETTINGS = Settings(intra_op_threads=1)
DOMAIN = 3
WATCHDOG_S = 1.2
BLOCK = zenoh.CongestionControl.BLOCK  # a test's burst must not lose frames (see test_zenoh_node.send_cdr)
ROBOTS = {"rosbot": "robot7", "rawbot": "robot8", "oddbot": "robot6"}  # robot id -> namespace (rmw_zenoh node)
CAMERA_TOPIC = "camera/image"  # neither .../compressed nor .../image_raw: the key's type decides


@pytest.fixture(scope="module")
def windows(served_model: ServedModel) -> list[WindowRequest]:
    return window_requests(served_model.data, 2)


def _start(engine: Engine, **ros2_settings: Any) -> tuple[ZenohNode, str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # No load shedding (stream_max_age_s): a loaded CI machine must not turn exact checks into held frames.
    zs = ZenohSettings(listen=[endpoint], multicast_scouting=False, watchdog_s=WATCHDOG_S, stream_max_age_s=60.0,
                       **ros2_settings)
    return ZenohNode(engine, zs, SETTINGS).start(), endpoint


@pytest.fixture(scope="module")
def rmw_node(engine: Engine) -> Iterator[tuple[ZenohNode, str]]:
    node, endpoint = _start(engine, ros2=ROBOTS, ros2_transport="rmw_zenoh", ros2_domain_id=DOMAIN,
                            ros2_camera_topic=CAMERA_TOPIC)
    yield node, endpoint
    node.close()
    assert not any(th.is_alive() for th in node._threads)


@pytest.fixture(scope="module")
def bridge_node(engine: Engine) -> Iterator[tuple[ZenohNode, str]]:
    node, endpoint = _start(engine, ros2={"bridgebot": "robot9"}, ros2_camera_topic="camera/image_raw",
                            ros2_cmd_vel_type="Twist")
    yield node, endpoint
    node.close()


def _session(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return zenoh.open(conf)


class Robot:
    """A robot's Zenoh session: what it publishes (rmw_zenoh keys + attachments, or bridge keys) and receives."""

    def __init__(self, session: zenoh.Session, robot: str, ns: str, rmw: bool) -> None:
        self.s, self.robot, self.ns, self.rmw = session, robot, ns, rmw
        self.got: dict[str, queue.Queue[tuple[bytes, bytes | None]]] = {}
        self._seq = 0
        self._subs: list[Any] = []
        self.listen("error", f"vanp/{robot}/error")

    def key(self, topic: str, msgtype: str) -> str:
        if self.rmw:
            return rmw_zenoh.data_key(DOMAIN, f"/{self.ns}/{topic}", msgtype)
        return f"{self.ns}/{topic}"

    def listen(self, name: str, key: str) -> None:
        q: queue.Queue[tuple[bytes, bytes | None]] = queue.Queue()
        self.got[name] = q

        def on_sample(smp: zenoh.Sample) -> None:
            q.put((smp.payload.to_bytes(), smp.attachment.to_bytes() if smp.attachment is not None else None))

        self._subs.append(self.s.declare_subscriber(key, on_sample))

    def put(self, topic: str, msgtype: str, payload: bytes) -> None:
        self._seq += 1
        att = rmw_zenoh.Attachment(self._seq, time.time_ns(), b"\x42" * 16).to_bytes() if self.rmw else None
        self.s.put(self.key(topic, msgtype), payload, attachment=att, congestion_control=BLOCK)

    def error(self, timeout: float = 10) -> dict:
        return json.loads(self.got["error"].get(timeout=timeout)[0])

    def sync_goal(self, msgtype: str, payload: bytes) -> None:
        """Send a goal and return once the node holds it (a malformed goal after it comes back as an error)."""
        self.put("vanp/local_goal", msgtype, payload)
        self.put("vanp/local_goal", msgtype, b"\x00\x01\x00\x00junk")
        assert self.error()["source"] == "goal"


def _pixels(jpegs: list[bytes]) -> list[np.ndarray]:
    return [np.asarray(Image.open(io.BytesIO(j)).convert("RGB")) for j in jpegs]  # (H, W, 3) each


def _expected_velocities(engine: Engine, pixels: list[np.ndarray], goal: np.ndarray) -> np.ndarray:
    spec = engine.contract.input
    frames = np.stack([crop_resize(p, spec.height, spec.width) for p in pixels])[None]  # (1, τP, H, W, 3)
    return engine.velocities(engine.predict(frames, np.asarray(goal, np.float32)[None])[0])  # (τF, 2)


def _goal_xy(w: WindowRequest) -> tuple[float, float]:
    x, y = (float(v) for v in w.goal[0] * np.array([np.cos(w.goal[1]), np.sin(w.goal[1])]))
    return x, y


def _check_path(path_raw: bytes, vel: np.ndarray, dt: float) -> None:
    from export.contract import integrate_unicycle

    _, wp = ros2.decode_path(path_raw)
    np.testing.assert_allclose(wp[:, :2], integrate_unicycle(vel, dt)[:, :2], atol=1e-3)


# ---- rmw_zenoh -----------------------------------------------------------------------------------


def _parse_token(token: str) -> dict[str, str]:
    """rmw_zenoh's Entity::make(keyexpr): 9 chunks for a node, 13 for a publisher/subscription, none empty."""
    names = ["admin", "domain", "zid", "nid", "id", "kind", "enclave", "namespace", "node", "topic", "type",
             "hash", "qos"]
    parts = token.split("/")
    assert all(parts) and len(parts) == (9 if parts[5] == "NN" else 13), token
    return dict(zip(names, parts, strict=False))


def test_liveliness_tokens_announce_a_ros_node_per_robot(rmw_node: tuple[ZenohNode, str]) -> None:
    """What `ros2 node list` / `ros2 topic list -t` on an rmw_zenoh robot read: the node's @ros2_lv tokens."""
    node, endpoint = rmw_node
    with _session(endpoint) as s:
        # Bounded retry: a fresh peer may ask before the node's tokens have propagated to it.
        for _ in range(20):
            tokens = [str(r.ok.key_expr) for r in s.liveliness().get(f"@ros2_lv/{DOMAIN}/**", timeout=5) if r.ok]
            if len(tokens) >= 5 * len(ROBOTS):
                break
            time.sleep(0.25)
    parsed = [_parse_token(t) for t in tokens]
    assert {p["zid"] for p in parsed} == {node.zid} and {p["domain"] for p in parsed} == {str(DOMAIN)}
    for ns in ROBOTS.values():
        mine = [p for p in parsed if p["namespace"] == f"%{ns}"]
        assert {(p["kind"], p["node"]) for p in mine if p["kind"] == "NN"} == {("NN", "vanp")}
        ents = {(p["kind"], p["topic"].replace("%", "/"), p["type"], p["hash"]) for p in mine if p["kind"] != "NN"}
        assert ents == {
            ("MP", f"/{ns}/cmd_vel", "geometry_msgs::msg::dds_::TwistStamped_", rmw_zenoh.type_hash(ros2.TWIST_STAMPED)),
            ("MP", f"/{ns}/vanp/path", "nav_msgs::msg::dds_::Path_", rmw_zenoh.type_hash(ros2.PATH)),
            ("MS", f"/{ns}/{CAMERA_TOPIC}", "sensor_msgs::msg::dds_::Image_", rmw_zenoh.type_hash(ros2.IMAGE)),
            ("MS", f"/{ns}/vanp/local_goal", "geometry_msgs::msg::dds_::PoseStamped_",
             rmw_zenoh.type_hash(ros2.POSE_STAMPED)),
        }
        assert len({p["nid"] for p in mine}) == 1  # one node; its endpoints carry its node id


@pytest.mark.parametrize(("robot", "camera", "goal_type"), [
    ("rosbot", ros2.COMPRESSED_IMAGE, ros2.POSE_STAMPED),
    ("rawbot", ros2.IMAGE, ros2.POINT_STAMPED),
])
def test_rmw_zenoh_robot_gets_twist_stamped_and_path(rmw_node: tuple[ZenohNode, str], engine: Engine,
                                                      windows: list[WindowRequest], robot: str, camera: str,
                                                      goal_type: str) -> None:
    """CDR frames + goal under typed keys with attachments -> TwistStamped + Path on the exact typed keys."""
    node, endpoint = rmw_node
    ns = ROBOTS[robot]
    w = windows[0] if robot == "rosbot" else windows[1]
    x, y = _goal_xy(w)
    pixels = _pixels(w.jpegs)
    with _session(endpoint) as s:
        r = Robot(s, robot, ns, rmw=True)
        # What an rmw_zenoh subscription of these types declares: the exact key, type hash included.
        r.listen("cmd_vel", rmw_zenoh.data_key(DOMAIN, f"/{ns}/cmd_vel", ros2.TWIST_STAMPED))
        r.listen("path", rmw_zenoh.data_key(DOMAIN, f"/{ns}/vanp/path", ros2.PATH))
        # Handshake: a malformed goal comes back as an error once the node routes to this session.
        r.put("vanp/local_goal", goal_type, b"\x00\x01\x00\x00junk")
        assert r.error()["source"] == "goal"
        goal = (ros2.encode_pose_stamped(x, y, 0.0, 7.0) if goal_type == ros2.POSE_STAMPED
                else ros2.encode_point_stamped(x, y, 7.0))
        r.sync_goal(goal_type, goal)
        for i in range(len(w.jpegs)):
            if camera == ros2.COMPRESSED_IMAGE:
                frame = ros2.encode_compressed_image(w.jpegs[i], 7.0 + 0.25 * i)
            else:  # BGR with padded rows, as some drivers send
                frame = ros2.encode_image(pixels[i][:, :, ::-1], 7.0 + 0.25 * i, "bgr8", padding=4)
            r.put(CAMERA_TOPIC, camera, frame)
        cmd_raw, cmd_att = r.got["cmd_vel"].get(timeout=30)
        path_raw, path_att = r.got["path"].get(timeout=30)
    vel = _expected_velocities(engine, pixels, polar_goal(np.zeros(3), np.array([x, y])))
    linear, angular, stamp, frame_id = ros2.decode_twist_stamped(cmd_raw)
    assert linear == pytest.approx(float(vel[0, 0]), abs=1e-4)
    assert angular == pytest.approx(float(vel[0, 1]), abs=1e-4)
    assert stamp == 8.25 and frame_id == "base_link"  # the newest frame's stamp, the base frame
    _check_path(path_raw, vel, engine.contract.dt)
    # Attachments as rmw_zenoh writes them (its subscriptions drop samples without one).
    a, p = rmw_zenoh.Attachment.from_bytes(cmd_att), rmw_zenoh.Attachment.from_bytes(path_att)
    assert a is not None and p is not None
    assert a.sequence_number == 1 and p.sequence_number == 1 and a.gid != p.gid and len(a.gid) == 16
    assert abs(a.source_timestamp_ns - time.time_ns()) < 3600 * 10**9  # system time in ns, not seconds


def test_rmw_zenoh_goal_outside_the_base_frame_is_refused(rmw_node: tuple[ZenohNode, str]) -> None:
    _, endpoint = rmw_node
    with _session(endpoint) as s:
        r = Robot(s, "oddbot", ROBOTS["oddbot"], rmw=True)
        r.put("vanp/local_goal", ros2.POSE_STAMPED, b"\x00\x01\x00\x00junk")  # handshake
        assert r.error()["source"] == "goal"
        r.put("vanp/local_goal", ros2.POSE_STAMPED, ros2.encode_pose_stamped(2.0, 0.0, 0.0, 1.0, frame_id="odom"))
        err = r.error()
        assert err["field"] == "goal.header.frame_id" and "'odom'" in err["detail"] and "'base_link'" in err["detail"]
        # The key names the type: a PoseStamped under a PointStamped key is not read as one.
        r.put("vanp/local_goal", ros2.POINT_STAMPED, ros2.encode_pose_stamped(2.0, 0.0, 0.0, 1.0))
        assert "PointStamped" in r.error()["detail"]
        # A frame of a type the camera does not take, named by its key.
        r.put(CAMERA_TOPIC, ros2.TWIST, ros2.encode_twist(1.0, 0.0))
        err = r.error()
        assert err["source"] == "camera" and "geometry_msgs/msg/Twist" in err["detail"]


# ---- bridge: raw Image by topic name, Twist selected ------------------------------------------------


def test_bridge_raw_image_and_twist(bridge_node: tuple[ZenohNode, str], engine: Engine,
                                    windows: list[WindowRequest]) -> None:
    _, endpoint = bridge_node
    w = windows[1]
    x, y = _goal_xy(w)
    pixels = _pixels(w.jpegs)
    with _session(endpoint) as s:
        r = Robot(s, "bridgebot", "robot9", rmw=False)
        r.listen("cmd_vel", "robot9/cmd_vel")
        r.listen("path", "robot9/vanp/path")
        r.put("vanp/local_goal", "", b"\x00\x01\x00\x00junk")  # handshake
        assert r.error()["source"] == "goal"
        r.sync_goal("", ros2.encode_point_stamped(x, y, 3.0))
        # A bad frame first: its error names the Image's field, and the node carries on.
        r.put("camera/image_raw", "", ros2.encode_image(pixels[0], 2.0, "rgb8")[:-5])
        assert r.error()["field"].startswith("camera")
        for i, px in enumerate(pixels):
            r.put("camera/image_raw", "", ros2.encode_image(px, 3.0 + 0.25 * i, "rgb8", padding=1))
        cmd_raw, cmd_att = r.got["cmd_vel"].get(timeout=30)
        path_raw, _ = r.got["path"].get(timeout=30)
    vel = _expected_velocities(engine, pixels, polar_goal(np.zeros(3), np.array([x, y])))
    assert ros2.decode_twist(cmd_raw) == (pytest.approx(float(vel[0, 0]), abs=1e-4),
                                          pytest.approx(float(vel[0, 1]), abs=1e-4))
    assert cmd_att is None  # the bridge carries plain CDR
    _check_path(path_raw, vel, engine.contract.dt)
