"""The mapper's journal and snapshots: round trips, torn and corrupt tails, format versions."""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

import numpy as np
import pytest

from services.mapper.journal import HEADER, KEEP_UNUSABLE, MAGIC, Journal, JournalError, SnapshotError, read_journal

from .filelimit import run_with_file_limit


def _payloads(n: int, start: int = 0) -> list[bytes]:
    return [bytes([k % 251]) * (10 + 7 * k) for k in range(start, start + n)]


def _journal_file(folder: Path) -> Path:
    (path,) = sorted(folder.glob("journal-*.log"))
    return path


def _write(folder: Path, payloads: list[bytes]) -> Path:
    j = Journal(folder, fsync=False)
    assert j.recover() == (None, [], [])
    for p in payloads:
        j.append(p)
    assert j.records == len(payloads)
    j.close()
    return _journal_file(folder)


def test_records_round_trip(tmp_path: Path) -> None:
    payloads = _payloads(6)
    path = _write(tmp_path, payloads)
    assert path.read_bytes()[: len(HEADER)] == HEADER
    j = Journal(tmp_path)
    state, records, notes = j.recover()
    assert state is None and records == payloads and notes == []
    assert list(j) == payloads
    j.append(b"more")
    j.close()
    assert read_journal(path) == ([*payloads, b"more"], path.stat().st_size, None)


def test_appending_before_recovery_is_refused(tmp_path: Path) -> None:
    with pytest.raises(JournalError, match="not open"):
        Journal(tmp_path).append(b"x")


@pytest.mark.parametrize(
    ("damage", "problem"),
    [
        ("cut_payload", "torn record at byte"),
        ("cut_header", "torn record header"),
        ("flip_payload", "fails its CRC"),
        ("flip_crc", "fails its CRC"),
        ("flip_length", "torn record at byte"),
    ],
)
def test_a_damaged_last_record_is_reported_cut_off_and_appending_goes_on(
    tmp_path: Path, damage: str, problem: str
) -> None:
    payloads = _payloads(5)
    path = _write(tmp_path, payloads)
    data = bytearray(path.read_bytes())
    good = len(data) - 8 - len(payloads[-1])  # where the last record starts
    if damage == "cut_payload":
        data = data[: good + 8 + len(payloads[-1]) // 2]
    elif damage == "cut_header":
        data = data[: good + 3]
    elif damage == "flip_payload":
        data[good + 8 + 5] ^= 0x40
    elif damage == "flip_crc":
        data[good + 4] ^= 0x01
    else:  # a length beyond the file's end
        data[good + 2] ^= 0x10
    path.write_bytes(bytes(data))

    j = Journal(tmp_path, fsync=False)
    state, records, notes = j.recover()
    assert state is None and records == payloads[:-1]
    (note,) = notes
    assert problem in note and path.name in note and "cut off after 4 good records" in note
    assert path.stat().st_size == good
    j.append(b"after the repair")
    j.close()
    assert read_journal(path) == ([*payloads[:-1], b"after the repair"], good + 8 + 16, None)
    # and a second recovery finds nothing to repair
    again = Journal(tmp_path)
    assert again.recover() == (None, [*payloads[:-1], b"after the repair"], [])
    again.close()


def test_a_torn_file_header_starts_the_journal_afresh(tmp_path: Path) -> None:
    path = _write(tmp_path, [])
    path.write_bytes(MAGIC[:3])
    j = Journal(tmp_path, fsync=False)
    _, records, notes = j.recover()
    assert records == [] and len(notes) == 1 and "no header" in notes[0]
    j.append(b"x")
    j.close()
    assert read_journal(path)[0] == [b"x"]


def test_a_journal_of_another_format_version_is_refused_and_left_alone(tmp_path: Path) -> None:
    path = _write(tmp_path, _payloads(3))
    data = bytearray(path.read_bytes())
    data[len(MAGIC)] = 2
    path.write_bytes(bytes(data))
    with pytest.raises(JournalError, match=r"journal format version 2; this semmap reads version 1 only") as err:
        Journal(tmp_path).recover()
    assert path.name in str(err.value)
    assert path.read_bytes() == bytes(data)  # not "repaired" into something else
    path.write_bytes(b"PK\x03\x04 not a journal at all")
    with pytest.raises(JournalError, match="not a semmap journal"):
        Journal(tmp_path).recover()


def _state(k: int) -> dict[str, np.ndarray]:
    return {"meta": np.array(f'{{"n": {k}}}'), "grid": np.arange(12, dtype=np.float32).reshape(3, 4) * k}


def test_snapshot_then_journal_recovers_the_state_and_the_records_after_it(tmp_path: Path) -> None:
    j = Journal(tmp_path, fsync=False)
    j.recover()
    for p in _payloads(4):
        j.append(p)
    j.snapshot(_state(1))
    assert j.generation == 1 and j.records == 0
    after = _payloads(3, start=4)
    for p in after:
        j.append(p)
    j.close()
    # the generation before the snapshot stays (journal 0: there was no snapshot 0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["journal-000000.log", "journal-000001.log",
                                                          "snapshot-000001.npz"]  # fmt: skip
    r = Journal(tmp_path)
    state, records, notes = r.recover()
    assert state is not None and notes == [] and records == after
    assert str(state["meta"]) == '{"n": 1}'
    np.testing.assert_array_equal(state["grid"], _state(1)["grid"])
    assert r.generation == 1
    r.snapshot(_state(2))
    r.close()
    # the files of the generations before the one before it go
    assert sorted(p.name for p in tmp_path.iterdir()) == ["journal-000001.log", "journal-000002.log",
                                                          "snapshot-000001.npz", "snapshot-000002.npz"]  # fmt: skip
    state2, records2, _ = Journal(tmp_path).recover()
    assert state2 is not None and records2 == []
    np.testing.assert_array_equal(state2["grid"], _state(2)["grid"])


def test_an_unreadable_snapshot_is_reported(tmp_path: Path) -> None:
    j = Journal(tmp_path, fsync=False)
    j.recover()
    j.snapshot(_state(1))
    j.append(b"r")
    j.close()
    (tmp_path / "snapshot-000001.npz").write_bytes(b"garbage")
    r = Journal(tmp_path, fsync=False)
    state, _, notes = r.recover()
    assert state is None
    assert any("snapshot 1 unreadable" in n and "kept as snapshot-000001.npz.unusable" in n for n in notes)
    # set aside, not deleted with the older generations by the next snapshot: it may be the only
    # copy of the map before its journal
    r.snapshot(_state(2))
    r.close()
    assert (tmp_path / "snapshot-000001.npz.unusable").read_bytes() == b"garbage"
    assert not (tmp_path / "snapshot-000001.npz").exists()
    assert Journal(tmp_path).recover()[2] == []  # not read again


def test_snapshots_of_one_generation_passed_over_again_are_all_kept_aside_the_newest_four(tmp_path: Path) -> None:
    """A generation written again after its snapshot was passed over (no journal of it yet: the
    mapper stopped before opening it) and passed over again: its second ``.unusable`` replaced the
    first, the copy kept for someone to look at. The ones before move on, as logs rotate, to
    ``.unusable.1`` .. ``.3``; a fifth removes the oldest. Each pass is counted
    (``passed_over``, the mapper's ``journal.snapshots_unusable``)."""
    names = [f"snapshot-000001.npz.unusable{f'.{k}' if k else ''}" for k in range(KEEP_UNUSABLE)]
    for i in range(KEEP_UNUSABLE + 1):
        (tmp_path / "snapshot-000001.npz").write_bytes(f"garbage {i}".encode())
        j = Journal(tmp_path, fsync=False)
        state, _, notes = j.recover()
        j.close()
        kept = sorted(p.name for p in tmp_path.iterdir() if ".unusable" in p.name)
        assert state is None and kept == sorted(names[: i + 1]), kept  # at most KEEP_UNUSABLE
        dropped = f" (the oldest of {KEEP_UNUSABLE} kept before removed)" if i == KEEP_UNUSABLE else ""
        assert any(f"kept as snapshot-000001.npz.unusable{dropped}; " in n for n in notes), notes
    assert j.passed_over == [1]  # counted (the last recover's)
    # newest first: the first one set aside (garbage 0) is the one removed
    newest_first = [f"garbage {i}".encode() for i in range(KEEP_UNUSABLE, 0, -1)]
    assert [(tmp_path / n).read_bytes() for n in names] == newest_first
    j = Journal(tmp_path, fsync=False)
    assert j.recover()[2] == [] and j.passed_over == []  # none read again
    j.close()


def test_a_snapshot_that_cannot_be_read_for_an_io_error_stops_the_recovery_and_stays_where_it_is(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An I/O error (EIO, EACCES, too many open files) says nothing of what the snapshot holds:
    passed over, the mapper went on from an older state (or the journal alone) and set the good
    snapshot aside. It stops instead, naming the file."""
    j = Journal(tmp_path, fsync=False)
    j.recover()
    j.snapshot(_state(1))
    j.close()
    real_load = np.load

    def load(path: object, *args: object, **kw: object) -> object:
        if str(path).endswith("snapshot-000001.npz"):
            raise OSError(errno.EIO, "Input/output error")
        return real_load(path, *args, **kw)  # type: ignore[call-overload]

    monkeypatch.setattr("services.mapper.journal.np.load", load)
    with pytest.raises(JournalError, match=r"snapshot-000001\.npz could not be read .*Input/output error"):
        Journal(tmp_path, fsync=False).recover()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["journal-000000.log", "journal-000001.log",
                                                          "snapshot-000001.npz"]  # fmt: skip


def test_an_older_snapshot_taken_without_its_journal_says_its_records_are_lost(tmp_path: Path) -> None:
    """A crash between snapshot()'s deletions (the journals go first) and then an unusable newest
    snapshot: snapshot 1 is taken without journal 1, whose records are lost; it was not said."""
    j = Journal(tmp_path, fsync=False)
    j.recover()
    j.snapshot(_state(1))
    j.append(b"a")
    j.snapshot(_state(2))
    j.append(b"b")
    j.close()
    (tmp_path / "journal-000001.log").unlink()  # as a later snapshot's deletions cut short would leave it
    (tmp_path / "snapshot-000002.npz").write_bytes(b"garbage")
    state, records, notes = Journal(tmp_path, fsync=False).recover()
    assert state is not None and str(state["meta"]) == '{"n": 1}' and records == [b"b"]
    assert "journal 1 missing: the records after snapshot 1, before snapshot 2, are lost, if it had any" in notes


def test_a_corrupt_record_inside_the_journal_is_skipped_and_the_good_ones_after_it_are_kept(tmp_path: Path) -> None:
    payloads = _payloads(5)
    path = _write(tmp_path, payloads)
    data = bytearray(path.read_bytes())
    second = len(HEADER) + 8 + len(payloads[0])  # where record 1 starts
    data[second + 8 + 3] ^= 0x04  # one bit of its payload
    path.write_bytes(bytes(data))
    j = Journal(tmp_path, fsync=False)
    state, records, notes = j.recover()
    assert state is None and records == [payloads[0], *payloads[2:]]
    (note,) = notes
    assert f"record at byte {second} fails its CRC: skipped" in note and "cut off" not in note
    assert path.read_bytes() == bytes(data)  # nothing good was cut off
    j.append(b"after")
    j.close()
    assert Journal(tmp_path).recover()[1] == [payloads[0], *payloads[2:], b"after"]


def test_a_snapshot_with_a_member_failing_its_crc_is_reported_and_an_older_one_tried(tmp_path: Path) -> None:
    j = Journal(tmp_path, fsync=False)
    j.recover()
    j.snapshot(_state(1))
    older = (tmp_path / "snapshot-000001.npz").read_bytes()
    j.snapshot(_state(2))
    j.close()
    (tmp_path / "snapshot-000001.npz").write_bytes(older)  # as if the mapper died before removing it
    newest = tmp_path / "snapshot-000002.npz"
    data = bytearray(newest.read_bytes())
    data[data.index(_state(2)["grid"].tobytes()) + 5] ^= 0x01  # one bit of a stored member
    newest.write_bytes(bytes(data))
    state, _, notes = Journal(tmp_path).recover()
    assert state is not None
    np.testing.assert_array_equal(state["grid"], _state(1)["grid"])
    assert any("snapshot 2 unreadable" in n and "CRC" in n for n in notes)


def test_a_snapshot_its_loader_refuses_is_reported_and_an_older_one_tried(tmp_path: Path) -> None:
    """The members read (their CRCs pass) but are not a state the loader takes: SnapshotError takes
    the path of a snapshot that does not read; any other error of the loader (another mapper's
    settings, which the older snapshot would have too) ends the recovery."""
    j = Journal(tmp_path, fsync=False)
    j.recover()
    j.snapshot(_state(1))
    j.append(b"a")
    j.snapshot({**_state(2), "grid": np.arange(12, dtype=np.float32)})  # the wrong shape
    j.close()
    taken: list[str] = []

    def load(state: dict[str, np.ndarray]) -> None:
        if state["grid"].shape != (3, 4):
            msg = f"grid must be (3, 4), got {state['grid'].shape}"
            raise SnapshotError(msg)
        taken.append(str(state["meta"]))

    r = Journal(tmp_path, fsync=False)
    state, records, notes = r.recover(load)
    r.close()
    assert state is not None and taken == ['{"n": 1}'] and r.generation == 2  # appending in journal 2
    np.testing.assert_array_equal(state["grid"], _state(1)["grid"])
    assert records == [b"a"]  # journal 1, kept with snapshot 1: the map as snapshot 2 held it
    assert notes == [
        "snapshot 2 unusable (grid must be (3, 4), got (12,)); kept as snapshot-000002.npz.unusable; "
        "trying an older one",
    ]

    def other_mapper(state: dict[str, np.ndarray]) -> None:
        msg = "this mapper fuses by union"
        raise ValueError(msg)

    with pytest.raises(ValueError, match="fuses by union"):
        Journal(tmp_path, fsync=False).recover(other_mapper)


def test_passing_over_a_snapshot_replays_every_journal_after_the_older_one(tmp_path: Path) -> None:
    """Snapshot 2 is snapshot 1 with journal 1's records: passed over, snapshot 1 is taken with
    journal 1 and journal 2, whose records came after snapshot 2 and were acknowledged, in order;
    appending goes on in journal 2 and the next snapshot starts generation 3. Until 2026-12-24 only
    journal 1 was replayed: journal 2's records were lost, and came back after the next snapshot 2
    was written over the first (its journal, appended to, still held them). And until then snapshot
    2 removed snapshot 1 and journal 1 (here they stay, :data:`KEEP_GENERATIONS`): passed over, it
    left journal 2 alone, and the map before it was lost."""
    j = Journal(tmp_path, fsync=False)
    j.recover()
    j.append(b"0")
    j.snapshot(_state(1))
    j.append(b"a")
    j.append(b"b")
    j.snapshot(_state(2))
    j.append(b"c")
    j.close()
    newest = tmp_path / "snapshot-000002.npz"
    data = bytearray(newest.read_bytes())
    data[data.index(_state(2)["grid"].tobytes()) + 5] ^= 0x01  # a member fails its CRC
    newest.write_bytes(bytes(data))
    r = Journal(tmp_path, fsync=False)
    state, records, notes = r.recover()
    assert state is not None and str(state["meta"]) == '{"n": 1}'
    assert records == [b"a", b"b", b"c"] and r.records == 3
    assert len(notes) == 1 and "snapshot 2 unreadable" in notes[0]
    r.append(b"d")
    r.snapshot(_state(3))
    r.append(b"e")
    r.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "journal-000002.log", "journal-000003.log", "snapshot-000002.npz.unusable", "snapshot-000003.npz"
    ]  # fmt: skip
    assert Journal(tmp_path).recover()[1] == [b"e"]


_SNAPSHOT_ON_A_FULL_DISK = """
import sys
from pathlib import Path
import numpy as np
from services.mapper.journal import Journal
j = Journal(Path(sys.argv[1]), fsync=False)
j.recover()
j.append(b"acknowledged")
try:
    j.snapshot({"grid": np.ones(200_000, dtype=np.float32)})
except OSError as err:
    print(err.errno)
"""


def test_a_snapshot_the_disk_cuts_short_leaves_no_temporary_file_and_the_generation_as_it_was(tmp_path: Path) -> None:
    """The file size limit stands in for a full disk: the half-written snapshot is not left behind
    (on a full disk it held the very space the next try needs), the journal goes on."""
    run = run_with_file_limit(_SNAPSHOT_ON_A_FULL_DISK, 65536, str(tmp_path))
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "27"  # EFBIG
    assert sorted(p.name for p in tmp_path.iterdir()) == ["journal-000000.log"]
    state, records, notes = Journal(tmp_path).recover()
    assert state is None and records == [b"acknowledged"] and notes == []


def _fsyncs(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """What ``os.fsync`` is called on from now: a file's name, or the folder's files at that moment."""
    seen: list[str] = []
    real = os.fsync

    def spy(fd: int) -> None:
        if stat.S_ISDIR(os.fstat(fd).st_mode):
            seen.append("folder: " + " ".join(sorted(os.listdir(f"/proc/self/fd/{fd}"))))
        else:
            name = Path(os.readlink(f"/proc/self/fd/{fd}")).name
            seen.append(".snapshot tmp" if name.startswith(".snapshot-") else name)
        real(fd)

    monkeypatch.setattr(os, "fsync", spy)
    return seen


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="reads a descriptor's name from /proc")
def test_a_snapshots_rename_and_a_new_journals_name_are_fsynced_in_the_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An fsynced record is lost with its file if the file's name is not on disk, and a snapshot's
    rename must be on disk before the older generation it replaces is deleted."""
    seen = _fsyncs(monkeypatch)
    j = Journal(tmp_path)
    j.recover()
    j.append(b"r")
    j.snapshot(_state(1))
    j.close()
    assert seen == [
        "journal-000000.log",
        "folder: journal-000000.log",
        "journal-000000.log",
        ".snapshot tmp",
        "folder: journal-000000.log snapshot-000001.npz",  # the older generation still there
        "journal-000001.log",
        "folder: journal-000000.log journal-000001.log snapshot-000001.npz",
    ]
    seen.clear()
    j = Journal(tmp_path / "fast", fsync=False)  # records not fsynced: their file's name neither
    j.recover()
    j.append(b"r")
    j.snapshot(_state(1))
    assert seen == [".snapshot tmp", "folder: journal-000000.log snapshot-000001.npz"]
