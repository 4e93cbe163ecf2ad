"""common.files: whole-or-nothing writes through a temporary file of the writer's own, on real files."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path

import pytest

from common.files import atomic_path, output_file_problem, output_folder_problem, write_atomic

from .filelimit import ROOT, run_with_file_limit

Writer = Callable[[Path, str], None]
# two contents of other lengths: a mix of them (or of one with itself, cut) is neither
CONTENTS = ("a" * 150_000, "b" * 60_000)


def _fast(path: Path, text: str) -> None:
    write_atomic(path, text, fsync=False)


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


def _bad(text: str) -> str | None:
    """None where ``text`` is one writer's whole content, else what it is."""
    if text in CONTENTS:
        return None
    return f"{len(text)} chars, {text.count('a')} a, {text.count('b')} b"


def race_threads(write: Writer, path: Path, rounds: int = 150) -> None:
    """Two threads write their own content to ``path`` ``rounds`` times while a third reads it: the
    reader only ever sees one writer's whole content, neither writer fails, and the file left is one
    of the two, with no temporary file beside it."""
    path.write_text(CONTENTS[0])
    errors: list[BaseException] = []
    bad: list[str] = []
    done = threading.Event()

    def writer(text: str) -> None:
        try:
            for _ in range(rounds):
                write(path, text)
        except BaseException as err:  # reported by the test, with the reader's findings
            errors.append(err)

    def reader() -> None:
        while not done.is_set():
            if (what := _bad(path.read_text())) is not None:
                bad.append(what)

    threads = [threading.Thread(target=writer, args=(t,)) for t in CONTENTS]
    watcher = threading.Thread(target=reader)
    for t in [*threads, watcher]:
        t.start()
    for t in threads:
        t.join()
    done.set()
    watcher.join()
    assert errors == []
    assert bad == []
    assert _bad(path.read_text()) is None
    assert _leftovers(path.parent) == []


def test_two_threads_writing_one_path_leave_one_writers_whole_content(tmp_path: Path) -> None:
    race_threads(_fast, tmp_path / "crowd.kml")


_CHILD = """
import sys
from pathlib import Path
from common.files import write_atomic
path, text = Path(sys.argv[1]), sys.argv[2] * int(sys.argv[3])
for _ in range(int(sys.argv[4])):
    write_atomic(path, text, fsync=False)
"""


def test_two_processes_writing_one_path_leave_one_writers_whole_content(tmp_path: Path) -> None:
    """Two ground stations given one ``--out``: each a process writing the same file."""
    path = tmp_path / "crowd.kml"
    path.write_text(CONTENTS[0])
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    args = [(c[0], str(len(c))) for c in CONTENTS]
    children = [subprocess.Popen([sys.executable, "-c", _CHILD, str(path), ch, n, "400"], cwd=ROOT, env=env,
                                 stderr=subprocess.PIPE, text=True) for ch, n in args]  # fmt: skip
    bad = []
    while any(c.poll() is None for c in children):
        if (what := _bad(path.read_text())) is not None:
            bad.append(what)
    errors = [c.stderr.read() if c.stderr else "" for c in children]
    assert [c.returncode for c in children] == [0, 0], errors
    assert bad == []
    assert _bad(path.read_text()) is None
    assert _leftovers(tmp_path) == []


def test_text_is_written_as_utf8_and_bytes_as_they_are(tmp_path: Path) -> None:
    write_atomic(tmp_path / "a.kml", "<name>crowd é ✓</name>\n")
    assert (tmp_path / "a.kml").read_bytes() == "<name>crowd é ✓</name>\n".encode()
    write_atomic(tmp_path / "a.png", b"\x89PNG\r\n\x00", fsync=False)
    assert (tmp_path / "a.png").read_bytes() == b"\x89PNG\r\n\x00"
    write_atomic(tmp_path / "a.kml", "shorter")  # over an existing file
    assert (tmp_path / "a.kml").read_text() == "shorter"
    assert _leftovers(tmp_path) == []


def test_a_streaming_writer_writes_to_a_hidden_path_of_its_own_beside_the_target(tmp_path: Path) -> None:
    target = tmp_path / "snapshot-000001.npz"
    with atomic_path(target) as a, atomic_path(target) as b:
        assert a.parent == b.parent == tmp_path
        assert a.name.startswith(".snapshot-000001.npz.") and a.name.endswith(".tmp")
        assert a != b
        a.write_bytes(b"first")
        b.write_bytes(b"second")
        assert not target.exists()  # nothing under the real name before the block ends
    assert target.read_bytes() == b"first"  # renamed last (the outer block ends last)
    names: list[Path] = []

    def grab() -> None:
        with atomic_path(target, fsync=False) as tmp:
            names.append(tmp)
            tmp.write_bytes(b"x")

    threads = [threading.Thread(target=grab) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(set(names)) == 4
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("error", [OSError(28, "No space left on device"), KeyboardInterrupt()])
def test_a_failure_mid_write_keeps_the_old_file_and_removes_the_temporary_one(
    tmp_path: Path, error: BaseException
) -> None:
    target = tmp_path / "crowd.kml"
    target.write_text("the last good map")
    with pytest.raises(type(error)), atomic_path(target) as tmp:
        tmp.write_text("half a ma")
        raise error
    assert target.read_text() == "the last good map"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["crowd.kml"]


def test_a_write_the_file_system_cuts_short_keeps_the_old_file_and_removes_the_temporary_one(
    tmp_path: Path,
) -> None:
    """A real write failing part-way (the file size limit standing in for a full disk)."""
    target = tmp_path / "crowd.kml"
    target.write_text("the last good map")
    code = "import sys\nfrom common.files import write_atomic\n"
    code += "try:\n    write_atomic(sys.argv[1], 'x' * 1_000_000)\nexcept OSError as err:\n    print(err.errno)\n"
    run = run_with_file_limit(code, 65536, str(target))
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "27"  # EFBIG
    assert target.read_text() == "the last good map"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["crowd.kml"]


def test_a_missing_folder_is_an_error_and_leaves_nothing(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        write_atomic(tmp_path / "no" / "crowd.kml", "x")
    assert list(tmp_path.iterdir()) == []


def test_a_folder_where_the_file_would_be_is_named_before_anything_is_written(tmp_path: Path) -> None:
    """The rename said "[Errno 21] Is a directory: '.../.dir.<pid>.<tid>.0.tmp' -> '.../dir'" after the
    work (`semmap model average --out DIR`, a replay's --report, a --stats-file)."""
    folder = tmp_path / "dir"
    folder.mkdir()
    with pytest.raises(IsADirectoryError, match=f"a folder is where the file would be written: '{folder}'"):
        write_atomic(folder, "data")
    with pytest.raises(IsADirectoryError), atomic_path(folder):
        pytest.fail("the block ran")  # never reached: refused before the writer writes
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir"] and not list(folder.iterdir())


def test_what_an_output_path_cannot_be_is_said(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("x")
    assert output_file_problem(tmp_path) == f"{tmp_path} is a folder"
    assert output_file_problem(tmp_path / "no" / "r.json") == f"the folder {tmp_path / 'no'} does not exist"
    assert output_file_problem(tmp_path / "f" / "r.json") == f"{tmp_path / 'f'} is not a folder"
    assert output_file_problem(tmp_path / "r.json") is None
    assert output_folder_problem(tmp_path / "f") == f"{tmp_path / 'f'} is a file, not a folder"
    assert output_folder_problem(tmp_path / "f" / "a" / "b") == f"{tmp_path / 'f'} is a file, not a folder"
    assert output_folder_problem(tmp_path / "new" / "a") is None
    # a name past the file system's 255 bytes: is_dir's and exists' OSError was a traceback (a
    # `replay --report` of 300 letters, in a service's settings)
    long = tmp_path / ("x" * 300)
    assert output_file_problem(long) == "not a path this file system takes: File name too long"
    assert output_folder_problem(long / "a") == "not a path this file system takes: File name too long"


def test_the_file_gets_the_permissions_of_a_file_opened_plainly(tmp_path: Path) -> None:
    """Not mkstemp's 0600: a web server or a Google Earth of another user reads the map."""
    write_atomic(tmp_path / "crowd.kml", "x")
    (tmp_path / "plain.kml").write_text("x")
    modes = [stat.S_IMODE((tmp_path / name).stat().st_mode) for name in ("crowd.kml", "plain.kml")]
    assert modes[0] == modes[1]


def test_fsync_puts_the_file_on_disk_before_the_rename_and_the_folder_after_it_when_asked(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "snapshot-000001.npz"
    synced: list[tuple[str, str | None]] = []  # (what was fsynced, the target's content then)
    real = os.fsync

    def spy(fd: int) -> None:
        kind = "folder" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file"
        synced.append((kind, target.read_text() if target.exists() else None))
        real(fd)

    monkeypatch.setattr(os, "fsync", spy)
    write_atomic(target, "one", fsync=False)
    assert synced == []
    write_atomic(target, "two")
    assert synced == [("file", "one")]
    synced.clear()
    write_atomic(target, "three", fsync_dir=True)
    assert synced == [("file", "two"), ("folder", "three")]
    synced.clear()
    with atomic_path(target, fsync_dir=True) as tmp:
        tmp.write_text("four")
    assert synced == [("file", "three"), ("folder", "four")]


def test_importing_it_loads_no_heavy_library(tmp_path: Path) -> None:
    """Every service's runtime imports common.files: it must not pull numpy, shapely, simplekml or torch."""
    code = (
        "import sys, common.files\n"
        "heavy = [m for m in ('numpy', 'shapely', 'simplekml', 'torch', 'cv2') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                         check=False)  # fmt: skip
    assert run.returncode == 0, run.stderr
