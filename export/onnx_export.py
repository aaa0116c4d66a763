"""Policy checkpoint -> ONNX artifact directory, every graph checked against PyTorch before it is kept.

Layout (DESIGN.md): ``policy.onnx`` (uint8 frames (B, τP, H, W, 3) + goal (B, 2) -> normalized actions
(B, τF, 2)), the streaming pair ``encoder.onnx`` (uint8 frame (B, H, W, 3) -> (B, E)) and ``head.onnx``
((B, τP, E) + goal -> actions), optional ``policy.fp16.onnx`` / ``policy.int8.onnx``, ``report.json``
and ``report.md``. Every ``.onnx`` carries ``Contract.to_metadata()`` plus provenance (weights and
config sha256, the checkpoint's metrics, model name and version) in ``metadata_props``.

Everything is written into a temporary sibling directory and renamed into place only when every
check in :mod:`export.checks` passed, so a failed export leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import shutil
import time
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Any

import onnx
import torch
from torch import nn

from export import atomic, checks, faults, report
from export.contract import (
    CONFIG_SHA256_KEY,
    ENCODER_FILE,
    FP16_FILE,
    GRAPH_KEY,
    HEAD_FILE,
    INT8_CHECKED_ON_KEY,
    INT8_FILE,
    INT8_SCHEME_KEY,
    METRICS_KEY,
    MODEL_NAME_KEY,
    MODEL_VERSION_KEY,
    POLICY_FILE,
    REPORT_JSON,
    VARIANT_KEY,
    WEIGHTS_SHA256_KEY,
    ActionSpec,
    Contract,
    cpu_class,
)
from export.errors import ExportCheckError, ExportError

log = logging.getLogger(__name__)

# The artifact's file names are the contract's (export.contract: POLICY_FILE ... REPORT_MD), shared with the service.
# Files whose presence marks a directory as a vanp artifact that a new export may replace.
ARTIFACT_MARKERS = (POLICY_FILE, REPORT_JSON)


# --------------------------------------------------------------------------------------------
# Provenance
# --------------------------------------------------------------------------------------------


def weights_sha256(state: dict[str, torch.Tensor]) -> str:
    """sha256 of the exported weights, independent of the ONNX serialization.

    Definition: for every state-dict entry in sorted key order, feed ``key``, ``"\\n"``, the dtype
    name (e.g. ``torch.float32``), ``"\\n"``, the shape as JSON (e.g. ``[64, 3]``), ``"\\n"`` and the
    tensor's raw C-contiguous little-endian bytes. Equal state dicts (as saved in the safetensors
    checkpoint) give equal hashes whatever the exporter does to the graph.
    """
    digest = hashlib.sha256()
    for key in sorted(state):
        t = state[key].detach().cpu().contiguous()
        digest.update(f"{key}\n{t.dtype}\n{json.dumps(list(t.shape))}\n".encode())
        digest.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())  # raw bytes, any dtype
    return digest.hexdigest()


def config_sha256(config: dict[str, Any]) -> str:
    """sha256 of the training config as canonical JSON (sorted keys, compact separators)."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, separators=(",", ":"), default=str).encode()).hexdigest()


def provenance_metadata(contract: Contract, weights: str, config: str, metrics: dict[str, Any]) -> dict[str, str]:
    """Contract + provenance as flat ``metadata_props`` (graph/variant keys are added per file)."""
    meta = contract.to_metadata()
    meta.update(
        {
            WEIGHTS_SHA256_KEY: weights,
            CONFIG_SHA256_KEY: config,
            METRICS_KEY: json.dumps(metrics, sort_keys=True, default=float),
            MODEL_NAME_KEY: contract.model_name,
            MODEL_VERSION_KEY: weights[:12],
        }
    )
    return meta


def set_metadata(path: Path, meta: dict[str, str], graph: str, variant: str) -> None:
    """Replace ``path``'s metadata_props by ``meta`` + graph/variant and rewrite it in place."""
    model = onnx.load(str(path))
    del model.metadata_props[:]
    onnx.helper.set_model_props(model, {**meta, GRAPH_KEY: graph, VARIANT_KEY: variant})
    model.producer_name = "vanp-export"
    model.doc_string = f"vanp {graph} ({variant}); contract and provenance in metadata_props"
    onnx.save(model, str(path))


# --------------------------------------------------------------------------------------------
# Graph export
# --------------------------------------------------------------------------------------------


class EncoderGraph(nn.Module):
    """``encoder.onnx``: (B, H, W, 3) uint8 -> (B, E)."""

    def __init__(self, policy: nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, frame: torch.Tensor) -> torch.Tensor:
        return self.policy.encode(frame)


class HeadGraph(nn.Module):
    """``head.onnx``: (B, τP, E) embeddings + (B, 2) goal -> (B, τF, 2)."""

    def __init__(self, policy: nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, embeddings: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.policy.decode(embeddings, goal)


class _VelocityNormalizer(nn.Module):
    """(B, τP, 2) physical (v m/s, ω rad/s) -> normalized as the actions are (``normalize_actions``), in the graph:
    robots send their odometry in physical units."""

    def __init__(self, actions: ActionSpec) -> None:
        super().__init__()
        lo = torch.tensor(actions.action_min, dtype=torch.float64)
        hi = torch.tensor(actions.action_max, dtype=torch.float64)
        self.register_buffer("scale", (2.0 / (hi - lo)).float())
        self.register_buffer("offset", (-2.0 * lo / (hi - lo) - 1.0).float())

    def forward(self, velocity: torch.Tensor) -> torch.Tensor:
        return velocity * self.scale + self.offset


class VelocityPolicyGraph(nn.Module):
    """``policy.onnx`` of a velocity policy: frames + goal + (B, τP, 2) physical odometry velocity -> (B, τF, 2)."""

    def __init__(self, policy: nn.Module, actions: ActionSpec) -> None:
        super().__init__()
        self.policy, self.norm = policy, _VelocityNormalizer(actions)

    def forward(self, frames: torch.Tensor, goal: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
        return self.policy(frames, goal, self.norm(velocity))


class VelocityHeadGraph(nn.Module):
    """``head.onnx`` of a velocity policy: embeddings + goal + (B, τP, 2) physical odometry velocity -> (B, τF, 2)."""

    def __init__(self, policy: nn.Module, actions: ActionSpec) -> None:
        super().__init__()
        self.policy, self.norm = policy, _VelocityNormalizer(actions)

    def forward(self, embeddings: torch.Tensor, goal: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
        return self.policy.decode(embeddings, goal, self.norm(velocity))


@contextlib.contextmanager
def _restore_levels(loggers: list[logging.Logger], levels: list[int]) -> Any:
    try:
        yield
    finally:
        for lg, lvl in zip(loggers, levels, strict=True):
            lg.setLevel(lvl)


def export_onnx(
    module: nn.Module,
    example: tuple[torch.Tensor, ...],
    path: Path,
    input_names: list[str],
    output_names: list[str],
) -> None:
    """Dynamo export with a dynamic batch axis (dim 0 of every input), one self-contained file."""
    batch = torch.export.Dim("batch", min=1, max=4096)
    dynamic = tuple({0: batch} for _ in example)
    # The exporter is chatty (progress prints, INFO logs per pass, a warning about the shared axis
    # name): keep the user's log readable.
    quiet = [logging.getLogger(n) for n in ("onnxscript", "onnx_ir", "torch.onnx")]
    levels = [q.level for q in quiet]
    for q in quiet:
        q.setLevel(logging.WARNING)
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()), _restore_levels(quiet, levels):
        warnings.simplefilter("ignore")
        program = torch.onnx.export(
            module,
            example,
            None,
            dynamo=True,
            input_names=input_names,
            output_names=output_names,
            dynamic_shapes=dynamic,
            external_data=False,
            verbose=False,
        )
        program.save(str(path), external_data=False)


def _examples(contract: Contract) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    t, h, w = contract.input.n_frames, contract.input.height, contract.input.width
    gen = torch.Generator().manual_seed(0)
    # An example batch of 2: a batch of 1 would be specialised into the graph.
    frames = torch.randint(0, 256, (2, t, h, w, 3), dtype=torch.uint8, generator=gen)  # (B, τP, H, W, 3)
    goal = torch.tensor([[3.0, 0.2], [7.5, -1.0]], dtype=torch.float32)  # (B, 2)
    velocity = torch.rand((2, t, 2), generator=gen)  # (B, τP, 2) m/s, rad/s
    return frames, goal, velocity


def export_policy(model: nn.Module, contract: Contract, out_dir: Path) -> Path:
    """Write the fp32 ``policy.onnx`` of ``model`` (eval mode) into ``out_dir``."""
    io_ = contract.io
    frames, goal, velocity = _examples(contract)
    path = out_dir / POLICY_FILE
    with torch.no_grad():
        if contract.takes_velocity:
            assert io_.velocity_name is not None
            export_onnx(VelocityPolicyGraph(model, contract.actions), (frames, goal, velocity), path,
                        [io_.frames_name, io_.goal_name, io_.velocity_name], [io_.actions_name])
        else:
            export_onnx(model, (frames, goal), path, [io_.frames_name, io_.goal_name], [io_.actions_name])
    return path


def export_streaming_pair(model: nn.Module, contract: Contract, out_dir: Path) -> dict[str, Path]:
    """Write the fp32 streaming pair ``encoder.onnx`` / ``head.onnx`` into ``out_dir``."""
    io_ = contract.io
    frames, goal, velocity = _examples(contract)
    paths = {"encoder": out_dir / ENCODER_FILE, "head": out_dir / HEAD_FILE}
    with torch.no_grad():
        export_onnx(EncoderGraph(model), (frames[:, 0],), paths["encoder"], [io_.frame_name], [io_.embeddings_name])
        emb = model.encode(frames.flatten(0, 1)).view(*frames.shape[:2], -1)  # (B*τP, E) -> (B, τP, E)
        if contract.takes_velocity:
            assert io_.velocity_name is not None
            export_onnx(VelocityHeadGraph(model, contract.actions), (emb, goal, velocity), paths["head"],
                        [io_.embeddings_name, io_.goal_name, io_.velocity_name], [io_.actions_name])
        else:
            export_onnx(HeadGraph(model), (emb, goal), paths["head"], [io_.embeddings_name, io_.goal_name],
                        [io_.actions_name])
    return paths


def export_graphs(model: nn.Module, contract: Contract, out_dir: Path) -> dict[str, Path]:
    """Write policy/encoder/head fp32 graphs (no metadata, no checks) into ``out_dir``."""
    return {"policy": export_policy(model, contract, out_dir), **export_streaming_pair(model, contract, out_dir)}


# --------------------------------------------------------------------------------------------
# The artifact
# --------------------------------------------------------------------------------------------


def _load(checkpoint: Path) -> tuple[nn.Module, Contract, Any]:
    from training.policy_checkpoint import load_policy

    model, contract, ckpt = load_policy(checkpoint)
    if not model.cfg.use_images:
        raise ExportError(f"{checkpoint}: a goal-only baseline has no image path; only image policies are exported")
    if contract.io.embed_dim != model.cfg.encoder.embed_dim:
        raise ExportError(
            f"{checkpoint}: contract io.embed_dim={contract.io.embed_dim} but the model's embed_dim is "
            f"{model.cfg.encoder.embed_dim}"
        )
    return model, contract, ckpt


def _warn_on_other_limits(data_dir: Path, contract: Contract) -> None:
    """MSEs are computed in the model's normalization; say so when --data was recorded with other limits."""
    from training.dataset.format import Dataset

    m = Dataset.open(data_dir).manifest
    lo, hi = contract.actions.action_min, contract.actions.action_max
    if tuple(map(float, m.action_min)) != tuple(lo) or tuple(map(float, m.action_max)) != tuple(hi):
        log.warning(
            "%s has action limits %s..%s, the model %s..%s: report MSEs use the model's normalization",
            data_dir, list(m.action_min), list(m.action_max), list(lo), list(hi),
        )


def _prepare_out_dir(out_dir: Path) -> None:
    if out_dir.exists():
        if not out_dir.is_dir():
            raise ExportError(f"--out {out_dir} exists and is not a directory")
        if any(out_dir.iterdir()) and not any((out_dir / m).exists() for m in ARTIFACT_MARKERS):
            raise ExportError(f"--out {out_dir} is a non-empty directory that is not a vanp artifact; refusing to replace it")
    try:
        out_dir.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ExportError(f"--out {out_dir}: cannot create its parent directory ({exc.strerror})") from None


def _move_into_place(tmp: Path, out_dir: Path) -> None:
    """fsync ``tmp`` and swap it in at ``out_dir`` in one step; an older artifact there is deleted afterwards."""
    atomic.publish_dir(tmp, out_dir, fault="export")


def export_artifact(
    checkpoint: Path,
    data_dir: Path,
    out_dir: Path,
    *,
    fp16: bool = False,
    int8: bool = False,
    split: str = "test",
    n_check: int = 16,
    n_calib: int = checks.N_CALIB,
    calib_split: str = "train",
    int8_tolerance: float = checks.INT8_MAX_ABS,
    name: str | None = None,
    threads: int = 1,
) -> dict[str, Any]:
    """Export ``checkpoint`` to the artifact directory ``out_dir`` and return its report.

    Parity windows come from ``split`` of ``data_dir`` (held out from training), int8 calibration
    windows from ``calib_split``. ``name`` overrides the contract's ``model_name``. Raises
    :class:`~export.errors.ExportError` on bad input and :class:`ExportCheckError` when a check fails;
    in both cases ``out_dir`` is left as it was.
    """
    checkpoint, data_dir, out_dir = Path(checkpoint), Path(data_dir), Path(out_dir)
    if n_check < 1 or (int8 and n_calib < 1):
        raise ExportError(f"n_check and n_calib must be >= 1, got {n_check} and {n_calib}")
    started = time.perf_counter()
    model, contract, ckpt = _load(checkpoint)
    if name:
        contract = replace(contract, model_name=name)
    windows = checks.load_windows(data_dir, contract, split, n_check)
    _warn_on_other_limits(data_dir, contract)
    calib = checks.load_windows(data_dir, contract, calib_split, n_calib) if int8 else None
    _prepare_out_dir(out_dir)

    weights = weights_sha256(model.state_dict())
    meta = provenance_metadata(contract, weights, config_sha256(ckpt.config), ckpt.metrics)
    tmp = _staging_dir(out_dir)
    try:
        log.info("exporting %s -> %s", checkpoint, out_dir)
        checker = checks.Checker(model, contract, windows, threads=threads)
        # Stage by stage, stopping at the first failure: the policy, the streaming pair, each variant.
        log.info("stage 1/4: policy.onnx (export, onnx.checker, parity on %d %s windows)", len(windows), split)
        paths = {"policy": export_policy(model, contract, tmp)}
        set_metadata(paths["policy"], meta, "policy", "fp32")
        _stop_if_failed(checker.files([paths["policy"]]) and checker.policy(paths["policy"]), checker)
        faults.point("export.stage")  # drills: SIGKILL after stage N, the artifact half-built (docs/reliability.md)
        log.info("stage 2/4: streaming pair encoder.onnx + head.onnx")
        paths.update(export_streaming_pair(model, contract, tmp))
        for graph in ("encoder", "head"):
            set_metadata(paths[graph], meta, graph, "fp32")
        _stop_if_failed(
            checker.files([paths["encoder"], paths["head"]]) and checker.streaming(paths["encoder"], paths["head"]),
            checker,
        )
        faults.point("export.stage")
        variants = _export_variants(checker, paths["policy"], meta, tmp, fp16=fp16, calib=calib, int8_tolerance=int8_tolerance)
        log.info("stage 4/4: report")
        rep = report.build_report(
            checkpoint=checkpoint,
            ckpt=ckpt,
            data_dir=data_dir,
            contract=contract,
            meta=meta,
            files=[*paths.values(), *variants.values()],
            results=checker.results,
            windows=windows,
            calib=calib,
            seconds=time.perf_counter() - started,
        )
        report.write_report(tmp, rep)
        os.chmod(tmp, 0o755)  # mkdtemp makes it private; an artifact is meant to be read by services
        _move_into_place(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("artifact %s written (%d checks passed)", out_dir, len(checker.results.checks))
    return rep


def _staging_dir(out_dir: Path) -> Path:
    """``.NAME.tmp-PID-*`` beside ``out_dir`` (a dead exporter's leftovers are removed here); ExportError if unwritable."""
    try:
        return atomic.staging_dir(out_dir)
    except OSError as exc:
        if atomic.is_disk_full(exc):
            raise
        raise ExportError(f"--out {out_dir}: cannot write in {out_dir.parent} ({exc.strerror})") from None


def _export_variants(
    checker: checks.Checker,
    policy: Path,
    meta: dict[str, str],
    tmp: Path,
    *,
    fp16: bool,
    calib: checks.Windows | None,
    int8_tolerance: float,
) -> dict[str, Path]:
    """Stage 3: the fp16 and (when ``calib`` is given) int8 copies of ``policy``, each checked before the next."""
    variants: dict[str, Path] = {}
    if fp16 or calib is not None:
        log.info("stage 3/4: edge variants (%s)", ", ".join(v for v, on in (("fp16", fp16), ("int8", calib is not None)) if on))
    if fp16:
        from export.quantize import to_fp16

        variants["fp16"] = to_fp16(policy, tmp / FP16_FILE)
        set_metadata(variants["fp16"], meta, "policy", "fp16")
        _stop_if_failed(
            checker.files([variants["fp16"]]) and checker.variant("fp16", variants["fp16"], checks.FP16_MAX_ABS), checker
        )
    if calib is not None:
        from export.quantize import INT8_SCHEME, to_int8_static

        variants["int8"] = to_int8_static(policy, tmp / INT8_FILE, calib, checker.contract, tmp)
        # Checked on this machine's CPU class only: int8 kernels differ by class (export/quantize.py).
        int8_meta = {INT8_SCHEME_KEY: INT8_SCHEME, INT8_CHECKED_ON_KEY: json.dumps([cpu_class()])}
        set_metadata(variants["int8"], {**meta, **int8_meta}, "policy", "int8")
        _stop_if_failed(
            checker.files([variants["int8"]]) and checker.variant("int8", variants["int8"], int8_tolerance), checker
        )
    return variants


def _stop_if_failed(ok: bool, checker: checks.Checker) -> None:
    if not ok:
        raise ExportCheckError("export check failed: " + "; ".join(c.summary() for c in checker.failed()))


def artifact_file(path: Path | str, variant: str = "fp32") -> Path:
    """Resolve an artifact directory (or a path to its ``policy.onnx``) to the file of ``variant``."""
    p = Path(path)
    base = p if p.is_dir() else p.parent
    name = {"fp32": POLICY_FILE, "fp16": FP16_FILE, "int8": INT8_FILE}.get(variant)
    if name is None:
        raise ExportError(f"unknown variant {variant!r}: expected fp32, fp16 or int8")
    return base / name

