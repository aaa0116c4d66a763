"""The paper's tables from one config: Table 1 (encoders × frames × training mode) and Table 2 (pretext ablations).

Built on the cell library (:mod:`training.evaluation.cells`: a finished cell is never rerun, an
interrupted one is rerun with resume) and the executors of the learning-claim protocol
(:mod:`training.evaluation.protocol`: ``world``, ``pretext``, ``score``). Cells, for each seed k:

- ``world-train`` / ``world-test``: the built-in world (test worlds from another dataset seed, rendered
  with per-pixel segmentation for the attention table);
- ``pre-<variant>-s<k>``: one pretext run per distinct pretext variant: ``vanp`` (the config as given),
  ``lam<λ>`` for Table 2's λ values, ``goalin`` (GoalIn: goal image as an input token, λ = 0),
  ``noaug`` (augmentations off), ``barlowtwins`` (the BarlowTwins objective);
- ``t1-<encoder>-<frames>-<mode>-s<k>``: Table 1's downstream runs: random (the architecture at VANP's
  initialization), imagenet (only when ``imagenet_weights`` names a local file; else the cell reads
  "n/a: no weights"), vanp; single / multi frame; frozen / fine-tuned;
- ``t2-<variant>-s<k>``: Table 2's rows: a frozen multi-frame policy on each variant's encoder;
- ``score-s<k>``: every downstream run on every test window (per-window 3 s / 5 s position errors);
- ``explain-s<k>``: Grad-CAM + measured attention of the frozen multi-frame Random / VANP policies.

:func:`tables` turns the finished cells into both tables (mean position MSE at 3 s / 5 s with a
world-clustered 95 % bootstrap CI, seeds, windows, worlds, epochs, steps and wall time per cell).
"""

from __future__ import annotations

import json
import logging
import os
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from export.atomic import atomic_write_bytes, atomic_write_json
from training.errors import ConfigError, UserError
from training.evaluation.cells import Cell, CellRunner
from training.evaluation.protocol import CONFIGS, TEST_SEED_OFFSET
from training.evaluation.protocol import EXECUTORS as PROTOCOL_EXECUTORS

log = logging.getLogger(__name__)

NO_WEIGHTS = "n/a: no weights"
ENCODERS = ("random", "imagenet", "vanp")
FRAMES = ("single", "multi")
MODES = ("frozen", "finetune")


@dataclass
class WorldSizes:
    """The built-in world: how many worlds of how many 4 Hz ticks."""

    train_worlds: int = 32
    val_worlds: int = 6
    test_worlds: int = 40
    ticks: int = 80
    test_ticks: int = 50
    data_seed: int = 1  # train/val worlds; the test worlds use data_seed + 1000


@dataclass
class Stage:
    """A training config (a packaged name under training/configs/ or a path) plus dotted overrides."""

    config: str = "pretext-cpu.yaml"
    overrides: tuple[str, ...] = ()


@dataclass
class Table1:
    """Which rows / columns of Table 1 to run."""

    encoders: tuple[str, ...] = ENCODERS
    frames: tuple[str, ...] = FRAMES
    modes: tuple[str, ...] = MODES

    def __post_init__(self) -> None:
        for name, vals, allowed in (("encoders", self.encoders, ENCODERS), ("frames", self.frames, FRAMES),
                                    ("modes", self.modes, MODES)):  # fmt: skip
            bad = [v for v in vals if v not in allowed]
            if bad or not vals:
                raise ConfigError(f"table1.{name} must be a non-empty subset of {list(allowed)}, got {list(vals)}")


@dataclass
class Table2:
    """Which pretext ablations to run (each a frozen multi-frame downstream row)."""

    lam: tuple[float, ...] = (0.0, 0.3, 0.7, 1.0)  # λ (goal-image weight); 0 = Actions only, 1 = Goal only
    goal_in: bool = True  # Actions+GoalIn (the goal image as an input token; λ = 0)
    no_augment: bool = True  # the default VANP (goal out) without augmentations
    barlowtwins: bool = True  # the default VANP with BarlowTwins instead of VICReg

    def __post_init__(self) -> None:
        if any(not 0.0 <= v <= 1.0 for v in self.lam):
            raise ConfigError(f"table2.lam values must lie in [0, 1], got {list(self.lam)}")


@dataclass
class ReproduceConfig:
    """Everything ``vanp-eval reproduce`` runs (training/configs/reproduce-*.yaml)."""

    world: WorldSizes = field(default_factory=WorldSizes)
    seeds: tuple[int, ...] = (0,)
    pretext: Stage = field(default_factory=Stage)
    downstream: Stage = field(default_factory=lambda: Stage("downstream-cpu.yaml"))
    # Overrides added to fine-tuned downstream cells only (the paper fine-tunes end-to-end for longer).
    finetune_overrides: tuple[str, ...] = ()
    imagenet_weights: str | None = None  # local torchvision .pth; None = ImageNet cells read "n/a: no weights"
    table1: Table1 = field(default_factory=Table1)
    table2: Table2 = field(default_factory=Table2)
    explain_windows: int = 200  # test windows in the measured-attention table (0 = no explain cell)
    n_boot: int = 2000

    def __post_init__(self) -> None:
        if not self.seeds:
            raise ConfigError("seeds must list at least one seed")
        if self.world.train_worlds < 2 or self.world.val_worlds < 1 or self.world.test_worlds < 1:
            raise ConfigError("world needs >= 2 train worlds, >= 1 val world and >= 1 test world")

    def imagenet_available(self) -> bool:
        """ImageNet cells run only with a local weights file (vanp never downloads)."""
        return bool(self.imagenet_weights) and Path(str(self.imagenet_weights)).expanduser().is_file()


def load_reproduce_config(path: Path | str, overrides: list[str] | None = None) -> ReproduceConfig:
    """A ReproduceConfig from YAML (a packaged name or a path) + dotted overrides."""
    from training.config import load_config

    return load_config(ReproduceConfig, path, overrides or [])


# --------------------------------------------------------------------------------------------
# Cells
# --------------------------------------------------------------------------------------------


def _lam_name(v: float) -> str:
    return f"lam{v:g}".replace(".", "p")


def pretext_variants(cfg: ReproduceConfig) -> dict[str, tuple[str, ...]]:
    """Variant name -> extra pretext overrides. ``vanp`` is the config as given (Table 1's encoder)."""
    t2 = cfg.table2
    out: dict[str, tuple[str, ...]] = {"vanp": ()}
    for v in t2.lam:
        out[_lam_name(v)] = (f"loss.lam={v:g}",)
    if t2.goal_in:
        out["goalin"] = ("model.goal_mode=in", "loss.lam=0")
    if t2.no_augment:
        out["noaug"] = ("augment.enabled=false",)
    if t2.barlowtwins:
        out["barlowtwins"] = ("loss.objective=barlowtwins",)
    return out


def pretext_of(cfg: ReproduceConfig) -> dict[str, str]:
    """Table 2 variant -> the pretext variant it reads: the λ row equal to the config's own λ *is* the ``vanp``
    pretext (one run, not two identical ones)."""
    from training.config import load_config
    from training.pretext.config import PretextConfig

    base = load_config(PretextConfig, CONFIGS / cfg.pretext.config, list(cfg.pretext.overrides)).loss.lam
    return {v: "vanp" if v == _lam_name(base) else v for v in pretext_variants(cfg)}


def table2_rows(cfg: ReproduceConfig) -> list[tuple[str, str]]:
    """(variant, row label) in the paper's order."""
    rows = []
    for v in cfg.table2.lam:
        what = "Actions" if v == 0 else "Goal" if v == 1 else "Actions+GoalOut"
        rows.append((_lam_name(v), f"{what} (λ = {v:g})"))
    if cfg.table2.goal_in:
        rows.append(("goalin", "Actions+GoalIn (λ = 0)"))
    if cfg.table2.no_augment:
        rows.append(("noaug", "VANP without augmentations"))
    if cfg.table2.barlowtwins:
        rows.append(("barlowtwins", "VANP with BarlowTwins (vs VICReg)"))
    return rows


def t1_name(enc: str, frames: str, mode: str, k: int) -> str:
    return f"t1-{enc}-{frames}-{mode}-s{k}"


def reproduce_cells(cfg: ReproduceConfig) -> tuple[list[Cell], dict[str, str]]:
    """Every cell in a runnable order, and the cells that cannot run (name -> reason)."""
    w = cfg.world
    cells = [
        Cell("world-train", "world", {"worlds": w.train_worlds + w.val_worlds, "val_worlds": w.val_worlds,
                                      "ticks": w.ticks, "seed": w.data_seed, "options": []}),
        Cell("world-test", "world", {"worlds": w.test_worlds, "val_worlds": 0, "ticks": w.test_ticks,
                                     "seed": w.data_seed + TEST_SEED_OFFSET,
                                     "options": [["save_segmentation", True]], "test": True}),
    ]  # fmt: skip
    na: dict[str, str] = {}
    variants = pretext_variants(cfg)
    ds_base = {"config": cfg.downstream.config, "overrides": list(cfg.downstream.overrides)}
    alias = pretext_of(cfg)
    for k in cfg.seeds:
        # Only the pretext variants some downstream row reads.
        needed = {"vanp"} if {"random", "vanp"} & set(cfg.table1.encoders) else set()
        needed |= {alias[v] for v, _ in table2_rows(cfg)}
        for v, extra in variants.items():
            if v in needed:
                cells.append(Cell(f"pre-{v}-s{k}", "pretext", {"config": cfg.pretext.config, "seed": k,
                                  "overrides": [*cfg.pretext.overrides, *extra]}, ("world-train",)))  # fmt: skip
        arms: list[str] = []
        for enc in cfg.table1.encoders:
            for frames in cfg.table1.frames:
                for mode in cfg.table1.modes:
                    name = t1_name(enc, frames, mode, k)
                    if enc == "imagenet" and not cfg.imagenet_available():
                        na[name] = NO_WEIGHTS
                        continue
                    over = list(cfg.finetune_overrides) if mode == "finetune" else []
                    c = {**ds_base, "encoder": enc, "frames": frames, "mode": mode, "seed": k, "extra": over}
                    if enc == "imagenet":
                        c["imagenet_weights"] = str(cfg.imagenet_weights)
                    deps = ("world-train",) if enc == "imagenet" else ("world-train", f"pre-vanp-s{k}")
                    cells.append(Cell(name, "ds", c, deps))
                    arms.append(name)
        for v, _ in table2_rows(cfg):
            name = f"t2-{v}-s{k}"
            c = {**ds_base, "encoder": "vanp", "frames": "multi", "mode": "frozen", "seed": k, "extra": []}
            cells.append(Cell(name, "ds", c, ("world-train", f"pre-{alias[v]}-s{k}")))
            arms.append(name)
        cells.append(Cell(f"score-s{k}", "score", {"seed": k, "arms": arms}, ("world-test", *arms)))
        pair = {e: t1_name(e, "multi", "frozen", k) for e in ("random", "imagenet", "vanp")}
        pair = {e: n for e, n in pair.items() if n in arms}
        if cfg.explain_windows > 0 and pair:
            cells.append(Cell(f"explain-s{k}", "explain", {"windows": cfg.explain_windows, "n_boot": cfg.n_boot,
                                                            "encoders": list(pair)}, ("world-test", *pair.values())))  # fmt: skip
    return cells, na


def _ds(cell: Cell, d: Path, runner: CellRunner, resume: bool) -> dict[str, Any]:
    """One downstream run: init from the cell's encoder, its frames and training mode."""
    from training.config import load_config
    from training.downstream.config import DownstreamConfig
    from training.downstream.loop import RESUME_FILE, train_downstream

    c = cell.config
    data = runner.result("world-train")["metrics"]["data"]  # type: ignore[index]
    if c["encoder"] == "imagenet":
        init = ["model.init=imagenet", f"model.encoder.imagenet_weights={c['imagenet_weights']}"]
    else:
        ck = Path(runner.result(cell.deps[1])["metrics"]["run"]) / "checkpoints"  # type: ignore[index]
        # random: the same architecture at VANP's initialization (the pretext run's encoder before training).
        init = [f"model.init=vanp:{ck / ('encoder-init.safetensors' if c['encoder'] == 'random' else 'encoder.safetensors')}"]
    resumable = resume and (d / "run" / "checkpoints" / RESUME_FILE).is_file()
    over = [f"data.root={data}", f"run.runs_dir={d}", "run.name=run", f"run.seed={c['seed']}", "run.progress=false",
            f"model.mode={c['mode']}", f"model.frames={c['frames']}", *c["overrides"], *c["extra"], *init,
            f"run.resume={str(resumable).lower()}"]  # fmt: skip
    cfg = load_config(DownstreamConfig, CONFIGS / c["config"], over)
    run = train_downstream(cfg)
    m = json.loads((run / "metrics.json").read_text())
    return {"checkpoint": str(run / "checkpoints" / "policy.safetensors"), "val": m.get("val"),
            "best_epoch": m.get("best_epoch"), "epochs": m.get("epochs", cfg.optim.epochs), "windows": m.get("windows"),
            "parameters": m.get("parameters")}  # fmt: skip


def _explain(cell: Cell, d: Path, runner: CellRunner, resume: bool) -> dict[str, Any]:
    """Grad-CAM pictures + measured attention of the frozen multi-frame policies on the test worlds."""
    from training.evaluation.explain_cli import explain_checkpoints

    data = runner.result("world-test")["metrics"]["data"]  # type: ignore[index]
    ckpts = {e: runner.result(dep)["metrics"]["checkpoint"]  # type: ignore[index]
             for e, dep in zip(cell.config["encoders"], cell.deps[1:], strict=True)}  # fmt: skip
    rep = explain_checkpoints(ckpts, data, d, "test", cell.config["windows"], 4, cell.config["n_boot"])
    return {"attention": str(d / "attention.json"), "figure": rep["figure"],
            "markdown": str(d / "attention.md") if rep["attention"] else None, "not_available": rep["not_available"]}  # fmt: skip


EXECUTORS = {"world": PROTOCOL_EXECUTORS["world"], "pretext": PROTOCOL_EXECUTORS["pretext"], "ds": _ds,
             "score": PROTOCOL_EXECUTORS["score"], "explain": _explain}  # fmt: skip


# --------------------------------------------------------------------------------------------
# Running and the tables
# --------------------------------------------------------------------------------------------


def run_reproduce(root: Path | str, cfg: ReproduceConfig, executors: dict[str, Any] | None = None,
                  only: str | None = None) -> dict[str, Any]:
    """Run (or read back) every cell, then write ``tables.json`` / ``tables.md``; ``only`` = run just that cell
    and the cells it needs (e.g. to time one)."""
    from training.config import to_dict

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    plan = root / "reproduce.json"
    spec = json.loads(json.dumps(to_dict(cfg)))
    if plan.is_file() and json.loads(plan.read_text()).get("config") != spec:
        raise UserError(f"{root} holds a reproduction with another config; use another --out")
    atomic_write_json(plan, {"config": spec})
    runner = CellRunner(root, executors or EXECUTORS)
    cells, na = reproduce_cells(cfg)
    names = [c.name for c in cells]
    if only is not None and only not in names:
        raise UserError(f"--only {only!r} is not a cell of this config (cells: {', '.join(names)})")
    wanted = set(names)
    if only is not None:  # that cell and, transitively, the cells it reads
        by_name, wanted, todo = {c.name: c for c in cells}, set(), [only]
        while todo:
            n = todo.pop()
            if n not in wanted:
                wanted.add(n)
                todo += list(by_name[n].deps)
    t0 = time.perf_counter()
    for cell in cells:
        if cell.name in wanted:
            runner.run(cell)
    rep = tables(root, cfg)
    rep["ran_now"] = runner.ran
    rep["run_wall_s"] = round(time.perf_counter() - t0, 1)
    atomic_write_json(root / "tables.json", rep)
    atomic_write_bytes(root / "tables.md", tables_markdown(rep).encode())
    return rep


def _cell_info(runner: CellRunner, name: str) -> dict[str, Any] | None:
    r = runner.result(name)
    if r is None:
        return None
    m = r["metrics"]
    return {"wall_s": r["wall_s"], "best_epoch": m.get("best_epoch"), "epochs": m.get("epochs"),
            "windows": m.get("windows"), "parameters": m.get("parameters")}  # fmt: skip


def tables(root: Path | str, cfg: ReproduceConfig) -> dict[str, Any]:
    """Both tables from whatever cells have finished (unfinished cells read "not run")."""
    from training.evaluation.explain import clustered_mean_ci

    runner = CellRunner(root, {})
    _, na = reproduce_cells(cfg)
    errs: dict[str, dict[str, list[np.ndarray]]] = {}
    groups: np.ndarray | None = None
    for k in cfg.seeds:
        res = runner.result(f"score-s{k}")
        if res is None:
            continue
        with np.load(res["metrics"]["errors"], allow_pickle=False) as z:
            groups = z["groups"]
            for arm in res["config"]["arms"]:
                base = arm.rsplit("-s", 1)[0]
                for h in ("3s", "5s"):
                    errs.setdefault(base, {}).setdefault(h, []).append(z[f"{arm}/{h}"])

    def entry(base: str, pretext: str | None) -> dict[str, Any]:
        first = f"{base}-s{cfg.seeds[0]}"
        if first in na:
            return {"status": na[first]}
        if base not in errs or groups is None:
            return {"status": "not run"}
        out: dict[str, Any] = {"status": "done", "seeds": len(errs[base]["5s"])}
        for h in ("3s", "5s"):
            e = np.mean(np.stack(errs[base][h]), axis=0)  # (N,) averaged over seeds
            out[f"mse_{h}"] = clustered_mean_ci(e, groups, cfg.n_boot)
        out["cells"] = {f"{base}-s{k}": _cell_info(runner, f"{base}-s{k}") for k in cfg.seeds}
        if pretext:
            out["pretext"] = {}
            for k in cfg.seeds:
                p = runner.result(f"pre-{pretext}-s{k}")
                if p is not None:
                    out["pretext"][f"pre-{pretext}-s{k}"] = {"wall_s": p["wall_s"], "steps": p["metrics"]["steps"],
                                                             "stop": p["metrics"]["stop"].get("reason"),
                                                             "epoch": p["metrics"]["stop"].get("epoch")}  # fmt: skip
        return out

    t1 = {}
    for enc in cfg.table1.encoders:
        for frames in cfg.table1.frames:
            for mode in cfg.table1.modes:
                base = t1_name(enc, frames, mode, 0).rsplit("-s", 1)[0]
                t1[base] = {"encoder": enc, "frames": frames, "mode": mode,
                            # random is pre-vanp's encoder *before* training: no pretext cost or stop to report
                            **entry(base, "vanp" if enc == "vanp" else None)}  # fmt: skip
    t2 = {}
    alias = pretext_of(cfg)
    for v, label in table2_rows(cfg):
        t2[f"t2-{v}"] = {"variant": v, "label": label, "pretext_variant": alias[v], **entry(f"t2-{v}", alias[v])}
    attention = {}
    for k in cfg.seeds:
        r = runner.result(f"explain-s{k}")
        if r is not None:
            attention[str(k)] = r["metrics"]
    sizes = {}
    for w in ("world-train", "world-test"):
        r = runner.result(w)
        if r is not None:
            sizes[w] = {k: r["metrics"][k] for k in ("train", "val", "test")} | {"wall_s": r["wall_s"]}
    if groups is not None:
        sizes["test_windows"] = int(len(groups))
        sizes["test_worlds"] = int(len(np.unique(groups)))
    return {"config": json.loads(json.dumps(asdict(cfg), default=str)), "seeds": list(cfg.seeds), "table1": t1,
            "table2": t2, "attention": attention, "sizes": sizes,
            "host": {"cpus": os.cpu_count(), "python": platform.python_version(), "load_avg": os.getloadavg()}}  # fmt: skip


def _fmt(e: dict[str, Any], h: str) -> str:
    if e.get("status") != "done":
        return e.get("status", "not run")
    m = e[f"mse_{h}"]
    return f"{m['mean']:.3f} [{m['lower']:.3f}, {m['upper']:.3f}]"


def _wall(e: dict[str, Any]) -> str:
    if e.get("status") != "done":
        return "–"
    ds = sum(c["wall_s"] for c in e["cells"].values() if c)
    pre = sum(p["wall_s"] for p in e.get("pretext", {}).values())
    return f"{ds:.0f}" + (f" (+{pre:.0f} pretext)" if pre else "")


def _epochs(e: dict[str, Any]) -> str:
    if e.get("status") != "done":
        return "–"
    c = next((c for c in e["cells"].values() if c), None)
    ds = f"{c.get('best_epoch')}/{c.get('epochs')}" if c else "?"
    pre = ", ".join(f"{p['steps']} steps ({p['stop']})" for p in e.get("pretext", {}).values())
    return f"{ds}" + (f"; pretext {pre}" if pre else "")


def tables_markdown(rep: dict[str, Any]) -> str:
    """Both tables in the paper's layout (rows: models; columns: frozen / fine-tuned × 3 s / 5 s)."""
    s = rep["sizes"]
    lines = [
        f"Seeds: {rep['seeds']}. Test: {s.get('test_windows', '?')} windows from {s.get('test_worlds', '?')} held-out "
        f"worlds; train/val worlds: {s.get('world-train', {}).get('train', '?')}/{s.get('world-train', {}).get('val', '?')} "
        "trajectories. Position MSE (m²) of the predicted 20-step trajectory at 3 s and 5 s, mean over test "
        "windows [95 % CI, bootstrap resampling worlds].",
        "",
        "**Table 1** (downstream epochs: best/budget; wall time in s per cell, 2-core CPU unless stated)",
        "",
        "| encoder | frames | frozen 3 s | frozen 5 s | fine-tuned 3 s | fine-tuned 5 s | epochs (frozen; fine-tuned) | wall s (frozen; fine-tuned) |",
        "|---|---|--:|--:|--:|--:|---|---|",
    ]
    t1 = rep["table1"]
    combos = sorted({(v["encoder"], v["frames"]) for v in t1.values()}, key=lambda x: (
        ("random", "imagenet", "vanp").index(x[0]), ("single", "multi").index(x[1])))  # fmt: skip
    for enc, frames in combos:
        fr = next((v for v in t1.values() if (v["encoder"], v["frames"], v["mode"]) == (enc, frames, "frozen")), {"status": "not in config"})
        ft = next((v for v in t1.values() if (v["encoder"], v["frames"], v["mode"]) == (enc, frames, "finetune")), {"status": "not in config"})
        lines.append(f"| {'Random' if enc == 'random' else 'ImageNet' if enc == 'imagenet' else 'VANP'} | {frames} | "
                     f"{_fmt(fr, '3s')} | {_fmt(fr, '5s')} | {_fmt(ft, '3s')} | {_fmt(ft, '5s')} | "
                     f"{_epochs(fr)}; {_epochs(ft)} | {_wall(fr)}; {_wall(ft)} |")  # fmt: skip
    lines += ["", "**Table 2** (pretext ablations; frozen multi-frame policy on each encoder)", "",
              "| pretext | 3 s | 5 s | epochs | wall s |", "|---|--:|--:|---|---|"]
    for e in rep["table2"].values():
        lines.append(f"| {e['label']} | {_fmt(e, '3s')} | {_fmt(e, '5s')} | {_epochs(e)} | {_wall(e)} |")
    for k, a in rep["attention"].items():
        lines += ["", f"**Measured attention** (seed {k}): `{a.get('markdown') or a.get('attention')}`, picture `{a['figure']}`"]
        if a.get("markdown") and Path(a["markdown"]).is_file():
            lines += ["", Path(a["markdown"]).read_text()]
    return "\n".join(lines) + "\n"
