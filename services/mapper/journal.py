"""The map manager's persistence: an append-only journal of accepted updates, and snapshots.

Files in ``<out>/state/``:

- ``journal-<g>.log``: a header (``SEMMAPJ`` + one byte: the journal format version), then one
  record per accepted update: ``u32 length``, ``u32 CRC-32`` of the payload (both little-endian),
  the payload (the Regions message as received, msgpack). Each record is flushed and, unless
  disabled, fsynced before the update is applied, so an update that was acknowledged is on disk.
- ``snapshot-<g>.npz``: the whole state after the journal of generation ``g - 1``, written to a
  temporary file, fsynced, renamed, and the folder fsynced (:func:`common.files.write_atomic`), so
  the rename is on disk too. Once it is there, journal ``g`` starts (a new journal's folder entry
  is fsynced with its header, unless fsync is disabled) and the files of generations before
  ``g - 1`` go: snapshot ``g - 1`` and journal ``g - 1`` stay (:data:`KEEP_GENERATIONS`), so that a
  newest snapshot that does not load is passed over for the one before and the journals after it,
  and the map comes back whole. Until 2026-12-24 only the newest generation stayed: a newest
  snapshot that did not load (one flipped bit) left the journal alone, and the map from before it
  was lost (set aside as ``.unusable``). The price: two snapshots and two journals on disk.

Recovery reads the newest snapshot that loads, then its generation's journal and those of newer
generations (there after a newer snapshot that did not load: their records came after it); a torn
or corrupt last record (short, or a CRC that does not match) ends a journal: it is reported, cut
off, and appending goes on after the last good record of the newest. A record further in that
fails its CRC while a whole, matching record follows it (damage on the medium, not a torn write)
is skipped and reported, so the acknowledged records after it are not cut off with it. A snapshot
that does not load (short, or a member failing its CRC), or whose members read but cannot be the
mapper's state (the mapper's ``load`` raises :class:`SnapshotError`: an array missing or of the
wrong shape or dtype), is reported, set aside as ``<name>.unusable`` (the newest
``KEEP_UNUSABLE`` of one name kept: :meth:`Journal._set_aside`), listed in ``passed_over``, and an
older one tried. A journal of another format version is refused with a clear message, never
misread.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import re
import struct
import zipfile
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from common.files import fsync_dir, remove_stale_temporaries, write_atomic

__all__ = ["JOURNAL_VERSION", "KEEP_GENERATIONS", "Journal", "JournalError", "SnapshotError", "read_journal"]

log = logging.getLogger(__name__)

JOURNAL_VERSION = 1
MAGIC = b"SEMMAPJ"
HEADER = MAGIC + bytes([JOURNAL_VERSION])
_REC = struct.Struct("<II")
MAX_RECORD = 64 * 1024 * 1024
KEEP_GENERATIONS = 2  # the newest snapshot and journal, and the generation before them
KEEP_UNUSABLE = 4  # snapshots of one generation set aside (<name>.unusable, .1, .2, .3), at most


class JournalError(ValueError):
    """A journal or snapshot that cannot be used (names the file and the problem)."""


class SnapshotError(JournalError):
    """A snapshot whose members read (each passes its CRC) but are not a state the mapper can take
    (names the member and what it should be): an older snapshot is tried, as for one that does not
    read. (A snapshot of another mapper's settings, which an older one would be too, is refused
    with a plain ValueError.)"""


def read_journal(path: Path) -> tuple[list[bytes], int, str | None]:
    """The payloads of a journal, the byte length of its good part, and what was wrong at its end."""
    data = path.read_bytes()
    if len(data) < len(HEADER):
        return [], 0, f"{path.name}: no header (file of {len(data)} bytes)" if data else None
    if data[: len(MAGIC)] != MAGIC:
        msg = f"{path}: not a semmap journal"
        raise JournalError(msg)
    version = data[len(MAGIC)]
    if version != JOURNAL_VERSION:
        msg = f"{path}: journal format version {version}; this semmap reads version {JOURNAL_VERSION} only"
        raise JournalError(msg)
    out: list[bytes] = []
    skipped: list[str] = []
    pos = len(HEADER)
    problem = None
    while pos < len(data):
        if pos + _REC.size > len(data):
            problem = f"{path.name}: torn record header at byte {pos}"
            break
        n, crc = _REC.unpack_from(data, pos)
        if n > MAX_RECORD or pos + _REC.size + n > len(data):
            problem = f"{path.name}: torn record at byte {pos} (declares {n} bytes, {len(data) - pos - _REC.size} left)"
            break
        payload = data[pos + _REC.size : pos + _REC.size + n]
        end = pos + _REC.size + n
        if zlib.crc32(payload) != crc:
            if not _intact_at(data, end):
                problem = f"{path.name}: record at byte {pos} fails its CRC"
                break
            # damage inside the journal, not a torn end: its length was right, since a good record
            # follows; only this record is lost, not the acknowledged ones after it
            skipped.append(f"{path.name}: record at byte {pos} fails its CRC: skipped, the records after it are good")
        else:
            out.append(payload)
        pos = end
    return out, pos, "; ".join([*skipped, *([problem] if problem else [])]) or None


def _intact_at(data: bytes, pos: int) -> bool:
    """Whether a whole record with a matching CRC starts at ``pos`` of ``data``."""
    if pos + _REC.size > len(data):
        return False
    n, crc = _REC.unpack_from(data, pos)
    end = pos + _REC.size + n
    return bool(n <= MAX_RECORD and end <= len(data) and zlib.crc32(data[pos + _REC.size : end]) == crc)


class Journal:
    """Append-only journal + snapshots in ``folder``."""

    def __init__(self, folder: Path, *, fsync: bool = True) -> None:
        self.folder = folder
        self.fsync = fsync
        self.generation = 0
        self.records = 0  # in the current journal
        self.passed_over: list[int] = []  # the snapshots the last recover() passed over, newest first
        self._f: BinaryIO | None = None

    def _path(self, kind: str, g: int) -> Path:
        return self.folder / (f"journal-{g:06d}.log" if kind == "journal" else f"snapshot-{g:06d}.npz")

    def _generations(self, kind: str) -> list[int]:
        pat = re.compile(r"journal-(\d+)\.log$" if kind == "journal" else r"snapshot-(\d+)\.npz$")
        return sorted(int(m.group(1)) for p in self.folder.glob("*") if (m := pat.match(p.name)))

    def recover(
        self, load: Callable[[dict[str, Any]], None] | None = None
    ) -> tuple[dict[str, Any] | None, list[bytes], list[str]]:
        """The newest snapshot's state that reads and that ``load`` takes (or None), the journal
        records after it, and what was repaired. ``load`` raises :class:`SnapshotError` for a state
        it cannot take (all of it or nothing), and an older snapshot is tried. Leaves the journal
        open for appending after its last good record."""
        self.folder.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(self.folder)  # a snapshot a killed mapper was writing
        notes: list[str] = []
        self.passed_over = []
        state = None
        for g in reversed(self._generations("snapshot")):
            path = self._path("snapshot", g)
            try:
                with np.load(path, allow_pickle=False) as z:
                    arrays = {k: z[k] for k in z.files}
            except OSError as err:
                # the file could not be read (EIO, EACCES, EMFILE: maybe for a moment), which says
                # nothing of what it holds: passed over, the mapper would go on from an older state
                # and its next snapshots would keep that one. The mapper stops, naming it.
                msg = f"snapshot {path} could not be read ({err}); move it aside to start without it"
                raise JournalError(msg) from err
            except (ValueError, EOFError, zipfile.BadZipFile) as err:  # a bad member's CRC: BadZipFile
                notes.append(f"snapshot {g} unreadable ({err}); {self._set_aside(g)}trying an older one")
                self.passed_over.append(g)
                continue
            try:
                if load is not None:
                    load(arrays)
            except SnapshotError as err:  # read, with its CRCs, but not a state: as if it did not read
                notes.append(f"snapshot {g} unusable ({err}); {self._set_aside(g)}trying an older one")
                self.passed_over.append(g)
                continue
            state, self.generation = arrays, g
            break
        # the journals from the snapshot's generation on: more than one where newer snapshots were
        # passed over (each of those is an older one with the journals before it, so the records of
        # the newer journals, acknowledged, come after them)
        journals = [g for g in self._generations("journal") if g >= self.generation]
        if state is not None and journals and journals[0] != self.generation:
            # a snapshot passed over after a crash between snapshot()'s deletions: the journal of
            # the one taken went, the records between it and the next snapshot with it
            notes.append(f"journal {self.generation} missing: the records after snapshot {self.generation}, "
                         f"before snapshot {journals[0]}, are lost, if it had any")  # fmt: skip
        if state is None and journals:
            self.generation = journals[0]
        records: list[bytes] = []
        for g in journals or [self.generation]:
            path = self._path("journal", g)
            if not path.exists():
                continue
            got, good, problem = read_journal(path)
            if problem and good < path.stat().st_size:
                notes.append(f"{problem}: cut off after {len(got)} good records")
                with path.open("r+b") as f:
                    f.truncate(good)
            elif problem:
                notes.append(problem)
            records += got
        self.generation = max([self.generation, *journals])
        self._open(self._path("journal", self.generation))
        self.records = len(records)
        return state, records, notes

    def _set_aside(self, g: int) -> str:
        """Rename snapshot ``g``, passed over, to ``<name>.unusable``: neither read again nor deleted
        with the older generations at the next snapshot (it may be the only copy of the map before
        its journal, for someone to look at). The ones set aside of that name before move on, as
        logs rotate, to ``<name>.unusable.1`` (the one before), ``.2``, up to ``KEEP_UNUSABLE - 1``;
        the oldest beyond goes. (Until 2026-12-24 a second snapshot of one generation passed over, a
        generation written again after the first was, replaced the first's ``.unusable``.) What was
        done, for the notes."""
        path = self._path("snapshot", g)
        names = [path.with_name(path.name + ".unusable" + (f".{k}" if k else "")) for k in range(KEEP_UNUSABLE)]
        dropped = f" (the oldest of {KEEP_UNUSABLE} kept before removed)" if names[-1].exists() else ""
        try:
            for k in range(KEEP_UNUSABLE - 1, 0, -1):  # .2 -> .3 (over the oldest), .1 -> .2, .unusable -> .1
                if names[k - 1].exists():
                    os.replace(names[k - 1], names[k])
            os.replace(path, names[0])
        except OSError as err:
            return f"not set aside ({err}); "
        return f"kept as {names[0].name}{dropped}; "

    def _open(self, path: Path) -> None:
        new = not path.exists() or path.stat().st_size == 0
        self._f = path.open("ab")
        if new:
            self._f.write(HEADER)
            self._sync()
            if self.fsync:  # its name too: the records fsynced into it must not lose their file
                fsync_dir(path.parent)

    def _sync(self) -> None:
        assert self._f is not None
        self._f.flush()
        if self.fsync:
            os.fsync(self._f.fileno())

    def append(self, payload: bytes) -> None:
        """Write one record; on return it is on disk (flushed, and fsynced unless disabled)."""
        if self._f is None:
            msg = "journal is not open (call recover() first)"
            raise JournalError(msg)
        start = self._f.tell()
        try:
            self._f.write(_REC.pack(len(payload), zlib.crc32(payload)) + payload)
            self._sync()
        except OSError:
            # a full disk: what part of the record got out is cut off again, so the journal still
            # ends at its last good record and the caller may append the same record later
            self._cut(start)
            raise
        self.records += 1

    def _cut(self, offset: int) -> None:
        """Drop whatever was written after ``offset`` (reopening the file drops Python's buffer)."""
        assert self._f is not None
        path = Path(self._f.name)
        with contextlib.suppress(OSError):  # the buffered part that could not be written goes with it
            self._f.close()
        with path.open("r+b") as f:
            f.truncate(offset)
        self._f = path.open("ab")

    def snapshot(self, state: dict[str, Any]) -> None:
        """Write the whole state as generation ``g + 1`` and start its journal; drop the files of the
        generations before the :data:`KEEP_GENERATIONS` newest."""
        g = self.generation + 1
        buf = io.BytesIO()
        np.savez(buf, **state)
        # the folder too: the rename must be on disk before the older generation is deleted below
        write_atomic(self._path("snapshot", g), buf.getvalue(), fsync=True, fsync_dir=True)
        if self._f is not None:
            self._f.close()
        self.generation = g
        self._open(self._path("journal", g))
        self.records = 0
        for kind in ("journal", "snapshot"):
            for old in self._generations(kind):
                if old <= g - KEEP_GENERATIONS:
                    self._path(kind, old).unlink(missing_ok=True)

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def __iter__(self) -> Iterator[bytes]:
        return iter(read_journal(self._path("journal", self.generation))[0])
