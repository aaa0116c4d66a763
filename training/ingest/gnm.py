"""Import and export the GNM / ViNT / NoMaD processed dataset format (visualnav-transformer).

The format (``peers.md`` §1.1): one folder per trajectory holding ``0.jpg, 1.jpg, ...`` (frames in
time order) and ``traj_data.pkl``, a pickled dict with ``position`` (N, 2) and ``yaw`` (N,). VANP's
own parser writes the same dict plus ``vw`` (N, 2), with the frames under ``rgb/``; both are read.
There are no timestamps: the frame index is the time base (4 Hz unless told otherwise).

Pickle can run code, so ``traj_data.pkl`` is read with :class:`RestrictedUnpickler`, which resolves
only the few numpy reconstruction helpers a pickled array needs and refuses every other global
(``os.system``, ``builtins.eval``, ...); the result must be plain containers of numbers and numeric
arrays. Velocities are taken from ``vw`` when every trajectory has it, otherwise derived from the
positions with the exact inverse of the contract's unicycle integration.
"""

from __future__ import annotations

import io
import logging
import pickle
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from export import atomic
from export.atomic import atomic_write_bytes
from export.contract import ActionSpec, crop_resize, wrap_angle
from training.dataset.format import (
    Dataset,
    DatasetWriter,
    decode_image,
)
from training.errors import DatasetError, UserError

log = logging.getLogger(__name__)

# (module, name) pairs a pickled numpy array / scalar / plain container may reference.
_ALLOWED_GLOBALS = {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy._core.numeric", "_frombuffer"),
    ("_codecs", "encode"),  # protocol-2 pickles store bytes as latin-1 text
    ("collections", "OrderedDict"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("builtins", "bytearray"),
}
_NUMPY1 = {"numpy.core.multiarray": "numpy._core.multiarray", "numpy.core.numeric": "numpy._core.numeric"}
_NUMBERED = re.compile(r"^(\d+)\.jpg$")


class UnsafePickleError(DatasetError):
    """A pickle referenced something other than plain containers and numpy arrays."""


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only numpy array / scalar reconstruction and plain containers."""

    def find_class(self, module: str, name: str) -> Any:
        module = _NUMPY1.get(module, module)  # pickles written by numpy 1.x
        if (module, name) not in _ALLOWED_GLOBALS:
            raise UnsafePickleError(
                f"refusing to load {module}.{name}: only plain containers and numpy arrays are accepted"
            )
        return super().find_class(module, name)

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError("refusing persistent ids: only plain containers and numpy arrays are accepted")


def safe_load_pickle(path: Path) -> Any:
    """Load a pickle file with :class:`RestrictedUnpickler`; errors name ``path``."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise DatasetError(f"{path}: unreadable ({exc.strerror})") from None
    try:
        obj = RestrictedUnpickler(io.BytesIO(data)).load()
    except UnsafePickleError as exc:
        raise UnsafePickleError(f"{path}: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - a corrupt pickle raises many types
        raise DatasetError(f"{path}: not a readable pickle ({type(exc).__name__}: {exc})") from None
    _check_plain(obj, path)
    return obj


def _check_plain(obj: Any, path: Path, depth: int = 0) -> None:
    if depth > 20:
        raise UnsafePickleError(f"{path}: nesting deeper than 20 levels")
    if obj is None or isinstance(obj, bool | int | float | complex | str | bytes | bytearray | np.generic):
        return
    if isinstance(obj, np.ndarray):
        if obj.dtype.hasobject:
            raise UnsafePickleError(f"{path}: object arrays are not accepted (numeric arrays only)")
        return
    if isinstance(obj, dict):
        for k, v in obj.items():
            _check_plain(k, path, depth + 1)
            _check_plain(v, path, depth + 1)
        return
    if isinstance(obj, list | tuple | set | frozenset):
        for v in obj:
            _check_plain(v, path, depth + 1)
        return
    raise UnsafePickleError(f"{path}: unexpected {type(obj).__name__} (plain containers and numpy arrays only)")


# --------------------------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------------------------


def velocities_from_poses(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(n,) poses -> (n,) (v, ω) such that integrating step k's (v, ω) for ``dt`` from pose k gives pose k+1.

    Exact inverse of :func:`export.contract.integrate_unicycle` when the poses lie on unicycle arcs:
    ω = Δyaw / dt; v = chord x (Δyaw/2) / sin(Δyaw/2) / dt, negative when the chord points backwards
    relative to the mid-arc heading. The last frame repeats the previous step's action.
    """
    n = len(x)
    if n < 2:
        return np.zeros(n), np.zeros(n)
    dyaw = wrap_angle(np.diff(yaw))  # (n-1,)
    dx, dy = np.diff(x), np.diff(y)
    mid = yaw[:-1] + dyaw / 2
    along = dx * np.cos(mid) + dy * np.sin(mid)  # chord projected on the mid-arc heading
    half = dyaw / 2
    arc = np.where(np.abs(half) < 1e-9, 1.0, half / np.where(np.abs(half) < 1e-9, 1.0, np.sin(half)))
    v = along * arc / dt
    w = dyaw / dt
    return np.append(v, v[-1]), np.append(w, w[-1])


# --------------------------------------------------------------------------------------------
# Import
# --------------------------------------------------------------------------------------------


@dataclass
class GnmTrajectory:
    """One GNM trajectory folder, validated."""

    name: str
    frames: list[Path]
    position: np.ndarray  # (n, 2) float64
    yaw: np.ndarray  # (n,) float64
    vw: np.ndarray | None  # (n, 2) when the pickle has it


def find_trajectories(root: Path) -> list[Path]:
    """Trajectory folders under ``root``: every directory holding a ``traj_data.pkl`` (sorted)."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: GNM dataset directory does not exist")
    found = sorted(p.parent for p in root.rglob("traj_data.pkl"))
    if not found:
        raise DatasetError(f"{root}: no trajectory folders (a GNM dataset has <traj>/traj_data.pkl + <traj>/0.jpg ...)")
    return found


def read_gnm_trajectory(folder: Path) -> GnmTrajectory:
    """Read and validate one trajectory folder (numbered JPEGs + traj_data.pkl)."""
    pkl = folder / "traj_data.pkl"
    data = safe_load_pickle(pkl)
    if not isinstance(data, dict):
        raise DatasetError(f"{pkl}: expected a dict with 'position' and 'yaw', got {type(data).__name__}")
    for key in ("position", "yaw"):
        if key not in data:
            raise DatasetError(f"{pkl}: missing key {key!r} (has {sorted(map(str, data))})")
    try:
        position = np.asarray(data["position"], np.float64)
        yaw = np.asarray(data["yaw"], np.float64).reshape(-1)
        vw = np.asarray(data["vw"], np.float64) if "vw" in data else None
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{pkl}: position / yaw / vw must be numeric arrays ({exc})") from None
    n = len(yaw)
    if position.ndim != 2 or position.shape[1] < 2 or position.shape[0] != n:
        raise DatasetError(f"{pkl}: 'position' has shape {position.shape}, expected ({n}, 2) to match 'yaw' ({n},)")
    position = position[:, :2]
    if vw is not None and vw.shape != (n, 2):
        raise DatasetError(f"{pkl}: 'vw' has shape {vw.shape}, expected ({n}, 2)")
    for name, a in (("position", position), ("yaw", yaw), ("vw", vw)):
        if a is not None and not np.all(np.isfinite(a)):
            raise DatasetError(f"{pkl}: {name!r} has non-finite values")
    img_dir = folder / "rgb" if (folder / "rgb").is_dir() and not (folder / "0.jpg").exists() else folder
    numbered = {int(m.group(1)): p for p in img_dir.iterdir() if (m := _NUMBERED.match(p.name))}
    missing = [i for i in range(n) if i not in numbered]
    if missing:
        raise DatasetError(
            f"{img_dir}: traj_data.pkl has {n} poses but frame {missing[0]}.jpg is missing "
            f"(found {len(numbered)} numbered JPEGs)"
        )
    if n == 0:
        raise DatasetError(f"{pkl}: empty trajectory")
    return GnmTrajectory(folder.name, [numbered[i] for i in range(n)], position, yaw, vw)


def import_gnm(
    src: Path | str,
    out: Path | str,
    *,
    rate_hz: float = 4.0,
    action_min: tuple[float, float] | None = None,
    action_max: tuple[float, float] | None = None,
    velocity_source: str | None = None,
    derive_velocities: bool = False,
    image_size: tuple[int, int] = (98, 126),
    split_seed: int = 0,
    progress: bool = True,
) -> Dataset:
    """Convert a visualnav-transformer processed dataset at ``src`` into a vanp dataset at ``out``.

    Velocities: the pickles' ``vw`` when all trajectories have one (recorded as ``velocity_source``,
    default ``cmd_vel`` as VANP's parser records commands), else derived from the poses (``derived``).
    Group = trajectory folder name with a trailing ``_<k>`` segment index removed, so the pieces of
    one bag stay in one split.
    """
    from tqdm import tqdm

    src, out = Path(src), Path(out)
    if rate_hz <= 0:
        raise UserError(f"--rate must be > 0 Hz, got {rate_hz}")
    if (out / "manifest.json").exists():
        raise UserError(f"{out}: already holds a dataset; choose an empty --out")
    folders = find_trajectories(src)
    trajs = [read_gnm_trajectory(f) for f in folders]  # validate everything before writing anything
    use_vw = not derive_velocities and all(t.vw is not None for t in trajs)
    vsource = (velocity_source or "cmd_vel") if use_vw else "derived"
    spec = ActionSpec()
    lo = tuple(action_min) if action_min else spec.action_min
    hi = tuple(action_max) if action_max else spec.action_max
    dt = 1.0 / rate_hz
    names: dict[str, int] = {}
    writer = DatasetWriter(
        out,
        source={"kind": "gnm", "path": str(src.resolve()), "trajectories": len(trajs)},
        action_min=lo,  # type: ignore[arg-type]
        action_max=hi,  # type: ignore[arg-type]
        velocity_source=vsource,
        rate_hz=rate_hz,
        image_size=image_size,
        provenance={"tool": "vanp-data import-gnm", "source": str(src.resolve()), "velocities": "vw" if use_vw else "derived from positions"},
        split_seed=split_seed,
    )
    for traj in tqdm(trajs, unit="traj", desc="import-gnm", disable=not progress or None):
        x, y = traj.position[:, 0], traj.position[:, 1]
        if use_vw:
            assert traj.vw is not None
            v, w = traj.vw[:, 0], traj.vw[:, 1]
        else:
            v, w = velocities_from_poses(x, y, traj.yaw, dt)
        frames = []
        for p in traj.frames:
            try:
                frames.append(crop_resize(decode_image(p.read_bytes()), *image_size))
            except Exception as exc:  # noqa: BLE001 - PIL raises several types for corrupt data
                raise DatasetError(f"{p}: not a decodable image ({type(exc).__name__})") from None
        base = re.sub(r"[^A-Za-z0-9_.\-]", "_", traj.name).lstrip("_.-")[:100] or "traj"
        traj_id = base if base not in names else f"{base}-{names[base]}"
        names[base] = names.get(base, 0) + 1
        group = re.sub(r"_\d+$", "", base) or base
        writer.add(
            traj_id,
            frames,
            {"t": np.arange(len(x)) * dt, "x": x, "y": y, "yaw": traj.yaw, "v": v, "w": w},
            group=group,
            meta={"gnm_folder": str(traj.frames[0].parent.relative_to(src))},
        )
    writer.close()
    return Dataset.open(out)


# --------------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------------


def export_gnm(
    dataset: Path | str,
    out: Path | str,
    *,
    split: str = "all",
    with_vw: bool = True,
    progress: bool = True,
) -> list[str]:
    """Write a vanp dataset's trajectories in the GNM layout under ``out``; returns the folder names.

    Each trajectory becomes ``out/<id>/`` with ``0.jpg ...`` (the dataset's frames, copied) and
    ``traj_data.pkl`` (``position`` (N, 2) and ``yaw`` (N,), float64; plus ``vw`` (N, 2) unless
    ``with_vw`` is False — GNM's loader ignores extra keys). Splits go to
    ``out/data_splits/<split>/traj_names.txt`` like visualnav-transformer's ``data_split.py``.
    """
    from tqdm import tqdm

    ds = Dataset.open(dataset)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ids = ds.split_ids(split)
    for traj_id in tqdm(ids, unit="traj", desc="export-gnm", disable=not progress or None):
        tr = ds.trajectory(traj_id)
        payload: dict[str, np.ndarray] = {
            "position": np.stack([tr.x, tr.y], axis=-1),  # (n, 2)
            "yaw": np.asarray(tr.yaw, np.float64),
        }
        if with_vw:
            payload["vw"] = np.stack([tr.v, tr.w], axis=-1)  # (n, 2)
        # Atomic, unsynced as before: a GNM export is a copy of the dataset, made again after a crash.
        with atomic.staged(out / traj_id, sync=False) as tmp:
            for i, p in enumerate(tr.frame_paths):
                shutil.copyfile(p, tmp / f"{i}.jpg")
            (tmp / "traj_data.pkl").write_bytes(pickle.dumps(payload, protocol=4))
    for name in ("train", "val", "test"):
        chosen = [i for i in ds.splits.get(name, []) if i in set(ids)]
        if chosen:
            atomic_write_bytes(out / "data_splits" / name / "traj_names.txt", ("\n".join(chosen) + "\n").encode())
    return ids
