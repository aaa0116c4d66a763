"""Far goals and local goals of a closed-loop run.

- **Far goals** come from the expert's *reference run* in the same world: the expert drives (privileged,
  no rendering) and draws its goals as it does when it makes datasets (6-14 m ahead, reachable). Every
  driver then gets the same goal sequence, and each goal the expert's time and path length for it, the
  yardsticks of the relative metrics and of the timeout (``timeout_factor`` x the expert's time).
- **Local goal**: what a robot's global planner hands the local policy at every slot — the point
  ``lookahead_m`` metres along a route to the far goal, planned on the static map only, in polar
  coordinates in the robot frame (the ``planner`` goal: ``training.world.local_goal``, which plans on
  the planner's map — walls and mapped obstacles, no pedestrians, no unmapped obstacles). With a chord
  margin (``vanp-eval drive --goal-chord-margin``) the point is pulled back along the route to the farthest
  one whose straight line from the robot clears the map's obstacles (the "line-of-sight carrot" of path
  followers): a straight chord to a point 4 m along a bending route can cut a mapped obstacle's corner.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from training.world.env import World
from training.world.expert import GOAL_TOLERANCE, Expert
from training.world.pedestrians import PED_RADIUS
from training.world.robot import LOG_HZ
from training.world.scene import WorldConfig

#: (ground-truth pose (3,), far goal (2,)) -> local goal (distance m, bearing rad) in the robot frame.
LocalGoal = Callable[[np.ndarray, np.ndarray], np.ndarray]

REACHED, FAILED, TIMEOUT, COLLISION, CENSORED = "reached", "failed", "timeout", "collision", "censored"


@dataclass
class GoalRecord:
    """One far goal as one driver met it."""

    index: int
    goal: np.ndarray  # (2,) world frame
    t_start: float  # s since reset: when this driver started on it
    start_xy: np.ndarray  # (2,) where it started
    t_end: float | None = None
    outcome: str = CENSORED  # reached | failed (the expert got stuck) | timeout | collision (stop_on_collision) | censored
    path_m: float = 0.0
    contact_ticks: int = 0  # ticks with at least one blocked substep
    collisions: int = 0  # contact events: runs of consecutive contact ticks
    min_ped_clearance: float = float("inf")  # m between the robot's and a pedestrian's discs
    contact_by: dict[str, int] = field(default_factory=dict)  # contact ticks per kind (training.world.env.CONTACT_KINDS)

    def add_contact(self, kind: str | None) -> None:
        """Count one tick's contact (``kind``: what the tick's first blocked substep overlapped; None: no contact)."""
        if kind is not None:
            self.contact_by[kind] = self.contact_by.get(kind, 0) + 1

    @property
    def seconds(self) -> float | None:
        """Time spent on the goal (None while open)."""
        return None if self.t_end is None else self.t_end - self.t_start

    def to_dict(self) -> dict[str, object]:
        """JSON-ready."""
        return {
            "index": self.index, "goal": [round(float(v), 4) for v in self.goal], "t_start": round(self.t_start, 3),
            "start_xy": [round(float(v), 4) for v in self.start_xy],
            "t_end": None if self.t_end is None else round(self.t_end, 3), "outcome": self.outcome,
            "path_m": round(self.path_m, 4), "contact_ticks": self.contact_ticks, "collisions": self.collisions,
            "min_ped_clearance": None if not np.isfinite(self.min_ped_clearance) else round(self.min_ped_clearance, 4),
            "contact_by": dict(sorted(self.contact_by.items())),
        }  # fmt: skip


@dataclass
class Reference:
    """The expert's run of one world: its goals (with outcomes, times, paths) and its trace."""

    seed: int
    goals: list[GoalRecord]
    poses: np.ndarray  # (T + 1, 3) ground truth at every tick boundary
    contact: np.ndarray  # (T,) bool
    ped_xy: np.ndarray  # (T + 1, P, 2)
    min_ped_clearance: np.ndarray  # (T,) m
    extra: dict[str, object] = field(default_factory=dict)

    def finished(self) -> list[GoalRecord]:
        """Goals the expert finished (reached or abandoned): the sequence other drivers get."""
        return [g for g in self.goals if g.outcome in (REACHED, FAILED)]


def ped_clearance(world: World) -> float:
    """Gap (m) between the robot's disc and the nearest pedestrian's disc (inf without pedestrians)."""
    if not world.crowd.n:
        return float("inf")
    d = np.linalg.norm(world.crowd.pos - world.robot.pose[:2], axis=1)
    return float(d.min() - world.limits.radius - PED_RADIUS)


def expert_reference(seed: int, seconds: float, config: WorldConfig | None = None,
                     scenario: Callable[[World], None] | None = None,
                     first_goal: np.ndarray | None = None) -> Reference:
    """Drive the expert ``seconds`` of simulated time in world ``seed`` (no pixels) and record its goals.

    ``scenario`` edits the world after its reset (as in ``harness.drive``); ``first_goal`` replaces the
    expert's own first goal (it draws its own after it).
    """
    world = World(config)
    world.reset(seed)
    if scenario is not None:
        scenario(world)
    expert = Expert.for_world(world)  # its far goals, as when it makes datasets
    if first_goal is not None:  # before the expert's first tick: nothing of its own goal is in its state yet
        expert.field = expert.planner.plan(np.asarray(first_goal, np.float64))
    goals: list[GoalRecord] = []
    current = expert.field
    rec = GoalRecord(0, expert.goal.copy(), 0.0, world.gt_pose[:2].copy())
    poses, contact, peds, clear = [world.gt_pose], [], [world.crowd.pos.copy()], []
    in_contact = False
    for _ in range(int(round(seconds * LOG_HZ))):
        reached, failed = expert.stats.goals_reached, expert.stats.goals_failed
        v, w = expert.act()
        if expert.field is not current:  # the expert finished the goal at the start of this tick
            rec.t_end = world.t
            rec.outcome = REACHED if expert.stats.goals_reached > reached else FAILED
            assert expert.stats.goals_failed > failed or rec.outcome == REACHED
            goals.append(rec)
            current = expert.field
            rec = GoalRecord(len(goals), expert.goal.copy(), world.t, world.gt_pose[:2].copy())
            in_contact = False
        before = world.gt_pose
        info = world.step(v, w)
        after = world.gt_pose
        rec.path_m += float(np.hypot(*(after[:2] - before[:2])))
        hit = info.collisions > 0
        rec.contact_ticks += int(hit)
        rec.add_contact(info.collided_with)
        rec.collisions += int(hit and not in_contact)
        in_contact = hit
        c = ped_clearance(world)
        rec.min_ped_clearance = min(rec.min_ped_clearance, c)
        poses.append(after)
        contact.append(hit)
        peds.append(world.crowd.pos.copy())
        clear.append(c)
    goals.append(rec)  # the open one: censored
    return Reference(seed=int(seed), goals=goals, poses=np.asarray(poses), contact=np.asarray(contact, bool),
                     ped_xy=np.asarray(peds), min_ped_clearance=np.asarray(clear))


def reached(xy: np.ndarray, goal: np.ndarray, tolerance: float = GOAL_TOLERANCE) -> bool:
    """Whether a position is within the goal tolerance (0.7 m, the expert's)."""
    return bool(np.hypot(*(np.asarray(goal) - np.asarray(xy)[:2])) < tolerance)


def planner_local_goal(world: World, lookahead_m: float, chord_margin_m: float | None = None) -> LocalGoal:
    """The local-goal function of one world: ``lookahead_m`` along the static-map route to the far goal.

    ``chord_margin_m``: pull the point back to the farthest route point whose chord from the robot keeps the
    robot's radius plus this margin from the map's surfaces (:meth:`~training.world.local_goal.RoutePlanner.visible_point`).
    """
    from training.world.local_goal import polar_plan_goal, robot_polar, route_planner

    def local(pose: np.ndarray, far: np.ndarray) -> np.ndarray:
        if chord_margin_m is None:
            return polar_plan_goal(world, pose, far, lookahead_m)
        point = route_planner(world).visible_point(np.asarray(pose)[:2], far, lookahead_m, chord_margin_m)
        return robot_polar(pose, point)

    return local
