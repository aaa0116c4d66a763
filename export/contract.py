"""The artifact contract: everything that must agree between training, export and serving.

A served vanp model is a function of (history frames, polar goal) -> normalized future actions.
This module states, once, what those inputs and outputs are (geometry, crop/resize policy,
normalization, goal definition, action limits, rate, IO names) and provides the numpy reference
functions that every room calls instead of re-implementing them: crop + resize, normalization,
the affine action map, the polar local goal and unicycle integration.

Imports: stdlib + numpy only (the service image has no torch). The contract travels inside every
``.onnx`` file as flat ``metadata_props`` (``dict[str, str]``), see :meth:`Contract.to_metadata`.
"""

from __future__ import annotations

import functools
import json
import math
import threading
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import numpy as np

#: Bumped when a field changes meaning. Readers refuse versions they do not know.
#: 2: the goal section names its definition (``planner`` …) and lookahead; a version-1 contract reads as ``paper``.
#: 3: ``io.velocity_name``: the policy also takes the robot's odometry velocity over its history frames. Only a
#: model with that input is written as version 3, so a service that knows version 2 still serves every other one.
CONTRACT_VERSION = 3
#: The version of a contract whose model takes images and a goal only.
BASE_CONTRACT_VERSION = 2
#: Every contract key in ONNX metadata starts with this prefix; other keys (sha256, metrics) may coexist.
METADATA_PREFIX = "vanp.contract."
SUPPORTED_VERSIONS = (1, 2, 3)
#: Local-goal definitions (docs/api.md, "What goal to send"): what the served model was trained to receive.
GOAL_DEFINITIONS = ("planner", "path-distance", "paper", "reference")
GOAL_NORMALIZATIONS = ("none", "unit")


def version_string(prog: str) -> str:
    """``--version`` of every vanp command: the package version and the model contract it writes and reads."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        pkg = version("vanp")
    except PackageNotFoundError:  # a source tree on PYTHONPATH, not installed
        pkg = "unknown (not installed)"
    reads = ", ".join(f"v{v}" for v in SUPPORTED_VERSIONS)
    return f"{prog} {pkg} (model contract v{CONTRACT_VERSION}; reads {reads})"


class ContractError(ValueError):
    """A model's contract is missing, malformed, or of a version this code does not understand."""


# --------------------------------------------------------------------------------------------
# Specification dataclasses
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class InputSpec:
    """History frames as the exported graph takes them."""

    n_frames: int = 6  # τP, history length, oldest first
    height: int = 98  # pixels
    width: int = 126  # pixels
    channels: int = 3  # RGB
    dtype: str = "uint8"  # frames enter the graph as raw bytes; normalization is inside the graph
    layout: str = "BTHWC"  # (batch, time, height, width, channel)
    crop: str = "center"  # centre-crop to width:height aspect before resizing
    interpolation: str = "bilinear-antialias"  # triangle filter, widened when downscaling (PIL/torchvision antialias)
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)  # ImageNet, on [0, 1] pixels
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    rate_hz: float = 4.0  # frame cadence the model was trained on

    def __post_init__(self) -> None:
        for name in ("n_frames", "height", "width"):
            if int(getattr(self, name)) < 1:
                raise ContractError(f"input.{name} must be >= 1, got {getattr(self, name)!r}")
        if self.channels != 3:
            raise ContractError(f"input.channels must be 3 (RGB), got {self.channels!r}")
        if self.rate_hz <= 0:
            raise ContractError(f"input.rate_hz must be > 0, got {self.rate_hz!r}")
        if len(self.mean) != 3 or len(self.std) != 3 or min(self.std) <= 0:
            raise ContractError("input.mean and input.std must have 3 entries, std > 0")

    @property
    def dt(self) -> float:
        """Seconds between frames (and between predicted actions)."""
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class ActionSpec:
    """The predicted future: τF (linear, angular) velocity pairs, normalized to [-1, 1] per channel."""

    horizon: int = 20  # τF, number of future steps, dt = 1 / rate_hz apart
    names: tuple[str, str] = ("linear", "angular")
    units: tuple[str, str] = ("m/s", "rad/s")
    # a_norm = 2 (a - min) / (max - min) - 1, per channel; robot-specific, from the dataset manifest.
    action_min: tuple[float, float] = (-0.5, -1.0)
    action_max: tuple[float, float] = (1.5, 1.0)

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ContractError(f"actions.horizon must be >= 1, got {self.horizon!r}")
        if len(self.action_min) != 2 or len(self.action_max) != 2:
            raise ContractError("actions.action_min/action_max must be (linear, angular) pairs")
        for lo, hi, name in zip(self.action_min, self.action_max, self.names, strict=True):
            if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                raise ContractError(f"actions: {name} limits must be finite with max > min, got [{lo}, {hi}]")


@dataclass(frozen=True)
class GoalSpec:
    """The downstream local goal: polar coordinates in the robot frame at the current step.

    ``definition`` says which point that is (a robot must send the same kind of point):
    ``planner`` — the point ``lookahead_m`` metres along the global planner's route to the far goal
    (the far goal itself when nearer); ``path-distance`` — the same, along the path the robot will
    drive (bags without a plan); ``paper`` — the robot's own odometry position ``horizon_steps`` steps
    ahead; ``reference`` — as ``paper`` with the horizon drawn up to ``horizon_steps`` in training and
    the (distance, bearing) pair divided by its norm *inside the graph* (``normalization: unit``), as
    the authors' code does; robots still send polar metres and radians.
    """

    representation: str = "polar"  # (distance, bearing)
    units: tuple[str, str] = ("m", "rad")
    frame: str = "robot: x forward, y left, bearing counter-clockwise positive, in (-pi, pi]"
    horizon_steps: int = 20  # paper / reference: the goal is the odometry position this many steps (5 s) ahead
    max_distance: float = 50.0  # m; requests beyond this are refused by the service
    # One of GOAL_DEFINITIONS. Training writes it (the default model: planner); a contract built without
    # saying keeps the meaning version 1 had.
    definition: str = "paper"
    lookahead_m: float = 5.0  # planner / path-distance: the L a robot should send (m along its route)
    lookahead_range_m: tuple[float, float] = (3.0, 8.0)  # planner / path-distance: L drawn in this range in training
    normalization: str = "none"  # "unit": the graph divides the (distance, bearing) pair by its norm (reference)
    # planner: the point is pulled back to the farthest route point (0.25 m steps) whose straight chord from the
    # robot keeps its radius plus this many metres from the planner's map (a line-of-sight goal); None: the plain
    # point. Written only when set, so a contract without it reads as before.
    chord_margin_m: float | None = None

    def __post_init__(self) -> None:
        if self.definition not in GOAL_DEFINITIONS:
            raise ContractError(f"goal.definition must be one of {GOAL_DEFINITIONS}, got {self.definition!r}")
        if self.normalization not in GOAL_NORMALIZATIONS:
            raise ContractError(f"goal.normalization must be one of {GOAL_NORMALIZATIONS}, got {self.normalization!r}")
        lo, hi = self.lookahead_range_m
        if not (0 < lo <= hi and lo <= self.lookahead_m <= hi):
            raise ContractError(f"goal.lookahead_m ({self.lookahead_m}) must lie in goal.lookahead_range_m "
                                f"{list(self.lookahead_range_m)} with 0 < low <= high")
        if self.chord_margin_m is not None and not (self.chord_margin_m >= 0 and self.definition == "planner"):
            raise ContractError(f"goal.chord_margin_m must be >= 0 and needs goal.definition planner, got "
                                f"{self.chord_margin_m} with {self.definition!r}")


@dataclass(frozen=True)
class IOSpec:
    """Names of the ONNX graphs' inputs and outputs (policy, streaming encoder, streaming head)."""

    frames_name: str = "frames"  # policy input (B, τP, H, W, 3) uint8
    goal_name: str = "goal"  # policy/head input (B, 2) float32: (distance m, bearing rad)
    actions_name: str = "actions"  # policy/head output (B, τF, 2) float32, normalized
    frame_name: str = "frame"  # encoder input (B, H, W, 3) uint8
    embeddings_name: str = "embeddings"  # encoder output (B, E); head input (B, τP, E)
    embed_dim: int = 512  # E, per-frame embedding size handed from encoder to head
    # policy/head input (B, τP, 2) float32: the robot's odometry (v m/s, ω rad/s) over each history frame's
    # period, oldest first (:func:`odometry_velocity`); None: the model takes no velocity (contract version 3).
    velocity_name: str | None = None


@dataclass(frozen=True)
class Contract:
    """What a served vanp model expects and returns. Serialized into every ONNX artifact."""

    input: InputSpec = field(default_factory=InputSpec)
    actions: ActionSpec = field(default_factory=ActionSpec)
    goal: GoalSpec = field(default_factory=GoalSpec)
    io: IOSpec = field(default_factory=IOSpec)
    model_name: str = "vanp"
    version: int = BASE_CONTRACT_VERSION

    # ---- (de)serialization -------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Nested plain-JSON dict (tuples become lists)."""
        out: dict[str, Any] = json.loads(json.dumps(asdict(self)))
        if out["goal"]["chord_margin_m"] is None:  # optional: absent means the plain planner point
            del out["goal"]["chord_margin_m"]
        if out["io"]["velocity_name"] is None:  # optional: absent means images and a goal only (version 2)
            del out["io"]["velocity_name"]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Contract:
        """Inverse of :meth:`to_dict`; refuses unknown versions and unknown fields."""
        if not isinstance(data, dict):
            raise ContractError(f"contract must be a JSON object, got {type(data).__name__}")
        version = data.get("version")
        _check_version(version)
        parts: dict[str, Any] = {}
        specs = {"input": InputSpec, "actions": ActionSpec, "goal": GoalSpec, "io": IOSpec}
        for key, value in data.items():
            if key in specs:
                if key == "goal" and version == 1:  # version 1 knew one goal: odometry horizon_steps ahead
                    value = _goal_v1(value)
                parts[key] = _build(specs[key], value, key)
            elif key in ("model_name", "version"):
                parts[key] = value
            else:
                raise ContractError(f"unknown contract field {key!r} (contract version {version})")
        if parts.get("io") is not None and parts["io"].velocity_name is not None and version < 3:
            raise ContractError(f"io.velocity_name needs contract version 3, this one says {version}")
        return cls(**parts)

    @property
    def takes_velocity(self) -> bool:
        """The policy's graphs take the robot's odometry velocity (``io.velocity_name``) besides frames and goal."""
        return self.io.velocity_name is not None

    def with_velocity(self, name: str = "velocity") -> Contract:
        """Copy for a model that also takes the odometry velocity input ``name`` (contract version 3)."""
        return replace(self, io=replace(self.io, velocity_name=name), version=CONTRACT_VERSION)

    def to_metadata(self) -> dict[str, str]:
        """Flat ``dict[str, str]`` for ONNX ``metadata_props``: ``vanp.contract.<section>.<field>`` -> JSON."""
        flat: dict[str, str] = {}
        for key, value in self.to_dict().items():
            if isinstance(value, dict):
                for sub, subvalue in value.items():
                    flat[f"{METADATA_PREFIX}{key}.{sub}"] = json.dumps(subvalue)
            else:
                flat[f"{METADATA_PREFIX}{key}"] = json.dumps(value)
        return flat

    @classmethod
    def from_metadata(cls, meta: dict[str, str]) -> Contract:
        """Read a contract back from ONNX metadata; keys outside the contract prefix are ignored."""
        version_key = f"{METADATA_PREFIX}version"
        if version_key not in meta:
            raise ContractError(
                f"no vanp contract in the model metadata (missing {version_key!r}); was it exported by vanp-export?"
            )
        nested: dict[str, Any] = {}
        for key, raw in meta.items():
            if not key.startswith(METADATA_PREFIX):
                continue
            try:
                value = json.loads(raw)
            except json.JSONDecodeError as exc:
                raise ContractError(f"metadata {key!r} is not valid JSON: {exc}") from None
            path = key[len(METADATA_PREFIX) :].split(".")
            if len(path) == 1:
                nested[path[0]] = value
            elif len(path) == 2:
                nested.setdefault(path[0], {})[path[1]] = value
            else:
                raise ContractError(f"unexpected contract metadata key {key!r}")
        return cls.from_dict(nested)

    def to_json(self) -> str:
        """Indented JSON, for reports and ``GET /metadata``."""
        return json.dumps(self.to_dict(), indent=2)

    # ---- convenient views ------------------------------------------------------------------

    @property
    def dt(self) -> float:
        """Seconds between predicted steps."""
        return self.input.dt

    @property
    def frames_shape(self) -> tuple[int, int, int, int]:
        """Per-sample policy frames shape (τP, H, W, 3)."""
        return (self.input.n_frames, self.input.height, self.input.width, self.input.channels)

    def with_limits(self, action_min: tuple[float, float], action_max: tuple[float, float]) -> Contract:
        """Copy with robot-specific action limits (from a dataset manifest)."""
        return replace(
            self,
            actions=replace(
                self.actions,
                action_min=(float(action_min[0]), float(action_min[1])),
                action_max=(float(action_max[0]), float(action_max[1])),
            ),
        )


def _goal_v1(value: Any) -> Any:
    """A version-1 goal section as version 2 reads it: the ``paper`` definition.

    A version-1 contract read here and written out again (``GET /metadata``) carries the new fields with
    their version-1 meaning; anything else under version 1 is refused.
    """
    if not isinstance(value, dict):
        return value
    if value.get("definition", "paper") != "paper" or value.get("normalization", "none") != "none":
        raise ContractError("contract version 1 knows only the paper goal (goal.definition 'paper', no normalization)")
    return {**value, "definition": "paper", "normalization": "none"}


def _check_version(version: Any) -> None:
    if version is None:
        raise ContractError("contract has no version field")
    if not isinstance(version, int) or isinstance(version, bool):
        raise ContractError(f"contract version must be an integer, got {version!r}")
    if version > CONTRACT_VERSION:
        raise ContractError(
            f"contract version {version} is newer than this vanp understands ({CONTRACT_VERSION}); upgrade vanp"
        )
    if version not in SUPPORTED_VERSIONS:
        raise ContractError(f"contract version {version} is not supported (supported: {SUPPORTED_VERSIONS})")


def _build(spec_cls: type, value: Any, section: str) -> Any:
    if not isinstance(value, dict):
        raise ContractError(f"contract section {section!r} must be an object")
    known = {f.name for f in fields(spec_cls)}
    unknown = sorted(set(value) - known)
    if unknown:
        raise ContractError(f"unknown field(s) {unknown} in contract section {section!r}")
    kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in value.items()}
    types = {f.name: str(f.type) for f in fields(spec_cls)}
    for key, v in kwargs.items():
        _check_type(f"{section}.{key}", types[key], v)
    try:
        return spec_cls(**kwargs)
    except ContractError:
        raise
    except (TypeError, ValueError) as exc:
        raise ContractError(f"contract section {section!r}: {exc}") from None


def _check_type(name: str, annotation: str, value: Any) -> None:
    """Refuse a value whose JSON type does not match the field's annotation (a tampered contract)."""
    def is_num(x: Any) -> bool:
        return isinstance(x, int | float) and not isinstance(x, bool)

    if annotation == "int":
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif annotation == "float":
        ok = is_num(value)
    elif annotation == "float | None":
        ok = value is None or is_num(value)
    elif annotation == "str":
        ok = isinstance(value, str)
    elif annotation.startswith("tuple[float"):
        ok = isinstance(value, tuple) and all(is_num(x) for x in value)
    elif annotation.startswith("tuple[str"):
        ok = isinstance(value, tuple) and all(isinstance(x, str) for x in value)
    else:
        ok = True
    if not ok:
        raise ContractError(f"contract field {name} must be {annotation}, got {value!r}")


# --------------------------------------------------------------------------------------------
# Images: RGB conversion, centre-crop + antialiased bilinear resize, normalization
# --------------------------------------------------------------------------------------------


def to_rgb(image: np.ndarray) -> np.ndarray:
    """Grayscale (H, W) / (H, W, 1), RGB or RGBA (H, W, 4) uint8 -> RGB (H, W, 3) uint8. Alpha is dropped."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise ContractError(f"image must be uint8, got {img.dtype}")
    if img.ndim == 2:
        img = img[:, :, None]
    if img.ndim != 3 or img.shape[2] not in (1, 3, 4):
        raise ContractError(f"image must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got {img.shape}")
    if img.shape[2] == 1:
        return np.repeat(img, 3, axis=2)
    if img.shape[2] == 4:
        return np.ascontiguousarray(img[:, :, :3])
    return img


def center_crop_box(height: int, width: int, out_height: int, out_width: int) -> tuple[int, int, int, int]:
    """Largest centred box (top, left, h, w) of the target aspect ``out_width:out_height`` inside an image."""
    target = out_width / out_height
    if width / height > target:  # too wide: keep full height
        h = height
        w = max(1, min(width, round(height * target)))
    else:  # too tall: keep full width
        w = width
        h = max(1, min(height, round(width / target)))
    top = (height - h) // 2
    left = (width - w) // 2
    return top, left, h, w


@functools.lru_cache(maxsize=64)
def _resize_taps(in_size: int, out_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Triangle-filter taps, support widened by the scale when downscaling: (out, K) source indices and weights.

    Weights are normalized by a sum taken tap by tap in a fixed order, so they are the same bits on
    every machine (a numpy reduction may pick a different SIMD order on another CPU).
    """
    scale = in_size / out_size
    support = max(scale, 1.0)  # antialias: the filter covers the whole source footprint
    centers = (np.arange(out_size, dtype=np.float64) + 0.5) * scale  # in source pixel units
    first = np.floor(centers - support - 0.5).astype(np.int64) + 1  # leftmost source pixel with weight > 0
    k = int(math.ceil(2 * support)) + 1
    idx = first[:, None] + np.arange(k)[None, :]  # (out, K)
    dist = np.abs(idx + 0.5 - centers[:, None]) / support
    weights = np.where((idx >= 0) & (idx < in_size), np.clip(1.0 - dist, 0.0, None), 0.0)  # (out, K)
    sums = np.zeros(out_size)
    for j in range(k):
        sums = sums + weights[:, j]
    # An output pixel always overlaps at least its nearest source pixel; guard anyway.
    empty = sums == 0
    if np.any(empty):
        weights[empty, 0] = 1.0
        idx[empty, 0] = np.clip(np.floor(centers[empty]).astype(np.int64), 0, in_size - 1)
        sums[empty] = 1.0
    taps, norm = np.clip(idx, 0, in_size - 1), np.asarray(weights / sums[:, None], dtype=np.float32)
    taps.setflags(write=False)  # cached: a camera sends one resolution; nobody may edit the shared arrays
    norm.setflags(write=False)
    return taps, norm


def _compact_taps(idx: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop each output's zero-weight taps, keeping the others in order: (out, K) -> (out, K'), K' <= K.

    Exact: a zero weight adds ``+0.0`` to a non-negative float32 sum, which leaves it unchanged, so
    the sums of the remaining taps in their original order are the same bits. Outputs with fewer
    than K' nonzero taps are padded at the end with zero weights.
    """
    keep = weights != 0  # (out, K)
    k = max(1, int(keep.sum(axis=1).max()))
    order = np.argsort(~keep, axis=1, kind="stable")[:, :k]  # nonzero taps first, in their order
    taps = np.take_along_axis(idx, order, axis=1)  # (out, K')
    norm = np.where(np.take_along_axis(keep, order, axis=1), np.take_along_axis(weights, order, axis=1), 0)
    return taps, norm.astype(np.float32)


@dataclass(frozen=True)
class _ResizePlan:
    """What ``crop_resize`` precomputes for one (input size, output size): the crop, tap indices and weights."""

    crop: tuple[int, int, int, int]  # (top, left, h, w) of the centre crop
    rows: np.ndarray  # (Ky, height) image rows of the vertical taps, tap-major
    row_weights: np.ndarray  # (Ky, height, 1) float32
    cols: np.ndarray  # (Kx * width * 3,) flat (x, channel) indices of the horizontal taps into a resized row
    col_weights: np.ndarray  # (Kx, width * 3) float32, each column's weight repeated for its 3 channels


@functools.lru_cache(maxsize=64)
def _resize_plan(in_h: int, in_w: int, height: int, width: int) -> _ResizePlan:
    top, left, h, w = center_crop_box(in_h, in_w, height, width)
    iy, wy = _compact_taps(*_resize_taps(h, height))  # (height, Ky)
    ix, wx = _compact_taps(*_resize_taps(w, width))  # (width, Kx)
    plan = _ResizePlan(
        crop=(top, left, h, w),
        rows=np.ascontiguousarray(iy.T + top),
        row_weights=np.ascontiguousarray(wy.T)[:, :, None],
        cols=(3 * ix.T[:, :, None] + np.arange(3)).ravel(),  # (Kx, width, 3) -> flat
        col_weights=np.repeat(wx.T, 3, axis=1),
    )
    for a in (plan.rows, plan.row_weights, plan.cols, plan.col_weights):
        a.setflags(write=False)  # cached and shared: nobody may edit them
    return plan


#: Per-thread scratch arrays of the last size ``crop_resize`` saw (a camera sends one resolution):
#: allocating ~3 MB of fresh arrays per 640x480 frame cost more page faults than arithmetic.
_scratch = threading.local()


def _scratch_arrays(key: tuple[int, ...], shapes: list[tuple[tuple[int, ...], type]]) -> list[np.ndarray]:
    cached = getattr(_scratch, "arrays", None)
    if cached is None or cached[0] != key:
        cached = (key, [np.empty(shape, dtype) for shape, dtype in shapes])
        _scratch.arrays = cached
    return cached[1]


def _ufunc_bufsize(row: int) -> int:
    """numpy's ufunc buffer size while resizing rows of ``row`` values: about one row.

    With the default 8192, numpy copies rows shorter than 4096 values into its buffers (to lengthen
    the inner loop) before multiplying each by its per-row weight, which made those multiplies
    about 2x slower; with a buffer of one row it works on each row in place. It changes how loops
    are chunked, never what is computed.
    """
    return min(1 << 20, max(256, 16 * -(-row // 16)))


def crop_resize(image: np.ndarray, height: int = 98, width: int = 126) -> np.ndarray:
    """Any-size image -> RGB (height, width, 3) uint8: RGB conversion, centre-crop to aspect, resize.

    The resize is separable bilinear (a triangle filter) widened by the scale factor when
    downscaling, i.e. antialiased like PIL's BILINEAR and torchvision's ``antialias=True``:
    a vertical pass, then a horizontal one, each a float32 sum of weight x pixel over its taps.

    It is bit-reproducible: each output is a fixed-order sum of float32 products over a few taps,
    in elementwise numpy (no BLAS, no reductions, no fused multiply-add). A BLAS matmul here gave
    different pixels with 1 and 2 OpenBLAS threads (its sgemm changes kernels and summation order
    with the thread count and the CPU), which made the same world seed give different dataset
    frames (docs/world.md, "Determinism"). ``tests/export/test_crop_resize.py`` holds these exact
    bytes against a frozen copy of the first implementation, which this one computes faster: uint8
    rows gathered tap by tap (the crop is never converted whole), in-place sums into reused
    buffers, zero-weight taps skipped (adding +0.0 changes no bit) and a ufunc buffer of one row.
    """
    rgb = to_rgb(image)
    in_h, in_w = rgb.shape[:2]
    plan = _resize_plan(in_h, in_w, height, width)
    top, left, h, w = plan.crop
    if (h, w) == (height, width):
        return np.ascontiguousarray(rgb[top : top + h, left : left + w])
    ky, kx = plan.row_weights.shape[0], plan.col_weights.shape[0]
    picked, rows, prod, taps, out, prod2 = _scratch_arrays((in_h, in_w, height, width), [
        ((height, in_w, 3), np.uint8), ((height, 3 * w), np.float32), ((height, 3 * w), np.float32),
        ((height, kx * width * 3), np.float32), ((height, width * 3), np.float32), ((height, width * 3), np.float32),
    ])
    rgb = np.ascontiguousarray(rgb)  # np.take below would copy a strided image anyway
    # mode="clip" below: every index is in range by construction, and with mode="raise" numpy
    # writes a take into a temporary first and copies it to ``out``.
    src = picked.reshape(height, in_w * 3)[:, 3 * left : 3 * (left + w)]  # (height, w*3) view of the picked rows
    saved = np.setbufsize(_ufunc_bufsize(3 * w))
    try:
        # Vertical: rows = sum_j wy[j] * image[tap j's row], tap by tap (the multiply casts uint8 exactly).
        np.take(rgb, plan.rows[0], axis=0, mode="clip", out=picked)
        np.multiply(src, plan.row_weights[0], out=rows)
        for j in range(1, ky):
            np.take(rgb, plan.rows[j], axis=0, mode="clip", out=picked)
            np.multiply(src, plan.row_weights[j], out=prod)
            np.add(rows, prod, out=rows)
        # Horizontal: one gather of every tap's (x, channel) columns, then the same tap-ordered sum.
        np.take(rows, plan.cols, axis=1, mode="clip", out=taps)
        by_tap = taps.reshape(height, kx, width * 3)
        np.multiply(by_tap[:, 0], plan.col_weights[0], out=out)
        for j in range(1, kx):
            np.multiply(by_tap[:, j], plan.col_weights[j], out=prod2)
            np.add(out, prod2, out=out)
    finally:
        np.setbufsize(saved)
    np.rint(out, out=out)
    np.clip(out, 0, 255, out=out)
    return out.astype(np.uint8).reshape(height, width, 3)  # a new array: the scratch stays private


def normalize(frames: np.ndarray, spec: InputSpec | None = None) -> np.ndarray:
    """Reference in-graph normalization: (..., H, W, C) uint8 -> (..., C, H, W) float32."""
    spec = spec or InputSpec()
    x = np.asarray(frames).astype(np.float32) / np.float32(255.0)
    z = (x - np.asarray(spec.mean, np.float32)) / np.asarray(spec.std, np.float32)
    return np.ascontiguousarray(np.moveaxis(z, -1, -3))


# --------------------------------------------------------------------------------------------
# Actions: the affine map to [-1, 1]
# --------------------------------------------------------------------------------------------


def normalize_actions(actions: np.ndarray, spec: ActionSpec) -> np.ndarray:
    """(..., 2) physical (v m/s, ω rad/s) -> normalized, ``2 (a - min) / (max - min) - 1`` per channel."""
    lo = np.asarray(spec.action_min, np.float64)
    hi = np.asarray(spec.action_max, np.float64)
    return (2.0 * (np.asarray(actions, np.float64) - lo) / (hi - lo) - 1.0).astype(np.float32)


def denormalize_actions(actions: np.ndarray, spec: ActionSpec) -> np.ndarray:
    """Inverse of :func:`normalize_actions`: (..., 2) normalized -> physical units."""
    lo = np.asarray(spec.action_min, np.float64)
    hi = np.asarray(spec.action_max, np.float64)
    return ((np.asarray(actions, np.float64) + 1.0) * 0.5 * (hi - lo) + lo).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Geometry: angles, the polar local goal, unicycle integration
# --------------------------------------------------------------------------------------------


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap to (-pi, pi]."""
    a = np.asarray(angle, np.float64)
    wrapped = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    return np.where(wrapped == -np.pi, np.pi, wrapped)


def polar_goal(pose: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
    """Goal in the robot frame of ``pose``: (..., 3) (x, y, yaw) and (..., 2) (x, y) -> (..., 2) (distance, bearing).

    x forward, y left, bearing counter-clockwise positive in (-pi, pi]; distance in the pose's units (m).
    """
    pose = np.asarray(pose, np.float64)
    target = np.asarray(target_xy, np.float64)
    dx = target[..., 0] - pose[..., 0]
    dy = target[..., 1] - pose[..., 1]
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    fwd = c * dx + s * dy  # rotate the world offset into the robot frame
    left = -s * dx + c * dy
    distance = np.hypot(fwd, left)
    bearing = np.where(distance > 0, np.arctan2(left, fwd), 0.0)
    return np.stack([distance, wrap_angle(bearing)], axis=-1).astype(np.float32)


def odometry_velocity(poses: np.ndarray, dt: float) -> np.ndarray:
    """(N, 3) consecutive odometry poses (x, y, yaw), ``dt`` s apart -> (N, 2) (v m/s, ω rad/s) over each period.

    Row k is the motion from pose k-1 to pose k: its forward displacement in the frame of pose k-1 and its
    (wrapped) heading change, each divided by ``dt``; row 0 (no earlier pose) is zero. A policy's ``velocity``
    input is this over its τP history frames, as a robot computes it from its own odometry at the frame times.
    """
    p = np.asarray(poses, np.float64)
    out = np.zeros((len(p), 2), np.float64)
    if len(p) > 1:
        d = np.diff(p, axis=0)  # (N-1, 3)
        c, s = np.cos(p[:-1, 2]), np.sin(p[:-1, 2])
        out[1:, 0] = (c * d[:, 0] + s * d[:, 1]) / dt
        out[1:, 1] = wrap_angle(d[:, 2]) / dt
    return out


def window_velocity(poses: np.ndarray, n_frames: int, dt: float) -> np.ndarray:
    """A policy's ``velocity`` input at t: (k, 3) odometry poses up to t, oldest first, ``dt`` apart -> (τP, 2).

    ``k = τP + 1`` poses give every row its predecessor; fewer (k ≤ τP) are the whole run so far, its first pose the
    start: that row, and the rows before the run began, are 0 (the robot was at rest).
    """
    p = np.asarray(poses, np.float64)
    if not 1 <= len(p) <= n_frames + 1:
        raise ValueError(f"window_velocity takes 1 to {n_frames + 1} poses, got {len(p)}")
    vel = odometry_velocity(p, dt)
    if len(p) == n_frames + 1:
        vel = vel[1:]  # the oldest pose only gives the first kept row its predecessor
    out = np.zeros((n_frames, 2))
    out[n_frames - len(vel) :] = vel
    return out


def polar_to_xy(goal: np.ndarray) -> np.ndarray:
    """(..., 2) (distance, bearing) -> (..., 2) (x forward, y left)."""
    g = np.asarray(goal, np.float64)
    return np.stack([g[..., 0] * np.cos(g[..., 1]), g[..., 0] * np.sin(g[..., 1])], axis=-1)


def integrate_unicycle(velocities: np.ndarray, dt: float, start: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Exact unicycle integration of piecewise-constant (v, ω): (..., T, 2) -> waypoints (..., T, 3).

    Waypoint k is the pose (x, y, yaw) after applying actions 0..k for ``dt`` seconds each,
    starting from ``start`` (default: the robot frame at the current step). Each step follows the
    arc of constant curvature exactly (a straight segment when ω is ~0), so a constant (v, ω)
    traces a circle of radius v / ω.
    """
    vel = np.asarray(velocities, np.float64)
    if vel.ndim < 2 or vel.shape[-1] != 2:
        raise ValueError(f"velocities must be (..., T, 2), got {vel.shape}")
    v, w = vel[..., 0], vel[..., 1]  # (..., T)
    dtheta = w * dt
    yaw0 = float(start[2])
    yaw_end = yaw0 + np.cumsum(dtheta, axis=-1)  # heading after each step
    yaw_begin = yaw_end - dtheta
    small = np.abs(dtheta) < 1e-9
    safe_w = np.where(small, 1.0, w)
    # Arc: dx = v/ω (sin θ1 - sin θ0), dy = -v/ω (cos θ1 - cos θ0); straight: v dt (cos θ0, sin θ0).
    dx = np.where(small, v * dt * np.cos(yaw_begin), v / safe_w * (np.sin(yaw_end) - np.sin(yaw_begin)))
    dy = np.where(small, v * dt * np.sin(yaw_begin), -v / safe_w * (np.cos(yaw_end) - np.cos(yaw_begin)))
    x = start[0] + np.cumsum(dx, axis=-1)
    y = start[1] + np.cumsum(dy, axis=-1)
    return np.stack([x, y, yaw_end], axis=-1).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Provenance written next to the contract in every exported .onnx (keys outside the contract prefix)
# --------------------------------------------------------------------------------------------

#: sha256 of the exported weights (see ``export.onnx_export.weights_sha256``), not of the .onnx file.
WEIGHTS_SHA256_KEY = "vanp.weights_sha256"
#: sha256 of the checkpoint's training config as canonical JSON (sorted keys, compact separators).
CONFIG_SHA256_KEY = "vanp.config_sha256"
METRICS_KEY = "vanp.metrics"  # JSON object: the checkpoint's evaluation metrics
MODEL_NAME_KEY = "vanp.model_name"
MODEL_VERSION_KEY = "vanp.model_version"  # first 12 hex digits of the weights sha256
GRAPH_KEY = "vanp.graph"  # policy | encoder | head
VARIANT_KEY = "vanp.variant"  # fp32 | fp16 | int8


#: Older exports wrote provenance under these keys; readers accept them after the canonical key.
LEGACY_SHA256_KEYS = ("vanp.sha256", "weights_sha256", "sha256")
LEGACY_VERSION_KEYS = ("vanp.version", "model_version")
LEGACY_NAME_KEYS = ("model_name",)


# --------------------------------------------------------------------------------------------
# Artifact layout: the file names of an exported artifact directory (DESIGN.md, "Where things land")
# --------------------------------------------------------------------------------------------

POLICY_FILE = "policy.onnx"  # uint8 frames (B, τP, H, W, 3) + goal (B, 2) -> normalized actions (B, τF, 2)
ENCODER_FILE = "encoder.onnx"  # streaming: uint8 frame (B, H, W, 3) -> embeddings (B, E)
HEAD_FILE = "head.onnx"  # streaming: embeddings (B, τP, E) + goal (B, 2) -> actions (B, τF, 2)
FP16_FILE = "policy.fp16.onnx"
INT8_FILE = "policy.int8.onnx"
REPORT_JSON = "report.json"
REPORT_MD = "report.md"


@dataclass(frozen=True)
class ModelInfo:
    """Which model answers: name, version and the sha256 of its exported weights (every answer carries it)."""

    name: str
    version: str
    sha256: str

    def to_dict(self) -> dict[str, str]:
        """Plain dict for JSON answers."""
        return asdict(self)


def model_info_from_metadata(
    meta: dict[str, str], default_name: str, default_version: str = "1", report: dict[str, Any] | None = None
) -> ModelInfo:
    """Name, version and weights sha256 of an exported graph: its metadata first (canonical key, then older
    ones), then the artifact's ``report.json`` (``report``), then the defaults."""

    def pick(keys: tuple[str, ...], default: str) -> str:
        for key in keys:
            if meta.get(key):
                raw = meta[key]
                try:
                    value = json.loads(raw)
                    return str(value) if not isinstance(value, dict | list) else raw
                except json.JSONDecodeError:
                    return raw
        for key in keys:
            short = key.split(".")[-1]
            if isinstance(report, dict) and report.get(short):
                return str(report[short])
        return default

    return ModelInfo(
        name=pick((MODEL_NAME_KEY, *LEGACY_NAME_KEYS), default_name),
        version=pick((MODEL_VERSION_KEY, *LEGACY_VERSION_KEYS), default_version),
        sha256=pick((WEIGHTS_SHA256_KEY, *LEGACY_SHA256_KEYS), "unknown"),
    )


def provenance_from_metadata(meta: dict[str, str]) -> dict[str, Any]:
    """The provenance fields of an exported model's metadata (missing ones are None; metrics parsed)."""
    keys = {
        "name": MODEL_NAME_KEY,
        "version": MODEL_VERSION_KEY,
        "weights_sha256": WEIGHTS_SHA256_KEY,
        "config_sha256": CONFIG_SHA256_KEY,
        "graph": GRAPH_KEY,
        "variant": VARIANT_KEY,
    }
    out: dict[str, Any] = {field_: meta.get(key) for field_, key in keys.items()}
    try:
        out["metrics"] = json.loads(meta[METRICS_KEY]) if METRICS_KEY in meta else {}
    except json.JSONDecodeError as exc:
        raise ContractError(f"metadata {METRICS_KEY!r} is not valid JSON: {exc}") from None
    return out


# --------------------------------------------------------------------------------------------
# Int8 portability: which CPU class an int8 graph's answers were checked on
# --------------------------------------------------------------------------------------------
# onnxruntime picks its int8 kernels by CPU: on x86-64 with AVX2 only, u8 x s8 products are summed
# in pairs into int16 with saturation (VPMADDUBSW), while AVX-VNNI / AVX-512 VNNI / AMX accumulate
# in int32 and ARM64 widens before it adds. The same int8 graph can therefore answer differently on
# different CPU classes; an int8 artifact records its quantization scheme and the class it was
# checked on, and the service warns when it runs on another one (see export/quantize.py).

#: The int8 recipe of the graph (``export.quantize.INT8_SCHEME``), e.g. ``qdq-u8s8-w7``.
INT8_SCHEME_KEY = "vanp.int8.scheme"
#: JSON list of the CPU classes (:func:`cpu_class`) on which the int8 graph passed the export check.
INT8_CHECKED_ON_KEY = "vanp.int8.checked_on"
#: Overrides the detected CPU class (tests; a CPU whose flags the detection misreads).
CPU_CLASS_ENV = "VANP_CPU_CLASS"


def cpu_class(cpuinfo: str | None = None, machine: str | None = None) -> str:
    """The CPU class that decides onnxruntime's int8 kernels, e.g. ``x86-64-avx2`` or ``arm64-dotprod``.

    x86-64: ``amx`` (AMX-INT8), ``avx512-vnni``, ``avx-vnni``, ``avx2``, else ``x86-64``. ARM64:
    ``i8mm``, ``dotprod`` (SDOT/UDOT), else ``neon``. Read from ``/proc/cpuinfo`` flags (Linux);
    ``$VANP_CPU_CLASS`` wins when set. Elsewhere (no cpuinfo) the bare architecture name.
    """
    import os
    import platform

    override = os.environ.get(CPU_CLASS_ENV, "").strip()
    if override and cpuinfo is None:
        return override
    arch = (machine or platform.machine()).lower()
    live = cpuinfo is None
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
                cpuinfo = fh.read()
        except OSError:
            cpuinfo = ""
    flags: set[str] = set()
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            flags.update(value.split())
    if arch in ("aarch64", "arm64") and live:
        flags |= _arm64_hwcap_flags()  # what the kernel (or an emulator) grants, even where cpuinfo is sparse
    if arch in ("x86_64", "amd64"):
        for flag, name in (("amx_int8", "amx"), ("avx512_vnni", "avx512-vnni"), ("avx_vnni", "avx-vnni"), ("avx2", "avx2")):
            if flag in flags:
                return f"x86-64-{name}"
        return "x86-64"
    if arch in ("aarch64", "arm64"):
        for flag, name in (("i8mm", "i8mm"), ("asimddp", "dotprod")):
            if flag in flags:
                return f"arm64-{name}"
        return "arm64-neon"
    return arch or "unknown"


def _arm64_hwcap_flags() -> set[str]:
    """ARM64 Linux: dot-product / i8mm support from ``getauxval(AT_HWCAP / AT_HWCAP2)``; empty elsewhere."""
    import ctypes

    try:
        getauxval = ctypes.CDLL(None).getauxval
    except (OSError, AttributeError):
        return set()
    getauxval.restype = ctypes.c_ulong
    getauxval.argtypes = [ctypes.c_ulong]
    hwcap, hwcap2 = getauxval(16), getauxval(26)  # AT_HWCAP, AT_HWCAP2
    found = set()
    if hwcap & (1 << 20):  # HWCAP_ASIMDDP: SDOT/UDOT
        found.add("asimddp")
    if hwcap2 & (1 << 13):  # HWCAP2_I8MM: SMMLA/UMMLA
        found.add("i8mm")
    return found


def int8_cpu_warning(meta: dict[str, str], current: str | None = None) -> str | None:
    """A warning when ``meta`` is an int8 graph not checked on this CPU class (``current``); else None."""
    if meta.get(VARIANT_KEY) != "int8":
        return None
    current = current or cpu_class()
    raw = meta.get(INT8_CHECKED_ON_KEY)
    try:
        checked = [str(c) for c in json.loads(raw)] if raw else []
    except (json.JSONDecodeError, TypeError):
        checked = []
    if current in checked:
        return None
    scheme = meta.get(INT8_SCHEME_KEY, "unrecorded (exported before int8 schemes were recorded)")
    where = ", ".join(checked) if checked else "no recorded CPU class"
    return (
        f"int8 model (scheme {scheme}) was checked on {where}, but this CPU is {current}: onnxruntime's int8 "
        f"kernels differ by CPU class and its answers were not checked here; re-export with --int8 on this "
        f"class of machine, or serve the fp32/fp16 graph"
    )
