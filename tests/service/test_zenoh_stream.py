"""The stream's sampling and windows (service.stream) without a network: slots, holds, restarts, batching.

The encoder here is a transparent stand-in (the frame's id becomes its embedding) so each test can
say exactly which frames a decision saw; the real encoder/head are exercised in test_zenoh_node.py.
"""

from __future__ import annotations

import numpy as np

from service.errors import InputError
from service.stream import ARRIVAL, HEADER, CameraEvent, GoalEvent, RobotWindow, StreamProcessor

N, DT = 6, 0.25


def make(watchdog_s: float = 1.0, max_robots: int = 8, max_batch: int = 32) -> tuple[StreamProcessor, list[int]]:
    batches: list[int] = []

    def encode(frames: np.ndarray) -> np.ndarray:  # (B, H, W, 3) -> (B, 1): the frame id
        batches.append(len(frames))
        return frames[:, 0, 0, :1].astype(np.float32)

    def decode(emb: np.ndarray, goal: np.ndarray) -> np.ndarray:  # (B, τP, 1) -> (B, τF=τP, 2): ids + goal
        return np.stack([emb[..., 0], np.repeat(goal[:, :1], emb.shape[1], axis=1)], axis=-1)

    def decode_image(data: bytes, field: str) -> np.ndarray:
        if not data.startswith(b"id"):
            raise InputError(field, "not an image")
        return np.full((2, 2, 3), int(data[2:]), np.uint8)

    proc = StreamProcessor(encode, decode, decode_image, n_frames=N, dt=DT, watchdog_s=watchdog_s,
                           max_robots=max_robots, max_batch=max_batch)
    return proc, batches


def cam(robot: str, frame_id: int, t: float, timebase: str = HEADER, arrival: float | None = None) -> CameraEvent:
    return CameraEvent(robot, b"id%d" % frame_id, t, timebase, t if arrival is None else arrival, t)


def ids(decision) -> list[int]:  # noqa: ANN001
    return [int(v) for v in decision.actions[:, 0]]


def test_slots_take_the_first_frame_per_quarter_second_at_any_camera_rate() -> None:
    for rate in (4.0, 15.0, 20.0, 30.0):
        proc, _ = make()
        events = [GoalEvent("r", np.array([2.0, 0.0], np.float32))]
        n = round(rate * 2.8) + 1  # frames up to t = 2.8 s: the last one is inside slot 11 at every rate here
        events += [cam("r", i, 100.0 + i / rate) for i in range(n)]
        result = proc.step(events)
        slots = [d.slot for d in result.decisions]
        assert slots == list(range(5, 12)), (rate, slots)  # one decision per slot once the window is full
        taken_times = [100.0 + i / rate for i in ids(result.decisions[-1])]
        # Taken frames are on the 0.25 s grid to within one camera period (and never early by more than 15 %).
        grid = 100.0 + DT * np.arange(6, 12)
        assert np.all(np.asarray(taken_times) - grid > -0.15 * DT - 1e-9)
        assert np.all(np.asarray(taken_times) - grid < 1.0 / rate + 1e-9)
        assert result.taken == 12 and result.dropped == n - 12


def test_jitter_within_tolerance_keeps_every_frame() -> None:
    proc, _ = make()
    rng = np.random.default_rng(0)
    times = 5.0 + DT * np.arange(10) + np.r_[0.0, rng.uniform(-0.03, 0.2, 9)]
    result = proc.step([GoalEvent("r", np.array([1.0, 0.0], np.float32))] + [cam("r", i, t) for i, t in enumerate(times)])
    assert [d.slot for d in result.decisions] == [5, 6, 7, 8, 9]
    assert ids(result.decisions[-1]) == [4, 5, 6, 7, 8, 9]


def test_missed_slots_hold_the_last_embedding_and_long_gaps_restart() -> None:
    proc, _ = make()
    goal = GoalEvent("r", np.array([1.0, 0.0], np.float32))
    r = proc.step([goal] + [cam("r", i, 10 + DT * s) for i, s in enumerate([0, 1, 2, 4, 5, 6])])
    # Slot 3 was missed: frame 2 is held for it, so the window is full at slot 5 with frame 2 twice.
    assert [d.slot for d in r.decisions] == [5, 6]
    assert ids(r.decisions[0]) == [0, 1, 2, 2, 3, 4] and r.decisions[0].held == 1
    assert r.decisions[1].held == 0
    r = proc.step([cam("r", 9, 10 + DT * 20)])  # a gap of a whole window: history is gone
    assert r.decisions == []
    assert len(proc.windows["r"].embeddings) == 1


def test_clock_going_back_restarts_and_a_new_timebase_restarts() -> None:
    win = RobotWindow(N, DT)
    assert win.claim(100.0, HEADER) == 0
    for s in range(1, 10):
        assert win.claim(100.0 + DT * s, HEADER) == s
        win.push(s, np.zeros(1))
    assert win.claim(100.0 + DT * 8, HEADER) is None  # an old frame: dropped
    assert win.claim(10.0, HEADER) == 0 and not win.embeddings  # a replayed bag / restarted sim
    assert win.claim(10.0 + DT, ARRIVAL) == 0  # switching from header stamps to arrival times


def test_robots_never_share_windows_and_work_is_batched_across_them() -> None:
    proc, batches = make()
    events = [GoalEvent("a", np.array([1.0, 0.0], np.float32)), GoalEvent("b", np.array([7.0, 0.0], np.float32))]
    for s in range(6):
        events += [cam("a", 10 + s, 50 + DT * s), cam("b", 20 + s, 50 + DT * s)]
    r = proc.step(events)
    assert batches == [12]  # one encoder run for both robots' frames
    by_robot = {d.robot: d for d in r.decisions}
    assert ids(by_robot["a"]) == [10, 11, 12, 13, 14, 15] and ids(by_robot["b"]) == [20, 21, 22, 23, 24, 25]
    assert by_robot["a"].actions[0, 1] == 1.0 and by_robot["b"].actions[0, 1] == 7.0  # each its own goal
    assert r.decisions[0].timing_ms["batch_decisions"] == 2.0


def test_bad_frames_are_errors_and_free_their_slot() -> None:
    proc, _ = make()
    events = [GoalEvent("r", np.array([1.0, 0.0], np.float32)), cam("r", 0, 0.0)]
    events.append(CameraEvent("r", b"garbage", DT, HEADER, DT, DT))
    events.append(cam("r", 1, DT + 0.01))  # same slot as the bad frame: takes it
    events += [cam("r", i, DT * i) for i in range(2, 6)]
    r = proc.step(events)
    assert [(e.robot, e.source, e.field) for e in r.errors] == [("r", "camera", "camera")]
    assert [d.slot for d in r.decisions] == [5] and ids(r.decisions[0]) == [0, 1, 2, 3, 4, 5]


def test_no_goal_is_reported_once_then_decisions_start() -> None:
    proc, _ = make()
    r = proc.step([cam("r", i, DT * i) for i in range(8)])
    assert r.decisions == [] and [e.source for e in r.errors] == ["goal"]
    r = proc.step([GoalEvent("r", np.array([3.0, 0.0], np.float32)), cam("r", 8, DT * 8)])
    assert [d.slot for d in r.decisions] == [8] and r.errors == []


def test_watchdog_fires_once_per_silence_and_restarts_the_window() -> None:
    proc, _ = make(watchdog_s=0.5)
    proc.step([GoalEvent("r", np.array([1.0, 0.0], np.float32))] + [cam("r", i, DT * i, arrival=100.0 + DT * i)
                                                                     for i in range(6)])
    assert proc.watchdog(now=101.6) == []  # 0.35 s after the last arrival
    fired = proc.watchdog(now=101.8)
    assert [f.robot for f in fired] == ["r"] and fired[0].silent_s > 0.5
    assert proc.watchdog(now=105.0) == []  # once per silence
    assert not proc.windows["r"].embeddings and proc.windows["r"].goal is not None  # the goal holds
    assert proc.forget(idle_s=3.0, now=105.0) == ["r"] and "r" not in proc.windows


def test_watchdog_spares_a_robot_whose_frames_are_still_queued() -> None:
    # An overloaded node is behind on a robot that keeps sending: that robot is not silent.
    proc, _ = make(watchdog_s=0.5)
    proc.step([GoalEvent("r", np.array([1.0, 0.0], np.float32)), cam("r", 0, 0.0, arrival=100.0)])
    assert proc.watchdog(now=102.0, busy={"r"}) == []
    assert [f.robot for f in proc.watchdog(now=102.0)] == ["r"]


def test_robot_limit_is_an_error_not_a_crash() -> None:
    proc, _ = make(max_robots=2)
    r = proc.step([cam("a", 0, 0.0), cam("b", 0, 0.0), cam("c", 0, 0.0)])
    assert sorted(proc.windows) == ["a", "b"] and [e.robot for e in r.errors] == ["c"]


def test_encoder_batches_are_capped() -> None:
    proc, batches = make(max_batch=4)
    proc.step([cam(f"r{i}", 0, 0.0) for i in range(7)])
    assert batches == [4, 3]


def test_overlapped_halves_equal_one_step_and_a_restart_drops_frames_in_flight() -> None:
    """prepare (decode thread) and run (model thread) split a step: the next batch may be prepared while the
    last one runs, with the same decisions; a window restarted meanwhile never takes the old frames."""
    goal = GoalEvent("r", np.array([1.0, 0.0], np.float32))
    events = [goal] + [cam("r", i, DT * i) for i in range(8)]
    serial, _ = make()
    expected = [ids(d) for d in serial.step(events[:5]).decisions + serial.step(events[5:]).decisions]
    overlapped, _ = make()
    first = overlapped.prepare(events[:5])
    second = overlapped.prepare(events[5:])  # prepared before the first batch ran
    got = overlapped.run(first).decisions + overlapped.run(second).decisions
    assert [ids(d) for d in got] == expected and len(got) == 3
    # The watchdog restarts the window between prepare and run: the frame in flight is dropped, not pushed.
    restarted, _ = make(watchdog_s=0.5)
    restarted.step([goal] + [cam("r", i, DT * i, arrival=100.0 + DT * i) for i in range(6)])
    in_flight = restarted.prepare([cam("r", 6, DT * 6, arrival=101.5)])
    assert [s.robot for s in restarted.watchdog(now=103.0)] == ["r"]
    result = restarted.run(in_flight)
    assert result.decisions == [] and result.dropped == 1 and not restarted.windows["r"].embeddings


def test_a_goal_after_a_full_window_answers_its_waiting_slot_once() -> None:
    """Frames first, then the goal (a lockstep robot sends no further frame): the goal's step answers the
    newest slot, with its stamp; the next goal does not answer it again; the next frame is answered as usual."""
    proc, _ = make()
    r = proc.step([cam("r", i, 10 + DT * i) for i in range(6)])
    assert r.decisions == [] and [e.field for e in r.errors] == ["goal"]
    r = proc.step([GoalEvent("r", np.array([3.0, 0.0], np.float32), ack="q1")])
    assert [(d.slot, d.stamp) for d in r.decisions] == [(5, 10 + DT * 5)] and ids(r.decisions[0]) == list(range(6))
    assert r.decisions[0].actions[0, 1] == 3.0 and r.goal_slots == {"r": 5}
    assert [(ack, ev.robot) for ack, ev in r.acks] == [("q1", "r")]
    r = proc.step([GoalEvent("r", np.array([4.0, 0.0], np.float32), ack="q2")])
    assert r.decisions == [] and r.goal_slots == {} and len(r.acks) == 1  # slot 5 was answered already
    r = proc.step([cam("r", 6, 10 + DT * 6)])
    assert [d.slot for d in r.decisions] == [6] and r.decisions[0].actions[0, 1] == 4.0


def test_a_goal_before_the_frames_changes_nothing() -> None:
    """Goal first: one decision per slot from the sixth frame on, none for the goal itself; a goal for a window
    not yet full answers nothing; a goal followed in the same step by the robot's next frame answers only that."""
    proc, _ = make()
    r = proc.step([GoalEvent("r", np.array([1.0, 0.0], np.float32))] + [cam("r", i, DT * i) for i in range(7)])
    assert [d.slot for d in r.decisions] == [5, 6] and r.goal_slots == {}
    partial, _ = make()
    partial.step([cam("p", i, DT * i) for i in range(3)])
    assert partial.step([GoalEvent("p", np.array([1.0, 0.0], np.float32))]).decisions == []
    late, _ = make()
    late.step([cam("l", i, DT * i) for i in range(6)])
    r = late.step([GoalEvent("l", np.array([1.0, 0.0], np.float32)), cam("l", 6, DT * 6)])
    assert [d.slot for d in r.decisions] == [6] and r.goal_slots == {}


def test_overlapping_encoder_runs_still_complete_in_arrival_order() -> None:
    """Two model threads: the second batch's encoder runs while the first one's is still running (held here on
    an event), yet the windows take the batches, and decisions come out, in arrival order."""
    import threading

    from service.stream import Turnstile

    first_may_finish, second_encoded = threading.Event(), threading.Event()
    proc, _ = make()
    plain = proc.encode

    def encode(frames: np.ndarray) -> np.ndarray:
        if len(frames) == 6:  # the first batch: held until the second batch has been encoded
            assert first_may_finish.wait(30), "deadlock guard"
        else:
            second_encoded.set()
        return plain(frames)

    proc.encode = encode
    goal = GoalEvent("r", np.array([1.0, 0.0], np.float32))
    first = proc.prepare([goal] + [cam("r", i, DT * i) for i in range(6)])
    second = proc.prepare([cam("r", 6, DT * 6)])
    first.seq, second.seq = 0, 1
    turns, out, errors = Turnstile(), [], []

    def model_thread(prep) -> None:  # noqa: ANN001
        try:
            assert proc.encode_frames(prep)
            with turns.turn(prep.seq, lambda: False) as mine:
                assert mine
                out.extend(d.slot for d in proc.complete(prep).decisions)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=model_thread, args=(p,)) for p in (first, second)]
    for t in threads:
        t.start()
    assert second_encoded.wait(30), "deadlock guard"  # the second encoder ran while the first was held
    assert out == []  # ... but its step waits for the first one's turn
    first_may_finish.set()
    for t in threads:
        t.join(30)
    assert not errors and out == [5, 6]
