"""The HTTP service: ``create_app(settings, engine=None)`` -> a FastAPI app serving one vanp model.

Routes (see docs/api.md): ``POST /predict`` (JSON with base64 frames, or multipart/form-data),
``GET /healthz``, ``GET /readyz``, ``GET /metadata``, ``GET /metrics``, OpenAPI at ``/docs``, and the
Open Inference Protocol v2 (``/v2/health/live``, ``/v2/health/ready``, ``/v2/models/{name}``,
``/v2/models/{name}/ready``, ``POST /v2/models/{name}/infer``).

The model loads (or, with ``VANP_MODEL_WAIT_S``, waits to appear) on a background thread, so probes
answer from the first moment; ``/readyz`` is 503 until it is loaded, its contract accepted and the
warm-up run done. Inference never runs on the event loop: decoding goes to the threadpool and
model runs go through the micro-batcher's worker threads.
"""

from __future__ import annotations

import asyncio
import functools
import hmac
import json
import logging
import os
import threading
import time
from collections.abc import Awaitable, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Any

import anyio.to_thread
import numpy as np
from anyio import CapacityLimiter
from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from export.contract import Contract
from service.batching import BatchResult, MicroBatcher, QueueFullError
from service.engine import Engine, ModelLoadError, resolve_model_path
from service.images import InputError, decode_frames
from service.metrics import ServiceMetrics
from service.schemas import (
    ErrorResponse,
    PredictInputs,
    PredictRequest,
    PredictResponse,
    input_error_from_validation,
    parse_predict_json,
    validate_goal,
)
from service.settings import Settings

log = logging.getLogger(__name__)

#: Called once the engine is ready (e.g. to start the in-process Zenoh node); may return a handle with close().
ReadyHook = Callable[[Engine, Settings], Any]
OIP_PREFIX = "/v2"
#: Largest batch one OIP infer request may carry.
OIP_MAX_BATCH = 64


class ApiError(Exception):
    """An HTTP error with a client-facing message (rendered as ``{"detail"}`` or, under /v2, ``{"error"}``)."""

    def __init__(self, status: int, detail: str, *, field: str | None = None, headers: dict[str, str] | None = None):
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.field = field
        self.headers = headers


@dataclass
class ServiceState:
    """What the routes need: settings, metrics, and (once ready) the engine and its batcher."""

    settings: Settings
    metrics: ServiceMetrics
    engine: Engine | None = None
    batcher: MicroBatcher | None = None
    ready: bool = False
    status: str = "starting"  # starting | waiting | loading | warming | ready | failed
    max_batch: int = 1  # the micro-batch limit in use (settings.max_batch, or less after autotuning)
    error: str | None = None
    handles: list[Any] = field(default_factory=list)
    loader: threading.Thread | None = None
    # Decoding is CPU-bound: more threads than cores only add GIL contention with the event loop.
    decode_limiter: CapacityLimiter = field(default_factory=lambda: CapacityLimiter(max(2, os.cpu_count() or 2)))
    closing: threading.Event = field(default_factory=threading.Event)


# --------------------------------------------------------------------------------------------
# Model loading (background thread)
# --------------------------------------------------------------------------------------------


def _load_model(state: ServiceState, preloaded: Engine | None, hooks: list[ReadyHook]) -> None:
    s = state.settings
    try:
        engine = preloaded
        if engine is None:
            deadline = time.monotonic() + s.model_wait_s
            while True:
                try:
                    resolve_model_path(s.model)
                    break
                except ModelLoadError:
                    if time.monotonic() >= deadline or state.closing.is_set():
                        raise
                    if state.status != "waiting":
                        log.info("waiting up to %.0f s for a model at %s", s.model_wait_s, s.model)
                    state.status = "waiting"
                    state.closing.wait(0.2)
            state.status = "loading"
            engine = _load_with_retry(s, deadline, state)
        state.metrics.model_load.set(engine.load_seconds)
        state.status = "warming"
        if s.warmup:
            sizes = tuple(sorted({1, s.max_batch}))
            engine.warmup(sizes)
        state.metrics.model_warmup.set(engine.warmup_seconds)
        state.metrics.model.info(engine.model_info.to_dict())
        max_batch = s.max_batch
        if s.batch_autotune and s.max_batch > 1:
            max_batch, seconds = engine.tune_batch(s.max_batch)
            log.info("batch autotune: per-sample ms %s -> max batch %d",
                     {b: round(t / b * 1e3, 3) for b, t in seconds.items()}, max_batch)
        state.max_batch = max_batch
        state.metrics.max_batch.set(max_batch)
        state.engine = engine
        state.batcher = MicroBatcher(
            engine.predict,
            max_batch=max_batch,
            max_wait_s=s.max_wait_ms / 1e3,
            workers=s.workers,
            max_queue=s.max_queue,
            metrics=state.metrics,
        )
        for hook in hooks:
            handle = hook(engine, s)
            if handle is not None:
                state.handles.append(handle)
        state.ready = True
        state.status = "ready"
        state.metrics.ready.set(1)
        log.info("ready: serving %s %s (batching up to %d, wait %.1f ms)", engine.model_info.name,
                 engine.model_info.version, max_batch, s.max_wait_ms)
    except Exception as exc:  # stay alive and not-ready, with one clear log line
        state.status = "failed"
        state.error = str(exc)
        log.error("model not loaded, service stays not-ready: %s", exc)


def _load_with_retry(s: Settings, deadline: float, state: ServiceState) -> Engine:
    """Load; while waiting for a model volume, a half-written file may fail to parse: retry until the deadline."""
    while True:
        try:
            return Engine.load(s.model, s)
        except ModelLoadError as exc:
            contract_refused = "contract" in str(exc)
            if contract_refused or time.monotonic() >= deadline or state.closing.is_set():
                raise
            state.closing.wait(0.5)


# --------------------------------------------------------------------------------------------
# ASGI middleware: body-size limit + request metrics
# --------------------------------------------------------------------------------------------


class _LimitAndObserve:
    """413 over the body limit (declared or streamed); counts every request by route template and status."""

    def __init__(self, app: ASGIApp, state: ServiceState) -> None:
        self.app = app
        self.state = state

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        limit = self.state.settings.max_body_bytes
        status = [500]
        oip = str(scope.get("path", "")).startswith(OIP_PREFIX)

        async def send_wrapper(message: Message) -> None:
            if message["type"] == "http.response.start":
                status[0] = int(message["status"])
            await send(message)

        try:
            declared = None
            for key, value in scope.get("headers", []):
                if key == b"content-length":
                    declared = value
            if declared is not None:
                try:
                    n = int(declared)
                except ValueError:
                    await _send_json(send_wrapper, 400, "Content-Length is not an integer", oip)
                    return
                if n > limit:
                    await _send_json(send_wrapper, 413, _too_large(n, limit), oip)
                    return
            received = 0

            async def limited_receive() -> Message:
                nonlocal received
                message = await receive()
                if message["type"] == "http.request":
                    received += len(message.get("body", b""))
                    if received > limit:
                        raise StarletteHTTPException(413, _too_large(received, limit))
                return message

            await self.app(scope, limited_receive, send_wrapper)
        finally:
            route = scope.get("route")
            path = getattr(route, "path", None) or "unmatched"
            self.state.metrics.observe_request(path, scope.get("method", ""), status[0], time.perf_counter() - t0)


def _too_large(n: int, limit: int) -> str:
    return f"request body is {'at least ' if n > limit else ''}{n} bytes, above the limit of {limit} bytes"


async def _send_json(send: Send, status: int, detail: str, oip: bool) -> None:
    body = json.dumps({"error": detail} if oip else {"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


# --------------------------------------------------------------------------------------------
# The app
# --------------------------------------------------------------------------------------------


def _inline_schema(model: type[PredictRequest]) -> dict[str, Any]:
    """A pydantic JSON schema with its $defs inlined (for a hand-written OpenAPI requestBody)."""
    schema = model.model_json_schema()
    defs = schema.pop("$defs", {})

    def walk(node: Any) -> Any:
        if isinstance(node, dict):
            if "$ref" in node:
                return walk(defs[node["$ref"].split("/")[-1]])
            return {k: walk(v) for k, v in node.items()}
        if isinstance(node, list):
            return [walk(v) for v in node]
        return node

    return walk(schema)  # type: ignore[no-any-return]


def _predict_openapi(n_frames: int) -> dict[str, Any]:
    return {
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {"schema": _inline_schema(PredictRequest)},
                "multipart/form-data": {
                    "schema": {
                        "type": "object",
                        "required": ["frames", "distance", "bearing"],
                        "properties": {
                            "frames": {"type": "array", "items": {"type": "string", "format": "binary"},
                                       "description": f"{n_frames} JPEG/PNG files, oldest first"},
                            "distance": {"type": "number", "description": "goal distance, m"},
                            "bearing": {"type": "number", "description": "goal bearing, rad (CCW positive)"},
                            "request_id": {"type": "string"},
                        },
                    }
                },
            },
        }
    }


def create_app(
    settings: Settings | None = None, engine: Engine | None = None, *, on_ready: list[ReadyHook] | None = None
) -> FastAPI:
    """The FastAPI app; loads ``settings.model`` in the background unless an ``engine`` is given."""
    settings = settings or Settings()
    state = ServiceState(settings=settings, metrics=ServiceMetrics())
    hooks = list(on_ready or [])

    @asynccontextmanager
    async def lifespan(app: FastAPI):  # type: ignore[no-untyped-def]
        state.loader = threading.Thread(target=_load_model, args=(state, engine, hooks), name="vanp-load", daemon=True)
        state.loader.start()
        yield
        state.closing.set()
        for handle in reversed(state.handles):
            try:
                handle.close()
            except Exception:
                log.exception("closing %r failed", handle)
        if state.batcher is not None:
            state.batcher.close()

    app = FastAPI(
        title="vanp",
        summary="VANP visual navigation policy: six camera frames + a local goal -> 20 velocity commands.",
        version=_package_version(),
        lifespan=lifespan,
    )
    app.state.vanp = state
    app.add_middleware(_LimitAndObserve, state=state)
    _install_error_handlers(app)

    async def require_token(request: Request) -> None:  # async: a sync dependency costs a thread hop
        token = settings.token
        if token is None:
            return
        scheme, _, value = request.headers.get("authorization", "").partition(" ")
        expected = token.get_secret_value().encode()
        if scheme.lower() != "bearer" or not hmac.compare_digest(value.strip().encode(), expected):
            raise ApiError(401, "missing or wrong bearer token (send 'Authorization: Bearer <token>')",
                           headers={"WWW-Authenticate": "Bearer"})

    def ready_engine() -> tuple[Engine, MicroBatcher]:
        if not state.ready or state.engine is None or state.batcher is None:
            reason = state.error or state.status
            raise ApiError(503, f"model not ready ({reason})", headers={"Retry-After": "1"})
        return state.engine, state.batcher

    auth = [Depends(require_token)]
    errors: dict[int | str, dict[str, Any]] = {
        code: {"model": ErrorResponse} for code in (400, 401, 413, 415, 422, 503)
    }

    # ---- probes and metadata ------------------------------------------------------------------
    # Probes and metadata are async: they never block, and a sync route would wait for a threadpool
    # thread, which under load competes with request decoding.

    @app.get("/healthz", tags=["probes"])
    async def healthz() -> dict[str, str]:
        """Liveness: the process is up (never touches the model)."""
        return {"status": "ok"}

    @app.get("/readyz", tags=["probes"], responses={503: {"description": "not ready yet (or the model was refused)"}})
    async def readyz() -> JSONResponse:
        """Readiness: 200 once the model is loaded, its contract accepted and warmed up; 503 before."""
        if state.ready and state.engine is not None:
            return JSONResponse({"status": "ready", "model": state.engine.model_info.to_dict()})
        return JSONResponse({"status": state.status, "detail": state.error}, status_code=503)

    @app.get("/metadata", tags=["model"], dependencies=auth, responses=errors)
    async def metadata() -> dict[str, Any]:
        """The model's contract and provenance, and the service's batching and input limits."""
        eng, _ = ready_engine()
        return {
            **eng.describe(),
            "service": {
                "max_batch": settings.max_batch,
                "max_batch_effective": state.max_batch,
                "batch_autotune": settings.batch_autotune,
                "max_wait_ms": settings.max_wait_ms,
                "workers": settings.workers,
                "max_body_bytes": settings.max_body_bytes,
                "max_image_pixels": settings.max_image_pixels,
                "max_image_bytes": settings.max_image_bytes,
                "auth": settings.token is not None,
            },
        }

    @app.get("/metrics", tags=["probes"], response_class=Response)
    def metrics() -> Response:
        """Prometheus text exposition."""
        return Response(state.metrics.render(), media_type=state.metrics.content_type)

    # ---- POST /predict ------------------------------------------------------------------------

    @app.post(
        "/predict",
        tags=["inference"],
        dependencies=auth,
        response_model=PredictResponse,
        responses=errors,
        openapi_extra=_predict_openapi(engine.contract.input.n_frames if engine else 6),
    )
    async def predict(request: Request) -> JSONResponse:
        """Six frames (oldest first) + a polar goal -> 20 (linear m/s, angular rad/s) commands and waypoints."""
        t0 = time.perf_counter()
        eng, batcher = ready_engine()
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        try:
            if ctype == "multipart/form-data":
                parse = await _read_multipart(request, eng.contract, settings)
            elif ctype in ("", "application/json") or ctype.endswith("+json"):
                parse = functools.partial(parse_predict_json, await request.body(), eng.contract,
                                          max_pixels=settings.max_image_pixels,
                                          max_image_bytes=settings.max_image_bytes)
            else:
                raise ApiError(415, f"Content-Type {ctype!r} is not accepted; send application/json "
                                    "or multipart/form-data")
            # One thread hop for decoding, and for inference too when the batcher is idle.
            inputs, t1, result = await anyio.to_thread.run_sync(
                functools.partial(_decode_then_run_if_idle, parse, batcher), limiter=state.decode_limiter)
        except InputError as exc:
            state.metrics.input_errors.labels(field=exc.field.split("[")[0].split(".")[0]).inc()
            raise
        if result is None:
            result = await _infer(batcher, inputs.frames, inputs.goal)
        t2 = time.perf_counter()
        timing = {
            "decode": round((t1 - t0) * 1e3, 3),
            "queue": round(result.queue_ms, 3),
            "inference": round(result.inference_ms, 3),
            "batch_size": float(result.batch_size),
            "total": round((t2 - t0) * 1e3, 3),
        }
        return JSONResponse(eng.answer(result.actions, inputs.request_id, timing))

    # ---- Open Inference Protocol v2 -----------------------------------------------------------

    def oip_model(name: str) -> tuple[Engine, MicroBatcher]:
        eng, batcher = ready_engine()
        if name != eng.model_info.name:
            raise ApiError(404, f"unknown model {name!r}; this server serves {eng.model_info.name!r}")
        return eng, batcher

    @app.get("/v2", tags=["open inference protocol"])
    async def oip_server() -> dict[str, Any]:
        """Server metadata."""
        return {"name": "vanp", "version": _package_version(), "extensions": []}

    @app.get("/v2/health/live", tags=["open inference protocol"])
    async def oip_live() -> dict[str, bool]:
        """Server liveness."""
        return {"live": True}

    @app.get("/v2/health/ready", tags=["open inference protocol"])
    async def oip_ready() -> JSONResponse:
        """Server readiness (200 and ready=true once the model is warmed up; 503 before)."""
        return JSONResponse({"ready": state.ready}, status_code=200 if state.ready else 503)

    @app.get("/v2/models/{name}", tags=["open inference protocol"], dependencies=auth)
    async def oip_metadata(name: str) -> dict[str, Any]:
        """Model metadata: input and output tensors (-1 = any batch)."""
        eng, _ = oip_model(name)
        c = eng.contract
        tf = c.actions.horizon
        return {
            "name": eng.model_info.name,
            "versions": [eng.model_info.version],
            "platform": "onnxruntime_onnx",
            "inputs": [
                {"name": c.io.frames_name, "datatype": "UINT8", "shape": [-1, *c.frames_shape]},
                {"name": c.io.goal_name, "datatype": "FP32", "shape": [-1, 2]},
            ],
            "outputs": [
                {"name": c.io.actions_name, "datatype": "FP32", "shape": [-1, tf, 2]},
                {"name": "velocities", "datatype": "FP32", "shape": [-1, tf, 2]},
            ],
        }

    @app.get("/v2/models/{name}/ready", tags=["open inference protocol"], dependencies=auth)
    async def oip_model_ready(name: str) -> JSONResponse:
        """Model readiness."""
        if not state.ready or state.engine is None:
            return JSONResponse({"name": name, "ready": False}, status_code=503)
        oip_model(name)
        return JSONResponse({"name": name, "ready": True})

    @app.post("/v2/models/{name}/infer", tags=["open inference protocol"], dependencies=auth)
    async def oip_infer(name: str, request: Request) -> JSONResponse:
        """Inputs ``frames`` (UINT8 [B, τP, H, W, 3], already in the model's geometry) and ``goal`` (FP32 [B, 2]).

        Outputs ``actions`` (normalized, FP32 [B, τF, 2]) and ``velocities`` (m/s, rad/s, FP32 [B, τF, 2]).
        """
        eng, batcher = oip_model(name)
        body = await request.body()
        parse = functools.partial(_parse_oip, body, eng.contract)
        req_id, frames, goal, wanted = await anyio.to_thread.run_sync(parse, limiter=state.decode_limiter)
        results = await asyncio.gather(*(_infer(batcher, frames[i], goal[i]) for i in range(frames.shape[0])))
        actions = np.stack([r.actions for r in results])  # (B, τF, 2)
        outputs = {eng.contract.io.actions_name: actions, "velocities": eng.velocities(actions)}
        unknown = [w for w in wanted if w not in outputs]
        if unknown:
            raise ApiError(400, f"outputs: unknown output(s) {unknown}; available {sorted(outputs)}")
        names = wanted or list(outputs)
        answer: dict[str, Any] = {
            "model_name": eng.model_info.name,
            "model_version": eng.model_info.version,
            "outputs": [
                {"name": n, "datatype": "FP32", "shape": list(outputs[n].shape),
                 "data": outputs[n].astype(np.float32).ravel().tolist()}
                for n in names
            ],
        }
        if req_id is not None:
            answer["id"] = req_id
        return JSONResponse(answer)

    return app


# --------------------------------------------------------------------------------------------
# Request parsing helpers
# --------------------------------------------------------------------------------------------


async def _infer(batcher: MicroBatcher, frames: np.ndarray, goal: np.ndarray) -> BatchResult:
    try:
        fut = batcher.submit(frames, goal)
    except QueueFullError as exc:
        raise ApiError(503, f"server busy: {exc}; retry shortly", headers={"Retry-After": "1"}) from None
    return await asyncio.wrap_future(fut)


async def _read_multipart(request: Request, contract: Contract, settings: Settings) -> Callable[[], PredictInputs]:
    """multipart/form-data: ``frames`` x τP files (oldest first), ``distance``, ``bearing``, optional ``request_id``.

    Reads and checks the form on the event loop; returns the (CPU-bound) image decoding for a worker thread.
    """
    n = contract.input.n_frames
    try:
        form = await request.form(max_files=n + 1, max_fields=8, max_part_size=64 * 1024)
    except StarletteHTTPException as exc:
        raise InputError("body", f"malformed multipart/form-data ({exc.detail})", status=400) from None
    try:
        allowed = {"frames", "distance", "bearing", "request_id"}
        unknown = sorted(set(form.keys()) - allowed)
        if unknown:
            raise InputError(unknown[0], "unknown form field (expected frames, distance, bearing, request_id)")
        for name in ("distance", "bearing"):
            if name not in form:
                raise InputError(name, "required form field is missing")
            if not isinstance(form[name], str):
                raise InputError(name, "expected a number, got a file")
        files = form.getlist("frames")
        if not files:
            raise InputError("frames", f"required: {n} files in fields named 'frames', oldest first")
        if len(files) != n:
            raise InputError("frames", f"expected exactly {n} frames (oldest first), got {len(files)}")
        raw: list[bytes] = []
        for i, item in enumerate(files):
            if not isinstance(item, UploadFile):
                raise InputError(f"frames[{i}]", "expected an uploaded file (curl -F frames=@frame.jpg)")
            if item.size is not None and item.size > settings.max_image_bytes:
                raise InputError(f"frames[{i}]", f"image is larger than the limit of {settings.max_image_bytes} bytes")
            raw.append(await item.read())
        request_id = form.get("request_id")
        if request_id is not None and (not isinstance(request_id, str) or len(request_id) > 128):
            raise InputError("request_id", "expected a string of at most 128 characters")
        goal = validate_goal(form["distance"], form["bearing"], contract, field="goal")
    finally:
        await form.close()
    rid = request_id if isinstance(request_id, str) else None

    def decode() -> PredictInputs:
        frames = decode_frames(raw, contract, max_pixels=settings.max_image_pixels)
        return PredictInputs(frames=frames, goal=goal, request_id=rid)

    return decode


def _decode_then_run_if_idle(
    parse: Callable[[], PredictInputs], batcher: MicroBatcher
) -> tuple[PredictInputs, float, BatchResult | None]:
    """In a worker thread: decode, then run at once if the batcher is idle -> (inputs, decoded at, result or None)."""
    inputs = parse()
    decoded = time.perf_counter()
    return inputs, decoded, batcher.run_if_idle(inputs.frames, inputs.goal)


def _parse_oip(body: bytes, contract: Contract) -> tuple[str | None, np.ndarray, np.ndarray, list[str]]:
    """OIP v2 JSON infer request -> (id, frames (B, τP, H, W, 3) uint8, goal (B, 2) float32, wanted outputs)."""
    try:
        req = json.loads(body)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ApiError(400, f"body: not valid JSON ({exc})") from None
    if not isinstance(req, dict):
        raise ApiError(400, "body: expected a JSON object with 'inputs'")
    req_id = req.get("id")
    if req_id is not None and not isinstance(req_id, str):
        raise ApiError(400, "id: expected a string")
    inputs = req.get("inputs")
    if not isinstance(inputs, list) or not inputs:
        raise ApiError(400, "inputs: expected a non-empty list of tensors")
    by_name: dict[str, dict[str, Any]] = {}
    for i, t in enumerate(inputs):
        if not isinstance(t, dict) or not isinstance(t.get("name"), str):
            raise ApiError(400, f"inputs[{i}]: expected an object with name, shape, datatype, data")
        by_name[t["name"]] = t
    io = contract.io
    expected = {io.frames_name: ("UINT8", (-1, *contract.frames_shape)), io.goal_name: ("FP32", (-1, 2))}
    unknown = sorted(set(by_name) - set(expected))
    if unknown:
        raise ApiError(400, f"inputs: unknown input(s) {unknown}; expected {sorted(expected)}")
    arrays: dict[str, np.ndarray] = {}
    for name, (dtype, shape) in expected.items():
        if name not in by_name:
            raise ApiError(400, f"inputs: missing input {name!r} ({dtype} {list(shape)})")
        arrays[name] = _oip_tensor(by_name[name], name, dtype, shape)
    frames, goal = arrays[io.frames_name], arrays[io.goal_name]
    if frames.shape[0] != goal.shape[0]:
        raise ApiError(400, f"inputs: {io.frames_name} has batch {frames.shape[0]} but {io.goal_name} has {goal.shape[0]}")
    goal = np.stack([validate_goal(float(d), float(b), contract, field=f"{io.goal_name}[{i}]")
                     for i, (d, b) in enumerate(goal)])
    wanted: list[str] = []
    outputs = req.get("outputs")
    if outputs is not None:
        if not isinstance(outputs, list) or not all(isinstance(o, dict) and isinstance(o.get("name"), str)
                                                    for o in outputs):
            raise ApiError(400, "outputs: expected a list of {\"name\": ...} objects")
        wanted = [o["name"] for o in outputs]
    return req_id, frames, goal, wanted


def _oip_tensor(t: dict[str, Any], name: str, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    if t.get("datatype") != dtype:
        raise ApiError(400, f"inputs.{name}: datatype must be {dtype}, got {t.get('datatype')!r}")
    got = t.get("shape")
    if (not isinstance(got, list) or len(got) != len(shape) or not all(isinstance(d, int) and d >= 0 for d in got)
            or any(e != -1 and g != e for g, e in zip(got, shape, strict=True))):
        raise ApiError(400, f"inputs.{name}: shape must be {[('B' if d == -1 else d) for d in shape]}, got {got!r}")
    if not 1 <= got[0] <= OIP_MAX_BATCH:
        raise ApiError(400, f"inputs.{name}: batch must be in [1, {OIP_MAX_BATCH}], got {got[0]}")
    data = t.get("data")
    if not isinstance(data, list):
        raise ApiError(400, f"inputs.{name}: data must be a (flat or nested) list of numbers")
    try:
        arr = np.asarray(data, dtype=np.float64).ravel()
    except (ValueError, TypeError):
        raise ApiError(400, f"inputs.{name}: data must contain only numbers") from None
    if arr.size != int(np.prod(got)):
        raise ApiError(400, f"inputs.{name}: data has {arr.size} values, shape {got} needs {int(np.prod(got))}")
    if not np.all(np.isfinite(arr)):
        raise ApiError(400, f"inputs.{name}: data must be finite")
    if dtype == "UINT8":
        if np.any((arr < 0) | (arr > 255) | (arr != np.round(arr))):
            raise ApiError(400, f"inputs.{name}: UINT8 data must be integers in [0, 255]")
        return arr.astype(np.uint8).reshape(got)  # (B, τP, H, W, 3)
    return arr.astype(np.float32).reshape(got)


# --------------------------------------------------------------------------------------------
# Error rendering
# --------------------------------------------------------------------------------------------


def _error_response(request: Request, status: int, detail: str, field: str | None = None,
                    headers: dict[str, str] | None = None) -> JSONResponse:
    if request.url.path.startswith(OIP_PREFIX):
        return JSONResponse({"error": detail}, status_code=status, headers=headers)
    body: dict[str, Any] = {"detail": detail}
    if field is not None:
        body["field"] = field
    return JSONResponse(body, status_code=status, headers=headers)


def _install_error_handlers(app: FastAPI) -> None:
    async def on_api_error(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, ApiError)
        return _error_response(request, exc.status, exc.detail, exc.field, exc.headers)

    async def on_input_error(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, InputError)
        status = exc.status  # 400: not even parseable; 422: well-formed but wrong
        if request.url.path.startswith(OIP_PREFIX):
            return JSONResponse({"error": str(exc)}, status_code=status)
        return JSONResponse(exc.to_body(), status_code=status)

    async def on_http_error(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, StarletteHTTPException)
        headers = dict(exc.headers) if exc.headers else None
        return _error_response(request, exc.status_code, str(exc.detail), headers=headers)

    async def on_validation(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, RequestValidationError)
        err = exc.errors()[0] if exc.errors() else {"loc": ("request",), "msg": "invalid"}
        loc = ".".join(str(p) for p in err.get("loc", ()))
        return _error_response(request, 422, f"{loc}: {err.get('msg')}", loc)

    async def on_unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return _error_response(request, 500, "internal server error (logged)")

    handlers: dict[Any, Callable[[Request, Exception], Awaitable[JSONResponse]]] = {
        ApiError: on_api_error,
        InputError: on_input_error,
        StarletteHTTPException: on_http_error,
        RequestValidationError: on_validation,
        Exception: on_unexpected,
    }
    for exc_type, handler in handlers.items():
        app.add_exception_handler(exc_type, handler)


def _package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("vanp")
    except PackageNotFoundError:
        return "0+unknown"


__all__ = ["ApiError", "ServiceState", "create_app", "input_error_from_validation"]
