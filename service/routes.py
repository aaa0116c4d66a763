"""The HTTP service's own routes: probes, ``/metadata``, ``/metrics`` and ``POST /predict``, with their dependencies.

Typed dependencies (``Annotated`` aliases) hand each route what it needs: :data:`StateDep` (the
service state), :data:`ReadyDep` (the predictor, or 503 until the model is ready) and :data:`auth`
(the bearer token, when one is configured). ``POST /predict`` only reads the request (JSON or
multipart/form-data) and hands it to :class:`~service.predict.Predictor`, the path Zenoh takes too.
"""

from __future__ import annotations

import functools
import hmac
import json
import time
from collections.abc import Callable
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Header, Request
from fastapi.responses import JSONResponse, Response
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.errors import ApiError, InputError
from service.predict import Predictor
from service.schemas import (
    MAX_REQUEST_ID,
    ErrorResponse,
    Health,
    Metadata,
    PredictInputs,
    PredictResponse,
    Readiness,
    error_responses,
)
from service.settings import Settings
from service.state import ServiceState

#: Form fields of a multipart ``/predict`` (besides τP ``frames`` files).
FORM_FIELDS = ("frames", "distance", "bearing", "request_id", "velocity")
#: Size of one non-file multipart field (a number or a request id): anything larger is not one.
MAX_FORM_FIELD_BYTES = 64 * 1024


def state_of(request: Request) -> ServiceState:
    """The app's :class:`ServiceState` (a plain function: the dependencies below call it, not ``Depends``)."""
    state: ServiceState = request.app.state.vanp
    return state


async def get_state(request: Request) -> ServiceState:  # async: a sync dependency costs a thread hop
    """The app's :class:`ServiceState`."""
    return state_of(request)


StateDep = Annotated[ServiceState, Depends(get_state)]

# ready_predictor and require_token read the state from the request themselves rather than depend on StateDep:
# FastAPI solves every sub-dependency of every request anew, so a flat tree is the cheaper one on the hot path
# (the routes still take the state as StateDep).


async def ready_predictor(request: Request) -> Predictor:
    """The predictor once the model is ready; 503 (``Retry-After: 1``) before. The request keeps this one
    to its end, whatever a hot reload swaps in meanwhile (:mod:`service.reload`)."""
    state = state_of(request)
    predictor = state.slot.current if state.ready else None
    if predictor is None:
        raise ApiError(503, f"model not ready ({state.error or state.status})", headers={"Retry-After": "1"})
    return predictor


ReadyDep = Annotated[Predictor, Depends(ready_predictor)]


async def require_token(request: Request, authorization: Annotated[str | None, Header()] = None) -> None:
    """401 unless ``Authorization: Bearer <token>`` matches ``VANP_TOKEN`` (constant-time); open when unset."""
    token = state_of(request).settings.token
    if token is None:
        return
    scheme, _, value = (authorization or "").partition(" ")
    expected = token.get_secret_value().encode()
    if scheme.lower() != "bearer" or not hmac.compare_digest(value.strip().encode(), expected):
        raise ApiError(401, "missing or wrong bearer token (send 'Authorization: Bearer <token>')",
                       headers={"WWW-Authenticate": "Bearer"})


auth = [Depends(require_token)]
router = APIRouter()

# Probes and metadata are async: they never block, and a sync route would wait for a threadpool
# thread, which under load competes with request decoding.


@router.get("/healthz", tags=["probes"], response_model=Health)
async def healthz() -> Health:
    """Liveness: the process is up (never touches the model)."""
    return Health(status="ok")


@router.get("/readyz", tags=["probes"], response_model=Readiness,
            responses={503: {"model": Readiness, "description": "not ready yet (or the model was refused)"}})
async def readyz(state: StateDep) -> JSONResponse:
    """Readiness: 200 once the model is loaded, its contract accepted and warmed up; 503 before."""
    if state.ready and state.engine is not None:
        return JSONResponse({"status": "ready", "model": state.engine.model_info.to_dict()})
    return JSONResponse({"status": state.status, "detail": state.error}, status_code=503)


@router.get("/metadata", tags=["model"], dependencies=auth, response_model=Metadata,
            responses=error_responses(401, 503))
async def metadata(state: StateDep, predictor: ReadyDep) -> Metadata:
    """The model's contract and provenance, and the service's batching and input limits."""
    s = state.settings
    service = {
        "max_batch": s.max_batch, "max_batch_effective": state.max_batch, "batch_autotune": s.batch_autotune,
        "max_wait_ms": s.max_wait_ms, "workers": s.workers, "max_body_bytes": s.max_body_bytes,
        "max_image_pixels": s.max_image_pixels, "max_image_bytes": s.max_image_bytes, "auth": s.token is not None,
        "last_reload": state.last_reload,  # {"result": ok|failed, "path", "detail"} or None (service.reload)
    }
    return Metadata(**predictor.engine.describe(), service=service)


@router.get("/metrics", tags=["probes"], response_class=Response)
async def metrics(state: StateDep) -> Response:
    """Prometheus text exposition."""
    return Response(state.metrics.render(), media_type=state.metrics.content_type)


@router.post("/predict", tags=["inference"], dependencies=auth, response_model=PredictResponse,
             responses=error_responses(400, 401, 413, 415, 422, 503))
async def predict(request: Request, state: StateDep, predictor: ReadyDep) -> PredictResponse:
    """Six frames (oldest first) + a polar goal -> 20 (linear m/s, angular rad/s) commands and waypoints."""
    arrived = time.perf_counter()
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    try:
        with predictor.inline.track():  # in flight from here: while its body arrives, others do not run inline
            if ctype == "multipart/form-data":
                parse = await _read_multipart(request, predictor, state.settings)
            elif ctype in ("", "application/json") or ctype.endswith("+json"):
                parse = functools.partial(predictor.decode_json, await request.body())
            else:
                raise ApiError(415, f"Content-Type {ctype!r} is not accepted; send application/json "
                                    "or multipart/form-data")
            declared = request.headers.get("content-length", "")  # the middleware has refused a malformed one
            answer = await predictor.answer_async(parse, state.decode_limiter, arrived,
                                                  int(declared) if declared.isdigit() else None)
    except InputError as exc:
        state.metrics.input_errors.labels(field=exc.field.split("[")[0].split(".")[0]).inc()
        raise
    return PredictResponse.model_validate(answer)


async def _read_multipart(request: Request, predictor: Predictor, settings: Settings) -> Callable[[], PredictInputs]:
    """multipart/form-data: ``frames`` x τP files (oldest first), ``distance``, ``bearing``, optional ``request_id``.

    Reads and checks the form on the event loop; returns the (CPU-bound) decoding for a worker thread (or the
    event loop, for a lone request to a fast model: :mod:`service.inline`).
    """
    n = predictor.contract.input.n_frames
    try:
        form = await request.form(max_files=n + 1, max_fields=8, max_part_size=MAX_FORM_FIELD_BYTES)
    except StarletteHTTPException as exc:
        raise InputError("body", f"malformed multipart/form-data ({exc.detail})", status=400) from None
    try:
        unknown = sorted(set(form.keys()) - set(FORM_FIELDS))
        if unknown:
            raise InputError(unknown[0], "unknown form field (expected frames, distance, bearing, request_id, velocity)")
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
        request_id: Any = form.get("request_id")
        if request_id is not None and (not isinstance(request_id, str) or len(request_id) > MAX_REQUEST_ID):
            raise InputError("request_id", f"expected a string of at most {MAX_REQUEST_ID} characters")
        distance, bearing = form["distance"], form["bearing"]
        predictor.decode_goal(distance, bearing)  # refuse a bad goal before decoding any image
        velocity = _form_velocity(form.get("velocity"))
    finally:
        await form.close()
    return functools.partial(predictor.decode_parts, raw, distance, bearing, request_id, velocity)


def _form_velocity(value: Any) -> Any:
    """The optional ``velocity`` form field: a JSON list of [v, ω] pairs (validated with the JSON body's rule)."""
    if value is None:
        return None
    if not isinstance(value, str):
        raise InputError("velocity", "expected a JSON list of [v, ω] pairs, got a file")
    try:
        return json.loads(value)
    except ValueError:
        raise InputError("velocity", "expected a JSON list of [v, ω] pairs, e.g. [[0.5, 0.1], ...]") from None


__all__ = ["ErrorResponse", "ReadyDep", "StateDep", "auth", "router"]
