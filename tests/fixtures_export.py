"""Session fixtures of the export room: a tiny trained policy checkpoint, its dataset and its artifact.

Exported once per test session (a few seconds each on one core) and shared by the export, service
and Zenoh tests:

- ``tiny_artifact_data``: the dataset (the world room's ``world_dataset`` when that fixture exists,
  else ``tests.synthetic.make_dataset``);
- ``tiny_policy_checkpoint``: a small-backbone policy (``TINY_POLICY`` in tests/artifacts/regenerate.py)
  trained 30 steps on it, with the dataset's action limits in its contract;
- ``tiny_artifact``: the exported directory (``policy.onnx``, ``encoder.onnx``, ``head.onnx``,
  ``policy.fp16.onnx``, ``report.json``, ``report.md``), all checks passed: only what every CPU
  reproduces, so no test that needs an artifact hinges on int8 kernels;
- ``tiny_velocity_artifact``: the same tiny policy with the robot's odometry velocity as a third input
  (``velocity_input``, as the default model takes it), exported fp32 + streaming pair;
- ``tiny_int8_artifact``: the same checkpoint exported with ``policy.int8.onnx`` too, for the int8
  tests alone (tests/export/test_int8.py), which fail by themselves when int8 is wrong.

Torch-free tests (serve-only installs) use the committed ``tests/artifacts/tiny/`` instead; see
``committed_tiny_artifact``.
"""

from __future__ import annotations

from pathlib import Path

import pytest

COMMITTED_TINY = Path(__file__).resolve().parent / "artifacts" / "tiny"


@pytest.fixture(scope="session")
def tiny_artifact_data(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The dataset the tiny policy was trained on and its artifact checked against (train/val/test splits)."""
    try:
        return Path(request.getfixturevalue("world_dataset"))
    except pytest.FixtureLookupError:
        from tests.synthetic import make_dataset

        return make_dataset(tmp_path_factory.mktemp("export-data") / "data", n_traj=6, length=40, seed=0)


@pytest.fixture(scope="session")
def tiny_policy_checkpoint(tiny_artifact_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small-backbone policy checkpoint (.safetensors), trained a few steps on ``tiny_artifact_data``."""
    pytest.importorskip("torch")
    from tests.artifacts.regenerate import build_tiny_policy

    return build_tiny_policy(tiny_artifact_data, tmp_path_factory.mktemp("export-ckpt") / "tiny.safetensors")


@pytest.fixture(scope="session")
def tiny_artifact(tiny_policy_checkpoint: Path, tiny_artifact_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The exported artifact directory of ``tiny_policy_checkpoint`` (fp32, streaming pair, fp16; no int8)."""
    from export.onnx_export import export_artifact

    out = tmp_path_factory.mktemp("export-artifact") / "tiny"
    export_artifact(tiny_policy_checkpoint, tiny_artifact_data, out, fp16=True, int8=False, n_check=16)
    return out


@pytest.fixture(scope="session")
def tiny_velocity_artifact(tiny_artifact_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny policy with the robot's odometry velocity as a third input (``velocity_input``, as the default
    model), trained the same way and exported (fp32 and the streaming pair; contract version 3)."""
    pytest.importorskip("torch")
    from export.onnx_export import export_artifact
    from tests.artifacts.regenerate import TINY_POLICY, build_tiny_policy

    root = tmp_path_factory.mktemp("export-velocity")
    ckpt = build_tiny_policy(tiny_artifact_data, root / "tiny-velocity.safetensors",
                             policy={**TINY_POLICY, "velocity_input": True})
    export_artifact(ckpt, tiny_artifact_data, root / "tiny-velocity", n_check=16)
    return root / "tiny-velocity"


@pytest.fixture(scope="session")
def tiny_int8_artifact(tiny_policy_checkpoint: Path, tiny_artifact_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``tiny_policy_checkpoint`` exported with the int8 variant (fp32, streaming pair, int8)."""
    from export.onnx_export import export_artifact

    out = tmp_path_factory.mktemp("export-int8") / "tiny-int8"
    export_artifact(tiny_policy_checkpoint, tiny_artifact_data, out, int8=True, n_check=16)
    return out


@pytest.fixture(scope="session")
def committed_tiny_artifact() -> Path:
    """``tests/artifacts/tiny/``: committed, torch-free; ``expected.json`` holds its reference outputs."""
    if not (COMMITTED_TINY / "policy.onnx").is_file():
        pytest.fail(f"{COMMITTED_TINY} is missing; run tests/artifacts/regenerate.py")
    return COMMITTED_TINY
