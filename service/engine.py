"""The inference engine shared by HTTP and the Zenoh node: onnxruntime sessions + the contract.

``Engine.load`` opens an artifact directory (``policy.onnx`` and, when present, the streaming pair
``encoder.onnx`` / ``head.onnx``; the names are the contract's) with one onnxruntime session per
graph, reads the contract from each graph's metadata and refuses a missing or newer one with
:class:`~service.errors.ContractRefused`. Everything is numpy in, numpy out: ``predict`` (whole
policy), ``encode`` / ``decode`` (per-frame embeddings, then the head) and ``velocities``. Answers
are built by :mod:`service.predict`. No torch, no training code.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from export.contract import (
    ENCODER_FILE,
    HEAD_FILE,
    POLICY_FILE,
    REPORT_JSON,
    Contract,
    ContractError,
    ModelInfo,
    denormalize_actions,
    int8_cpu_warning,
    model_info_from_metadata,
)
from service.errors import ContractRefused, ModelLoadError

if TYPE_CHECKING:
    import onnxruntime as ort

    from service.settings import Settings

log = logging.getLogger(__name__)

def resolve_model_path(model_path: Path | str) -> Path:
    """Artifact directory or a ``.onnx`` file -> the policy graph's path (ModelLoadError if absent)."""
    path = Path(model_path)
    if path.is_dir():
        path = path / POLICY_FILE
    if not path.is_file():
        raise ModelLoadError(f"no model at {path} (expected an artifact directory with {POLICY_FILE}, or a .onnx file)")
    return path


def session_options(settings: Settings | None) -> ort.SessionOptions:
    """Thread and spinning settings for every session of the engine."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    if settings is not None:
        so.intra_op_num_threads = settings.intra_op_threads
        so.inter_op_num_threads = settings.inter_op_threads
        if not settings.allow_spinning:
            so.add_session_config_entry("session.intra_op.allow_spinning", "0")
            so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    so.log_severity_level = 3  # ORT's warnings about unused initializers are noise to an operator
    return so


def choose_providers(requested: list[str]) -> list[str]:
    """Requested providers that this onnxruntime build has, in order, always ending with CPU."""
    import onnxruntime as ort

    available = set(ort.get_available_providers())
    chosen = []
    for name in requested:
        if name in available:
            if name not in chosen:
                chosen.append(name)
        else:
            log.warning("execution provider %s is not available in this onnxruntime build (have %s); skipping",
                        name, sorted(available))
    if "CPUExecutionProvider" not in chosen:
        chosen.append("CPUExecutionProvider")
    return chosen


def _open_session(path: Path, so: ort.SessionOptions, providers: list[str]) -> ort.InferenceSession:
    import onnxruntime as ort

    try:
        return ort.InferenceSession(str(path), sess_options=so, providers=providers)
    except Exception as exc:  # ORT raises several private exception types for unreadable graphs
        raise ModelLoadError(f"onnxruntime cannot load {path}: {exc}") from None


def _contract_of(session: ort.InferenceSession, path: Path) -> tuple[Contract, dict[str, str]]:
    meta = dict(session.get_modelmeta().custom_metadata_map)
    try:
        return Contract.from_metadata(meta), meta
    except ContractError as exc:
        raise ContractRefused(f"{path}: model contract refused: {exc}") from None


def _batch_dim(session: ort.InferenceSession) -> int | None:
    """The graph's fixed batch size, or None when the batch dimension is dynamic."""
    first = session.get_inputs()[0].shape[0] if session.get_inputs() else None
    return first if isinstance(first, int) and first > 0 else None


def _model_info(contract: Contract, meta: dict[str, str], policy_path: Path, session: ort.InferenceSession) -> ModelInfo:
    report: dict[str, Any] = {}
    report_path = policy_path.parent / REPORT_JSON
    if report_path.is_file():
        try:
            report = json.loads(report_path.read_text())
        except (OSError, json.JSONDecodeError):
            log.warning("ignoring unreadable %s", report_path)
    mm = session.get_modelmeta()
    # torch.onnx leaves model_version at INT64_MAX; only a deliberately set small version means something.
    graph_version = str(mm.version) if 0 < mm.version < 2**31 else "1"
    return model_info_from_metadata(meta, contract.model_name, graph_version, report)


class Engine:
    """onnxruntime sessions for one exported policy plus its contract; thread-safe (ORT ``run`` is)."""

    def __init__(
        self,
        policy: ort.InferenceSession,
        contract: Contract,
        model_info: ModelInfo,
        *,
        encoder: ort.InferenceSession | None = None,
        head: ort.InferenceSession | None = None,
        path: Path | None = None,
        load_seconds: float = 0.0,
        metadata: dict[str, str] | None = None,
    ) -> None:
        self.policy = policy
        self.encoder_session = encoder
        self.head_session = head
        self.contract = contract
        self.model_info = model_info
        self.path = path
        self.load_seconds = load_seconds
        self.warmup_seconds = 0.0
        self.run_ms: float | None = None  # a warm batch-1 run (median of 3; :meth:`time_single`), None until timed
        self.metadata = dict(metadata or {})
        self._policy_inputs = {i.name for i in policy.get_inputs()}
        io = contract.io
        if io.actions_name not in {o.name for o in policy.get_outputs()}:
            raise ContractRefused(f"policy graph has no output {io.actions_name!r} named by its contract")
        named = {io.frames_name, io.goal_name} | ({io.velocity_name} if io.velocity_name else set())
        missing = self._policy_inputs - named
        if missing or io.goal_name not in self._policy_inputs or (
                io.velocity_name is not None and io.velocity_name not in self._policy_inputs):
            raise ContractRefused(
                f"policy graph inputs {sorted(self._policy_inputs)} do not match the contract's {sorted(named)}"
            )
        #: Largest batch one ``run`` accepts (None = any).
        self.max_batch = _batch_dim(policy)

    # ---- loading -------------------------------------------------------------------------------

    @classmethod
    def load(cls, model_path: Path | str, settings: Settings | None = None) -> Engine:
        """Open an artifact directory (or its ``policy.onnx``); ModelLoadError with a reason on any refusal."""
        t0 = time.perf_counter()
        policy_path = resolve_model_path(model_path)
        so = session_options(settings)
        providers = choose_providers(settings.provider_list if settings is not None else ["CPUExecutionProvider"])
        policy = _open_session(policy_path, so, providers)
        contract, meta = _contract_of(policy, policy_path)
        int8_warning = int8_cpu_warning(meta)  # int8 answers depend on the CPU class (export/quantize.py)
        if int8_warning:
            log.warning("%s: %s", policy_path, int8_warning)
        sessions: dict[str, ort.InferenceSession | None] = {"encoder": None, "head": None}
        enc_path, head_path = policy_path.parent / ENCODER_FILE, policy_path.parent / HEAD_FILE
        if policy_path.name == POLICY_FILE and enc_path.is_file() and head_path.is_file():
            for name, path in (("encoder", enc_path), ("head", head_path)):
                sess = _open_session(path, so, providers)
                other, _ = _contract_of(sess, path)
                if other != contract:
                    raise ContractRefused(f"{path}: its contract differs from {policy_path}'s; re-export the artifact")
                sessions[name] = sess
        info = _model_info(contract, meta, policy_path, policy)
        engine = cls(
            policy, contract, info, encoder=sessions["encoder"], head=sessions["head"], path=policy_path,
            load_seconds=time.perf_counter() - t0, metadata=meta,
        )
        log.info(
            "loaded %s (%s %s, sha256 %s, contract v%d) on %s in %.2f s; streaming pair: %s; takes the robot's "
            "velocity: %s", policy_path, info.name, info.version, info.sha256[:12], contract.version,
            policy.get_providers(), engine.load_seconds, "yes" if engine.has_streaming else "no",
            f"yes ({contract.io.velocity_name!r})" if contract.takes_velocity else "no",
        )
        return engine

    @property
    def has_streaming(self) -> bool:
        """True when ``encode``/``decode`` are available (the artifact ships encoder.onnx and head.onnx)."""
        return self.encoder_session is not None and self.head_session is not None

    @property
    def providers(self) -> list[str]:
        """Execution providers the policy session actually runs on."""
        return list(self.policy.get_providers())

    def warmup(self, batch_sizes: tuple[int, ...] = (1,)) -> float:
        """Run each graph once per batch size on dummy inputs (first-run allocations); returns seconds."""
        t0 = time.perf_counter()
        c = self.contract
        for b in batch_sizes:
            if self.max_batch is not None and b > self.max_batch:
                continue
            frames, goal, velocity = self._dummy_inputs(b)
            self.predict(frames, goal, velocity)
            if self.has_streaming:
                emb = self.encode(frames[:, 0])  # (B, E)
                self.decode(np.repeat(emb[:, None], c.input.n_frames, axis=1), goal, velocity)  # (B, τP, E)
        self.warmup_seconds = time.perf_counter() - t0
        return self.warmup_seconds

    def time_single(self, runs: int = 3) -> float:
        """Median milliseconds of ``runs`` warm batch-1 runs on dummy inputs (kept as :attr:`run_ms`)."""
        inputs = self._dummy_inputs(1)
        ms = []
        for _ in range(runs):
            t0 = time.perf_counter()
            self.predict(*inputs)
            ms.append((time.perf_counter() - t0) * 1e3)
        self.run_ms = float(np.median(ms))
        return self.run_ms

    def tune_batch(self, max_batch: int, **timing: Any) -> tuple[int, dict[int, float]]:
        """Most efficient batch size up to ``max_batch`` on this machine (see ``service.batching``)."""
        from service.batching import tune_batch_size

        if self.max_batch is not None:
            max_batch = min(max_batch, self.max_batch)
        return tune_batch_size(lambda b: self.predict(*self._dummy_inputs(b)), max_batch, **timing)

    def _dummy_inputs(self, batch: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Warm-up and timing inputs: black frames (B, τP, H, W, 3), a goal 1 m ahead (B, 2), and for a model that
        takes one a robot at rest (B, τP, 2), else None."""
        c = self.contract
        frames = np.zeros((batch, *c.frames_shape), np.uint8)  # (B, τP, H, W, 3)
        goal = np.tile(np.asarray([[1.0, 0.0]], np.float32), (batch, 1))  # (B, 2)
        velocity = np.zeros((batch, c.input.n_frames, 2), np.float32) if c.takes_velocity else None  # (B, τP, 2)
        return frames, goal, velocity

    # ---- inference (numpy in, numpy out) -------------------------------------------------------

    def _check_frames(self, frames: np.ndarray, per_sample: tuple[int, ...], what: str) -> np.ndarray:
        arr = np.asarray(frames)
        if arr.dtype != np.uint8 or arr.ndim != len(per_sample) + 1 or tuple(arr.shape[1:]) != per_sample:
            raise ValueError(f"{what} must be (B, {', '.join(map(str, per_sample))}) uint8, got {arr.shape} {arr.dtype}")
        return np.ascontiguousarray(arr)

    def _check_goal(self, goal: np.ndarray, batch: int) -> np.ndarray:
        g = np.asarray(goal, np.float32)
        if g.shape != (batch, 2):
            raise ValueError(f"goal must be ({batch}, 2) float32 (distance m, bearing rad), got {g.shape}")
        return np.ascontiguousarray(g)

    def _velocity_feed(self, velocity: np.ndarray | None, batch: int) -> dict[str, np.ndarray]:
        """The velocity input for a model that takes it ({} for one that does not: a velocity sent anyway is unused)."""
        name = self.contract.io.velocity_name
        if name is None:
            return {}
        n = self.contract.input.n_frames
        if velocity is None:
            raise ValueError(f"velocity is required by this model: ({batch}, {n}, 2) float32 odometry (v m/s, ω rad/s)")
        v = np.asarray(velocity, np.float32)
        if v.shape != (batch, n, 2):
            raise ValueError(f"velocity must be ({batch}, {n}, 2) float32 (v m/s, ω rad/s), got {v.shape}")
        return {name: np.ascontiguousarray(v)}

    def predict(self, frames: np.ndarray, goal: np.ndarray, velocity: np.ndarray | None = None) -> np.ndarray:
        """(B, τP, H, W, 3) uint8 + (B, 2) float32 [+ (B, τP, 2) float32 odometry velocity, for a model that takes
        it] -> (B, τF, 2) normalized actions."""
        c = self.contract
        frames = self._check_frames(frames, c.frames_shape, "frames")
        goal = self._check_goal(goal, frames.shape[0])
        feeds = {c.io.goal_name: goal, **self._velocity_feed(velocity, frames.shape[0])}
        if c.io.frames_name in self._policy_inputs:  # a goal-only baseline graph may have no frames input
            feeds[c.io.frames_name] = frames
        if self.max_batch is None or frames.shape[0] <= self.max_batch:
            (out,) = self.policy.run([c.io.actions_name], feeds)
            return np.asarray(out, np.float32)
        # Fixed-batch graph: run it chunk by chunk.
        chunks = []
        for s in range(0, frames.shape[0], self.max_batch):
            part = {k: v[s : s + self.max_batch] for k, v in feeds.items()}
            chunks.append(self.policy.run([c.io.actions_name], part)[0])
        return np.concatenate(chunks).astype(np.float32)

    def encode(self, frames: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) uint8 -> (B, E) per-frame embeddings (encoder.onnx)."""
        if self.encoder_session is None:
            raise RuntimeError(f"model {self.path} has no {ENCODER_FILE}/{HEAD_FILE}; streaming is unavailable")
        c = self.contract
        frames = self._check_frames(frames, c.frames_shape[1:], "frame")
        (out,) = self.encoder_session.run([c.io.embeddings_name], {c.io.frame_name: frames})
        return np.asarray(out, np.float32)

    def decode(self, embeddings: np.ndarray, goal: np.ndarray, velocity: np.ndarray | None = None) -> np.ndarray:
        """(B, τP, E) embeddings + (B, 2) goal [+ (B, τP, 2) velocity] -> (B, τF, 2) normalized actions (head.onnx)."""
        if self.head_session is None:
            raise RuntimeError(f"model {self.path} has no {ENCODER_FILE}/{HEAD_FILE}; streaming is unavailable")
        c = self.contract
        emb = np.ascontiguousarray(embeddings, np.float32)
        if emb.ndim != 3 or emb.shape[1] != c.input.n_frames:
            raise ValueError(f"embeddings must be (B, {c.input.n_frames}, E), got {emb.shape}")
        goal = self._check_goal(goal, emb.shape[0])
        feeds = {c.io.embeddings_name: emb, c.io.goal_name: goal, **self._velocity_feed(velocity, emb.shape[0])}
        (out,) = self.head_session.run([c.io.actions_name], feeds)
        return np.asarray(out, np.float32)

    # ---- units and provenance ------------------------------------------------------------------

    def velocities(self, actions_norm: np.ndarray) -> np.ndarray:
        """(..., τF, 2) normalized -> physical (v m/s, ω rad/s) with the model's own limits."""
        return denormalize_actions(actions_norm, self.contract.actions)

    def describe(self) -> dict[str, Any]:
        """Contract + provenance for ``GET /metadata``."""
        extra = {k: v for k, v in self.metadata.items() if not k.startswith("vanp.contract.")}
        return {
            "model": self.model_info.to_dict(),
            "contract": self.contract.to_dict(),
            "path": str(self.path) if self.path else None,
            "providers": self.providers,
            "streaming": self.has_streaming,
            "max_batch": self.max_batch,
            "load_seconds": round(self.load_seconds, 4),
            "warmup_seconds": round(self.warmup_seconds, 4),
            "provenance": extra,
        }
