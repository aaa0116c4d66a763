"""Build the default served model in one command: world -> small pretext -> downstream -> ONNX export.

``vanp-train default-model --out artifacts/default`` (what ``make serve`` runs when ``policy.onnx`` is
missing). Every stage is cached in the work directory (default ``<out>.work/``, a sibling, because the
export replaces ``--out`` wholesale): a stage whose inputs and settings are unchanged and whose output
exists is skipped, so a second call returns at once. ``--quick`` uses tiny sizes (tests, smoke runs);
the full sizes fit in 15 minutes on 2 CPU cores.

Stages and outputs (under the work directory):

1. ``data/``: built-in world, ``worlds`` runs of ``ticks`` 4 Hz steps (split by world);
2. ``runs/pretext/checkpoints/encoder.safetensors``: VANP pretext (``training/configs/pretext-cpu.yaml``);
3. ``runs/policy/checkpoints/policy.safetensors``: frozen VANP encoder, multi-frame downstream policy;
3b. ``--dagger-rounds R``: per round, ``data-dagger<r>/`` (the last data plus new worlds driven by the last
   policy, labelled by the expert: ``training.evaluation.drive.dagger``) and ``runs/policy-dagger<r>/``;
4. ``--out``: the ONNX artifact (of the last round's policy) (``policy.onnx``, ``encoder.onnx``, ``head.onnx``, reports), when the export
   module is installed; otherwise the command stops after the checkpoint and says so.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from export.atomic import atomic_write_json
from training.errors import UserError

log = logging.getLogger(__name__)

CONFIGS = Path(__file__).resolve().parent / "configs"


@dataclass(frozen=True)
class Plan:
    """The sizes of one default-model build."""

    worlds: int  # built-in world runs (one world each)
    ticks: int  # 4 Hz steps per run
    seed: int
    pretext_config: str  # file under training/configs/
    pretext_overrides: tuple[str, ...]
    downstream_config: str
    downstream_overrides: tuple[str, ...]
    # DAgger rounds after behaviour cloning (round r drives at beta**r on dagger_worlds new worlds; 0: none).
    dagger_rounds: int = 0
    dagger_beta: float = 0.5
    dagger_worlds: int = 20


FULL = Plan(
    worlds=40,
    ticks=80,
    seed=0,
    pretext_config="pretext-cpu.yaml",
    # pretext-cpu.yaml's recipe (grid pool, every VICReg augmentation, one crop per sample, the stop rules)
    # at half CNN width, with a step budget that fits the 15-minute build.
    pretext_overrides=(
        "model.encoder.small_width=8", "optim.epochs=8", "run.max_steps=150", "optim.batch_size=64",
        "optim.warmup_epochs=0.5",
    ),
    downstream_config="downstream-cpu.yaml",
    # The last epoch, not the one with the lowest open-loop MSE on the expert's validation worlds: that rule picked
    # epochs 0-9 of the DAgger rounds, and keeping the last one with a second round took the same build from 29 to
    # 44 goals on 60 held-out worlds, 53 with 30 epochs (docs/drive.md, stop 31), which keep two rounds inside the
    # 15-min build. The robot's odometry velocity over the history frames as an input (model.velocity_input): a robot
    # pressed against something sees six still frames either way, its wheels tell; it took the same build from 53
    # to 61 goals on those worlds and its stalled goals from 39-59 % to 10-12 % per seed (docs/drive.md, stop 32).
    downstream_overrides=("optim.epochs=30", "optim.select=last", "model.velocity_input=true"),
    dagger_rounds=2,
    dagger_beta=0.5,
    # 60 new worlds per round: of the candidates, the most goals reached on 60 held-out worlds (docs/drive.md, stop 25).
    dagger_worlds=60,
)  # fmt: skip
QUICK = Plan(
    worlds=4,
    ticks=32,
    seed=0,
    pretext_config="pretext-cpu.yaml",
    pretext_overrides=(
        "model.encoder.small_width=4", "model.encoder.embed_dim=16", "model.encoder.n_layers=1",
        "model.encoder.n_heads=2", "model.encoder.ff_dim=32", "model.action.width=16", "model.action.n_layers=1",
        "model.action.n_heads=2", "model.action.ff_dim=32", "model.projector=[32,32,32]", "optim.epochs=2",
        "optim.batch_size=4", "optim.warmup_epochs=0", "augment.blur_kernel=5", "data.curate=false",
        "run.save_every=2",
    ),
    downstream_config="downstream-cpu.yaml",
    # batches of 4: 3 steps per epoch on the quick world, so the fault drill can kill a stage mid-epoch
    downstream_overrides=("optim.epochs=2", "optim.batch_size=4", "data.curate=false", "model.head_hidden=32",
                          "run.save_every=2", "model.velocity_input=true"),
    dagger_worlds=2,
)  # fmt: skip


# Keys added to the configs after the stage digests were first defined, with the value they then had in
# effect: such a key enters a stage's digest only when set to something else (a renamed key enters under
# its old name, the config's RENAMED table read backwards), so the digest of a committed build.json keeps
# its meaning across renames.
_ADDED_KEYS = {
    "pretext": {"run.runs_dir": "runs", "loss.range_weight": 0.0},
    "downstream": {"run.dir": None, "model.modes": 1, "optim.step_halflife": None, "data.goal_chord_margin_m": None,
                   "data.augment_shift_px": 0, "data.augment_color": 0.0},
}


def stage_config(cfg: Any) -> dict[str, Any]:
    """A training config as its stage digest sees it: ``to_dict`` in the digest's key names, less
    downstream's ``run.save_every``.

    How often a stage checkpoints does not change its weights, so it must neither rebuild a stage nor stale
    a committed ``build.json``; downstream's ``run.save_every`` (added after ``artifacts/default`` was built)
    is left out. Pretext's has always been in its digest and stays (the full plan keeps the default, 0).
    """
    from training.config import renamed_keys, to_dict
    from training.downstream.config import DownstreamConfig

    d = to_dict(cfg)
    stage = "downstream" if isinstance(cfg, DownstreamConfig) else "pretext"
    for key, default in _ADDED_KEYS[stage].items():
        section, _, name = key.partition(".")
        if d[section].get(name, default) == default:
            d[section].pop(name, None)
    for old, new in renamed_keys(type(cfg)).items():
        (new_section, new_name), (old_section, old_name) = new.split("."), old.split(".")
        d.setdefault(old_section, {})[old_name] = d[new_section].pop(new_name)
    if stage == "downstream":
        d["run"] = {k: v for k, v in d["run"].items() if k != "save_every"}
    return d


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


class Stages:
    """Runs cached stages: ``<work>/stamps/<name>.json`` records the settings digest of the finished stage."""

    def __init__(self, work: Path, total: int) -> None:
        self.work, self.total, self.i = work, total, 0
        (work / "stamps").mkdir(parents=True, exist_ok=True)

    def run(self, name: str, settings: Any, output: Path, fn: Callable[[], Any]) -> str:
        """Run ``fn`` unless ``output`` exists with a stamp matching ``settings``; returns the stage digest."""
        self.i += 1
        digest = _digest(settings)
        stamp = self.work / "stamps" / f"{name}.json"
        done = stamp.is_file() and json.loads(stamp.read_text()).get("digest") == digest and output.exists()
        if done:
            log.info("[%d/%d] %s: up to date (%s)", self.i, self.total, name, output)
            return digest
        log.info("[%d/%d] %s -> %s", self.i, self.total, name, output)
        t0 = time.perf_counter()
        fn()
        dt = time.perf_counter() - t0
        atomic_write_json(stamp, {"digest": digest, "settings": settings, "seconds": round(dt, 1)})
        log.info("[%d/%d] %s done in %.0f s", self.i, self.total, name, dt)
        return digest


@dataclass
class Recipe:
    """Every stage's settings for one (plan, out, work): what the stage stamps and ``build.json`` digest."""

    plan: Plan
    out: Path
    work: Path
    data: Path
    runs: Path
    world_key: dict[str, Any]
    pre_over: list[str]
    pre_cfg: Any  # PretextConfig
    ds_over: list[str]
    ds_cfg: Any  # DownstreamConfig
    dagger: list[DaggerRound]
    quick: bool = False
    # ``--pretext-set`` / ``--downstream-set`` overrides on top of the plan's (already inside ``plan``).
    pretext_set: tuple[str, ...] = ()
    downstream_set: tuple[str, ...] = ()

    @property
    def encoder(self) -> Path:
        return self.runs / "pretext" / "checkpoints" / "encoder.safetensors"

    def pretext_settings(self, world_digest: str) -> dict[str, Any]:
        """What the pretext stage's digest covers (the build and :meth:`digests` both use it)."""
        return {"world": world_digest, "config": stage_config(self.pre_cfg)}

    def downstream_settings(self, pretext_digest: str) -> dict[str, Any]:
        """What the downstream stage's digest covers."""
        return {"pretext": pretext_digest, "config": stage_config(self.ds_cfg)}

    def digests(self) -> dict[str, str]:
        """Every stage's digest (world, pretext, downstream, then each DAgger round's data and downstream),
        exactly as :class:`Stages` stamps them (the export stage hashes the trained weights: not here)."""
        world = _digest(self.world_key)
        pretext = _digest(self.pretext_settings(world))
        out = {"world": world, "pretext": pretext, "downstream": _digest(self.downstream_settings(pretext))}
        policy = out["downstream"]
        for rnd in self.dagger:
            data = out[f"dagger{rnd.round}-data"] = _digest(rnd.data_settings(policy))
            policy = out[f"dagger{rnd.round}-downstream"] = _digest(rnd.downstream_settings(data))
        return out


@dataclass
class DaggerRound:
    """One DAgger round's settings: the last policy drives ``worlds`` new worlds at ``beta``, then retrains."""

    round: int  # 1-based
    beta: float  # the expert's share of executed commands: plan.dagger_beta ** round
    worlds: int
    ticks: int
    seed: int  # world seeds of its new worlds: seed * 100000 + i
    data: Path  # the aggregate (every earlier round's data plus this round's worlds)
    ds_over: list[str]
    ds_cfg: Any  # DownstreamConfig

    def data_settings(self, policy_digest: str) -> dict[str, Any]:
        """What the round's data stage digest covers (the policy that drives it, by its stage digest).

        ``logs``: what each DAgger run records; runs cached before they logged the planner's route (which the
        ``planner`` goal is read off) cannot be trained on, so the changed key rebuilds them."""
        return {"policy": policy_digest, "beta": self.beta, "worlds": self.worlds, "ticks": self.ticks,
                "logs": "route"}

    def downstream_settings(self, data_digest: str) -> dict[str, Any]:
        """What the round's retraining digest covers."""
        return {"data": data_digest, "config": stage_config(self.ds_cfg)}


def recipe(out: Path, work: Path | None = None, quick: bool = False, dagger_rounds: int | None = None,
           dagger_beta: float | None = None, dagger_worlds: int | None = None,
           pretext_set: Sequence[str] = (), downstream_set: Sequence[str] = (), worlds: int | None = None) -> Recipe:
    """The default model's recipe for ``--out`` (no training): world settings and resolved configs.

    ``dagger_*`` left ``None`` take the plan's (``FULL``: the rounds the committed default model was built with).
    ``pretext_set`` / ``downstream_set``: ``key=value`` overrides after the plan's (experiments on the recipe;
    they change the stages' digests like any config change, so a cached stage is rebuilt, not reused).

    A committed artifact's ``build.json`` records :meth:`Recipe.digests`; a test recomputes them from
    the code, so a change to the world, a config or the plan says "rebuild the default model".
    """
    from training.config import load_config
    from training.downstream.config import DownstreamConfig
    from training.pretext.config import PretextConfig
    from training.world.scene import WorldConfig
    from training.world.synth import local_goal_provenance

    plan = QUICK if quick else FULL
    if worlds is not None:
        if worlds < 4:
            raise UserError(f"--worlds must be >= 4 (train, val and test splits need worlds of their own), got {worlds}")
        plan = replace(plan, worlds=worlds)
    pretext_set, downstream_set = tuple(pretext_set), tuple(downstream_set)
    if pretext_set or downstream_set:
        plan = replace(plan, pretext_overrides=(*plan.pretext_overrides, *pretext_set),
                       downstream_overrides=(*plan.downstream_overrides, *downstream_set))
    out = Path(out)
    work = Path(work) if work else out.parent / f"{out.name}.work"
    data, runs = work / "data", work / "runs"
    # The world's config and plan logging are part of the stage's key: a changed world rebuilds the data.
    world_key = {"worlds": plan.worlds, "ticks": plan.ticks, "seed": plan.seed,
                 "world_config": asdict(WorldConfig()), "local_goal": local_goal_provenance()}
    pre_over = [f"data.root={data}", f"run.dir={runs / 'pretext'}", "run.name=pretext", "run.overwrite=true",
                "run.device=cpu", f"run.seed={plan.seed}", *plan.pretext_overrides]  # fmt: skip
    pre_cfg = load_config(PretextConfig, CONFIGS / plan.pretext_config, pre_over)
    encoder = runs / "pretext" / "checkpoints" / "encoder.safetensors"
    ds_over = [f"data.root={data}", f"run.runs_dir={runs}", "run.device=cpu", "run.name=policy", f"model.init=vanp:{encoder}",
               "model.mode=frozen", "model.frames=multi", "data.goal=planner", f"run.seed={plan.seed}",
               *plan.downstream_overrides]  # fmt: skip
    ds_cfg = load_config(DownstreamConfig, CONFIGS / plan.downstream_config, ds_over)
    rounds = plan.dagger_rounds if dagger_rounds is None else dagger_rounds
    beta = plan.dagger_beta if dagger_beta is None else dagger_beta
    n_worlds = plan.dagger_worlds if dagger_worlds is None else dagger_worlds
    if rounds < 0 or not 0.0 <= beta <= 1.0 or n_worlds < 1:
        raise UserError(f"--dagger-rounds must be >= 0, --dagger-beta in [0, 1] and --dagger-worlds >= 1, "
                        f"got {rounds}, {beta}, {n_worlds}")
    dagger = []
    for r in range(1, rounds + 1):
        r_data = work / f"data-dagger{r}"
        r_over = [*ds_over, f"data.root={r_data}", f"run.name=policy-dagger{r}"]
        dagger.append(DaggerRound(
            round=r, beta=beta**r, worlds=n_worlds, ticks=plan.ticks, seed=plan.seed * 1000 + 500 + r, data=r_data,
            ds_over=r_over, ds_cfg=load_config(DownstreamConfig, CONFIGS / plan.downstream_config, r_over)))  # fmt: skip
    return Recipe(plan, out, work, data, runs, world_key, pre_over, pre_cfg, ds_over, ds_cfg, dagger, quick,
                  pretext_set, downstream_set)


def build_default_model(
    out: Path, work: Path | None = None, quick: bool = False, threads: int = 0, export: bool = True,
    resume: bool = False,
    dagger_rounds: int | None = None, dagger_beta: float | None = None, dagger_worlds: int | None = None,
    pretext_set: Sequence[str] = (), downstream_set: Sequence[str] = (), worlds: int | None = None,
) -> dict[str, Any]:
    """Run (or reuse) every stage; returns a summary with paths, timings and whether ONNX was exported.

    ``resume``: a pretext or downstream stage that was interrupted (even SIGKILLed) continues from its last
    checkpoint (both save every ``run.save_every`` steps and resume bit-exactly, mid-epoch included) instead
    of starting over; finished stages are reused either way.
    """
    import torch

    from training.config import load_config
    from training.downstream.config import DownstreamConfig
    from training.downstream.loop import POLICY_FILE, train_downstream
    from training.pretext.config import PretextConfig

    if threads > 0:
        torch.set_num_threads(threads)
    rec = recipe(out, work, quick, dagger_rounds, dagger_beta, dagger_worlds, pretext_set, downstream_set, worlds)
    plan, out, work, data, runs = rec.plan, rec.out, rec.work, rec.data, rec.runs
    has_export = export and importlib.util.find_spec("export.onnx_export") is not None
    stages = Stages(work, (4 if has_export else 3) + 2 * len(rec.dagger))
    t0 = time.perf_counter()

    def make_world() -> None:
        try:
            from training.world.synth import synthesize
        except ImportError as exc:
            raise UserError(f"default-model needs the built-in world (training.world.synth): {exc}") from None
        import shutil

        if data.exists():
            shutil.rmtree(data)  # settings changed: rebuild from scratch
        synthesize(data, worlds=plan.worlds, ticks=plan.ticks, seed=plan.seed)

    d_world = stages.run("world", rec.world_key, data / "manifest.json", make_world)
    pre_over, pre_cfg, encoder = rec.pre_over, rec.pre_cfg, rec.encoder

    def pretext() -> None:
        from training.pretext.loop import train_pretext

        last = runs / "pretext" / "checkpoints" / "last.safetensors"
        cfg = pre_cfg
        if resume and last.is_file():
            log.info("pretext: resuming the interrupted run from %s", last)
            cfg = load_config(PretextConfig, CONFIGS / plan.pretext_config, [*pre_over, "run.resume=true"])
        train_pretext(cfg)

    d_pre = stages.run("pretext", rec.pretext_settings(d_world), encoder, pretext)
    ds_over = rec.ds_over
    policy = runs / "policy" / "checkpoints" / POLICY_FILE

    def downstream(over: list[str]) -> None:
        from training.downstream.loop import RESUME_FILE, run_dir_of

        cfg = load_config(DownstreamConfig, CONFIGS / plan.downstream_config, over)
        state = run_dir_of(cfg) / "checkpoints" / RESUME_FILE
        if resume and state.is_file():
            log.info("%s: resuming the interrupted run from %s", cfg.run.name, state)
            cfg = load_config(DownstreamConfig, CONFIGS / plan.downstream_config, [*over, "run.resume=true"])
        elif state.is_file():
            state.unlink()  # a fresh start must not meet a stale state
        train_downstream(cfg)

    d_policy = stages.run("downstream", rec.downstream_settings(d_pre), policy,
                          lambda: downstream(ds_over))
    # DAgger rounds: the last policy drives (mixed with the expert w.p. beta**r), the expert labels the states
    # it visits, the aggregated data retrains the policy from the same pre-trained encoder.
    rounds: list[dict[str, Any]] = []
    round_data = data
    for rnd in rec.dagger:
        from training.evaluation.drive.dagger import aggregate_dagger

        r, prev_policy = rnd.round, policy
        d_data = stages.run(
            f"dagger{r}-data", rnd.data_settings(d_policy), rnd.data,
            lambda pp=prev_policy, bd=round_data, rd=rnd: _in_child(
                aggregate_dagger, bd, rd.data, str(pp), beta=rd.beta, worlds=rd.worlds, ticks=rd.ticks, seed=rd.seed,
                tag=f"dagger{rd.round}"),
        )  # fmt: skip
        policy = runs / f"policy-dagger{r}" / "checkpoints" / POLICY_FILE
        d_policy = stages.run(f"dagger{r}-downstream", rnd.downstream_settings(d_data), policy,
                              lambda o=rnd.ds_over: downstream(o))
        round_data = rnd.data
        rounds.append({"round": r, "beta": rnd.beta, "worlds": rnd.worlds, "data": str(rnd.data), "policy": str(policy)})

    summary: dict[str, Any] = {"plan": asdict(plan), "work": str(work), "data": str(data), "encoder": str(encoder),
                               "policy": str(policy), "dagger": rounds, "exported": False}  # fmt: skip
    if has_export:
        from export.onnx_export import export_artifact

        stages.run(
            "export",
            {"policy_sha256": hashlib.sha256(policy.read_bytes()).hexdigest(), "out": str(out.resolve())},
            out / "policy.onnx",
            lambda: export_artifact(policy, round_data, out, threads=max(threads, 1)),
        )
        summary["exported"] = True
        summary["artifact"] = str(out)
        write_build_record(rec, rounds)
    elif export:
        log.warning("export.onnx_export is not installed: stopped after the policy checkpoint %s (no ONNX written)", policy)
    else:
        log.info("--no-export: stopped after the policy checkpoint %s", policy)
    summary["wall_s"] = round(time.perf_counter() - t0, 1)
    return summary


BUILD_FILE = "build.json"


def write_build_record(rec: Recipe, dagger: list[dict[str, Any]]) -> Path:
    """``<out>/build.json``: how this artifact was built (plan, stage digests, git revision, command).

    The command names a DAgger flag only where it differs from the plan's default, so the plain
    ``vanp-train default-model --out artifacts/default`` is the command of the committed default model.
    A record that differs from the one already there only in the git revision is not rewritten: a call that
    found every stage up to date built nothing, and the revision says which code built the artifact.
    """
    from training.checkpoint import git_revision

    argv = ["vanp-train", "default-model", "--out", str(rec.out)]
    if rec.quick:
        argv.append("--quick")
    if rec.plan.worlds != (QUICK if rec.quick else FULL).worlds:
        argv += ["--worlds", str(rec.plan.worlds)]
    if len(rec.dagger) != rec.plan.dagger_rounds:
        argv += ["--dagger-rounds", str(len(rec.dagger))]
    if rec.dagger and rec.dagger[0].beta != rec.plan.dagger_beta:
        argv += ["--dagger-beta", str(rec.dagger[0].beta)]
    if rec.dagger and rec.dagger[0].worlds != rec.plan.dagger_worlds:
        argv += ["--dagger-worlds", str(rec.dagger[0].worlds)]
    argv += [a for kv in rec.pretext_set for a in ("--pretext-set", kv)]
    argv += [a for kv in rec.downstream_set for a in ("--downstream-set", kv)]
    record = {"format": "vanp-default-model-build/1", "command": " ".join(argv), "plan": asdict(rec.plan),
              "digests": rec.digests(), "dagger_rounds": len(dagger),
              "dagger": [{k: v for k, v in d.items() if k in ("round", "beta", "worlds")} for d in dagger],
              "git": git_revision()}
    path = rec.out / BUILD_FILE
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except (OSError, ValueError):
            old = None
        if isinstance(old, dict) and {**old, "git": record["git"]} == json.loads(json.dumps(record)):
            return path
    atomic_write_json(path, record)
    return path


def _in_child(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> None:
    """Run ``fn`` in a fresh (spawned) process: DAgger renders with MuJoCo's EGL context, and a process that
    imports ``torch._dynamo`` after one segfaults (in libc; the next stage's AdamW constructor imports it).
    synth's workers keep GL out of the parent for the same kind of reason."""
    import multiprocessing as mp

    proc = mp.get_context("spawn").Process(target=fn, args=args, kwargs=kwargs)
    proc.start()
    proc.join()
    if proc.exitcode != 0:
        raise UserError(f"{getattr(fn, '__name__', fn)} failed in its worker process (exit code {proc.exitcode})")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``vanp-train default-model``."""
    parser.description = __doc__
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--out", default="artifacts/default", help="artifact directory (default: artifacts/default)")
    parser.add_argument("--work", help="cache of the intermediate stages (default: <out>.work next to --out)")
    parser.add_argument("--quick", action="store_true", help="tiny sizes: a smoke build (~30 s without export on 2 loaded cores)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (default: torch's choice)")
    parser.add_argument("--no-export", action="store_true", help="stop after the policy checkpoint (no ONNX)")
    parser.add_argument("--resume", action="store_true",
                        help="continue an interrupted pretext / downstream stage from its checkpoint (exact) instead of restarting it")
    parser.add_argument("--worlds", type=int, help=f"built-in world runs for behaviour cloning and pretext "
                        f"(default: {FULL.worlds}; --quick: {QUICK.worlds})")
    parser.add_argument("--dagger-rounds", type=int, help="DAgger rounds after behaviour cloning: the policy drives, "
                        f"the expert labels, the policy retrains on the aggregate (default: {FULL.dagger_rounds}; "
                        f"--quick: {QUICK.dagger_rounds})")
    parser.add_argument("--dagger-beta", type=float, help="round r executes the expert's command with probability "
                        f"beta**r (default: {FULL.dagger_beta})")
    parser.add_argument("--dagger-worlds", type=int, help=f"new worlds per DAgger round (default: {FULL.dagger_worlds}; "
                        f"--quick: {QUICK.dagger_worlds})")
    parser.add_argument("--pretext-set", action="append", default=[], metavar="KEY=VALUE",
                        help="a pretext config override after the plan's, e.g. model.encoder.small_width=16 (repeatable)")
    parser.add_argument("--downstream-set", action="append", default=[], metavar="KEY=VALUE",
                        help="a downstream (and DAgger round) config override after the plan's, e.g. "
                             "model.mode=finetune (repeatable)")


def run(args: argparse.Namespace) -> int:
    """Build, print the summary."""
    work = Path(args.work) if args.work else None
    summary = build_default_model(Path(args.out), work, args.quick, args.threads, export=not args.no_export,
                                  resume=args.resume, dagger_rounds=args.dagger_rounds,
                                  dagger_beta=args.dagger_beta, dagger_worlds=args.dagger_worlds, worlds=args.worlds,
                                  pretext_set=args.pretext_set, downstream_set=args.downstream_set)
    if summary["exported"]:
        print(f"default model ready: {summary['artifact']}/policy.onnx ({summary['wall_s']} s)")
    else:
        why = "--no-export" if args.no_export else "ONNX export not installed"
        print(f"policy checkpoint ready: {summary['policy']} ({why}; vanp-export turns it into ONNX)")
    return 0
