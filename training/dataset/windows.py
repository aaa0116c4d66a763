"""Samples built on the fly: windows over trajectories, the curation filter, and the frame cache.

A window at current step ``t`` of a trajectory holds
- the τP past frames ``t-τP+1 .. t`` (oldest first),
- the τF future actions ``t .. t+τF-1`` (normalized per the contract's affine map),
- the goal image at ``t+τF`` (the pretext's Z^g target),
- the local goal, polar (distance m, bearing rad) in the robot frame at ``t``, by definition
  (``WindowConfig.goal``; the same names as the contract's ``goal.definition``):
  ``planner`` — the point L metres along the global planner's logged route to the far goal (the far
  goal when nearer; needs a dataset with ``route_x/route_y``, as the built-in world writes);
  ``path-distance`` — the point where the recorded odometry path from ``t`` has covered L metres
  (a window whose remaining path is shorter uses the trajectory's last pose and is counted as
  ``goal_short``); ``paper`` — the odometry position ``h`` steps ahead; ``reference`` — the same,
  with ``h`` drawn in ``goal_horizon`` (the model normalizes the pair inside its graph).
  L is drawn per window in ``goal_lookahead_m``, h in ``goal_horizon`` (fixed when lo == hi);
  ``goal_chord_margin_m`` (``planner`` only, built-in-world datasets): the point is pulled back to the
  farthest route sample whose straight chord from the robot keeps its radius plus this margin from the
  planner's map (the world layout rebuilt from each trajectory's seed, :mod:`training.world.layouts`),
  the line-of-sight goal ``vanp-eval drive --goal-chord-margin`` hands a robot;
  ``auto`` is ``planner`` for a dataset with plans and ``paper`` for one without (older datasets).
So a trajectory of n steps yields ``n - τP - τF + 1`` windows (none if shorter than τP + τF).

Curation drops windows the paper's limitations section warns about and counts them by reason:
``static`` (no intra-frame change across the history), ``standstill`` (the robot neither drives nor
turns over the future), ``reverse`` (it backs up).

Frames are decoded once per dataset into a uint8 memmap at the model size, so a batch is a handful
of fancy-indexing copies and training is never loader-bound.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from export.atomic import atomic_write_bytes, atomic_write_with
from export.contract import GOAL_DEFINITIONS, ActionSpec, normalize_actions, odometry_velocity, polar_goal
from training.dataset.format import Dataset
from training.errors import DatasetError

CURATION_REASONS = ("static", "standstill", "reverse")
GOAL_CHOICES = ("auto", *GOAL_DEFINITIONS)
ROUTE_STEP_KEY = "route_step_m"  # manifest.provenance.local_goal: arclength between route samples


@dataclass(frozen=True)
class WindowConfig:
    """Window geometry and curation thresholds."""

    n_past: int = 6  # τP frames of history
    n_future: int = 20  # τF future actions
    goal_horizon: tuple[int, int] = (20, 20)  # paper / reference: goal this many steps ahead, sampled in [lo, hi]
    goal: str = "auto"  # one of GOAL_CHOICES (see the module docstring)
    goal_lookahead_m: tuple[float, float] = (5.0, 5.0)  # planner / path-distance: L, sampled in [lo, hi]
    goal_chord_margin_m: float | None = None  # planner: pull the point back to a clear chord (None: the plain point)
    curate: bool = True
    min_frame_change: float = 0.5  # mean |Δpixel| (0..255) between consecutive frames; below = static
    standstill_v: float = 0.05  # m/s: mean |v| over the future below this ...
    standstill_w: float = 0.05  # rad/s: ... and mean |ω| below this = standstill
    reverse_v: float = -0.05  # m/s: any future v below this = reverse

    def __post_init__(self) -> None:
        if self.n_past < 1 or self.n_future < 1:
            raise DatasetError(f"window sizes must be >= 1, got n_past={self.n_past}, n_future={self.n_future}")
        lo, hi = self.goal_horizon
        if not (1 <= lo <= hi <= self.n_future):
            raise DatasetError(f"goal_horizon must satisfy 1 <= lo <= hi <= n_future, got {self.goal_horizon}")
        if self.goal not in GOAL_CHOICES:
            raise DatasetError(f"goal must be one of {GOAL_CHOICES}, got {self.goal!r}")
        llo, lhi = self.goal_lookahead_m
        if not (0 < llo <= lhi):
            raise DatasetError(f"goal_lookahead_m must satisfy 0 < lo <= hi, got {self.goal_lookahead_m}")
        if self.goal_chord_margin_m is not None:
            if not self.goal_chord_margin_m >= 0:
                raise DatasetError(f"goal_chord_margin_m must be >= 0 (metres) or None, got {self.goal_chord_margin_m}")
            if self.goal not in ("auto", "planner"):
                raise DatasetError(f"goal_chord_margin_m needs the planner goal (goal: planner), not {self.goal!r}")


def window_steps(n: int, n_past: int, n_future: int) -> np.ndarray:
    """Current-step indices ``t`` with a full window in a trajectory of ``n`` steps (may be empty)."""
    first, last = n_past - 1, n - 1 - n_future
    return np.arange(first, last + 1) if last >= first else np.zeros(0, np.int64)


# --------------------------------------------------------------------------------------------
# Frame cache
# --------------------------------------------------------------------------------------------


class FrameCache:
    """All frames of a dataset decoded once into a uint8 memmap (N, H, W, 3), plus per-frame change."""

    def __init__(self, ds: Dataset, cache_dir: Path | None = None, verify: bool = True) -> None:
        self.ds = ds
        h, w = ds.manifest.image_height, ds.manifest.image_width
        ids = ds.ids
        lengths = [ds.record(i).length for i in ids]
        self.offsets = dict(zip(ids, np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(int).tolist(), strict=True))
        total = int(sum(lengths))
        key = hashlib.sha256((ds.root / "manifest.json").read_bytes()).hexdigest()[:16]
        cache_dir = Path(cache_dir) if cache_dir else _default_cache_dir(ds.root)
        path = cache_dir / f"frames-{h}x{w}-{key}.u8"
        change_path = cache_dir / f"change-{key}.npy"
        if not (path.is_file() and path.stat().st_size == total * h * w * 3 and change_path.is_file()):
            self._build(path, change_path, ids, total, h, w, verify)
        self.frames = np.memmap(path, dtype=np.uint8, mode="r", shape=(total, h, w, 3))
        self.change = np.load(change_path, allow_pickle=False)  # (N,) mean |Δ| to previous frame

    def _build(self, path: Path, change_path: Path, ids: list[str], total: int, h: int, w: int, verify: bool) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        change = np.zeros(total, np.float32)

        def fill(tmp: Path) -> None:
            mm = np.memmap(tmp, dtype=np.uint8, mode="w+", shape=(max(total, 1), h, w, 3))
            for tid in ids:
                frames = self.ds.read_frames(tid, verify=verify)
                o = self.offsets[tid]
                mm[o : o + len(frames)] = frames
                if len(frames) > 1:
                    diff = np.abs(frames[1:].astype(np.int16) - frames[:-1].astype(np.int16))
                    change[o + 1 : o + len(frames)] = diff.reshape(len(frames) - 1, -1).mean(axis=1)
                    change[o] = change[o + 1]
            mm.flush()
            del mm

        atomic_write_with(path, fill)

        import io

        buf = io.BytesIO()
        np.save(buf, change)
        atomic_write_bytes(change_path, buf.getvalue())


def _default_cache_dir(root: Path) -> Path:
    d = Path(root) / ".cache"
    try:
        d.mkdir(exist_ok=True)
        if os.access(d, os.W_OK):
            return d
    except OSError:
        pass
    return Path(tempfile.gettempdir()) / "vanp-cache" / hashlib.sha256(str(root).encode()).hexdigest()[:12]


# --------------------------------------------------------------------------------------------
# Window index
# --------------------------------------------------------------------------------------------


@dataclass
class CurationReport:
    """Window counts: kept, and dropped by reason."""

    total: int
    kept: int
    dropped: dict[str, int]
    too_short: int  # trajectories shorter than one window
    goal: str = "paper"  # the local-goal definition the windows carry
    goal_short: int = 0  # path-distance: kept windows whose remaining path is shorter than the largest L

    def to_json(self) -> dict[str, Any]:
        """Plain dict."""
        return asdict(self)


class WindowIndex:
    """The windows of one split: ``(global frame index of t, trajectory, t)`` per kept window.

    Holds every trajectory's pose and normalized actions in flat arrays aligned with the frame
    cache, so building a batch is vectorized numpy.
    """

    def __init__(
        self,
        ds: Dataset,
        split: str,
        cfg: WindowConfig,
        action_spec: ActionSpec,
        cache: FrameCache | None = None,
    ) -> None:
        self.ds, self.cfg, self.split = ds, cfg, split
        self.action_spec = action_spec
        self.cache = cache if cache is not None else FrameCache(ds)
        total_frames = self.cache.frames.shape[0]
        # Per-frame arrays (total_frames, ...) a trainer attaches; batch() gathers them at the history frames.
        self.frame_extras: dict[str, np.ndarray] = {}
        self.pose = np.zeros((total_frames, 3), np.float64)
        self.actions = np.zeros((total_frames, 2), np.float32)  # normalized
        self.raw_actions = np.zeros((total_frames, 2), np.float32)  # physical
        ids = ds.split_ids(split)
        self.ids = list(ids)
        self.goal_definition = self._resolve_goal(ds, ids, cfg)
        if self.goal_definition == "planner":
            self.route_step = float(ds.manifest.provenance.get("local_goal", {}).get(ROUTE_STEP_KEY, 0.25))
            self.route: np.ndarray | None = None
        # path-distance: odometry arclength from each trajectory's start, and each step's trajectory end
        # (the last flat index of its trajectory).
        self.arclen = np.zeros(total_frames, np.float64)
        self.traj_end = np.zeros(total_frames, np.int64)
        short = 0
        rows: list[np.ndarray] = []
        reasons: Counter[str] = Counter()
        total = too_short = 0
        for tid in ids:
            traj = ds.trajectory(tid)
            o = self.cache.offsets[tid]
            n = len(traj)
            self.pose[o : o + n] = traj.pose
            self.raw_actions[o : o + n] = traj.actions
            self.actions[o : o + n] = normalize_actions(traj.actions, action_spec)
            if self.goal_definition == "planner":
                assert traj.route is not None
                if self.route is None:
                    self.route = np.zeros((total_frames, traj.route.shape[1], 2), np.float32)
                if traj.route.shape[1] != self.route.shape[1]:
                    raise DatasetError(f"{ds.root / tid}: route has {traj.route.shape[1]} samples, others "
                                       f"{self.route.shape[1]}")
                self.route[o : o + n] = traj.route
            seg = np.hypot(*np.diff(traj.pose[:, :2], axis=0).T)
            self.arclen[o : o + n] = np.concatenate([[0.0], np.cumsum(seg)])
            self.traj_end[o : o + n] = o + n - 1
            steps = window_steps(n, cfg.n_past, cfg.n_future)
            if len(steps) == 0:
                too_short += 1
                continue
            total += len(steps)
            keep = np.ones(len(steps), bool)
            if cfg.curate:
                for reason, mask in self._curation_masks(traj.v, traj.w, o, steps).items():
                    reasons[reason] += int((mask & keep).sum())
                    keep &= ~mask
            rows.append(o + steps[keep])
            if self.goal_definition == "path-distance":
                remaining = self.arclen[o + n - 1] - self.arclen[o + steps[keep]]
                short += int((remaining < cfg.goal_lookahead_m[1]).sum())
        self.centers = np.concatenate(rows).astype(np.int64) if rows else np.zeros(0, np.int64)
        # (total_frames, K) whether each route sample's chord from the robot is clear (goal_chord_margin_m).
        self.route_clear: np.ndarray | None = None
        if cfg.goal_chord_margin_m is not None:
            if self.goal_definition != "planner":
                raise DatasetError(f"{ds.root}: goal_chord_margin_m needs the planner goal; this dataset's goal is "
                                   f"{self.goal_definition!r} (no planner routes)")
            self.route_clear = self._route_clear(ds, ids, cfg.goal_chord_margin_m)
        if self.goal_definition == "planner" and self.route is not None:
            reach = (self.route.shape[1] - 1) * self.route_step
            if cfg.goal_lookahead_m[1] > reach + 1e-9:
                raise DatasetError(f"{ds.root}: goal_lookahead_m up to {cfg.goal_lookahead_m[1]} m, but the dataset's "
                                   f"routes reach {reach:g} m")
        self.report = CurationReport(
            total=total, kept=len(self.centers), dropped={r: reasons.get(r, 0) for r in CURATION_REASONS},
            too_short=too_short, goal=self.goal_definition, goal_short=short,
        )
        if len(self.centers) == 0:
            raise DatasetError(
                f"{ds.root}: split {split!r} has no windows of {cfg.n_past}+{cfg.n_future} steps "
                f"({too_short} trajectories too short, {total - self.report.kept} windows curated away)"
            )

    def attach_velocity(self, key: str = "velocity") -> None:
        """Attach each frame's odometry (v, ω) (:func:`~export.contract.odometry_velocity` over its trajectory's
        poses), normalized with the action limits, as the frame extra ``key``: ``batch()`` then carries
        (B, τP, 2) for a policy with ``velocity_input``."""
        vel = np.zeros((len(self.pose), 2), np.float32)
        dt = 1.0 / float(self.ds.manifest.rate_hz)
        for tid in self.ids:
            o = self.cache.offsets[tid]
            n = int(self.traj_end[o]) - o + 1
            vel[o : o + n] = normalize_actions(odometry_velocity(self.pose[o : o + n], dt), self.action_spec)
        self.frame_extras[key] = vel

    def _route_clear(self, ds: Dataset, ids: list[str], margin_m: float) -> np.ndarray:
        """(total_frames, K) bool: each logged route sample's chord from the true pose, clear of the planner's map."""
        from training.world.env import World
        from training.world.layouts import trajectory_layout, world_config_of
        from training.world.local_goal import route_chords_clear
        from training.world.robot import RobotLimits

        assert self.route is not None
        out = np.ones(self.route.shape[:2], bool)
        # Only samples up to the longest L drawn (and the one past it) are ever asked about.
        k = min(int(np.ceil(self.cfg.goal_lookahead_m[1] / self.route_step)) + 2, self.route.shape[1])
        world = World(world_config_of(ds))
        for tid in ids:
            layout, gt = trajectory_layout(world, ds, tid, "goal_chord_margin_m (data.goal_chord_margin_m)")
            o = self.cache.offsets[tid]
            out[o : o + len(gt), :k] = route_chords_clear(layout.planner_map, gt, self.route[o : o + len(gt), :k],
                                                          RobotLimits().radius + margin_m)
        return out

    @staticmethod
    def _resolve_goal(ds: Dataset, ids: list[str], cfg: WindowConfig) -> str:
        """``auto`` -> planner (dataset with plans) or paper; ``planner`` on a dataset without plans is an error."""
        has_plan = all(ds.trajectory(t).route is not None for t in ids[:1]) and bool(ids)
        if cfg.goal == "auto":
            return "planner" if has_plan else "paper"
        if cfg.goal == "planner" and not has_plan:
            raise DatasetError(f"{ds.root}: goal 'planner' needs the global planner's routes (route_x/route_y in "
                               "arrays.npz, written by vanp-data synth); use goal 'path-distance' for a dataset without")
        return cfg.goal

    def _goal(self, c: np.ndarray, rng: np.random.Generator | None) -> tuple[np.ndarray, np.ndarray]:
        """(B,) centres -> (B, 2) polar goals and (B,) their parameter (L in m, or h in steps)."""
        cfg = self.cfg
        if self.goal_definition in ("planner", "path-distance"):
            lo, hi = cfg.goal_lookahead_m
            lookahead = np.full(len(c), hi) if lo == hi else (rng or np.random.default_rng()).uniform(lo, hi, len(c))
            if self.goal_definition == "planner":
                assert self.route is not None
                u = np.minimum(lookahead / self.route_step, self.route.shape[1] - 1)  # sample index along the route
                i = np.minimum(np.floor(u).astype(np.int64), self.route.shape[1] - 2)
                f = (u - i)[:, None]
                xy = (1 - f) * self.route[c, i] + f * self.route[c, i + 1]  # (B, 2) robot frame at t
                if self.route_clear is not None:
                    xy = self._visible(c, u, i, xy)
                goal = polar_goal(np.zeros((len(c), 3)), xy)
            else:
                target = self.arclen[c] + lookahead
                k = np.empty(len(c), np.int64)  # first pose at or past L along the path (or the trajectory's last)
                for b in range(len(c)):
                    end = int(self.traj_end[c[b]])
                    k[b] = c[b] + int(np.searchsorted(self.arclen[c[b] : end + 1], target[b], side="left"))
                k = np.minimum(k, self.traj_end[c])
                j = np.maximum(k - 1, c)
                span = self.arclen[k] - self.arclen[j]
                f = np.where(span > 1e-12, np.clip((target - self.arclen[j]) / np.maximum(span, 1e-12), 0, 1), 1.0)
                xy = (1 - f)[:, None] * self.pose[j, :2] + f[:, None] * self.pose[k, :2]
                goal = polar_goal(self.pose[c], xy)
            return goal, lookahead.astype(np.float32)
        lo, hi = cfg.goal_horizon
        h = np.full(len(c), hi) if lo == hi else (rng or np.random.default_rng()).integers(lo, hi + 1, size=len(c))
        return polar_goal(self.pose[c], self.pose[c + h, :2]), h.astype(np.float32)

    def _visible(self, c: np.ndarray, u: np.ndarray, i: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """The planner point pulled back to a clear chord: (B,) centres, fractional and floor sample indices, (B, 2).

        The point at L stays when the chords to both route samples around it are clear; otherwise the farthest
        sample below L with a clear chord, and sample 1 (one route step ahead) when none is
        (:meth:`~training.world.local_goal.RoutePlanner.visible_point`'s rule on the logged route's samples).
        """
        assert self.route is not None and self.route_clear is not None
        clear = self.route_clear[c]  # (B, K)
        k = np.arange(clear.shape[1])[None, :]  # (1, K)
        upper = np.minimum(np.ceil(u - 1e-9).astype(np.int64), clear.shape[1] - 1)  # (B,)
        keep = clear[np.arange(len(c)), i] & clear[np.arange(len(c)), upper]
        below = np.where(clear & (k >= 1) & (k <= i[:, None]), k, 0).max(axis=1)  # (B,) 0 = none clear
        j = np.where(below >= 1, below, 1)
        return np.where(keep[:, None], xy, self.route[c, j])

    def _curation_masks(self, v: np.ndarray, w: np.ndarray, offset: int, steps: np.ndarray) -> dict[str, np.ndarray]:
        cfg = self.cfg
        fut = steps[:, None] + np.arange(cfg.n_future)[None, :]  # (W, τF) future step indices
        past = steps[:, None] - np.arange(cfg.n_past - 1)[None, :]  # (W, τP-1) frames whose change vs previous counts
        change = self.cache.change[offset + past].max(axis=1) if cfg.n_past > 1 else np.full(len(steps), np.inf)
        return {
            "static": change < cfg.min_frame_change,
            "standstill": (np.abs(v[fut]).mean(axis=1) < cfg.standstill_v) & (np.abs(w[fut]).mean(axis=1) < cfg.standstill_w),
            "reverse": v[fut].min(axis=1) < cfg.reverse_v,
        }

    def __len__(self) -> int:
        return len(self.centers)

    def batch(
        self, indices: np.ndarray, rng: np.random.Generator | None = None, images: bool = True
    ) -> dict[str, np.ndarray]:
        """Assemble windows ``indices`` (positions in this index) into numpy arrays.

        Returns ``frames`` (B, τP, H, W, 3) uint8, ``goal_image`` (B, H, W, 3) uint8, ``actions``
        (B, τF, 2) float32 normalized, ``goal`` (B, 2) float32 (distance m, bearing rad), ``goal_param``
        (B,) float32 (the goal's L in m, or h in steps; its definition is ``self.goal_definition``),
        ``center`` (B,) int64 global frame index of t, and each of :attr:`frame_extras` at the history frames
        (B, τP, ...). ``images=False`` leaves out the two image arrays (for
        training on precomputed frame embeddings, where copying pixels would be the main cost).
        """
        cfg = self.cfg
        c = self.centers[np.asarray(indices, np.int64)]  # (B,)
        past = c[:, None] + np.arange(-cfg.n_past + 1, 1)[None, :]  # (B, τP) oldest first
        fut = c[:, None] + np.arange(cfg.n_future)[None, :]  # (B, τF)
        goal, param = self._goal(c, rng)
        out = {"actions": self.actions[fut], "goal": goal.astype(np.float32), "goal_param": param, "center": c}
        if images:
            out["frames"] = np.asarray(self.cache.frames[past])
            out["goal_image"] = np.asarray(self.cache.frames[c + cfg.n_future])
        for key, per_frame in self.frame_extras.items():
            out[key] = per_frame[past]  # (B, τP, ...)
        return out

    def summary(self) -> str:
        """One line for logs."""
        return f"split={self.split} windows={len(self)} curation={json.dumps(self.report.to_json())}"
