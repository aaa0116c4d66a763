"""Edge variants of ``policy.onnx``: fp16 weights/activations and static int8 (QDQ) calibrated on real windows.

Static QDQ quantization (per-channel int8 weights, uint8 activations, MinMax calibration) keeps
convolutions as fast QLinear kernels; dynamic quantization would turn them into slow ConvInteger ops
on the CPU. Only Conv / MatMul / Gemm are quantized: LayerNorm, Softmax and the goal features stay
in float, where int8 would cost accuracy for no speed.

**Weights use 7 bits (``reduce_range``), so every CPU computes what the graph says** (scheme
:data:`INT8_SCHEME`). On x86-64 CPUs with AVX2 but no VNNI, onnxruntime's u8 x s8 kernels use
``VPMADDUBSW``, which adds two u8 x s8 products into a *saturating int16*: with full-range weights
``2 x 255 x 127 = 64770`` overflows ``32767``, and the answer differs from the QDQ graph's own
arithmetic. AVX-VNNI / AVX-512 VNNI / AMX (``VPDPBUSD``, int32 accumulation) and ARM64 (widening
multiply-accumulate, or SDOT/UDOT into int32) do not saturate. With weights in [-64, 64] the pair sum
stays within ``2 x 255 x 64 = 32640``, so no kernel saturates. Measured on the committed tiny test
policy (``bench/int8_cpu_check.py``): on an AVX2-only AMD EPYC, full-range u8s8 deviated 0.115 (max
abs, normalized actions) from the graph's own QDQ arithmetic, 7-bit weights 0.026; on ARM64 (qemu,
NEON / dot-product / i8mm paths) full range deviated 0.025 and 7 bits gave the x86 numbers exactly.
``tests/export/test_int8.py`` holds a worst-case single-layer graph to the graph's arithmetic on
whatever CPU runs the suite.

**The frames' normalization is folded into the first convolution** (:func:`fold_normalization`,
scheme :data:`INT8_SCHEME`). The exported graph turns the uint8 frames into floats and normalizes them
(``Cast``, ``/ 255``, ``- mean``, ``/ std``) on every full-resolution frame before the first
convolution; on the small backbone those elementwise ops cost as much as its int8 convolutions save
(``bench/ort_profile.py --by-op``, docs/benchmarks.md). ``(x / 255 - mean) / std`` is ``a x + d`` per
channel, so the first convolution's weights absorb ``a`` and its bias ``d``:

- when the first convolution has at least :data:`FIRST_CONV_INT8_MIN_CHANNELS` output channels, it
  is quantized and **reads the uint8 pixels themselves**: input scale 1, zero point the mean pixel
  (:func:`frame_zero_point`, 114 for ImageNet's mean/std), so no float frame is ever made.
  onnxruntime's int8 convolution pads with the zero point, i.e. with the pixel value 114 where the
  float graph pads the normalized frame with 0 (the mean pixel, 104–124 per channel): only the
  outputs whose window overlaps the border differ, by that small pad difference (normalized
  −0.17 / −0.04 / +0.18 instead of 0), and the export check measures the result;
- narrower first convolutions (the default model's 3 -> 8) stay in float: onnxruntime's int8 kernel
  ran that layer 2.5x slower than its fp32 NCHWc kernel and cost accuracy (docs/benchmarks.md,
  "int8 speed"); the fold is then exact: the border's bias is a per-position constant map added
  after the convolution.

Where the graph has no such chain, the per-channel constants are broadcast to whole frames instead
(:func:`expand_channel_constants`): onnxruntime runs int8 convolutions in NHWC and drops the frames'
transpose, and a ``(1, 3, 1, 1)`` mean/std broadcast over an innermost axis of 3 is over 10x slower.

**ReLUs are folded into the convolution before them** (``Relu`` in :data:`INT8_OPS`: onnxruntime's
quantizer drops a ReLU whose output range starts at 0 and gives its range to the producer). Left in
float, every ReLU sat between a DequantizeLinear and a QuantizeLinear on a whole feature map: a
requantization costing about as much as the int8 convolution after it.

The layer that writes the actions (:func:`output_layers`) stays in float, as is usual for a
network's last layer: every output passes through it, and its int8 rounding was the worst-case error
(on the default model, max abs vs fp32 0.107 with it quantized, 0.037 without; it is ~1 % of the
head's FLOPs).
"""

from __future__ import annotations

import contextlib
import io
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
from onnx import numpy_helper

from export.checks import Windows
from export.contract import Contract

log = logging.getLogger(__name__)

#: Quantized op types. Relu is quantized as a removable activation: folded into its producer's output range.
INT8_OPS = ["Conv", "MatMul", "Gemm", "Relu"]
#: The int8 recipe, recorded in every int8 graph's metadata (``export.contract.INT8_SCHEME_KEY``):
#: QDQ, u8 activations (MinMax), s8 per-channel weights reduced to 7 bits, the frames' normalization
#: and the ReLUs folded (module docstring). ``qdq-u8s8-w7`` was the same without the folds.
INT8_SCHEME = "qdq-u8s8-w7-fold"
#: The first convolution is quantized (and reads uint8 pixels) from this many output channels up.
FIRST_CONV_INT8_MIN_CHANNELS = 16

FP16_KEEP_FLOAT32 = ["Gelu"]
_ELEMENTWISE = {"Add", "Sub", "Mul", "Div"}


def expand_channel_constants(model: onnx.ModelProto) -> int:
    """Broadcast ``(1, C, 1, 1)`` constants of elementwise ops to their frames' ``(1, C, H, W)``; returns how many.

    Only where shape inference knows the other operand's ``(N, C, H, W)`` with fixed C, H, W. Each
    rewritten input gets its own expanded copy, so other users of the constant are untouched.
    """
    inits = {t.name: t for t in model.graph.initializer}
    shapes: dict[str, list[int | None]] = {}
    for vi in [*model.graph.value_info, *model.graph.input]:
        dims = vi.type.tensor_type.shape.dim
        shapes[vi.name] = [d.dim_value if d.HasField("dim_value") else None for d in dims]
    expanded = 0
    for node in model.graph.node:
        if node.op_type not in _ELEMENTWISE or len(node.input) != 2:
            continue
        for k, name in enumerate(node.input):
            const = inits.get(name)
            other = shapes.get(node.input[1 - k])
            if const is None or other is None or len(other) != 4:
                continue
            c, h, w = other[1], other[2], other[3]
            if c is None or h is None or w is None or list(const.dims) != [1, c, 1, 1] or (h, w) == (1, 1):
                continue
            full = np.ascontiguousarray(np.broadcast_to(numpy_helper.to_array(const), (1, c, h, w)))  # (1, C, H, W)
            new_name = f"{name}_expanded_{node.name or expanded}"
            model.graph.initializer.append(numpy_helper.from_array(full, new_name))
            node.input[k] = new_name
            expanded += 1
    used = {i for n in model.graph.node for i in n.input} | {o.name for o in model.graph.output}
    keep = [t for t in model.graph.initializer if t.name in used]
    if len(keep) != len(model.graph.initializer):
        del model.graph.initializer[:]
        model.graph.initializer.extend(keep)
    return expanded


def to_fp16(src: Path, dst: Path) -> Path:
    """fp16 copy of ``src`` with float32 inputs/outputs kept (uint8 frames stay uint8)."""
    from onnxruntime.transformers import float16

    model = onnx.load(str(src))
    # Gelu stays float32: onnxruntime 1.32's CPU fusion of an fp16 Gelu crashes the process at load.
    block = [*float16.DEFAULT_OP_BLOCK_LIST, *FP16_KEEP_FLOAT32]
    m16 = float16.convert_float_to_float16(model, keep_io_types=True, op_block_list=block)
    _topological_sort(m16.graph)  # the converter appends its input Casts at the end of the node list
    onnx.save(m16, str(dst))
    return dst


def _topological_sort(graph: onnx.GraphProto) -> None:
    """Reorder ``graph.node`` so every node comes after the producers of its inputs (stable otherwise)."""
    available = {i.name for i in graph.input} | {t.name for t in graph.initializer} | {""}
    pending = list(graph.node)
    ordered: list[onnx.NodeProto] = []
    while pending:
        ready = [n for n in pending if all(i in available for i in n.input)]
        if not ready:
            raise ValueError(f"graph has a cycle or dangling inputs near node {pending[0].name!r}")
        ids = {id(n) for n in ready}
        for n in ready:
            ordered.append(n)
            available.update(n.output)
        pending = [n for n in pending if id(n) not in ids]
    copies = [onnx.NodeProto.FromString(n.SerializeToString()) for n in ordered]
    del graph.node[:]
    graph.node.extend(copies)


class _Reader:
    """onnxruntime CalibrationDataReader over calibration windows, a few windows per batch."""

    def __init__(self, windows: Windows | list[dict[str, np.ndarray]], contract: Contract, batch: int = 4) -> None:
        if isinstance(windows, list):  # ready-made feeds, e.g. single frames for the streaming encoder.onnx
            self._items = iter(windows)
            return
        self._items = iter([windows.feeds(contract, slice(i, i + batch)) for i in range(0, len(windows), batch)])

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._items, None)

    def rewind(self) -> None:  # pragma: no cover - onnxruntime calls it for some calibrators only
        pass


def _nearest_quantizable(starts: list[str], step: Callable[[str], list[onnx.NodeProto]],
                         onward: Callable[[onnx.NodeProto], Sequence[str]]) -> list[str]:
    """Walk the graph from tensors ``starts`` (``step``: a tensor's next nodes; ``onward``: a node's next tensors)
    and return the names of the first quantizable nodes (Conv/MatMul/Gemm) met on each path."""
    found: list[str] = []
    seen: set[int] = set()
    stack = list(starts)
    while stack:
        for node in step(stack.pop()):
            if id(node) in seen:
                continue
            seen.add(id(node))
            if node.op_type in INT8_OPS:
                found.append(node.name)
                continue  # stop here: everything beyond may be quantized
            stack.extend(onward(node))
    return found


def output_layers(model: onnx.ModelProto) -> list[str]:
    """Names of the quantizable nodes nearest each graph output: the last layers."""
    producer = {out: node for node in model.graph.node for out in node.output}
    return _nearest_quantizable([o.name for o in model.graph.output],
                                lambda t: [producer[t]] if t in producer else [], lambda n: n.input)


def input_layers(model: onnx.ModelProto, name: str) -> list[str]:
    """Names of the quantizable nodes nearest the graph input ``name``: its first layers."""
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in model.graph.node:
        for i in node.input:
            consumers.setdefault(i, []).append(node)
    return _nearest_quantizable([name], lambda t: consumers.get(t, []), lambda n: n.output)


@dataclass(frozen=True)
class _Normalization:
    """The frames' ``Cast -> Div(255) -> Sub(mean) -> Div(std) -> Conv`` chain, with per-channel constants."""

    cast: onnx.NodeProto
    ops: tuple[onnx.NodeProto, onnx.NodeProto, onnx.NodeProto]  # Div(255), Sub(mean), Div(std)
    conv: onnx.NodeProto
    scale: np.ndarray  # (C,) a: normalized = a * pixel + d
    offset: np.ndarray  # (C,) d


def _find_normalization(model: onnx.ModelProto) -> _Normalization | None:
    """The normalization chain ahead of the first convolution, or None if the graph has no such chain."""
    g = model.graph
    inits = {t.name: t for t in g.initializer}
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for n in g.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)

    def per_channel(name: str, channels: int) -> np.ndarray | None:
        t = inits.get(name)
        if t is None:
            return None
        v = numpy_helper.to_array(t).astype(np.float64)
        if v.size == 1:
            return np.full(channels, float(v.reshape(())))
        if v.ndim != 4 or v.shape[0] != 1 or v.shape[1] != channels:
            return None
        v = v.reshape(channels, -1)  # (1, C, 1|H, 1|W) -> (C, 1|H*W): expanded constants are constant per channel
        return v[:, 0] if (v == v[:, :1]).all() else None

    for cast in (n for n in g.node if n.op_type == "Cast"):
        chain, tensor = [], cast.output[0]
        for op in ("Div", "Sub", "Div", "Conv"):
            nxt = consumers.get(tensor, [])
            if len(nxt) != 1 or nxt[0].op_type != op or nxt[0].input[0] != tensor:
                break
            chain.append(nxt[0])
            tensor = nxt[0].output[0]
        if len(chain) != 4:
            continue
        div255, sub, div_std, conv = chain
        w = inits.get(conv.input[1])
        if w is None or len(w.dims) != 4 or _attr(conv, "group", 1) != 1:
            continue
        c = int(w.dims[1])
        k, mean, std = (per_channel(n.input[1], c) for n in (div255, sub, div_std))
        if k is None or mean is None or std is None:
            continue
        return _Normalization(cast, (div255, sub, div_std), conv, scale=1.0 / (k * std), offset=-mean / std)
    return None


def _attr(node: onnx.NodeProto, name: str, default: Any) -> Any:
    return next((onnx.helper.get_attribute_value(a) for a in node.attribute if a.name == name), default)


def frame_zero_point(norm: _Normalization) -> int:
    """The uint8 pixel whose normalized value is nearest 0 over all channels (least squares): the pad value."""
    mean_pixel = -norm.offset / norm.scale  # (C,) pixel value normalizing to 0
    weights = norm.scale**2
    return int(np.clip(np.rint((weights * mean_pixel).sum() / weights.sum()), 0, 255))


def _border_bias(w: np.ndarray, b: np.ndarray, offset: np.ndarray, conv: onnx.NodeProto, h: int, wd: int) -> np.ndarray:
    """(1, O, Ho, Wo) bias of a convolution on ``a x + d`` taken on ``x``: ``b`` + the in-frame taps' ``W d``.

    Interior positions get ``b + sum(W d)``; where the kernel overlaps the zero padding, the padded taps
    add nothing (they pad the *normalized* frame with 0), so the map is exact at the border too.
    """
    (kh, kw), (sy, sx) = w.shape[2:], _attr(conv, "strides", [1, 1])
    dy, dx = _attr(conv, "dilations", [1, 1])
    top, left, bottom, right = _attr(conv, "pads", [0, 0, 0, 0])
    ho, wo = (h + top + bottom - dy * (kh - 1) - 1) // sy + 1, (wd + left + right - dx * (kw - 1) - 1) // sx + 1
    rows = np.array([[0 <= y * sy - top + i * dy < h for y in range(ho)] for i in range(kh)], np.float64)  # (kh, Ho)
    cols = np.array([[0 <= x * sx - left + j * dx < wd for x in range(wo)] for j in range(kw)], np.float64)  # (kw, Wo)
    wd_ = np.einsum("ocij,c->oij", w, offset)  # (O, kh, kw): each tap's W d
    return (b[:, None, None] + np.einsum("oij,iy,jx->oyx", wd_, rows, cols))[None]  # (1, O, Ho, Wo)


@dataclass(frozen=True)
class Folded:
    """How :func:`fold_normalization` folded the frames' normalization into the first convolution."""

    conv: str  # the first convolution's node name
    quantized: bool  # True: the conv is quantized and reads uint8 pixels (zero point below); False: it stays float
    zero_point: int  # the pixels' zero point (quantized only)
    centred: str  # the float tensor ``pixel - zero_point`` that quantize_static sees (quantized only)
    frames_u8: str  # the uint8 tensor (N, C, H, W) that feeds the cast


def fold_normalization(model: onnx.ModelProto, min_int8_channels: int | None = None) -> Folded | None:
    """Fold ``(x / k - mean) / std`` into the first convolution, in place; None if the graph has no such chain.

    Quantized first conv (>= ``min_int8_channels`` outputs): ``Cast -> Sub(z) -> Conv(W a, b + sum W (d + a z))``,
    where ``Sub``'s output is given scale 1 and zero point ``z`` at quantization and then replaced by the
    uint8 frames (:func:`feed_uint8_frames`). Float first conv: ``Cast -> Conv(W a) -> Add(border bias)``, exact.
    A float fold needs shape inference's (N, C, H, W) for the cast output (``quant_pre_process``
    provides it); without it this returns None and changes nothing.
    ``min_int8_channels`` defaults to :data:`FIRST_CONV_INT8_MIN_CHANNELS` (read at call time).
    """
    if min_int8_channels is None:
        min_int8_channels = FIRST_CONV_INT8_MIN_CHANNELS
    norm = _find_normalization(model)
    if norm is None:
        return None
    g = model.graph
    inits = {t.name: t for t in g.initializer}
    w = numpy_helper.to_array(inits[norm.conv.input[1]]).astype(np.float64)  # (O, C, kh, kw)
    b = numpy_helper.to_array(inits[norm.conv.input[2]]).astype(np.float64) if len(norm.conv.input) > 2 else np.zeros(w.shape[0])
    a, d = norm.scale, norm.offset
    w_folded = (w * a[None, :, None, None]).astype(np.float32)  # (O, C, kh, kw)
    prefix = norm.conv.name or norm.conv.output[0]
    w_name = f"{prefix}_weight_normalization_folded"
    cast_out, frames_u8 = norm.cast.output[0], norm.cast.input[0]
    quantized = w.shape[0] >= min_int8_channels
    dims = _shape(model, cast_out)
    if not quantized and (dims is None or len(dims) != 4 or dims[2] is None or dims[3] is None):
        return None  # the float fold's border map needs a static (H, W); the caller expands the constants instead
    g.initializer.append(numpy_helper.from_array(w_folded, w_name))
    if quantized:
        z = frame_zero_point(norm)
        centred, z_name, b_name = f"{cast_out}_centred", f"{prefix}_frame_zero_point", f"{prefix}_bias_normalization_folded"
        g.initializer.append(numpy_helper.from_array(np.array(float(z), np.float32), z_name))
        g.initializer.append(numpy_helper.from_array((b + np.einsum("ocij,c->o", w, d + a * z)).astype(np.float32), b_name))
        new = onnx.helper.make_node("Sub", [cast_out, z_name], [centred], name=f"{prefix}_centre_frames")
        norm.conv.input[:] = [centred, w_name, b_name]
    else:
        z, centred = 0, ""
        assert dims is not None and dims[2] is not None and dims[3] is not None
        bias = _border_bias(w, b, d, norm.conv, dims[2], dims[3]).astype(np.float32)
        b_name, out = f"{prefix}_border_bias", norm.conv.output[0]
        g.initializer.append(numpy_helper.from_array(bias, b_name))
        norm.conv.input[:] = [cast_out, w_name]
        norm.conv.output[0] = f"{out}_before_bias"
        new = onnx.helper.make_node("Add", [norm.conv.output[0], b_name], [out], name=f"{prefix}_add_border_bias")
    at = list(g.node).index(norm.conv)
    g.node.insert(at if quantized else at + 1, new)  # the centring Sub right before the conv, the bias Add after it
    for node in norm.ops:
        g.node.remove(node)
    _drop_unused_initializers(model)
    return Folded(conv=norm.conv.name, quantized=quantized, zero_point=z, centred=centred, frames_u8=frames_u8)


def _shape(model: onnx.ModelProto, name: str) -> list[int | None] | None:
    for vi in [*model.graph.value_info, *model.graph.input, *model.graph.output]:
        if vi.name == name:
            return [d.dim_value if d.HasField("dim_value") else None for d in vi.type.tensor_type.shape.dim]
    return None


def _drop_unused_initializers(model: onnx.ModelProto) -> None:
    used = {i for n in model.graph.node for i in n.input} | {o.name for o in model.graph.output}
    keep = [t for t in model.graph.initializer if t.name in used]
    if len(keep) != len(model.graph.initializer):
        del model.graph.initializer[:]
        model.graph.initializer.extend(keep)


def feed_uint8_frames(model: onnx.ModelProto, folded: Folded) -> None:
    """After quantization: the first conv's input DequantizeLinear reads the uint8 frames; Cast/Sub/Quantize go.

    ``Quantize(Cast(x) - z; scale 1, zero point z)`` is ``x`` for every uint8 ``x``, so this changes no value.
    """
    g = model.graph
    q = [n for n in g.node if n.op_type == "QuantizeLinear" and n.input[0] == folded.centred]
    if len(q) != 1:
        raise ValueError(f"int8: expected one QuantizeLinear of {folded.centred!r}, found {len(q)}")
    readers = [n for n in g.node if q[0].output[0] in n.input]
    if not readers or any(n.op_type != "DequantizeLinear" for n in readers):
        raise ValueError(f"int8: {folded.centred!r} is read by something other than DequantizeLinear")
    for n in readers:
        n.input[0] = folded.frames_u8
    g.node.remove(q[0])
    tensor = folded.centred
    for op in ("Sub", "Cast"):  # the centring Sub, then the Cast before it, each if nothing else reads it
        node = next((n for n in g.node if n.op_type == op and tensor in n.output), None)
        if node is None or any(tensor in n.input for n in g.node):
            break
        tensor = node.input[0]
        g.node.remove(node)
    _drop_unused_initializers(model)


@dataclass(frozen=True)
class Int8Prep:
    """What :func:`prepare_for_int8` changed: the normalization folded (or constants expanded), nodes kept in float."""

    folded: Folded | None
    expanded: int
    keep_float: list[str]


def prepare_for_int8(src: Path, dst: Path, fold: bool = True) -> Int8Prep:
    """onnxruntime's pre-processing (shape inference, graph cleanup), then :func:`fold_normalization`.

    Without the chain (or with ``fold=False``) the per-channel constants are expanded instead
    (:func:`expand_channel_constants`). A float first conv is among ``keep_float``.
    """
    from onnxruntime.quantization.shape_inference import quant_pre_process

    with contextlib.redirect_stdout(io.StringIO()):
        quant_pre_process(str(src), str(dst))
    model = onnx.load(str(dst))
    folded = fold_normalization(model) if fold else None
    n = 0 if folded is not None else expand_channel_constants(model)
    onnx.save(model, str(dst))
    keep = output_layers(model)
    if folded is not None and not folded.quantized:
        keep.append(folded.conv)
    return Int8Prep(folded=folded, expanded=n, keep_float=keep)


def int8_options() -> dict[str, Any]:
    """``quantize_static`` options of :data:`INT8_SCHEME` (also used by the tests' worst-case layer)."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType

    return {
        "quant_format": QuantFormat.QDQ,
        "per_channel": True,
        "activation_type": QuantType.QUInt8,
        "weight_type": QuantType.QInt8,
        "calibrate_method": CalibrationMethod.MinMax,
        "reduce_range": True,  # 7-bit weights: no int16 saturation on AVX2-only CPUs (module docstring)
    }


def to_int8_static(
    src: Path, dst: Path, calib: Windows | list[dict[str, np.ndarray]], contract: Contract, work_dir: Path, *,
    fold: bool = True,
    op_types: list[str] | None = None, reduce_range: bool = True,
) -> Path:
    """Static QDQ int8 copy of ``src``, activation ranges calibrated on ``calib`` windows.

    ``calib`` may instead be a list of input feeds (name -> batch) for a graph with other inputs than
    ``policy.onnx``'s, such as the streaming ``encoder.onnx`` (bench/bench_zenoh.py).

    The defaults are :data:`INT8_SCHEME`; ``fold=False, op_types=["Conv", "MatMul", "Gemm"]`` is the
    older ``qdq-u8s8-w7`` and ``reduce_range=False`` full-range weights (for bench/bench_int8.py).
    """
    from onnxruntime.quantization import CalibrationDataReader, quantize_static

    class Reader(_Reader, CalibrationDataReader):
        pass

    pre = work_dir / f".{dst.stem}-pre.onnx"
    prep = prepare_for_int8(src, pre, fold=fold)
    if contract.io.velocity_name is not None:  # the robot's odometry: its first layer stays float (docs/edge.md)
        prep.keep_float.extend(input_layers(onnx.load(str(pre)), contract.io.velocity_name))
    options = {**int8_options(), "reduce_range": reduce_range}
    folded = prep.folded
    if folded is not None and folded.quantized:  # the centred pixels are the uint8 frames: scale 1, zero point z
        overrides = {folded.centred: [{"scale": np.array(1.0, np.float32), "zero_point": np.array(folded.zero_point, np.uint8)}]}
        options["extra_options"] = {"TensorQuantOverrides": overrides}
    with contextlib.redirect_stdout(io.StringIO()):  # onnxruntime's quantization logging is noisy
        quantize_static(
            str(pre),
            str(dst),
            Reader(calib, contract),
            op_types_to_quantize=INT8_OPS if op_types is None else op_types,
            nodes_to_exclude=prep.keep_float,
            **options,
        )
    pre.unlink(missing_ok=True)
    for leftover in work_dir.glob("*.onnx-augmented*"):  # calibration scratch files, if any remain
        leftover.unlink(missing_ok=True)
    if folded is not None and folded.quantized:
        model = onnx.load(str(dst))
        feed_uint8_frames(model, folded)
        onnx.save(model, str(dst))
    how = ("none" if folded is None else
           f"into int8 {folded.conv}, which reads uint8 pixels (zero point {folded.zero_point})" if folded.quantized
           else f"into float {folded.conv} (exact)")
    log.info("int8 QDQ model calibrated on %d %s windows (normalization folded: %s; %d constants expanded; "
             "kept in float: %s)", len(calib), getattr(calib, "split", "given"), how, prep.expanded, ", ".join(prep.keep_float) or "none")
    return dst


def qdq_reference_session(path: Path, threads: int = 1) -> ort.InferenceSession:
    """``path`` with every graph optimization off: its QDQ nodes run as written (dequantize, float op).

    That is the int8 graph's own arithmetic in float, the same on every CPU (up to float rounding).
    The optimized session fuses QDQ into integer kernels chosen by CPU class; comparing the two shows
    how far this CPU's int8 kernels stray from the graph.
    """
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
