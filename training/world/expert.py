"""The expert driver: a global grid planner, a dynamic-window local planner, goals ahead, stuck recovery.

- **Global planner.** A 0.25 m grid over the arena; cells closer than the robot radius to a
  static surface are blocked, cells inside the inflation band (radius + 0.15 m) are heavily
  penalized, and every edge is clearance-weighted. One Dijkstra run *from the goal*
  (``scipy.sparse.csgraph``) gives the cost-to-go of every cell and, through the predecessor
  tree, the optimal (A*-equivalent) path from wherever the robot is, so no re-planning is needed
  when the local planner swerves.
- **Local planner (DWA).** 7 x 15 (v, ω) commands are rolled out for 2 s through the robot's own
  lag and acceleration model; rollouts that come within 5 cm of a static surface or 10 cm of a
  pedestrian's constant-velocity prediction are rejected. Cost = cost-to-go at the rollout's end
  + heading error towards a lookahead point 2 m along the path + lost speed + clearance penalties
  + a small smoothness term. Ties break by ``argmin`` order; nothing reads global random state.
- **Goals** are drawn 6-14 m ahead, within ±75° of the heading, in free space and reachable;
  a goal is reached within 0.7 m. A robot that moved less than 0.5 m in 3 s (deadlock), or whose
  best cost-to-go has not improved by 0.5 m in 8 s (livelock: orbiting), is stuck and gets a new
  goal; the old one counts as failed (without this rule the prototype deadlocked in 5 of 24 runs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from export.contract import wrap_angle
from training.world.pedestrians import PED_RADIUS, Crowd
from training.world.robot import Robot, arc_step, lag_step
from training.world.scene import StaticMap

GRID_RES = 0.25  # m
INFLATION = 0.15  # m beyond the robot radius
LOOKAHEAD = 2.0  # m along the path
GOAL_TOLERANCE = 0.7  # m
STUCK_TICKS = 12  # 3 s at 4 Hz
STUCK_PROGRESS = 0.5  # m moved in STUCK_TICKS / m of cost-to-go gained in LIVELOCK_TICKS
LIVELOCK_TICKS = 32  # 8 s
STATIC_MARGIN = 0.05  # m: a DWA rollout closer than this to a static surface is rejected
PED_MARGIN = 0.10  # m: ... or than this to a pedestrian's prediction


class GridPlanner:
    """Clearance-weighted 8-connected grid over the arena; cost-to-go fields from a goal."""

    def __init__(self, static: StaticMap, robot_radius: float) -> None:
        a = static.arena_half
        self.n = int(round(2 * a / GRID_RES))
        self.origin = -a
        c = self.origin + GRID_RES * (np.arange(self.n) + 0.5)
        gx, gy = np.meshgrid(c, c, indexing="ij")  # (n, n): cell (i, j) at (c[i], c[j])
        self.centers = np.stack([gx, gy], axis=-1)  # (n, n, 2)
        sdf = static.sdf(self.centers)
        self.free = sdf > robot_radius + 0.02
        inflate = robot_radius + INFLATION
        penalty = 1.0 + 3.0 * np.exp(-np.maximum(sdf - inflate, 0.0) / 0.35) + 20.0 * (sdf < inflate)
        idx = np.arange(self.n * self.n).reshape(self.n, self.n)
        rows, cols, weights = [], [], []
        for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
            i0, i1 = max(0, -di), self.n - max(0, di)
            j0, j1 = max(0, -dj), self.n - max(0, dj)
            a_sl = (slice(i0, i1), slice(j0, j1))
            b_sl = (slice(i0 + di, i1 + di), slice(j0 + dj, j1 + dj))
            ok = self.free[a_sl] & self.free[b_sl]
            length = GRID_RES * np.hypot(di, dj)
            rows.append(idx[a_sl][ok])
            cols.append(idx[b_sl][ok])
            weights.append(length * 0.5 * (penalty[a_sl][ok] + penalty[b_sl][ok]))
        r, cl, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(weights)
        self.graph = coo_matrix((w, (r, cl)), shape=(self.n * self.n, self.n * self.n)).tocsr()

    def cell(self, xy: np.ndarray) -> tuple[int, int]:
        """Grid cell containing a point (clamped to the grid)."""
        i = int(np.clip(np.floor((xy[0] - self.origin) / GRID_RES), 0, self.n - 1))
        j = int(np.clip(np.floor((xy[1] - self.origin) / GRID_RES), 0, self.n - 1))
        return i, j

    def plan(self, goal_xy: np.ndarray) -> CostToGo:
        """Cost-to-go field and predecessor tree rooted at the goal's cell."""
        gi, gj = self.cell(goal_xy)
        dist, pred = dijkstra(self.graph, directed=False, indices=gi * self.n + gj, return_predecessors=True)
        return CostToGo(self, np.asarray(goal_xy, np.float64), dist.reshape(self.n, self.n), pred)


@dataclass
class CostToGo:
    """One goal's cost-to-go (m, clearance-weighted) over the grid."""

    grid: GridPlanner
    goal: np.ndarray
    dist: np.ndarray  # (n, n), inf where unreachable
    pred: np.ndarray  # (n*n,) next cell towards the goal, -9999 at the root / unreachable

    def __post_init__(self) -> None:
        finite = np.isfinite(self.dist)
        big = (self.dist[finite].max() if finite.any() else 0.0) + 20.0
        # Blocked cells next to reachable ones get their neighbour's cost + 0.5 m (three rings), so the
        # field stays smooth where a swerving robot or a rollout grazes an obstacle's inflation band.
        filled = np.where(finite, self.dist, np.inf)
        for _ in range(3):
            pad = np.pad(filled, 1, constant_values=np.inf)
            n = filled.shape[0]
            neigh = np.min([pad[1 + di : 1 + di + n, 1 + dj : 1 + dj + n]
                            for di in (-1, 0, 1) for dj in (-1, 0, 1)], axis=0)
            filled = np.where(np.isfinite(filled), filled, neigh + 0.5)
        self._filled = np.where(np.isfinite(filled), filled, big)

    def at(self, points: np.ndarray) -> np.ndarray:
        """Bilinear cost-to-go at (..., 2) points; unreachable cells count as very expensive."""
        g = self.grid
        u = (points[..., 0] - g.origin) / GRID_RES - 0.5
        v = (points[..., 1] - g.origin) / GRID_RES - 0.5
        i0 = np.clip(np.floor(u).astype(int), 0, g.n - 2)
        j0 = np.clip(np.floor(v).astype(int), 0, g.n - 2)
        fu = np.clip(u - i0, 0.0, 1.0)
        fv = np.clip(v - j0, 0.0, 1.0)
        f = self._filled
        return ((1 - fu) * (1 - fv) * f[i0, j0] + fu * (1 - fv) * f[i0 + 1, j0]
                + (1 - fu) * fv * f[i0, j0 + 1] + fu * fv * f[i0 + 1, j0 + 1])

    def reachable_from(self, xy: np.ndarray) -> bool:
        """Whether the cell of ``xy`` (or a neighbour) connects to the goal."""
        return self._start_cell(xy) is not None

    def _start_cell(self, xy: np.ndarray) -> int | None:
        g = self.grid
        i, j = g.cell(xy)
        best, best_d = None, np.inf
        for di in (-1, 0, 1):  # the robot may stand in a blocked cell after swerving: use a neighbour
            for dj in (-1, 0, 1):
                a, b = i + di, j + dj
                if 0 <= a < g.n and 0 <= b < g.n and np.isfinite(self.dist[a, b]):
                    d = self.dist[a, b] + (0.0 if di == dj == 0 else 0.3)
                    if d < best_d:
                        best, best_d = a * g.n + b, d
        return best

    def lookahead(self, xy: np.ndarray, distance: float = LOOKAHEAD) -> np.ndarray:
        """The point ``distance`` metres along the optimal path from ``xy`` (or the goal, if nearer)."""
        g = self.grid
        node = self._start_cell(xy)
        if node is None:
            return self.goal.copy()
        prev = np.asarray(xy, np.float64)
        travelled = 0.0
        centers = g.centers.reshape(-1, 2)
        for _ in range(4 * g.n):
            nxt = int(self.pred[node])
            if nxt < 0:
                break
            node = nxt
            p = centers[node]
            travelled += float(np.hypot(*(p - prev)))
            prev = p
            if travelled >= distance:
                return p.copy()
        return self.goal.copy()


@dataclass
class ExpertStats:
    """Goal bookkeeping of one run."""

    goals_reached: int = 0
    goals_failed: int = 0  # abandoned after being stuck

    @property
    def success_rate(self) -> float:
        """Reached / (reached + failed); 1.0 when no goal was finished."""
        done = self.goals_reached + self.goals_failed
        return self.goals_reached / done if done else 1.0


class Expert:
    """Privileged driver (sees ground truth, like a human teleoperator) producing 4 Hz commands."""

    def __init__(self, static: StaticMap, robot: Robot, crowd: Crowd, rng: np.random.Generator,
                 goals: np.ndarray | None = None, static_margin: float = STATIC_MARGIN,
                 ped_margin: float = PED_MARGIN) -> None:
        """``goals``: far goals to visit in order (a ``World``'s ``far_goals``); once they are used up, or
        without them, goals are drawn ahead of the robot as it goes. ``static`` is what the expert sees:
        every surface, unmapped obstacles included (it is privileged, like a human teleoperator).
        ``static_margin`` / ``ped_margin``: the clearance (m) below which a rollout is rejected."""
        self.static_margin, self.ped_margin = static_margin, ped_margin
        self._queue = [np.asarray(g, np.float64) for g in (goals if goals is not None else [])]
        self.static = static
        self.robot = robot
        self.crowd = crowd
        self.rng = rng
        self.limits = robot.limits
        self.planner = GridPlanner(static, robot.limits.radius)
        self.stats = ExpertStats()
        lim = self.limits
        vv, ww = np.meshgrid(np.linspace(lim.v_min if lim.v_min > 0 else 0.0, lim.v_max, 7),
                             np.linspace(-lim.w_max, lim.w_max, 15), indexing="ij")
        self._cand = np.stack([vv.ravel(), ww.ravel()], axis=-1)  # (K, 2) commands
        self._times = 0.1 * (np.arange(20) + 1)  # rollout sample times (s)
        self._history: list[tuple[float, float, float]] = []  # (cost-to-go, x, y) per tick of this goal
        self._last_w = 0.0
        self.field: CostToGo | None = None
        self._new_goal()

    @property
    def goal(self) -> np.ndarray:
        """Current goal (world frame)."""
        assert self.field is not None
        return self.field.goal

    @classmethod
    def for_world(cls, world, **margins: float) -> Expert:  # noqa: ANN001 - training.world.env.World (a circular import)
        """The expert of a reset ``World``: its full static view, robot, crowd, expert stream and far goals
        (``margins``: ``static_margin`` / ``ped_margin``)."""
        return cls(world.layout.static, world.robot, world.crowd, world.streams["expert"], goals=world.far_goals,
                   **margins)

    def _new_goal(self) -> None:
        pose = self.robot.pose
        r = self.limits.radius
        while self._queue:
            goal = self._queue.pop(0)
            field = self.planner.plan(goal)
            if field.reachable_from(pose[:2]):
                self.field = field
                self._history = []
                return
        attempts = ((np.radians(75.0), 6.0, 14.0, 25), (np.pi, 4.0, 14.0, 25), (np.pi, 1.5, 20.0, 50))
        for half_angle, dmin, dmax, tries in attempts:
            for _ in range(tries):
                ang = pose[2] + self.rng.uniform(-half_angle, half_angle)
                dist = self.rng.uniform(dmin, dmax)
                goal = pose[:2] + dist * np.array([np.cos(ang), np.sin(ang)])
                if self.static.sdf(goal) < r + 0.5:
                    continue
                field = self.planner.plan(goal)
                if field.reachable_from(pose[:2]) and field.at(pose[:2]) < 2.5 * dist + 2.0:
                    self.field = field
                    self._history = []
                    return
        # Last resort: any free cell reachable from here, drawn uniformly (cost-to-go rooted at the robot).
        around = self.planner.plan(pose[:2])
        g = self.planner
        ok = np.isfinite(around.dist) & (around.dist > 3.0) & (self.static.sdf(g.centers) >= r + 0.5)
        cells = np.flatnonzero(ok.ravel())
        if len(cells) == 0:
            raise RuntimeError(f"no reachable goal from {pose[:2]} (the robot is boxed in)")
        goal = g.centers.reshape(-1, 2)[cells[int(self.rng.integers(len(cells)))]]
        self.field = self.planner.plan(goal)
        self._history = []

    def update_goal(self) -> None:
        """Goal bookkeeping for this tick: a reached goal or a stuck robot gets a new goal.

        :meth:`act` calls it; a closed-loop evaluation driving its own policy can call it alone to get
        the expert's goals (``goal``) and success statistics for that policy.
        """
        assert self.field is not None
        pose = self.robot.pose
        if np.hypot(*(self.field.goal - pose[:2])) < GOAL_TOLERANCE:
            self.stats.goals_reached += 1
            self._new_goal()
        self._history.append((float(self.field.at(pose[:2])), pose[0], pose[1]))
        if self._stuck():
            self.stats.goals_failed += 1
            self._new_goal()

    def act(self) -> tuple[float, float]:
        """The command for the next 0.25 s (after :meth:`update_goal`)."""
        self.update_goal()
        v, w = self._dwa()
        self._last_w = w
        return v, w

    def _stuck(self) -> bool:
        """Deadlock (moved < 0.5 m in 3 s) or livelock (best cost-to-go not 0.5 m better in 8 s)."""
        h = self._history
        if len(h) > STUCK_TICKS:
            _, x0, y0 = h[-1 - STUCK_TICKS]
            _, x1, y1 = h[-1]
            if np.hypot(x1 - x0, y1 - y0) < STUCK_PROGRESS:
                return True
        if len(h) > LIVELOCK_TICKS:
            before = min(c for c, _, _ in h[: -LIVELOCK_TICKS])
            recent = min(c for c, _, _ in h[-LIVELOCK_TICKS:])
            if before - recent < STUCK_PROGRESS:
                return True
        return False

    def _dwa(self) -> tuple[float, float]:
        lim = self.limits
        field = self.field
        assert field is not None
        pose, vel = self.robot.pose, self.robot.vel
        k = len(self._cand)
        x = np.full(k, pose[0])
        y = np.full(k, pose[1])
        yaw = np.full(k, pose[2])
        v = np.full(k, vel[0])
        w = np.full(k, vel[1])
        traj = np.empty((len(self._times), k, 2))  # (S, K, 2)
        dt = 0.1
        for s in range(len(self._times)):
            v = lag_step(v, self._cand[:, 0], lim.lag_s, lim.a_v, dt)
            w = lag_step(w, self._cand[:, 1], lim.lag_s, lim.a_w, dt)
            x, y, yaw = arc_step(x, y, yaw, v, w, dt)
            traj[s, :, 0], traj[s, :, 1] = x, y
        static_clear = (self.static.fast_sdf(traj) - lim.radius).min(axis=0)  # (K,)
        if self.crowd.n:
            pred = self.crowd.predict(self._times)  # (S, P, 2)
            gap = np.linalg.norm(traj[:, :, None, :] - pred[:, None, :, :], axis=-1)  # (S, K, P)
            ped_clear = (gap - lim.radius - PED_RADIUS).min(axis=(0, 2))  # (K,)
        else:
            ped_clear = np.full(k, 10.0)
        # A cautious expert (margins above the defaults) falls back to the default margins where nothing keeps its
        # own: in a passage narrower than its margins allow it drives as the default expert does, not stops.
        sm, pm = self.static_margin, self.ped_margin
        feasible = (static_clear > sm) & (ped_clear > pm)
        if not feasible.any() and (sm > STATIC_MARGIN or pm > PED_MARGIN):
            sm, pm = min(sm, STATIC_MARGIN), min(pm, PED_MARGIN)
            feasible = (static_clear > sm) & (ped_clear > pm)
        end = traj[-1]  # (K, 2)
        # Best cost-to-go along the rollout, not at its end: near the goal, rollouts pass it and overshoot.
        progress = field.at(traj).min(axis=0)  # (K,)
        look = field.lookahead(pose[:2])
        to_look = look - end
        heading = np.abs(wrap_angle(np.arctan2(to_look[:, 1], to_look[:, 0]) - yaw))
        near = np.hypot(to_look[:, 0], to_look[:, 1]) < 0.3
        heading = np.where(near, 0.0, heading)
        cost = (
            progress
            + 0.5 * heading
            + 0.4 * (lim.v_max - self._cand[:, 0]) / lim.v_max
            + 0.6 * np.exp(-np.maximum(static_clear, 0.0) / 0.25)
            + 0.8 * np.exp(-np.maximum(ped_clear, 0.0) / 0.4)
            + 0.05 * np.abs(self._cand[:, 1] - self._last_w)
        )
        if feasible.any():
            best = int(np.argmin(np.where(feasible, cost, np.inf)))
        else:  # nothing is safe for 2 s: keep the most room from pedestrians among statically safe rollouts ...
            room = np.minimum(static_clear - sm, ped_clear - pm)
            static_ok = static_clear > sm
            if static_ok.any():
                best = int(np.argmax(np.where(static_ok, room, -np.inf)))
            else:  # ... or brake (v = 0) with the turn that keeps the most room from static surfaces. Driving
                # into a wall to make room for a pedestrian who does not yield is no answer; one who does
                # not yield still does not walk into a robot that stands (``pedestrians``).
                stop = self._cand[:, 0] == self._cand[:, 0].min()
                best = int(np.argmax(np.where(stop, static_clear, -np.inf)))
        return float(self._cand[best, 0]), float(self._cand[best, 1])
