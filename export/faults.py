"""Fault-injection points for the reliability drills: a process SIGKILLs itself at a named point.

Off unless the environment variable ``VANP_FAULT_KILL`` is set (a test sets it for a child process), e.g.
``VANP_FAULT_KILL=pretext.step:7`` kills the process at ``pretext.step`` after optimizer step 7 (and the
checkpoint that step may write), ``checkpoint.partial:4`` inside the 4th checkpoint write of the process. Several points: comma-separated. A SIGKILL is
the real thing (no ``finally``, no atexit, no flush of unwritten buffers); the drills then check what is
on disk and that ``--resume`` / a rerun works. Stdlib only (it sits beside :mod:`export.atomic`, whose
writes are drill points, and is used by training and export alike). Before dying the process writes one line to stderr,
``vanp fault drill: SIGKILL at <point> #<n>``, so the test knows the kill came from the intended point.

Points (``docs/reliability.md`` lists the drills that use them):

- ``pretext.step`` / ``downstream.step``: after each optimizer step (and its checkpoint, if any); the count
  is the run's optimizer step, also in a resumed process;
- ``checkpoint.partial`` / ``checkpoint.before-rename``: inside a checkpoint write (the temporary file
  cut to half its size / complete but not renamed), see :func:`export.atomic.atomic_write_with`;
- ``export.stage``: after stage 1 (policy.onnx) / 2 (streaming pair) of ``vanp-export``, in its staging directory;
- ``export.before-publish``: the ONNX artifact is complete in its staging directory, not yet in place;
- ``synth.trajectory``: after each trajectory ``vanp-data synth`` wrote (before the manifest);
- ``synth.before-publish``: the dataset is complete in its staging directory, not yet renamed to ``--out``.
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Callable

ENV = "VANP_FAULT_KILL"
_hits: dict[str, int] = {}


def _targets() -> dict[str, int]:
    spec = os.environ.get(ENV, "").strip()
    out: dict[str, int] = {}
    for part in filter(None, (p.strip() for p in spec.split(","))):
        name, _, n = part.partition(":")
        out[name] = int(n) if n else 1
    return out


def point(name: str, before_kill: Callable[[], None] | None = None, index: int | None = None) -> None:
    """Pass the drill point ``name``; SIGKILL this process if ``VANP_FAULT_KILL`` asks for this hit.

    ``index``: the point's own count (the optimizer step of ``pretext.step``), so ``pretext.step:7`` means
    step 7 even in a resumed process; without it, the n-th time this process passes the point.
    """
    if ENV not in os.environ:
        return
    want = _targets().get(name)
    if want is None:
        return
    _hits[name] = _hits.get(name, 0) + 1
    if (index if index is not None else _hits[name]) != want:
        return
    if before_kill is not None:
        before_kill()
    sys.stdout.flush()
    sys.stderr.write(f"vanp fault drill: SIGKILL at {name} #{want}\n")
    sys.stderr.flush()
    os.kill(os.getpid(), signal.SIGKILL)
