"""The learning-claim protocol: does VANP pre-training beat a random encoder and goal-only on held-out worlds?

Cells (see :mod:`training.evaluation.cells`; finished cells are never rerun, interrupted ones resume):

1. ``world-train``: the built-in world, ``train_worlds + val_worlds`` runs, split by world into train / val;
   ``world-test``: ``test_worlds`` (>= 40) *other* worlds (another dataset seed), all in ``test``.
2. per pretext seed k: ``pretext-s<k>`` (``training/configs/pretext-cpu.yaml`` + overrides, seed k); it
   also keeps the encoder *before* training (``encoder-init.safetensors``).
3. per seed k, paired with its own pretext: ``ds-s<k>-<arm>`` downstream runs, ``run.seed = k``:
   ``vanp-frozen`` (p_φ from pretext k, frozen; history Transformer from pretext k, trained),
   ``random-frozen`` (the same architecture at VANP's *initialization*: p_φ and Transformer exactly as
   pretext k started), ``goal-only``, and the two rows with the history Transformer frozen too
   (``vanp-frozen-history``, ``random-frozen-history``), which isolate the encoder.
   Every arm's trainable goal MLP and head start from the same seed-k weights.
4. ``score-s<k>``: every arm of seed k on every window of the test worlds: metrics and per-window errors.
5. analysis (not a cell, cheap): world-clustered paired bootstrap of VANP − random and VANP − goal-only
   reductions of the 5 s position MSE over all finished seeds, and the :class:`DecisionRule` verdict.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import shutil
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from export.atomic import atomic_write_bytes, atomic_write_json
from export.contract import cpu_class
from training.errors import UserError
from training.evaluation.bootstrap import DecisionRule, clustered_reduction
from training.evaluation.cells import Cell, CellRunner

log = logging.getLogger(__name__)

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
ARMS = ("vanp-frozen", "random-frozen", "goal-only", "vanp-frozen-history", "random-frozen-history")
MIN_TEST_WORLDS = 40


@dataclass(frozen=True)
class ClaimSizes:
    """Everything that fixes the experiment; chosen before running it, never tuned on its outcome."""

    train_worlds: int = 64
    val_worlds: int = 8
    test_worlds: int = 40
    ticks: int = 100  # 4 Hz steps per train/val world run
    test_ticks: int = 60  # per test world run (35 windows each before curation)
    data_seed: int = 1  # train/val worlds: dataset seed data_seed; test worlds: data_seed + TEST_SEED_OFFSET
    seeds: tuple[int, ...] = (0, 1, 2)
    pretext_config: str = "pretext-cpu.yaml"
    pretext: tuple[str, ...] = (
        "model.encoder.small_width=8",  # pretext-cpu.yaml's CNN at half width (4x fewer conv FLOPs): fits 2 cores
        "optim.epochs=30",
        "run.max_steps=700",  # the step budget (caps the epochs)
        "stop.val_std=0.6",  # stop once the projected history embedding has left collapse ...
        "stop.plateau=0.01",  # ... or the validation loss moved < 1 % over 2 epochs
        "stop.plateau_epochs=2",
    )
    downstream_config: str = "downstream-cpu.yaml"
    downstream: tuple[str, ...] = ("optim.epochs=50",)
    world_options: tuple[tuple[str, Any], ...] = ()  # extra keyword arguments for training.world.synth.synthesize
    min_test_worlds: int = MIN_TEST_WORLDS
    n_boot: int = 10_000
    rule: DecisionRule = field(default_factory=DecisionRule)

    def __post_init__(self) -> None:
        if self.test_worlds < self.min_test_worlds:
            raise UserError(f"test_worlds must be >= {self.min_test_worlds}, got {self.test_worlds}")
        if self.train_worlds < 2 or self.val_worlds < 1 or not self.seeds:
            raise UserError("need >= 2 train worlds, >= 1 val world and >= 1 seed")

    def to_json(self) -> dict[str, Any]:
        """Plain dict."""
        d = asdict(self)
        d["rule"] = asdict(self.rule)
        return d


TEST_SEED_OFFSET = 1000
FULL = ClaimSizes()
# What fits a contended 2-core machine in well under an hour for ONE seed (the partial run in docs/results.md).
REDUCED = replace(
    FULL, train_worlds=32, val_worlds=6, ticks=80, test_worlds=40, test_ticks=50,
    pretext=("model.encoder.small_width=8", "optim.epochs=30", "run.max_steps=150", "stop.val_std=0.6", "stop.plateau=0.01", "stop.plateau_epochs=2"),
    downstream=("optim.epochs=30",),
)  # fmt: skip
QUICK = replace(
    FULL, train_worlds=4, val_worlds=2, ticks=40, test_worlds=3, test_ticks=40, seeds=(0,), min_test_worlds=1,
    pretext=("optim.epochs=1", "optim.batch_size=16", "optim.warmup_epochs=0", "model.encoder.small_width=4",
             "model.encoder.embed_dim=16", "model.encoder.n_layers=1", "model.encoder.n_heads=2",
             "model.encoder.ff_dim=32", "model.action.width=16", "model.action.n_layers=1", "model.action.n_heads=2",
             "model.action.ff_dim=32", "model.projector=[32,32,32]", "augment.blur_kernel=5", "data.curate=false"),
    downstream=("optim.epochs=2", "optim.batch_size=8", "data.curate=false", "model.head_hidden=16",
                "model.goal_dim=8"),
    n_boot=500,
)  # fmt: skip
PRESETS = {"full": FULL, "reduced": REDUCED, "quick": QUICK}


# --------------------------------------------------------------------------------------------
# Cells
# --------------------------------------------------------------------------------------------


def claim_cells(sizes: ClaimSizes, seeds: tuple[int, ...] | None = None) -> list[Cell]:
    """Every cell of the protocol for ``seeds`` (default: all of ``sizes.seeds``), in a runnable order."""
    world = {"worlds": sizes.train_worlds + sizes.val_worlds, "val_worlds": sizes.val_worlds, "ticks": sizes.ticks,
             "seed": sizes.data_seed, "options": [list(o) for o in sizes.world_options]}  # fmt: skip
    test = {"worlds": sizes.test_worlds, "val_worlds": 0, "ticks": sizes.test_ticks,
            "seed": sizes.data_seed + TEST_SEED_OFFSET, "options": [list(o) for o in sizes.world_options], "test": True}  # fmt: skip
    cells = [Cell("world-train", "world", world), Cell("world-test", "world", test)]
    for k in seeds if seeds is not None else sizes.seeds:
        pre = Cell(f"pretext-s{k}", "pretext", {"config": sizes.pretext_config, "overrides": list(sizes.pretext), "seed": k},
                   ("world-train",))  # fmt: skip
        cells.append(pre)
        arms = []
        for arm in ARMS:
            c = Cell(f"ds-s{k}-{arm}", "downstream",
                     {"arm": arm, "config": sizes.downstream_config, "overrides": list(sizes.downstream), "seed": k},
                     ("world-train", pre.name))  # fmt: skip
            cells.append(c)
            arms.append(c.name)
        cells.append(Cell(f"score-s{k}", "score", {"seed": k, "arms": list(ARMS)}, ("world-test", *arms)))
    return cells


def _world(cell: Cell, d: Path, runner: CellRunner, resume: bool) -> dict[str, Any]:
    """Synthesize a world dataset into ``<cell>/data`` and split it by world (train/val, or all test)."""
    from training.world.synth import synthesize

    c = cell.config
    data = d / "data"
    if data.exists():
        shutil.rmtree(data)  # synth is not resumable; it is the cheap stage
    synthesize(data, c["worlds"], c["ticks"], c["seed"], progress=False, **dict(c["options"]))
    return {"data": str(data), **resplit(data, c["val_worlds"], test=bool(c.get("test")))}


def resplit(data: Path, val_worlds: int, test: bool = False) -> dict[str, int]:
    """Rewrite ``splits.json``: every world in test (``test``), or ``val_worlds`` worlds in val and the rest in train."""
    from training.dataset.format import Dataset

    ds = Dataset.open(data)
    groups = sorted({r.group for r in ds.manifest.trajectories})
    order = [groups[i] for i in np.random.default_rng(0).permutation(len(groups))]
    val = set() if test else set(order[:val_worlds])
    split: dict[str, Any] = {"seed": 0, "by": "world", "train": [], "val": [], "test": []}
    for r in sorted(ds.manifest.trajectories, key=lambda r: r.id):
        key = "test" if test else "val" if r.group in val else "train"
        split[key].append(r.id)
    atomic_write_json(Path(data) / "splits.json", split)
    return {k: len(split[k]) for k in ("train", "val", "test")}


def _pretext(cell: Cell, d: Path, runner: CellRunner, resume: bool) -> dict[str, Any]:
    from training.config import load_config
    from training.pretext.config import PretextConfig
    from training.pretext.loop import train_pretext

    c = cell.config
    data = runner.result("world-train")["metrics"]["data"]  # type: ignore[index]
    last = d / "run" / "checkpoints" / "last.safetensors"
    over = [f"data.root={data}", f"run.dir={d / 'run'}", "run.device=cpu", f"run.seed={c['seed']}",
            "run.progress=false", *c["overrides"], "run.resume=true" if resume and last.is_file() else "run.overwrite=true"]  # fmt: skip
    cfg = load_config(PretextConfig, CONFIGS / c["config"], over)
    run = train_pretext(cfg)
    rows = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines() if ln]
    val = [r for r in rows if "val/loss" in r]
    stop = json.loads((run / "stop.json").read_text())
    return {"run": str(run), "stop": stop, "steps": stop["step"], "val_first": val[0] if val else None,
            "val_last": val[-1] if val else None}  # fmt: skip


def _downstream(cell: Cell, d: Path, runner: CellRunner, resume: bool) -> dict[str, Any]:
    from training.config import load_config
    from training.downstream.config import DownstreamConfig
    from training.downstream.loop import RESUME_FILE, train_downstream

    c = cell.config
    data = runner.result("world-train")["metrics"]["data"]  # type: ignore[index]
    pre_run = Path(runner.result(cell.deps[1])["metrics"]["run"]) / "checkpoints"  # type: ignore[index]
    arm = c["arm"]
    arm_over = {
        "vanp-frozen": [f"model.init=vanp:{pre_run / 'encoder.safetensors'}"],
        "random-frozen": [f"model.init=vanp:{pre_run / 'encoder-init.safetensors'}"],
        "goal-only": ["model.kind=goal-only"],
        "vanp-frozen-history": [f"model.init=vanp:{pre_run / 'encoder.safetensors'}", "model.freeze_history=true"],
        "random-frozen-history": [f"model.init=vanp:{pre_run / 'encoder-init.safetensors'}", "model.freeze_history=true"],
    }[arm]
    resumable = resume and (d / arm / "checkpoints" / RESUME_FILE).is_file()
    over = [f"data.root={data}", f"run.runs_dir={d}", f"run.name={arm}", f"run.seed={c['seed']}", "run.progress=false",
            "model.mode=frozen", "model.frames=multi", *c["overrides"], *arm_over, f"run.resume={str(resumable).lower()}"]  # fmt: skip
    cfg = load_config(DownstreamConfig, CONFIGS / c["config"], over)
    run = train_downstream(cfg)
    m = json.loads((run / "metrics.json").read_text())
    return {"checkpoint": str(run / "checkpoints" / "policy.safetensors"), "val": m.get("val"),
            "best_epoch": m["best_epoch"], "windows": m["windows"], "parameters": m["parameters"]}  # fmt: skip


def _score(cell: Cell, d: Path, runner: CellRunner, resume: bool) -> dict[str, Any]:
    """Every arm on every test window: metrics + per-window 3 s / 5 s errors (``errors.npz``, with worlds)."""
    from training.config import from_dict
    from training.dataset.format import Dataset
    from training.dataset.windows import FrameCache
    from training.downstream.config import DownstreamConfig
    from training.downstream.loop import make_index
    from training.evaluation.score import predict_windows, trajectory_metrics, window_errors, window_groups
    from training.policy_checkpoint import load_policy

    data = runner.result("world-test")["metrics"]["data"]  # type: ignore[index]
    ds = Dataset.open(data)
    cache = FrameCache(ds)
    out: dict[str, Any] = {}
    arrays: dict[str, np.ndarray] = {}
    groups = None
    for arm, dep in zip(cell.config["arms"], cell.deps[1:], strict=True):
        ckpt = runner.result(dep)["metrics"]["checkpoint"]  # type: ignore[index]
        model, contract, meta = load_policy(Path(ckpt))
        # The test windows exactly as the run's validation built them (goal definition, send lookahead, curation).
        dcfg = from_dict(DownstreamConfig, meta.config["downstream"], source=f"checkpoint {ckpt}")
        index = make_index(ds, "test", dcfg, cache, contract, train=False)
        p = predict_windows(model, index, contract.input.n_frames)
        out[arm] = trajectory_metrics(p.pred, p.target, contract.actions, contract.dt)
        arrays[f"{arm}/5s"] = window_errors(p.pred, p.target, contract.actions, contract.dt)
        arrays[f"{arm}/3s"] = window_errors(p.pred, p.target, contract.actions, contract.dt, steps=12)
        g = window_groups(index)
        if groups is not None and not np.array_equal(groups, g):
            raise UserError(f"{arm} was scored on other windows than the first arm")
        groups = g
    assert groups is not None
    arrays["groups"] = groups.astype("U")
    import io

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(d / "errors.npz", buf.getvalue())
    return {"metrics": out, "windows": int(len(groups)), "worlds": int(len(np.unique(groups))),
            "errors": str(d / "errors.npz")}  # fmt: skip


EXECUTORS = {"world": _world, "pretext": _pretext, "downstream": _downstream, "score": _score}


# --------------------------------------------------------------------------------------------
# Running and analysis
# --------------------------------------------------------------------------------------------


def run_claim(root: Path | str, sizes: ClaimSizes, seeds: tuple[int, ...] | None = None,
              executors: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run (or read back) every cell for ``seeds``, then analyse all seeds scored so far -> the claim report."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    plan = root / "protocol.json"
    if plan.is_file() and json.loads(plan.read_text()).get("sizes") != json.loads(json.dumps(sizes.to_json())):
        raise UserError(f"{root} holds a protocol with other sizes; use another --out")
    atomic_write_json(plan, {"sizes": sizes.to_json()})
    runner = CellRunner(root, executors or EXECUTORS)
    for cell in claim_cells(sizes, seeds):
        runner.run(cell)
    report = analyze(root, sizes)
    report["ran_now"] = runner.ran
    atomic_write_json(root / "claim.json", report)
    atomic_write_bytes(root / "claim.md", claim_markdown(report).encode())
    return report


def analyze(root: Path | str, sizes: ClaimSizes) -> dict[str, Any]:
    """Bootstrap + decision over every seed whose score cell has finished."""
    runner = CellRunner(root, {})
    seeds = [k for k in sizes.seeds if runner.result(f"score-s{k}") is not None]
    if not seeds:
        raise UserError(f"{root}: no seed has been scored yet")
    errs: dict[str, dict[str, list[np.ndarray]]] = {h: {a: [] for a in ARMS} for h in ("5s", "3s")}
    groups = None
    per_seed: dict[str, Any] = {}
    for k in seeds:
        res = runner.result(f"score-s{k}")
        assert res is not None
        with np.load(res["metrics"]["errors"], allow_pickle=False) as z:
            g = z["groups"]
            if groups is not None and not np.array_equal(groups, g):
                raise UserError(f"seed {k} was scored on other test windows than seed {seeds[0]}")
            groups = g
            for h in errs:
                for a in ARMS:
                    errs[h][a].append(z[f"{a}/{h}"])
        cells = ["world-train", "world-test", f"pretext-s{k}", *(f"ds-s{k}-{a}" for a in ARMS), f"score-s{k}"]
        walls = {c: runner.result(c)["wall_s"] for c in cells}  # type: ignore[index]
        pre = runner.result(f"pretext-s{k}")["metrics"]  # type: ignore[index]
        per_seed[str(k)] = {"metrics": res["metrics"]["metrics"], "wall_s": walls,
                            "seed_wall_s": round(sum(v for c, v in walls.items() if not c.startswith("world")), 1),
                            "pretext_stop": pre["stop"], "pretext_val_last": pre["val_last"],
                            "pretext_val_first": pre["val_first"]}  # fmt: skip
    assert groups is not None
    comparisons = {
        "random-frozen": ("vanp-frozen", "random-frozen"),
        "goal-only": ("vanp-frozen", "goal-only"),
        "random-frozen-history": ("vanp-frozen-history", "random-frozen-history"),
        "goal-only (history frozen)": ("vanp-frozen-history", "goal-only"),
    }
    reductions = {}
    for h in ("5s", "3s"):
        for name, (a, b) in comparisons.items():
            r = clustered_reduction(np.stack(errs[h][a]), np.stack(errs[h][b]), groups, model=a, baseline=b,
                                    n_boot=sizes.n_boot, level=sizes.rule.level, seed=0)  # fmt: skip
            reductions[f"{h}/{name}"] = r
    verdict = sizes.rule.decide({b: reductions[f"5s/{b}"] for b in sizes.rule.baselines})
    mse = {h: {a: float(np.mean(errs[h][a])) for a in ARMS} for h in ("5s", "3s")}
    w = runner.result("world-train")["metrics"]  # type: ignore[index]
    return {
        "sizes": sizes.to_json(),
        "seeds_scored": seeds,
        "complete": len(seeds) == len(sizes.seeds),
        "test_windows": int(len(groups)),
        "test_worlds": int(len(np.unique(groups))),
        "splits": {"train_worlds": w["train"], "val_worlds": w["val"], "test_worlds": int(len(np.unique(groups)))},
        "mse_pos": mse,
        "reductions": {k: r.to_json() for k, r in reductions.items()},
        "verdict": verdict,
        "per_seed": per_seed,
        "world_wall_s": {c: runner.result(c)["wall_s"] for c in ("world-train", "world-test")},  # type: ignore[index]
        "host": {"cpus": os.cpu_count(), "python": platform.python_version(), "load_avg": os.getloadavg(),
                 "cpu_class": cpu_class()},  # fmt: skip
    }


def claim_markdown(rep: dict[str, Any]) -> str:
    """The claim report as markdown (tables + verdict)."""
    v = rep["verdict"]
    lines = [
        f"Seeds scored: {rep['seeds_scored']} ({'complete' if rep['complete'] else 'PARTIAL: not every seed of the protocol'}); "
        f"{rep['test_windows']} test windows from {rep['test_worlds']} held-out worlds.",
        "",
        f"Decision rule: {v['rule']}.",
        "",
        f"**Verdict: the claim {'holds' if v['holds'] else 'does not hold'}**"
        + ("" if rep["complete"] else " (on a partial run: not the protocol's verdict)") + ".",
        "",
        "| arm | pos MSE 3 s (m²) | pos MSE 5 s (m²) |",
        "|---|--:|--:|",
    ]
    for a in ARMS:
        lines.append(f"| {a} | {rep['mse_pos']['3s'][a]:.4f} | {rep['mse_pos']['5s'][a]:.4f} |")
    lines += ["", "| comparison (5 s) | reduction | 95 % CI (world-clustered) | per seed |", "|---|--:|:-:|---|"]
    for key, r in rep["reductions"].items():
        if not key.startswith("5s/"):
            continue
        seeds = ", ".join(f"{x:+.1%}" for x in r["per_seed"])
        lines.append(f"| {r['model']} vs {r['baseline']} | {r['point']:+.1%} | [{r['lower']:+.1%}, {r['upper']:+.1%}] | {seeds} |")
    lines += ["", "| seed | pretext stop | pretext steps | seed wall time (s, without the shared world cells) |", "|---|---|--:|--:|"]
    for k, s in rep["per_seed"].items():
        lines.append(f"| {k} | {s['pretext_stop']['reason']} | {s['pretext_stop']['step']} | {s['seed_wall_s']:.0f} |")
    # What each pretext learned, validation before -> at the stop (docs/training.md, "Why the std stays below 1"):
    # the correlations read what the history embedding predicts of each target; older runs lack them ("-").
    monitors = {"std/image": "std", "corr/goal": "corr goal", "corr/action": "corr action",
                "frames/erank": "frame erank", "repr/erank": "history erank"}  # fmt: skip
    lines += ["", "| seed | " + " | ".join(f"{m} (val, first → last)" for m in monitors.values()) + " |",
              "|---|" + "---|" * len(monitors)]  # fmt: skip
    for k, s in rep["per_seed"].items():
        cells = []
        for key in monitors:
            first, last = (s.get(f"pretext_val_{end}", {}).get(f"val/{key}") for end in ("first", "last"))
            cells.append("–" if first is None or last is None else f"{first:.3g} → {last:.3g}")
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
