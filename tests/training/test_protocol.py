"""Cells (finished never rerun, interrupted rerun with resume) and the claim protocol end to end on tiny data."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest

from tests.synthetic import make_dataset
from training.cli import evaluate as eval_cli
from training.errors import UserError
from training.evaluation.cells import Cell, CellRunner
from training.evaluation.protocol import (
    ARMS,
    EXECUTORS,
    QUICK,
    claim_cells,
    claim_markdown,
    resplit,
    run_claim,
)


def test_finished_cells_never_rerun_and_interrupted_ones_resume(tmp_path: Path) -> None:
    calls: list[tuple[str, bool]] = []
    boom = {"on": True}

    def work(cell: Cell, d: Path, runner: CellRunner, resume: bool) -> dict:
        calls.append((cell.name, resume))
        (d / "partial").write_text("x")
        if cell.name == "b" and boom["on"]:
            raise KeyboardInterrupt  # killed mid-cell
        return {"value": cell.config["x"] * 2}

    runner = CellRunner(tmp_path, {"k": work})
    a, b = Cell("a", "k", {"x": 1}), Cell("b", "k", {"x": 2}, ("a",))
    assert runner.run(a) == {"value": 2}
    with pytest.raises(KeyboardInterrupt):
        runner.run(b)
    boom["on"] = False
    runner2 = CellRunner(tmp_path, {"k": work})
    assert runner2.run(a) == {"value": 2} and runner2.run(b) == {"value": 4}
    assert calls == [("a", False), ("b", False), ("b", True)]  # a not rerun; b rerun as a resume
    assert runner2.ran == ["b"]
    with pytest.raises(UserError, match="another config"):
        runner2.run(Cell("a", "k", {"x": 5}))
    with pytest.raises(UserError, match="has not finished"):
        runner2.run(Cell("c", "k", {"x": 1}, ("missing",)))


def test_cells_of_the_protocol_pair_each_seed_with_its_own_pretext() -> None:
    cells = {c.name: c for c in claim_cells(QUICK, seeds=(0,))}
    assert {f"ds-s0-{a}" for a in ARMS} <= set(cells)
    assert all(cells[f"ds-s0-{a}"].deps == ("world-train", "pretext-s0") for a in ARMS)
    assert all(cells[f"ds-s0-{a}"].config["seed"] == 0 for a in ARMS)
    with pytest.raises(UserError, match="test_worlds must be >= 40"):
        type(QUICK)(test_worlds=39)


def _tiny_world(cell: Cell, d: Path, runner: CellRunner, resume: bool) -> dict:
    c = cell.config
    data = make_dataset(d / "data", n_traj=c["worlds"], length=c["ticks"], seed=c["seed"] % 97)
    return {"data": str(data), **resplit(data, c["val_worlds"], test=bool(c.get("test")))}


def test_quick_claim_end_to_end_and_rerun_reads_back(tmp_path: Path) -> None:
    ex = {**EXECUTORS, "world": _tiny_world}
    rep = run_claim(tmp_path, QUICK, executors=ex)
    assert rep["seeds_scored"] == [0] and rep["test_worlds"] == QUICK.test_worlds
    assert set(rep["reductions"]) >= {"5s/random-frozen", "5s/goal-only", "5s/random-frozen-history"}
    r = rep["reductions"]["5s/random-frozen"]
    assert r["lower"] <= r["point"] <= r["upper"]
    assert isinstance(rep["verdict"]["holds"], bool) and len(rep["verdict"]["checks"]) == 2
    md = (tmp_path / "claim.md").read_text()
    assert md.startswith("Seeds scored: [0]")
    # The pretext monitors, first -> last validation, with the correlations a run of this code logs; a report of a
    # run from before them shows "–" in their columns instead of failing.
    row = next(line for line in md.splitlines() if line.startswith("| 0 |") and "→" in line)
    assert row.count("→") == 5 and "–" not in row
    old = copy.deepcopy(rep)
    for end in ("first", "last"):
        for key in ("val/corr/goal", "val/corr/action"):
            old["per_seed"]["0"][f"pretext_val_{end}"].pop(key)
    old_row = next(line for line in claim_markdown(old).splitlines() if line.startswith("| 0 |") and "→" in line)
    assert old_row.count("→") == 3 and old_row.count("–") == 2
    assert rep["per_seed"]["0"]["pretext_stop"]["reason"].startswith(("step_budget", "val_std", "plateau"))
    # Second call: every cell is finished, nothing runs again; a removed score is the only rerun.
    again = run_claim(tmp_path, QUICK, executors=ex)
    assert again["ran_now"] == []
    (tmp_path / "cells" / "score-s0" / "result.json").unlink()
    third = run_claim(tmp_path, QUICK, executors=ex)
    assert third["ran_now"] == ["score-s0"]
    assert third["reductions"]["5s/goal-only"] == again["reductions"]["5s/goal-only"]


def test_claim_cli_bad_seed_exits_2(tmp_path: Path, capsys) -> None:
    rc = eval_cli(["claim", "--out", str(tmp_path), "--preset", "quick", "--seeds", "7"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--seeds" in err and len(err.splitlines()) == 1
    rc = eval_cli(["claim", "--out", str(tmp_path), "--preset", "quick", "--seeds", "a"])
    assert rc == 2
