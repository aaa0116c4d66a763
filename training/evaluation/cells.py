"""Cells: the unit of an experiment grid. A cell is a config that becomes a metrics JSON, run at most once.

A :class:`Cell` names a ``kind`` (which executor runs it), a JSON ``config`` (everything that fixes its
result) and the cells it reads (``deps``). :class:`CellRunner` keeps every cell in ``<root>/cells/<name>/``:

- ``result.json`` (written atomically, last) marks a **finished** cell: it is never run again; its
  metrics are read back. A finished cell whose config has changed is refused (name it differently).
- ``started.json`` without ``result.json`` marks an **interrupted** cell: it is run again, with
  ``resume=True`` so executors that can continue (pretext, downstream: exact resume) do so.
- A directory with neither, or with a ``started.json`` of another config, is wiped and run fresh.

Executors are plain functions ``(cell, cell_dir, runner, resume) -> metrics dict``; a protocol (e.g.
:mod:`training.evaluation.protocol`) registers them by kind, and a test can swap one (tiny data instead
of the rendered world). Wall and CPU time of every cell are recorded in its ``result.json``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from export.atomic import atomic_write_json
from training.errors import UserError

log = logging.getLogger(__name__)

RESULT = "result.json"
STARTED = "started.json"


@dataclass(frozen=True)
class Cell:
    """One unit of work: ``kind`` + JSON ``config`` (+ the names of the cells it reads)."""

    name: str  # unique within a runner; the directory name
    kind: str  # which executor runs it
    config: dict[str, Any] = field(default_factory=dict)
    deps: tuple[str, ...] = ()

    @property
    def digest(self) -> str:
        """sha256 (16 hex) of kind + config + deps: what identifies the result."""
        blob = json.dumps({"kind": self.kind, "config": self.config, "deps": list(self.deps)}, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


Executor = Callable[[Cell, Path, "CellRunner", bool], dict[str, Any]]


class CellRunner:
    """Runs cells under ``root`` with the registered executors; finished cells are read back, never rerun."""

    def __init__(self, root: Path | str, executors: dict[str, Executor]) -> None:
        self.root = Path(root)
        self.executors = dict(executors)
        self.cells: dict[str, Cell] = {}
        self.ran: list[str] = []  # cells executed by this runner (not read back)

    def dir(self, name: str) -> Path:
        """``<root>/cells/<name>``."""
        return self.root / "cells" / name

    def result(self, name: str) -> dict[str, Any] | None:
        """The finished ``result.json`` of a cell, or None."""
        p = self.dir(name) / RESULT
        return json.loads(p.read_text()) if p.is_file() else None

    def run(self, cell: Cell) -> dict[str, Any]:
        """Run ``cell`` (its deps must have run) unless it is finished; returns its metrics."""
        if cell.kind not in self.executors:
            raise UserError(f"cell {cell.name}: no executor for kind {cell.kind!r} (have {sorted(self.executors)})")
        for dep in cell.deps:
            if self.result(dep) is None:
                raise UserError(f"cell {cell.name} needs cell {dep}, which has not finished")
        self.cells[cell.name] = cell
        d = self.dir(cell.name)
        done = self.result(cell.name)
        if done is not None:
            if done.get("digest") != cell.digest:
                raise UserError(
                    f"cell {cell.name} in {d} finished with another config (digest {done.get('digest')} vs "
                    f"{cell.digest}); use a new --out or remove that cell's directory"
                )
            log.info("cell %s: finished earlier, not rerun", cell.name)
            return done["metrics"]
        started = d / STARTED
        resume = started.is_file() and json.loads(started.read_text()).get("digest") == cell.digest
        if not resume and d.exists():
            shutil.rmtree(d)  # leftovers of another config: start clean
        d.mkdir(parents=True, exist_ok=True)
        if not resume:
            atomic_write_json(started, {"digest": cell.digest, "kind": cell.kind, "config": cell.config,
                                        "deps": list(cell.deps), "started": _now()})  # fmt: skip
        log.info("cell %s (%s): %s", cell.name, cell.kind, "resuming an interrupted run" if resume else "running")
        t0, c0 = time.perf_counter(), time.process_time()
        metrics = self.executors[cell.kind](cell, d, self, resume)
        rec = {
            "digest": cell.digest, "kind": cell.kind, "config": cell.config, "deps": list(cell.deps),
            "metrics": metrics, "wall_s": round(time.perf_counter() - t0, 2),
            "cpu_s": round(time.process_time() - c0, 2), "resumed": resume, "finished": _now(),
        }  # fmt: skip
        atomic_write_json(d / RESULT, rec)
        self.ran.append(cell.name)
        log.info("cell %s: done in %.0f s", cell.name, rec["wall_s"])
        return metrics


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
