"""The preview picture: its own texts stay clear of the caption a simulated bundle's overview
carries; without an overview it shows what the run knows (coverage, flight track, map) to scale."""

from __future__ import annotations

import asyncio
import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
from shapely.geometry import box

from common.bundle import Bundle, load_bundle
from common.bundle_make import make_bundle
from common.geodesy import GeoOrigin
from common.geopolygons import enu_to_lonlat
from common.mapfiles import geojson_text
from services.groundstation.preview import COVERAGE, MAP_COLOURS, TRACK, TRUTH, Background, draw_preview
from services.groundstation.service import GroundStation
from services.groundstation.settings import GroundStationSettings
from services.process import _preview
from tests.unit.test_bundle_make import _flight, _opts


def test_the_title_is_drawn_clear_of_the_overview_s_caption_at_the_bottom_left() -> None:
    """The demo's preview.png wrote 'semmap process sim1' over the overview's 'square seed 0'
    (common/sim/overview.py puts it at the bottom left, 12 px up): unreadable, both."""
    size = 1000
    grey = np.full((size, size, 3), 90, np.uint8)
    origin = GeoOrigin(40.6, 22.9, 0.0)
    bg = Background(grey, origin, (-100.0, 100.0, -100.0, 100.0))
    crowd = enu_to_lonlat(box(-10, -10, 10, 10), origin)
    img = draw_preview([([crowd], (0, 220, 0), "semmap")], background=bg, size=size, title="semmap process sim1")
    caption = img[size - 26 :, : size // 2]  # where the overview's caption is (below the scale bar)
    assert np.array_equal(caption, grey[size - 26 :, : size // 2])
    title = img[size - 26 :, size // 2 :]
    assert (title > 200).all(axis=-1).sum() > 50  # the title is there, white, at the bottom right


@pytest.mark.parametrize("width_m", [3.0, 17.0, 40.0, 65.0, 170.0, 230.0, 999.0, 1000.0, 12345.0])
def test_the_scale_bar_is_a_round_length_between_a_tenth_and_a_quarter_of_the_picture(width_m: float) -> None:
    """A 170 m picture had a 10 m bar (a power of ten: 6 % of its width); the bar is 1, 2 or 5 times
    a power of ten, at most a quarter of the width and at least a tenth. Measured in the picture."""
    size = 1000
    black = np.zeros((size, size, 3), np.uint8)
    bg = Background(black, GeoOrigin(40.6, 22.9, 0.0), (0.0, width_m, 0.0, width_m))
    img = draw_preview([], background=bg, size=size)
    bar = np.nonzero((img[size - 30] > 200).all(axis=-1))[0]
    assert 6 <= bar.min() <= 10 and bar.size == bar.max() - bar.min() + 1  # one white line from x = 10
    metres = (bar.max() + bar.min() - 20) * width_m / size  # its caps stick out alike at both ends
    assert width_m / 10 - 2 * width_m / size <= metres <= width_m / 4 + 2 * width_m / size, metres
    power = 10.0 ** np.floor(np.log10(metres * 1.01))
    assert min(abs(metres - k * power) for k in (1, 2, 5, 10)) <= 2 * width_m / size, metres


def test_the_maps_colours_are_far_from_the_track_the_footprints_the_truth_and_each_other() -> None:
    """The ground station's third label was orange (BGR 0, 200, 255), 55 from the flight's yellow."""
    others = [TRACK, COVERAGE, TRUTH]
    for i, c in enumerate(MAP_COLOURS):
        for o in others + list(MAP_COLOURS[:i]):
            assert np.linalg.norm(np.subtract(c, o, dtype=float)) >= 150, (c, o)


# -- a bundle without an overview (one made by `semmap bundle make` from a video and its SRT) --------
YELLOW, CYAN = "track", "coverage"


def _where(img: np.ndarray, colour: str) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the pixels in the colour the overview gives the flight (yellow) or the
    footprints (cyan), outside the legend (top left)."""
    b, g, r = (img[..., k].astype(int) for k in range(3))
    hit = (g > 200) & ((b < 80) & (r > 200) if colour == YELLOW else (b > 200) & (r < 80))
    hit[:90, :220] = False
    return np.nonzero(hit)


@pytest.fixture
def made_bundle(tmp_path: Path) -> Bundle:
    """test_bundle_make's flight: 80 m up, north at 5 m/s from the take-off point (the bundle's
    origin), 12 frames at 2 fps and their SRT; no overview, no truth."""
    video, srt = _flight(tmp_path)
    make_bundle(_opts(tmp_path, video, srt))
    b = load_bundle(tmp_path / "bundle")
    assert b.overview is None and b.truth is None
    return b


def test_the_preview_of_a_bundle_without_an_overview_shows_the_coverage_and_the_flight_where_they_are(
    made_bundle: Bundle, tmp_path: Path
) -> None:
    """The preview of `semmap bundle make`'s bundle was grey but for its legend and a 10 m bar: only a
    simulated bundle's overview showed the flight and the footprints. Now the coverage the mapper
    wrote (cyan) and the telemetry's track (yellow) are drawn, to scale, with the map (green)."""
    b = made_bundle
    out = tmp_path / "out"
    out.mkdir()
    cover = box(-25.0, -15.0, 25.0, 50.0)  # ENU metres about the origin: around the 0..30 m flight
    crowd = box(7.0, 17.0, 13.0, 23.0)
    for name, poly in (("crowd.coverage.geojson", cover), ("crowd.geojson", crowd)):
        geo = enu_to_lonlat(poly, b.origin)
        (out / name).write_text(geojson_text("crowd", [geo], [poly.area], (), 1, "evidence"))
    _preview(b, None, out / "crowd.geojson", out / "preview.png")
    img = cv2.imread(str(out / "preview.png"))
    assert img.shape == (1000, 1000, 3)
    rows, cols = _where(img, CYAN)
    assert rows.size > 500, "no coverage outline"
    top, bottom, left, right = rows.min(), rows.max(), cols.min(), cols.max()
    assert left > 0 and right < 999 and top > 0 and bottom < 999  # all of it in the picture
    assert bottom - top > 600  # and sized to it: the 65 m of coverage fill most of the 1000 px
    k = (right - left) / 50.0  # px per metre, the same north and east (to scale)
    assert (bottom - top) / 65.0 == pytest.approx(k, rel=0.03)

    def at(x: float, y: float) -> tuple[float, float]:  # ENU metres -> (row, column)
        return bottom - (y + 15.0) * k, left + (x + 25.0) * k

    rows, cols = _where(img, YELLOW)
    assert rows.size > 100, "no flight track"
    # the SRT has a fix per frame: frame 0 at the origin, frame 11 5.5 s (27.5 m) north
    (r_end, c0), (r_start, _) = at(0.0, 27.5), at(0.0, 0.0)
    assert np.abs(cols - c0).max() <= 4  # straight north along x = 0
    assert rows.min() == pytest.approx(r_end, abs=4) and rows.max() == pytest.approx(r_start, abs=4)
    r, c = at(10.0, 20.0)  # the map's crowd, green, at its place
    assert tuple(img[round(r), round(c - 3.0 * k)]) == pytest.approx((0, 220, 0), abs=40)
    inside = img[round(r), round(c - 12.0 * k)].astype(int)  # within the coverage: lightly filled cyan
    assert inside[0] > inside[2] + 20 and inside[1] > inside[2] + 20


def test_the_ground_station_draws_the_bundle_s_flight_where_it_has_no_overview(
    made_bundle: Bundle, tmp_path: Path
) -> None:
    """MapState carries no coverage, so the ground station's preview can show the flight only."""
    gs = GroundStation(GroundStationSettings(out=str(tmp_path / "gs"), bundle=str(made_bundle.path)))
    asyncio.run(gs.warm_up())
    gs._preview()
    rows, cols = _where(cv2.imread(str(tmp_path / "gs" / "preview.png")), YELLOW)
    assert rows.size > 100, "no flight track"
    assert rows.max() - rows.min() > 200 and cols.max() - cols.min() < 10  # north, 27.5 m, in the picture's middle


def test_a_damaged_overview_is_a_warning_naming_it_and_the_preview_is_drawn_without_it(
    made_bundle: Bundle, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A bundle's overview.png that does not decode (a real PNG cut short: a copy interrupted) was
    dropped without a word, `semmap process` and the ground station drawing their previews as if
    the bundle had none. It still does not stop them, and a warning names the file."""
    folder = made_bundle.path
    noise = np.random.default_rng(0).integers(0, 256, (200, 200, 3), dtype=np.uint8)
    png = cv2.imencode(".png", noise)[1].tobytes()
    (folder / "overview.png").write_bytes(png[: len(png) // 2])
    meta = json.loads((folder / "bundle.json").read_text())
    meta.update(overview="overview.png", overview_extent={"x": [-60.0, 60.0], "y": [-60.0, 60.0]})
    (folder / "bundle.json").write_text(json.dumps(meta))
    b = load_bundle(folder)
    assert b.overview == folder / "overview.png"
    caplog.set_level(logging.WARNING, logger="services.groundstation.preview")
    out = tmp_path / "out"
    out.mkdir()
    _preview(b, None, out / "crowd.geojson", out / "preview.png")
    rows, _ = _where(cv2.imread(str(out / "preview.png")), YELLOW)
    assert rows.size > 100, "no flight track"  # drawn as for a bundle without an overview
    gs = GroundStation(GroundStationSettings(out=str(tmp_path / "gs"), bundle=str(folder)))
    asyncio.run(gs.warm_up())
    assert gs.background is None and gs.track is not None
    said = [r.getMessage() for r in caplog.records if "overview" in r.getMessage()]
    assert said == [f"the overview {folder / 'overview.png'} does not decode as an image (damaged?): the preview is "
                    "drawn without it"] * 2  # fmt: skip
