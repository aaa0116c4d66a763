"""``vanp-data request``: write a ``POST /predict`` request from one dataset window (for curl and demos).

Takes τP consecutive frames (oldest first) of a trajectory and the local goal (polar, in the robot
frame at the last frame: what training's ``auto`` goal uses — on a dataset with the planner's routes
the ``planner`` point ``--lookahead`` m along the route, else the odometry position ``--horizon``
steps ahead) and the robot's odometry velocity over the frames (``velocity``: a model that takes it
needs it, others ignore it), and writes the JSON body with base64 frames; with ``--jpeg-dir`` also the frames as ``frame_0.jpg`` ... for a
multipart upload. The JPEG bytes are the dataset's own files, so the service decodes the very
pixels the model was trained on.
"""

from __future__ import annotations

import argparse
import base64
import json
from pathlib import Path

from export.atomic import atomic_write_bytes, atomic_write_json
from export.contract import polar_goal, window_velocity
from training.dataset.format import Dataset
from training.errors import UserError


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Flags of ``vanp-data request``."""
    p.add_argument("--dataset", type=Path, required=True, help="dataset directory (e.g. from vanp-data synth)")
    p.add_argument("--out", type=Path, default=Path("request.json"), help="JSON request file to write")
    p.add_argument("--split", help="split to take the trajectory from (train/val/test/all; default: test, "
                   "or all when the test split is empty)")
    p.add_argument("--trajectory", help="trajectory id (default: the split's first)")
    p.add_argument("--step", type=int, help="index of the newest frame t (default: the first full window)")
    p.add_argument("--frames", type=int, default=6, help="τP, frames of history (default 6)")
    p.add_argument("--horizon", type=int, default=20,
                   help="window length ahead; without planner routes the goal is the odometry position this many steps ahead")
    p.add_argument("--lookahead", type=float, default=5.0,
                   help="with planner routes (built-in world): goal = the point this many metres along the route")
    p.add_argument("--jpeg-dir", type=Path, help="also write frame_0.jpg .. frame_{τP-1}.jpg here (curl -F)")


def build_request(
    dataset: Path, *, split: str | None = None, trajectory: str | None = None, step: int | None = None,
    n_frames: int = 6, horizon: int = 20, lookahead: float = 5.0,
) -> tuple[dict[str, object], list[bytes]]:
    """The ``/predict`` JSON body and the raw JPEG bytes (oldest first) of one window."""
    if n_frames < 1 or horizon < 1:
        raise UserError(f"--frames and --horizon must be >= 1, got {n_frames} and {horizon}")
    ds = Dataset.open(dataset)
    if split is None:
        split = "test" if ds.splits.get("test") else "all"
    tid = trajectory or ds.split_ids(split)[0]
    traj = ds.trajectory(tid)
    n = len(traj)
    lo, hi = n_frames - 1, n - 1 - horizon
    if hi < lo:
        raise UserError(f"trajectory {tid} has {n} steps; a window needs at least {n_frames + horizon}")
    t = lo if step is None else step
    if not lo <= t <= hi:
        raise UserError(f"--step must be in [{lo}, {hi}] for trajectory {tid} ({n} steps), got {t}")
    jpegs = []
    for i in range(t - n_frames + 1, t + 1):
        path = traj.frame_paths[i]
        try:
            jpegs.append(path.read_bytes())
        except OSError:
            raise UserError(f"{path}: missing frame") from None
    pose = traj.pose
    if traj.route is not None:  # the planner goal: L along the logged route (robot frame at t)
        import numpy as np

        step_m = float(ds.manifest.provenance.get("local_goal", {}).get("route_step_m", 0.25))
        s = np.arange(traj.route.shape[1]) * step_m
        xy = np.array([np.interp(lookahead, s, traj.route[t, :, 0]), np.interp(lookahead, s, traj.route[t, :, 1])])
        distance, bearing = (float(v) for v in polar_goal(np.zeros(3), xy))
    else:
        distance, bearing = (float(v) for v in polar_goal(pose[t], pose[t + horizon, :2]))
    # The robot's odometry over the τP frames (a model that takes it needs it; others ignore it).
    velocity = window_velocity(pose[max(0, t - n_frames) : t + 1], n_frames, 1.0 / float(ds.manifest.rate_hz))
    body: dict[str, object] = {
        "frames": [base64.b64encode(b).decode("ascii") for b in jpegs],
        "goal": {"distance": round(distance, 6), "bearing": round(bearing, 6)},
        "velocity": [[round(float(v), 6), round(float(w), 6)] for v, w in velocity],
        "request_id": f"{tid}-{t:06d}",
    }
    return body, jpegs


def run(args: argparse.Namespace) -> int:
    """Write the request file (and the JPEGs) and print how to send them."""
    body, jpegs = build_request(
        args.dataset, split=args.split, trajectory=args.trajectory, step=args.step,
        n_frames=args.frames, horizon=args.horizon, lookahead=args.lookahead,
    )
    atomic_write_json(args.out, body)
    goal = body["goal"]
    assert isinstance(goal, dict)
    print(f"wrote {args.out} ({body['request_id']}, goal distance {goal['distance']:.3f} m, "
          f"bearing {goal['bearing']:.3f} rad)")
    print(f"  curl -s -H 'Content-Type: application/json' --data @{args.out} http://127.0.0.1:8000/predict")
    if args.jpeg_dir is not None:
        args.jpeg_dir.mkdir(parents=True, exist_ok=True)
        names = []
        for i, data in enumerate(jpegs):
            atomic_write_bytes(args.jpeg_dir / f"frame_{i}.jpg", data)
            names.append(f"-F frames=@{args.jpeg_dir / f'frame_{i}.jpg'}")
        velocity = json.dumps(body["velocity"], separators=(",", ":"))
        print(f"  curl -s {' '.join(names)} -F distance={goal['distance']} -F bearing={goal['bearing']} "
              f"-F 'velocity={velocity}' http://127.0.0.1:8000/predict")
    return 0

