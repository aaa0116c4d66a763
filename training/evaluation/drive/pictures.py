"""Pictures of closed-loop runs: a top-down map per run, and the camera view with the predicted path drawn in.

- :func:`topdown_png`: arena, obstacles (mapped grey, unmapped orange), pedestrian tracks, the expert's
  path (dashed) and the driver's, the goals (numbered; green reached, red not, white open at the end), and
  contact marks (x, coloured by what was touched: red a mapped obstacle, navy an unmapped one, black the
  wall, pink a pedestrian).
- :func:`camera_gif`: the slot frames of a run (upscaled), each with the answer's waypoints projected
  onto the floor through the camera's pinhole model (0.6 m high, 90° horizontal FOV, looking ahead).
Files are written atomically.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from export.atomic import atomic_write_bytes
from training.evaluation.drive.goals import CENSORED, REACHED
from training.evaluation.drive.harness import RunLog
from training.world.env import CONTACT_KINDS
from training.world.scene import Layout

#: Contact marks by what was touched (unmapped obstacles themselves are drawn orange, mapped ones grey).
_CONTACT_COLOURS = {"wall": "black", "mapped": "#d62728", "unmapped": "#1a1a80", "pedestrian": "#e377c2"}


def _obstacles(ax, layout: Layout, unmapped: bool) -> None:  # noqa: ANN001 - a matplotlib Axes
    from matplotlib.patches import Circle, Polygon

    colour = "#f28e2b" if unmapped else "#9a9a9a"
    cyl = getattr(layout, "unmapped_cylinders", None) if unmapped else layout.cylinders
    box = getattr(layout, "unmapped_boxes", None) if unmapped else layout.boxes
    for x, y, r, *_ in np.asarray(cyl if cyl is not None else np.empty((0, 4))).reshape(-1, 4):
        ax.add_patch(Circle((x, y), r, color=colour, zorder=2))
    for x, y, hx, hy, _h, yaw in np.asarray(box if box is not None else np.empty((0, 6))).reshape(-1, 6):
        c, s = math.cos(yaw), math.sin(yaw)
        corners = [(x + c * dx - s * dy, y + s * dx + c * dy) for dx, dy in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy))]
        ax.add_patch(Polygon(corners, closed=True, color=colour, zorder=2))


def topdown_png(path: Path, layout: Layout, run: RunLog, expert: RunLog | None = None, title: str | None = None) -> None:
    """Write the top-down picture of one run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = layout.config.arena_half
    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    ax.add_patch(plt.Rectangle((-a, -a), 2 * a, 2 * a, fill=False, lw=2, color="k"))
    _obstacles(ax, layout, unmapped=False)
    _obstacles(ax, layout, unmapped=True)
    peds = run.ped_xy  # (T + 1, P, 2)
    for p in range(peds.shape[1] if peds.ndim == 3 else 0):
        ax.plot(peds[:, p, 0], peds[:, p, 1], color="#b07aa1", lw=0.8, alpha=0.6, zorder=3,
                label="pedestrians" if p == 0 else None)
    if expert is not None:
        ax.plot(expert.poses[:, 0], expert.poses[:, 1], "--", color="#555555", lw=1.2, zorder=4, label="expert")
    ax.plot(run.poses[:, 0], run.poses[:, 1], color="#1f77b4", lw=1.8, zorder=5, label=run.driver)
    ax.plot(*run.poses[0, :2], "o", color="#1f77b4", ms=8, zorder=6)
    hits = np.flatnonzero(run.contact)
    if len(hits) and len(run.contact_kind) == len(run.contact):  # marks by what was touched
        kinds = np.asarray([k or "" for k in run.contact_kind])
        for kind in CONTACT_KINDS:
            at = np.flatnonzero(kinds == kind)
            if len(at):
                ax.plot(run.poses[at + 1, 0], run.poses[at + 1, 1], "x", color=_CONTACT_COLOURS[kind], ms=7, mew=2,
                        zorder=7, label=f"contact: {kind} ({len(at)} ticks)")
    elif len(hits):
        ax.plot(run.poses[hits + 1, 0], run.poses[hits + 1, 1], "x", color="red", ms=7, mew=2, zorder=7,
                label=f"contact ({len(hits)} ticks)")
    for g in run.goals:  # green reached, red failed / timed out, white still open when the run ended
        colour = {REACHED: "#2ca02c", CENSORED: "white"}.get(g.outcome, "#d62728")
        ax.plot(*g.goal, "*", ms=13, color=colour, mec="k", zorder=8)
        ax.annotate(str(g.index), g.goal, xytext=(4, 4), textcoords="offset points", fontsize=8, zorder=9)
    reached = sum(g.outcome == REACHED for g in run.goals)
    scored = sum(g.outcome != "censored" for g in run.goals)
    ax.set_title(title or f"world {run.seed}: {run.driver}, {reached}/{scored} goals, {int(run.contact.sum())} contact ticks",
                 fontsize=10)
    ax.set_xlim(-a - 0.5, a + 0.5)
    ax.set_ylim(-a - 0.5, a + 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper right", fontsize=7, framealpha=0.85)
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def project_floor(waypoints: np.ndarray, height: int, width: int, camera_height: float = 0.6,
                  hfov_deg: float = 90.0) -> np.ndarray:
    """(N, 2+) robot-frame floor points (x forward, y left) -> (M, 2) pixel (u, v) of those in front."""
    f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    p = np.asarray(waypoints, np.float64)[:, :2]
    p = p[p[:, 0] > 0.25]
    u = width / 2.0 - f * p[:, 1] / p[:, 0]
    v = height / 2.0 + f * camera_height / p[:, 0]
    return np.stack([u, v], axis=-1)


def camera_gif(path: Path, run: RunLog, scale: int = 2, max_frames: int = 240, fps: float = 4.0) -> None:
    """Write the camera view of a run (``record_frames``) as an animated GIF with each answer's path drawn in."""
    from PIL import Image, ImageDraw

    from training.world.render import CAMERA_HEIGHT, CAMERA_HFOV_DEG

    images = []
    for rgb, waypoints in run.gif[:max_frames]:
        h, w = rgb.shape[:2]
        img = Image.fromarray(rgb).resize((w * scale, h * scale), Image.NEAREST)
        if waypoints is not None:
            pts = np.vstack([[0.3, 0.0], np.asarray(waypoints)[:, :2]])
            uv = project_floor(pts, h, w, CAMERA_HEIGHT, CAMERA_HFOV_DEG) * scale
            if len(uv) >= 2:
                ImageDraw.Draw(img).line([tuple(p) for p in uv], fill=(255, 40, 40), width=3)
        images.append(img.convert("P", palette=Image.ADAPTIVE))
    if not images:
        return
    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    atomic_write_bytes(path, buf.getvalue())
