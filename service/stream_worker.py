"""The Zenoh node's live-stream worker: camera and goal messages -> one trajectory per robot per 4 Hz slot.

Threads over one :class:`~service.stream.StreamProcessor`, overlapping so that both cores work at
saturation: the **decode thread** takes queued messages, sheds frames that waited too long, parses
them (JPEG or CDR camera messages, JSON or CDR goals), claims 4 Hz slots and decodes the taken JPEGs,
and hands each prepared step, numbered in arrival order, to ``stream_workers`` **model threads**.
A model thread runs the encoder on its step (batched across robots; onnxruntime releases the GIL,
so two steps' encoder runs overlap each other and the decoding), then waits for its step's turn
(:class:`~service.stream.Turnstile`) to update the windows, run the head on the due ones and publish the trajectories
(and, for ROS 2 robots, TwistStamped/Twist and Path) and goal acknowledgments: windows and answers
keep arrival order per robot. The first model thread also runs the watchdog. ``stream_workers=1``
is the node before model threads overlapped (one model thread, one decoding ahead of it).
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from service import ros2
from service.decode import decode_image, validate_goal, validate_velocity
from service.errors import InputError
from service.predict import encode_answer, stop_answer
from service.stream import (
    ARRIVAL,
    HEADER,
    CameraEvent,
    Decision,
    GoalEvent,
    Prepared,
    Stale,
    StepResult,
    StreamProcessor,
    Turnstile,
)
from service.zenoh_settings import ZenohSettings
from service.zenoh_workers import (
    CAMERA,
    TRAJECTORY,
    Publisher,
    cdr_encoding,
    check_robot,
    json_encoding,
    reply_err,
)

if TYPE_CHECKING:
    import zenoh

    from service.engine import Engine
    from service.ros2_keys import Ros2Mapping
    from service.settings import Settings

log = logging.getLogger(__name__)


@dataclass
class Raw:
    """A camera/goal message as received (parsed by the stream worker, not on Zenoh's thread)."""

    kind: str  # CAMERA | GOAL
    robot: str
    payload: bytes
    arrival: float  # time.monotonic()
    wall: float  # time.time()
    ros2: bool = False
    key: str = ""  # the ROS 2 key it arrived on (rmw_zenoh keys name the message type)
    query: zenoh.Query | None = None  # a goal sent as a query: replied to once the goal is in (or refused)


class StreamWorker:
    """The live stream: a decode thread and a model thread over one :class:`StreamProcessor`."""

    def __init__(self, engine: Engine, zs: ZenohSettings, settings: Settings, publisher: Publisher,
                 stats: dict[str, int], mappings: dict[str, Ros2Mapping]) -> None:
        self.engine = engine
        self.contract = engine.contract
        self.zs = zs
        self.settings = settings
        self.publisher = publisher
        self.stats = stats
        self.mappings = mappings
        self.queue: queue.Queue[Raw | None] = queue.Queue(zs.stream_queue)
        # One prepared batch waits while the model threads run: decode and inference overlap, and a
        # backlog stays in the raw queue, where the age check sheds it.
        self.handoff: queue.Queue[tuple[list[Raw], Prepared] | None] = queue.Queue(1)
        self.turns = Turnstile()
        self._seq = 0  # the next prepared step's number (the decode thread's, or step()'s caller's)
        # Camera messages received but not yet processed, per robot: a robot with frames in the queue is
        # not silent, however far behind the worker is, so the watchdog must not stop it.
        self._queued: dict[str, int] = {}
        self._queued_lock = threading.Lock()
        self.processor = StreamProcessor(
            engine.encode, engine.decode, self.decode_frame,
            n_frames=self.contract.input.n_frames, dt=self.contract.dt, watchdog_s=zs.watchdog_s,
            max_robots=zs.max_robots, max_batch=zs.stream_max_batch, takes_velocity=self.contract.takes_velocity,
        )
        self.processor.model = engine

    def set_engine(self, engine: Engine) -> None:
        """A hot reload: stream with ``engine`` from now on; every robot's window restarts (goals hold).

        Cached embeddings of the old encoder are dropped, never mixed with the new one's: each robot
        gets its next trajectory once τP new frames are in (``StreamProcessor.set_model``).
        """
        self.engine, self.contract = engine, engine.contract
        self.processor.set_model(engine.encode, engine.decode, engine, n_frames=engine.contract.input.n_frames,
                                 dt=engine.contract.dt, takes_velocity=engine.contract.takes_velocity)
        log.info("stream: %d robot window(s) restarted for the new model", len(self.processor.windows))

    # ---- intake (Zenoh's threads) --------------------------------------------------------------

    def enqueue(self, kind: str, robot: str, payload: bytes, is_ros2: bool, key: str = "",
                query: zenoh.Query | None = None) -> None:
        """Queue a camera/goal message (counted as overflow when the queue is full; a goal query is told so)."""
        try:
            self.queue.put_nowait(Raw(kind, robot, payload, time.monotonic(), time.time(), is_ros2, key, query))
        except queue.Full:
            self.stats["overflow"] += 1
            if query is not None:
                _answer(query, None, {"detail": "node is busy: too many stream messages waiting; retry later",
                                      "field": None})
            return
        if kind == CAMERA:
            with self._queued_lock:
                self._queued[robot] = self._queued.get(robot, 0) + 1

    def _dequeued(self, batch: list[Raw]) -> None:
        with self._queued_lock:
            for raw in batch:
                if raw.kind == CAMERA:
                    left = self._queued.get(raw.robot, 0) - 1
                    if left > 0:
                        self._queued[raw.robot] = left
                    else:
                        self._queued.pop(raw.robot, None)

    def _busy_robots(self) -> set[str]:
        with self._queued_lock:
            return set(self._queued)

    # ---- parsing and decoding ------------------------------------------------------------------

    def decode_frame(self, data: bytes | ros2.RawImage, field: str) -> np.ndarray:
        """One JPEG/PNG (or a checked ROS 2 raw Image) -> (H, W, 3) uint8 in the model's geometry, with the service's limits."""
        s = self.settings
        spec = self.contract.input
        if isinstance(data, ros2.RawImage):  # sizes checked at parse time against max_image_pixels
            return data.frame(spec.height, spec.width, field)
        if len(data) > s.max_image_bytes:
            raise InputError(field, f"image is {len(data)} bytes, above the limit of {s.max_image_bytes}")
        return decode_image(data, spec.height, spec.width, field=field, max_pixels=s.max_image_pixels)

    def parse(self, raw: Raw) -> CameraEvent | GoalEvent:
        """Bytes as received -> an event; InputError names the field."""
        check_robot(raw.robot)
        m = self.mappings.get(raw.robot) if raw.ros2 else None
        if raw.kind == CAMERA:
            if ros2.is_cdr(raw.payload):
                msgtype = m.camera_msgtype(raw.key) if m is not None else None  # None: a plain key, try both
                msg = ros2.decode_camera(raw.payload, self.settings.max_image_pixels, msgtype)
                if msg.stamp > 0:  # a driver that leaves stamps at 0 falls back to arrival time
                    return CameraEvent(raw.robot, msg.data, msg.stamp, HEADER, raw.arrival, msg.stamp)
                return CameraEvent(raw.robot, msg.data, raw.arrival, ARRIVAL, raw.arrival, raw.wall)
            if raw.ros2:
                raise InputError("camera", f"expected a CDR {ros2.COMPRESSED_IMAGE} or {ros2.IMAGE} on the ROS 2 camera key")
            return CameraEvent(raw.robot, raw.payload, raw.arrival, ARRIVAL, raw.arrival, raw.wall)
        if raw.ros2 or ros2.is_cdr(raw.payload):
            goal_msg = ros2.decode_goal(raw.payload, self.zs.ros2_frame_id,
                                        msgtype=m.goal_msgtype(raw.key) if m is not None else None)
            # A ROS 2 goal message carries no velocity: a model that takes one refuses it (validate_velocity).
            return GoalEvent(raw.robot, validate_goal(float(goal_msg.goal[0]), float(goal_msg.goal[1]), self.contract),
                             velocity=validate_velocity(None, self.contract, "goal.velocity"))
        try:
            body = json.loads(raw.payload)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError("goal", f"not valid JSON ({exc}); expected {{\"distance\": m, \"bearing\": rad}}") from None
        if not isinstance(body, dict) or not {"distance", "bearing"} <= set(body) <= {"distance", "bearing", "velocity"}:
            raise InputError("goal", "expected a JSON object {\"distance\": m, \"bearing\": rad} (with \"velocity\": "
                                     "[[v, ω], ...] for a model that takes it)")
        return GoalEvent(raw.robot, validate_goal(body["distance"], body["bearing"], self.contract),
                         velocity=validate_velocity(body.get("velocity"), self.contract, "goal.velocity"))

    def prepare(self, batch: list[Raw]) -> Prepared:
        """Shed late frames, parse, then claim slots and decode (the decode thread's half of a step)."""
        events: list[CameraEvent | GoalEvent] = []
        now = time.monotonic()
        for raw in batch:
            if raw.kind == CAMERA:
                self.stats["frames"] += 1
                if now - raw.arrival > self.zs.stream_max_age_s:
                    self.stats["frames_late"] += 1  # shed: its trajectory would come too late to use
                    continue
            try:
                event = self.parse(raw)
            except InputError as exc:
                if raw.query is not None:
                    _answer(raw.query, None, exc.to_body())
                else:
                    self.publisher.error(raw.robot, raw.kind, exc.to_body())
                continue
            if isinstance(event, GoalEvent):
                event.ack = raw.query
            events.append(event)
        if not self.engine.has_streaming and any(isinstance(e, CameraEvent) for e in events):
            for robot in sorted({e.robot for e in events if isinstance(e, CameraEvent)}):
                self.publisher.error(robot, CAMERA, {"detail": "camera: this model has no encoder.onnx/head.onnx "
                                                     "streaming pair; use the predict key", "field": "camera"})
            events = [e for e in events if isinstance(e, GoalEvent)]
        prep = self.processor.prepare(events)
        prep.seq, self._seq = self._seq, self._seq + 1  # numbered once prepared: every number reaches its turn
        return prep

    # ---- running and publishing ----------------------------------------------------------------

    def finish(self, prep: Prepared, cancel: Callable[[], bool]) -> None:
        """The encoder (overlapping other steps'), then in the step's turn windows, head and publishing."""
        encoded = False
        try:
            encoded = self.processor.encode_frames(prep, cancel)
        finally:  # a failed encoder run still passes its turn on, or every later step would wait for it
            with self.turns.turn(prep.seq, cancel) as mine:
                if mine and encoded:
                    self.publish(self.processor.complete(prep))

    def publish(self, result: StepResult) -> None:
        """A completed step's errors, trajectories and goal acknowledgments, with its counts."""
        self.stats["frames_taken"] += result.taken
        self.stats["frames_dropped"] += result.dropped
        for err in result.errors:
            body = {"detail": err.detail, "field": err.field}
            if err.ack is not None:
                _answer(err.ack, None, body)
            else:
                self.publisher.error(err.robot, err.source, body)
        engine = cast("Engine", result.model) if result.model is not None else self.engine  # the step's model
        for decision in result.decisions:
            self.publish_decision(decision, engine)
        for query, goal in result.acks:
            _answer(query, {"robot": goal.robot, "goal": {"distance": float(goal.goal[0]),
                                                          "bearing": float(goal.goal[1])},
                            "slot": result.goal_slots.get(goal.robot)}, None)

    def step(self, batch: list[Raw], cancel: Callable[[], bool] = lambda: False) -> None:
        """Both halves in the caller's thread (tests, and a node without its threads)."""
        try:
            self.finish(self.prepare(batch), cancel)
        finally:
            self._dequeued(batch)

    def stream_answer(self, decision: Decision, engine: Engine | None = None) -> dict[str, Any]:
        """A stream decision -> the ``/predict`` answer shape plus robot, source, stale, slot, stamp, held.

        ``engine``: the model that produced it (the step's pair; the current one by default).
        """
        engine = engine or self.engine
        body = encode_answer(decision.actions, engine.contract, engine.model_info, None, decision.timing_ms)
        body.update(robot=decision.robot, source="stream", stale=False, slot=decision.slot, stamp=decision.stamp,
                    held=decision.held)
        return body

    def publish_decision(self, decision: Decision, engine: Engine | None = None) -> None:
        """One slot's trajectory (and, for a ROS 2 robot, its TwistStamped/Twist and Path)."""
        body = self.stream_answer(decision, engine)
        self.publisher.trajectory(decision.robot, body)
        m = self.mappings.get(decision.robot)
        if m is not None:
            cmd = ros2.encode_cmd_vel(m.cmd_vel_type, body["linear"][0], body["angular"][0], decision.stamp, m.frame_id)
            self.publisher.bytes(m.cmd_vel_key, cmd, cdr_encoding())
            self.publisher.bytes(m.path_key, ros2.encode_path(np.asarray(body["waypoints"]), decision.stamp,
                                                              self.contract.dt, m.frame_id), cdr_encoding())

    def stop_answer(self, stale: Stale) -> dict[str, Any]:
        """The watchdog's stop: the answer shape with every velocity and waypoint 0, ``stale: true``."""
        body = stop_answer(self.contract, self.engine.model_info)
        body.update(robot=stale.robot, source="stream", stale=True, slot=None, stamp=stale.stamp, held=0,
                    silent_s=round(stale.silent_s, 3))
        return body

    def publish_stop(self, stale: Stale) -> None:
        """The watchdog's stop trajectory (and a zero TwistStamped/Twist, an empty Path for a ROS 2 robot)."""
        self.stats["stale"] += 1
        log.warning("robot %s: no frame for %.2f s; publishing a stop trajectory (stale)", stale.robot, stale.silent_s)
        self.publisher.json(f"{self.zs.prefix}/{stale.robot}/{TRAJECTORY}", self.stop_answer(stale))
        m = self.mappings.get(stale.robot)
        if m is not None:
            self.publisher.bytes(m.cmd_vel_key, ros2.encode_cmd_vel(m.cmd_vel_type, 0.0, 0.0, stale.stamp, m.frame_id),
                                 cdr_encoding())
            self.publisher.bytes(m.path_key, ros2.encode_path(np.zeros((0, 3)), stale.stamp, self.contract.dt,
                                                              m.frame_id), cdr_encoding())

    # ---- the threads -------------------------------------------------------------------------------

    def decode_loop(self, stop: threading.Event) -> None:
        """Take up to ``8 x stream_max_batch`` messages, prepare them, hand them to the model threads."""
        tick = min(0.05, self.zs.watchdog_s / 4.0)
        limit = 8 * self.zs.stream_max_batch  # messages per step; the rest wait for the next step
        while not stop.is_set():
            batch, end = _take(self.queue, limit, tick)
            if batch:
                try:
                    prep = self.prepare(batch)
                except Exception:
                    log.exception("stream decode failed (%d messages); the node carries on", len(batch))
                    self._dequeued(batch)
                else:
                    while not stop.is_set():
                        with contextlib.suppress(queue.Full):
                            self.handoff.put((batch, prep), timeout=tick)
                            break
            if end:
                break
        with contextlib.suppress(queue.Full):
            self.handoff.put_nowait(None)

    def model_loop(self, stop: threading.Event, watchdog: bool = True) -> None:
        """Run prepared batches and publish; with ``watchdog``, also the watchdog and forgetting silent robots."""
        tick = min(0.05, self.zs.watchdog_s / 4.0)
        last_forget = time.monotonic()
        while not stop.is_set():
            try:
                item = self.handoff.get(timeout=tick)
            except queue.Empty:
                item = ()  # type: ignore[assignment]
            if item is None:
                with contextlib.suppress(queue.Full):
                    self.handoff.put_nowait(None)  # the other model threads stop too
                return
            if item:
                batch, prep = item
                try:
                    self.finish(prep, stop.is_set)
                except Exception:
                    log.exception("stream step failed (%d messages); the node carries on", len(batch))
                finally:
                    self._dequeued(batch)
            now = time.monotonic()
            if not watchdog:
                continue
            for stale in self.processor.watchdog(now, busy=self._busy_robots()):
                self.publish_stop(stale)
            if now - last_forget > 1.0:
                for robot in self.processor.forget(self.zs.forget_s, now):
                    log.info("forgot the stream state of robot %s (silent for %.0f s)", robot, self.zs.forget_s)
                    self.publisher.drop(f"{self.zs.prefix}/{robot}/")
                last_forget = now


def _answer(query: zenoh.Query, body: dict[str, Any] | None, error: dict[str, Any] | None) -> None:
    """Reply to a goal query (``body``, or the error reply ``error``) and finalize it; a closed session is no error."""
    try:
        if error is not None:
            reply_err(query, error)
        else:
            query.reply(query.key_expr, json.dumps(body), encoding=json_encoding())
    except Exception as exc:
        log.debug("goal reply failed: %s", exc)
    finally:
        query.drop()


def _take(q: queue.Queue[Raw | None], limit: int, timeout: float) -> tuple[list[Raw], bool]:
    """Up to ``limit`` queued messages (waiting ``timeout`` for the first) -> (batch, saw the stop sentinel)."""
    batch: list[Raw] = []
    try:
        first = q.get(timeout=timeout)
        if first is None:
            return batch, True
        batch.append(first)
        while len(batch) < limit:
            nxt = q.get_nowait()
            if nxt is None:
                return batch, True
            batch.append(nxt)
    except queue.Empty:
        pass
    return batch, False
