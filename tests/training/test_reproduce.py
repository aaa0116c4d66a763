"""`vanp-eval reproduce` on a toy config: both tables filled, finished cells read back, an interrupted cell rerun."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.synthetic import make_dataset
from training.cli import evaluate as eval_cli
from training.errors import ConfigError
from training.evaluation.cells import Cell, CellRunner
from training.evaluation.protocol import QUICK, resplit
from training.evaluation.reproduce import (
    EXECUTORS,
    NO_WEIGHTS,
    ReproduceConfig,
    Stage,
    Table1,
    Table2,
    WorldSizes,
    load_reproduce_config,
    reproduce_cells,
    run_reproduce,
)


def _tiny_world(cell: Cell, d: Path, runner: CellRunner, resume: bool) -> dict:
    c = cell.config
    data = make_dataset(d / "data", n_traj=c["worlds"], length=c["ticks"], seed=c["seed"] % 97)
    return {"data": str(data), **resplit(data, c["val_worlds"], test=bool(c.get("test")))}


TOY = ReproduceConfig(
    world=WorldSizes(train_worlds=3, val_worlds=1, test_worlds=2, ticks=34, test_ticks=34),
    pretext=Stage("pretext-cpu.yaml", (*QUICK.pretext, "run.max_steps=2")),
    downstream=Stage("downstream-cpu.yaml", (*QUICK.downstream, "optim.epochs=1")),
    table1=Table1(encoders=("random", "imagenet", "vanp"), frames=("multi",), modes=("frozen", "finetune")),
    table2=Table2(lam=(0.7, 1.0), goal_in=False, no_augment=False, barlowtwins=False),
    explain_windows=4, n_boot=100,
)  # fmt: skip


def test_toy_grid_fills_both_tables_resumes_and_reruns_an_interrupted_cell(tmp_path: Path) -> None:
    boom = {"armed": True}

    def ds_then_die(cell: Cell, d: Path, runner: CellRunner, resume: bool) -> dict:
        if cell.name == "t2-lam1-s0" and boom["armed"]:
            (d / "half-written").write_text("x")
            raise KeyboardInterrupt  # killed mid-cell
        return EXECUTORS["ds"](cell, d, runner, resume)

    ex = {**EXECUTORS, "world": _tiny_world, "ds": ds_then_die}
    with pytest.raises(KeyboardInterrupt):
        run_reproduce(tmp_path, TOY, executors=ex)
    boom["armed"] = False
    rep = run_reproduce(tmp_path, TOY, executors=ex)
    assert rep["ran_now"][0] == "t2-lam1-s0"  # the interrupted cell is rerun, the finished ones are not
    assert "t1-vanp-multi-frozen-s0" not in rep["ran_now"] and "pre-vanp-s0" not in rep["ran_now"]
    started = json.loads((tmp_path / "cells" / "t2-lam1-s0" / "result.json").read_text())
    assert started["resumed"] is True
    t1, t2 = rep["table1"], rep["table2"]
    assert t1["t1-imagenet-multi-frozen"]["status"] == NO_WEIGHTS
    assert t1["t1-imagenet-multi-finetune"]["status"] == NO_WEIGHTS
    for e in (*(t1[f"t1-{a}-multi-{m}"] for a in ("random", "vanp") for m in ("frozen", "finetune")), *t2.values()):
        assert e["status"] == "done" and e["seeds"] == 1
        for h in ("3s", "5s"):
            m = e[f"mse_{h}"]
            assert m["lower"] <= m["mean"] <= m["upper"] and m["n"] > 0
        assert all(c["wall_s"] >= 0 and c["epochs"] == 1 for c in e["cells"].values())
    # λ = 0.7 is the config's own λ: Table 2's row reads the same pretext run as Table 1's VANP.
    assert t2["t2-lam0p7"]["pretext_variant"] == "vanp" and set(t2["t2-lam0p7"]["pretext"]) == {"pre-vanp-s0"}
    md = (tmp_path / "tables.md").read_text()
    assert "**Table 1**" in md and "**Table 2**" in md and NO_WEIGHTS in md and "| VANP | multi |" in md
    assert "Goal (λ = 1)" in md and "not run" not in md
    assert (tmp_path / "cells" / "explain-s0" / "explain.png").is_file()
    # Everything finished: a third call runs nothing and gives the same tables.
    again = run_reproduce(tmp_path, TOY, executors=ex)
    assert again["ran_now"] == [] and again["table2"] == rep["table2"]


def test_every_paper_cell_is_planned_and_configs_load() -> None:
    cfg = load_reproduce_config("reproduce-cpu")
    cells, na = reproduce_cells(cfg)
    names = {c.name for c in cells}
    t1 = {f"t1-{e}-{f}-{m}-s0" for e in ("random", "vanp") for f in ("single", "multi") for m in ("frozen", "finetune")}
    assert t1 <= names and len(na) == 4 and all(v == NO_WEIGHTS for v in na.values())
    assert {"t2-lam0-s0", "t2-lam0p3-s0", "t2-lam0p7-s0", "t2-lam1-s0", "t2-goalin-s0", "t2-noaug-s0",
            "t2-barlowtwins-s0", "score-s0", "explain-s0"} <= names  # fmt: skip
    assert len([c for c in cells if c.kind == "pretext"]) == 7  # λ = 0.7 shares the VANP run
    goalin = next(c for c in cells if c.name == "pre-goalin-s0")
    assert "model.goal_mode=in" in goalin.config["overrides"] and "loss.lam=0" in goalin.config["overrides"]
    for name in ("reproduce-paper", "reproduce-paper-smoke", "reproduce-paper-smoke-cpu"):
        p = load_reproduce_config(name)
        assert p.pretext.config == "pretext-paper.yaml"
    with pytest.raises(ConfigError, match="table1.encoders"):
        Table1(encoders=("resnet",))


def test_reproduce_cli_unknown_only_cell_exits_2(tmp_path: Path, capsys) -> None:
    rc = eval_cli(["reproduce", "--config", "reproduce-cpu", "--out", str(tmp_path), "--only", "nope"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--only" in err and len(err.splitlines()) == 1
