"""Live camera streams: per-robot 4 Hz windows of cached frame embeddings, and the batched step.

A robot streams frames at its camera's rate; the model was trained on frames 1 / rate_hz (0.25 s)
apart, so each stream is *sampled* into slots: slot ``k = floor((t - t0) / dt + EARLY)``, ``t`` the
frame's CDR header stamp when it has one, else its arrival time, ``t0`` the first frame's. The first
frame of a slot is taken (later ones are dropped before decoding), goes through ``encoder.onnx``
once, and its embedding joins the robot's window of the last τP slots. Each taken frame of a full
window gives one decision (``head.onnx`` on the window and the latest goal): one trajectory per slot.
A full window whose slot went unanswered for want of a goal is answered once by the next goal.

Gaps: skipped slots hold the newest embedding (the window keeps the spacing the model expects); a
gap of a whole window, a change of time base or time going back by more than a window restarts it.

Work is batched across robots (every window keyed by robot id), in two halves so that threads can
overlap them: :meth:`StreamProcessor.prepare` (claim slots, decode images; steps in arrival order)
and :meth:`StreamProcessor.run`, itself :meth:`~StreamProcessor.encode_frames` (the encoder: steps
may run it at once) then :meth:`~StreamProcessor.complete` (windows and head, one step at a time in
arrival order). Window state is guarded by one lock, never held while decoding or running a model.

The watchdog lives here too: a robot whose last frame *arrived* (wall clock, never header stamps,
which may be simulated time) more than ``watchdog_s`` ago gets one stop decision; its window restarts.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Collection, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service.errors import InputError
from service.stream_window import ARRIVAL, HEADER, RobotWindow

__all__ = ["ARRIVAL", "HEADER", "CameraEvent", "Decision", "GoalEvent", "Prepared", "RobotWindow", "Stale",
           "StepResult", "StreamError", "StreamProcessor", "Turnstile"]


@dataclass
class CameraEvent:
    """One camera message, parsed but not decoded."""

    robot: str
    image: Any  # JPEG/PNG bytes, or a checked ROS 2 raw Image (service.ros2.RawImage): what decode_image takes
    t: float  # sampling time, seconds: header stamp (HEADER) or monotonic arrival (ARRIVAL)
    timebase: str  # ARRIVAL | HEADER
    arrival: float  # time.monotonic() at arrival (watchdog)
    stamp: float  # reported in answers: the header stamp, or time.time() at arrival


@dataclass
class GoalEvent:
    """The robot's latest local goal (it holds until the next one)."""

    robot: str
    goal: np.ndarray  # (2,) float32 (distance m, bearing rad)
    ack: Any = None  # opaque: whom to acknowledge once the goal is in (a Zenoh query), passed back in StepResult.acks
    velocity: np.ndarray | None = None  # (τP, 2) float32 odometry, for a model that takes it (holds with the goal)


@dataclass
class Decision:
    """One 4 Hz slot's trajectory for one robot (normalized actions; the node builds the answer)."""

    robot: str
    slot: int
    stamp: float
    actions: np.ndarray  # (τF, 2) normalized
    held: int  # slots filled by holding the previous embedding since the last decision
    timing_ms: dict[str, float]


@dataclass
class StreamError:
    """A malformed stream message: published on ``<prefix>/<robot>/error``."""

    robot: str
    source: str  # camera | goal
    detail: str
    field: str | None = None
    ack: Any = None  # the refused goal's GoalEvent.ack: answered instead of published


@dataclass
class Stale:
    """The watchdog fired for a robot: publish a stop trajectory flagged stale."""

    robot: str
    stamp: float  # time.time() when it fired
    silent_s: float  # seconds since the last frame arrived


@dataclass
class StepResult:
    """What one :meth:`StreamProcessor.step` produced."""

    decisions: list[Decision] = field(default_factory=list)
    errors: list[StreamError] = field(default_factory=list)
    taken: int = 0  # frames encoded
    dropped: int = 0  # frames of an already-taken slot
    model: object = None  # the tag of the encoder/head pair that produced every decision (set_model)
    acks: list[tuple[Any, GoalEvent]] = field(default_factory=list)  # goals applied whose sender awaits an ack
    goal_slots: dict[str, int] = field(default_factory=dict)  # robot -> the waiting slot its new goal answered


@dataclass
class Prepared:
    """The first half of a step (slots claimed, images decoded), waiting for :meth:`StreamProcessor.run`."""

    order: list[tuple[str, int, CameraEvent | GoalEvent]]  # ("goal", -1, ev) | ("frame", index into taken, ev)
    taken: list[tuple[CameraEvent, int, int, np.ndarray]]  # (event, slot, window generation, (H, W, 3) frame)
    errors: list[StreamError]
    dropped: int
    started: float  # perf_counter at the start of prepare
    decode_ms: float
    seq: int = 0  # the step's place in arrival order: windows take steps in this order (StreamWorker)
    embeddings: np.ndarray | None = None  # (N, E), set by encode_frames
    pair: tuple[Any, Any, object, bool] | None = None  # (encode, decode, model, takes_velocity) the step runs with
    encoder_ms: float = 0.0


class StreamProcessor:
    """All robots' windows plus the batched encoder/head step (thread-safe as the module docstring says)."""

    def __init__(
        self,
        encode: Callable[[np.ndarray], np.ndarray],
        decode: Callable[[np.ndarray, np.ndarray], np.ndarray],
        decode_image: Callable[[Any, str], np.ndarray],
        *,
        n_frames: int,
        dt: float,
        watchdog_s: float,
        max_robots: int = 1024,
        max_batch: int = 32,
        takes_velocity: bool = False,
    ) -> None:
        """``encode`` (B, H, W, 3) u8 -> (B, E); ``decode`` ((B, τP, E), (B, 2)) -> (B, τF, 2) (``takes_velocity``:
        ((B, τP, E), (B, 2), (B, τP, 2)), the velocity sent with each goal); ``decode_image(bytes, field)``."""
        self.encode = encode
        self.decode = decode
        self.takes_velocity = takes_velocity
        self.decode_image = decode_image
        self.n_frames = n_frames
        self.dt = dt
        self.watchdog_s = watchdog_s
        self.max_robots = max_robots
        self.max_batch = max_batch
        self.windows: dict[str, RobotWindow] = {}
        self.lock = threading.Lock()  # window state; never held while decoding or running a model
        self.model: object = None  # a tag naming the pair (the node's Engine); decisions carry it

    def set_model(self, encode: Callable[[np.ndarray], np.ndarray],
                  decode: Callable[..., np.ndarray], model: object, *, n_frames: int,
                  dt: float, takes_velocity: bool = False) -> None:
        """Swap in another encoder/head pair (a hot reload); every window restarts, goals hold.

        Embeddings of the old encoder are never mixed with the new one's, nor fed to the new head:
        each window is replaced by an empty one of a newer generation, so frames claimed before the
        swap are dropped when their (old) embeddings come back, and a step already running finishes
        with the pair it started with (its decisions name that model).
        """
        with self.lock:
            self.encode, self.decode, self.model = encode, decode, model
            self.n_frames, self.dt, self.takes_velocity = n_frames, dt, takes_velocity
            for robot, old in self.windows.items():
                win = RobotWindow(n_frames, dt)
                win.goal, win.last_arrival, win.stale = old.goal, old.last_arrival, old.stale
                fits = old.velocity is not None and old.velocity.shape == (n_frames, 2)
                win.velocity = old.velocity if takes_velocity and fits else None
                if takes_velocity and not fits:  # the new head needs a velocity the held goal lacks: wait for one
                    win.goal = None
                win.generation = old.generation + 1
                self.windows[robot] = win

    def _window(self, robot: str) -> RobotWindow | None:
        win = self.windows.get(robot)
        if win is None:
            if len(self.windows) >= self.max_robots:
                return None
            win = self.windows[robot] = RobotWindow(self.n_frames, self.dt)
        return win

    def step(self, events: Sequence[CameraEvent | GoalEvent], cancel: Callable[[], bool] | None = None) -> StepResult:
        """Process events in arrival order: goals update, taken frames encode in one batch, due decisions decode in one.

        ``cancel`` is polled between encoder chunks (shutdown must not wait for a long backlog).
        """
        return self.run(self.prepare(events), cancel)

    def prepare(self, events: Sequence[CameraEvent | GoalEvent]) -> Prepared:
        """First half: claim each frame's slot (dropping frames of a taken slot) and decode the taken ones."""
        prep = Prepared([], [], [], 0, time.perf_counter(), 0.0)
        for ev in events:
            with self.lock:
                win = self._window(ev.robot)
                if win is None:
                    src, ack = ("goal", ev.ack) if isinstance(ev, GoalEvent) else ("camera", None)
                    prep.errors.append(StreamError(ev.robot, src, f"node serves at most {self.max_robots} streaming "
                                                   "robots", None, ack))
                    continue
                if isinstance(ev, GoalEvent):
                    prep.order.append(("goal", -1, ev))
                    continue
                win.last_arrival = ev.arrival
                win.stale = False
                newest = max(win.last_slot, win.pending_slot)
                slot = win.claim(ev.t, ev.timebase)
                generation = win.generation
            if slot is None:
                prep.dropped += 1
                continue
            try:
                frame = self.decode_image(ev.image, "camera")
            except InputError as exc:
                with self.lock:
                    if win.generation == generation:
                        win.pending_slot = newest  # the slot is free again for a good frame
                prep.errors.append(StreamError(ev.robot, "camera", str(exc), exc.field))
                continue
            prep.order.append(("frame", len(prep.taken), ev))
            prep.taken.append((ev, slot, generation, frame))
        prep.decode_ms = (time.perf_counter() - prep.started) * 1e3
        return prep

    def run(self, prep: Prepared, cancel: Callable[[], bool] | None = None) -> StepResult:
        """Second half: the encoder on every taken frame, the windows in arrival order, the head on due ones."""
        if not self.encode_frames(prep, cancel):
            return StepResult(errors=list(prep.errors), dropped=prep.dropped, model=prep.pair[2] if prep.pair else None)
        return self.complete(prep)

    def encode_frames(self, prep: Prepared, cancel: Callable[[], bool] | None = None) -> bool:
        """The encoder on every taken frame (steps may run it concurrently); False when ``cancel`` stopped it."""
        with self.lock:  # one pair for the whole step, whatever a concurrent set_model does
            prep.pair = (self.encode, self.decode, self.model, self.takes_velocity)
        t = time.perf_counter()
        chunks = [np.empty((0, 0), np.float32)]
        frames = np.stack([f[3] for f in prep.taken]) if prep.taken else chunks[0]  # (N, H, W, 3)
        for s in range(0, len(prep.taken), self.max_batch):
            if cancel is not None and cancel():
                return False
            chunks.append(prep.pair[0](frames[s : s + self.max_batch]))
        prep.embeddings = np.concatenate(chunks[1:]) if prep.taken else chunks[0]  # (N, E)
        prep.encoder_ms = (time.perf_counter() - t) * 1e3
        return True

    def complete(self, prep: Prepared) -> StepResult:
        """The windows in arrival order, then the head on the due ones (steps must complete in ``seq`` order)."""
        assert prep.pair is not None and prep.embeddings is not None, "encode_frames first"
        _, decode, model, takes_velocity = prep.pair
        result = StepResult(errors=list(prep.errors), dropped=prep.dropped, model=model, taken=len(prep.taken))
        t_head = time.perf_counter()
        with self.lock:
            due = self._push(prep, prep.embeddings, result)
        if takes_velocity:  # a goal parsed for the model before a hot reload may lack one: it cannot be answered
            for robot, *_ in (d for d in due if d[6] is None):
                result.errors.append(StreamError(robot, "goal", "this model takes the robot's velocity: publish the "
                                                 "goal with \"velocity\" (docs/api.md)", "goal.velocity"))
            due = [d for d in due if d[6] is not None]
        if due:
            emb = np.stack([d[3] for d in due])  # (D, τP, E)
            goals = np.stack([d[4] for d in due]).astype(np.float32)  # (D, 2)
            vel = np.stack([d[6] for d in due]).astype(np.float32) if takes_velocity else None  # (D, τP, 2)
            actions = np.concatenate(
                [decode(emb[s : s + self.max_batch], goals[s : s + self.max_batch]) if vel is None else
                 decode(emb[s : s + self.max_batch], goals[s : s + self.max_batch], vel[s : s + self.max_batch])
                 for s in range(0, len(due), self.max_batch)]
            )  # (D, τF, 2)
            t_done = time.perf_counter()
            timing = {
                "decode": round(prep.decode_ms, 3),
                "encoder": round(prep.encoder_ms, 3),
                "head": round((t_done - t_head) * 1e3, 3),
                "total": round((t_done - prep.started) * 1e3, 3),
                "batch_frames": float(len(prep.taken)),
                "batch_decisions": float(len(due)),
            }
            for (robot, slot, stamp, _, _, held, _), act in zip(due, actions, strict=True):
                result.decisions.append(Decision(robot, slot, stamp, act, held, dict(timing)))
        return result

    def _push(self, prep: Prepared, embeddings: np.ndarray, result: StepResult
              ) -> list[tuple[str, int, float, np.ndarray, np.ndarray, int, np.ndarray | None]]:
        """Goals and embeddings into the windows, in arrival order -> due (robot, slot, stamp, window, goal, held,
        velocity).

        A full window whose newest slot went unanswered for want of a goal is answered once by the
        goal that comes next (a lockstep robot sends no further frame), at the end of the step unless
        a newer frame of the robot in the same step is answered anyway.
        """
        due: list[tuple[str, int, float, np.ndarray, np.ndarray, int, np.ndarray | None]] = []
        waiting: dict[str, RobotWindow] = {}  # robots whose goal came to a window that waited for one

        def decide(robot: str, win: RobotWindow) -> None:
            assert win.goal is not None
            due.append((robot, win.last_slot, win.last_stamp, win.window(), win.goal, win.held, win.velocity))
            win.held, win.waiting = 0, False

        for _, index, ev in prep.order:
            win = self.windows.get(ev.robot)
            if win is None:  # forgotten meanwhile
                continue
            if isinstance(ev, GoalEvent):
                win.goal, win.velocity, win.warned_no_goal = ev.goal, ev.velocity, False
                if win.waiting and win.full:
                    waiting[ev.robot] = win
                if ev.ack is not None:
                    result.acks.append((ev.ack, ev))
                continue
            cam, slot, generation, _ = prep.taken[index]
            if generation != win.generation:  # the window restarted while this frame was in flight
                result.dropped += 1
                continue
            win.push(slot, embeddings[index])
            win.last_stamp = cam.stamp
            if not win.full:
                continue
            if win.goal is None:
                win.waiting = True
                if not win.warned_no_goal:  # once per robot until a goal comes, not once per slot
                    result.errors.append(StreamError(cam.robot, "goal", "no goal received yet; publish "
                                                     "{\"distance\", \"bearing\"} on the robot's goal key", "goal"))
                    win.warned_no_goal = True
                continue
            decide(cam.robot, win)
        for robot, win in waiting.items():
            if win.waiting and win.full and self.windows.get(robot) is win:
                decide(robot, win)
                result.goal_slots[robot] = win.last_slot
        return due

    def watchdog(self, now: float | None = None, busy: Collection[str] = ()) -> list[Stale]:
        """Robots silent for more than ``watchdog_s`` (once per silence); their windows restart.

        ``busy``: robots whose frames are received but still queued; they are not silent.
        """
        now = time.monotonic() if now is None else now
        fired = []
        with self.lock:
            for robot, win in self.windows.items():
                if win.stale or win.last_arrival is None or robot in busy:
                    continue
                silent = now - win.last_arrival
                if silent > self.watchdog_s:
                    win.stale = True
                    win.reset()
                    fired.append(Stale(robot, time.time(), silent))
        return fired

    def forget(self, idle_s: float, now: float | None = None) -> list[str]:
        """Drop the state of robots silent for longer than ``idle_s`` (bounded memory for passing robots)."""
        now = time.monotonic() if now is None else now
        with self.lock:
            gone = [r for r, w in self.windows.items()
                    if w.last_arrival is not None and now - w.last_arrival > idle_s and w.stale]
            for robot in gone:
                del self.windows[robot]
        return gone


class Turnstile:
    """Steps enter their ordered part one at a time, in ``seq`` order, whichever thread ran their encoder."""

    def __init__(self) -> None:
        self._next = 0
        self._cond = threading.Condition()

    @contextlib.contextmanager
    def turn(self, seq: int, cancel: Callable[[], bool]) -> Iterator[bool]:
        """Wait for step ``seq``'s turn (yields False when ``cancel`` says stop first); then the next step's."""
        with self._cond:
            while self._next != seq and not cancel():
                self._cond.wait(0.05)
            mine = self._next == seq
        try:
            yield mine
        finally:
            if mine:
                with self._cond:
                    self._next += 1
                    self._cond.notify_all()
