"""int8 on its own: the scheme every CPU computes faithfully, its metadata, its checks and the service's warning.

Kept apart from the shared artifact fixtures on purpose: int8 kernels differ by CPU class (see
export/quantize.py), so only these tests fail when int8 is wrong on a machine. Each holds on
AVX2-only and AVX-512 (VNNI/AMX) x86-64 alike: none compares against a number measured on one CPU.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper

from export.checks import load_windows
from export.contract import (
    CPU_CLASS_ENV,
    INT8_CHECKED_ON_KEY,
    INT8_SCHEME_KEY,
    Contract,
    cpu_class,
    int8_cpu_warning,
    provenance_from_metadata,
)
from export.quantize import INT8_SCHEME, int8_options, qdq_reference_session

INT8 = "policy.int8.onnx"


def _session(path: Path) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def _meta(path: Path) -> dict[str, str]:
    return dict(_session(path).get_modelmeta().custom_metadata_map)


@pytest.fixture(scope="module")
def loaded(tiny_policy_checkpoint: Path):  # (model, contract, checkpoint)
    from training.policy_checkpoint import load_policy

    return load_policy(tiny_policy_checkpoint)


# ---- the worst case of one layer: the kernels must compute what the QDQ graph says -------------


def _worst_case_layer(op: str, path: Path, k: int = 64, n: int = 16) -> np.ndarray:
    """A float MatMul/Conv whose u8 x s8 pair sums reach the int16 limit: all inputs 1.0, weights ±1.

    Calibrated on [0, 1] inputs, every activation quantizes to 255 and every weight to the scheme's
    extreme (±127 full range, ±64 with 7 bits): ``2 x 255 x 127`` overflows int16, ``2 x 255 x 64`` does not.
    """
    if op == "MatMul":
        w = -np.ones((k, n), np.float32)  # (K, N)
        w[:, ::2] = 1.0  # both signs, per output channel
        shapes, out_shape = [1, k], [1, n]
    else:
        w = -np.ones((n, k, 3, 3), np.float32)  # (N, K, 3, 3)
        w[::2] = 1.0
        shapes, out_shape = [1, k, 8, 8], [1, n, 6, 6]
    graph = helper.make_graph(
        [helper.make_node(op, ["x", "w"], ["y"], name="layer")],
        "worst",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, shapes)],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, out_shape)],
        [numpy_helper.from_array(w, "w")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return np.ones(shapes, np.float32)


@pytest.mark.parametrize("op", ["MatMul", "Conv"])
def test_the_scheme_computes_what_the_graph_says_on_this_cpu(op: str, tmp_path: Path) -> None:
    """Optimized int8 (this CPU's kernels) vs the QDQ graph's own arithmetic, at the saturation worst case.

    Full-range u8s8 weights fail this on AVX2-only x86-64 (the answer comes out halved: VPMADDUBSW
    saturates); the project's 7-bit scheme must pass it on every CPU class.
    """
    from onnxruntime.quantization import CalibrationDataReader, quantize_static

    feed = _worst_case_layer(op, tmp_path / "float.onnx")

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._items = iter([{"x": np.zeros_like(feed)}, {"x": feed}])

        def get_next(self) -> dict[str, np.ndarray] | None:
            return next(self._items, None)

    root = logging.getLogger()  # quantize_static warns through the root logger about pre-processing
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            quantize_static(str(tmp_path / "float.onnx"), str(tmp_path / "q.onnx"), Reader(), op_types_to_quantize=[op], **int8_options())
    finally:
        root.setLevel(level)
    kernels = _session(tmp_path / "q.onnx").run(None, {"x": feed})[0]
    graph = qdq_reference_session(tmp_path / "q.onnx").run(None, {"x": feed})[0]
    peak = float(np.abs(graph).max())
    assert peak > 10  # the case is not degenerate
    # One output quantization step is 1/255 of the output range (< 1 % of the peak); saturation costs ~50 %.
    assert float(np.abs(kernels - graph).max()) <= 0.02 * peak, f"{cpu_class()}: int8 kernels stray from the graph"


# ---- the int8 artifact ------------------------------------------------------------------------


def test_int8_artifact_records_its_scheme_and_the_cpu_class_it_was_checked_on(tiny_int8_artifact: Path, loaded) -> None:
    model, contract, _ = loaded
    meta = _meta(tiny_int8_artifact / INT8)
    assert meta[INT8_SCHEME_KEY] == INT8_SCHEME
    assert json.loads(meta[INT8_CHECKED_ON_KEY]) == [cpu_class()]
    assert Contract.from_metadata(meta) == contract and provenance_from_metadata(meta)["variant"] == "int8"
    assert INT8_SCHEME_KEY not in _meta(tiny_int8_artifact / "policy.onnx")  # fp32 graphs carry no int8 keys
    rep = json.loads((tiny_int8_artifact / "report.json").read_text())
    assert rep["passed"] and rep["files"][INT8]["int8"] == {"scheme": INT8_SCHEME, "checked_on": [cpu_class()]}
    # Calibration used the train split, the checks the held-out test split.
    assert rep["data"]["calibration_split"] == "train" and rep["data"]["calibration_windows"] > 0
    assert rep["data"]["check_split"] == "test"
    v = rep["variants"]["int8"]
    assert {"mse_3s", "mse_5s", "mse_5s_vs_fp32", "max_abs_vs_qdq_reference", "qdq_reference_max_abs_vs_torch"} <= set(v)
    assert "int8 scheme" in (tiny_int8_artifact / "report.md").read_text()


def test_int8_parity_with_pytorch_on_held_out_windows(tiny_int8_artifact: Path, tiny_artifact_data: Path, loaded) -> None:
    model, contract, _ = loaded
    w = load_windows(tiny_artifact_data, contract, "test", 64)
    with torch.no_grad():
        ref = model(torch.from_numpy(w.frames), torch.from_numpy(w.goal)).numpy()
    io_ = contract.io
    out = _session(tiny_int8_artifact / INT8).run([io_.actions_name], {io_.frames_name: w.frames, io_.goal_name: w.goal})[0]
    diff = float(np.abs(out - ref).max())
    assert 0 < diff <= 0.1, f"int8 max abs {diff:.3g} on {cpu_class()}"  # > 0: genuinely quantized
    # The IO is the fp32 graph's.
    sig = [(i.name, i.shape, i.type) for i in _session(tiny_int8_artifact / INT8).get_inputs()]
    assert sig == [(i.name, i.shape, i.type) for i in _session(tiny_int8_artifact / "policy.onnx").get_inputs()]


def test_the_streaming_encoder_quantizes_from_ready_made_feeds(
    tiny_artifact: Path, tiny_artifact_data: Path, loaded, tmp_path: Path
) -> None:
    """``to_int8_static`` calibrates a graph other than ``policy.onnx`` (``encoder.onnx``: one frame input) from a
    list of feeds, as bench/bench_zenoh.py does; the QDQ graph keeps the encoder's inputs and tracks fp32."""
    from export.quantize import to_int8_static

    _, contract, _ = loaded
    name, (h, w) = contract.io.frame_name, (contract.input.height, contract.input.width)
    calib = load_windows(tiny_artifact_data, contract, "train", 8).frames.reshape(-1, h, w, 3)  # (8·τP, H, W, 3)
    test = load_windows(tiny_artifact_data, contract, "test", 4).frames.reshape(-1, h, w, 3)
    feeds = [{name: calib[i : i + 4]} for i in range(0, len(calib), 4)]
    dst = to_int8_static(tiny_artifact / "encoder.onnx", tmp_path / "encoder.int8.onnx", feeds, contract, tmp_path)
    ops = {n.op_type for n in onnx.load(str(dst)).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    fp32 = _session(tiny_artifact / "encoder.onnx")
    assert [(i.name, i.type) for i in _session(dst).get_inputs()] == [(i.name, i.type) for i in fp32.get_inputs()]
    ref = fp32.run(None, {name: test})[0]  # (N, E)
    out = qdq_reference_session(dst).run(None, {name: test})[0]  # the graph's own arithmetic: any CPU
    diff, scale = float(np.abs(out - ref).max()), float(np.abs(ref).max())
    assert 0 < diff <= 0.1 * scale, f"int8 encoder max abs {diff:.3g} against embeddings up to {scale:.3g}"


def _feed(contract, win) -> dict[str, np.ndarray]:
    return {contract.io.frames_name: win.frames, contract.io.goal_name: win.goal}


def test_int8_prep_folds_the_normalization_into_a_float_first_conv_exactly(
    tiny_int8_artifact: Path, tiny_artifact_data: Path, loaded, tmp_path: Path
) -> None:
    """The tiny policy's first conv (3 -> 8) stays float and absorbs ``(x / 255 - mean) / std``: same answers."""
    from export.quantize import prepare_for_int8

    _, contract, _ = loaded
    pre = tmp_path / "pre.onnx"
    prep = prepare_for_int8(tiny_int8_artifact / "policy.onnx", pre)
    assert prep.folded is not None and not prep.folded.quantized and prep.expanded == 0
    graph = onnx.load(str(pre)).graph
    first = next(n for n in graph.node if n.op_type == "Conv")
    cast = next(n for n in graph.node if n.op_type == "Cast")
    assert first.name == prep.folded.conv and [n.name for n in graph.node if cast.output[0] in n.input] == [first.name]
    win = load_windows(tiny_artifact_data, contract, "test", 16)
    before = _session(tiny_int8_artifact / "policy.onnx").run(None, _feed(contract, win))[0]
    np.testing.assert_allclose(_session(pre).run(None, _feed(contract, win))[0], before, rtol=0, atol=1e-5)
    # Kept in float: that conv and the layer that writes the actions (a Gemm/MatMul reading the head's last hidden layer).
    nodes = {n.name: n for n in graph.node}
    assert prep.keep_float[-1] == first.name and len(prep.keep_float) == 2
    assert nodes[prep.keep_float[0]].op_type in ("Gemm", "MatMul")
    # The shipped int8 graph was built that way: float weights on both, the rest quantized, ReLUs folded away.
    int8 = onnx.load(str(tiny_int8_artifact / INT8))
    inits = {t.name for t in int8.graph.initializer}
    for name in prep.keep_float:
        assert next(n for n in int8.graph.node if n.name == name).input[1] in inits  # not a DequantizeLinear output
    assert any(n.op_type == "DequantizeLinear" for n in int8.graph.node)
    # ReLUs after int8 convs are folded into the conv's output range: none sits between a Dequantize and a Quantize
    # (a requantization of a whole feature map). The float first conv's ReLU stays, before its QuantizeLinear.
    dequantized = {n.output[0] for n in int8.graph.node if n.op_type == "DequantizeLinear"}
    relus = [n for n in int8.graph.node if n.op_type == "Relu"]
    assert not any(n.input[0] in dequantized for n in relus) and len(relus) <= 1


def _first_conv_output(src: Path, dst: Path) -> str:
    """Copy ``src`` with the first Conv's output as an extra graph output; returns its name."""
    model = onnx.load(str(src))
    conv = next(n for n in model.graph.node if n.op_type == "Conv")
    out = conv.output[0]
    add = next((n for n in model.graph.node if n.op_type == "Add" and out in n.input), None)
    name = add.output[0] if add is not None and add.name.endswith("_add_border_bias") else out
    model.graph.output.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, None))
    onnx.save(model, str(dst))
    return name


def test_a_quantized_first_conv_reads_the_uint8_pixels(
    tiny_int8_artifact: Path, tiny_artifact_data: Path, loaded, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Wide first convs (16+ outputs; here forced to 8) are quantized on the raw pixels: no float frame at all.

    Before quantization the fold changes only the outputs whose window overlaps the border (the
    pixels are padded with the zero point, not the mean); feeding the uint8 frames to the first
    DequantizeLinear changes no value of the QDQ graph.
    """
    from export import quantize
    from export.quantize import prepare_for_int8, to_int8_static

    _, contract, _ = loaded
    monkeypatch.setattr(quantize, "FIRST_CONV_INT8_MIN_CHANNELS", 8)
    src = tiny_int8_artifact / "policy.onnx"
    pre = tmp_path / "pre.onnx"
    prep = prepare_for_int8(src, pre)
    assert prep.folded is not None and prep.folded.quantized and prep.folded.zero_point == 114  # ImageNet mean/std
    assert prep.folded.conv not in prep.keep_float
    win = load_windows(tiny_artifact_data, contract, "test", 8)
    name = _first_conv_output(src, tmp_path / "src-conv.onnx")
    assert _first_conv_output(pre, tmp_path / "pre-conv.onnx") == name
    ref = _session(tmp_path / "src-conv.onnx").run([name], _feed(contract, win))[0]  # (N*τP, O, Ho, Wo)
    got = _session(tmp_path / "pre-conv.onnx").run([name], _feed(contract, win))[0]
    scale = float(np.abs(ref).max())
    assert float(np.abs(got - ref)[:, :, 1:, 1:].max()) <= 1e-5 * scale  # stride 2, pad 1: only row/column 0 pad
    assert float(np.abs(got - ref).max()) > 1e-3 * scale  # the border does differ: the zero point pads, not the mean

    calib = load_windows(tiny_artifact_data, contract, "train", 8)
    before = tmp_path / "before-feed.onnx"
    with monkeypatch.context() as m:  # the QDQ graph as quantize_static wrote it: Cast -> Sub(z) -> Quantize -> Dequantize
        m.setattr(quantize, "feed_uint8_frames", lambda model, folded: None)
        to_int8_static(src, before, calib, contract, tmp_path)
    after = to_int8_static(src, tmp_path / "after-feed.onnx", calib, contract, tmp_path)
    graph = onnx.load(str(after)).graph
    assert not any(n.op_type == "Cast" for n in graph.node)  # no float frame is made
    inits = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    dq = [n for n in graph.node if n.op_type == "DequantizeLinear" and n.input[0] == prep.folded.frames_u8]
    assert len(dq) == 1 and float(inits[dq[0].input[1]]) == 1.0 and int(inits[dq[0].input[2]]) == 114
    assert any(n.op_type == "Cast" for n in onnx.load(str(before)).graph.node)
    feed = _feed(contract, win)
    a = qdq_reference_session(before).run(None, feed)[0]
    np.testing.assert_allclose(qdq_reference_session(after).run(None, feed)[0], a, rtol=0, atol=1e-5)


def test_a_failed_int8_check_names_the_cause_and_leaves_no_artifact(
    tiny_policy_checkpoint: Path, tiny_artifact_data: Path, tmp_path: Path
) -> None:
    from export.onnx_export import ExportCheckError, export_artifact

    out = tmp_path / "never"
    with pytest.raises(ExportCheckError) as err:
        export_artifact(tiny_policy_checkpoint, tiny_artifact_data, out, int8=True, int8_tolerance=1e-9, n_check=4, n_calib=4)
    msg = str(err.value)
    assert "int8 policy vs PyTorch" in msg and "limit 1e-09" in msg
    assert f"on {cpu_class()}: kernels vs QDQ reference" in msg  # says whether kernels or scheme are at fault
    assert not out.exists() and list(tmp_path.iterdir()) == []  # nothing that looks like an artifact, no scratch


# ---- the CPU class and the service's warning ----------------------------------------------------

CPUINFO_X86 = "processor\t: 0\nflags\t\t: fpu sse2 avx fma f16c avx2{extra}\n"
CPUINFO_ARM = "processor\t: 0\nFeatures\t: fp asimd evtstrm aes crc32{extra}\n"


@pytest.mark.parametrize(
    ("cpuinfo", "machine", "expected"),
    [
        (CPUINFO_X86.format(extra=""), "x86_64", "x86-64-avx2"),
        (CPUINFO_X86.format(extra=" avx512f avx512bw avx512_vnni"), "x86_64", "x86-64-avx512-vnni"),
        (CPUINFO_X86.format(extra=" avx_vnni"), "x86_64", "x86-64-avx-vnni"),
        (CPUINFO_X86.format(extra=" avx512_vnni amx_tile amx_int8"), "x86_64", "x86-64-amx"),
        ("flags\t: fpu sse2\n", "x86_64", "x86-64"),
        (CPUINFO_ARM.format(extra=""), "aarch64", "arm64-neon"),
        (CPUINFO_ARM.format(extra=" asimddp"), "aarch64", "arm64-dotprod"),
        (CPUINFO_ARM.format(extra=" asimddp i8mm"), "aarch64", "arm64-i8mm"),
    ],
)
def test_cpu_class_from_cpuinfo(cpuinfo: str, machine: str, expected: str) -> None:
    assert cpu_class(cpuinfo, machine) == expected


def test_int8_warning_names_both_classes_and_only_fires_on_another_class() -> None:
    meta = {"vanp.variant": "int8", INT8_SCHEME_KEY: INT8_SCHEME, INT8_CHECKED_ON_KEY: '["x86-64-avx2"]'}
    assert int8_cpu_warning(meta, current="x86-64-avx2") is None
    warning = int8_cpu_warning(meta, current="arm64-dotprod")
    assert warning and "x86-64-avx2" in warning and "arm64-dotprod" in warning and INT8_SCHEME in warning
    assert int8_cpu_warning({**meta, "vanp.variant": "fp32"}, current="arm64-dotprod") is None
    old = int8_cpu_warning({"vanp.variant": "int8"}, current="x86-64-avx2")  # exported before schemes were recorded
    assert old and "no recorded CPU class" in old and "unrecorded" in old


def test_service_warns_when_an_int8_artifact_runs_on_a_class_it_was_not_checked_on(
    tiny_int8_artifact: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """The service's own loader, the detected class overridden to simulate another machine."""
    from service.engine import Engine

    with caplog.at_level(logging.WARNING, logger="service.engine"):
        Engine.load(tiny_int8_artifact / INT8)
    assert not [r for r in caplog.records if "int8" in r.getMessage()]  # checked on this very class
    caplog.clear()
    monkeypatch.setenv(CPU_CLASS_ENV, "arm64-dotprod")
    with caplog.at_level(logging.WARNING, logger="service.engine"):
        engine = Engine.load(tiny_int8_artifact / INT8)
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and "int8" in r.getMessage()]
    assert len(warned) == 1 and "arm64-dotprod" in warned[0] and cpu_class(None, None) == "arm64-dotprod"
    assert json.loads(_meta(tiny_int8_artifact / INT8)[INT8_CHECKED_ON_KEY])[0] in warned[0]
    c = engine.contract  # a warning, not a refusal: the model still serves
    out = engine.predict(np.zeros((1, *c.frames_shape), np.uint8), np.array([[3.0, 0.2]], np.float32))
    assert out.shape == (1, c.actions.horizon, 2) and np.isfinite(out).all()
