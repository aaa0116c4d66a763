"""Goals on the live stream over real loopback Zenoh peers: a late goal answers its waiting window once; goal queries.

A lockstep robot (``vanp-eval drive``) publishes a slot's frames and waits for that slot's trajectory;
when its goal comes after the frames that filled the window, the goal itself must produce the answer,
since no further frame comes. Every wait is on a message (an error, a trajectory, a query reply), with
timeouts only as deadlock guards: ordering on one key is what the assertions rely on, never timing.
"""

from __future__ import annotations

import json
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from service import ros2
from service.client import VanpError, ZenohClient
from service.decode import decode_frames
from service.engine import Engine
from service.settings import Settings
from service.zenoh_node import ZenohNode
from service.zenoh_settings import ZenohSettings
from tests.fixtures_service import ServedModel, WindowRequest, free_port, window_requests

pytestmark = pytest.mark.timeout(300)  # the first test may build the shared session fixtures
SETTINGS = Settings(intra_op_threads=1)
BLOCK = zenoh.CongestionControl.BLOCK  # a burst of test frames must not be dropped by Zenoh's queue
NO_GOAL = "no goal received yet"


@pytest.fixture(scope="module")
def windows(served_model: ServedModel) -> list[WindowRequest]:
    return window_requests(served_model.data, 2)


@pytest.fixture(scope="module")
def endpoint(engine: Engine) -> Iterator[str]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    # A long watchdog and no load shedding: a paused CI machine must not restart windows or shed frames.
    zs = ZenohSettings(listen=[ep], multicast_scouting=False, watchdog_s=30.0, stream_max_age_s=60.0)
    with ZenohNode(engine, zs, SETTINGS):
        yield ep


@pytest.fixture
def client(endpoint: str, request: pytest.FixtureRequest) -> Iterator[ZenohClient]:
    c = ZenohClient(f"g-{request.node.name[5:30].replace('_', '-')}", connect=[endpoint])
    c.wait_for_node(10.0)
    c.session.put(c.key("goal"), b"{}", congestion_control=BLOCK)  # handshake: its refusal means we are routed
    assert c.next_error(timeout=10)["source"] == "goal"
    yield c
    c.close()


def send_frames(client: ZenohClient, jpegs: list[bytes], first_slot: int) -> None:
    for i, jpeg in enumerate(jpegs):  # header stamps 0.25 s apart: one slot each, whatever the arrival times
        client.session.put(client.key("camera"), ros2.encode_compressed_image(jpeg, 100.0 + 0.25 * (first_slot + i)),
                           encoding=zenoh.Encoding.APPLICATION_CDR, congestion_control=BLOCK)


def put_goal(client: ZenohClient, goal: np.ndarray) -> None:
    client.session.put(client.key("goal"), json.dumps({"distance": float(goal[0]), "bearing": float(goal[1])}),
                       encoding=zenoh.Encoding.APPLICATION_JSON, congestion_control=BLOCK)


def errors_until_refusal(client: ZenohClient) -> list[dict]:
    """Every error message up to the refusal of an empty goal sent now (same key, same order: all processed)."""
    client.session.put(client.key("goal"), b"{}", congestion_control=BLOCK)
    seen = []
    while True:
        err = client.next_error(timeout=10)
        if err["source"] == "goal" and err["field"] == "goal" and not err["detail"].startswith(NO_GOAL):
            return seen
        seen.append(err)


def expected(engine: Engine, jpegs: list[bytes], goal: np.ndarray) -> np.ndarray:
    frames = decode_frames(jpegs, engine.contract)[None]  # (1, τP, H, W, 3)
    vel = engine.velocities(engine.predict(frames, np.asarray(goal, np.float32)[None])[0])  # (τF, 2)
    return vel[:, 0]


def test_frames_first_then_the_goal_gives_one_answer_for_that_window(engine: Engine, client: ZenohClient,
                                                                     windows: list[WindowRequest]) -> None:
    w, other = windows
    send_frames(client, w.jpegs, 0)
    err = client.next_error(timeout=10)  # the sixth frame filled the window: no goal to answer it with
    assert err["field"] == "goal" and err["detail"].startswith(NO_GOAL), err
    put_goal(client, w.goal)
    traj = client.next_trajectory(timeout=10)
    assert traj.source == "stream" and traj.slot == 5 and traj.stamp == pytest.approx(101.25)
    np.testing.assert_allclose(traj.linear, expected(engine, w.jpegs, w.goal), atol=1e-4, rtol=0)
    # Another goal (both processed once the refusal after them comes back) does not answer slot 5 again:
    # the next trajectory on the key is slot 6's, with the newest goal.
    put_goal(client, other.goal)
    assert errors_until_refusal(client) == []
    send_frames(client, other.jpegs[:1], 6)
    traj = client.next_trajectory(timeout=10)
    assert traj.slot == 6
    np.testing.assert_allclose(traj.linear, expected(engine, [*w.jpegs[1:], other.jpegs[0]], other.goal),
                               atol=1e-4, rtol=0)


def test_goal_first_then_frames_is_unchanged(engine: Engine, client: ZenohClient,
                                             windows: list[WindowRequest]) -> None:
    w, _ = windows
    ack = client.set_goal(float(w.goal[0]), float(w.goal[1]))  # a query: replied once the node holds the goal
    assert ack == {"robot": client.robot, "goal": {"distance": pytest.approx(float(w.goal[0])),
                                                   "bearing": pytest.approx(float(w.goal[1]))}, "slot": None}
    send_frames(client, w.jpegs, 0)
    traj = client.next_trajectory(timeout=10)
    assert traj.slot == 5
    np.testing.assert_allclose(traj.linear, expected(engine, w.jpegs, w.goal), atol=1e-4, rtol=0)
    assert errors_until_refusal(client) == []  # never "no goal received yet"
    assert client.set_goal(1.0, 0.0)["slot"] is None  # slot 5 was answered: the new goal waits for a frame


def test_goal_query_acknowledges_the_answer_it_gave_and_refuses_bad_goals(client: ZenohClient,
                                                                         windows: list[WindowRequest]) -> None:
    w, _ = windows
    send_frames(client, w.jpegs, 0)
    assert client.next_error(timeout=10)["detail"].startswith(NO_GOAL)
    ack = client.set_goal(float(w.goal[0]), float(w.goal[1]))
    assert ack["slot"] == 5 and client.next_trajectory(timeout=10).slot == 5
    with pytest.raises(VanpError) as refused:
        client.set_goal(500.0, 0.0)
    assert refused.value.field == "goal.distance"
    (reply,) = list(client.session.get(client.key("goal"), payload=b"not json", timeout=10))
    assert reply.ok is None and json.loads(reply.err.payload.to_bytes())["field"] == "goal"
