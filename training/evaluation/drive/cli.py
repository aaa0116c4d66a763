"""Drive held-out worlds in closed loop: ``vanp-eval drive --model ARTIFACT [--worlds N --seed S --minutes M]``.

Each model drives every world through the expert's goal sequence, its camera streamed to a ``vanp-zenoh``
node over real Zenoh on loopback (``--via zenoh``, the default; started here unless ``--connect`` names a
running one), or through ``vanp-serve`` (``--via http``; ``--url``) or the service engine in this process
(``--via inproc``). A policy checkpoint (``.safetensors``, e.g. the goal-only policy, which has no ONNX
export) drives in-process with torch, and so does ``vanp-eval privileged``'s ``privileged-mlp.safetensors``,
handed the world's true state instead of a camera (what the learning recipe reaches when seeing is solved).
The expert and goal-only pure pursuit are in the table by default.
Writes ``drive.json`` and ``drive.md`` (means with 95 % CIs over worlds, then what each driver's contacts were
with: the wall, a mapped or an unmapped obstacle, a pedestrian), ``<driver>/world<seed>.png``
for the first ``--pictures`` worlds and ``<driver>/world<seed>.gif`` (camera + predicted path) for the
first model run, to ``--out``; prints the table. World ``i`` is world seed ``S * 100000 + i``; the
default ``--seed 9`` is held out from every dataset the repo builds (they use seed 0).
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from training.errors import UserError

log = logging.getLogger(__name__)

VIAS = ("zenoh", "http", "inproc")
BASELINES = ("expert", "pursuit")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``vanp-eval drive``."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = __doc__
    parser.add_argument("--model", action="append", default=[], help="artifact dir / policy.onnx, or a policy "
                        "checkpoint .safetensors (repeatable)")  # fmt: skip
    parser.add_argument("--label", action="append", help="table row name per --model (default: the directory name)")
    parser.add_argument("--worlds", type=int, default=20, help="held-out worlds (default: 20)")
    parser.add_argument("--seed", type=int, default=9, help="world i is seed*100000+i (default: 9, held out)")
    parser.add_argument("--minutes", type=float, default=1.0, help="simulated minutes per world (default: 1)")
    parser.add_argument("--via", choices=VIAS, default="zenoh", help="how artifacts are served (default: zenoh)")
    parser.add_argument("--connect", help="endpoint of a running vanp-zenoh node (one --model); default: start one")
    parser.add_argument("--url", help="base URL of a running vanp-serve (one --model); default: start one")
    parser.add_argument("--world", choices=("default", "legacy"), default="default",
                        help="default: worlds with unmapped obstacles on the routes and crossing, non-yielding "
                        "pedestrians; legacy: the world before them (WorldConfig.legacy)")
    parser.add_argument("--blocked-turn", choices=("on", "off"), help="a move blocked by an overlap keeps its "
                        "turn (on: the default world) or is undone whole (off: legacy, and every table measured "
                        "before the collision response changed)")  # fmt: skip
    parser.add_argument("--latency-ms", type=float, default=0.0, help="answers execute this late, simulated ms "
                        "(rounded to the 50 ms physics step)")  # fmt: skip
    parser.add_argument("--camera-hz", type=float, default=10.0, help="camera rate: 20, 10, 5 or 4 (default: 10)")
    parser.add_argument("--lookahead-m", type=float, default=4.0, help="local goal distance along the route (default: 4)")
    parser.add_argument("--goal-chord-margin", metavar="M", default="model", help="pull every driver's local goal "
                        "back along the route to the farthest point whose straight line from the robot keeps its "
                        "radius + M metres from the map's surfaces; 'off': the plain point along the route; "
                        "default 'model': each model gets the goal its contract says it was trained on "
                        "(goal.chord_margin_m), the baselines the plain point")
    parser.add_argument("--pursuit-lookahead-m", type=float, default=1.5, help="pure pursuit's lookahead (default: 1.5)")
    parser.add_argument("--baselines", default="expert,pursuit", help="comma list of expert,pursuit or 'none'")
    parser.add_argument("--timeout-factor", type=float, default=3.0, help="a goal fails after this x the expert's time")
    parser.add_argument("--stop-on-collision", action="store_true", help="the first contact fails the goal")
    parser.add_argument("--slot-timeout-s", type=float, default=10.0, help="lockstep wait per slot (wall s)")
    parser.add_argument("--pictures", type=int, default=2, help="worlds with top-down PNGs (default: 2)")
    parser.add_argument("--gifs", type=int, default=1, help="model runs with a camera GIF (default: 1)")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime threads of the model (default: 1)")
    parser.add_argument("--out", default="runs/drive", help="output directory (default: runs/drive)")
    # Bad arguments must be one line on stderr (exit 2): argparse's error() prints the usage block first.
    parser.print_usage = lambda file=None: None  # type: ignore[method-assign]


def _check(args: argparse.Namespace) -> list[str]:
    if args.worlds < 1 or args.minutes <= 0 or args.slot_timeout_s <= 0 or args.pictures < 0 or args.gifs < 0:
        raise UserError("--worlds >= 1, --minutes > 0, --slot-timeout-s > 0, --pictures/--gifs >= 0 are required")
    if args.seed < 0:
        raise UserError(f"--seed must be >= 0, got {args.seed}")
    if args.camera_hz not in (20.0, 10.0, 5.0, 4.0):
        raise UserError(f"--camera-hz must be 20, 10, 5 or 4 (a divisor of the 20 Hz physics), got {args.camera_hz:g}")
    if args.goal_chord_margin not in ("model", "off"):
        try:
            margin = float(args.goal_chord_margin)
        except ValueError:
            margin = -1.0
        if not margin >= 0:
            raise UserError(f"--goal-chord-margin must be a number of metres >= 0, 'off' or 'model', "
                            f"got {args.goal_chord_margin!r}")
    if args.latency_ms < 0 or args.lookahead_m <= 0 or args.pursuit_lookahead_m <= 0 or args.timeout_factor <= 0:
        raise UserError("--latency-ms >= 0 and --lookahead-m, --pursuit-lookahead-m, --timeout-factor > 0 are required")
    base = [] if args.baselines.strip() == "none" else [b.strip() for b in args.baselines.split(",") if b.strip()]
    bad = [b for b in base if b not in BASELINES]
    if bad:
        raise UserError(f"--baselines: unknown {bad}; choose from {list(BASELINES)} or 'none'")
    if args.label and len(args.label) != len(args.model):
        raise UserError(f"--label given {len(args.label)} times for {len(args.model)} --model")
    if (args.connect or args.url) and len(args.model) != 1:
        raise UserError("--connect / --url name one running service: give exactly one --model")
    for m in args.model:
        if not Path(m).exists():
            raise UserError(f"--model {m}: no such file or directory")
    if not args.model and not base:
        raise UserError("nothing to drive: give --model and/or --baselines")
    return base


def model_label(path: str) -> str:
    """Row name of a model: its directory (or its checkpoint run's) name."""
    p = Path(path)
    if p.suffix == ".safetensors":
        return p.parent.parent.name if p.parent.name == "checkpoints" else p.stem
    return p.parent.name if p.suffix == ".onnx" else p.name


def run(args: argparse.Namespace) -> int:
    """Build references, drive every driver through every world, write the table and pictures."""
    import numpy as np

    from export.atomic import atomic_write_bytes, atomic_write_json
    from training.evaluation.drive.drivers import CheckpointDriver, PrivilegedDriver, PursuitDriver
    from training.evaluation.drive.goals import expert_reference
    from training.evaluation.drive.harness import DriveConfig, drive, reference_log
    from training.evaluation.drive.metrics import aggregate, contact_table, markdown_table, world_metrics
    from training.evaluation.drive.pictures import camera_gif, topdown_png
    from training.world.env import World
    from training.world.synth import world_seed

    baselines = _check(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seconds = 60.0 * args.minutes
    from training.world.scene import WorldConfig

    world = WorldConfig.legacy() if args.world == "legacy" else WorldConfig()
    if args.blocked_turn:
        world = replace(world, blocked_turn=args.blocked_turn == "on")
    cfg = DriveConfig(seconds=seconds, camera_hz=args.camera_hz, latency_s=args.latency_ms / 1000.0,
                      lookahead_m=args.lookahead_m,
                      timeout_factor=args.timeout_factor,
                      stop_on_collision=args.stop_on_collision, world=world)
    seeds = [world_seed(args.seed, i) for i in range(args.worlds)]
    t0 = time.perf_counter()
    # The expert drives 1.5x longer than the others, so a driver faster than it does not run out of goals.
    refs = {s: expert_reference(s, 1.5 * seconds, cfg.world) for s in seeds}
    ref_s = time.perf_counter() - t0
    log.info("expert references of %d worlds in %.0f s", len(seeds), ref_s)
    expert_logs = {s: reference_log(refs[s], seconds) for s in seeds}
    results: dict[str, dict[str, Any]] = {}
    notes: dict[str, str] = {}
    layouts: dict[int, Any] = {}

    def layout(seed: int) -> Any:
        if seed not in layouts:
            w = World(cfg.world)
            w.reset(seed)
            layouts[seed] = w.layout
        return layouts[seed]

    def record(name: str, logs: dict[int, Any], wall_s: float, via: str) -> None:
        per_world = [world_metrics(logs[s], expert_logs[s]) for s in seeds]
        results[name] = {"via": via, "wall_s": round(wall_s, 1), "aggregate": aggregate(per_world), "worlds": per_world,
                         "goals": {str(s): [g.to_dict() for g in logs[s].goals] for s in seeds}}
        for s in seeds[: args.pictures]:
            topdown_png(out / name / f"world{s}.png", layout(s), logs[s], None if name == "expert" else expert_logs[s])

    if "expert" in baselines:
        record("expert", expert_logs, ref_s, "privileged")
        notes["expert"] = "privileged: sees the world's state"
    drivers: list[tuple[str, Any, str, float | None]] = []  # (name, driver factory, via, its local goal's margin)
    if "pursuit" in baselines:
        name = f"pursuit-{args.pursuit_lookahead_m:g}m"
        notes[name] = "goal-only pure pursuit, no camera"
        drivers.append((name, lambda n=name: PursuitDriver(name=n), "none", chord_margin(args.goal_chord_margin, None)))
    labels = args.label or [model_label(m) for m in args.model]
    for label, model in zip(labels, args.model, strict=True):
        if Path(model).suffix == ".safetensors":
            from training.evaluation.privileged import PRIVILEGED_KIND

            cls = PrivilegedDriver if checkpoint_kind(model) == PRIVILEGED_KIND else CheckpointDriver
            if cls is PrivilegedDriver:
                notes[label] = "privileged MLP: true rays, velocity and pedestrians, no camera"
            drivers.append((label, lambda m=model, lb=label, c=cls: c(m, name=lb), "inproc (torch)",
                            chord_margin(args.goal_chord_margin, model)))
        else:
            drivers.append((label, lambda m=model, lb=label: _served_driver(args, m, lb, out), args.via,
                            chord_margin(args.goal_chord_margin, model)))
    gifs_left = args.gifs
    margins: dict[str, float | None] = {}
    for name, factory, via, margin in drivers:
        margins[name] = margin
        t1 = time.perf_counter()
        driver = factory()
        try:
            logs = {}
            for i, s in enumerate(seeds):
                want_gif = gifs_left > 0 and i == 0 and via != "none"
                run_cfg = replace(cfg, goal_chord_margin_m=margin)
                if via == "none":
                    run_cfg = replace(run_cfg, lookahead_m=args.pursuit_lookahead_m)
                if want_gif:
                    run_cfg = replace(run_cfg, record_frames=True)
                logs[s] = drive(s, driver, refs[s], run_cfg)
                if want_gif:
                    camera_gif(out / name / f"world{s}.gif", logs[s])
                    gifs_left -= 1
                    logs[s].gif.clear()
                log.info("%s world %d: %d/%d goals, %d contact ticks, %d/%d slots missed", name, s,
                         sum(g.outcome == "reached" for g in logs[s].goals),
                         sum(g.outcome != "censored" for g in logs[s].goals), int(logs[s].contact.sum()),
                         logs[s].missed, logs[s].slots)
        finally:
            driver.close()
        wall = time.perf_counter() - t1
        record(name, logs, wall, via)
        log.info("%s: %d worlds x %.0f s in %.0f s wall", name, len(seeds), seconds, wall)
    summary = {
        "config": {"worlds": args.worlds, "seed": args.seed, "world_seeds": seeds, "world": args.world,
                   "blocked_turn": world.blocked_turn, "minutes": args.minutes,
                   "via": args.via, "latency_ms": args.latency_ms, "camera_hz": args.camera_hz,
                   "lookahead_m": args.lookahead_m, "goal_chord_margin": args.goal_chord_margin,
                   "goal_chord_margin_m": margins,
                   "pursuit_lookahead_m": args.pursuit_lookahead_m,
                   "timeout_factor": args.timeout_factor, "stop_on_collision": args.stop_on_collision,
                   "models": dict(zip(labels, args.model, strict=True))},
        "drivers": results,
        "wall_s": round(time.perf_counter() - t0, 1),
    }  # fmt: skip
    md = ("# Closed-loop driving (`vanp-eval drive`)\n\n"
          f"{args.worlds} held-out {args.world} worlds (seed {args.seed}) x {args.minutes:g} simulated min, via {args.via}, "
          f"latency {args.latency_ms:g} ms, camera {args.camera_hz:g} Hz, local goal {args.lookahead_m:g} m ahead"
          + _margin_note(margins) + ". Mean [95 % CI] over worlds.\n\n"
          + markdown_table({k: v["aggregate"] for k, v in results.items()}, notes)
          + _contact_section(contact_table({k: v["aggregate"] for k, v in results.items()}))
          + "\n" + "\n".join(f"- {k}: {v['wall_s']} s wall ({v['via']})" for k, v in results.items()) + "\n")  # fmt: skip
    atomic_write_json(out / "drive.json", _jsonable(summary, np))
    atomic_write_bytes(out / "drive.md", md.encode())
    print(md)
    print(f"wrote {out / 'drive.json'}, {out / 'drive.md'}")
    return 0


def chord_margin(flag: str, model: str | None) -> float | None:
    """The local goal's chord margin for one driver: the flag's number, None for 'off', and for 'model' the
    margin a model's contract says it was trained with (``goal.chord_margin_m``; None for a baseline)."""
    if flag == "off":
        return None
    if flag != "model":
        return float(flag)
    if model is None:
        return None
    if Path(model).suffix == ".safetensors":
        from training.checkpoint import load_checkpoint
        from training.evaluation.privileged import PRIVILEGED_KIND
        from training.policy_checkpoint import POLICY_KIND

        ckpt = load_checkpoint(model, kind=(POLICY_KIND, PRIVILEGED_KIND))
        if ckpt.kind == PRIVILEGED_KIND:
            from training.evaluation.privileged import load_privileged

            return load_privileged(model)[1].goal.chord_margin_m  # its refusal names the remedy
        return ckpt.contract_obj().goal.chord_margin_m
    from training.evaluation.drive.transports import read_contract

    return read_contract(model).goal.chord_margin_m


def checkpoint_kind(path: str) -> str:
    """The ``kind`` a ``.safetensors`` checkpoint records (``policy``, ``privileged-mlp``, ...)."""
    from training.checkpoint import load_checkpoint

    return load_checkpoint(path).kind


def _margin_note(margins: dict[str, float | None]) -> str:
    pulled = {k: v for k, v in margins.items() if v is not None}
    if not pulled:
        return ""
    return " (pulled back to a chord clear of the map: " + ", ".join(f"{k} {v:g} m" for k, v in pulled.items()) + ")"


def _contact_section(table: str) -> str:
    if not table:
        return ""
    return ("\nWhat the drivers touched: each kind's share of the scored goals' contact ticks and those ticks per 100 m "
            "driven, summed over worlds (a stalled goal counts for what it touched most):\n\n" + table)


def _jsonable(obj: Any, np: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v, np) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v, np) for v in obj]
    if isinstance(obj, float | np.floating):
        return None if not np.isfinite(obj) else round(float(obj), 6)
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


class _ServedDriver:
    """A transport driver plus the child service it runs on (stopped with it)."""

    def __init__(self, driver: Any, child: Any) -> None:
        self._driver, self._child = driver, child

    def __getattr__(self, name: str) -> Any:
        return getattr(self._driver, name)

    def close(self) -> None:
        try:
            self._driver.close()
        finally:
            if self._child is not None:
                self._child.stop()


def _served_driver(args: argparse.Namespace, model: str, label: str, out: Path) -> Any:
    from training.evaluation.drive.transports import (
        HttpDriver,
        InprocDriver,
        ZenohDriver,
        read_contract,
        start_http_server,
        start_zenoh_node,
    )  # fmt: skip

    if args.via == "inproc":
        return InprocDriver(model, name=label, threads=args.threads)
    contract = read_contract(model)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    if args.via == "zenoh":
        child = None if args.connect else start_zenoh_node(model, out / "logs" / f"{label}.zenoh.log", threads=args.threads)
        endpoint = args.connect or child.address
        return _ServedDriver(ZenohDriver(endpoint, contract, name=label, timeout_s=args.slot_timeout_s), child)
    child = None if args.url else start_http_server(model, out / "logs" / f"{label}.http.log", threads=args.threads)
    url = args.url or child.address
    return _ServedDriver(HttpDriver(url, contract, name=label, timeout_s=args.slot_timeout_s), child)
