"""The closed-loop run: a driver drives one world through the expert's goal sequence, in lockstep.

Time runs on the 20 Hz physics grid (``World.step_with``). Every ``camera_period`` substeps the camera
renders a frame (default 10 Hz: faster than the model's 4 Hz, as real cameras are); frames are put on
the 4 Hz slot grid by the rule the Zenoh node documents (``docs/api.md``: slot
``floor((t - t0) / 0.25 + 0.15)``, the first frame of a slot opens it). A frame that opens a slot gets
the planner's local goal at that instant and the simulation waits for the driver's answer (lockstep:
results do not depend on machine speed). An answer applies from ``latency`` seconds after its frame
(rounded to the 50 ms physics step); the command in force is the one for the time elapsed since its
frame (``Plan.command_at``); before the first answer, and after a plan runs out, the robot stops.

Goals: each driver gets the expert's finished goals in order. A goal is reached within 0.7 m; not
reached within ``timeout_factor`` times the expert's time for it, it fails and the next one is set.
Collisions (a blocked substep) are counted, not episode-ending, unless ``stop_on_collision`` fails the
goal at its first contact. A goal still open when the run's time is up is censored (not scored). The
first goal's clock starts with the first answer (a policy needs τP frames before it can answer). A
privileged driver (``privileged = True``, the privileged-MLP baseline) also gets the world's true state at each
slot frame (:func:`privileged_view`).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from training.evaluation.drive.drivers import Driver, Frame, Plan, PrivilegedView, encode_jpeg
from training.evaluation.drive.goals import (
    CENSORED,
    COLLISION,
    REACHED,
    TIMEOUT,
    GoalRecord,
    Reference,
    ped_clearance,
    planner_local_goal,
    reached,
)  # fmt: skip
from training.world.env import World
from training.world.robot import LOG_HZ, PHYSICS_HZ, SUBSTEPS
from training.world.scene import WorldConfig

EARLY = 0.15  # fraction of a slot a frame may come early and still open it (the node's rule)
SLOT_DT = 1.0 / LOG_HZ


@dataclass(frozen=True)
class DriveConfig:
    """Settings of closed-loop runs."""

    seconds: float = 60.0  # simulated time per world
    camera_hz: float = 10.0  # must divide the 20 Hz physics rate
    latency_s: float = 0.0  # answers execute this late (simulated time)
    lookahead_m: float = 4.0  # local goal: this far along the static-map route
    goal_chord_margin_m: float | None = None  # set: the local goal is pulled back to a clear chord (goals.planner_local_goal)
    timeout_factor: float = 3.0  # a goal fails after this many times the expert's time for it
    stop_on_collision: bool = False  # True: the first contact fails the goal
    record_frames: bool = False  # keep slot frames + plans for the camera GIF
    world: WorldConfig = field(default_factory=WorldConfig)

    def __post_init__(self) -> None:
        period = PHYSICS_HZ / self.camera_hz
        if self.camera_hz <= 0 or abs(period - round(period)) > 1e-9:
            raise ValueError(f"camera_hz must divide the {PHYSICS_HZ:g} Hz physics rate (20, 10, 5, 4), got {self.camera_hz}")
        if self.seconds <= 0 or self.latency_s < 0 or self.lookahead_m <= 0 or self.timeout_factor <= 0:
            raise ValueError("seconds, lookahead_m and timeout_factor must be > 0 and latency_s >= 0")
        if self.goal_chord_margin_m is not None and self.goal_chord_margin_m < 0:
            raise ValueError(f"goal_chord_margin_m must be >= 0, got {self.goal_chord_margin_m}")

    @property
    def camera_period(self) -> int:
        """Physics substeps between camera frames."""
        return int(round(PHYSICS_HZ / self.camera_hz))


class SlotSampler:
    """The 4 Hz slot rule of the Zenoh node, applied to this run's frame times."""

    def __init__(self) -> None:
        self.t0: float | None = None
        self.last = -1

    def claim(self, t: float) -> int | None:
        """The slot ``t`` opens, or None when its slot is already open."""
        if self.t0 is None:
            self.t0 = t
        k = int(math.floor((t - self.t0) / SLOT_DT + EARLY))
        if k <= self.last:
            return None
        self.last = k
        return k


@dataclass
class RunLog:
    """Everything one driver did in one world."""

    seed: int
    driver: str
    goals: list[GoalRecord]
    poses: np.ndarray  # (T + 1, 3) ground truth at tick boundaries
    contact: np.ndarray  # (T,) bool
    ped_xy: np.ndarray  # (T + 1, P, 2)
    min_ped_clearance: np.ndarray  # (T,)
    slots: int = 0
    missed: int = 0
    stale: int = 0
    held: int = 0
    commands: list[tuple[int, float, float]] = field(default_factory=list)  # (slot, v0, ω0) of every answer
    answers: list[tuple[int, np.ndarray]] = field(default_factory=list)  # (slot, (τF, 2) v, ω) of every answer
    observations: list[tuple[int, bytes, np.ndarray]] = field(default_factory=list)  # (slot, jpeg, goal), vision drivers
    gif: list[tuple[np.ndarray, np.ndarray | None]] = field(default_factory=list)  # (rgb, waypoints) per slot
    answer_wall_s: list[float] = field(default_factory=list)
    # (T,) what each tick's first blocked substep overlapped (training.world.env.CONTACT_KINDS; None: no
    # contact); empty for the expert's reference runs, which record contact only as ``contact``.
    contact_kind: list[str | None] = field(default_factory=list)

    @property
    def distance_m(self) -> float:
        """Ground-truth path length of the run."""
        return float(np.hypot(*np.diff(self.poses[:, :2], axis=0).T).sum()) if len(self.poses) > 1 else 0.0


def reference_log(ref: Reference, seconds: float) -> RunLog:
    """The expert's own run as a RunLog, cut at ``seconds`` (goals open then are censored)."""
    ticks = int(round(seconds * LOG_HZ))
    goals = []
    for g in ref.goals:
        if g.t_start >= seconds:
            break
        if g.t_end is None or g.t_end > seconds:
            g = GoalRecord(**{**g.__dict__, "t_end": None, "outcome": CENSORED})
        goals.append(g)
    return RunLog(seed=ref.seed, driver="expert", goals=goals, poses=ref.poses[: ticks + 1], contact=ref.contact[:ticks],
                  ped_xy=ref.ped_xy[: ticks + 1], min_ped_clearance=ref.min_ped_clearance[:ticks])


def privileged_view(world: World) -> PrivilegedView:
    """The world's state now, as the privileged MLP was trained on it (``privileged_state``'s per-tick features)."""
    from training.evaluation.privileged import tick_features

    vel = world.robot.vel.copy()
    rays, peds = tick_features(world.layout.static.sdf, world.gt_pose, vel, world.crowd.pos, world.crowd.vel)
    return PrivilegedView(vel=vel, rays=rays, peds=peds)


def drive(seed: int, driver: Driver, ref: Reference, cfg: DriveConfig, run_id: str | None = None,
          scenario: Callable[[World], None] | None = None) -> RunLog:
    """One closed-loop run of ``driver`` in world ``seed`` over the expert's goal sequence ``ref``.

    ``scenario`` edits the world right after its reset (hand-built situations: an obstacle the planner's
    map lacks, ...); the reference must have been made with the same one.
    """
    world = World(cfg.world)
    world.reset(seed)
    if scenario is not None:
        scenario(world)
    local_goal = planner_local_goal(world, cfg.lookahead_m, cfg.goal_chord_margin_m)
    sequence = ref.finished()
    sampler = SlotSampler()
    driver.start(run_id or f"w{seed}")
    latency_steps = int(round(cfg.latency_s * PHYSICS_HZ))
    privileged = bool(getattr(driver, "privileged", False))
    pending: deque[tuple[int, int, Plan]] = deque()  # (substep it applies from, substep of its frame, plan)
    active: tuple[int, Plan] | None = None  # (substep of its frame, plan)
    log = RunLog(seed=int(seed), driver=driver.name, goals=[], poses=np.empty((0, 3)), contact=np.empty(0, bool),
                 ped_xy=np.empty((0, 0, 2)), min_ped_clearance=np.empty(0))
    poses, contact, peds, clearance = [world.gt_pose], [], [world.crowd.pos.copy()], []
    gi = 0
    rec: GoalRecord | None = None  # the goal being driven; its clock starts with the first answer
    in_contact = False
    n_ticks = int(round(cfg.seconds * LOG_HZ))

    def current_goal() -> np.ndarray:
        return sequence[gi].goal

    for tick in range(n_ticks):
        if gi >= len(sequence):
            break
        tick_clear = [float("inf")]

        def controller(s: int, tick: int = tick, tick_clear: list[float] = tick_clear) -> tuple[float, float]:
            nonlocal active
            n = tick * SUBSTEPS + s
            t = n / PHYSICS_HZ
            tick_clear[0] = min(tick_clear[0], ped_clearance(world))
            if n % cfg.camera_period == 0:
                slot = sampler.claim(t)
                if slot is not None or driver.all_frames:
                    rgb = world.render() if driver.vision else None
                    jpeg = encode_jpeg(rgb) if rgb is not None else None
                    goal = local_goal(world.gt_pose, current_goal()) if slot is not None else None
                    view = privileged_view(world) if slot is not None and privileged else None
                    odom = world.odom_pose if slot is not None else None
                    plan = driver.frame(Frame(t=t, jpeg=jpeg, slot=slot, goal=goal, view=view, odom=odom))
                    if slot is not None and jpeg is not None and goal is not None:
                        log.observations.append((slot, jpeg, goal))
                    if plan is not None:
                        pending.append((n + latency_steps, n, plan))
                        log.commands.append((slot, float(plan.linear[0]), float(plan.angular[0])))
                        log.answers.append((slot, np.stack([plan.linear, plan.angular], -1)))
                    if cfg.record_frames and slot is not None and rgb is not None:
                        log.gif.append((rgb, None if plan is None else plan.waypoints))
            while pending and pending[0][0] <= n:
                _, frame_n, plan = pending.popleft()
                active = (frame_n, plan)
            if active is None:
                return 0.0, 0.0
            frame_n, plan = active
            return plan.command_at((n - frame_n) / PHYSICS_HZ)

        before = world.gt_pose
        info = world.step_with(controller)
        after = world.gt_pose
        hit = info.collisions > 0
        poses.append(after)
        contact.append(hit)
        log.contact_kind.append(info.collided_with)
        peds.append(world.crowd.pos.copy())
        clearance.append(min(tick_clear[0], ped_clearance(world)))
        if rec is None and active is not None:  # the first answer is in force: the first goal's clock starts
            rec = GoalRecord(gi, current_goal().copy(), world.t - SLOT_DT, before[:2].copy())
        if rec is None:
            continue
        rec.path_m += float(np.hypot(*(after[:2] - before[:2])))
        rec.contact_ticks += int(hit)
        rec.add_contact(info.collided_with)
        rec.collisions += int(hit and not in_contact)
        in_contact = hit
        rec.min_ped_clearance = min(rec.min_ped_clearance, clearance[-1])
        outcome = None
        expert_s = sequence[gi].seconds or 0.0
        if reached(after, rec.goal):
            outcome = REACHED
        elif cfg.stop_on_collision and hit:
            outcome = COLLISION
        elif world.t - rec.t_start > cfg.timeout_factor * expert_s:
            outcome = TIMEOUT
        if outcome is not None:
            rec.t_end, rec.outcome = world.t, outcome
            log.goals.append(rec)
            gi += 1
            in_contact = False
            rec = GoalRecord(gi, current_goal().copy(), world.t, after[:2].copy()) if gi < len(sequence) else None
    if rec is not None:
        log.goals.append(rec)  # censored
    log.poses, log.contact = np.asarray(poses), np.asarray(contact, bool)
    log.ped_xy, log.min_ped_clearance = np.asarray(peds), np.asarray(clearance)
    st = driver.stats
    log.slots, log.missed, log.stale, log.held, log.answer_wall_s = st.slots, st.missed, st.stale, st.held, list(st.wall_s)
    return log
