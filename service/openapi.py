"""The OpenAPI schema of the HTTP service: what ``POST /predict`` accepts, stated for the loaded model.

FastAPI's generated schema, with the ``/predict`` request body written out: JSON (``frames`` as
exactly τP base64 strings, τP from the loaded model's contract) or multipart/form-data (τP files,
the goal fields, the per-part limits of :class:`~service.settings.Settings`). Every route's
refusals are declared with their error bodies in :mod:`service.routes` and :mod:`service.oip`.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from service.routes import FORM_FIELDS, MAX_FORM_FIELD_BYTES
from service.schemas import MAX_REQUEST_ID, PredictRequest
from service.settings import Settings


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


def _frames_schema(n_frames: int | None, item: dict[str, Any], what: str) -> dict[str, Any]:
    schema: dict[str, Any] = {"type": "array", "items": item}
    if n_frames is not None:
        schema.update(minItems=n_frames, maxItems=n_frames)
    count = f"exactly {n_frames}" if n_frames is not None else "τP (the loaded model's frame count; 6 for vanp)"
    schema["description"] = f"{count} {what}, oldest first"
    return schema


#: A real 1x1 grey PNG: the example body is one the server answers (a placeholder string is not valid base64).
EXAMPLE_FRAME = "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAIAAACQd1PeAAAADElEQVR4nGNoaGgAAAMEAYFL09IQAAAAAElFTkSuQmCC"


def request_body(n_frames: int | None, settings: Settings) -> dict[str, Any]:
    """The ``/predict`` requestBody for a model taking ``n_frames`` frames (None: not loaded yet)."""
    json_schema = _inline_schema(PredictRequest)
    json_schema["example"] = {**json_schema.get("example", {}), "frames": [EXAMPLE_FRAME] * (n_frames or 6)}
    base64_item = {"type": "string", "format": "byte", "contentEncoding": "base64",
                   "maxLength": (settings.max_image_bytes + 2) // 3 * 4 + 64,
                   "description": "standard padded base64 of a JPEG or PNG (a data:image/...;base64, URL is accepted)"}
    json_schema["properties"]["frames"] = _frames_schema(n_frames, base64_item, "base64-encoded JPEG/PNG images")
    file_item = {"type": "string", "format": "binary",
                 "description": f"a JPEG or PNG file of at most {settings.max_image_bytes} bytes"}
    multipart = {
        "type": "object",
        "required": ["frames", "distance", "bearing"],
        "additionalProperties": False,
        "properties": {
            "frames": _frames_schema(n_frames, file_item, "JPEG/PNG files (repeated field 'frames')"),
            "distance": {"type": "number", "minimum": 0, "description": "goal distance, m (<= the model's max_distance)"},
            "bearing": {"type": "number", "minimum": -3.141593, "maximum": 3.141593,
                        "description": "goal bearing, rad (CCW positive)"},
            "request_id": {"type": "string", "maxLength": MAX_REQUEST_ID},
            "velocity": {"type": "string", "contentMediaType": "application/json",
                         "description": "JSON list of τP [v m/s, ω rad/s] odometry pairs, oldest first (a model whose "
                                        "contract names io.velocity_name needs it; others ignore it)"},
        },
        "description": (f"fields {', '.join(FORM_FIELDS)} only; each non-file field at most {MAX_FORM_FIELD_BYTES} "
                        f"bytes; the whole body at most {settings.max_body_bytes} bytes"),
    }
    return {
        "required": True,
        "description": f"the whole body is at most {settings.max_body_bytes} bytes (413 above)",
        "content": {
            "application/json": {"schema": json_schema},
            "multipart/form-data": {"schema": multipart},
        },
    }


def predict_openapi(app: FastAPI, n_frames: int | None, settings: Settings) -> dict[str, Any]:
    """The app's OpenAPI document with the ``/predict`` request body for ``n_frames``."""
    doc = get_openapi(title=app.title, version=app.version, summary=app.summary, routes=app.routes)
    doc["paths"]["/predict"]["post"]["requestBody"] = request_body(n_frames, settings)
    return doc
