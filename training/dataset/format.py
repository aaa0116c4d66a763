"""The vanp dataset format on disk: writer and reader (documented in docs/data.md).

A dataset is a directory::

    manifest.json          versioned; source, action limits, velocity source, image size,
                           provenance, and one record (length, group, sha256) per trajectory
    splits.json            {"seed", "train", "val", "test"}: trajectory ids, split by group (world/bag)
    <trajectory id>/
        frames/000000.jpg  RGB JPEG frames at the model size, one per 4 Hz step
        arrays.npz         t, x, y, yaw, v, w (float64, one per frame); optional gt_x, gt_y, gt_yaw;
                           optional far_x, far_y (n,) and route_x, route_y (n, K): the global planner's
                           far goal and route, robot frame at each step (the ``planner`` local goal)
        extras.npz         optional per-frame arrays (e.g. segmentation), never needed for training

No pickle anywhere: arrays load with ``allow_pickle=False``. Every file is written to a temporary
name and renamed, trajectories as whole directories, the manifest last, so a killed writer never
leaves a dataset that looks complete. The built-in world and bag ingestion both write through
:func:`write_trajectory` + :func:`write_manifest` (or the :class:`DatasetWriter` wrapper).
"""

from __future__ import annotations

import hashlib
import io
import json
import re
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from export import atomic
from export.atomic import atomic_write_json
from export.contract import crop_resize
from training.errors import DatasetError

FORMAT_NAME = "vanp-dataset"
FORMAT_VERSION = 1
ARRAY_KEYS = ("t", "x", "y", "yaw", "v", "w")
GT_KEYS = ("gt_x", "gt_y", "gt_yaw")
FAR_KEYS = ("far_x", "far_y")  # (n,) far goal in the robot frame at each step (x forward, y left)
ROUTE_KEYS = ("route_x", "route_y")  # (n, K) planner route sampled at fixed arclength, same frame
VELOCITY_SOURCES = ("cmd_vel", "joystick", "odometry", "expert", "derived")
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,127}$")


@dataclass
class TrajectoryRecord:
    """Manifest entry for one trajectory."""

    id: str
    length: int  # number of 4 Hz steps (= frames)
    group: str  # world seed or bag name; splits never divide a group
    sha256: str  # of arrays.npz followed by every frame file, in order
    has_gt: bool = False
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass
class Manifest:
    """The dataset's ``manifest.json``."""

    source: dict[str, Any]  # e.g. {"kind": "sim", "seed": 0} or {"kind": "rosbag", "preset": ...}
    action_min: tuple[float, float]  # (v m/s, ω rad/s), the robot's limits used to normalize actions
    action_max: tuple[float, float]
    velocity_source: str  # one of VELOCITY_SOURCES
    rate_hz: float = 4.0
    image_height: int = 98
    image_width: int = 126
    provenance: dict[str, Any] = field(default_factory=dict)
    trajectories: list[TrajectoryRecord] = field(default_factory=list)
    created: str = ""
    format: str = FORMAT_NAME
    version: int = FORMAT_VERSION

    def to_json(self) -> dict[str, Any]:
        """Plain JSON dict."""
        d = asdict(self)
        d["action_min"] = list(self.action_min)
        d["action_max"] = list(self.action_max)
        return d

    @classmethod
    def from_json(cls, data: dict[str, Any], path: Path) -> Manifest:
        """Parse and validate; errors name ``path``."""
        if not isinstance(data, dict) or data.get("format") != FORMAT_NAME:
            raise DatasetError(f"{path}: not a vanp dataset manifest (expected \"format\": \"{FORMAT_NAME}\")")
        version = data.get("version")
        if version != FORMAT_VERSION:
            raise DatasetError(
                f"{path}: unknown dataset format version {version!r} (this vanp reads version {FORMAT_VERSION})"
            )
        try:
            trajs = [TrajectoryRecord(**t) for t in data["trajectories"]]
            return cls(
                source=dict(data["source"]),
                action_min=(float(data["action_min"][0]), float(data["action_min"][1])),
                action_max=(float(data["action_max"][0]), float(data["action_max"][1])),
                velocity_source=str(data["velocity_source"]),
                rate_hz=float(data["rate_hz"]),
                image_height=int(data["image_height"]),
                image_width=int(data["image_width"]),
                provenance=dict(data.get("provenance", {})),
                trajectories=trajs,
                created=str(data.get("created", "")),
            )
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise DatasetError(f"{path}: malformed manifest ({type(exc).__name__}: {exc})") from None


def manifest_sha256(root: Path) -> str:
    """sha256 of a dataset's manifest.json, the dataset's identity in checkpoints' provenance."""
    return hashlib.sha256((Path(root) / "manifest.json").read_bytes()).hexdigest()


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def encode_jpeg(frame: np.ndarray, quality: int = 90) -> bytes:
    """RGB uint8 (H, W, 3) -> JPEG bytes."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame, mode="RGB").save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def decode_image(data: bytes) -> np.ndarray:
    """JPEG/PNG bytes -> RGB uint8 (H, W, 3)."""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as img:
        return np.asarray(img.convert("RGB"))


def write_trajectory(
    root: Path,
    traj_id: str,
    frames: Sequence[np.ndarray | bytes],
    arrays: dict[str, np.ndarray],
    *,
    group: str,
    image_size: tuple[int, int] = (98, 126),
    extras: dict[str, np.ndarray] | None = None,
    meta: dict[str, Any] | None = None,
    jpeg_quality: int = 90,
) -> TrajectoryRecord:
    """Write one trajectory directory atomically and return its manifest record.

    ``frames``: RGB uint8 arrays of any size (centre-cropped and resized to ``image_size`` with the
    contract's function) or already-encoded JPEG bytes at ``image_size``. ``arrays`` must hold
    ``t, x, y, yaw, v, w`` (one value per frame) and may hold ``gt_x, gt_y, gt_yaw``.
    Safe to call from several processes at once for different ids.
    """
    if not _ID_RE.match(traj_id):
        raise DatasetError(f"trajectory id {traj_id!r} must match {_ID_RE.pattern}")
    n = len(frames)
    if n == 0:
        raise DatasetError(f"trajectory {traj_id}: no frames")
    missing = [k for k in ARRAY_KEYS if k not in arrays]
    if missing:
        raise DatasetError(f"trajectory {traj_id}: arrays missing {missing}")
    has_gt = all(k in arrays for k in GT_KEYS)
    has_plan = all(k in arrays for k in FAR_KEYS + ROUTE_KEYS)
    keys = ARRAY_KEYS + (GT_KEYS if has_gt else ()) + (FAR_KEYS + ROUTE_KEYS if has_plan else ())
    clean: dict[str, np.ndarray] = {}
    for k in keys:
        a = np.asarray(arrays[k], np.float64)
        if k in ROUTE_KEYS:
            if a.ndim != 2 or a.shape[0] != n or a.shape[1] < 2:
                raise DatasetError(f"trajectory {traj_id}: array {k!r} has shape {a.shape}, expected ({n}, K >= 2)")
        elif a.shape != (n,):
            raise DatasetError(f"trajectory {traj_id}: array {k!r} has shape {a.shape}, expected ({n},)")
        if not np.all(np.isfinite(a)):
            raise DatasetError(f"trajectory {traj_id}: array {k!r} has non-finite values")
        clean[k] = a
    if np.any(np.diff(clean["t"]) <= 0):
        raise DatasetError(f"trajectory {traj_id}: timestamps t must be strictly increasing")

    root = Path(root)
    # Unsynced: the trajectory lands inside a dataset that is itself published (and fsynced) as a whole.
    with atomic.staged(root / traj_id, sync=False) as tmp:
        (tmp / "frames").mkdir()
        digest = hashlib.sha256()
        buf = io.BytesIO()
        np.savez(buf, **clean)
        arr_bytes = buf.getvalue()
        (tmp / "arrays.npz").write_bytes(arr_bytes)
        digest.update(arr_bytes)
        h, w = image_size
        for i, frame in enumerate(frames):
            if isinstance(frame, bytes | bytearray):
                data = bytes(frame)
            else:
                img = np.asarray(frame)
                if img.shape[:2] != (h, w) or img.ndim != 3 or img.shape[2] != 3:
                    img = crop_resize(img, h, w)
                data = encode_jpeg(img, jpeg_quality)
            (tmp / "frames" / f"{i:06d}.jpg").write_bytes(data)
            digest.update(data)
        if extras:
            ebuf = io.BytesIO()
            np.savez_compressed(ebuf, **{k: np.asarray(v) for k, v in extras.items()})
            (tmp / "extras.npz").write_bytes(ebuf.getvalue())
    return TrajectoryRecord(id=traj_id, length=n, group=group, sha256=digest.hexdigest(), has_gt=has_gt, meta=meta or {})


def make_splits(
    records: Iterable[TrajectoryRecord], fractions: tuple[float, float, float] = (0.8, 0.1, 0.1), seed: int = 0
) -> dict[str, Any]:
    """Split trajectory ids into train/val/test by *group*, seeded; a group never spans two splits.

    Every non-empty split gets at least one group when there are at least three groups.
    """
    recs = sorted(records, key=lambda r: r.id)
    groups = sorted({r.group for r in recs})
    rng = np.random.default_rng(seed)
    order = [groups[i] for i in rng.permutation(len(groups))]
    n = len(order)
    n_test = round(fractions[2] * n)
    n_val = round(fractions[1] * n)
    if n >= 3:
        n_test = max(n_test, 1 if fractions[2] > 0 else 0)
        n_val = max(n_val, 1 if fractions[1] > 0 else 0)
    n_test = min(n_test, n)
    n_val = min(n_val, n - n_test)
    test_g = set(order[:n_test])
    val_g = set(order[n_test : n_test + n_val])
    split: dict[str, Any] = {"seed": seed, "fractions": list(fractions), "train": [], "val": [], "test": []}
    for r in recs:
        key = "test" if r.group in test_g else "val" if r.group in val_g else "train"
        split[key].append(r.id)
    return split


def write_manifest(root: Path, manifest: Manifest, splits: dict[str, Any]) -> None:
    """Write splits.json then manifest.json (the manifest last: its presence marks a complete dataset)."""
    root = Path(root)
    ids = {r.id for r in manifest.trajectories}
    for name in ("train", "val", "test"):
        unknown = set(splits.get(name, [])) - ids
        if unknown:
            raise DatasetError(f"splits.json: {name} names unknown trajectories {sorted(unknown)[:3]}")
    if manifest.velocity_source not in VELOCITY_SOURCES:
        raise DatasetError(f"velocity_source must be one of {VELOCITY_SOURCES}, got {manifest.velocity_source!r}")
    if not manifest.created:
        manifest.created = datetime.now(timezone.utc).isoformat(timespec="seconds")
    atomic_write_json(root / "splits.json", splits)
    atomic_write_json(root / "manifest.json", manifest.to_json())


class DatasetWriter:
    """Convenience wrapper: ``add()`` trajectories, then ``close()`` writes splits and manifest."""

    def __init__(
        self,
        root: Path,
        *,
        source: dict[str, Any],
        action_min: tuple[float, float],
        action_max: tuple[float, float],
        velocity_source: str,
        rate_hz: float = 4.0,
        image_size: tuple[int, int] = (98, 126),
        provenance: dict[str, Any] | None = None,
        split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1),
        split_seed: int = 0,
    ) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.image_size = image_size
        self.split_fractions = split_fractions
        self.split_seed = split_seed
        self.manifest = Manifest(
            source=source,
            action_min=action_min,
            action_max=action_max,
            velocity_source=velocity_source,
            rate_hz=rate_hz,
            image_height=image_size[0],
            image_width=image_size[1],
            provenance=provenance or {},
        )

    def add(self, traj_id: str, frames: Sequence[np.ndarray | bytes], arrays: dict[str, np.ndarray], **kw: Any) -> TrajectoryRecord:
        """Write one trajectory (see :func:`write_trajectory`) and remember its record."""
        kw.setdefault("group", traj_id)
        rec = write_trajectory(self.root, traj_id, frames, arrays, image_size=self.image_size, **kw)
        self.add_record(rec)
        return rec

    def add_record(self, rec: TrajectoryRecord) -> None:
        """Register a trajectory written elsewhere (e.g. by a worker process)."""
        self.manifest.trajectories = [r for r in self.manifest.trajectories if r.id != rec.id] + [rec]

    def close(self) -> Manifest:
        """Write splits.json and manifest.json; returns the manifest."""
        self.manifest.trajectories.sort(key=lambda r: r.id)
        splits = make_splits(self.manifest.trajectories, self.split_fractions, self.split_seed)
        write_manifest(self.root, self.manifest, splits)
        return self.manifest

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type: Any, *_: Any) -> None:
        if exc_type is None:
            self.close()


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


@dataclass
class Trajectory:
    """One trajectory's arrays (float64, one entry per 4 Hz step) and frame paths."""

    id: str
    group: str
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    v: np.ndarray
    w: np.ndarray
    frame_paths: list[Path]
    gt: np.ndarray | None = None  # (n, 3) ground-truth x, y, yaw when the source has one
    far_goal: np.ndarray | None = None  # (n, 2) global planner's far goal, robot frame at each step
    route: np.ndarray | None = None  # (n, K, 2) global planner's route, robot frame, fixed arclength steps

    def __len__(self) -> int:
        return len(self.t)

    @property
    def pose(self) -> np.ndarray:
        """(n, 3) odometry x, y, yaw (yaw unwrapped)."""
        return np.stack([self.x, self.y, np.unwrap(self.yaw)], axis=-1)

    @property
    def actions(self) -> np.ndarray:
        """(n, 2) physical (v, ω)."""
        return np.stack([self.v, self.w], axis=-1)


class Dataset:
    """A dataset directory opened for reading; validates the manifest, splits and files."""

    def __init__(self, root: Path, manifest: Manifest, splits: dict[str, list[str]]) -> None:
        self.root = Path(root)
        self.manifest = manifest
        self.splits = splits
        self._records = {r.id: r for r in manifest.trajectories}

    @classmethod
    def open(cls, root: Path | str) -> Dataset:
        """Open ``root``; raises :class:`DatasetError` naming the file and the expectation."""
        root = Path(root)
        if not root.is_dir():
            raise DatasetError(f"{root}: dataset directory does not exist")
        mpath = root / "manifest.json"
        if not mpath.is_file():
            raise DatasetError(f"{mpath}: missing (a dataset needs manifest.json; is the dataset complete?)")
        manifest = Manifest.from_json(_read_json(mpath), mpath)
        spath = root / "splits.json"
        if not spath.is_file():
            raise DatasetError(f"{spath}: missing (a dataset needs splits.json)")
        raw = _read_json(spath)
        ids = {r.id for r in manifest.trajectories}
        splits: dict[str, list[str]] = {}
        for name in ("train", "val", "test"):
            lst = raw.get(name, []) if isinstance(raw, dict) else None
            if not isinstance(lst, list):
                raise DatasetError(f"{spath}: {name!r} must be a list of trajectory ids")
            unknown = set(lst) - ids
            if unknown:
                raise DatasetError(f"{spath}: {name} names trajectories not in the manifest: {sorted(unknown)[:3]}")
            splits[name] = list(lst)
        for r in manifest.trajectories:
            if not (root / r.id / "arrays.npz").is_file():
                raise DatasetError(f"{root / r.id / 'arrays.npz'}: missing (listed in the manifest)")
        return cls(root, manifest, splits)

    @property
    def ids(self) -> list[str]:
        """All trajectory ids, sorted."""
        return sorted(self._records)

    def split_ids(self, split: str) -> list[str]:
        """Trajectory ids of ``split`` (train/val/test/all); an empty split is an error."""
        if split == "all":
            ids = self.ids
        elif split in self.splits:
            ids = self.splits[split]
        else:
            raise DatasetError(f"unknown split {split!r}; expected train, val, test or all")
        if not ids:
            raise DatasetError(f"{self.root / 'splits.json'}: split {split!r} is empty")
        return ids

    def record(self, traj_id: str) -> TrajectoryRecord:
        """The manifest record of one trajectory."""
        return self._records[traj_id]

    def trajectory(self, traj_id: str) -> Trajectory:
        """Load one trajectory's arrays (no frames decoded)."""
        rec = self._records.get(traj_id)
        if rec is None:
            raise DatasetError(f"{self.root}: no trajectory {traj_id!r} in the manifest")
        path = self.root / traj_id / "arrays.npz"
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: np.asarray(z[k], np.float64) for k in z.files}
        except (OSError, ValueError, KeyError) as exc:
            raise DatasetError(f"{path}: unreadable arrays ({exc})") from None
        missing = [k for k in ARRAY_KEYS if k not in arrays]
        if missing:
            raise DatasetError(f"{path}: missing arrays {missing}")
        n = rec.length
        for k in ARRAY_KEYS:
            if arrays[k].shape != (n,):
                raise DatasetError(f"{path}: {k!r} has {arrays[k].shape[0]} entries, manifest says {n}")
        frames = [self.root / traj_id / "frames" / f"{i:06d}.jpg" for i in range(n)]
        gt = np.stack([arrays[k] for k in GT_KEYS], axis=-1) if all(k in arrays for k in GT_KEYS) else None
        far = route = None
        if all(k in arrays for k in FAR_KEYS + ROUTE_KEYS):
            far = np.stack([arrays[k] for k in FAR_KEYS], axis=-1)
            route = np.stack([arrays[k] for k in ROUTE_KEYS], axis=-1)
            if far.shape != (n, 2) or route.ndim != 3 or route.shape[0] != n:
                raise DatasetError(f"{path}: far_x/far_y/route_x/route_y must have {n} rows (one per step)")
        return Trajectory(
            id=traj_id, group=rec.group, frame_paths=frames, gt=gt, far_goal=far, route=route,
            **{k: arrays[k] for k in ARRAY_KEYS},
        )

    def read_frames(self, traj_id: str, verify: bool = True) -> np.ndarray:
        """Decode all frames of a trajectory -> (n, H, W, 3) uint8; optionally verify the checksum."""
        rec = self._records[traj_id]
        digest = hashlib.sha256()
        digest.update((self.root / traj_id / "arrays.npz").read_bytes())
        h, w = self.manifest.image_height, self.manifest.image_width
        out = np.empty((rec.length, h, w, 3), np.uint8)
        for i in range(rec.length):
            p = self.root / traj_id / "frames" / f"{i:06d}.jpg"
            try:
                data = p.read_bytes()
            except OSError:
                raise DatasetError(f"{p}: missing frame (trajectory has {rec.length} frames)") from None
            digest.update(data)
            try:
                img = decode_image(data)
            except Exception:  # noqa: BLE001 - PIL raises several types for corrupt data
                raise DatasetError(f"{p}: not a decodable JPEG") from None
            if img.shape != (h, w, 3):
                raise DatasetError(f"{p}: frame is {img.shape[1]}x{img.shape[0]}, manifest says {w}x{h}")
            out[i] = img
        if verify and digest.hexdigest() != rec.sha256:
            raise DatasetError(f"{self.root / traj_id}: checksum mismatch (files changed since manifest.json was written)")
        return out


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: corrupt JSON ({exc.msg} at line {exc.lineno})") from None
    except UnicodeDecodeError as exc:  # a flipped bit in the file
        raise DatasetError(f"{path}: corrupt JSON (not UTF-8 at byte {exc.start})") from None
    except OSError as exc:
        raise DatasetError(f"{path}: unreadable ({exc.strerror})") from None
