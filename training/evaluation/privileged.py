"""The privileged-MLP baseline: how much of the 5 s path do the goal, the true motion and the true surroundings explain?

Issue 15's target "so there is something left for vision to explain": the goal-only baseline's 5 s position
MSE must be at least 2x that of an MLP that is *given* what a camera could at best reveal. Per dataset window
(current step t) the MLP's inputs are, recomputed by re-simulating the built-in world from its seed without
rendering (:func:`training.evaluation.resim.replay`; replayed poses must equal the stored ones, else a refusal):

- the local goal exactly as the policies get it (the window's polar goal, through the policies'
  :func:`~training.models.goal_features`: distance / 10, cos, sin of the bearing; L drawn in training, the
  sent L at validation / test, as :func:`training.downstream.loop.make_index` builds the windows),
- the true (v, ω) of the robot (its actual velocity, not the command) at ticks t-τP+1 .. t,
- ``N_RAYS`` = 16 depth rays from the pose at t, evenly across the camera's horizontal field of view
  (90°, the two outer rays on its edges), sphere-traced on the static map (walls, mapped and unmapped
  obstacles; pedestrians are the next item), capped at ``RAY_RANGE`` = 5 m,
- the nearest ``N_PEDS`` = 3 pedestrians (anywhere in the world, nearest first): position relative to the
  robot and velocity minus the robot's linear velocity, both in the robot frame at t (x forward, y left),
  and a 1 / 0 mask; zeros and mask 0 where the world has fewer.

The MLP (``hidden`` units, two ReLU hidden layers: 46 -> 256 -> 256 -> τF·2 by default; the non-goal inputs
standardized with the training windows' mean / std) is trained exactly like the downstream policies: the
same :class:`~training.downstream.config.DownstreamConfig` (AdamW, lr, weight decay, schedule, batch size,
epochs, grad clip), the same batch order and goal draws (:func:`~training.dataset.loader.make_loader` with
the run seed), MSE on the same normalized τF actions, the epoch with the lowest validation 5 s position MSE
kept. The goal-only baseline is trained by :func:`~training.downstream.loop.train_downstream` itself on the
same split. Both are scored on the same test windows with ``vanp-eval score``'s metric
(:func:`~training.evaluation.score.window_errors`: the authors' ``F.mse_loss`` over both coordinates, m²),
and the ratio goal-only / privileged at 5 s gets a world-clustered paired bootstrap interval
(:func:`~training.evaluation.bootstrap.clustered_reduction`; ratio = 1 / (1 − reduction), a monotone map,
so the percentile interval maps across). :func:`run_privileged` is the whole measurement.
"""

from __future__ import annotations

import copy
import logging
import math
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from export.contract import Contract, cpu_class
from training.dataset.format import Dataset
from training.dataset.windows import FrameCache, WindowIndex
from training.downstream.config import DownstreamConfig
from training.errors import UserError
from training.evaluation.resim import replay
from training.world.rays import ray_cast

log = logging.getLogger(__name__)

N_RAYS = 16
RAY_RANGE = 5.0  # m: depth rays are capped here
N_PEDS = 3
PED_FIELDS = 5  # x, y, vx, vy, mask
GOAL_FEATURES = 3  # goal_features(): distance / 10, cos(bearing), sin(bearing)
PRIVILEGED_KIND = "privileged-mlp"  # checkpoint kind of ``<out>/privileged-mlp.safetensors``
#: Input groups, in the order of :func:`window_inputs`' columns; ``inputs=`` leaves groups out (ablations).
FEATURE_GROUPS = ("goal", "velocity", "rays", "pedestrians")


def group_columns(groups: tuple[str, ...] | list[str], tau_p: int) -> np.ndarray:
    """The :func:`window_inputs` columns of ``groups`` (any order, each once, ``goal`` required) -> (F,) int."""
    unknown = [g for g in groups if g not in FEATURE_GROUPS]
    if unknown or "goal" not in groups or len(set(groups)) != len(groups):
        raise UserError(f"--inputs must name distinct groups of {list(FEATURE_GROUPS)} including goal, got {list(groups)}")
    sizes = {"goal": GOAL_FEATURES, "velocity": 2 * tau_p, "rays": N_RAYS, "pedestrians": N_PEDS * PED_FIELDS}
    start, cols = 0, []
    for g in FEATURE_GROUPS:
        if g in groups:
            cols.append(np.arange(start, start + sizes[g]))
        start += sizes[g]
    return np.concatenate(cols)
TARGET_RATIO = 2.0  # issue 15: goal-only 5 s MSE >= 2x the privileged MLP's


# --------------------------------------------------------------------------------------------
# Privileged features
# --------------------------------------------------------------------------------------------


def ray_bearings(hfov_deg: float | None = None) -> np.ndarray:
    """(N_RAYS,) ray bearings in the robot frame (rad, CCW positive = left), evenly across the horizontal FOV."""
    if hfov_deg is None:
        from training.world.render import CAMERA_HFOV_DEG

        hfov_deg = CAMERA_HFOV_DEG
    half = math.radians(hfov_deg) / 2
    return np.linspace(-half, half, N_RAYS)


def tick_features(sdf: Any, pose: np.ndarray, robot_vel: np.ndarray, ped_pos: np.ndarray, ped_vel: np.ndarray,
                  bearings: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The surroundings at one instant -> ((N_RAYS,) ray depths in m, (N_PEDS * PED_FIELDS,) pedestrians).

    ``sdf``: (R, 2) world points -> (R,) signed distance to the static surfaces; ``pose`` (3,) x, y, yaw;
    ``robot_vel`` (2,) actual (v, ω); ``ped_pos`` / ``ped_vel`` (P, 2) world frame.
    """
    pose = np.asarray(pose, np.float64)
    rel = ray_bearings() if bearings is None else bearings
    rays = ray_cast(sdf, pose[:2], pose[2] + rel, RAY_RANGE)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    to_robot = np.array([[c, s], [-s, c]])  # world -> robot frame (x forward, y left)
    peds = np.zeros((N_PEDS, PED_FIELDS))
    ped_pos = np.asarray(ped_pos, np.float64).reshape(-1, 2)
    if len(ped_pos):
        d = ped_pos - pose[None, :2]  # (P, 2) world frame
        order = np.argsort(np.hypot(d[:, 0], d[:, 1]), kind="stable")[:N_PEDS]
        robot_lin = float(robot_vel[0]) * np.array([c, s])  # the robot's own linear velocity, world frame
        dv = np.asarray(ped_vel, np.float64).reshape(-1, 2)[order] - robot_lin
        peds[: len(order), 0:2] = d[order] @ to_robot.T
        peds[: len(order), 2:4] = dv @ to_robot.T
        peds[: len(order), 4] = 1.0
    return rays, peds.reshape(-1)


@dataclass
class Privileged:
    """Per-tick privileged state of a dataset's replayed trajectories, aligned with its frame cache (global index)."""

    vel: np.ndarray  # (N_frames, 2) actual (v, ω) at each tick
    rays: np.ndarray  # (N_frames, N_RAYS) m
    peds: np.ndarray  # (N_frames, N_PEDS * PED_FIELDS)
    replayed: np.ndarray  # (N_frames,) bool: this tick's trajectory was replayed


def privileged_state(ds: Dataset, cache: FrameCache, splits: list[str]) -> Privileged:
    """Replay every trajectory of ``splits`` of the built-in-world dataset ``ds`` -> :class:`Privileged`."""
    if ds.manifest.source.get("kind") != "sim":
        raise UserError(f"{ds.root}: the privileged baseline needs a built-in-world dataset (its state is re-simulated)")
    total = cache.frames.shape[0]
    out = Privileged(np.zeros((total, 2)), np.zeros((total, N_RAYS)), np.zeros((total, N_PEDS * PED_FIELDS)),
                     np.zeros(total, bool))  # fmt: skip
    records = {r.id: r for r in ds.manifest.trajectories}
    bearings = ray_bearings()
    for split in splits:
        t0 = time.perf_counter()
        for tid in ds.split_ids(split):
            rec = records[tid]
            seed = rec.meta.get("world_seed")
            if seed is None:
                raise UserError(f"{ds.root}: trajectory {tid} has no meta.world_seed; cannot re-simulate it")
            tr = ds.trajectory(tid)
            if tr.gt is None:
                raise UserError(f"{ds.root}: trajectory {tid} has no ground-truth pose to check the re-simulation against")
            o = cache.offsets[tid]
            for k, world in enumerate(replay(int(seed), len(tr), tr.gt)):
                vel = world.robot.vel.copy()
                rays, peds = tick_features(world.layout.static.sdf, world.gt_pose, vel, world.crowd.pos,
                                           world.crowd.vel, bearings)  # fmt: skip
                out.vel[o + k], out.rays[o + k], out.peds[o + k] = vel, rays, peds
            out.replayed[o : o + len(tr)] = True
        log.info("replayed %s split %s: %d trajectories in %.0f s", ds.root, split, len(ds.split_ids(split)),
                 time.perf_counter() - t0)  # fmt: skip
    return out


def cached_state(out: Path, ds: Dataset, cache: FrameCache, splits: list[str]) -> Privileged:
    """:func:`privileged_state`, kept in ``out`` (keyed by the dataset's manifest, the splits and the feature
    sizes) so a rerun into the same ``--out`` skips the replay; written atomically, read without pickle."""
    import io

    from export.atomic import atomic_write_bytes
    from training.dataset.format import manifest_sha256

    key = f"{manifest_sha256(ds.root)[:16]}-{'-'.join(splits)}-r{N_RAYS}-{RAY_RANGE:g}m-p{N_PEDS}"
    path = out / f"privileged-state-{key}.npz"
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            if z["replayed"].shape == (cache.frames.shape[0],):
                log.info("privileged state from %s", path)
                return Privileged(z["vel"], z["rays"], z["peds"], z["replayed"])
    priv = privileged_state(ds, cache, splits)
    buf = io.BytesIO()
    np.savez(buf, vel=priv.vel, rays=priv.rays, peds=priv.peds, replayed=priv.replayed)
    atomic_write_bytes(path, buf.getvalue())
    return priv


def far_goal_switches(ds: Dataset, cache: FrameCache, index: WindowIndex, horizon: int) -> np.ndarray | None:
    """(N,) bool per window of ``index``: the expert's far goal changes within steps t .. t+``horizon`` (it was
    reached, or given up as stuck, and the next one taken), which no input of either baseline (nor a camera)
    reveals. ``None`` for a dataset without logged far goals."""
    far = np.full((cache.frames.shape[0], 2), np.nan)  # world-frame far goal per tick
    for tid in ds.split_ids(index.split):
        tr = ds.trajectory(tid)
        if tr.far_goal is None or tr.gt is None:
            return None
        o, yaw = cache.offsets[tid], tr.gt[:, 2]
        c, s = np.cos(yaw), np.sin(yaw)
        fx, fy = tr.far_goal[:, 0], tr.far_goal[:, 1]  # robot frame of the true pose (x forward, y left)
        far[o : o + len(tr)] = np.stack([tr.gt[:, 0] + c * fx - s * fy, tr.gt[:, 1] + s * fx + c * fy], -1)
    steps = index.centers[:, None] + np.arange(horizon + 1)[None, :]  # (N, τF + 1)
    moved = np.linalg.norm(far[steps] - far[index.centers][:, None], axis=-1)  # (N, τF + 1) m
    return np.nanmax(moved, axis=1) > 0.05  # far goals are metres apart; 5 cm is round-off


def window_inputs(priv: Privileged, centers: np.ndarray, goal: np.ndarray, tau_p: int) -> np.ndarray:
    """(B,) global indices of t + (B, 2) polar goals -> (B, 3 + 2·τP + N_RAYS + N_PEDS·5) MLP inputs.

    Layout: goal features (3) | (v, ω) at t-τP+1 .. t, oldest first (2·τP) | rays (16) | pedestrians (15).
    """
    from training.models import goal_features

    centers = np.asarray(centers, np.int64)
    if not priv.replayed[centers].all():
        raise UserError("a window's trajectory was not replayed (internal: features asked for another split)")
    past = centers[:, None] + np.arange(-tau_p + 1, 1)[None, :]  # (B, τP) oldest first
    g = goal_features(torch.from_numpy(np.asarray(goal, np.float32))).numpy()  # (B, 3)
    vel = priv.vel[past].reshape(len(centers), -1)  # (B, τP, 2) -> (B, 2·τP)
    return np.concatenate([g, vel, priv.rays[centers], priv.peds[centers]], axis=1).astype(np.float32)


# --------------------------------------------------------------------------------------------
# The MLP and its training
# --------------------------------------------------------------------------------------------


class PrivilegedMLP(nn.Module):
    """Pick the used input columns, standardize the non-goal ones, then Linear-ReLU-Linear-ReLU-Linear -> (B, τF, 2)."""

    def __init__(self, columns: np.ndarray, hidden: int, horizon: int, mean: np.ndarray, std: np.ndarray) -> None:
        super().__init__()
        self.horizon = horizon
        n_in = len(columns)
        self.register_buffer("columns", torch.as_tensor(columns, dtype=torch.long))
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))
        self.net = nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, horizon * 2))  # fmt: skip

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, F_all) :func:`window_inputs` -> (B, τF, 2)."""
        return self.net((x[:, self.columns] - self.mean) / self.std).view(-1, self.horizon, 2)


def load_privileged(path: Path | str) -> tuple[PrivilegedMLP, Contract, int]:
    """A ``privileged-mlp.safetensors`` -> (the MLP in eval mode, its contract, τP); :class:`UserError` otherwise.

    Checkpoints written before the contract was stored in them are refused with the command that remakes one.
    """
    from training.checkpoint import load_checkpoint

    ckpt = load_checkpoint(path, kind=PRIVILEGED_KIND)
    if ckpt.contract is None:
        raise UserError(f"{path}: this privileged MLP was saved without its contract (an older vanp); "
                        "rerun `vanp-eval privileged` to make one that can be driven")
    st, contract = ckpt.state, ckpt.contract_obj()
    try:
        model = PrivilegedMLP(st["columns"].numpy(), int(ckpt.config["hidden"]), contract.actions.horizon,
                              st["mean"].numpy(), st["std"].numpy())
        model.load_state_dict(st)
        tau_p = int(ckpt.extra["tau_p"])
    except (KeyError, RuntimeError, ValueError) as exc:
        raise UserError(f"{path}: not a privileged MLP this vanp can read ({exc})") from None
    return model.eval(), contract, tau_p


def slot_inputs(goal: np.ndarray, vel: np.ndarray, rays: np.ndarray, peds: np.ndarray) -> np.ndarray:
    """One closed-loop instant -> (1, F) :func:`window_inputs` row: (2,) polar goal, (τP, 2) true (v, ω) oldest
    first, (N_RAYS,) depths and (N_PEDS * PED_FIELDS,) pedestrians at the slot's frame."""
    tau_p = len(vel)
    priv = Privileged(np.asarray(vel, np.float64), np.tile(rays, (tau_p, 1)), np.tile(peds, (tau_p, 1)),
                      np.ones(tau_p, bool))  # fmt: skip
    return window_inputs(priv, np.array([tau_p - 1]), np.asarray(goal, np.float32)[None], tau_p)


def input_stats(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean / std per input over the training windows; the goal features are left as the policies see them."""
    mean, std = x.mean(0), x.std(0)
    std = np.where(std > 1e-6, std, 1.0)  # a constant input (e.g. an always-present pedestrian's mask)
    mean[:GOAL_FEATURES], std[:GOAL_FEATURES] = 0.0, 1.0
    return mean.astype(np.float32), std.astype(np.float32)


@torch.no_grad()
def predict(model: PrivilegedMLP, priv: Privileged, index: WindowIndex, tau_p: int, batch: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """Every window of ``index`` (its fixed validation / test goal) -> (pred, target), both (N, τF, 2) normalized."""
    model.eval()
    preds, targets = [], []
    for s in range(0, len(index), batch):
        b = index.batch(np.arange(s, min(s + batch, len(index))), images=False)
        x = torch.from_numpy(window_inputs(priv, b["center"], b["goal"], tau_p))
        preds.append(model(x).numpy())
        targets.append(b["actions"])
    return np.concatenate(preds), np.concatenate(targets)


def train_privileged(cfg: DownstreamConfig, train_idx: WindowIndex, val_idx: WindowIndex | None, priv: Privileged,
                     hidden: int, dt: float, inputs: tuple[str, ...] = FEATURE_GROUPS) -> tuple[PrivilegedMLP, dict[str, Any]]:
    """Train the MLP with the downstream recipe of ``cfg`` -> (model with the selected epoch's weights, metrics)."""
    from training.dataset.loader import make_loader
    from training.downstream.loop import light_batches, make_optimizer
    from training.evaluation.score import horizon_labels, trajectory_metrics

    t0 = time.perf_counter()
    seed, tau_p = cfg.run.seed, cfg.model.tau_p
    torch.manual_seed(seed)
    # Input statistics over the training windows at the sent goal (the non-goal inputs do not depend on it).
    b = train_idx.batch(np.arange(len(train_idx)), np.random.default_rng(seed), images=False)
    columns = group_columns(inputs, tau_p)  # the goal group, when used, is always first
    mean, std = input_stats(window_inputs(priv, b["center"], b["goal"], tau_p)[:, columns])
    model = PrivilegedMLP(columns, hidden, cfg.data.n_future, mean, std)
    generator = torch.Generator().manual_seed(seed)
    loader = make_loader(train_idx, cfg.optim.batch_size, seed=seed, generator=generator)  # the policies' batch order
    epochs = cfg.epochs
    total = len(loader) * epochs if cfg.optim.max_steps is None else min(len(loader) * epochs, cfg.optim.max_steps)
    opt, sched = make_optimizer(model, cfg, total)
    select_key = f"mse_pos_{horizon_labels(cfg.data.n_future, dt)[-1][1]}"
    spec = train_idx.action_spec
    best: dict[str, Any] = {"epoch": -1, "val": math.inf, "state": None}
    history, step = [], 0
    for epoch in range(epochs):
        if step >= total:
            break
        model.train()
        losses = []
        for batch in light_batches(loader, train_idx, seed):
            x = torch.from_numpy(window_inputs(priv, batch["center"].numpy(), batch["goal"].numpy(), tau_p))
            loss = nn.functional.mse_loss(model(x), batch["actions"])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.optim.grad_clip > 0:
                nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip)
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
            step += 1
            if step >= total:
                break
        rec: dict[str, float] = {"epoch": epoch, "train_loss": float(np.mean(losses)) if losses else math.nan}
        if val_idx is not None:
            vm = trajectory_metrics(*predict(model, priv, val_idx, tau_p), spec, dt)
            rec[f"val_{select_key}"] = vm[select_key]
            if vm[select_key] < best["val"]:
                best = {"epoch": epoch, "val": vm[select_key], "state": copy.deepcopy(model.state_dict())}
        history.append(rec)
    if cfg.optim.select == "best" and best["state"] is not None:
        model.load_state_dict(best["state"])
    model.eval()
    metrics = {
        "epochs": len(history), "steps": step, "history": history,
        "best_epoch": best["epoch"] if cfg.optim.select == "best" and best["state"] is not None else len(history) - 1,
        "select": f"val {select_key}" if cfg.optim.select == "best" else "last",
        "parameters": int(sum(p.numel() for p in model.parameters())), "inputs": int(len(mean)), "hidden": hidden,
        "wall_s": round(time.perf_counter() - t0, 2),
    }  # fmt: skip
    return model, metrics


# --------------------------------------------------------------------------------------------
# The measurement: both baselines side by side
# --------------------------------------------------------------------------------------------


def run_privileged(data: Path | str, test: Path | str, out: Path | str, *, config: str = "downstream-cpu.yaml",
                   overrides: list[str] | tuple[str, ...] = (), test_split: str = "test", hidden: int = 256,
                   n_boot: int = 10_000, inputs: tuple[str, ...] = FEATURE_GROUPS) -> dict[str, Any]:
    """Train goal-only and the privileged MLP on ``data`` (train / val), score both on ``test`` -> the report.

    Writes ``<out>/goal-only/`` (the goal-only run), ``<out>/privileged-mlp.safetensors``, ``<out>/privileged.json``
    and ``<out>/privileged.md``. ``overrides`` are dotted downstream-config overrides applied to both.
    """
    from dataclasses import replace

    from export.atomic import atomic_write_bytes, atomic_write_json
    from training.checkpoint import Checkpoint, save_checkpoint
    from training.config import load_config, to_dict
    from training.downstream.loop import dataset_contract, make_index, train_downstream
    from training.evaluation.bootstrap import clustered_reduction
    from training.evaluation.score import predict_windows, trajectory_metrics, window_errors, window_groups
    from training.policy_checkpoint import load_policy

    if hidden < 1 or n_boot < 1:
        raise UserError(f"--hidden and --n-boot must be >= 1, got {hidden}, {n_boot}")
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cache_dir = out / "frame-cache"  # never beside a (possibly read-only, shared) dataset
    base = [f"data.root={data}", f"run.runs_dir={out}", f"data.cache_dir={cache_dir}", "run.progress=false"]
    cfg = load_config(DownstreamConfig, config, [*base, *overrides, "model.kind=goal-only", "run.name=goal-only"])
    if not cfg.data.val_split:
        raise UserError("the privileged baseline selects its epoch on validation: data.val_split must be set")
    train_ds, test_ds = Dataset.open(data), Dataset.open(test)
    for ds in (train_ds, test_ds):
        if ds.manifest.source.get("kind") != "sim":
            raise UserError(f"{ds.root}: the privileged baseline needs built-in-world datasets (their state is re-simulated)")
    tau_p = cfg.model.tau_p
    group_columns(inputs, tau_p)  # a bad --inputs is refused before anything runs

    # 1. the windows and their privileged state (first: a changed world is refused before anything trains)
    contract = dataset_contract(train_ds)
    train_cache, test_cache = FrameCache(train_ds, cache_dir), FrameCache(test_ds, cache_dir)
    train_idx = make_index(train_ds, cfg.data.train_split, cfg, train_cache, contract, train=True)
    val_idx = make_index(train_ds, cfg.data.val_split, cfg, train_cache, contract, train=False)
    test_idx = make_index(test_ds, test_split, cfg, test_cache, contract, train=False)
    t = time.perf_counter()
    priv_train = cached_state(out, train_ds, train_cache, [cfg.data.train_split, cfg.data.val_split])
    priv_test = cached_state(out, test_ds, test_cache, [test_split])
    replay_s = time.perf_counter() - t

    # 2. goal-only, by the downstream loop itself, scored on the same test windows
    t = time.perf_counter()
    run = train_downstream(cfg)
    goal_model, goal_contract, goal_meta = load_policy(run / "checkpoints" / "policy.safetensors")
    goal_train_s = time.perf_counter() - t
    if goal_contract.actions != contract.actions or goal_contract.dt != contract.dt:
        raise UserError("internal: goal-only's action limits differ from the dataset's")
    gp = predict_windows(goal_model, test_idx, goal_contract.input.n_frames)

    # 3. the privileged MLP, same recipe and windows
    mlp, mlp_metrics = train_privileged(replace(cfg, run=replace(cfg.run, name="privileged-mlp")), train_idx, val_idx,
                                        priv_train, hidden, contract.dt, tuple(inputs))  # fmt: skip
    # in-sample (training windows at the sent goal) vs validation: how much of the fit is memorized
    fit_idx = make_index(train_ds, cfg.data.train_split, cfg, train_cache, contract, train=False)
    mlp_fit = trajectory_metrics(*predict(mlp, priv_train, fit_idx, tau_p), contract.actions, contract.dt)
    mlp_val = trajectory_metrics(*predict(mlp, priv_train, val_idx, tau_p), contract.actions, contract.dt)
    goal_fit = predict_windows(goal_model, fit_idx, goal_contract.input.n_frames)
    goal_fit_m = trajectory_metrics(goal_fit.pred, goal_fit.target, contract.actions, contract.dt)
    ppred, ptarget = predict(mlp, priv_test, test_idx, tau_p)
    if not np.allclose(ptarget, gp.target):
        raise UserError("internal: the two baselines were scored on different test windows")
    # The goal-only policy's contract (same data, goal definition and action limits): what `vanp-eval drive`
    # needs to hand the MLP its local goal and to read its normalized actions back.
    save_checkpoint(out / "privileged-mlp.safetensors", Checkpoint(
        kind=PRIVILEGED_KIND, state={k: v.detach().cpu() for k, v in mlp.state_dict().items()},
        config={"downstream": to_dict(cfg), "hidden": hidden, "inputs": mlp_metrics["inputs"]},
        contract=goal_contract.to_dict(),
        metrics={k: v for k, v in mlp_metrics.items() if k != "history"},
        extra={"rays": N_RAYS, "ray_range_m": RAY_RANGE, "peds": N_PEDS, "tau_p": tau_p},
    ))  # fmt: skip

    # 4. scores and the ratio
    spec, dt = contract.actions, contract.dt
    groups = window_groups(test_idx)
    errs = {"goal-only": {"5s": window_errors(gp.pred, gp.target, spec, dt), "3s": window_errors(gp.pred, gp.target, spec, dt, 12)},
            "privileged-mlp": {"5s": window_errors(ppred, ptarget, spec, dt), "3s": window_errors(ppred, ptarget, spec, dt, 12)}}  # fmt: skip
    red = clustered_reduction(errs["privileged-mlp"]["5s"], errs["goal-only"]["5s"], groups,
                              model="privileged-mlp", baseline="goal-only", n_boot=n_boot, seed=0)  # fmt: skip

    def ratio(r: float) -> float:
        return 1.0 / (1.0 - r) if r < 1 else math.inf  # goal-only / privileged = 1 / (1 - reduction)

    lower, upper = ratio(red.lower), ratio(red.upper)
    breakdown = None
    switch = far_goal_switches(test_ds, test_cache, test_idx, cfg.data.n_future)
    if switch is not None and 0 < switch.sum() < len(switch) and len(np.unique(groups[~switch])) > 1:
        keep = ~switch
        sub = clustered_reduction(errs["privileged-mlp"]["5s"][keep], errs["goal-only"]["5s"][keep], groups[keep],
                                  model="privileged-mlp", baseline="goal-only", n_boot=n_boot, seed=0)  # fmt: skip
        breakdown = {
            "far_goal_switch_share": float(switch.mean()),
            "goal_only_error_share_in_switch_windows": float(errs["goal-only"]["5s"][switch].sum() / errs["goal-only"]["5s"].sum()),
            "mse_pos_5s": {name: {"switch": float(e["5s"][switch].mean()), "no_switch": float(e["5s"][keep].mean())}
                           for name, e in errs.items()},
            "ratio_5s_no_switch": {"point": float(errs["goal-only"]["5s"][keep].mean() / errs["privileged-mlp"]["5s"][keep].mean()),
                                   "lower": ratio(sub.lower), "upper": ratio(sub.upper), "windows": int(keep.sum())},
        }  # fmt: skip
    point = float(errs["goal-only"]["5s"].mean() / errs["privileged-mlp"]["5s"].mean())
    goal_metrics = goal_meta.metrics
    report: dict[str, Any] = {
        "data": str(data), "test": str(test), "test_split": test_split, "config": config, "overrides": list(overrides),
        "seed": cfg.run.seed, "epochs": cfg.epochs,
        "sizes": {"train_windows": len(train_idx), "val_windows": len(val_idx), "test_windows": int(len(groups)),
                  "train_worlds": len({train_ds.record(t).group for t in train_ds.split_ids(cfg.data.train_split)}),
                  "val_worlds": len({train_ds.record(t).group for t in train_ds.split_ids(cfg.data.val_split)}),
                  "test_worlds": int(len(np.unique(groups)))},
        "goal": {"definition": test_idx.goal_definition, "train": list(cfg.data.goal_lookahead_m)
                 if test_idx.goal_definition in ("planner", "path-distance") else list(cfg.data.goal_horizon),
                 "test": cfg.data.goal_send_m if test_idx.goal_definition in ("planner", "path-distance") else cfg.data.goal_horizon[1]},
        "features": {"used": list(inputs), "goal": GOAL_FEATURES, "velocity_history_steps": tau_p, "rays": N_RAYS, "ray_range_m": RAY_RANGE,
                     "pedestrians": N_PEDS, "inputs": mlp_metrics["inputs"]},
        "models": {
            "goal-only": {"mse_pos_3s": float(errs["goal-only"]["3s"].mean()), "mse_pos_5s": float(errs["goal-only"]["5s"].mean()),
                          "test": trajectory_metrics(gp.pred, gp.target, spec, dt), "best_epoch": goal_metrics.get("best_epoch"),
                          "parameters": goal_metrics.get("parameters", {}).get("trainable"), "train_wall_s": round(goal_train_s, 1),
                          "val_mse_pos_5s": goal_metrics.get("val", {}).get("mse_pos_5s"), "fit_mse_pos_5s": goal_fit_m["mse_pos_5s"]},
            "privileged-mlp": {"mse_pos_3s": float(errs["privileged-mlp"]["3s"].mean()),
                               "mse_pos_5s": float(errs["privileged-mlp"]["5s"].mean()),
                               "test": trajectory_metrics(ppred, ptarget, spec, dt), "best_epoch": mlp_metrics["best_epoch"],
                               "parameters": mlp_metrics["parameters"], "hidden": hidden, "train_wall_s": mlp_metrics["wall_s"],
                               "val_mse_pos_5s": mlp_val["mse_pos_5s"], "fit_mse_pos_5s": mlp_fit["mse_pos_5s"]},
        },
        "ratio_5s": {"point": point, "lower": lower, "upper": upper, "level": red.level, "n_boot": n_boot,
                     "reduction": red.to_json(), "target": TARGET_RATIO, "holds": bool(point >= TARGET_RATIO),
                     "lower_holds": bool(lower >= TARGET_RATIO)},
        "far_goal_breakdown": breakdown,
        "wall_s": {"replay": round(replay_s, 1), "total": round(time.perf_counter() - t0, 1)},
        "host": {"cpus": os.cpu_count(), "python": platform.python_version(), "load_avg": list(os.getloadavg()),
                 "cpu_class": cpu_class(), "torch_threads": torch.get_num_threads()},
    }  # fmt: skip
    atomic_write_json(out / "privileged.json", report)
    atomic_write_bytes(out / "privileged.md", privileged_markdown(report).encode())
    return report


def privileged_markdown(rep: dict[str, Any]) -> str:
    """Both baselines' test MSEs, the ratio with its interval, sizes and wall time."""
    s, r, m = rep["sizes"], rep["ratio_5s"], rep["models"]
    lines = [
        "| model | inputs | parameters | best epoch | 5 s MSE train windows (m²) | 5 s MSE val | test pos MSE 3 s (m²) | test pos MSE 5 s (m²) |",
        "|---|---|--:|--:|--:|--:|--:|--:|",
        f"| goal-only | polar goal | {m['goal-only']['parameters']} | {m['goal-only']['best_epoch']} | "
        f"{m['goal-only']['fit_mse_pos_5s']:.4f} | {m['goal-only']['val_mse_pos_5s']:.4f} | "
        f"{m['goal-only']['mse_pos_3s']:.4f} | {m['goal-only']['mse_pos_5s']:.4f} |",
        f"| privileged-mlp | {_inputs_text(rep['features'])} | "
        f"{m['privileged-mlp']['parameters']} | {m['privileged-mlp']['best_epoch']} | "
        f"{m['privileged-mlp']['fit_mse_pos_5s']:.4f} | {m['privileged-mlp']['val_mse_pos_5s']:.4f} | "
        f"{m['privileged-mlp']['mse_pos_3s']:.4f} | {m['privileged-mlp']['mse_pos_5s']:.4f} |",
        "",
        f"Ratio goal-only / privileged at 5 s: **{r['point']:.2f}** ({r['level']:.0%} world-clustered bootstrap interval "
        f"[{r['lower']:.2f}, {r['upper']:.2f}], {r['n_boot']} draws of the test worlds); target ≥ {r['target']:g}: "
        f"**{'holds' if r['holds'] else 'does not hold'}** (lower bound {'≥' if r['lower_holds'] else '<'} {r['target']:g}).",
        "",
        *_breakdown_lines(rep.get("far_goal_breakdown")),
        f"Sizes: {s['train_worlds']} train / {s['val_worlds']} val worlds ({s['train_windows']} / {s['val_windows']} windows), "
        f"{s['test_worlds']} test worlds ({s['test_windows']} windows); goal `{rep['goal']['definition']}` "
        f"(train {rep['goal']['train']}, test {rep['goal']['test']}); {rep['epochs']} epochs, seed {rep['seed']}. "
        f"Wall time {rep['wall_s']['total']:.0f} s (re-simulation {rep['wall_s']['replay']:.0f} s, goal-only training "
        f"{m['goal-only']['train_wall_s']:.0f} s, MLP training {m['privileged-mlp']['train_wall_s']:.0f} s); "
        f"{rep['host']['cpus']} CPUs, {rep['host']['cpu_class']}, "
        f"load average at the end {', '.join(f'{x:.1f}' for x in rep['host']['load_avg'])}.",
    ]
    return "\n".join(lines) + "\n"


def _breakdown_lines(b: dict[str, Any] | None) -> list[str]:
    if not b:
        return []
    m, r = b["mse_pos_5s"], b["ratio_5s_no_switch"]
    return [
        f"In {b['far_goal_switch_share']:.0%} of the test windows the expert's far goal changes within the 5 s (reached or "
        f"given up, then the next one: nothing in either model's inputs tells where that one is); they hold "
        f"{b['goal_only_error_share_in_switch_windows']:.0%} of goal-only's error. 5 s MSE in those / the other windows: "
        f"goal-only {m['goal-only']['switch']:.4f} / {m['goal-only']['no_switch']:.4f}, privileged-mlp "
        f"{m['privileged-mlp']['switch']:.4f} / {m['privileged-mlp']['no_switch']:.4f} m²; ratio on the other "
        f"{r['windows']} windows {r['point']:.2f} [{r['lower']:.2f}, {r['upper']:.2f}].",
        "",
    ]


def _inputs_text(f: dict[str, Any]) -> str:
    parts = {"goal": "goal", "velocity": f"true (v, ω) × {f['velocity_history_steps']}",
             "rays": f"{f['rays']} rays (≤ {f['ray_range_m']:g} m)", "pedestrians": f"nearest {f['pedestrians']} pedestrians"}
    return " + ".join(parts[g] for g in f.get("used", FEATURE_GROUPS))
