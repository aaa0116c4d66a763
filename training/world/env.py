"""``World``: the closed-loop API of the simulated world (``reset(seed)``, ``step(v, w)``, ``render()``).

Usable without the expert: a learned policy can drive it the same way. One ``step`` is one 4 Hz
tick (0.25 s) made of five 20 Hz physics substeps; every substep moves the robot, checks it
against static surfaces and pedestrians (an overlapping move's translation is undone, its turn kept,
and it is counted as a collision; ``WorldConfig.blocked_turn``), then moves the pedestrians. Pixels come from a per-process renderer that is dressed
lazily on the first ``render()`` after a ``reset`` (runs without pixels never touch OpenGL).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from training.world.episode import Episode, draw_episode, place_unmapped
from training.world.pedestrians import PED_RADIUS, Crowd
from training.world.robot import LOG_HZ, PHYSICS_HZ, SUBSTEPS, Robot, RobotLimits
from training.world.scene import Layout, WorldConfig, generate_layout

#: The random streams of one world, spawned in this order from ``SeedSequence(seed)``.
#: Streams added later go last, so the earlier ones (and a world without the later features) are unchanged.
STREAMS = ("layout", "looks", "start", "odometry", "pedestrians", "expert", "episode", "roles")

#: What a blocked move overlapped: the arena's wall, an obstacle on the planner's map, one that only the
#: camera can see (``Layout.unmapped_*``), or a pedestrian. Tells a failure of vision from one of the map.
CONTACT_KINDS = ("wall", "mapped", "unmapped", "pedestrian")


@dataclass
class SubstepLog:
    """20 Hz history since the last reset (what a robot's odometry and teleop topics carry)."""

    t: list[float] = field(default_factory=list)  # s since reset, start of each substep
    odom: list[np.ndarray] = field(default_factory=list)  # (3,) odometry pose at t
    odom_vel: list[np.ndarray] = field(default_factory=list)  # (2,) odometry-measured (v, ω) of the last substep
    gt: list[np.ndarray] = field(default_factory=list)  # (3,) ground-truth pose at t
    cmd: list[tuple[float, float]] = field(default_factory=list)  # command in force during the substep


@dataclass
class StepInfo:
    """What happened during one tick."""

    t: float  # s since reset, at the end of the tick
    collisions: int  # substeps whose move was blocked by an overlap
    collided_with: str | None  # the first overlap's kind (one of CONTACT_KINDS), None when free


class World:
    """One seeded world at a time; ``reset`` regenerates everything from the seed."""

    def __init__(self, config: WorldConfig | None = None, limits: RobotLimits | None = None,
                 camera_size: tuple[int, int] | None = None) -> None:
        from training.world.render import CAMERA_SIZE

        self.config = config or WorldConfig()
        self.limits = limits or RobotLimits()
        self.camera_size = camera_size or CAMERA_SIZE
        self.seed: int | None = None

    # ---- lifecycle -------------------------------------------------------------------------

    def reset(self, seed: int) -> None:
        """Generate world ``seed``: layout, looks, start pose, odometry noise, pedestrians."""
        self.seed = int(seed)
        seqs = np.random.SeedSequence(self.seed).spawn(len(STREAMS))
        self.streams = {name: np.random.default_rng(s) for name, s in zip(STREAMS, seqs, strict=True)}
        self.layout: Layout = generate_layout(self.config, self.streams["layout"], self.streams["looks"])
        start_rng = self.streams["start"]
        xy = self.layout.static.sample_free(start_rng, self.limits.radius + self.config.start_clearance)
        start = np.array([xy[0], xy[1], start_rng.uniform(-np.pi, np.pi)])
        cfg = self.config
        self.episode: Episode = draw_episode(self.layout, start, self.limits.radius, self.streams["episode"])
        if cfg.unmapped_per_route[1] > 0 and len(self.episode.goals):
            self.layout = place_unmapped(self.layout, self.episode, start, self.streams["episode"])
        self.robot = Robot(self.limits, start, self.streams["odometry"])
        self.crowd = Crowd(self.layout.n_pedestrians, self.layout.static, self.streams["pedestrians"], start[:2],
                           roles_rng=self.streams["roles"], crossing_share=cfg.crossing_share,
                           non_yielding_share=cfg.non_yielding_share, route=self.episode.route_points)
        self.tick = 0
        self.collisions = 0
        self.log = SubstepLog()

    @property
    def t(self) -> float:
        """Seconds since reset."""
        return self.tick / LOG_HZ

    def step(self, v: float, w: float) -> StepInfo:
        """Apply the command (clipped to the robot's limits) for one 0.25 s tick."""
        cmd = (v, w)
        return self.step_with(lambda _s: cmd)

    def step_with(self, controller: Callable[[int], tuple[float, float]]) -> StepInfo:
        """One 0.25 s tick whose command may change at every 20 Hz substep.

        ``controller(s)`` is called before substep ``s`` (0..4), with the world in its state at that
        instant (``t + s / PHYSICS_HZ``), and returns the command for the substep (clipped here). A camera
        faster than 4 Hz renders there, and a late answer starts there (``vanp-eval drive``).
        """
        dt = 1.0 / PHYSICS_HZ
        hits, first = 0, None
        for s in range(SUBSTEPS):
            cmd = self.limits.clip(*controller(s))
            log = self.log
            log.t.append(self.tick / LOG_HZ + s * dt)
            log.odom.append(self.robot.odom.copy())
            log.gt.append(self.robot.pose.copy())
            log.cmd.append(cmd)
            prev = self.robot.substep(cmd, dt)
            log.odom_vel.append(self.robot.odom_vel.copy())
            hit = self.contact()
            if hit is not None:
                self.robot.block(prev, keep_turn=self.config.blocked_turn)
                hits += 1
                first = first or hit
            self.crowd.step(dt, self.robot.pose[:2], self.limits.radius)
        self.tick += 1
        self.collisions += hits
        return StepInfo(t=self.t, collisions=hits, collided_with=first)

    def contact(self) -> str | None:
        """What the robot's disc overlaps now (one of :data:`CONTACT_KINDS`; static surfaces first), or None."""
        xy = self.robot.pose[:2]
        r = self.limits.radius
        lay = self.layout
        if float(lay.static.sdf(xy)) < r:
            if lay.config.arena_half - float(np.max(np.abs(xy))) < r:
                return "wall"
            return "mapped" if float(lay.planner_map.sdf(xy)) < r else "unmapped"
        if self.crowd.n and float(np.min(np.linalg.norm(self.crowd.pos - xy, axis=1))) < r + PED_RADIUS:
            return "pedestrian"
        return None

    @property
    def far_goals(self) -> np.ndarray:
        """(G, 2) the episode's far goals in visiting order (world frame); empty when the config draws none."""
        return self.episode.goals

    # ---- observations ----------------------------------------------------------------------

    @property
    def gt_pose(self) -> np.ndarray:
        """Ground-truth (x, y, yaw) in the world frame (yaw unwrapped). Evaluation only."""
        return self.robot.pose.copy()

    @property
    def odom_pose(self) -> np.ndarray:
        """Drifting odometry (x, y, yaw) in the odom frame (origin = start pose)."""
        return self.robot.odom.copy()

    def _renderer(self):  # noqa: ANN202 - returns render.SceneRenderer (imported lazily: it loads OpenGL)
        from training.world.render import get_renderer

        r = get_renderer(self.config, *self.camera_size)
        if r.layout is not self.layout:  # another World (or an earlier reset) dressed this process's renderer
            r.set_layout(self.layout)
        r.set_state(self.robot.pose, self.crowd.pos, self.crowd.yaw)
        return r

    def render(self) -> np.ndarray:
        """(H, W, 3) uint8 egocentric RGB at the camera's native size (default 120x160)."""
        return self._renderer().rgb()

    def render_segmentation(self) -> np.ndarray:
        """(H, W) uint8 labels of the same view (see ``scene.SEGMENT_LABELS``)."""
        return self._renderer().segmentation()
