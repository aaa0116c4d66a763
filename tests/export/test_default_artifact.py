"""The committed ``artifacts/default/``: what ``make serve`` answers with on a fresh clone, without training.

It must be complete, describe its own bytes, carry the contract this code writes, and come from the
recipe this code would run (``build.json`` digests recomputed from the code: a changed world, config
or plan fails here until ``make default-model`` rebuilds it). Rebuild: ``rm -r artifacts/default
artifacts/default.work && make default-model``, then commit ``artifacts/default/``.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import onnxruntime as ort

from export.contract import CONTRACT_VERSION, Contract, provenance_from_metadata

ROOT = Path(__file__).resolve().parents[2]
DEFAULT = ROOT / "artifacts" / "default"
REBUILD = "rebuild it: rm -r artifacts/default artifacts/default.work && make default-model, then commit artifacts/default/"


def _meta() -> dict[str, str]:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(DEFAULT / "policy.onnx"), so, providers=["CPUExecutionProvider"])
    return dict(sess.get_modelmeta().custom_metadata_map)


def test_default_artifact_is_committed_complete_and_describes_its_bytes() -> None:
    names = {p.name for p in DEFAULT.iterdir()}
    assert {"policy.onnx", "encoder.onnx", "head.onnx", "report.json", "report.md", "build.json"} <= names, names
    assert sum(p.stat().st_size for p in DEFAULT.iterdir()) < 8_000_000  # a clone stays light
    rep = json.loads((DEFAULT / "report.json").read_text())
    assert rep["passed"]
    for name, row in rep["files"].items():
        assert hashlib.sha256((DEFAULT / name).read_bytes()).hexdigest() == row["sha256"], f"{name}: {REBUILD}"
    assert provenance_from_metadata(_meta())["weights_sha256"] == rep["model"]["weights_sha256"]


def test_default_artifact_carries_the_contract_this_code_writes() -> None:
    from training.default_model import recipe

    meta = _meta()
    contract = Contract.from_metadata(meta)
    assert contract.version == CONTRACT_VERSION, REBUILD
    # Read and written back by this code, the contract keys are the ones in the file (no drift, no loss).
    written = contract.to_metadata()
    assert {k: meta[k] for k in written} == written, REBUILD
    ds = recipe(Path("artifacts/default")).ds_cfg
    assert contract.input.n_frames == ds.model.n_frames and contract.actions.horizon == ds.data.n_future
    assert contract.goal.definition == "planner" and contract.goal.lookahead_m == ds.data.goal_send_m


def test_default_artifact_comes_from_this_codes_recipe() -> None:
    from training.default_model import recipe

    build = json.loads((DEFAULT / "build.json").read_text())
    rec = recipe(Path("artifacts/default"))  # the plan's DAgger rounds: what `make default-model` builds
    assert build["command"] == "vanp-train default-model --out artifacts/default"
    assert build["dagger_rounds"] == rec.plan.dagger_rounds == len(rec.dagger)
    assert build["digests"] == rec.digests(), (
        f"the world, a config or the plan changed since artifacts/default was built; {REBUILD}")


def test_default_artifact_answers_through_the_service_engine() -> None:
    from service.engine import Engine
    from service.settings import Settings

    engine = Engine.load(DEFAULT, Settings(intra_op_threads=1, warmup=False))
    spec = engine.contract.input
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (2, spec.n_frames, spec.height, spec.width, 3), dtype=np.uint8)
    goal = np.array([[5.0, 0.3], [5.0, -0.3]], np.float32)
    velocity = np.tile(np.array([[0.5, 0.0]], np.float32), (2, spec.n_frames, 1))  # (2, τP, 2) driving straight
    actions = engine.velocities(engine.predict(frames, goal, velocity))  # (2, τF, 2) m/s, rad/s
    lo, hi = np.asarray(engine.contract.actions.action_min), np.asarray(engine.contract.actions.action_max)
    assert actions.shape == (2, engine.contract.actions.horizon, 2) and np.isfinite(actions).all()
    assert (actions >= lo - 1e-5).all() and (actions <= hi + 1e-5).all()
