"""The vanp Zenoh node: the HTTP service's question, asked over Zenoh, plus live camera streams.

Keys (``<prefix>`` defaults to ``vanp``; ``<robot>`` is one key chunk; ``docs/api.md`` has examples):

- ``<prefix>/<robot>/predict``: queryable. Payload = the ``POST /predict`` JSON body; reply = the
  ``/predict`` JSON answer (the HTTP route's path: :class:`~service.predict.Predictor`, through the
  same micro-batcher when the node runs inside ``vanp-serve``), or an error reply ``{"detail", "field"}``.
- ``<prefix>/<robot>/observation`` -> ``<prefix>/<robot>/trajectory``: the same JSON over pub/sub;
  answers carry ``"source": "observation"`` and ``"stale": false``.
- ``<prefix>/<robot>/camera`` (one JPEG/PNG per message, or a CDR ``sensor_msgs/msg/CompressedImage``)
  and ``<prefix>/<robot>/goal`` (JSON ``{"distance", "bearing"}``, the latest holds): the robot's
  live stream, sampled at the model rate into a window of cached embeddings
  (:mod:`service.stream`); one answer per 4 Hz slot on the trajectory key (``"source": "stream"``).
  A goal sent as a query (``get`` on the goal key) is answered once it is in: ``{"robot", "goal",
  "slot"}`` (``slot``: the waiting slot it answered, else null), or an error reply.
- ``<prefix>/<robot>/error``: malformed observations, frames or goals (``{"detail", "field", "source"}``).
- Watchdog: a streaming robot without a frame for ``watchdog_s`` gets a stop answer (all
  velocities 0) with ``"stale": true``.
- ``<prefix>/_nodes/<zid>``: liveliness token of each running node; ``<prefix>/_nodes/<zid>/health``
  answers a JSON status (``vanp-zenoh --check`` asks it).
- ROS 2 (``ros2`` setting): CDR camera (CompressedImage or Image) and goal in, CDR TwistStamped (or Twist)
  + Path out, under each robot's namespace, through zenoh-bridge-ros2dds or rmw_zenoh's own keys
  (``ros2_transport``; :mod:`service.ros2`, :mod:`service.rmw_zenoh`).

This module declares the keys and routes what arrives; the work is in :mod:`service.zenoh_workers`
and the session in :mod:`service.zenoh_session`. Threads: Zenoh callbacks only enqueue (no Zenoh
calls inside them, no heavy work on Zenoh's threads); ``request_workers`` threads answer queries and
observations through the predictor's micro-batcher; the stream's decode thread and ``stream_workers``
model threads overlap JPEG decoding with encoder/head runs (batched across robots; encoder runs overlap
each other too) and run the watchdog (:mod:`service.stream_worker`); a monitor
logs connection changes (Zenoh itself reconnects to ``connect`` endpoints when a peer or router comes
back, and re-announces the node's declarations). :meth:`ZenohNode.close` closes the session (an
unclosed session with callbacks hangs interpreter exit) and joins every thread.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from export.contract import Contract
from service import rmw_zenoh, ros2
from service.engine import Engine
from service.errors import ModelLoadError, NodeError
from service.predict import Predictor
from service.reload import PredictorSlot, ReloadBusy, build_predictor, describe
from service.ros2_keys import Ros2Mapping
from service.settings import Settings
from service.stream_worker import Raw, StreamWorker
from service.zenoh_session import NODES, Monitor, check, open_session, write_status, zenoh_config
from service.zenoh_settings import ZenohSettings
from service.zenoh_workers import (
    CAMERA,
    GOAL,
    OBSERVATION,
    PREDICT,
    Publisher,
    RequestWorker,
    json_encoding,
    new_stats,
)

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)


class ZenohNode:
    """One Zenoh session serving one model; start with :meth:`start` (or ``with``), stop with :meth:`close`.

    ``model`` is a :class:`~service.reload.PredictorSlot` to share (``vanp-serve --zenoh``: HTTP and Zenoh
    requests batch together and the node follows the app's reloads), a :class:`~service.predict.Predictor`
    or an :class:`~service.engine.Engine` (the node then gets a slot, and for an engine a predictor, of its
    own). :meth:`reload` (``vanp-zenoh`` on SIGHUP) swaps in a new model; on every swap the stream's
    windows restart, so no trajectory mixes the old encoder's embeddings with the new model.
    """

    def __init__(self, model: Engine | Predictor | PredictorSlot, zenoh_settings: ZenohSettings | None = None,
                 settings: Settings | None = None) -> None:
        self.zs = zenoh_settings or ZenohSettings()
        self.settings = settings or Settings()
        self._own_predictor = isinstance(model, Engine)
        if isinstance(model, PredictorSlot):
            self.slot = model
        else:
            self.slot = PredictorSlot(Predictor(model, self.settings) if isinstance(model, Engine) else model)
        if self.slot.current is None:
            raise ValueError("ZenohNode needs a loaded model (the slot is empty)")
        self.mappings = ros2_mappings(self.zs)
        self.session: zenoh.Session | None = None
        self.zid = ""
        self.graph: rmw_zenoh.Graph | None = None  # rmw_zenoh transport: the node's ROS 2 graph presence
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._entities: list[Any] = []  # keep declared entities referenced for the session's lifetime
        self._closed = False
        self._started = 0.0
        self.monitor: Monitor | None = None
        #: Counters for the health reply and the benchmark.
        self.stats = new_stats()
        #: The last reload's outcome for the health reply: {"result": ok|failed, "path", "detail"}.
        self.last_reload: dict[str, Any] | None = None
        self._reload_lock = threading.Lock()
        self.publisher = Publisher(self.zs.prefix, self.stats, self._stop)
        self.requests = RequestWorker(self.slot, self.publisher, self.stats, self.settings.max_body_bytes,
                                      self.zs.request_queue)
        self.stream = StreamWorker(self.engine, self.zs, self.settings, self.publisher, self.stats, self.mappings)
        self.processor = self.stream.processor
        self.slot.on_swap(self._swapped)

    @property
    def predictor(self) -> Predictor:
        """The predictor new requests get."""
        p = self.slot.current
        assert p is not None  # checked at construction; only close() empties an owned slot
        return p

    @property
    def engine(self) -> Engine:
        """The engine serving now."""
        return self.predictor.engine

    @property
    def contract(self) -> Contract:
        """The serving model's contract."""
        return self.engine.contract

    def _swapped(self, new: Predictor) -> None:
        self.stream.set_engine(new.engine)

    def reload(self, path: Path | None = None) -> dict[str, Any]:
        """Load ``path`` (default ``settings.model``) beside the serving model, warm it up, swap it in.

        On failure (ModelLoadError, or ReloadBusy while another reload runs) the old model keeps serving
        and the health reply's ``last_reload`` says why.
        """
        if not self._reload_lock.acquire(blocking=False):
            raise ReloadBusy("a reload is already in progress")
        try:
            path = path or self.settings.model
            before = self.engine.model_info.to_dict()
            try:
                new = build_predictor(path, self.settings)
            except ModelLoadError as exc:
                self.last_reload = {"result": "failed", "path": str(path), "detail": str(exc)}
                log.error("reload of %s failed; still serving %s: %s", path, describe(before), exc)
                raise
            self.slot.swap(new)
            self.last_reload = {"result": "ok", "path": str(path), "detail": None}
            log.info("reloaded: serving %s from %s (was %s)", describe(new.engine.model_info.to_dict()), path,
                     describe(before))
            return self.last_reload
        finally:
            self._reload_lock.release()

    @property
    def connected(self) -> bool:
        """True while the session has at least one router or peer."""
        return self.monitor is not None and self.monitor.connected

    # ---- lifecycle -----------------------------------------------------------------------------

    def start(self) -> ZenohNode:
        """Open the session, declare every key, start the workers."""
        self.session = open_session(self.zs, self._stop)
        try:
            self.zid = str(self.session.info.zid())
            self.graph = self._ros2_graph()
            self._declare(self.session)
        except Exception:
            self.session.close()
            raise
        self.publisher.session = self.session
        if self.graph is not None:
            self.publisher.attachments = self.graph.attachment
        self.monitor = Monitor(self.session, self.zs, self.zid)
        self._started = time.monotonic()
        if self.zs.status_file is not None:
            write_status(self.zs.status_file, {"zid": self.zid, "pid": os.getpid(), "prefix": self.zs.prefix})
        for i in range(self.zs.request_workers):
            self._spawn(self.requests.run, f"vanp-zenoh-request-{i}")
        self._spawn(self.stream.decode_loop, "vanp-zenoh-stream-decode")
        for i in range(self.zs.stream_workers):  # the first one also runs the watchdog
            self._spawn(functools.partial(self.stream.model_loop, watchdog=i == 0), f"vanp-zenoh-stream-model-{i}")
        self._spawn(self.monitor.run, "vanp-zenoh-monitor")
        log.info("Zenoh node %s serving %s on %s/%s/{predict,observation,camera,goal}%s", self.zid,
                 self.engine.model_info.name, self.zs.prefix, "|".join(self.zs.robots) or "*",
                 "; ROS 2: " + ", ".join(f"{r}={m.namespace or '/'}" for r, m in self.mappings.items())
                 if self.mappings else "")
        if self.mappings:
            log.info("ROS 2 over %s: cmd_vel as %s (the default changed from Twist to TwistStamped, stamped "
                     "with the frame's time in frame %r; VANP_ZENOH_ROS2_CMD_VEL_TYPE=Twist keeps the old "
                     "message); goals must be in frame %r", self.zs.ros2_transport, self.zs.ros2_cmd_vel_type,
                     self.zs.ros2_frame_id, self.zs.ros2_frame_id)
        return self

    def _ros2_graph(self) -> rmw_zenoh.Graph | None:
        """rmw_zenoh: one ROS node per ROS 2 robot, with its liveliness tokens and publisher attachments."""
        if self.zs.ros2_transport != "rmw_zenoh" or not self.mappings:
            return None
        graph = rmw_zenoh.Graph(self.zs.ros2_domain_id, self.zs.ros2_distro, self.zid)
        for m in self.mappings.values():
            graph.add_node("/" + m.namespace if m.namespace else "/", self.zs.ros2_node_name, m.endpoints())
        return graph

    def _spawn(self, target: Callable[[threading.Event], None], name: str) -> None:
        t = threading.Thread(target=target, args=(self._stop,), name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def _declare(self, s: zenoh.Session) -> None:
        p = self.zs.prefix
        ent = self._entities
        ent.append(s.liveliness().declare_token(f"{p}/{NODES}/{self.zid}"))
        ent.append(s.declare_queryable(f"{p}/{NODES}/{self.zid}/health", self._on_health))
        for chunk in list(self.zs.robots) or ["*"]:
            ent.append(s.declare_queryable(f"{p}/{chunk}/{PREDICT}", self.requests.on_query))
            ent.append(s.declare_subscriber(f"{p}/{chunk}/{OBSERVATION}", self.requests.on_observation))
            ent.append(s.declare_subscriber(f"{p}/{chunk}/{CAMERA}", self._on_stream(CAMERA)))
            ent.append(s.declare_subscriber(f"{p}/{chunk}/{GOAL}", self._on_stream(GOAL)))
            ent.append(s.declare_queryable(f"{p}/{chunk}/{GOAL}", self._on_goal_query))  # a goal with its ack
        for robot, m in self.mappings.items():
            ent.append(s.declare_subscriber(m.camera_key, self._on_stream(CAMERA, robot)))
            ent.append(s.declare_subscriber(m.goal_key, self._on_stream(GOAL, robot)))
        for token in self.graph.tokens if self.graph is not None else []:
            ent.append(s.liveliness().declare_token(token))  # rmw_zenoh's graph: `ros2 topic list` sees the node

    def close(self, timeout: float = 5.0) -> None:
        """Close the session (unblocks everything), stop and join the workers. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self.session is not None:
            try:
                self.session.close()
            except Exception as exc:  # closing twice or a broken transport must not block shutdown
                log.debug("session close: %s", exc)
        for _ in range(self.zs.request_workers):
            _put_sentinel(self.requests.queue)
        _put_sentinel(self.stream.queue)
        deadline = time.monotonic() + timeout
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
            if t.is_alive():
                log.warning("thread %s did not stop within %.1f s", t.name, timeout)
        if self._own_predictor:
            self.slot.close()
        if self.zs.status_file is not None:
            with contextlib.suppress(OSError):
                self.zs.status_file.unlink()
        log.info("Zenoh node %s closed", self.zid)

    def __enter__(self) -> ZenohNode:
        return self.start() if self.session is None else self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait(self, stop: threading.Event, reload: threading.Event | None = None) -> None:
        """Block until ``stop`` is set (the CLI's main loop); each time ``reload`` is set (SIGHUP), reload
        ``settings.model`` on a thread of its own."""
        while not stop.wait(0.2):
            if reload is not None and reload.is_set():
                reload.clear()
                threading.Thread(target=self.reload_logged, name="vanp-zenoh-reload", daemon=True).start()

    def reload_logged(self) -> None:
        """:meth:`reload` of ``settings.model`` with every outcome logged (SIGHUP)."""
        try:
            self.reload()
        except (ReloadBusy, ModelLoadError) as exc:
            log.error("SIGHUP reload not done: %s", exc)
        except Exception:
            log.exception("SIGHUP reload failed unexpectedly; the old model keeps serving")

    # ---- Zenoh callbacks: enqueue only ---------------------------------------------------------

    def _on_stream(self, kind: str, robot: str | None = None) -> Callable[[zenoh.Sample], None]:
        """Subscriber callback for camera/goal messages; a ROS 2 bridged key names its ``robot`` (not in the key)."""

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            who = robot if robot is not None else self.requests.robot_of(key)
            # A ROS 2 sample keeps its key: under rmw_zenoh the key names the message type.
            self.stream.enqueue(kind, who, sample.payload.to_bytes(), robot is not None, key if robot is not None else "")

        return on_sample

    def _on_goal_query(self, query: zenoh.Query) -> None:
        """A ``get`` on ``<prefix>/<robot>/goal`` with a goal: queued as a goal, replied to once it is in."""
        payload = query.payload.to_bytes() if query.payload is not None else b""
        self.stream.enqueue(GOAL, self.requests.robot_of(str(query.key_expr)), payload, False, query=query)

    def _on_health(self, query: zenoh.Query) -> None:
        # Small and non-blocking, so it answers on Zenoh's thread (reply inside a callback is fine).
        try:
            query.reply(query.key_expr, json.dumps(self.health()), encoding=json_encoding())
        except Exception as exc:
            log.debug("health reply failed: %s", exc)

    def health(self) -> dict[str, Any]:
        """The node's status (the health queryable's answer)."""
        alive = all(t.is_alive() for t in self._threads) and not self._closed
        return {
            "ready": alive,
            "node": self.zid,
            "prefix": self.zs.prefix,
            "robots": list(self.zs.robots) or "*",
            "streaming_robots": len(self.processor.windows),
            "streaming": self.engine.has_streaming,
            "model": self.engine.model_info.to_dict(),
            "last_reload": self.last_reload,
            "uptime_s": round(time.monotonic() - self._started, 3),
            "stats": dict(self.stats),
        }

    # ---- for tests and benchmarks ----------------------------------------------------------------

    def predict_answer(self, payload: bytes | None, queued_at: float | None = None) -> dict[str, Any]:
        """The ``/predict`` answer for a JSON body, in the caller's thread (InputError for bad input)."""
        return self.requests.answer(payload, queued_at)

    def stream_step(self, batch: list[Raw]) -> None:
        """Process received camera/goal messages in the caller's thread (what the stream threads do)."""
        self.stream.step(batch, self._stop.is_set)


def ros2_mappings(zs: ZenohSettings) -> dict[str, Ros2Mapping]:
    """Each ROS 2 robot's mapping (topics, base frame, transport, message types) from the settings."""
    camera = None if zs.ros2_camera_type == "auto" else ros2.CAMERA_TYPES[zs.ros2_camera_type]
    return {
        robot: Ros2Mapping(
            robot, ns, zs.ros2_camera_topic, zs.ros2_goal_topic, zs.ros2_cmd_vel_topic, zs.ros2_path_topic,
            zs.ros2_frame_id, zs.ros2_transport, ros2.CMD_VEL_TYPES[zs.ros2_cmd_vel_type], camera,
            zs.ros2_domain_id, zs.ros2_distro,
        )
        for robot, ns in zs.ros2.items()
    }


def _put_sentinel(q: queue.Queue[Any]) -> None:
    """Wake a worker even when its queue is full (drop one waiting item for the sentinel)."""
    while True:
        try:
            q.put_nowait(None)
            return
        except queue.Full:
            with contextlib.suppress(queue.Empty):
                q.get_nowait()


def start_in_process(model: Engine | Predictor | PredictorSlot, settings: Settings | None = None,
                     zenoh_settings: ZenohSettings | None = None) -> ZenohNode:
    """Start a node next to the HTTP app (``vanp-serve --zenoh``; the app's ready hook passes its predictor
    slot, so both transports share one model, one micro-batcher and every reload); call ``.close()`` at shutdown.

    Zenoh settings come from ``VANP_ZENOH_*`` unless given.
    """
    return ZenohNode(model, zenoh_settings or ZenohSettings(), settings).start()


def run_node(model: Engine | Predictor | PredictorSlot, zenoh_settings: ZenohSettings, settings: Settings | None,
             stop: threading.Event, reload: threading.Event | None = None) -> int:
    """Serve until ``stop`` is set, reloading the model whenever ``reload`` is set; always closes the
    session. Returns the exit code."""
    with ZenohNode(model, zenoh_settings, settings) as node:
        node.wait(stop, reload)
    return 0


__all__ = ["NodeError", "ZenohNode", "ZenohSettings", "check", "run_node", "start_in_process", "zenoh_config"]
