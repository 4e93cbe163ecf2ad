"""Whole-or-nothing file writes: a temporary file beside the target, renamed over it.

A reader (Google Earth's NetworkLink on ``crowd.kml``, a GIS, the mapper's recovery) opens the old
file or the new one, never half of one, and a failed write leaves the old file as it was. The
temporary file is hidden (``.<name>.<pid>.<thread>.<n>.tmp``, in the target's folder so the rename
stays on one file system): a folder watcher never takes it for the real file. Its name is unique per
process, thread and call, so two writers of one path (two ground stations given one ``--out``,
``semmap run`` and a test) never write into the same temporary file: the result is one writer's
whole content, the last rename's. On any failure (an exception, an interrupt) the temporary file is
removed and the error raised.

``fsync`` (the default) puts the data on disk before the rename, so after a power loss the name
holds the old or the new content, not an empty file. ``fsync_dir`` also fsyncs the folder after the
rename, so the rename itself survives a power loss: for a file whose loss loses data (the mapper's
snapshot, after which the older generation is deleted), not for those rewritten every second.

A process killed mid-write (SIGKILL, a power cut) leaves its temporary file, and the next one never
reuses the name: :func:`remove_stale_temporaries`, called by a long-lived writer when it starts on
its folder, removes those of this naming that nothing has written for an hour.

Standard library only: every service's runtime imports it.
"""

from __future__ import annotations

import contextlib
import errno
import itertools
import logging
import os
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path

__all__ = [
    "STALE_S",
    "atomic_path",
    "fsync_dir",
    "output_file_problem",
    "output_folder_problem",
    "remove_stale_temporaries",
    "write_atomic",
]

log = logging.getLogger(__name__)

StrPath = str | os.PathLike[str]
_calls = itertools.count()
_DIR = os.O_RDONLY | getattr(os, "O_DIRECTORY", 0)
_TMP_NAME = re.compile(r"\..+\.[0-9]+\.[0-9]+\.[0-9]+\.tmp")  # what _tmp_path names, and nothing else
# A live temporary file is as old as one write: its writer's last write (or create) set its mtime,
# seconds ago at most for the files written in these folders (a snapshot of a few MB, a map). An hour
# leaves any writer, another process's included (two ground stations given one --out), far more than
# it needs, and a clock a little off between two hosts sharing the folder does not matter.
STALE_S = 3600.0


def _tmp_path(target: Path) -> Path:
    """A hidden name beside ``target`` that no other process, thread or call uses at the same time."""
    return target.with_name(f".{target.name}.{os.getpid()}.{threading.get_native_id()}.{next(_calls)}.tmp")


@contextlib.contextmanager
def atomic_path(path: StrPath, *, fsync: bool = True, fsync_dir: bool = False) -> Iterator[Path]:
    """A temporary path beside ``path`` for a writer that opens the file itself (``np.savez``,
    ``torch.onnx.export``, an encoder). When the block ends without an error, what was written there
    is fsynced (unless ``fsync`` is False) and renamed to ``path``, then the folder fsynced if
    ``fsync_dir``; on an error the temporary file is removed and the error raised."""
    target = Path(path)
    if target.is_dir():  # said before the work, of the target: the rename said it of the temporary file
        raise IsADirectoryError(errno.EISDIR, "a folder is where the file would be written", str(target))
    tmp = _tmp_path(target)
    try:
        yield tmp
        if fsync:
            _fsync_path(tmp, os.O_RDONLY)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise
    if fsync_dir:
        _fsync_path(target.parent, _DIR)


def write_atomic(path: StrPath, data: str | bytes, *, fsync: bool = True, fsync_dir: bool = False) -> None:
    """Write ``data`` (text as UTF-8) to ``path`` whole or not at all (see :func:`atomic_path`).
    The folder must exist."""
    raw = data.encode("utf-8") if isinstance(data, str) else data
    with atomic_path(path, fsync=False, fsync_dir=fsync_dir) as tmp, tmp.open("wb") as f:
        f.write(raw)
        if fsync:
            f.flush()
            os.fsync(f.fileno())


def output_file_problem(path: StrPath) -> str | None:
    """Why ``path`` cannot be written as a file (a folder is there, or no folder to hold it), else
    None: for a command to say before its work what its write would say after it."""
    p = Path(path)
    try:
        if p.is_dir():
            return f"{p} is a folder"
        if not p.parent.is_dir():
            return f"{p.parent} is not a folder" if p.parent.exists() else f"the folder {p.parent} does not exist"
    except OSError as err:  # a name too long for the file system (is_dir raises what is not "missing")
        return f"not a path this file system takes: {err.strerror}"
    return None


def output_folder_problem(path: StrPath) -> str | None:
    """Why ``path`` cannot be (made) a folder: a file where it, or a folder above it, would be."""
    for p in (Path(path), *Path(path).parents):
        try:
            if p.exists():
                return None if p.is_dir() else f"{p} is a file, not a folder"
        except OSError as err:  # a name too long for the file system
            return f"not a path this file system takes: {err.strerror}"
    return None


def remove_stale_temporaries(folder: StrPath, *, older_than_s: float = STALE_S) -> list[Path]:
    """Remove from ``folder`` the temporary files :func:`atomic_path` names
    (``.<name>.<pid>.<thread>.<n>.tmp``) that were last written more than ``older_than_s`` ago: a
    killed writer's leftovers. Nothing else (another name, a folder, a link, a fresh temporary file)
    is touched. A folder that is not there has none; a file that cannot be removed is left. What was
    removed, also logged."""
    cutoff = time.time() - older_than_s
    removed: list[Path] = []
    try:
        entries = list(os.scandir(folder))
    except FileNotFoundError:
        return removed
    for e in entries:
        if not _TMP_NAME.fullmatch(e.name):
            continue
        try:
            if e.is_file(follow_symlinks=False) and e.stat(follow_symlinks=False).st_mtime < cutoff:
                os.unlink(e.path)
                removed.append(Path(e.path))
        except OSError:  # gone meanwhile (another writer's cleanup), or not ours to remove
            continue
    if removed:
        log.info("removed %d temporary files an interrupted write left in %s", len(removed), folder)
    return removed


def fsync_dir(folder: StrPath) -> None:
    """Put ``folder``'s entries (a file created, renamed or removed in it) on disk."""
    _fsync_path(Path(folder), _DIR)


def _fsync_path(path: Path, flags: int) -> None:
    fd = os.open(path, flags)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
