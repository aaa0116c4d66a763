"""World layout from seeded random streams, and the static signed-distance field the agents plan on.

A world is a square arena (walls split into coloured facade panels), cylinders and oriented
boxes inside it, and tall landmark towers outside it (visible over the walls, so the heading is
observable from any pose). Geometry is 2-D for planning and collision: :class:`StaticMap`
answers signed distances to every static obstacle and wall, vectorized over points.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Labels of the per-pixel segmentation (index = label value).
SEGMENT_LABELS = ("sky", "floor", "wall", "obstacle", "pedestrian", "unmapped")
SKY, FLOOR, WALL, OBSTACLE, PEDESTRIAN, UNMAPPED = range(6)  # UNMAPPED: obstacles the planner's map lacks
GRID_STEP = 0.1  # m, lattice of the tabulated sdf used by the planners and the crowd (interpolation error < 3 mm)


@dataclass(frozen=True)
class WorldConfig:
    """Sizes and counts of a generated world (the defaults are the documented world)."""

    arena_half: float = 12.0  # m; the arena is [-a, a]^2 inside the walls
    wall_height: float = 2.6  # m
    panels_per_side: int = 6  # facade panels per wall (4 m each by default)
    n_cylinders: tuple[int, int] = (11, 16)  # inclusive range
    n_boxes: tuple[int, int] = (8, 12)
    n_pedestrians: tuple[int, int] = (6, 9)
    n_landmarks: int = 6  # towers outside the arena
    min_gap: float = 1.25  # m between obstacle surfaces (keeps passages for a 0.6 m robot)
    wall_margin: float = 1.0  # m between obstacles and walls
    start_clearance: float = 1.0  # m from the robot's start to any obstacle surface
    # The episode (``training.world.episode``): far goals drawn at reset, one route to each on the planner's map.
    n_far_goals: int = 10  # 0 = the expert draws its goals as it goes (the world before "vision must matter")
    unmapped_per_route: tuple[int, int] = (1, 2)  # obstacles not on the planner's map, dropped on each route
    unmapped_gap: float = 1.0  # m from an unmapped obstacle to any other surface (the robot can always pass)
    crossing_share: float = 0.6  # pedestrians who walk across the robot's route ahead of it
    non_yielding_share: float = 0.4  # pedestrians who do not step aside for the robot
    # A 20 Hz move blocked by an overlap keeps its turn: only the translation is undone (the robot is a disc,
    # so turning never changes its footprint, and a real base pressed against something can still rotate).
    # False: the whole move is undone, turn included (the world before; a pressed robot could never turn away).
    blocked_turn: bool = True

    @classmethod
    def legacy(cls) -> WorldConfig:
        """The world before unmapped obstacles and pedestrian roles (expert-drawn goals): for comparisons."""
        return cls(n_far_goals=0, unmapped_per_route=(0, 0), crossing_share=0.0, non_yielding_share=0.0,
                   blocked_turn=False)


# Slot capacities of the renderer's fixed MuJoCo model; layouts never exceed them.
MAX_CYLINDERS = 16
MAX_BOXES = 12
MAX_PEDESTRIANS = 10
MAX_LANDMARKS = 8
MAX_UNMAPPED = 10  # of each shape (cylinders, boxes)
N_FACADE_TEXTURES = 6
N_OBSTACLE_TEXTURES = 4


@dataclass
class Looks:
    """Seeded appearance: tints (RGB in [0, 1]) and texture choices per slot."""

    panel_rgb: np.ndarray  # (4 * panels_per_side, 3)
    panel_tex: np.ndarray  # (4 * panels_per_side,) int, index into the facade textures
    cylinder_rgb: np.ndarray  # (n_cylinders, 3)
    cylinder_tex: np.ndarray  # (n_cylinders,) int
    box_rgb: np.ndarray  # (n_boxes, 3)
    box_tex: np.ndarray  # (n_boxes,) int
    landmark_rgb: np.ndarray  # (n_landmarks, 3)
    floor_rgb: np.ndarray  # (3,)
    ped_shirt: np.ndarray  # (n_peds, 3)
    ped_trousers: np.ndarray  # (n_peds, 3)
    ped_skin: np.ndarray  # (n_peds, 3)
    unmapped_rgb: np.ndarray = field(default_factory=lambda: np.zeros((2 * MAX_UNMAPPED, 3)))  # cylinders, then boxes
    unmapped_tex: np.ndarray = field(default_factory=lambda: np.zeros(2 * MAX_UNMAPPED, np.int64))


@dataclass
class Layout:
    """Everything static about one world."""

    config: WorldConfig
    cylinders: np.ndarray  # (N, 4): x, y, radius, height
    boxes: np.ndarray  # (M, 6): x, y, half-x, half-y, height, yaw
    landmarks: np.ndarray  # (L, 5): x, y, radius, height, shape (0 cylinder, 1 box, 2 sphere-topped)
    n_pedestrians: int
    looks: Looks
    # Obstacles *not* on the planner's map (same columns as cylinders / boxes): the camera sees them.
    unmapped_cylinders: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    unmapped_boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))
    static: StaticMap = field(init=False)  # every static surface: collisions, the crowd, the expert's view
    planner_map: StaticMap = field(init=False)  # walls + mapped obstacles only: what a global planner knows

    def __post_init__(self) -> None:
        self.planner_map = StaticMap(self.cylinders, self.boxes, self.config.arena_half)
        if len(self.unmapped_cylinders) or len(self.unmapped_boxes):
            self.static = StaticMap(np.concatenate([self.cylinders, self.unmapped_cylinders]),
                                    np.concatenate([self.boxes, self.unmapped_boxes]), self.config.arena_half)
        else:
            self.static = self.planner_map


class StaticMap:
    """Signed distance (m, positive in free space) to the nearest obstacle surface or wall."""

    def __init__(self, cylinders: np.ndarray, boxes: np.ndarray, arena_half: float) -> None:
        self.cyl = np.asarray(cylinders, np.float64).reshape(-1, 4)
        self.box = np.asarray(boxes, np.float64).reshape(-1, 6)
        self.arena_half = float(arena_half)
        self._cos = np.cos(self.box[:, 5])
        self._sin = np.sin(self.box[:, 5])

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """(..., 2) points -> (...) signed distance to the nearest static surface."""
        p = np.asarray(points, np.float64)
        x, y = p[..., 0], p[..., 1]
        a = self.arena_half
        d = np.minimum(a - np.abs(x), a - np.abs(y))  # inner faces of the walls
        if len(self.cyl):
            dx = x[..., None] - self.cyl[:, 0]  # (..., N)
            dy = y[..., None] - self.cyl[:, 1]
            d = np.minimum(d, (np.sqrt(dx * dx + dy * dy) - self.cyl[:, 2]).min(axis=-1))
        if len(self.box):
            dx = x[..., None] - self.box[:, 0]  # (..., M)
            dy = y[..., None] - self.box[:, 1]
            qx = np.abs(self._cos * dx + self._sin * dy) - self.box[:, 2]  # box frame, minus half-extents
            qy = np.abs(-self._sin * dx + self._cos * dy) - self.box[:, 3]
            outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
            inside = np.minimum(np.maximum(qx, qy), 0.0)
            d = np.minimum(d, (outside + inside).min(axis=-1))
        return d

    def _grid(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Lazily tabulated sdf and its gradient on a GRID_STEP lattice over the arena (bilinear lookups)."""
        if not hasattr(self, "_tab"):
            n = int(round(2 * self.arena_half / GRID_STEP)) + 1
            c = -self.arena_half + GRID_STEP * np.arange(n)
            gx, gy = np.meshgrid(c, c, indexing="ij")  # (n, n)
            d = self.sdf(np.stack([gx, gy], axis=-1))
            dx, dy = np.gradient(d, GRID_STEP)
            norm = np.maximum(np.hypot(dx, dy), 1e-9)
            self._tab = (d, dx / norm, dy / norm)
        return self._tab

    def fast_sdf(self, points: np.ndarray) -> np.ndarray:
        """:meth:`sdf` by bilinear lookup in the table (error < 3 mm; for planning, not collision)."""
        return self.fast_sdf_gradient(points, with_gradient=False)[0]

    def fast_sdf_gradient(self, points: np.ndarray, with_gradient: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Tabulated sdf (...,) and, optionally, its unit gradient (..., 2) at (..., 2) points."""
        d_tab, gx_tab, gy_tab = self._grid()
        p = np.asarray(points, np.float64)
        n = d_tab.shape[0]
        u = (p[..., 0] + self.arena_half) * (1.0 / GRID_STEP)
        v = (p[..., 1] + self.arena_half) * (1.0 / GRID_STEP)
        i = np.minimum(np.maximum(u.astype(np.intp), 0), n - 2)  # truncation = floor inside the table
        j = np.minimum(np.maximum(v.astype(np.intp), 0), n - 2)
        fu = np.minimum(np.maximum(u - i, 0.0), 1.0)
        fv = np.minimum(np.maximum(v - j, 0.0), 1.0)
        w00, w10, w01, w11 = (1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv

        def interp(tab: np.ndarray) -> np.ndarray:
            return w00 * tab[i, j] + w10 * tab[i + 1, j] + w01 * tab[i, j + 1] + w11 * tab[i + 1, j + 1]

        if not with_gradient:
            return interp(d_tab), None
        return interp(d_tab), np.stack([interp(gx_tab), interp(gy_tab)], axis=-1)

    def gradient(self, points: np.ndarray, eps: float = 1e-3) -> np.ndarray:
        """(..., 2) -> (..., 2) central-difference gradient of :meth:`sdf` (unit length away from surfaces)."""
        p = np.asarray(points, np.float64)
        ex = np.array([eps, 0.0])
        ey = np.array([0.0, eps])
        gx = (self.sdf(p + ex) - self.sdf(p - ex)) / (2 * eps)
        gy = (self.sdf(p + ey) - self.sdf(p - ey)) / (2 * eps)
        g = np.stack([gx, gy], axis=-1)
        n = np.linalg.norm(g, axis=-1, keepdims=True)
        return g / np.maximum(n, 1e-9)

    def sample_free(self, rng: np.random.Generator, clearance: float, tries: int = 200) -> np.ndarray:
        """A uniformly drawn point with at least ``clearance`` to every surface."""
        a = self.arena_half
        for _ in range(tries):
            p = rng.uniform(-a, a, size=2)
            if self.sdf(p) >= clearance:
                return p
        raise RuntimeError(f"no free point with clearance {clearance} m after {tries} tries")


def _tint(rng: np.random.Generator, n: int, sat: tuple[float, float], val: tuple[float, float]) -> np.ndarray:
    """``n`` random colours from hue/saturation/value ranges -> (n, 3) RGB in [0, 1]."""
    h = rng.uniform(0.0, 1.0, n)
    s = rng.uniform(*sat, n)
    v = rng.uniform(*val, n)
    i = np.floor(h * 6).astype(int) % 6
    f = h * 6 - np.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    table = np.stack(
        [np.stack(c, -1) for c in ((v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q))], 0
    )  # (6, n, 3)
    return table[i, np.arange(n)]


def generate_layout(config: WorldConfig, layout_rng: np.random.Generator, looks_rng: np.random.Generator) -> Layout:
    """Place obstacles and landmarks (``layout_rng``) and choose their appearance (``looks_rng``)."""
    a = config.arena_half
    n_cyl = int(layout_rng.integers(config.n_cylinders[0], config.n_cylinders[1] + 1))
    n_box = int(layout_rng.integers(config.n_boxes[0], config.n_boxes[1] + 1))
    n_cyl, n_box = min(n_cyl, MAX_CYLINDERS), min(n_box, MAX_BOXES)
    # Obstacles as bounding circles during placement: keeps a gap of min_gap between any two.
    placed: list[tuple[float, float, float]] = []
    cylinders: list[list[float]] = []
    boxes: list[list[float]] = []

    def place(radius: float) -> tuple[float, float] | None:
        lim = a - config.wall_margin - radius
        for _ in range(60):
            x, y = layout_rng.uniform(-lim, lim, 2)
            if all(np.hypot(x - px, y - py) >= radius + pr + config.min_gap for px, py, pr in placed):
                placed.append((x, y, radius))
                return float(x), float(y)
        return None

    for _ in range(n_cyl):
        r = float(layout_rng.uniform(0.15, 0.6))
        h = float(layout_rng.uniform(0.8, 2.5))
        xy = place(r)
        if xy is not None:
            cylinders.append([xy[0], xy[1], r, h])
    for _ in range(n_box):
        hx, hy = (float(v) for v in layout_rng.uniform(0.2, 1.0, 2))
        h = float(layout_rng.uniform(0.5, 1.5))
        yaw = float(layout_rng.uniform(-np.pi, np.pi))
        xy = place(float(np.hypot(hx, hy)))
        if xy is not None:
            boxes.append([xy[0], xy[1], hx, hy, h, yaw])
    # Landmarks: towers 2-6 m behind the walls, spread around the perimeter at seeded angles.
    n_lm = min(config.n_landmarks, MAX_LANDMARKS)
    base = layout_rng.uniform(0, 2 * np.pi)
    angles = base + 2 * np.pi * (np.arange(n_lm) + layout_rng.uniform(-0.3, 0.3, n_lm)) / n_lm
    landmarks = []
    for ang in angles:
        c, s = np.cos(ang), np.sin(ang)
        to_wall = a / max(abs(c), abs(s))  # distance from the centre to the wall along this ray
        dist = to_wall + float(layout_rng.uniform(2.5, 6.0))
        landmarks.append(
            [dist * c, dist * s, float(layout_rng.uniform(0.8, 1.8)), float(layout_rng.uniform(5.0, 10.0)),
             float(layout_rng.integers(0, 3))]
        )
    n_peds = min(int(layout_rng.integers(config.n_pedestrians[0], config.n_pedestrians[1] + 1)), MAX_PEDESTRIANS)

    n_panels = 4 * config.panels_per_side
    looks = Looks(
        panel_rgb=_tint(looks_rng, n_panels, (0.35, 0.9), (0.55, 1.0)),
        panel_tex=looks_rng.integers(0, N_FACADE_TEXTURES, n_panels),
        cylinder_rgb=_tint(looks_rng, len(cylinders), (0.5, 1.0), (0.5, 1.0)),
        cylinder_tex=looks_rng.integers(0, N_OBSTACLE_TEXTURES, len(cylinders)),
        box_rgb=_tint(looks_rng, len(boxes), (0.3, 0.9), (0.45, 0.95)),
        box_tex=looks_rng.integers(0, N_OBSTACLE_TEXTURES, len(boxes)),
        landmark_rgb=_tint(looks_rng, n_lm, (0.7, 1.0), (0.7, 1.0)),
        floor_rgb=_tint(looks_rng, 1, (0.05, 0.3), (0.75, 1.0))[0],
        ped_shirt=_tint(looks_rng, n_peds, (0.5, 1.0), (0.4, 1.0)),
        ped_trousers=_tint(looks_rng, n_peds, (0.1, 0.6), (0.15, 0.5)),
        ped_skin=_tint(looks_rng, n_peds, (0.3, 0.6), (0.45, 0.95)),
        # Drawn last and for every slot, so the looks above are those of the world before unmapped obstacles.
        unmapped_rgb=_tint(looks_rng, 2 * MAX_UNMAPPED, (0.4, 1.0), (0.45, 1.0)),
        unmapped_tex=looks_rng.integers(0, N_OBSTACLE_TEXTURES, 2 * MAX_UNMAPPED),
    )
    return Layout(
        config=config,
        cylinders=np.asarray(cylinders, np.float64).reshape(-1, 4),
        boxes=np.asarray(boxes, np.float64).reshape(-1, 6),
        landmarks=np.asarray(landmarks, np.float64).reshape(-1, 5),
        n_pedestrians=n_peds,
        looks=looks,
    )
