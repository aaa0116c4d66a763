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


def test_by_op_sums_each_op_types_nodes(committed_tiny_artifact: Path, capsys) -> None:
    """``--by-op``: one row per op type, its node count and share; the shares add up to the whole."""
    model = str(committed_tiny_artifact / "policy.int8.onnx")
    assert main([model, "--runs", "2", "--by-op", "--top", "100"]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = [line.split() for line in lines[1:]]
    ops = [r[2] for r in rows]
    assert len(ops) == len(set(ops)) and "QLinearConv" in ops  # one row per op type; the int8 convs fused
    assert all(r[4] == "node(s)," for r in rows)
    assert abs(sum(float(r[5]) for r in rows) - 100.0) <= 0.05 * len(rows) + 1e-6  # shares of the total, rounded to 0.1
