"""``vanp-export`` on bad input and failed checks: one line, the right exit code, no artifact directory left."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from export.cli import main

ROOT = Path(__file__).resolve().parents[2]


def _tree_hash(d: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(d.iterdir()):
        h.update(p.name.encode() + p.read_bytes())
    return h.hexdigest()


def _one_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got:\n{err}"
    assert "Traceback" not in err
    return lines[0]


def test_corrupt_checkpoint_fails_with_one_line_and_leaves_nothing(tmp_path: Path, tiny_artifact_data: Path) -> None:
    """The real console entry point, in a subprocess: exit 2, one line naming the file, no directories."""
    bad = tmp_path / "corrupt.safetensors"
    bad.write_bytes(b"\x00garbage, not a safetensors file" * 10)
    out = tmp_path / "artifacts" / "broken"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-c", "import sys; from export.cli import main; sys.exit(main())"]
    args = ["--checkpoint", str(bad), "--data", str(tiny_artifact_data), "--out", str(out)]
    proc = subprocess.run(cmd + args, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 2
    line = _one_line(proc.stderr)
    assert "corrupt.safetensors" in line and "safetensors" in line
    assert not out.exists()
    assert not (tmp_path / "artifacts").exists() or not any((tmp_path / "artifacts").iterdir())


def test_truncated_checkpoint_is_refused(tmp_path: Path, tiny_policy_checkpoint: Path, tiny_artifact_data: Path, capsys) -> None:
    bad = tmp_path / "truncated.safetensors"
    bad.write_bytes(tiny_policy_checkpoint.read_bytes()[:-1000])
    out = tmp_path / "out"
    assert main(["--checkpoint", str(bad), "--data", str(tiny_artifact_data), "--out", str(out)]) == 2
    assert "truncated.safetensors" in _one_line(capsys.readouterr().err)
    assert not out.exists()


@pytest.mark.parametrize(
    ("case", "expect"),
    [
        ("missing_checkpoint", "does not exist"),
        ("missing_data", "data"),
        ("not_an_artifact", "not a vanp artifact"),
        ("bad_flag", "--n-check"),
        ("missing_flag", "--out"),
        ("out_under_a_file", "cannot create"),
        ("zero_windows", "n_check"),
    ],
)
def test_bad_input_exits_2_with_one_line(
    case: str, expect: str, tmp_path: Path, tiny_policy_checkpoint: Path, tiny_artifact_data: Path, capsys
) -> None:
    ckpt, data, out = str(tiny_policy_checkpoint), str(tiny_artifact_data), tmp_path / "out"
    argv = ["--checkpoint", ckpt, "--data", data, "--out", str(out)]
    if case == "missing_checkpoint":
        argv[1] = str(tmp_path / "nope.safetensors")
    elif case == "missing_data":
        argv[3] = str(tmp_path / "no-such-dataset")
    elif case == "not_an_artifact":
        out.mkdir()
        (out / "notes.txt").write_text("mine")
    elif case == "bad_flag":
        argv += ["--n-check", "many"]
    elif case == "missing_flag":
        argv = argv[:4]
    elif case == "out_under_a_file":
        (tmp_path / "file").write_text("x")
        out = tmp_path / "file" / "sub" / "out"
        argv[5] = str(out)
    elif case == "zero_windows":
        argv += ["--n-check", "0"]
    with pytest.raises(SystemExit) if case.endswith("flag") else _nothing() as _:
        code = main(argv)
    code = 2 if case.endswith("flag") else code
    assert code == 2
    assert expect in _one_line(capsys.readouterr().err)
    if case == "not_an_artifact":
        assert [p.name for p in out.iterdir()] == ["notes.txt"]
    else:
        assert not out.exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


class _nothing:  # noqa: N801 - a do-nothing context manager, named like contextlib.nullcontext
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> bool:
        return False


def test_failed_check_exits_1_and_keeps_the_old_artifact(
    tmp_path: Path, tiny_artifact: Path, tiny_policy_checkpoint: Path, tiny_artifact_data: Path, capsys, monkeypatch
) -> None:
    """A check that cannot pass (fp32 parity bound tightened to 0): exit 1, one line naming it, old artifact untouched."""
    from export import checks

    monkeypatch.setattr(checks, "FP32_MAX_ABS", 0.0)  # float32 ORT vs PyTorch differ by ~1e-7, never exactly 0
    out = tmp_path / "artifacts" / "tiny"
    shutil.copytree(tiny_artifact, out)
    before = _tree_hash(out)
    argv = ["--checkpoint", str(tiny_policy_checkpoint), "--data", str(tiny_artifact_data), "--out", str(out)]
    assert main([*argv, "--n-check", "6"]) == 1
    line = _one_line(capsys.readouterr().err)
    assert "check failed" in line and "fp32 policy.onnx vs PyTorch" in line
    assert _tree_hash(out) == before
    assert [p.name for p in out.parent.iterdir()] == ["tiny"]  # no temporary directory left behind


def test_a_new_export_replaces_an_existing_artifact_atomically(tmp_path: Path) -> None:
    """The final step of every export: the old artifact is swapped out by rename, then deleted."""
    from export.onnx_export import _move_into_place, _prepare_out_dir

    out = tmp_path / "artifacts" / "tiny"
    out.mkdir(parents=True)
    (out / "policy.onnx").write_bytes(b"old")
    (out / "policy.int8.onnx").write_bytes(b"old variant")
    _prepare_out_dir(out)  # an artifact directory may be replaced
    new = tmp_path / "artifacts" / ".tiny.tmp-x"
    new.mkdir()
    (new / "policy.onnx").write_bytes(b"new")
    _move_into_place(new, out)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == {"policy.onnx": b"new"}
    assert [p.name for p in out.parent.iterdir()] == ["tiny"]


def test_the_cli_defaults_are_the_library_constants() -> None:
    """``export/cli.py`` spells the defaults out (export.checks imports torch; --help must not): they must stay the
    library's, or ``vanp-export`` and ``export_artifact`` would calibrate and judge int8 differently."""
    from export import checks
    from export.cli import build_parser

    args = build_parser().parse_args(["--checkpoint", "c", "--data", "d", "--out", "o"])
    assert args.n_calib == checks.N_CALIB and args.int8_tolerance == checks.INT8_MAX_ABS


def test_calib_cost_reports_windows_time_and_memory(tiny_artifact: Path, tiny_artifact_data: Path) -> None:
    """``bench/calib_cost.py`` as a user runs it: one JSON line, the windows capped at the split's size."""
    import json

    root = Path(__file__).resolve().parents[2]
    proc = subprocess.run([sys.executable, str(root / "bench" / "calib_cost.py"), "--model", str(tiny_artifact),
                           "--data", str(tiny_artifact_data), "--n", "100000"],
                          capture_output=True, text=True, timeout=300, cwd=root)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rep = json.loads(proc.stdout.strip().splitlines()[-1])
    assert 0 < rep["windows"] < 100000 and rep["calibration_s"] > 0
    assert rep["peak_rss_mib"] >= rep["rss_after_loading_windows_mib"] > 0 and rep["cpu_class"]
