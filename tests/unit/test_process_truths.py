"""The truth `semmap process` scores and draws when it maps several bundles: the union of every
bundle's truth, each read before any service starts (services.process.read_truths)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from common.bundle import load_bundle
from common.sim.score import ScoreError, read_regions
from services.cli import main
from services.process import LABEL, ProcessError, Topology, _score, _truths_geojson, read_truths

LAT, LON = 40.6, 22.9


def _square(lon0: float, lat0: float, d: float = 0.0002) -> list[list[float]]:
    return [[lon0, lat0], [lon0 + d, lat0], [lon0 + d, lat0 + d], [lon0, lat0 + d], [lon0, lat0]]


def _regions(*rings: list[list[float]]) -> str:
    features = [{"type": "Feature", "properties": {}, "geometry": {"type": "Polygon", "coordinates": [r]}}
                for r in rings]  # fmt: skip
    return json.dumps({"type": "FeatureCollection", "features": features})


def _bundle(root: Path, drone: str, truth: str) -> Path:
    """A bundle folder load_bundle takes (its video and telemetry never read here) with ``truth``."""
    root.mkdir()
    (root / "video.mp4").write_bytes(b"")
    (root / "telemetry.SRT").write_text("")
    (root / "truth.geojson").write_text(truth)
    meta = {"format": "semmap-bundle", "version": 1, "drone": drone, "origin": {"lat": LAT, "lon": LON},
            "camera": {"width": 160, "height": 90, "focal_mm": 4.5, "sensor_w_mm": 6.4, "sensor_h_mm": 3.6},
            "telemetry": {"srt": "telemetry.SRT"}, "video": "video.mp4", "fps": 2.0, "frames": 4,
            "video_start_ns": 0, "truth": "truth.geojson"}  # fmt: skip
    (root / "bundle.json").write_text(json.dumps(meta))
    return root


WEST, EAST = _square(LON, LAT), _square(LON + 0.001, LAT)


def test_two_drones_truths_are_scored_as_their_union_and_copied_as_one_file(tmp_path: Path) -> None:
    """Two bundles of one scene whose truths hold different crowds (each drone's part): a map that
    found both is scored whole; scored against the first bundle's truth alone, half of it was false."""
    a = load_bundle(_bundle(tmp_path / "a", "d1", _regions(WEST)))
    b = load_bundle(_bundle(tmp_path / "b", "d2", _regions(EAST)))
    out = tmp_path / "out"
    out.mkdir()
    (out / f"{LABEL}.geojson").write_text(_regions(WEST, EAST))
    truths = read_truths([a, b])
    assert [t[0].drone for t in truths] == ["d1", "d2"]
    score = _score([p for _, polys in truths for p in polys], out)
    assert score["precision"] == pytest.approx(1.0) and score["recall"] == pytest.approx(1.0)
    (out / "truth.geojson").write_text(_truths_geojson(truths))
    copied = read_regions(out / "truth.geojson")
    assert len(copied) == 2
    features = json.loads((out / "truth.geojson").read_text())["features"]
    assert {f["properties"]["bundle"] for f in features} == {"a", "b"}


def test_bundles_with_the_same_truth_count_it_once(tmp_path: Path) -> None:
    a = load_bundle(_bundle(tmp_path / "a", "d1", _regions(WEST, EAST)))
    b = load_bundle(_bundle(tmp_path / "b", "d2", _regions(WEST, EAST)))
    assert [t[0].drone for t in read_truths([a, b])] == ["d1"]


@pytest.fixture
def started(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The services `semmap process` starts: a stand-in that counts them and fails."""
    names: list[str] = []

    async def start(self: Topology, name: str, service: str, *args: str) -> None:
        names.append(name)
        msg = "stand-in: no services here"
        raise ProcessError(msg)

    monkeypatch.setattr(Topology, "start", start)
    return names


def test_process_refuses_a_bad_truth_before_any_service_starts(
    tmp_path: Path, started: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    """A truth that is not GeoJSON/KML of regions failed `semmap process` only after the whole run,
    when it was scored (minutes on a real flight)."""
    bundle = _bundle(tmp_path / "b", "d1", "[1, 2]")
    assert main(["process", str(bundle), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("semmap process: error: ") and "truth.geojson: not a GeoJSON FeatureCollection" in err, err
    assert started == []
    assert not (tmp_path / "out").exists()


def test_a_bad_truth_in_the_second_bundle_is_refused_naming_it_before_any_service_starts(
    tmp_path: Path, started: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    """Only the first bundle's truth was read: a second one that is not GeoJSON went unread, and its
    crowds were never scored."""
    a = _bundle(tmp_path / "a", "d1", _regions(WEST))
    b = _bundle(tmp_path / "b", "d2", "[1, 2]")
    assert main(["process", str(a), str(b), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("semmap process: error: bundle ") and str(b) in err, err
    assert "truth.geojson: not a GeoJSON FeatureCollection" in err, err
    assert started == []
    with pytest.raises(ScoreError, match="bundle .*b: "):
        read_truths([load_bundle(a), load_bundle(b)])
