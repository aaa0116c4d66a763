"""The checks an export must pass before its artifact is kept, and the accuracy cost of each variant.

- ``onnx.checker`` (full check) on every file;
- onnxruntime ``policy.onnx`` vs PyTorch on held-out windows: max abs diff ≤ 1e-4 (normalized actions);
- the streaming pair (``encoder.onnx`` per frame, then ``head.onnx``) vs ``policy.onnx``: ≤ 1e-5;
- dynamic batch: batch 5 and five batches of 1 give the same per-sample outputs (≤ 1e-5);
- ``policy.fp16.onnx`` vs PyTorch ≤ 1e-2 and ``policy.int8.onnx`` vs PyTorch ≤ 0.1 (configurable);
- per variant: MSE at 3 s / 5 s against the ground-truth actions and the 5 s MSE against fp32.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

from export.contract import Contract, denormalize_actions
from export.errors import ExportError

log = logging.getLogger(__name__)

FP32_MAX_ABS = 1e-4
STREAMING_MAX_ABS = 1e-5
BATCH_MAX_ABS = 1e-5
FP16_MAX_ABS = 1e-2
INT8_MAX_ABS = 0.1
#: int8 calibration windows (fewer when the split has fewer). MinMax ranges from 32 windows missed activations
#: the held-out windows reach (the DAgger-1 default policy: 0.131 vs PyTorch at 32, 0.108 at 128, 0.086 at 512;
#: docs/benchmarks.md). onnxruntime's MinMax calibrator keeps only each tensor's ReduceMin/ReduceMax per batch,
#: so more windows cost calibration time (one fp32 pass each), not memory.
N_CALIB = 512
STEPS_3S = 12  # first 12 of 20 steps at 4 Hz (the paper's "MSE at 3 s")


@dataclass
class Windows:
    """Held-out (or calibration) windows as the exported graph takes them."""

    frames: np.ndarray  # (N, τP, H, W, 3) uint8
    goal: np.ndarray  # (N, 2) float32 (distance m, bearing rad)
    actions: np.ndarray  # (N, τF, 2) float32 normalized ground truth
    split: str
    indices: list[int]  # positions in the split's window index
    total: int  # windows in the split
    velocity: np.ndarray | None = None  # (N, τP, 2) float32 physical odometry (v, ω), for a model that takes it

    def __len__(self) -> int:
        return len(self.frames)

    def feeds(self, contract: Contract, rows: Any = slice(None)) -> dict[str, np.ndarray]:
        """The policy graph's inputs for ``rows`` of these windows (frames, goal, and the velocity when taken)."""
        io = contract.io
        out = {io.frames_name: self.frames[rows], io.goal_name: self.goal[rows]}
        if contract.takes_velocity:
            assert io.velocity_name is not None and self.velocity is not None
            out[io.velocity_name] = self.velocity[rows]
        return out


@dataclass
class Check:
    """One pass/fail comparison."""

    name: str
    value: float
    tolerance: float
    passed: bool
    detail: str = ""

    def summary(self) -> str:
        """One line: what failed, by how much, against which bound."""
        return f"{self.name} = {self.value:.3g} (limit {self.tolerance:g}; {self.detail})"


@dataclass
class CheckResults:
    """All checks plus per-variant accuracy and (indicative) latency."""

    checks: list[Check] = field(default_factory=list)
    variants: dict[str, dict[str, float]] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """Plain dict."""
        return {"checks": [asdict(c) for c in self.checks], "variants": self.variants}

    def add(self, name: str, value: float, tolerance: float, detail: str) -> None:
        """Record a ``value <= tolerance`` check (NaN fails)."""
        value = float(value)
        self.checks.append(Check(name, value, tolerance, bool(value <= tolerance), detail))


def load_windows(data_dir: Path, contract: Contract, split: str, n: int) -> Windows:
    """``n`` windows evenly spread over ``split`` of the dataset at ``data_dir``, in the contract's geometry."""
    from training.dataset.format import Dataset
    from training.dataset.windows import WindowConfig, WindowIndex

    ds = Dataset.open(data_dir)
    m = ds.manifest
    if (m.image_height, m.image_width) != (contract.input.height, contract.input.width):
        raise ExportError(
            f"{data_dir}: frames are {m.image_height}x{m.image_width} but the model takes "
            f"{contract.input.height}x{contract.input.width} (contract input.height x input.width)"
        )
    tf = contract.actions.horizon
    h = min(contract.goal.horizon_steps, tf)
    cfg = WindowConfig(n_past=contract.input.n_frames, n_future=tf, goal_horizon=(h, h))
    index = WindowIndex(ds, split, cfg, contract.actions)  # training's DatasetError names an unknown or empty split
    if contract.takes_velocity:
        index.attach_velocity()
    picks = sorted({int(i) for i in np.linspace(0, len(index) - 1, min(n, len(index))).round()})
    batch = index.batch(np.asarray(picks))
    velocity = None
    if contract.takes_velocity:  # the graph takes physical units (it normalizes inside)
        velocity = denormalize_actions(batch["velocity"], contract.actions).astype(np.float32)
    return Windows(
        frames=batch["frames"],
        goal=batch["goal"],
        actions=batch["actions"],
        split=split,
        indices=picks,
        total=len(index),
        velocity=velocity,
    )


def session(path: Path, threads: int = 1) -> ort.InferenceSession:
    """A CPU onnxruntime session with a fixed thread count and no spinning (the machines are shared)."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def _velocity_feed(contract: Contract, velocity: np.ndarray | None) -> dict[str, np.ndarray]:
    if not contract.takes_velocity:
        return {}
    if velocity is None or contract.io.velocity_name is None:
        raise ExportError("this model takes the robot's velocity (contract io.velocity_name): pass (N, τP, 2)")
    return {contract.io.velocity_name: velocity}


def run_policy(sess: ort.InferenceSession, contract: Contract, frames: np.ndarray, goal: np.ndarray, batch: int = 8,
               velocity: np.ndarray | None = None) -> np.ndarray:
    """``policy.onnx`` on (N, τP, H, W, 3) u8 + (N, 2) [+ (N, τP, 2) physical velocity] in batches -> (N, τF, 2)."""
    io = contract.io
    feeds = {io.frames_name: frames, io.goal_name: goal, **_velocity_feed(contract, velocity)}
    outs = [sess.run([io.actions_name], {k: v[i : i + batch] for k, v in feeds.items()})[0]
            for i in range(0, len(frames), batch)]
    return np.concatenate(outs)


def run_streaming(enc: ort.InferenceSession, head: ort.InferenceSession, contract: Contract, frames: np.ndarray,
                  goal: np.ndarray, velocity: np.ndarray | None = None) -> np.ndarray:
    """Encoder on every frame, then the head on the τP embeddings: (N, τP, H, W, 3) -> (N, τF, 2)."""
    io = contract.io
    n, t = frames.shape[:2]
    emb = enc.run([io.embeddings_name], {io.frame_name: frames.reshape(n * t, *frames.shape[2:])})[0]  # (N*τP, E)
    emb = emb.reshape(n, t, -1)  # (N, τP, E)
    return head.run([io.actions_name], {io.embeddings_name: emb, io.goal_name: goal,
                                        **_velocity_feed(contract, velocity)})[0]


def torch_reference(model: nn.Module, frames: np.ndarray, goal: np.ndarray, batch: int = 8,
                    velocity: np.ndarray | None = None, contract: Contract | None = None) -> np.ndarray:
    """The checkpoint's PyTorch outputs, eval mode, float32; a physical ``velocity`` is normalized with
    ``contract``'s action limits, as training normalizes it."""
    from export.contract import normalize_actions

    outs = []
    with torch.no_grad():
        for i in range(0, len(frames), batch):
            args = [torch.from_numpy(frames[i : i + batch]), torch.from_numpy(goal[i : i + batch])]
            if velocity is not None:
                assert contract is not None
                args.append(torch.from_numpy(normalize_actions(velocity[i : i + batch], contract.actions)))
            outs.append(model(*args).numpy())
    return np.concatenate(outs)


def accuracy(pred: np.ndarray, target: np.ndarray) -> dict[str, float]:
    """MSE over the first 3 s (12 steps) and all 5 s (20 steps) of normalized actions."""
    err = (pred.astype(np.float64) - target.astype(np.float64)) ** 2  # (N, τF, 2)
    return {"mse_3s": float(err[:, :STEPS_3S].mean()), "mse_5s": float(err.mean())}


def latency_ms(fn: Any, reps: int = 5) -> float:
    """Median wall time of ``fn()`` in ms after one warm-up call (indicative only; see bench/)."""
    fn()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e3)


class Checker:
    """Runs the checks stage by stage, so an export can stop at the first failing graph.

    ``files`` (onnx.checker), then ``policy`` (fp32 parity + dynamic batch), ``streaming`` (the pair
    vs ``policy.onnx``) and one ``variant`` call per edge variant; :meth:`failed` lists what failed.
    """

    def __init__(self, model: nn.Module, contract: Contract, windows: Windows, threads: int = 1) -> None:
        self.model, self.contract, self.windows, self.threads = model, contract, windows, threads
        self.results = CheckResults()
        self.ref = torch_reference(model, windows.frames, windows.goal, velocity=windows.velocity, contract=contract)  # (N, τF, 2) PyTorch outputs
        self.fp32: np.ndarray | None = None  # policy.onnx outputs, once checked
        self._where = f"{len(windows)} {windows.split} windows"
        self.int8_stats: dict[str, float] = {}  # set by the int8 variant check

    def failed(self) -> list[Check]:
        """Checks that did not pass so far."""
        return [c for c in self.results.checks if not c.passed]

    def files(self, paths: list[Path]) -> bool:
        """``onnx.checker`` (full check, with shape inference) on each file; True when all pass."""
        for path in paths:
            try:
                onnx.checker.check_model(str(path), full_check=True)
                self.results.add(f"onnx.checker {path.name}", 0.0, 0.0, "full check passed")
            except (onnx.checker.ValidationError, onnx.shape_inference.InferenceError) as exc:
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                self.results.add(f"onnx.checker {path.name}", float("inf"), 0.0, first)
        return not self.failed()

    def _session(self, path: Path) -> ort.InferenceSession:
        try:
            return session(path, self.threads)
        except Exception as exc:  # onnxruntime raises its own Fail/InvalidGraph types
            raise ExportError(f"onnxruntime cannot load {path.name}: {str(exc).splitlines()[0]}") from None

    def policy(self, path: Path) -> bool:
        """fp32 ``policy.onnx`` vs PyTorch (≤ 1e-4) and batch 5 vs 5 x batch 1 (≤ 1e-5)."""
        sess, w, c = self._session(path), self.windows, self.contract
        self.fp32 = run_policy(sess, c, w.frames, w.goal, velocity=w.velocity)
        diff = np.abs(self.fp32 - self.ref).max()
        self.results.add("fp32 policy.onnx vs PyTorch (max abs)", diff, FP32_MAX_ABS, self._where)
        pick = np.arange(5) % len(w)  # five windows (repeated if the split has fewer)
        vel = None if w.velocity is None else w.velocity[pick]
        five = run_policy(sess, c, w.frames[pick], w.goal[pick], batch=5, velocity=vel)
        ones = run_policy(sess, c, w.frames[pick], w.goal[pick], batch=1, velocity=vel)
        self.results.add("dynamic batch 5 vs 1 (max abs)", np.abs(five - ones).max(), BATCH_MAX_ABS, "5 windows, per sample")
        one = w.feeds(c, slice(0, 1))
        self.results.variants["torch"] = accuracy(self.ref, w.actions)
        self.results.variants["fp32"] = {
            **accuracy(self.fp32, w.actions),
            "max_abs_vs_torch": float(diff),
            "mse_5s_vs_fp32": 0.0,
            "latency_ms_batch1": latency_ms(lambda: sess.run(None, one)),
        }
        return not self.failed()

    def _variant_detail(self, name: str, path: Path, out: np.ndarray) -> str:
        """Where the check ran; for int8 also the CPU class and how far its kernels stray from the graph.

        The QDQ reference (graph optimizations off) is the int8 graph's own arithmetic, the same on
        every CPU: a large distance to it blames this CPU's int8 kernels, a small one the scheme.
        """
        if name != "int8":
            return self._where
        from export.contract import cpu_class
        from export.quantize import qdq_reference_session

        w = self.windows
        qdq = run_policy(qdq_reference_session(path, self.threads), self.contract, w.frames, w.goal, velocity=w.velocity)
        kernels = float(np.abs(out - qdq).max())
        scheme = float(np.abs(qdq - self.ref).max())
        self.int8_stats = {"max_abs_vs_qdq_reference": kernels, "qdq_reference_max_abs_vs_torch": scheme}
        return f"{self._where}; on {cpu_class()}: kernels vs QDQ reference {kernels:.3g}, QDQ reference vs PyTorch {scheme:.3g}"

    def streaming(self, encoder: Path, head: Path) -> bool:
        """``encoder.onnx`` per frame then ``head.onnx`` vs ``policy.onnx`` (≤ 1e-5)."""
        assert self.fp32 is not None, "check the policy first"
        w = self.windows
        out = run_streaming(self._session(encoder), self._session(head), self.contract, w.frames, w.goal, w.velocity)
        self.results.add(
            "streaming encoder+head vs policy.onnx (max abs)", np.abs(out - self.fp32).max(), STREAMING_MAX_ABS, self._where
        )
        return not self.failed()

    def variant(self, name: str, path: Path, tolerance: float) -> bool:
        """An edge variant vs PyTorch (max abs ≤ ``tolerance``), with its MSEs and its 5 s MSE vs fp32."""
        assert self.fp32 is not None, "check the policy first"
        sess, w, c = self._session(path), self.windows, self.contract
        out = run_policy(sess, c, w.frames, w.goal, velocity=w.velocity)
        diff = np.abs(out - self.ref).max()
        self.results.add(f"{name} policy vs PyTorch (max abs)", diff, tolerance, self._variant_detail(name, path, out))
        acc = accuracy(out, w.actions)
        one = w.feeds(c, slice(0, 1))
        self.results.variants[name] = {
            **acc,
            "max_abs_vs_torch": float(diff),
            "mse_5s_vs_fp32": float(((out.astype(np.float64) - self.fp32) ** 2).mean()),
            "mse_5s_change": float(acc["mse_5s"] / max(self.results.variants["fp32"]["mse_5s"], 1e-12) - 1.0),
            "latency_ms_batch1": latency_ms(lambda: sess.run(None, one)),
            **(self.int8_stats if name == "int8" else {}),
        }
        return not self.failed()
