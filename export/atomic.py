"""Crash-safe writes: a file or directory is absent, its previous version, or complete -- never half-written.

The one atomic-write module of the project (torch-free and free of ``training``, so the torch-free side
of ``export/`` -- the Triton repository writer -- uses it as well as training and the ONNX exporter).
Every checkpoint, JSON file, dataset, frame cache and exported artifact goes through these functions:

- :func:`atomic_write_with` / :func:`atomic_write_bytes` / :func:`atomic_write_json`: write a temporary file in the target's directory,
  ``fsync`` it, ``rename`` it over the target, ``fsync`` the directory. A reader (or a resumed run) sees
  the old file or the new one; after a power cut the new one is on disk once the call returned.
- :func:`staging_dir` + :func:`publish_dir`: build a directory under a hidden sibling name, ``fsync``
  every file in it, then swap it into place (``renameat2(RENAME_EXCHANGE)`` where the kernel has it, so the
  final path never goes missing; otherwise two renames). ``sync=False`` skips the fsyncs for a directory
  built inside a larger staged one (a dataset's trajectories), whose own publish fsyncs the whole tree.
- Temporary names carry the writer's pid (``.NAME.tmp-PID-XXXX``); the next writer of the same target
  deletes those of processes that no longer exist, so a SIGKILL leaves no garbage that lives forever.
- :func:`disk_full_message`: the one-line CLI message for ENOSPC / EFBIG / EDQUOT (exit code
  :data:`EXIT_DISK_FULL`), instead of a traceback.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from export import faults

EXIT_DISK_FULL = 74  # sysexits.h EX_IOERR: not the user's input (exit 2), the machine's disk
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EFBIG, getattr(errno, "EDQUOT", errno.ENOSPC)})
_UMASK = os.umask(0o022)
os.umask(_UMASK)  # read the process umask once (os.umask can only be read by setting it)
_STAGE_RE = re.compile(r"\.tmp-(\d+)-|\.old-(\d+)-")


def fsync_dir(path: Path) -> None:
    """``fsync`` a directory, so a rename inside it survives a power cut (no-op where unsupported)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some filesystems refuse fsync on directories; the rename is still atomic
        pass
    finally:
        os.close(fd)


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def remove_stale(target: Path) -> list[Path]:
    """Delete ``.NAME.tmp-PID-*`` / ``.NAME.old-PID-*`` siblings of ``target`` left by dead processes."""
    target = Path(target)
    removed = []
    if not target.parent.is_dir():
        return removed
    prefix = f".{target.name}."
    for p in target.parent.iterdir():
        if not p.name.startswith(prefix):
            continue
        m = _STAGE_RE.match(p.name[len(prefix) - 1 :])
        if m is None or _pid_alive(int(m.group(1) or m.group(2))):
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        removed.append(p)
    return removed


def _temp_name(target: Path, kind: str = "tmp") -> str:
    return f".{target.name}.{kind}-{os.getpid()}-"


def atomic_write_with(path: Path | str, write: Callable[[Path], None], *, fault: str | None = None) -> Path:
    """Call ``write(tmp)`` to fill a temporary file, then fsync + rename it to ``path`` + fsync the directory.

    ``fault`` names the drill points of this write (``<fault>.partial``: the temporary file is cut to half
    its size then the process is killed; ``<fault>.before-rename``: killed with the complete temporary
    file not yet renamed), see :mod:`export.faults`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale(path)
    fd, tmp_name = tempfile.mkstemp(prefix=_temp_name(path), suffix=".tmp", dir=path.parent)
    tmp = Path(tmp_name)
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the file the mode open() would
        os.close(fd)
        write(tmp)
        if fault:
            faults.point(f"{fault}.partial", before_kill=lambda: os.truncate(tmp, tmp.stat().st_size // 2))
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        if fault:
            faults.point(f"{fault}.before-rename")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return path


def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically and durably."""
    atomic_write_with(path, lambda tmp: tmp.write_bytes(data))


def atomic_write_json(path: Path | str, obj: Any) -> None:
    """JSON (indented, keys in their order) written atomically and durably."""
    atomic_write_bytes(path, (json.dumps(obj, indent=2) + "\n").encode())


def staging_dir(final: Path | str) -> Path:
    """A new hidden sibling directory of ``final`` to build it in (stale ones of dead writers are removed).

    Publish it with :func:`publish_dir`; on failure delete it (``shutil.rmtree``).
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    remove_stale(final)
    tmp = Path(tempfile.mkdtemp(prefix=_temp_name(final), dir=final.parent))
    os.chmod(tmp, 0o777 & ~_UMASK)  # mkdtemp makes it private; the published directory gets mkdir's mode
    return tmp


def fsync_tree(root: Path) -> None:
    """``fsync`` every file and directory under ``root`` (bottom-up), so a published tree is on disk."""
    for dirpath, _dirs, files in os.walk(root, topdown=False):
        for name in files:
            p = os.path.join(dirpath, name)
            if os.path.islink(p):
                continue
            with open(p, "rb") as f:
                os.fsync(f.fileno())
        fsync_dir(Path(dirpath))


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux ``renameat2(RENAME_EXCHANGE)``); False where unavailable."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, getattr(errno, "EOPNOTSUPP", errno.ENOTSUP)):
        return False  # kernel or filesystem without RENAME_EXCHANGE
    raise OSError(err, os.strerror(err), str(a))


def publish_dir(tmp: Path, final: Path, *, fault: str | None = None, sync: bool = True) -> None:
    """Make the complete directory ``tmp`` appear at ``final`` in one step; an older ``final`` is deleted.

    ``fault``: drill point ``<fault>.before-publish`` (killed with ``tmp`` complete, not yet in place).
    ``sync=False``: no fsyncs (the caller publishes an enclosing directory durably later).
    """
    tmp, final = Path(tmp), Path(final)
    if sync:
        fsync_tree(tmp)
    if fault:
        faults.point(f"{fault}.before-publish")
    if final.exists() and not final.is_symlink() and final.is_dir() and _exchange(tmp, final):
        if sync:
            fsync_dir(final.parent)
        shutil.rmtree(tmp, ignore_errors=True)  # tmp now holds the old version
        return
    old = None
    if final.exists() or final.is_symlink():
        old = Path(tempfile.mkdtemp(prefix=_temp_name(final, "old"), dir=final.parent))
        os.replace(final, old / final.name)
    os.replace(tmp, final)
    if sync:
        fsync_dir(final.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def staged(final: Path | str, *, fault: str | None = None, sync: bool = True) -> Iterator[Path]:
    """``with staged(out) as tmp:`` build the directory in ``tmp``; published at ``out`` only on success."""
    final = Path(final)
    tmp = staging_dir(final)
    try:
        yield tmp
        publish_dir(tmp, final, fault=fault, sync=sync)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def is_disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` is an out-of-space / file-too-large / quota error."""
    return isinstance(exc, OSError) and exc.errno in DISK_FULL_ERRNOS


def disk_full_message(exc: OSError) -> str:
    """One line for an out-of-space error: what failed, and that nothing half-written was left as complete."""
    where = f" writing {exc.filename}" if exc.filename else ""
    return (f"out of disk space{where} ({exc.strerror or os.strerror(exc.errno or 0)}); "
            "nothing incomplete was published: free space (or raise the file size limit) and run it again")
