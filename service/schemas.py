"""Wire shapes of the service (shared by HTTP and the Zenoh node) and the typed inputs they decode to.

``PredictRequest`` is the ``POST /predict`` JSON body and ``PredictResponse`` its answer (the Zenoh
predict reply and trajectory messages have the same shape); ``PredictInputs`` is one decoded request
(:mod:`service.decode` builds it). Pydantic models only: no validation code lives here, so a request
passes through this file without entering it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictFloat

from export.contract import ModelInfo

#: Longest ``request_id`` accepted (it is echoed back and logged, so it is bounded).
MAX_REQUEST_ID = 128


class Goal(BaseModel):
    """Local goal in the robot frame: polar coordinates (x forward, y left, CCW positive)."""

    # strict: JSON numbers only, as the schema says; lax mode read `false` as 0.0 and "4" as 4.0 (found by
    # schemathesis: a schema-violating body answered 200).
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)

    distance: float = Field(description="metres to the goal, >= 0 (and <= the model's max_distance)")
    bearing: float = Field(description="radians, counter-clockwise from straight ahead, in [-pi, pi]")


class PredictRequest(BaseModel):
    """``POST /predict`` JSON body."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "example": {
                "frames": ["<base64 JPEG, oldest>", "...", "...", "...", "...", "<base64 JPEG, newest>"],
                "goal": {"distance": 4.0, "bearing": 0.3},
                "request_id": "robot1-000042",
            }
        },
    )

    frames: list[str] = Field(description="τP base64-encoded JPEG/PNG images, oldest first (data: URLs accepted)")
    goal: Goal
    request_id: str | None = Field(default=None, max_length=MAX_REQUEST_ID, description="echoed back in the answer")
    velocity: list[list[StrictFloat]] | None = Field(
        default=None,
        description="τP [v m/s, ω rad/s] pairs, oldest first: the robot's odometry over each frame's period (its "
                    "forward displacement and heading change since the frame before, divided by dt). Required by a "
                    "model whose contract names io.velocity_name; other models ignore it",
    )


class PredictResponse(BaseModel):
    """``POST /predict`` answer: τF velocity commands in physical units and the integrated waypoints."""

    linear: list[float] = Field(description="τF linear velocities, m/s, dt apart, first = now")
    angular: list[float] = Field(description="τF angular velocities, rad/s (CCW positive)")
    dt: float = Field(description="seconds between steps (1 / model rate)")
    waypoints: list[list[float]] = Field(description="τF poses [x m, y m, yaw rad] in the current robot frame")
    model: ModelInfo
    request_id: str | None = None
    timing_ms: dict[str, float] | None = Field(default=None, description="server-side time per stage")


class ErrorResponse(BaseModel):
    """4xx/5xx body: ``detail`` names the field and what was expected."""

    detail: str
    field: str | None = None


class OipError(BaseModel):
    """Open Inference Protocol error body."""

    error: str


#: What each refusal means, for the OpenAPI schema (docs/api.md has the same table).
ERROR_DESCRIPTIONS = {
    400: "body not parseable (not JSON, empty, malformed multipart; OIP tensors of the wrong shape or type)",
    401: "VANP_TOKEN is set and 'Authorization: Bearer <token>' is missing or wrong",
    404: "unknown model name (this server serves one model)",
    413: "body over VANP_MAX_BODY_BYTES (Content-Length or streamed)",
    415: "Content-Type other than application/json or multipart/form-data",
    422: "well-formed but wrong: frame count, an image that does not decode, goal out of range, unknown field",
    503: "model not loaded yet (or refused), or the queue is full; retry after Retry-After seconds",
}


def error_responses(*codes: int, oip: bool = False) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for these status codes, each with its error body."""
    model = OipError if oip else ErrorResponse
    return {code: {"model": model, "description": ERROR_DESCRIPTIONS[code]} for code in codes}


class Health(BaseModel):
    """``GET /healthz``."""

    status: str = Field(description="always 'ok' while the process runs")


class Readiness(BaseModel):
    """``GET /readyz``: 200 once ready (with the model), 503 before (with the reason)."""

    status: str = Field(description="starting | waiting | loading | warming | ready | failed")
    model: ModelInfo | None = None
    detail: str | None = Field(default=None, description="why the model is not ready (failed)")


class Metadata(BaseModel):
    """``GET /metadata``: the model's contract and provenance, and the service's batching and limits."""

    model: ModelInfo
    contract: dict[str, Any]
    path: str | None
    providers: list[str]
    streaming: bool = Field(description="the artifact has the encoder.onnx/head.onnx streaming pair")
    max_batch: int | None = Field(description="the graph's fixed batch size, or null when dynamic")
    load_seconds: float
    warmup_seconds: float
    provenance: dict[str, str] = Field(description="every metadata entry outside the contract")
    service: dict[str, Any]


@dataclass(frozen=True)
class PredictInputs:
    """One validated request, ready for the engine."""

    frames: np.ndarray  # (τP, H, W, 3) uint8
    goal: np.ndarray  # (2,) float32 (distance m, bearing rad)
    request_id: str | None = None
    velocity: np.ndarray | None = None  # (τP, 2) float32 (v m/s, ω rad/s), for a model that takes it
