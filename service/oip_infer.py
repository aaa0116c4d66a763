"""Open Inference Protocol v2 inference, whatever the transport: the served models, their tensors, one infer.

HTTP (:mod:`service.oip`: JSON and the binary tensor data extension) and gRPC (:mod:`service.oip_grpc`:
KServe's ``GRPCInferenceService``) each turn a request into :class:`WireTensor` s; from there one
path checks them against the model (:func:`decode_inputs`), makes model frames (:func:`prepare`),
runs every sample through the predictor's micro-batcher (the one ``/predict`` and Zenoh use) and
names the outputs (:func:`outputs`). Refusals are :class:`~service.errors.ApiError` with the
protocol's status (400 names the field, 404 an unknown model); each transport renders them.

Two models are served, with the names, tensors and shapes of the Triton model repository that
``vanp-export triton`` writes (:mod:`export.triton`), so a client written for that Triton works
against vanp-serve unchanged:

- ``NAME`` (the contract's ``model_name``): ``frames`` UINT8 [B, τP, H, W, 3] already in the model's
  geometry + ``goal`` FP32 [B, 2] -> ``actions`` (normalized) and ``velocities`` (m/s, rad/s), FP32 [B, τF, 2].
- ``NAME_raw``: exactly one of ``images`` BYTES [B, τP] (encoded JPEG/PNG files, oldest first) or
  ``frames`` UINT8 [B, τP, h, w, c] (any size, c = 1, 3 or 4), + ``goal``; frames are decoded and
  cropped/resized exactly as ``/predict`` does (:mod:`service.decode`); the same two outputs.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import numpy as np

from export.contract import Contract, ContractError, crop_resize
from service.decode import decode_image, validate_goal, validate_velocity
from service.errors import ApiError, InputError
from service.predict import BatchResult, Predictor
from service.settings import Settings

#: Largest batch one OIP infer request may carry.
OIP_MAX_BATCH = 64
#: Server metadata's extensions (HTTP ``GET /v2``, gRPC ``ServerMetadata``): the binary tensor data extension.
EXTENSIONS = ["binary_tensor_data"]
#: The raw model's name is the tensor model's plus this (as in export/triton.py's repository).
RAW_SUFFIX = "_raw"
IMAGES_NAME = "images"
VELOCITIES_NAME = "velocities"
#: The version directory of the Triton repository (``NAME/1/``): accepted as an alias of the served version.
REPOSITORY_VERSION = "1"
#: Wire datatypes this server reads -> little-endian numpy dtypes (BYTES is length-prefixed, see below).
NUMPY_DTYPES: dict[str, np.dtype[Any]] = {"UINT8": np.dtype("u1"), "FP32": np.dtype("<f4")}
_LENGTH = struct.Struct("<I")  # BYTES elements: a 4-byte little-endian length, then the bytes


@dataclass(frozen=True)
class TensorSpec:
    """One input or output of a served model; -1 in ``shape`` is any size (dim 0 is the batch)."""

    name: str
    datatype: str
    shape: tuple[int, ...]
    optional: bool = False

    def to_dict(self) -> dict[str, Any]:
        """The protocol's tensor metadata."""
        return {"name": self.name, "datatype": self.datatype, "shape": list(self.shape)}


@dataclass(frozen=True)
class ServedModel:
    """A model name this server answers, with its tensors."""

    name: str
    version: str
    raw: bool  # NAME_raw: encoded images or any-size frames, decoded here
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]

    def metadata(self) -> dict[str, Any]:
        """The protocol's model metadata (``GET /v2/models/{name}``, gRPC ``ModelMetadata``)."""
        return {"name": self.name, "versions": [self.version], "platform": "onnxruntime_onnx",
                "inputs": [t.to_dict() for t in self.inputs], "outputs": [t.to_dict() for t in self.outputs]}


@dataclass(frozen=True)
class WireTensor:
    """An input tensor as a transport read it: ``data`` (JSON list or typed contents) or ``raw`` bytes."""

    name: str
    datatype: str
    shape: list[int]
    data: Any = None  # JSON (flat or nested list) or a sequence of typed gRPC contents
    raw: bytes | memoryview | None = None  # little-endian, row-major; BYTES length-prefixed


@dataclass(frozen=True)
class Decoded:
    """An infer request ready for the batcher: model frames and goals."""

    frames: np.ndarray  # (B, τP, H, W, 3) uint8 in the model's geometry
    goal: np.ndarray  # (B, 2) float32
    velocity: np.ndarray | None = None  # (B, τP, 2) float32 odometry, for a model that takes it


def served_models(predictor: Predictor) -> dict[str, ServedModel]:
    """``{NAME: tensor model, NAME_raw: raw model}`` for the loaded engine."""
    eng = predictor.engine
    c = eng.contract
    name, version = eng.model_info.name, eng.model_info.version
    n = c.input.n_frames
    goal = TensorSpec(c.io.goal_name, "FP32", (-1, 2))
    # A velocity model's third input (physical odometry, oldest first), required like the goal.
    extra = (TensorSpec(c.io.velocity_name, "FP32", (-1, n, 2)),) if c.io.velocity_name else ()
    outs = (TensorSpec(c.io.actions_name, "FP32", (-1, c.actions.horizon, 2)),
            TensorSpec(VELOCITIES_NAME, "FP32", (-1, c.actions.horizon, 2)))
    tensor = ServedModel(name, version, False,
                         (TensorSpec(c.io.frames_name, "UINT8", (-1, *c.frames_shape)), goal, *extra), outs)
    raw_inputs = (TensorSpec(IMAGES_NAME, "BYTES", (-1, n), optional=True),
                  TensorSpec(c.io.frames_name, "UINT8", (-1, n, -1, -1, -1), optional=True), goal, *extra)
    raw = ServedModel(name + RAW_SUFFIX, version, True, raw_inputs, outs)
    return {tensor.name: tensor, raw.name: raw}


def find_model(predictor: Predictor, name: str, version: str | None = None) -> ServedModel:
    """The served model ``name`` (and ``version``, when given); 404 naming what is served otherwise."""
    models = served_models(predictor)
    model = models.get(name)
    if model is None:
        raise ApiError(404, f"unknown model {name!r}; this server serves {sorted(models)}")
    if version not in (None, "", model.version, REPOSITORY_VERSION):
        raise ApiError(404, f"model {name!r} has no version {version!r}; it serves version {model.version!r} "
                            f"(or {REPOSITORY_VERSION!r}, the Triton repository's)")
    return model


# --------------------------------------------------------------------------------------------
# Wire tensors -> checked arrays
# --------------------------------------------------------------------------------------------


def _bad(field: str, message: str) -> ApiError:
    return ApiError(400, f"{field}: {message}", field=field)


def check_shape(spec: TensorSpec, got: Any, field: str) -> list[int]:
    """The declared shape, checked against the spec (rank, fixed dims, batch 1..OIP_MAX_BATCH)."""
    if (not isinstance(got, list | tuple) or len(got) != len(spec.shape)
            or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 1 for d in got)
            or any(e != -1 and g != e for g, e in zip(got, spec.shape, strict=True))):
        want = [("B" if i == 0 else "*") if d == -1 else d for i, d in enumerate(spec.shape)]
        raise _bad(field, f"shape must be {want}, got {list(got) if isinstance(got, list | tuple) else got!r}")
    if not 1 <= got[0] <= OIP_MAX_BATCH:
        raise _bad(field, f"batch must be in [1, {OIP_MAX_BATCH}], got {got[0]}")
    return list(got)


def _from_raw(datatype: str, shape: list[int], raw: bytes | memoryview, field: str) -> np.ndarray:
    """Binary tensor data (little-endian, row-major; BYTES as 4-byte LE length + bytes per element)."""
    count = math.prod(shape)
    if datatype == "BYTES":
        items: list[bytes] = []
        view, offset = memoryview(raw), 0
        for i in range(count):
            if offset + 4 > len(view):
                raise _bad(field, f"BYTES data ends after {i} of {count} elements (each: 4-byte little-endian length, "
                                  "then the bytes)")
            (n,) = _LENGTH.unpack_from(view, offset)
            if offset + 4 + n > len(view):
                raise _bad(field, f"BYTES element {i} says {n} bytes but only {len(view) - offset - 4} remain")
            items.append(bytes(view[offset + 4: offset + 4 + n]))
            offset += 4 + n
        if offset != len(view):
            raise _bad(field, f"{len(view) - offset} bytes left after {count} BYTES elements (shape {shape})")
        out = np.empty(count, dtype=object)
        out[:] = items
        return out.reshape(shape)
    dtype = NUMPY_DTYPES[datatype]
    if len(raw) != count * dtype.itemsize:
        raise _bad(field, f"binary data is {len(raw)} bytes, shape {shape} of {datatype} needs {count * dtype.itemsize}")
    return np.frombuffer(raw, dtype=dtype).reshape(shape).astype(dtype.newbyteorder("="), copy=False)


def _from_data(datatype: str, shape: list[int], data: Any, field: str) -> np.ndarray:
    """JSON data (flat or nested list) or gRPC typed contents -> an array of ``datatype``, values checked."""
    count = math.prod(shape)
    if isinstance(data, str | bytes) or not isinstance(data, list | tuple | np.ndarray | Sequence):
        raise _bad(field, "data must be a (flat or nested) list")
    if datatype == "BYTES":
        return _bytes_from_data(data, shape, field)
    try:
        values = np.asarray(data if isinstance(data, np.ndarray) else list(data)).ravel()
    except (ValueError, TypeError):
        raise _bad(field, "data must be a flat list, or nested lists of equal lengths") from None
    if values.size != count:
        raise _bad(field, f"data has {values.size} values, shape {shape} needs {count}")
    if values.dtype.kind not in "iuf":  # strings, booleans, null, objects
        raise _bad(field, "data must contain only numbers")
    arr = values.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise _bad(field, "data must be finite")
    if datatype == "UINT8":
        if np.any((arr < 0) | (arr > 255) | (arr != np.round(arr))):
            raise _bad(field, "UINT8 data must be integers in [0, 255]")
        return arr.astype(np.uint8).reshape(shape)
    return arr.astype(np.float32).reshape(shape)


_END = object()


def _bytes_from_data(data: Any, shape: list[int], field: str) -> np.ndarray:
    """BYTES elements (JSON strings, UTF-8 encoded, or gRPC bytes), flat or nested -> an object array of bytes.

    Walked by hand, not with ``np.asarray``: numpy's fixed-width strings drop trailing NUL bytes.
    """
    count = math.prod(shape)
    items: list[bytes] = []
    stack = [iter(data)]
    while stack:
        v = next(stack[-1], _END)
        if v is _END:
            stack.pop()
        elif isinstance(v, list | tuple):
            if len(stack) > len(shape):
                raise _bad(field, f"data is nested deeper than its shape {shape}")
            stack.append(iter(v))
        elif isinstance(v, str | bytes):
            if len(items) == count:
                raise _bad(field, f"data has more than the {count} values shape {shape} needs")
            items.append(v.encode("utf-8") if isinstance(v, str) else v)
        else:
            raise _bad(field, f"BYTES data must be strings, got {type(v).__name__}")
    if len(items) != count:
        raise _bad(field, f"data has {len(items)} values, shape {shape} needs {count}")
    out = np.empty(count, dtype=object)
    out[:] = items
    return out.reshape(shape)


def decode_inputs(model: ServedModel, tensors: Sequence[WireTensor]) -> dict[str, np.ndarray]:
    """Wire tensors -> ``{name: array}`` checked against ``model``: names, datatypes, shapes, values."""
    specs = {s.name: s for s in model.inputs}
    arrays: dict[str, np.ndarray] = {}
    for t in tensors:
        field = f"inputs.{t.name}"
        spec = specs.get(t.name)
        if spec is None:
            raise _bad("inputs", f"unknown input {t.name!r}; {model.name} takes {sorted(specs)}")
        if t.name in arrays:
            raise _bad(field, "given twice")
        if t.datatype != spec.datatype:
            raise _bad(field, f"datatype must be {spec.datatype}, got {t.datatype!r}")
        shape = check_shape(spec, t.shape, field)
        if t.raw is not None and t.data is not None:
            raise _bad(field, "send data or binary data, not both")
        if t.raw is not None:
            arrays[t.name] = _from_raw(spec.datatype, shape, t.raw, field)
        elif t.data is not None:
            arrays[t.name] = _from_data(spec.datatype, shape, t.data, field)
        else:
            raise _bad(field, "no data (give 'data', or parameters.binary_data_size with the binary extension)")
    for spec in model.inputs:
        if not spec.optional and spec.name not in arrays:
            raise _bad("inputs", f"missing input {spec.name!r} ({spec.datatype} {list(spec.shape)})")
    return arrays


# --------------------------------------------------------------------------------------------
# Checked arrays -> model frames and goals (CPU-bound: run in a worker thread)
# --------------------------------------------------------------------------------------------


def prepare(model: ServedModel, arrays: dict[str, np.ndarray], contract: Contract, settings: Settings) -> Decoded:
    """Model frames (B, τP, H, W, 3) and goals (B, 2): raw frames decoded and cropped/resized as ``/predict``."""
    io = contract.io
    if not model.raw:
        frames = arrays[io.frames_name]
        field = io.frames_name
    else:
        given = [n for n in (IMAGES_NAME, io.frames_name) if n in arrays]
        if len(given) != 1:
            raise _bad(f"{IMAGES_NAME}/{io.frames_name}",
                       f"send exactly one of {IMAGES_NAME} (encoded JPEG/PNG) or {io.frames_name} (uint8)")
        field = given[0]
        frames = _raw_frames(arrays[field], field, contract, settings)
    goal_in = arrays[io.goal_name]
    if goal_in.shape[0] != frames.shape[0]:
        raise _bad("inputs", f"{field} has batch {frames.shape[0]} but {io.goal_name} has {goal_in.shape[0]}")
    try:
        goal = np.stack([validate_goal(float(d), float(b), contract, field=f"{io.goal_name}[{i}]")
                         for i, (d, b) in enumerate(goal_in)])  # (B, 2)
        velocity = None
        if io.velocity_name is not None:
            vel_in = arrays[io.velocity_name]  # (B, τP, 2): shape checked against the served model's spec
            if vel_in.shape[0] != frames.shape[0]:
                raise _bad("inputs", f"{field} has batch {frames.shape[0]} but {io.velocity_name} has {vel_in.shape[0]}")
            velocity = np.stack([validate_velocity(v.tolist(), contract, f"{io.velocity_name}[{i}]")
                                 for i, v in enumerate(vel_in)])  # (B, τP, 2)
    except InputError as exc:
        raise ApiError(400, str(exc), field=exc.field) from None
    return Decoded(frames=frames, goal=goal, velocity=velocity)


def _raw_frames(raw: np.ndarray, field: str, contract: Contract, settings: Settings) -> np.ndarray:
    """``images`` (B, τP) encoded files or ``frames`` (B, τP, h, w, c) uint8 -> (B, τP, H, W, 3) uint8."""
    _, H, W, _ = contract.frames_shape
    B, T = raw.shape[:2]
    out = np.empty((B, T, H, W, 3), np.uint8)  # (B, τP, H, W, 3)
    for b in range(B):
        for t in range(T):
            where = f"{field}[{b}][{t}]"
            try:
                if raw.dtype == object:  # BYTES: one encoded file
                    data = raw[b, t]
                    if len(data) > settings.max_image_bytes:
                        raise InputError(where, f"image is {len(data)} bytes, above the limit of {settings.max_image_bytes}")
                    out[b, t] = decode_image(data, H, W, field=where, max_pixels=settings.max_image_pixels)
                else:
                    pixels = raw[b, t]  # (h, w, c)
                    if pixels.shape[0] * pixels.shape[1] > settings.max_image_pixels:
                        raise InputError(where, f"{pixels.shape[1]}x{pixels.shape[0]} pixels, above the limit of "
                                                f"{settings.max_image_pixels}")
                    out[b, t] = crop_resize(pixels, H, W)
            except InputError as exc:
                raise ApiError(400, str(exc), field=exc.field) from None
            except ContractError as exc:
                raise _bad(where, str(exc)) from None
    return out


# --------------------------------------------------------------------------------------------
# Run and name the outputs
# --------------------------------------------------------------------------------------------


def submit(predictor: Predictor, decoded: Decoded) -> list[Future[BatchResult]]:
    """Every sample into the micro-batcher (they batch with each other and with other transports' requests)."""
    futures: list[Future[BatchResult]] = []
    try:
        for i in range(decoded.frames.shape[0]):
            vel = None if decoded.velocity is None else decoded.velocity[i]
            futures.append(predictor.batcher.submit(decoded.frames[i], decoded.goal[i], vel))
    except RuntimeError as exc:  # the batcher is closed: the server is stopping
        for f in futures:
            f.cancel()
        raise ApiError(503, f"server is shutting down ({exc})") from None
    except BaseException:
        for f in futures:
            f.cancel()
        raise
    return futures


def check_outputs(model: ServedModel, wanted: Sequence[str]) -> list[str]:
    """The output names to answer, in order (all of the model's when none are asked for)."""
    names = [s.name for s in model.outputs]
    unknown = [w for w in wanted if w not in names]
    if unknown:
        raise _bad("outputs", f"unknown output(s) {unknown}; available {names}")
    if len(set(wanted)) != len(wanted):
        raise _bad("outputs", f"an output is asked for twice: {list(wanted)}")
    return list(wanted) or names


def outputs(predictor: Predictor, results: Sequence[BatchResult], names: Sequence[str]) -> dict[str, np.ndarray]:
    """``{name: (B, τF, 2) float32}`` for the asked-for names: normalized actions and physical velocities."""
    eng = predictor.engine
    actions = np.stack([r.actions for r in results]).astype(np.float32)  # (B, τF, 2)
    every = {eng.contract.io.actions_name: actions, VELOCITIES_NAME: eng.velocities(actions).astype(np.float32)}
    return {n: every[n] for n in names}


def bytes_tensor(items: Sequence[bytes]) -> bytes:
    """BYTES elements -> binary tensor data (each a 4-byte little-endian length, then the bytes)."""
    return b"".join(_LENGTH.pack(len(x)) + x for x in items)
