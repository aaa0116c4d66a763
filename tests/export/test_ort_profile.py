"""``bench/ort_profile.py``: onnxruntime's per-node profile of any exported graph, from its own input signature."""

from __future__ import annotations

from pathlib import Path

from bench.ort_profile import main, profile


def test_profiles_an_exported_policy_node_by_node(committed_tiny_artifact: Path, capsys) -> None:
    rows = profile(committed_tiny_artifact / "policy.onnx", runs=2, threads=1, batch=2)
    ops = {op for op, _, _ in rows}
    assert {"Conv", "LayerNormalization"} & ops and all(ms >= 0 for _, _, ms in rows)
    assert rows == sorted(rows, key=lambda r: -r[2]) and sum(ms for _, _, ms in rows) > 0
    assert main([str(committed_tiny_artifact / "policy.onnx"), "--runs", "2", "--match", "Sub"]) == 0
    printed = capsys.readouterr().out.splitlines()[1:]
    assert printed and all("Sub" in line for line in printed)


def test_missing_model_is_exit_2(tmp_path: Path, capsys) -> None:
    assert main([str(tmp_path / "none.onnx")]) == 2
    assert "no ONNX file" in capsys.readouterr().err
