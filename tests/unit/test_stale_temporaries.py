"""The temporary files a writer killed mid-write leaves (common.files.remove_stale_temporaries): a
long-lived writer removes them when it starts on its folder once nothing has written them for an
hour, and nothing else: not another name, not a live writer's temporary file."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from common.files import STALE_S, atomic_path, remove_stale_temporaries
from services.analyzer.overlay import Overlay
from services.groundstation.service import GroundStation
from services.groundstation.settings import GroundStationSettings
from services.mapper.service import Mapper
from services.mapper.settings import MapperSettings

from .filelimit import ROOT

_KILLED = """
import os, sys
from common.files import atomic_path
with atomic_path(sys.argv[1]) as tmp:
    tmp.write_bytes(b"half a ma")
    os._exit(9)  # killed mid-write: nothing is left to remove the temporary file
"""


def _names(folder: Path) -> set[str]:
    return {p.name for p in folder.iterdir()}


def _age(path: Path, seconds: float) -> None:
    t = time.time() - seconds
    os.utime(path, (t, t), follow_symlinks=False)


def _leftover(target: Path, age_s: float) -> Path:
    """The temporary file that a writer of ``target`` killed mid-write left, last written ``age_s`` ago."""
    before = _names(target.parent)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, "-c", _KILLED, str(target)], cwd=ROOT, env=env, check=False)
    assert run.returncode == 9
    (name,) = _names(target.parent) - before
    _age(target.parent / name, age_s)
    return target.parent / name


def test_a_killed_writers_temporary_file_is_removed_once_stale_and_nothing_else(tmp_path: Path) -> None:
    target = tmp_path / "crowd.kml"
    stale = _leftover(target, STALE_S + 60)
    recent = _leftover(target, STALE_S - 60)  # perhaps a slow writer's, still at work
    target.write_text("the last good map")
    others = [".crowd.kml.tmp", "crowd.kml.1.2.3.tmp", ".crowd.kml.1.2.x.tmp", ".crowd.kml.1.2.3.tmp.bak", ".x.1.2.tmp"]
    for name in others:
        (tmp_path / name).write_text("not ours")
    (tmp_path / ".dir.1.2.3.tmp").mkdir()
    (tmp_path / ".link.1.2.3.tmp").symlink_to(target)
    for p in tmp_path.iterdir():
        if p != recent:
            _age(p, 10 * STALE_S)
    kept = _names(tmp_path) - {stale.name}
    assert remove_stale_temporaries(tmp_path) == [stale]
    assert _names(tmp_path) == kept
    assert target.read_text() == "the last good map"
    assert remove_stale_temporaries(tmp_path, older_than_s=0.0) == [recent]  # its age alone kept it
    assert _names(tmp_path) == kept - {recent.name}
    assert remove_stale_temporaries(tmp_path / "not-there") == []


def test_a_live_writers_temporary_file_is_left_to_it(tmp_path: Path) -> None:
    """Another writer of the folder (a second ground station given one --out) mid-write."""
    target = tmp_path / "crowd.kml"
    with atomic_path(target) as tmp:
        tmp.write_text("half a ma")
        assert remove_stale_temporaries(tmp_path) == []
        tmp.write_text("half a map, whole")
    assert target.read_text() == "half a map, whole"


def _mapper(folder: Path) -> None:
    mapper = Mapper(MapperSettings(out=str(folder), fsync=False))
    asyncio.run(mapper.warm_up())
    mapper.journal.close()


def _groundstation(folder: Path) -> None:
    asyncio.run(GroundStation(GroundStationSettings(out=str(folder), preview=False)).warm_up())


def _overlay(folder: Path) -> None:
    ov = Overlay(directory=str(folder))
    ov.start()
    ov.stop()


# each: who starts on a folder, the file of it whose write was cut short, and the start
STARTS: dict[str, tuple[str, Callable[[Path], None]]] = {
    "mapper's maps": ("crowd.geojson", _mapper),
    "mapper's journal": ("state/snapshot-000002.npz", _mapper),
    "ground station": ("crowd.kml", _groundstation),
    "analyzer's overlay pictures": ("d1.png", _overlay),
}


@pytest.mark.parametrize("who", list(STARTS))
def test_a_writer_removes_its_stale_temporary_files_when_it_starts(tmp_path: Path, who: str) -> None:
    name, start = STARTS[who]
    target = tmp_path / name
    target.parent.mkdir(parents=True, exist_ok=True)
    stale = _leftover(target, STALE_S + 60)
    recent = _leftover(target, 1.0)
    start(tmp_path)
    assert not stale.exists()
    assert recent.exists()
