"""Hot reload: the served predictor in a slot, swapped atomically for a new one.

Every request takes the predictor that is current when it starts (one read of
:attr:`PredictorSlot.current`) and keeps it to its end: decoding uses that predictor's contract,
inference its micro-batcher and engine, the answer names its model. :meth:`PredictorSlot.swap`
installs a new predictor, already loaded and warmed up beside the old one (:func:`build_predictor`),
with one assignment: a request gets the old model or the new one, never a mix. The old predictor
is closed: its queued requests run first, and one that reaches it later still runs on its model
(:meth:`~service.predict.MicroBatcher.submit`), so no request fails during a swap. Listeners (the
Zenoh node's stream, which must drop embeddings of the old encoder) hear of every swap. :func:`reload_path` says which artifact a reload may load.

Used by the HTTP service (``POST /admin/reload``, SIGHUP: :mod:`service.state`) and ``vanp-zenoh``
(SIGHUP: :mod:`service.zenoh_cli`). No torch.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from service.engine import Engine
from service.errors import ModelLoadError
from service.predict import Predictor

if TYPE_CHECKING:
    from service.metrics import ServiceMetrics
    from service.settings import Settings

log = logging.getLogger(__name__)


class ReloadBusy(RuntimeError):  # noqa: N818 - says what happened, as ContractRefused does
    """A reload cannot start now (another is running, or the first load is not finished): HTTP 409."""


def describe(info: dict[str, str] | None) -> str:
    """``name version (sha256 abcdef012345)`` for log lines and answers."""
    if info is None:
        return "no model"
    return f"{info.get('name')} {info.get('version')} (sha256 {str(info.get('sha256'))[:12]})"


class PredictorSlot:
    """The current :class:`Predictor` (None before the first load); :meth:`swap` replaces it atomically."""

    def __init__(self, predictor: Predictor | None = None) -> None:
        #: The predictor new requests get: a plain attribute, so taking it is one atomic read.
        self.current = predictor
        self._lock = threading.Lock()
        self._listeners: list[Callable[[Predictor], None]] = []

    def on_swap(self, listener: Callable[[Predictor], None]) -> None:
        """Call ``listener(new)`` after every swap."""
        self._listeners.append(listener)

    def swap(self, new: Predictor) -> Predictor | None:
        """Serve ``new`` from now on and close the old predictor (requests on it finish there). Returns it."""
        with self._lock:
            old, self.current = self.current, new
        for listener in list(self._listeners):
            try:
                listener(new)
            except Exception:  # a listener must not undo the swap, which already happened
                log.exception("swap listener %r failed", listener)
        if old is not None and old is not new:
            old.close()  # its queued requests run first; any later one runs alone on it (MicroBatcher.submit)
        return old

    def close(self) -> None:
        """Close the current predictor (shutdown)."""
        with self._lock:
            p, self.current = self.current, None
        if p is not None:
            p.close()


def prepare_engine(engine: Engine, settings: Settings) -> int:
    """Warm ``engine`` up and pick its micro-batch limit (autotuned when enabled) -> max batch."""
    if settings.warmup:
        engine.warmup(tuple(sorted({1, settings.max_batch})))
        if settings.inline_max_ms > 0:  # whether a lone HTTP request may run on the event loop (service/inline.py)
            engine.time_single()
    max_batch = settings.max_batch
    if settings.batch_autotune and settings.max_batch > 1:
        max_batch, seconds = engine.tune_batch(settings.max_batch)
        log.info("batch autotune: per-sample ms %s -> max batch %d",
                 {b: round(t / b * 1e3, 3) for b, t in seconds.items()}, max_batch)
    return max_batch


def build_predictor(path: Path, settings: Settings, metrics: ServiceMetrics | None = None) -> Predictor:
    """Load, warm up and wrap the model at ``path`` (ModelLoadError with the reason), beside whatever serves now."""
    engine = Engine.load(path, settings)
    try:
        max_batch = prepare_engine(engine, settings)
    except Exception as exc:  # a graph that loads but cannot run (wrong shapes, a broken node)
        raise ModelLoadError(f"{path}: the warm-up run failed: {type(exc).__name__}: {exc}") from None
    return Predictor(engine, settings, max_batch=max_batch, metrics=metrics)


def reload_path(requested: str | None, settings: Settings, current: Path) -> Path:
    """The artifact a reload loads: ``current`` (the path in use) when none is named, else ``requested``,
    which must lie inside ``settings.reload_dir`` (PermissionError otherwise, naming the setting)."""
    if requested is None:
        return current
    if settings.reload_dir is None:
        raise PermissionError("reloading a named model is off: set VANP_RELOAD_DIR to the directory "
                              "it may load artifacts from (or reload the configured model with no body)")
    root = settings.reload_dir.resolve()
    path = Path(requested)
    path = (path if path.is_absolute() else root / path).resolve()  # symlinks and '..' resolved before the check
    if not path.is_relative_to(root):
        raise PermissionError(f"model: {requested!r} is outside VANP_RELOAD_DIR ({root})")
    return path


__all__ = ["PredictorSlot", "ReloadBusy", "describe", "build_predictor", "prepare_engine", "reload_path"]
