"""Bags -> a vanp dataset: the library function behind ``vanp-data ingest``.

Each bag is processed on its own (in a process pool when ``jobs > 1``): read with
:class:`~training.ingest.bags.BagReader`, resampled by :class:`~training.ingest.resample.SlotSampler`,
curated by :func:`~training.ingest.resample.curate`, and its trajectories written through
:func:`training.dataset.format.write_trajectory` (group = bag name, so splits never divide a bag).
When a bag is done its state (provenance, curation counts, trajectory records) is written atomically
to ``<out>/.ingest/bags/<bag>.json``; the manifest is rebuilt from those states at the end. That
makes ingestion resumable: a bag whose state exists with the same size/mtime (and the same settings)
is skipped unless ``force``. A bag that fails is reported with one line and the rest still finish.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import shutil
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from export.atomic import atomic_write_json
from training.dataset.format import (
    Manifest,
    TrajectoryRecord,
    make_splits,
    write_manifest,
    write_trajectory,
)
from training.errors import UserError
from training.ingest.bags import (
    BagError,
    BagInfo,
    BagReader,
    bag_info,
    decode_image_msg,
    joy_values,
    odom_values,
    twist_values,
)
from training.ingest.presets import IngestConfig, config_from_json
from training.ingest.resample import NoDataError, SlotSampler, curate

log = logging.getLogger(__name__)

STATE_DIR = ".ingest"
_KEY_RE = re.compile(r"[^A-Za-z0-9_.\-]")


@dataclass
class BagResult:
    """Outcome of one bag: ``ok`` (ingested now), ``skipped`` (already ingested) or ``failed``."""

    path: str
    key: str
    status: str
    error: str | None = None
    state: dict[str, Any] | None = None

    @property
    def n_trajectories(self) -> int:
        return len(self.state["trajectories"]) if self.state else 0

    @property
    def n_frames(self) -> int:
        return sum(t["length"] for t in self.state["trajectories"]) if self.state else 0


@dataclass
class IngestReport:
    """What one ``ingest`` call did."""

    out: Path
    results: list[BagResult] = field(default_factory=list)
    manifest: Manifest | None = None

    @property
    def failed(self) -> list[BagResult]:
        return [r for r in self.results if r.status == "failed"]


def bag_key(name: str) -> str:
    """A bag name usable in trajectory ids (``[A-Za-z0-9_.-]``, at most 100 characters)."""
    key = _KEY_RE.sub("_", name).lstrip("_.-") or "bag"
    return key[:100]


def file_sha256(paths: list[Path]) -> str:
    """sha256 over a bag's files, in order."""
    h = hashlib.sha256()
    for p in paths:
        with open(p, "rb") as f:
            while chunk := f.read(1 << 22):
                h.update(chunk)
    return h.hexdigest()


# --------------------------------------------------------------------------------------------
# One bag (runs in a worker process)
# --------------------------------------------------------------------------------------------


def ingest_bag(path: str, key: str, out: str, cfg: IngestConfig, *, sha256: bool = False) -> BagResult:
    """Ingest one bag into ``out``; never raises for bad input (the result carries the one-line reason)."""
    try:
        state = _ingest_bag(Path(path), key, Path(out), cfg, sha256=sha256)
        return BagResult(path=path, key=key, status="ok", state=state)
    except (BagError, UserError) as exc:
        return BagResult(path=path, key=key, status="failed", error=_one_line(str(exc)))
    except Exception as exc:  # noqa: BLE001 - one bad bag must not stop the others; the reason is reported
        log.debug("bag %s failed", path, exc_info=True)
        return BagResult(path=path, key=key, status="failed", error=_one_line(f"{path}: {type(exc).__name__}: {exc}"))


def _one_line(text: str) -> str:
    return " ".join(text.split())


def _ingest_bag(path: Path, key: str, out: Path, cfg: IngestConfig, *, sha256: bool) -> dict[str, Any]:
    from training.ingest.bags import bag_files

    info = bag_info(path)
    draft = (2 * cfg.image_height, 2 * cfg.image_width) if cfg.jpeg_draft else None
    with BagReader(path) as reader:
        topics = reader.select(cfg)
        if cfg.action_source == "joystick":
            command_fn: Any = lambda m: joy_values(m, cfg.joy)  # noqa: E731
        elif cfg.action_source == "cmd_vel":
            command_fn = twist_values
        else:
            command_fn = None
        sampler = SlotSampler(
            cfg,
            decode=lambda m: decode_image_msg(m, topics.image_type, draft=draft),
            odom_values=odom_values,
            command_values=command_fn,
        )
        header_counts = {"image": [0, 0], "odom": [0, 0], "command": [0, 0]}  # [from header, from bag time]
        for role, t_bag, stamp, from_header, msg in reader.stream(topics, cfg.time_source):
            header_counts[role][0 if from_header else 1] += 1
            try:
                sampler.feed(role, t_bag, stamp, msg)
            except BagError as exc:
                topic = {"image": topics.image, "odom": topics.odom, "command": topics.command}[role]
                raise BagError(f"{path}: {topic}: {exc}") from None
        try:
            res = sampler.finish()
        except NoDataError as exc:
            raise BagError(f"{path}: {exc}") from None
        except BagError as exc:
            raise BagError(f"{path}: {topics.image}: {exc}") from None
    segments, cur = curate(res, cfg)
    counts = {**res.counts, **cur}

    old = _read_state(out, key)
    records: list[TrajectoryRecord] = []
    for seg in segments:
        traj_id = f"{key}_{seg.index:03d}"
        rec = write_trajectory(
            out,
            traj_id,
            seg.frames,
            seg.arrays,
            group=key,
            image_size=(cfg.image_height, cfg.image_width),
            meta={"bag": key, "segment": seg.index, "t0": float(seg.arrays["t"][0])},
            jpeg_quality=cfg.jpeg_quality,
        )
        records.append(rec)
    if old:  # a re-ingested bag may now have fewer pieces: drop the ones not rewritten
        keep = {r.id for r in records}
        for t in old.get("trajectories", []):
            if t["id"] not in keep:
                shutil.rmtree(out / t["id"], ignore_errors=True)

    def time_source(role: str) -> str:
        h, b = header_counts[role]
        return "header" if h and not b else "bag" if b and not h else "mixed" if h else "none"

    bag = {
        "path": info.path,
        "name": info.name,
        "format": info.format,
        **info.fingerprint(),
        "sha256": file_sha256(bag_files(path)) if sha256 else None,
        "topics": {"image": topics.image, "odom": topics.odom, "command": topics.command},
        "message_types": {"image": topics.image_type, "command": topics.command_type},
        "time_source": {r: time_source(r) for r in ("image", "odom", "command") if r != "command" or topics.command},
        "velocity_source": cfg.action_source,
        "duration_s": float(len(res) / cfg.rate_hz),
    }
    state = {
        "key": key,
        "bag": bag,
        "config_sha256": config_digest(cfg),
        "curation": counts,
        "trajectories": [_record_json(r) for r in records],
    }
    atomic_write_json(out / STATE_DIR / "bags" / f"{key}.json", state)
    return state


def _record_json(r: TrajectoryRecord) -> dict[str, Any]:
    return {"id": r.id, "length": r.length, "group": r.group, "sha256": r.sha256, "has_gt": r.has_gt, "meta": r.meta}


def config_digest(cfg: IngestConfig) -> str:
    """sha256 of the settings' JSON: a resumed run must use the same settings."""
    return hashlib.sha256(json.dumps(cfg.to_json(), sort_keys=True).encode()).hexdigest()


def _read_state(out: Path, key: str) -> dict[str, Any] | None:
    p = out / STATE_DIR / "bags" / f"{key}.json"
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):  # ValueError: JSONDecodeError, or UnicodeDecodeError from a flipped bit
        return None


# --------------------------------------------------------------------------------------------
# Many bags
# --------------------------------------------------------------------------------------------


def _assign_keys(infos: list[BagInfo], out: Path) -> list[str]:
    """Bag names -> unique keys; a name already used by another bag (this run or earlier) gets a path hash."""
    keys: list[str] = []
    used: dict[str, str] = {}
    for info in infos:
        key = bag_key(info.name)
        prev = _read_state(out, key)
        moved = prev is not None and {k: prev["bag"].get(k) for k in ("size_bytes", "mtime_ns")} == info.fingerprint()
        taken_by = used.get(key) or (prev["bag"]["path"] if prev and not moved else None)
        if taken_by is not None and taken_by != info.path:
            key = f"{key[:93]}-{hashlib.sha1(info.path.encode()).hexdigest()[:6]}"
        used[key] = info.path
        keys.append(key)
    return keys


def _check_settings(out: Path, cfg: IngestConfig, force: bool) -> None:
    """Refuse to mix settings in one output directory (unless ``force``, which starts it over)."""
    cpath = out / STATE_DIR / "config.json"
    if (out / "manifest.json").exists() and not cpath.exists():
        raise UserError(f"{out}: holds a dataset that was not written by `vanp-data ingest`; choose another --out")
    if cpath.exists():
        try:
            prev = config_from_json(json.loads(cpath.read_text()))
        except (OSError, ValueError, KeyError, TypeError, UserError) as exc:
            raise UserError(f"{cpath}: unreadable ingest settings ({exc}); remove {out} or use --force") from None
        if config_digest(prev) != config_digest(cfg):
            if not force:
                a, b = prev.to_json(), cfg.to_json()
                diff = sorted(k for k in a if a[k] != b.get(k))
                raise UserError(
                    f"{out}: was ingested with different settings ({', '.join(diff)}); "
                    "use another --out, or --force to re-ingest everything"
                )
            _clear(out)
    atomic_write_json(cpath, cfg.to_json())


def _clear(out: Path) -> None:
    """Remove every earlier bag's trajectories and state (settings changed under --force)."""
    sdir = out / STATE_DIR / "bags"
    for p in sorted(sdir.glob("*.json")) if sdir.is_dir() else []:
        try:
            for t in json.loads(p.read_text()).get("trajectories", []):
                shutil.rmtree(out / t["id"], ignore_errors=True)
        except (OSError, ValueError):  # ValueError: JSONDecodeError, or UnicodeDecodeError from a flipped bit
            pass
        p.unlink(missing_ok=True)


def ingest(
    bags: list[Path | str],
    out: Path | str,
    cfg: IngestConfig,
    *,
    jobs: int = 1,
    force: bool = False,
    sha256: bool = False,
    progress: bool = True,
    split_seed: int = 0,
    split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1),
) -> IngestReport:
    """Ingest ``bags`` into the dataset at ``out`` (created or extended) and write its manifest.

    Returns an :class:`IngestReport`; bags that fail are in ``report.failed`` with a one-line reason.
    Raises :class:`UserError` only for problems with the call itself (settings, output directory).
    """
    from tqdm import tqdm

    if not bags:
        raise UserError("no bags given")
    if jobs < 1:
        raise UserError(f"--jobs must be >= 1, got {jobs}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _check_settings(out, cfg, force)
    report = IngestReport(out=out)
    digest = config_digest(cfg)

    todo: list[tuple[str, str]] = []
    infos: list[tuple[str, BagInfo]] = []
    for b in bags:
        try:
            infos.append((str(b), bag_info(Path(b))))
        except BagError as exc:
            report.results.append(BagResult(path=str(b), key="", status="failed", error=_one_line(str(exc))))
    keys = _assign_keys([i for _, i in infos], out)
    infos_by_key = {key: info for (_, info), key in zip(infos, keys, strict=True)}
    for (given, info), key in zip(infos, keys, strict=True):
        prev = _read_state(out, key)
        if (
            not force
            and prev is not None
            and prev.get("config_sha256") == digest
            and {k: prev["bag"].get(k) for k in ("size_bytes", "mtime_ns")} == info.fingerprint()
            and all((out / t["id"] / "arrays.npz").is_file() for t in prev["trajectories"])
        ):
            report.results.append(BagResult(path=given, key=key, status="skipped", state=prev))
            continue
        todo.append((given, key))

    sizes = {key: info.size_bytes / 1e6 for (_, info), key in zip(infos, keys, strict=True)}
    bar = tqdm(
        total=round(sum(sizes[k] for _, k in todo), 1), unit="MB", desc=f"ingest {len(todo)} bags",
        disable=not progress or None, dynamic_ncols=True,
    )
    frames = 0

    def done(r: BagResult) -> None:
        nonlocal frames
        report.results.append(r)
        frames += r.n_frames
        bar.update(round(sizes.get(r.key, 0.0), 1))
        bar.set_postfix(bags=sum(x.status != "skipped" for x in report.results), frames=frames, failed=len(report.failed))
        if r.status == "failed":
            log.warning("failed: %s", r.error)
            _forget_if_changed(out, r.key, infos_by_key.get(r.key))
        else:
            log.info("%s: %d trajectories, %d frames", r.key, r.n_trajectories, r.n_frames)

    try:
        if jobs == 1 or len(todo) <= 1:
            for given, key in todo:
                done(ingest_bag(given, key, str(out), cfg, sha256=sha256))
        else:
            with ProcessPoolExecutor(max_workers=min(jobs, len(todo)), mp_context=_pool_context()) as pool:
                futs = {pool.submit(ingest_bag, given, key, str(out), cfg, sha256=sha256): (given, key) for given, key in todo}
                for fut in as_completed(futs):
                    try:
                        done(fut.result())
                    except Exception as exc:  # noqa: BLE001 - a crashed worker is one failed bag
                        given, key = futs[fut]
                        done(BagResult(path=given, key=key, status="failed", error=f"{given}: worker crashed ({exc})"))
    finally:
        bar.close()

    report.manifest = write_dataset_manifest(out, cfg, report, split_seed=split_seed, split_fractions=split_fractions)
    return report


def _forget_if_changed(out: Path, key: str, info: BagInfo | None) -> None:
    """A bag that changed on disk since it was ingested and now fails: drop its old trajectories."""
    prev = _read_state(out, key)
    if prev is None or info is None or {k: prev["bag"].get(k) for k in ("size_bytes", "mtime_ns")} == info.fingerprint():
        return
    log.warning("%s changed since it was ingested and now fails: its earlier trajectories are removed", info.path)
    for t in prev.get("trajectories", []):
        shutil.rmtree(out / t["id"], ignore_errors=True)
    (out / STATE_DIR / "bags" / f"{key}.json").unlink(missing_ok=True)


def _pool_context() -> Any:
    """fork when it is safe (cheap: no re-import in each worker), else spawn.

    Workers use numpy, PIL and rosbags only. A parent that has imported torch (a notebook, a test
    session) may hold OpenMP thread pools that a forked child cannot use, so it gets spawn.
    """
    import multiprocessing as mp
    import sys

    if "fork" in mp.get_all_start_methods() and "torch" not in sys.modules:
        return mp.get_context("fork")
    return mp.get_context("spawn")


def write_dataset_manifest(
    out: Path,
    cfg: IngestConfig,
    report: IngestReport,
    *,
    split_seed: int = 0,
    split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1),
) -> Manifest | None:
    """Rebuild ``manifest.json`` + ``splits.json`` from every ingested bag's state (None when there is none)."""
    states = []
    for p in sorted((out / STATE_DIR / "bags").glob("*.json")):
        try:
            states.append(json.loads(p.read_text()))
        except (OSError, ValueError):  # ValueError: JSONDecodeError, or UnicodeDecodeError from a flipped bit
            log.warning("%s: unreadable bag state, ignored", p)
    records = [TrajectoryRecord(**t) for s in states for t in s["trajectories"]]
    if not records:
        log.warning("%s: no trajectories (nothing ingested yet); manifest not written", out)
        for name in ("manifest.json", "splits.json"):  # an earlier manifest would list removed trajectories
            (out / name).unlink(missing_ok=True)
        return None
    totals: dict[str, int] = {}
    for s in states:
        for k, v in s["curation"].items():
            totals[k] = totals.get(k, 0) + int(v)
    from importlib.metadata import PackageNotFoundError, version

    try:
        vanp_version = version("vanp")
    except PackageNotFoundError:
        vanp_version = "unknown"
    manifest = Manifest(
        source={"kind": "rosbag", "preset": cfg.preset, "bags": len(states), "config": cfg.to_json(), "curation": totals},
        action_min=tuple(cfg.action_min),  # type: ignore[arg-type]
        action_max=tuple(cfg.action_max),  # type: ignore[arg-type]
        velocity_source=cfg.action_source,
        rate_hz=cfg.rate_hz,
        image_height=cfg.image_height,
        image_width=cfg.image_width,
        provenance={
            "tool": "vanp-data ingest",
            "vanp_version": vanp_version,
            "bags": {s["key"]: {**s["bag"], "curation": s["curation"], "trajectories": [t["id"] for t in s["trajectories"]]} for s in states},
            "failed_last_run": [{"path": r.path, "error": r.error} for r in report.failed],
        },
        trajectories=sorted(records, key=lambda r: r.id),
    )
    write_manifest(out, manifest, make_splits(manifest.trajectories, split_fractions, split_seed))
    return manifest
