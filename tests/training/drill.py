"""Helpers of the fault drills: run a real vanp CLI in a child process, SIGKILL it at a named point, compare
weights bit for bit. Shared by tests/training and tests/export (docs/reliability.md lists the drills)."""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file

from export.faults import ENV as FAULT_ENV

BIN = Path(sys.executable).parent  # the venv's console scripts (vanp-train, vanp-data, vanp-export)
ROOT = Path(__file__).resolve().parents[2]


def cli(prog: str, *args: str, kill_at: str | None = None, fsize: int | None = None,
        timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """Run ``prog args`` (one thread, no GUI); ``kill_at``: ``VANP_FAULT_KILL``; ``fsize``: RLIMIT_FSIZE in bytes.

    With ``fsize`` the child ignores SIGXFSZ, so a write past the limit fails with EFBIG like a full disk's
    ENOSPC (an unprivileged test cannot mount a small tmpfs). ``timeout`` only guards against a hang.
    """
    return finish(start(prog, *args, kill_at=kill_at, fsize=fsize), timeout)


def start(prog: str, *args: str, kill_at: str | None = None, fsize: int | None = None) -> subprocess.Popen[str]:
    """:func:`cli` without waiting (two independent runs share the machine's cores); :func:`finish` waits."""
    exe = BIN / prog
    cmd = [str(exe), *args] if exe.is_file() else [sys.executable, "-c", _ENTRY[prog], *args]
    env = {k: v for k, v in os.environ.items() if k != FAULT_ENV}
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MUJOCO_GL="egl",
               PYOPENGL_PLATFORM="egl", PYTHONPATH=str(ROOT))
    if kill_at:
        env[FAULT_ENV] = kill_at

    def limit() -> None:  # in the child, before exec
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # an ignored disposition survives exec
        resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))

    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT,
                            preexec_fn=limit if fsize is not None else None)  # noqa: PLW1509 - no threads started here


def finish(proc: subprocess.Popen[str], timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """Wait for :func:`start`'s child (``timeout``: a deadlock guard only) -> its exit status and output."""
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"{proc.args} did not finish within {timeout} s: {err[-2000:]}") from None
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


_ENTRY = {
    "vanp-train": "import sys; from training.cli import train; sys.exit(train(sys.argv[1:]))",
    "vanp-data": "import sys; from training.cli import data; sys.exit(data(sys.argv[1:]))",
    "vanp-export": "import sys; from export.cli import main; sys.exit(main(sys.argv[1:]))",
}


def assert_killed(proc: subprocess.CompletedProcess[str], point: str) -> None:
    """The child died of SIGKILL at the drill point ``point`` (``name:n``), not of something else."""
    name, _, n = point.partition(":")
    assert proc.returncode == -signal.SIGKILL, (proc.returncode, proc.stderr[-3000:])
    assert f"vanp fault drill: SIGKILL at {name} #{n or 1}" in proc.stderr, proc.stderr[-3000:]


def assert_ok(proc: subprocess.CompletedProcess[str]) -> None:
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-3000:])


def assert_bit_equal(a: Path, b: Path, prefix: str = "") -> int:
    """Every tensor (whose name starts with ``prefix``) of two safetensors files is ``torch.equal``; returns the count."""
    ta, tb = load_file(str(a)), load_file(str(b))
    ka = sorted(k for k in ta if k.startswith(prefix))
    assert ka == sorted(k for k in tb if k.startswith(prefix)) and ka, (a, b)
    diff = [k for k in ka if not torch.equal(ta[k], tb[k])]
    assert not diff, f"{len(diff)} of {len(ka)} tensors differ, e.g. {diff[:3]}"
    return len(ka)


def leftovers(directory: Path) -> list[str]:
    """Hidden temporary files / directories (``.NAME.tmp-*``, ``.NAME.old-*``) in ``directory``."""
    return sorted(p.name for p in directory.iterdir() if p.name.startswith(".") and (".tmp-" in p.name or ".old-" in p.name))
