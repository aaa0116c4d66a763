"""A vanp artifact -> a Triton Inference Server / KServe model repository (torch-free).

``write_model_repository(artifact_dir, out_dir)`` writes two models that a Triton user can load
without any of vanp's code::

    OUT/
      NAME/            config.pbtxt + 1/model.onnx         tensors in -> actions + velocities
      NAME_raw/        config.pbtxt + 1/model.py            JPEG/PNG bytes or uint8 frames + goal
                       1/model.onnx, 1/vanp_contract.py      -> velocities (python backend, onnxruntime)

``NAME/1/model.onnx`` is a copy of ``policy.onnx`` with the contract's de-normalization
(:func:`export.contract.denormalize_actions`) appended as three ONNX nodes, so it answers physical
``velocities`` (B, τF, 2) beside the normalized ``actions``. ``policy.onnx`` and its contract are not
touched. Its ``config.pbtxt`` uses ``platform: "onnxruntime_onnx"`` (the stock Triton images'
onnxruntime backend); ``backend="python"`` writes a python-backend ``model.py`` that runs the same
graph with onnxruntime instead, for servers that have only the python backend (the
``nvidia-pytriton`` wheel's ``tritonserver``). ``NAME_raw`` does the contract's crop/resize on raw
camera frames with the copied ``vanp_contract.py`` (numpy only) and runs the graph itself.

Every ``config.pbtxt`` carries the contract as ``parameters`` (the same flat ``vanp.contract.*`` keys
and JSON values as the ONNX ``metadata_props``, so ``Contract.from_metadata`` reads them back), plus
the model's provenance. The repository is written to a temporary sibling and swapped into place
(:mod:`export.atomic`).

Imports: stdlib, numpy, onnx, ``export.contract``, ``export.atomic`` and ``export.errors``; no torch, no
training code.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from export import atomic
from export.contract import (
    Contract,
    ContractError,
    denormalize_actions,
)
from export.errors import ExportError

if TYPE_CHECKING:  # onnx is imported where it is used: `vanp-export -h` and the configs need none of it
    import onnx

#: Output of the Triton copy of the graph: physical (v m/s, ω rad/s), (B, τF, 2) float32.
VELOCITIES_NAME = "velocities"
#: Inputs of the ``NAME_raw`` model: τP encoded images (BYTES) or τP uint8 frames of any size.
IMAGES_NAME = "images"
RAW_FRAMES_NAME = "frames"
RAW_SUFFIX = "_raw"
#: Where vanp's python-backend sources live (copied as ``model.py``); they import no vanp code.
BACKEND_DIR = Path(__file__).with_name("triton_backend")
CONTRACT_COPY = "vanp_contract.py"
BACKENDS = ("onnxruntime", "python")
#: Largest decoded image the raw model accepts (width x height), as the service's default limit.
DEFAULT_MAX_PIXELS = 16_000_000
# Keys outside the contract prefix that are copied from the ONNX metadata into config parameters.
_PROVENANCE_PREFIX = "vanp."


class TritonExportError(ExportError, ValueError):
    """The artifact cannot be turned into a model repository (missing file, no contract, bad option)."""


@dataclass(frozen=True)
class RepositoryOptions:
    """Knobs of the written ``config.pbtxt`` files."""

    name: str | None = None  # Triton model name; default: the contract's model_name
    max_batch_size: int = 8  # largest batch Triton's dynamic batcher may form
    preferred_batch_sizes: tuple[int, ...] = (4, 8)
    max_queue_delay_us: int = 2000  # how long a request may wait for others to batch with
    instances: int = 1  # instance_group count (KIND_CPU); each instance is one onnxruntime session
    intra_op_threads: int = 1  # onnxruntime threads per instance (python backend models)
    backend: str = "onnxruntime"  # the tensor model: "onnxruntime" (platform onnxruntime_onnx) or "python"
    max_pixels: int = DEFAULT_MAX_PIXELS  # raw model: decompression-bomb limit per image
    raw: bool = True  # also write NAME_raw (its python backend needs numpy, onnxruntime and Pillow)

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise TritonExportError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        for field_ in ("max_batch_size", "instances", "intra_op_threads", "max_pixels"):
            if int(getattr(self, field_)) < 1:
                raise TritonExportError(f"{field_} must be >= 1, got {getattr(self, field_)!r}")
        if self.max_queue_delay_us < 0:
            raise TritonExportError(f"max_queue_delay_us must be >= 0, got {self.max_queue_delay_us!r}")
        if any(b < 1 or b > self.max_batch_size for b in self.preferred_batch_sizes):
            raise TritonExportError(
                f"preferred_batch_sizes {list(self.preferred_batch_sizes)} must lie in 1..max_batch_size ({self.max_batch_size})"
            )
        if self.name is not None and not _valid_name(self.name):
            raise TritonExportError(f"model name {self.name!r} must be letters, digits, '-', '_' or '.'")


def _valid_name(name: str) -> bool:
    return bool(name) and name not in (".", "..") and all(c.isalnum() or c in "-_." for c in name)


# --------------------------------------------------------------------------------------------
# The graph: policy.onnx + de-normalization -> velocities
# --------------------------------------------------------------------------------------------


def add_velocities(model: onnx.ModelProto, contract: Contract) -> onnx.ModelProto:
    """Append ``velocities = (actions + 1) * 0.5 * (max - min) + min`` to a policy graph (returns a copy).

    The three nodes follow :func:`export.contract.denormalize_actions` operation by operation (in
    float32, the reference computes in float64 and rounds once; they agree to ~1e-7 at these scales).
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    m = onnx.ModelProto()
    m.CopyFrom(model)
    g = m.graph
    actions = contract.io.actions_name
    if actions not in [o.name for o in g.output]:
        raise TritonExportError(f"policy graph has no output {actions!r} (outputs: {[o.name for o in g.output]})")
    if VELOCITIES_NAME in [o.name for o in g.output]:
        raise TritonExportError(f"policy graph already has an output {VELOCITIES_NAME!r}")
    lo = np.asarray(contract.actions.action_min, np.float64)
    hi = np.asarray(contract.actions.action_max, np.float64)
    consts = {
        "vanp_denorm_one": np.float32(1.0),
        "vanp_denorm_half_range": (0.5 * (hi - lo)).astype(np.float32),  # (2,), per channel
        "vanp_denorm_min": lo.astype(np.float32),  # (2,)
    }
    taken = {i.name for i in g.initializer} | {n for node in g.node for n in node.output}
    if taken & set(consts):
        raise TritonExportError(f"policy graph already uses the names {sorted(taken & set(consts))}")
    g.initializer.extend(numpy_helper.from_array(np.asarray(v), name=k) for k, v in consts.items())
    g.node.extend(
        [
            helper.make_node("Add", [actions, "vanp_denorm_one"], ["vanp_denorm_shifted"], name="vanp_denorm_add1"),
            helper.make_node(
                "Mul", ["vanp_denorm_shifted", "vanp_denorm_half_range"], ["vanp_denorm_scaled"], name="vanp_denorm_mul"
            ),
            helper.make_node("Add", ["vanp_denorm_scaled", "vanp_denorm_min"], [VELOCITIES_NAME], name="vanp_denorm_addmin"),
        ]
    )
    src = next(o for o in g.output if o.name == actions)
    out = helper.make_tensor_value_info(VELOCITIES_NAME, TensorProto.FLOAT, None)
    out.type.tensor_type.shape.CopyFrom(src.type.tensor_type.shape)  # (B, τF, 2), same dims as actions
    g.output.append(out)
    onnx.checker.check_model(m)
    return m


def check_velocities(model_path: Path, contract: Contract, *, seed: int = 0, batch: int = 2) -> float:
    """Run the Triton graph on random inputs; return max |velocities - denormalize_actions(actions)|."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(model_path), so, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(seed)
    feeds: dict[str, np.ndarray] = {}
    names = {i.name for i in sess.get_inputs()}
    if contract.io.frames_name in names:
        feeds[contract.io.frames_name] = rng.integers(0, 256, (batch, *contract.frames_shape), dtype=np.uint8)
    goal = np.stack([rng.uniform(0.5, contract.goal.max_distance, batch), rng.uniform(-np.pi, np.pi, batch)], -1)
    feeds[contract.io.goal_name] = goal.astype(np.float32)
    if contract.io.velocity_name is not None:
        feeds[contract.io.velocity_name] = rng.uniform(-0.5, 1.0, (batch, contract.input.n_frames, 2)).astype(np.float32)
    actions, vel = sess.run([contract.io.actions_name, VELOCITIES_NAME], feeds)
    return float(np.max(np.abs(vel - denormalize_actions(actions, contract.actions))))


# --------------------------------------------------------------------------------------------
# config.pbtxt (protobuf text format of Triton's model_config.proto ModelConfig)
# --------------------------------------------------------------------------------------------


def _pb_string(s: str) -> str:
    """A protobuf text-format string literal: printable ASCII kept, everything else octal-escaped UTF-8."""
    out = []
    for b in s.encode("utf-8"):
        c = chr(b)
        if c in ('"', "\\"):
            out.append("\\" + c)
        elif 32 <= b < 127:
            out.append(c)
        else:
            out.append(f"\\{b:03o}")
    return '"' + "".join(out) + '"'


def _tensor(name: str, dtype: str, dims: tuple[int, ...], *, optional: bool = False) -> str:
    extra = "\n    optional: true" if optional else ""
    return f"  {{\n    name: {_pb_string(name)}\n    data_type: {dtype}\n    dims: [ {', '.join(map(str, dims))} ]{extra}\n  }}"


def _parameters(params: dict[str, str]) -> str:
    return "\n".join(
        f"parameters {{\n  key: {_pb_string(k)}\n  value: {{ string_value: {_pb_string(v)} }}\n}}" for k, v in sorted(params.items())
    )


def _config(
    name: str,
    header: str,
    inputs: list[str],
    outputs: list[str],
    opts: RepositoryOptions,
    params: dict[str, str],
    *,
    batch: bool = True,
) -> str:
    lines = [f"name: {_pb_string(name)}", header, f"max_batch_size: {opts.max_batch_size if batch else 0}"]
    lines.append("input [\n" + ",\n".join(inputs) + "\n]")
    lines.append("output [\n" + ",\n".join(outputs) + "\n]")
    if batch:
        sizes = ", ".join(str(b) for b in opts.preferred_batch_sizes)
        lines.append(
            f"dynamic_batching {{\n  preferred_batch_size: [ {sizes} ]\n  max_queue_delay_microseconds: {opts.max_queue_delay_us}\n}}"
        )
    lines.append(f"instance_group [\n  {{\n    count: {opts.instances}\n    kind: KIND_CPU\n  }}\n]")
    lines.append(_parameters(params))
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# The repository
# --------------------------------------------------------------------------------------------


def _read_policy(artifact_dir: Path) -> tuple[onnx.ModelProto, Contract, dict[str, str]]:
    import onnx

    path = artifact_dir / "policy.onnx" if artifact_dir.is_dir() else artifact_dir
    if not path.is_file():
        raise TritonExportError(f"{artifact_dir}: no policy.onnx (expected a vanp artifact directory)")
    try:
        model = onnx.load(str(path))
    except Exception as exc:  # a corrupt file is the user's input, not a crash
        raise TritonExportError(f"{path}: not a readable ONNX model ({exc})") from None
    meta = {p.key: p.value for p in model.metadata_props}
    try:
        contract = Contract.from_metadata(meta)
    except ContractError as exc:
        raise TritonExportError(f"{path}: {exc}") from None
    return model, contract, meta


def config_parameters(contract: Contract, meta: dict[str, str], opts: RepositoryOptions) -> dict[str, str]:
    """The ``parameters`` of both configs: the contract (``to_metadata`` keys), provenance, runtime knobs."""
    params = {k: v for k, v in meta.items() if k.startswith(_PROVENANCE_PREFIX)}
    params.update(contract.to_metadata())  # the contract as the model states it, authoritative
    params["vanp.outputs.velocities"] = "denormalize_actions(actions): physical (v m/s, omega rad/s)"
    params["intra_op_threads"] = str(opts.intra_op_threads)
    return params


def write_model_repository(
    artifact_dir: Path | str, out_dir: Path | str, options: RepositoryOptions | None = None
) -> dict[str, Path]:
    """Write the Triton model repository of a vanp artifact into ``out_dir``; return ``{model name: dir}``.

    ``out_dir`` may not exist, or be a model repository written before (it is replaced whole); any
    other non-empty directory is refused. Raises :class:`TritonExportError` on bad input.
    """
    import onnx

    opts = options or RepositoryOptions()
    artifact_dir, out_dir = Path(artifact_dir), Path(out_dir)
    model, contract, meta = _read_policy(artifact_dir)
    name = opts.name or contract.model_name
    if not _valid_name(name):
        raise TritonExportError(f"model name {name!r} is not a valid Triton model name; pass name=...")
    raw_name = name + RAW_SUFFIX
    _check_out_dir(out_dir)
    triton_graph = add_velocities(model, contract)
    params = config_parameters(contract, meta, opts)
    c, io = contract, contract.io
    T, H, W, C = c.frames_shape
    horizon = c.actions.horizon
    graph_inputs = {i.name for i in model.graph.input}

    try:
        tmp = atomic.staging_dir(out_dir)
    except OSError as exc:
        raise TritonExportError(f"--out {out_dir}: cannot write in {out_dir.parent} ({exc.strerror})") from None
    try:
        # ---- NAME: the tensor model (frames uint8 + goal -> actions, velocities) ----
        version = tmp / name / "1"
        version.mkdir(parents=True)
        onnx.save(triton_graph, str(version / "model.onnx"))
        err = check_velocities(version / "model.onnx", contract)
        if err > 1e-6:
            raise TritonExportError(f"velocities output differs from denormalize_actions by {err:.3g} (> 1e-6)")
        inputs = []
        if io.frames_name in graph_inputs:  # a goal-only baseline graph has no frames input
            inputs.append(_tensor(io.frames_name, "TYPE_UINT8", (T, H, W, C)))
        inputs.append(_tensor(io.goal_name, "TYPE_FP32", (2,)))
        if io.velocity_name is not None:  # the robot's odometry over the τP frames (contract version 3)
            inputs.append(_tensor(io.velocity_name, "TYPE_FP32", (T, 2)))
        outputs = [_tensor(io.actions_name, "TYPE_FP32", (horizon, 2)), _tensor(VELOCITIES_NAME, "TYPE_FP32", (horizon, 2))]
        if opts.backend == "onnxruntime":
            header = 'platform: "onnxruntime_onnx"'
        else:
            header = 'backend: "python"'
            shutil.copyfile(BACKEND_DIR / "tensor_model.py", version / "model.py")
        (tmp / name / "config.pbtxt").write_text(_config(name, header, inputs, outputs, opts, params), encoding="utf-8")

        (tmp / "README.md").write_text(_readme(name, raw_name if opts.raw else None, contract), encoding="utf-8")
        if opts.raw:
            _write_raw(tmp / raw_name, version / "model.onnx", raw_name, contract, outputs, opts, params)
        os.chmod(tmp, 0o755)  # a repository is meant to be read by a server, whatever the umask
        atomic.publish_dir(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {name: out_dir / name, **({raw_name: out_dir / raw_name} if opts.raw else {})}


def _write_raw(
    model_dir: Path, graph: Path, raw_name: str, contract: Contract, outputs: list[str], opts: RepositoryOptions, params: dict[str, str]
) -> None:
    """NAME_raw: raw camera frames (encoded, or uint8 of any size) + goal -> actions, velocities."""
    T = contract.input.n_frames
    raw_version = model_dir / "1"
    raw_version.mkdir(parents=True)
    shutil.copyfile(graph, raw_version / "model.onnx")
    shutil.copyfile(BACKEND_DIR / "raw_model.py", raw_version / "model.py")
    shutil.copyfile(Path(__file__).with_name("contract.py"), raw_version / CONTRACT_COPY)
    raw_inputs = [
        _tensor(IMAGES_NAME, "TYPE_STRING", (T,), optional=True),
        _tensor(RAW_FRAMES_NAME, "TYPE_UINT8", (T, -1, -1, -1), optional=True),
        _tensor(contract.io.goal_name, "TYPE_FP32", (2,)),
        *([_tensor(contract.io.velocity_name, "TYPE_FP32", (T, 2))] if contract.io.velocity_name else []),
    ]
    raw_params = {**params, "max_pixels": str(opts.max_pixels)}
    (model_dir / "config.pbtxt").write_text(
        _config(raw_name, 'backend: "python"', raw_inputs, outputs, opts, raw_params), encoding="utf-8"
    )


def _check_out_dir(out_dir: Path) -> None:
    if out_dir.exists():
        if not out_dir.is_dir():
            raise TritonExportError(f"--out {out_dir} exists and is not a directory")
        entries = list(out_dir.iterdir())
        if entries and not all((e / "config.pbtxt").is_file() or e.name == "README.md" for e in entries):
            raise TritonExportError(f"--out {out_dir} is a non-empty directory that is not a model repository; refusing to replace it")
    try:
        out_dir.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise TritonExportError(f"--out {out_dir}: cannot create its parent directory ({exc.strerror})") from None


def _readme(name: str, raw_name: str | None, contract: Contract) -> str:
    T, H, W, _ = contract.frames_shape
    lo, hi = contract.actions.action_min, contract.actions.action_max
    text = (
        f"# Triton model repository of vanp model `{name}`\n\n"
        f"Written by `vanp-export triton`; see vanp's docs/triton.md. Start with\n"
        f"`tritonserver --model-repository .`.\n\n"
        f"- `{name}`: `{contract.io.frames_name}` uint8 (B, {T}, {H}, {W}, 3) oldest first + "
        f"`{contract.io.goal_name}` float32 (B, 2) (distance m, bearing rad) -> `{contract.io.actions_name}` "
        f"(B, {contract.actions.horizon}, 2) in [-1, 1] and `{VELOCITIES_NAME}` (B, {contract.actions.horizon}, 2) "
        f"(v m/s in [{lo[0]}, {hi[0]}], omega rad/s in [{lo[1]}, {hi[1]}]), {contract.dt} s apart.\n"
    )
    if contract.io.velocity_name is not None:
        text += (f"- both models also take `{contract.io.velocity_name}` float32 (B, {T}, 2): the robot's odometry "
                 f"(v m/s, omega rad/s) over each frame's period, oldest first (vanp's docs/api.md).\n")
    if raw_name is None:
        return text
    return text + (
        f"- `{raw_name}` (python backend, needs numpy, onnxruntime and pillow): `{IMAGES_NAME}` BYTES (B, {T}) "
        f"JPEG/PNG files, or `{RAW_FRAMES_NAME}` uint8 (B, {T}, h, w, c) of any size, + `{contract.io.goal_name}` "
        f"-> the same outputs; centre-crop and antialiased resize as in `1/{CONTRACT_COPY}`.\n"
    )


__all__ = [
    "IMAGES_NAME",
    "RAW_FRAMES_NAME",
    "VELOCITIES_NAME",
    "RepositoryOptions",
    "TritonExportError",
    "add_velocities",
    "check_velocities",
    "write_model_repository",
]
