"""Build the tiny test policy, and regenerate the committed artifact ``tests/artifacts/tiny/``.

The committed artifact lets the service's tests run from a ``serve``-only install (no torch): they
load ``tiny/policy.onnx`` (or the streaming pair) and compare against ``tiny/expected.json``.

Regenerate on purpose (e.g. after a contract or exporter change), then commit the result::

    .venv/bin/python tests/artifacts/regenerate.py

What it does: writes a synthetic dataset (``tests.synthetic.make_dataset``, seed 0), trains the tiny
policy (``TINY_POLICY``: small backbone, width 8, E = 64) for ``TRAIN_STEPS`` AdamW steps, exports
it with ``export_artifact`` (fp32 + streaming pair + fp16 + int8), and records the outputs of the exported
``policy.onnx`` on :func:`expected_inputs` (deterministic, formula-made frames: no RNG) in
``expected.json``. The torch-dependent parts import torch lazily so :func:`expected_inputs` works
without it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
TINY_DIR = HERE / "tiny"
EXPECTED = "expected.json"
TRAIN_STEPS = 30
# Small enough to commit (< 2 MB for policy + encoder + head), real enough to exercise every op.
TINY_POLICY: dict[str, Any] = {
    "encoder": {"backbone": "small", "embed_dim": 64, "ff_dim": 128, "n_layers": 1, "n_heads": 4, "small_width": 8},
    "goal_dim": 32,
    "head_hidden": 64,
}


def expected_inputs(n_frames: int = 6, height: int = 98, width: int = 126, batch: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic inputs without an RNG: frames (B, τP, H, W, 3) uint8 from a formula, fixed goals (B, 2)."""
    b, t, y, x, c = np.meshgrid(
        np.arange(batch), np.arange(n_frames), np.arange(height), np.arange(width), np.arange(3), indexing="ij"
    )
    frames = ((3 * x + 5 * y + 17 * t + 29 * b + 71 * c + (x * y) // 7) % 256).astype(np.uint8)
    goals = np.array([[4.0, 0.3], [9.5, -1.2], [1.0, 3.0], [20.0, 0.0]], np.float32)
    goal = goals[np.arange(batch) % len(goals)]
    return frames, goal


def build_tiny_policy(
    data_dir: Path, out_path: Path, *, steps: int = TRAIN_STEPS, seed: int = 0, policy: dict[str, Any] | None = None
) -> Path:
    """Train the tiny policy for ``steps`` AdamW steps on ``data_dir``'s train split; save a policy checkpoint.

    ``policy`` replaces ``TINY_POLICY`` (bench/bench_int8.py trains ResNets the same way).

    A few steps make its outputs realistic (inside about [-1, 1], as a trained policy's) so the
    int8 tolerance is meaningful; the held-out 5 s MSE goes into the checkpoint's metrics.
    """
    import torch

    from export.contract import Contract
    from training.dataset.format import Dataset, manifest_sha256
    from training.dataset.windows import WindowConfig, WindowIndex
    from training.models import PolicyModel
    from training.policy_checkpoint import policy_config_from_dict, policy_contract, save_policy

    torch.manual_seed(seed)
    ds = Dataset.open(data_dir)
    m = ds.manifest
    cfg = policy_config_from_dict(TINY_POLICY if policy is None else policy)
    base = Contract().with_limits(tuple(m.action_min), tuple(m.action_max))
    contract = policy_contract(cfg, base)
    model = PolicyModel(cfg, contract.input)
    wcfg = WindowConfig(n_past=cfg.n_frames, n_future=cfg.horizon)
    train = WindowIndex(ds, "train", wcfg, contract.actions)
    test = WindowIndex(ds, "test", wcfg, contract.actions, cache=train.cache)
    if cfg.velocity_input:  # the robot's odometry as a third input, as the default recipe trains it
        train.attach_velocity()
        test.attach_velocity()

    def inputs(b: dict[str, np.ndarray]) -> list[Any]:
        vel = [torch.from_numpy(b["velocity"])] if cfg.velocity_input else []
        return [torch.from_numpy(b["frames"]), torch.from_numpy(b["goal"]), *vel]

    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    rng = np.random.default_rng(seed)
    model.train()
    for _ in range(steps):
        b = train.batch(rng.integers(0, len(train), size=8))
        pred = model(*inputs(b))
        loss = torch.nn.functional.mse_loss(pred, torch.from_numpy(b["actions"]))
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        b = test.batch(np.arange(len(test)))
        pred = model(*inputs(b)).numpy()
    err = (pred - b["actions"]) ** 2  # (N, τF, 2)
    metrics = {"test_mse_3s": float(err[:, :12].mean()), "test_mse_5s": float(err.mean()), "train_steps": steps}
    return save_policy(
        out_path,
        model,
        contract,
        config={"policy": cfg.to_json(), "train": {"steps": steps, "lr": 3e-3, "batch": 8, "seed": seed}},
        metrics=metrics,
        provenance={"dataset_manifest_sha256": manifest_sha256(data_dir), "generator": "tests/artifacts/regenerate.py"},
    )


def expected_outputs(artifact: Path) -> dict[str, Any]:
    """Run the artifact's ``policy.onnx`` on :func:`expected_inputs`; the record service tests compare against."""
    import onnxruntime as ort

    from export.contract import Contract, denormalize_actions

    sess = ort.InferenceSession(str(artifact / "policy.onnx"), providers=["CPUExecutionProvider"])
    contract = Contract.from_metadata(sess.get_modelmeta().custom_metadata_map)
    frames, goal = expected_inputs(contract.input.n_frames, contract.input.height, contract.input.width)
    io = contract.io
    actions = sess.run([io.actions_name], {io.frames_name: frames, io.goal_name: goal})[0]
    return {
        "inputs": {
            "frames": "expected_inputs() in tests/artifacts/regenerate.py: "
            "(3x + 5y + 17t + 29b + 71c + (x*y)//7) % 256 as uint8, shape (B, τP, H, W, 3)",
            "frames_shape": list(frames.shape),
            "frames_sha256": hashlib.sha256(frames.tobytes()).hexdigest(),
            "goal": goal.tolist(),
        },
        "actions": actions.tolist(),  # (B, τF, 2) normalized
        "velocities": denormalize_actions(actions, contract.actions).tolist(),  # (B, τF, 2) m/s, rad/s
        "tolerance": 1e-5,
    }


def regenerate(out_dir: Path = TINY_DIR) -> Path:
    """Rebuild ``out_dir`` (default ``tests/artifacts/tiny``) from scratch and write its expected.json."""
    from export.onnx_export import export_artifact
    from tests.synthetic import make_dataset

    with tempfile.TemporaryDirectory() as tmp:
        data = make_dataset(Path(tmp) / "data", n_traj=6, length=40, seed=0)
        ckpt = build_tiny_policy(data, Path(tmp) / "tiny.safetensors")
        staging = Path(tmp) / "tiny"
        export_artifact(ckpt, data, staging, fp16=True, int8=True, n_check=16)
        rep = json.loads((staging / "report.json").read_text())
        # Paths in the report point into the temporary directory; keep them relative and honest.
        rep["checkpoint"]["path"] = "(temporary) tiny.safetensors from tests/artifacts/regenerate.py"
        rep["data"]["dir"] = "(temporary) tests.synthetic.make_dataset(n_traj=6, length=40, seed=0)"
        (staging / "report.json").write_text(json.dumps(rep, indent=2) + "\n")
        from export.report import render_markdown

        (staging / "report.md").write_text(render_markdown(rep))
        (staging / EXPECTED).write_text(json.dumps(expected_outputs(staging), indent=1) + "\n")
        if out_dir.exists():
            shutil.rmtree(out_dir)
        shutil.copytree(staging, out_dir)
    return out_dir


def main(argv: list[str] | None = None) -> int:
    """``python tests/artifacts/regenerate.py [--out DIR]``."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=TINY_DIR)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    out = regenerate(args.out)
    total = sum(f.stat().st_size for f in out.iterdir())
    print(f"wrote {out} ({total / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(HERE.parent.parent))  # run as a script from anywhere in the checkout
    sys.exit(main())
