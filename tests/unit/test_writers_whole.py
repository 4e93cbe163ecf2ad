"""The files a bundle, a run or a terrain is made of are written whole or not at all (common.files):
on a disk that fills up while one is written, the old file stays as it was (or none is there) and
no part of the new one is left under any name."""

from __future__ import annotations

import builtins
import errno
import io
import itertools
import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.bundle import load_bundle
from common.bundle_make import make_bundle
from common.sim.bundle import simulate
from common.voxels import VoxelGrid, save_npz, write_bt
from services import demo
from services.process import LABEL, _write_results, read_truths

from .filelimit import run_with_file_limit
from .test_bundle_make import _flight, _opts
from .test_process_truths import EAST, WEST, _bundle, _regions

OLD = b"the last good file"
OLD_META = json.dumps({"format": "semmap-bundle", "drone": "sim1"}).encode()


class _CutShort:
    """A file on a disk that fills up: its first write puts half the data on disk, then fails."""

    def __init__(self, f: Any) -> None:
        self._f = f

    def write(self, data: Any) -> int:
        self._f.write(data[: len(data) // 2])
        self._f.flush()
        raise OSError(errno.ENOSPC, "No space left on device")

    def __getattr__(self, name: str) -> Any:
        return getattr(self._f, name)

    def __enter__(self) -> _CutShort:
        return self

    def __exit__(self, *exc: object) -> None:
        self._f.close()


def _fill_disk_writing(monkeypatch: pytest.MonkeyPatch, target: Path) -> None:
    """From now on, a file opened for writing as ``target`` or as one of its temporary files
    (``.<name>.*.tmp`` beside it) fails part-way; every other file is written as usual. Python's
    files only: OpenCV's own writer and ``sendfile`` never see it (the preview's test below is real)."""
    real = io.open

    def opened(file: Any, mode: str = "r", *args: Any, **kw: Any) -> Any:
        f = real(file, mode, *args, **kw)
        if isinstance(file, int) or not set(mode) & set("wax+"):
            return f
        p = Path(file)
        ours = p.name == target.name or (p.name.startswith(f".{target.name}.") and p.name.endswith(".tmp"))
        return _CutShort(f) if ours and p.parent.resolve() == target.parent.resolve() else f

    monkeypatch.setattr(io, "open", opened)
    monkeypatch.setattr(builtins, "open", opened)


# each, given the test's folder and monkeypatch: the file to cut short, what it holds before the
# write (None: no file), and the write
Setup = tuple[Path, bytes | None, Callable[[], object]]
Case = Callable[[Path, pytest.MonkeyPatch], Setup]


def _grid() -> VoxelGrid:
    g = VoxelGrid(0.5, (-8, -8, -4), (16, 16, 8), block=8)
    g.set_values(np.array([[1, 2, 3], [4, 5, 6]]), g.params.max_q)
    g.set_values(np.array([[7, 7, 1]]), g.params.min_q)
    return g


def _made_bundle(tmp: Path, _: pytest.MonkeyPatch) -> Setup:
    """``semmap bundle make --force`` over an older bundle: that one goes first, so none is left."""
    video, srt = _flight(tmp)
    opts = _opts(tmp, video, srt, force=True)
    make_bundle(opts)
    return opts.out / "bundle.json", None, lambda: make_bundle(opts)


def _simulated_bundle(tmp: Path, _: pytest.MonkeyPatch) -> Setup:
    out = tmp / "sim"
    return out / "bundle.json", None, lambda: simulate(out, frames=2, width=96, height=54, progress=False)


def _simulated_image(name: str) -> Case:
    """A frame (``frames/``) or the overview of a simulated flight: cv2.imwrite's False on a full
    disk was not read, and the run went on to a bundle naming the missing picture."""

    def case(tmp: Path, _: pytest.MonkeyPatch) -> Setup:
        out = tmp / "sim"
        return out / name, None, lambda: simulate(out, frames=2, width=96, height=54, frames_dir=True, progress=False)

    return case


def _demo_bundle(tmp: Path, monkeypatch: pytest.MonkeyPatch) -> Setup:
    """The demo's key added to a simulated flight's ``bundle.json`` (the flight simulated before)."""
    meta = tmp / "bundles" / "sim1" / "bundle.json"
    meta.parent.mkdir(parents=True)
    meta.write_bytes(OLD_META)
    monkeypatch.setattr("common.sim.bundle.simulate", lambda *_, **__: None)
    return meta, OLD_META, lambda: demo._bundle(tmp / "bundles", "square", 0, 0)


def _terrain(name: str) -> Case:
    def case(tmp: Path, _: pytest.MonkeyPatch) -> Setup:
        (tmp / name).write_bytes(OLD)
        writer = write_bt if name.endswith(".bt") else save_npz
        return tmp / name, OLD, lambda: writer(_grid(), tmp / name)

    return case


def _run_result(name: str, truths: int) -> Case:
    """What ``semmap process`` writes into its folder at the end of a run, over the last run's."""

    def case(tmp: Path, _: pytest.MonkeyPatch) -> Setup:
        bundles = [load_bundle(_bundle(tmp / f"b{i}", f"d{i}", _regions(WEST))) for i in range(2)]
        (tmp / "b1" / "truth.geojson").write_text(_regions(EAST))  # the second drone's part of the scene
        out = tmp / "out"
        out.mkdir()
        (out / f"{LABEL}.geojson").write_text(_regions(WEST))
        (out / name).write_bytes(OLD)
        found = read_truths(bundles[:truths])  # one: copied as it is; two: their union written
        return out / name, OLD, lambda: _write_results(out, {"frames": 4}, bundles[0], found)

    return case


CASES: dict[str, Case] = {
    "bundle make bundle.json": _made_bundle,
    "simulate bundle.json": _simulated_bundle,
    "simulate frames/000001.jpg": _simulated_image("frames/000001.jpg"),
    "simulate overview.png": _simulated_image("overview.png"),
    "demo bundle.json": _demo_bundle,
    "terrain.bt": _terrain("terrain.bt"),
    "terrain.npz": _terrain("terrain.npz"),
    "process report.json": _run_result("report.json", 1),
    "process preview.png": _run_result("preview.png", 1),
    "process truth.geojson copied": _run_result("truth.geojson", 1),
    "process truth.geojson union": _run_result("truth.geojson", 2),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_write_cut_short_keeps_the_old_file_or_none_and_leaves_no_part_of_the_new_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, case: str
) -> None:
    target, old, write = CASES[case](tmp_path, monkeypatch)
    _fill_disk_writing(monkeypatch, target)
    with pytest.raises(OSError, match="No space left"):
        write()
    monkeypatch.undo()
    if old is None:
        assert not target.exists()
    else:
        assert target.read_bytes() == old
    assert [p.name for p in target.parent.iterdir() if p.name.endswith(".tmp")] == []


_PREVIEW = """
import sys
from pathlib import Path
from common.bundle import load_bundle
from services.process import _preview
out = Path(sys.argv[2])
try:
    _preview(load_bundle(sys.argv[1]), None, out / "crowd.geojson", out / "preview.png")
except OSError as err:
    print(err.errno)
"""


def test_a_preview_the_file_system_cuts_short_fails_and_keeps_the_old_one(tmp_path: Path) -> None:
    """A real write failing part-way (the file size limit standing in for a full disk): OpenCV's own
    writer (``cv2.imwrite``) answered it with False alone, and the old picture was gone."""
    bundle = _bundle(tmp_path / "b", "d1", _regions(WEST))
    out = tmp_path / "out"
    out.mkdir()
    (out / "preview.png").write_bytes(OLD)
    run = run_with_file_limit(_PREVIEW, 4096, str(bundle), str(out))
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "27"  # EFBIG
    assert (out / "preview.png").read_bytes() == OLD
    assert sorted(p.name for p in out.iterdir()) == ["preview.png"]


def test_a_simulation_cut_short_over_an_older_bundle_leaves_no_bundle(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The older bundle.json would name a video cut after a frame, and the rest of the new flight."""
    from common.bundle import BundleError
    from common.sim.render import Renderer

    out = tmp_path / "sim"
    simulate(out, frames=2, width=96, height=54, progress=False)
    load_bundle(out)
    rendered, calls = Renderer.render, itertools.count()

    def cut(self: Renderer, *args: Any) -> Any:
        if next(calls) == 1:
            raise KeyboardInterrupt  # stopped while rendering the second frame
        return rendered(self, *args)

    monkeypatch.setattr(Renderer, "render", cut)
    with pytest.raises(KeyboardInterrupt):
        simulate(out, frames=4, width=96, height=54, progress=False, force=True)
    with pytest.raises(BundleError, match="no bundle.json"):
        load_bundle(out)


@pytest.mark.parametrize("name", ["frames/000001.jpg", "overview.png"])
def test_a_simulated_picture_that_cannot_be_written_fails_the_run_naming_its_path(tmp_path: Path, name: str) -> None:
    """A folder in the way of a frame or of the overview (a bad path: a real failure, for root too):
    cv2.imwrite returned False, unread, and the run wrote a bundle.json naming the missing picture."""
    out = tmp_path / "sim"
    (out / name).mkdir(parents=True)
    with pytest.raises(OSError, match=re.escape(str(out / name))):  # --force: the folder is not empty
        simulate(out, frames=2, width=96, height=54, frames_dir=True, progress=False, force=True)
    assert not (out / "bundle.json").exists()
    assert [p.name for p in (out / name).parent.iterdir() if p.name.endswith(".tmp")] == []


def test_a_simulated_video_the_file_system_cuts_short_fails_the_run_naming_it(tmp_path: Path) -> None:
    """cv2.VideoWriter.write says nothing of a frame it could not write: on a disk that fills up
    (files limited to 2 kB, EFBIG) the run went on to the telemetry and the terrain; it now stops at
    the video, naming it, with no bundle.json written."""
    out = tmp_path / "sim"
    code = (
        "import sys\nfrom pathlib import Path\nfrom common.sim.bundle import simulate\n"
        "try:\n    simulate(Path(sys.argv[1]), frames=12, width=96, height=54, progress=False)\n"
        "except (OSError, RuntimeError) as err:\n    print('ERROR', err)\n"
    )
    done = run_with_file_limit(code, 2000, str(out))
    assert done.returncode == 0, done.stderr
    error = next(line for line in done.stdout.splitlines() if line.startswith("ERROR"))
    assert str(out / "video.mp4") in error, error
    assert not (out / "bundle.json").exists()
    assert not (out / "telemetry.csv").exists()
