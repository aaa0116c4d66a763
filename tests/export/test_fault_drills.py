"""Fault drills, export side: ``vanp-export`` SIGKILLed mid-export or out of disk never leaves an artifact
directory that looks complete (``policy.onnx`` + ``report.json``) but is not, and a rerun works.

Kills are deterministic (``VANP_FAULT_KILL``, :mod:`export.faults`); "out of disk" is RLIMIT_FSIZE in the
child with SIGXFSZ ignored, so writes fail with EFBIG as they would with ENOSPC on a full disk (no root
needed for a small tmpfs). docs/reliability.md lists the drills and their last results.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
import textwrap
from pathlib import Path

import pytest

from export.atomic import EXIT_DISK_FULL
from tests.training.drill import ROOT, assert_killed, assert_ok, cli, finish, leftovers, start


def _tree_hash(d: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(d.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(d)).encode() + p.read_bytes())
    return h.hexdigest()


@pytest.mark.slow
def test_export_sigkilled_or_out_of_disk_publishes_nothing_and_a_rerun_works(
    tiny_policy_checkpoint: Path, tiny_artifact_data: Path, tiny_artifact: Path, tmp_path: Path
) -> None:
    args = ("--checkpoint", str(tiny_policy_checkpoint), "--data", str(tiny_artifact_data))
    # An older, complete artifact at --out: a killed export must leave it exactly as it was.
    out = tmp_path / "artifacts" / "tiny"
    shutil.copytree(tiny_artifact, out)
    before = _tree_hash(out)
    fresh = tmp_path / "full" / "tiny"  # the out-of-disk run: no older artifact there
    # Both side by side: SIGKILL after stage 1 (policy.onnx written in the staging directory, no report
    # yet), and a 64 KiB file size limit (policy.onnx is ~460 KB: its write fails with EFBIG).
    killed = start("vanp-export", *args, "--out", str(out), kill_at="export.stage:1")
    full = finish(start("vanp-export", *args, "--out", str(fresh), fsize=64 * 1024))
    killed = finish(killed)

    assert_killed(killed, "export.stage:1")
    assert _tree_hash(out) == before  # the old artifact, untouched
    (stage,) = [tmp_path / "artifacts" / n for n in leftovers(tmp_path / "artifacts")]
    assert (stage / "policy.onnx").is_file() and not (stage / "report.json").exists()  # hidden, half-built

    assert full.returncode == EXIT_DISK_FULL, (full.returncode, full.stderr[-3000:])
    errors = [ln for ln in full.stderr.splitlines() if "error:" in ln]
    assert len(errors) == 1 and errors[0].startswith("vanp-export: error: out of disk space"), full.stderr[-3000:]
    assert "Traceback" not in full.stderr
    assert not fresh.exists() and not leftovers(fresh.parent)  # nothing published, the staging dir removed

    rerun = cli("vanp-export", *args, "--out", str(out))
    assert_ok(rerun)
    report = json.loads((out / "report.json").read_text())
    assert report["checks"] and (out / "policy.onnx").is_file()
    assert not (out / "policy.fp16.onnx").exists()  # the old artifact's files went with it (no --fp16 now)
    assert not leftovers(out.parent)  # the dead exporter's staging directory was removed


PUBLISHER = textwrap.dedent("""
    import sys
    from pathlib import Path
    from export.atomic import staged
    out = Path(sys.argv[1])
    with staged(out, fault="export") as tmp:  # what export_artifact's final step does
        (tmp / "policy.onnx").write_bytes(b"new graph")
        (tmp / "report.json").write_text('{"new": true}')
    print("published")
""")


def test_a_kill_between_a_complete_staging_directory_and_its_rename_keeps_the_old_artifact(tmp_path: Path) -> None:
    """``export.before-publish``: the new artifact is complete (fsynced) but not yet swapped in when the
    process dies; ``--out`` still holds the old one, whole. The next publish swaps atomically
    (``renameat2(RENAME_EXCHANGE)``) and removes the dead writer's directory."""
    import signal
    import subprocess

    out = tmp_path / "tiny"
    out.mkdir()
    (out / "policy.onnx").write_bytes(b"old graph")
    (out / "report.json").write_text('{"old": true}')
    env = {"PYTHONPATH": str(ROOT), "VANP_FAULT_KILL": "export.before-publish:1"}
    proc = subprocess.run([sys.executable, "-c", PUBLISHER, str(out)], capture_output=True, text=True, env=env,
                          timeout=120, cwd=ROOT)
    assert proc.returncode == -signal.SIGKILL and "SIGKILL at export.before-publish #1" in proc.stderr, proc.stderr
    assert {p.name: p.read_bytes() for p in out.iterdir()} == {"policy.onnx": b"old graph", "report.json": b'{"old": true}'}
    assert len(leftovers(tmp_path)) == 1
    proc = subprocess.run([sys.executable, "-c", PUBLISHER, str(out)], capture_output=True, text=True,
                          env={"PYTHONPATH": str(ROOT)}, timeout=120, cwd=ROOT)
    assert proc.returncode == 0 and "published" in proc.stdout, proc.stderr
    assert {p.name: p.read_bytes() for p in out.iterdir()} == {"policy.onnx": b"new graph", "report.json": b'{"new": true}'}
    assert not leftovers(tmp_path)
