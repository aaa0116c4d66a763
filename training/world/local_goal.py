"""The local goal a robot's global planner would hand it: the point L metres along a route to the far goal.

The route is planned with the expert's grid planner (:class:`~training.world.expert.GridPlanner`,
clearance-weighted Dijkstra, cost-to-go rooted at the far goal) on the **planner's map only**:
the walls and mapped obstacles of ``Layout.planner_map`` — no pedestrians and none of the
unmapped obstacles that only the camera can see. That is what a deployed robot's global planner
knows, so a policy trained on this goal can be given the same goal at run time.

- :func:`plan_point` — the world-frame point ``lookahead_m`` metres along the route from a pose
  (the far goal itself when less than ``lookahead_m`` of route remains);
- :func:`robot_polar` — any world-frame point as (distance m, bearing rad) in the robot frame of a
  pose, with the contract's :func:`export.contract.polar_goal`;
- :class:`RoutePlanner` — the cached planner behind both, plus :meth:`RoutePlanner.route`, the
  route resampled at fixed arclength (what the world logs per tick, so training can draw L), and
  :meth:`RoutePlanner.visible_point`, the plan point pulled back to a chord clear of the map.

This module's function signatures are an interface for closed-loop evaluation; keep them stable.
"""

from __future__ import annotations

import weakref
from collections import OrderedDict
from typing import Any

import numpy as np

from export.contract import polar_goal
from training.world.expert import CostToGo, GridPlanner
from training.world.robot import RobotLimits
from training.world.scene import StaticMap

ROUTE_STEP_M = 0.25  # arclength between logged route samples
CHORD_STEP_M = 0.1  # at most this far between the checked points of a chord (visible_point)
_FIELDS_CACHED = 16  # cost-to-go fields kept per map (one per far goal)

_planners: weakref.WeakKeyDictionary[StaticMap, RoutePlanner] = weakref.WeakKeyDictionary()


class RoutePlanner:
    """Routes on one static map; cost-to-go fields are cached per far goal (one Dijkstra each)."""

    def __init__(self, static_map: StaticMap, robot_radius: float = RobotLimits().radius) -> None:
        self.map = static_map
        self.radius = float(robot_radius)
        self.grid = GridPlanner(static_map, robot_radius)
        self._fields: OrderedDict[tuple[float, float], CostToGo] = OrderedDict()

    def field(self, far_goal_xy: np.ndarray) -> CostToGo:
        """The cost-to-go field rooted at ``far_goal_xy`` (cached)."""
        goal = np.asarray(far_goal_xy, np.float64).reshape(2)
        key = (round(float(goal[0]), 6), round(float(goal[1]), 6))
        f = self._fields.get(key)
        if f is None:
            f = self.grid.plan(goal)
            self._fields[key] = f
            while len(self._fields) > _FIELDS_CACHED:
                self._fields.popitem(last=False)
        else:
            self._fields.move_to_end(key)
        return f

    def polyline(self, xy: np.ndarray, far_goal_xy: np.ndarray) -> np.ndarray:
        """(N, 2) world-frame route from ``xy`` to the far goal: the start, grid cell centres, the goal.

        The cell path is smoothed by a 5-cell moving average (the 8-connected staircase would make the
        route's arclength ~5 % too long); a start with no connection to the goal gets the straight line.
        """
        f = self.field(far_goal_xy)
        start = np.asarray(xy, np.float64).reshape(2)
        goal = f.goal
        node = f._start_cell(start)
        if node is None:
            return np.stack([start, goal])
        g = self.grid
        centers = g.centers.reshape(-1, 2)
        cells = [node]
        for _ in range(4 * g.n * g.n):  # bounded: the predecessor tree has no cycles
            nxt = int(f.pred[cells[-1]])
            if nxt < 0:
                break
            cells.append(nxt)
        pts = centers[np.asarray(cells)]  # (C, 2)
        if len(pts) >= 5:
            k = np.ones(5) / 5.0
            pad = np.concatenate([np.repeat(pts[:1], 2, 0), pts, np.repeat(pts[-1:], 2, 0)])
            pts = np.stack([np.convolve(pad[:, 0], k, "valid"), np.convolve(pad[:, 1], k, "valid")], axis=-1)
        return np.concatenate([start[None], pts, goal[None]])

    def route(self, xy: np.ndarray, far_goal_xy: np.ndarray, max_length_m: float,
              step_m: float = ROUTE_STEP_M) -> np.ndarray:
        """(K, 2) world-frame points at arclength 0, step, 2 step, ... ``max_length_m`` along the route.

        Samples past the route's end are the far goal itself (so sample ``L / step`` is the plan point).
        """
        line = self.polyline(xy, far_goal_xy)
        return resample(line, np.arange(int(round(max_length_m / step_m)) + 1) * step_m)

    def plan_point(self, xy: np.ndarray, far_goal_xy: np.ndarray, lookahead_m: float) -> np.ndarray:
        """World-frame (x, y) ``lookahead_m`` along the route (the far goal when less remains)."""
        return resample(self.polyline(xy, far_goal_xy), np.array([float(lookahead_m)]))[0]

    def visible_point(self, xy: np.ndarray, far_goal_xy: np.ndarray, lookahead_m: float, margin_m: float) -> np.ndarray:
        """The plan point pulled back to a clear chord: world-frame (x, y) of the farthest route sample at most
        ``lookahead_m`` along the route whose straight line from ``xy`` keeps the robot's radius + ``margin_m``
        from every surface of the map (a robot already closer than that is held to its own clearance).

        The route rounds mapped obstacles with a margin, but the straight line to a point metres along it can
        cut their corners; a path follower aims at what it can reach in a straight line. No sample clear:
        the nearest one (at most :data:`ROUTE_STEP_M` along the route).
        """
        start = np.asarray(xy, np.float64).reshape(2)
        s = np.arange(float(lookahead_m), 0.0, -ROUTE_STEP_M)  # (K,) arclengths, farthest first
        points = resample(self.polyline(start, far_goal_xy), s)  # (K, 2)
        clear = chords_clear(self.map, start[None], points[None], self.radius + float(margin_m),
                             float(lookahead_m))[0]  # (K,)
        return points[int(np.argmax(clear)) if clear.any() else len(s) - 1]


def chords_clear(static_map: StaticMap, starts: np.ndarray, ends: np.ndarray, clearance_m: float,
                 length_m: float) -> np.ndarray:
    """(N, 2) starts, (N, K, 2) ends -> (N, K) bool: whether each straight chord keeps ``clearance_m`` from the map.

    A start already closer to a surface than ``clearance_m`` is held to its own clearance (a robot pressed
    against an obstacle can still aim away from it). Each chord is checked at the same ``ceil(length_m /
    CHORD_STEP_M) + 1`` evenly spaced points, so chords up to ``length_m`` long are checked at most
    :data:`CHORD_STEP_M` apart (the local goal's ``visible_point`` and training's ``goal_chord_margin_m``
    share this rule).
    """
    starts = np.asarray(starts, np.float64).reshape(-1, 2)
    ends = np.asarray(ends, np.float64).reshape(len(starts), -1, 2)
    need = np.minimum(float(clearance_m), static_map.sdf(starts))  # (N,)
    n = int(np.ceil(float(length_m) / CHORD_STEP_M)) + 1
    t = np.linspace(0.0, 1.0, n)[None, None, :, None]  # (1, 1, n, 1)
    chords = starts[:, None, None] + t * (ends[:, :, None] - starts[:, None, None])  # (N, K, n, 2), sampled
    return static_map.sdf(chords).min(axis=2) >= need[:, None] - 1e-9  # (N, K)


def route_chords_clear(static_map: StaticMap, poses: np.ndarray, routes: np.ndarray, clearance_m: float,
                       chunk: int = 64) -> np.ndarray:
    """(n, 3) world poses, (n, K, 2) routes in each pose's robot frame -> (n, K) bool :func:`chords_clear`.

    What a dataset's logged routes need for training on the line-of-sight goal (``data.goal_chord_margin_m``):
    for every tick and route sample, whether the chord from the robot to it is clear of the planner's map.
    Sample 0 (the robot itself) is always clear. Worked in chunks of ``chunk`` ticks to bound memory.
    """
    poses = np.asarray(poses, np.float64).reshape(-1, 3)
    routes = np.asarray(routes, np.float64).reshape(len(poses), -1, 2)
    c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]  # (n, 1)
    world = np.stack([poses[:, :1] + c * routes[..., 0] - s * routes[..., 1],
                      poses[:, 1:2] + s * routes[..., 0] + c * routes[..., 1]], axis=-1)  # (n, K, 2) world frame
    length = float(np.hypot(*routes[..., :2].reshape(-1, 2).T).max(initial=0.0))  # the longest chord
    out = np.ones(routes.shape[:2], bool)
    for a in range(0, len(poses), chunk):
        out[a : a + chunk] = chords_clear(static_map, poses[a : a + chunk, :2], world[a : a + chunk], clearance_m,
                                          max(length, CHORD_STEP_M))
    return out


def resample(line: np.ndarray, arclengths: np.ndarray) -> np.ndarray:
    """Points at the given arclengths along a (N, 2) polyline; beyond its end, its last point."""
    seg = np.hypot(*np.diff(line, axis=0).T)  # (N-1,)
    cum = np.concatenate([[0.0], np.cumsum(seg)])  # (N,)
    s = np.clip(np.asarray(arclengths, np.float64), 0.0, cum[-1])
    return np.stack([np.interp(s, cum, line[:, 0]), np.interp(s, cum, line[:, 1])], axis=-1)


def route_planner(world_or_map: Any) -> RoutePlanner:
    """The (cached) planner of a :class:`~training.world.env.World`'s planner map, a ``Layout`` or a ``StaticMap``."""
    m = world_or_map
    if hasattr(m, "layout"):  # World
        m = m.layout
    if hasattr(m, "planner_map"):  # Layout
        m = m.planner_map
    if not isinstance(m, StaticMap):
        raise TypeError(f"expected a World, Layout or StaticMap, got {type(world_or_map).__name__}")
    p = _planners.get(m)
    if p is None:
        p = _planners[m] = RoutePlanner(m)
    return p


def plan_point(world_or_map: Any, pose_xy_yaw: np.ndarray, far_goal_xy: np.ndarray, lookahead_m: float) -> np.ndarray:
    """(2,) world-frame point ``lookahead_m`` metres along the static-map route from the pose to the far goal.

    ``world_or_map``: a ``World`` (its ``layout.planner_map`` is used), a ``Layout`` or a ``StaticMap``.
    ``pose_xy_yaw``: (x, y[, yaw]) in the world frame (the yaw is not needed for the point).
    """
    pose = np.asarray(pose_xy_yaw, np.float64)
    return route_planner(world_or_map).plan_point(pose[:2], far_goal_xy, lookahead_m)


def robot_polar(pose_xy_yaw: np.ndarray, point_xy: np.ndarray) -> np.ndarray:
    """(2,) float32 (distance m, bearing rad) of a world-frame point in the robot frame of ``pose`` (x, y, yaw)."""
    return polar_goal(np.asarray(pose_xy_yaw, np.float64), np.asarray(point_xy, np.float64))


def polar_plan_goal(world_or_map: Any, pose_xy_yaw: np.ndarray, far_goal_xy: np.ndarray, lookahead_m: float) -> np.ndarray:
    """The planner local goal as a robot receives it: (distance m, bearing rad) in the frame of the pose."""
    return robot_polar(pose_xy_yaw, plan_point(world_or_map, pose_xy_yaw, far_goal_xy, lookahead_m))
