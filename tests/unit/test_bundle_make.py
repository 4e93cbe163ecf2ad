"""`semmap bundle make` / `check` on small real files: a video written with OpenCV, a DJI-style SRT
written by the simulator's writer, GeoTIFF DEMs written with tifffile; the camera table."""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from common.bundle import BUNDLE_VERSION, BundleError, load_bundle
from common.bundle_check import check_bundle
from common.bundle_make import MakeOptions, make_bundle
from common.camera import camera_for_frame
from common.cameras import CameraTableError, find_camera
from common.dem import DemError, dem_heightmap, read_geotiff
from common.geodesy import GeoOrigin
from common.sim.bundle import write_srt
from common.sim.flight import Telemetry
from common.voxels import load_npz, raycast
from services.bundle_cli import parse_time_ns, parse_utc_offset

LAT0, LON0 = 40.6328, 22.9517
START_NS = 1_781_000_000_000_000_000  # UTC
GEOID_N = 36.5
GROUND_H = 35.0  # ellipsoidal height of the take-off ground


def _flight(tmp: Path, *, frames: int = 12, fps: float = 2.0, size: tuple[int, int] = (160, 90)) -> tuple[Path, Path]:
    """A video and its SRT: a drone 80 m above the ground flying north at 5 m/s, camera at -80."""
    video = tmp / "DJI_0001.MP4"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter.fourcc(*"mp4v"), fps, size)
    for i in range(frames):
        w.write(np.full((size[1], size[0], 3), 40 + 10 * i, np.uint8))
    w.release()
    t = np.arange(0.0, frames / fps + 1.0, 0.1)
    origin = GeoOrigin(LAT0, LON0, GROUND_H)
    lat, lon, h = origin.to_geodetic(np.column_stack([np.zeros_like(t), 5.0 * t, np.full_like(t, 80.0)]))
    tel = Telemetry(stamp_ns=START_NS + np.round(t * 1e9).astype(np.int64), t_video=t, lat=lat, lon=lon, alt=h,
                    rel_alt=np.full_like(t, 80.0), yaw=np.zeros_like(t), pitch=np.full_like(t, -80.0),
                    roll=np.zeros_like(t))  # fmt: skip
    srt = tmp / "DJI_0001.SRT"
    write_srt(tel, fps, frames, 24.0, GEOID_N, srt)  # abs_alt = ellipsoidal - N; the clock at UTC+3
    return video, srt


def _opts(tmp: Path, video: Path, srt: Path, **kw: object) -> MakeOptions:
    base: dict[str, object] = {"video": video, "telemetry": srt, "out": tmp / "bundle", "utc_offset_s": 10800.0,
                               "geoid_n": GEOID_N, "extent_m": 60.0}  # fmt: skip
    base.update(kw)
    return MakeOptions(**base)  # type: ignore[arg-type]


def test_a_bundle_from_video_and_srt_puts_frames_and_telemetry_on_one_utc_clock(tmp_path: Path) -> None:
    video, srt = _flight(tmp_path)
    meta = make_bundle(_opts(tmp_path, video, srt))
    b = load_bundle(tmp_path / "bundle")
    assert (b.frames, b.fps, b.drone) == (12, 2.0, "drone1")
    assert b.video_start_ns == START_NS  # the SRT's first date line (UTC+3 -> UTC) minus its timecode
    assert b.telemetry.name == "telemetry.SRT" and b.truth is None and b.clock_offset_s == 0.0
    assert b.video.stat().st_ino == video.stat().st_ino  # hard-linked, not copied
    # origin: the first fix, at the take-off ground = abs_alt + N - rel_alt
    assert (b.origin.lat, b.origin.lon) == pytest.approx((LAT0, LON0), abs=1e-6)
    assert b.origin.h == pytest.approx(GROUND_H, abs=2e-3) and b.origin.geoid_undulation == GEOID_N
    assert meta["takeoff"]["h_ellipsoid"] == pytest.approx(GROUND_H, abs=2e-3)
    # no sensor given: square pixels from the SRT's 35 mm equivalent (24 mm)
    cam = camera_for_frame(b.camera, 160, 90)
    # 24 mm is the lens's equivalent on its 4:3 sensor, which the 16:9 frame is a crop of: the
    # sensor is 160 x 120 px, diagonal 200 px
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == pytest.approx((24.0 * 200.0 / 43.2666, 24.0 * 200.0 / 43.2666,
                                                              79.5, 44.5), rel=1e-4)  # fmt: skip
    # flat ground: a ray straight down from the camera meets it 80 m below (its top face at z = 0)
    grid = load_npz(b.terrain)  # type: ignore[arg-type]
    pts, hit = raycast(grid, np.array([[0.0, 10.0, 80.0]]), np.array([[0.0, 0.0, -1.0]]), 500.0, entry=True)
    assert hit[0] and pts[0, 2] == pytest.approx(0.0, abs=1e-6)
    rep = check_bundle(tmp_path / "bundle")
    assert rep.ok, rep.format()
    assert rep.parts["timing"]["frames_placed"] == 12
    assert not [f for f in rep.findings if f.level == "warning"], rep.format()


def test_bundle_check_finds_what_is_missing_or_suspicious(tmp_path: Path) -> None:
    video, srt = _flight(tmp_path)
    make_bundle(_opts(tmp_path, video, srt, utc_offset_s=None, geoid_n=None))
    rep = check_bundle(tmp_path / "bundle")
    assert rep.ok  # still one clock (local), but said
    texts = " ".join(f.text for f in rep.findings if f.level == "warning")
    assert "local time without a zone" in texts and "geoid undulation was not given" in texts
    meta_path = tmp_path / "bundle" / "bundle.json"
    meta = json.loads(meta_path.read_text())
    meta["video_start_ns"] += 3600 * 10**9  # an hour off: no frame meets the telemetry
    meta_path.write_text(json.dumps(meta))
    rep = check_bundle(tmp_path / "bundle")
    assert not rep.ok and any(f.part == "timing" and f.level == "error" for f in rep.findings)
    (tmp_path / "bundle" / "telemetry.SRT").unlink()
    cli = [sys.executable, "-m", "services.cli", "bundle", "check", str(tmp_path / "bundle"), "--json"]
    proc = subprocess.run(cli, capture_output=True, text=True)
    assert proc.returncode == 1
    out = json.loads(proc.stdout)
    assert out["ok"] is False and "telemetry" in out["errors"][0]


def test_bundle_check_says_when_the_video_is_not_as_long_as_its_srt(tmp_path: Path) -> None:
    """A video cut at its start, or retimed, with its SRT: every frame placed, at the wrong moment."""
    _, srt = _flight(tmp_path, frames=12, fps=2.0)  # 12 blocks, 6 s of video
    for name, frames, fps in (("cut", 6, 2.0), ("retimed", 12, 4.0)):
        video = tmp_path / f"{name}.mp4"
        w = cv2.VideoWriter(str(video), cv2.VideoWriter.fourcc(*"mp4v"), fps, (160, 90))
        for i in range(frames):
            w.write(np.full((90, 160, 3), 40 + 10 * i, np.uint8))
        w.release()
        make_bundle(_opts(tmp_path, video, srt, out=tmp_path / name))
        rep = check_bundle(tmp_path / name)
        assert rep.ok and rep.parts["timing"]["frames_placed"] == frames  # nothing else tells
        warned = [f.text for f in rep.findings if f.part == "timing" and f.level == "warning"]
        assert any(f"the SRT covers 6.000 s of video (12 blocks, 2 a second), the video lasts 3.000 s ({frames} "
                   f"frames at {fps:g} fps)" in t for t in warned), rep.format()  # fmt: skip


def test_camera_from_the_table_models_the_16_9_crop_of_its_sensor(tmp_path: Path) -> None:
    p4p = find_camera("DJI Phantom 4 Pro")
    assert find_camera("fc6310") is p4p and find_camera("phantom-4-pro") is p4p
    assert (p4p.sensor_w_mm, p4p.sensor_h_mm) == pytest.approx((12.83332, 8.55554))
    with pytest.raises(CameraTableError, match="not in the table"):
        find_camera("Acme Sky 9")
    video, srt = _flight(tmp_path, size=(192, 108))
    make_bundle(_opts(tmp_path, video, srt, camera="Phantom 4 Pro"))
    c = load_bundle(tmp_path / "bundle").camera
    focal = 24.0 * math.hypot(12.83332, 8.55554) / math.hypot(36.0, 24.0)  # the SRT's 35 mm equivalent on this sensor
    assert c.focal_mm == pytest.approx(focal) and c.sensor_w_mm == pytest.approx(12.83332)
    # the 16:9 frame spans the sensor's full width: fx = focal * width / sensor width
    assert camera_for_frame(c, 192, 108).fx == pytest.approx(focal * 192 / 12.83332)
    with pytest.raises(BundleError, match="needs the sensor size"):
        make_bundle(_opts(tmp_path, video, srt, focal_mm=8.8, force=True))


def test_telemetry_without_gimbal_angles_gets_a_given_pitch_and_the_course_as_yaw(tmp_path: Path) -> None:
    import re

    from common.telemetry import read_track

    video, srt = _flight(tmp_path)
    srt.write_text(re.sub(r" \[gb_yaw: [^]]*\]", "", srt.read_text()))  # an SRT of the generations before 2021
    assert "gb_yaw" not in srt.read_text()
    make_bundle(_opts(tmp_path / "a", video, srt))
    rep = check_bundle(tmp_path / "a" / "bundle")
    assert not rep.ok and "no sample has a camera attitude" in rep.format()
    meta = make_bundle(_opts(tmp_path, video, srt, gimbal_pitch=-90.0))
    b = load_bundle(tmp_path / "bundle")
    assert b.telemetry.name == "telemetry.csv" and meta["telemetry"]["original"] == "original.SRT"
    track = read_track(b.telemetry)
    assert np.all(track.pitch == -90.0) and np.all(track.roll == 0.0)
    assert np.allclose(track.yaw, 0.0, atol=0.5)  # flying north
    assert track.stamp_ns[0] == START_NS
    assert check_bundle(tmp_path / "bundle").ok


def _write_dem(path: Path, heights: np.ndarray, tie: tuple[float, float], scale: tuple[float, float],
               geokeys: list[int]) -> None:  # fmt: skip
    tifffile.imwrite(path, heights.astype(np.float32), extratags=[
        (33550, "d", 3, (scale[0], scale[1], 0.0), False),
        (33922, "d", 6, (0.0, 0.0, 0.0, tie[0], tie[1], 0.0), False),
        (34735, "H", len(geokeys), geokeys, False),
        (42113, "s", 0, "-9999", False),
    ])  # fmt: skip


GEOGRAPHIC_KEYS = [1, 1, 0, 3, 1024, 0, 1, 2, 1025, 0, 1, 1, 2048, 0, 1, 4326]  # geographic, PixelIsArea, WGS84


def test_a_wgs84_geotiff_dem_lands_its_heights_where_they_belong(tmp_path: Path) -> None:
    # 0.0001 degree pixels (about 11 x 8.4 m here); heights 100 m + a 20 m block in one pixel
    step = 1e-4
    heights = np.full((40, 40), 100.0)
    heights[12, 25] = 120.0  # row 12 from the north edge, column 25 from the west edge
    heights[0, 0] = -9999.0  # a void in a corner
    tie = (LON0 - 20 * step, LAT0 + 20 * step)  # the north-west corner of the top-left pixel
    dem_path = tmp_path / "dem.tif"
    _write_dem(dem_path, heights, tie, (step, step), GEOGRAPHIC_KEYS)
    dem = read_geotiff(dem_path)
    assert dem.crs == 4326 and dem.geographic and math.isnan(dem.heights[0, 0])
    origin = GeoOrigin(LAT0, LON0, 130.0, geoid_undulation=GEOID_N)
    peak_lat, peak_lon = tie[1] - 12.5 * step, tie[0] + 25.5 * step  # the centre of the raised pixel
    assert dem.sample(np.array([peak_lat]), np.array([peak_lon]))[0] == pytest.approx(120.0)
    peak = origin.to_enu(peak_lat, peak_lon, 120.0 + GEOID_N)[0]
    # a grid with a node right on the raised pixel's centre
    xr, yr = (peak[0] - 60.0, peak[0] + 40.0), (peak[1] - 50.0, peak[1] + 50.0)
    z, (x0, y0) = dem_heightmap(dem, origin, xr, yr, 1.0)
    assert (x0, y0) == pytest.approx((xr[0], yr[0]))
    assert z[50, 60] == pytest.approx(peak[2], abs=0.01)  # 120 m amsl + N, in ENU about the origin
    lat, lon, _ = origin.to_geodetic(np.array([[x0, y0 + 50.0, 0.0]]))  # 60 m west: a plain 100 m pixel
    assert z[50, 0] == pytest.approx(origin.to_enu(lat, lon, 100.0 + GEOID_N)[0, 2], abs=0.01)
    assert 100.0 < z[50, 57] - z[50, 0] + 100.0 < 120.0  # 3 m off the centre: bilinear between the pixels
    with pytest.raises(DemError, match="no DEM height"):
        dem_heightmap(dem, origin, (-2000.0, 2000.0), (-2000.0, 2000.0), 20.0)


def test_a_projected_utm_geotiff_dem_goes_through_pyproj(tmp_path: Path) -> None:
    from pyproj import Transformer

    to_utm = Transformer.from_crs("EPSG:4326", "EPSG:32634", always_xy=True)
    e0, n0 = to_utm.transform(LON0, LAT0)
    heights = 50.0 + 0.1 * np.arange(60)[None, :] + np.zeros((60, 1))  # rises 0.1 m per 5 m pixel eastwards
    keys = [1, 1, 0, 3, 1024, 0, 1, 1, 1025, 0, 1, 2, 3072, 0, 1, 32634]  # projected, PixelIsPoint, UTM 34N
    path = tmp_path / "utm.tif"
    _write_dem(path, heights, (e0 - 150.0, n0 + 150.0), (5.0, 5.0), keys)
    dem = read_geotiff(path, vertical="ellipsoid")
    assert dem.crs == 32634 and not dem.geographic
    # PixelIsPoint: the tiepoint is the centre of pixel (0, 0), so the origin is at column 30 exactly
    assert dem.sample(np.array([LAT0]), np.array([LON0]))[0] == pytest.approx(53.0, abs=0.01)
    video, srt = _flight(tmp_path)
    make_bundle(_opts(tmp_path, video, srt, terrain=str(path), resolution_m=1.0, dem_vertical="ellipsoid"))
    b = load_bundle(tmp_path / "bundle")
    grid = load_npz(b.terrain)  # type: ignore[arg-type]
    pts, hit = raycast(grid, np.array([[0.0, 0.0, 200.0]]), np.array([[0.0, 0.0, -1.0]]), 500.0, entry=True)
    assert hit[0] and pts[0, 2] == pytest.approx(53.0 - b.origin.h, abs=1.0)  # one voxel of terrain quantisation
    assert b.meta["terrain"]["crs"] == "EPSG:32634"


def test_a_heightmap_npz_is_read_and_a_bad_one_is_named_with_its_field(tmp_path: Path) -> None:
    video, srt = _flight(tmp_path, frames=4)
    good = tmp_path / "heights.npz"
    np.savez(good, heights=np.full((81, 81), 3.0), origin_xy=np.array([-40.0, -40.0]), cell_size=1.0)
    make_bundle(_opts(tmp_path, video, srt, terrain=str(good)))
    b = load_bundle(tmp_path / "bundle")
    assert b.meta["terrain"]["kind"] == "heightmap"
    grid = load_npz(b.terrain)  # type: ignore[arg-type]
    pts, hit = raycast(grid, np.array([[0.0, 0.0, 80.0]]), np.array([[0.0, 0.0, -1.0]]), 500.0, entry=True)
    assert hit[0] and pts[0, 2] == pytest.approx(3.0, abs=1e-6)
    bad = {
        "no_origin": ({"heights": np.zeros((5, 5)), "cell_size": 1.0}, "needs origin_xy"),
        "no_cell": ({"heights": np.zeros((5, 5)), "origin_xy": np.zeros(2)}, "needs cell_size"),
        "origin_3": ({"heights": np.zeros((5, 5)), "origin_xy": np.zeros(3), "cell_size": 1.0}, "origin_xy must be 2"),
        "cell_0": ({"heights": np.zeros((5, 5)), "origin_xy": np.zeros(2), "cell_size": 0.0}, "cell_size must be"),
        "voids": ({"heights": np.full((5, 5), np.nan), "origin_xy": np.zeros(2), "cell_size": 1.0}, "not finite"),
    }
    for name, (arrays, match) in bad.items():
        path = tmp_path / f"{name}.npz"
        np.savez(path, **arrays)  # type: ignore[arg-type]
        with pytest.raises(BundleError, match=f"{name}.npz: .*{match}"):
            make_bundle(_opts(tmp_path, video, srt, terrain=str(path), out=tmp_path / name))
        assert not (tmp_path / name / "bundle.json").exists()


def test_a_terrain_npz_that_is_cut_or_not_an_npz_is_named(tmp_path: Path) -> None:
    """A cut .npz went up as a zipfile.BadZipFile traceback; a text file was said to hold "pickled
    (object) data"."""
    video, srt = _flight(tmp_path, frames=4)
    good = tmp_path / "heights.npz"
    np.savez(good, heights=np.full((81, 81), 3.0), origin_xy=np.array([-40.0, -40.0]), cell_size=1.0)
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[:300])
    text = tmp_path / "text.npz"
    text.write_text("heights\n")
    for path, match in ((cut, "cut.npz: cannot read the .npz terrain: BadZipFile"), (text, "text.npz is not a .npz")):
        with pytest.raises(BundleError, match=match):
            make_bundle(_opts(tmp_path, video, srt, terrain=str(path), out=tmp_path / path.stem))
        assert not (tmp_path / path.stem / "bundle.json").exists()


@pytest.mark.parametrize(
    ("kw", "says"),
    [
        ({"clock_offset_s": math.nan}, "--clock-offset must be a finite number of seconds, got nan"),
        ({"resolution_m": 0.0}, "--resolution must be a positive number of metres, got 0.0"),  # taken as 1
        ({"resolution_m": math.nan}, "--resolution must be a positive number of metres, got nan"),
        ({"resolution_m": 1e-6}, r"--resolution 1e-06 m .*ground columns, more than 1e\+08"),  # a MemoryError
        ({"extent_m": -5.0}, "--extent must be a positive number of metres, got -5.0"),
        ({"extent_m": 1e9}, r"\(--extent 1e\+09 m\) cannot be made: .* more than 1e\+08"),  # "array is too big"
        ({"geoid_n": math.nan}, "--geoid-n must be a finite number of metres, got nan"),  # was "origin h"
        ({"focal35_mm": -3.0}, "--focal35 must be a positive number of millimetres, got -3.0"),  # was "focal_mm"
        ({"gimbal_pitch": 500.0}, "--gimbal-pitch must be within -90 .* to 90 degrees, got 500.0"),
        ({"video_start_ns": 10**26}, r"--video-start must be within 1970 and 2262 \(int64 ns"),  # [Errno 75]
        ({"drone": "a/b"}, r"--drone: drone must match \[A-Za-z0-9_-\]\+ .*, got 'a/b'"),
    ],
)
def test_an_option_no_bundle_can_have_is_refused_naming_the_flag(
    tmp_path: Path, kw: dict[str, object], says: str
) -> None:
    video, srt = _flight(tmp_path, frames=4)
    kw = {"extent_m": None, **kw} if "resolution_m" in kw else kw  # the default margin: 1000 m across
    with pytest.raises(BundleError, match=says):
        make_bundle(_opts(tmp_path, video, srt, **kw))
    assert not (tmp_path / "bundle").exists()


def test_a_folder_given_as_the_video_or_the_telemetry_is_said_to_be_one(tmp_path: Path) -> None:
    """It was said not to exist."""
    video, srt = _flight(tmp_path, frames=4)
    for what, args in (("video", (tmp_path, srt)), ("telemetry", (video, tmp_path))):
        with pytest.raises(BundleError, match=f"the {what} file {tmp_path} is a folder"):
            make_bundle(_opts(tmp_path, *args))


@pytest.mark.parametrize("name", ["x.png", "x.jpg", "x.tif", "a_png_named.mp4"])
def test_a_still_image_given_as_the_video_is_refused_naming_the_flag_and_the_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str
) -> None:
    """`bundle make --video x.png` made a bundle of a one-frame video at 25 fps (what FFmpeg's image2
    reader says of any picture): a frame rate and a length no camera gave. Known by its content."""
    from services.cli import main

    _, srt = _flight(tmp_path, frames=4)
    still = tmp_path / name
    suffix = ".png" if "png" in name else Path(name).suffix
    still.write_bytes(cv2.imencode(suffix, np.full((90, 160, 3), 80, np.uint8))[1].tobytes())
    argv = ["bundle", "make", "--video", str(still), "--telemetry", str(srt), "--out", str(tmp_path / "b")]
    assert main(argv) == 2
    says = f"semmap bundle make: error: --video {still}: a still image, not a video (give the flight's video file)\n"
    assert capsys.readouterr().err == says
    assert not (tmp_path / "b").exists()


def test_a_one_frame_video_file_is_taken(tmp_path: Path) -> None:
    """Decided: a real video of one frame is a video (its container gives its frame rate and its
    frame count), and a bundle of it replays its frame; a still image is not."""
    _, srt = _flight(tmp_path, frames=4)
    video = tmp_path / "one.mp4"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter.fourcc(*"mp4v"), 2.0, (160, 90))
    w.write(np.full((90, 160, 3), 80, np.uint8))
    w.release()
    make_bundle(_opts(tmp_path, video, srt))
    b = load_bundle(tmp_path / "bundle")
    assert (b.frames, b.fps) == (1, 2.0)


def test_a_bundle_replaced_with_force_stays_whole_when_the_new_terrain_cannot_be_made(tmp_path: Path) -> None:
    """The old bundle's files were removed before the terrain was read or built: a bad --terrain or
    a --resolution too fine left the folder without its bundle."""
    video, srt = _flight(tmp_path, frames=4)
    make_bundle(_opts(tmp_path, video, srt))
    before = {p.name: p.read_bytes() for p in (tmp_path / "bundle").iterdir()}
    bad_bt = tmp_path / "map.bt"
    bad_bt.write_text("not an octomap\n")
    for kw in ({"terrain": str(bad_bt)}, {"resolution_m": 1e-4}):
        with pytest.raises(ValueError, match="map.bt: line 1 must be|more than 1e\\+08"):  # BtFormatError, BundleError
            make_bundle(_opts(tmp_path, video, srt, force=True, **kw))
        assert {p.name: p.read_bytes() for p in (tmp_path / "bundle").iterdir()} == before
        load_bundle(tmp_path / "bundle")


@pytest.mark.parametrize("mode", ["hardlink", "copy", "symlink"])
def test_a_file_of_the_bundles_names_in_out_is_refused_without_force_and_replaced_with_it(
    tmp_path: Path, mode: str
) -> None:
    """A video.mp4 in --out with no bundle.json naming it (a run cut short, the user's own) was
    overwritten without a word (hardlink, copy) or ended in a FileExistsError traceback (symlink)."""
    video, srt = _flight(tmp_path, frames=4)
    out = tmp_path / "bundle"
    out.mkdir()
    theirs = out / f"video{video.suffix}"  # the name the bundle gives the video
    theirs.write_bytes(b"the user's own video")
    with pytest.raises(BundleError, match=f"--out {out} already holds {theirs.name} .*pass --force to replace them"):
        make_bundle(_opts(tmp_path, video, srt, video_mode=mode))
    assert theirs.read_bytes() == b"the user's own video" and not (out / "bundle.json").exists()
    make_bundle(_opts(tmp_path, video, srt, video_mode=mode, force=True))
    b = load_bundle(out)
    assert b.video.read_bytes() == video.read_bytes() and b.frames == 4


def test_command_line_time_formats() -> None:
    assert parse_utc_offset("+03:00") == parse_utc_offset("3") == parse_utc_offset("10800") == 10800.0
    assert parse_utc_offset("UTC-5") == -18000.0
    assert parse_time_ns("2026-06-09T10:13:20.120Z") == 1_781_000_000_120_000_000
    with pytest.raises(ValueError, match="no zone"):
        parse_time_ns("2026-06-09T10:13:20")


def test_the_services_take_the_clock_offset_from_the_bundle_unless_told(tmp_path: Path) -> None:
    """The projector and the analyzer read one rule: a drone's own offset, else ``clock_offset_s``,
    else the bundle's ``clock.offset_s``."""
    from services.clock import ClockOffsets

    video, srt = _flight(tmp_path, frames=4)
    make_bundle(_opts(tmp_path, video, srt, clock_offset_s=0.7))
    bundle = str(tmp_path / "bundle")
    assert ClockOffsets.resolve("analyzer", bundle=bundle).of("drone1") == 700_000_000
    told = ClockOffsets.resolve("projector", bundle=bundle, clock_offset_s=-0.2, drone_clock_offsets=["d2=1.5"])
    assert (told.of("drone1"), told.of("d2")) == (-200_000_000, 1_500_000_000)
    assert ClockOffsets.resolve("analyzer").of("drone1") == 0


def test_the_srt_focal_len_gives_the_same_camera_with_or_without_the_camera_table(tmp_path: Path) -> None:
    """DJI writes its lens's nominal equivalent (24 mm, the same in every block in 16:9 video) and the
    table path reads it on the 4:3 sensor's diagonal; without a table camera the focal_len must mean
    the same. It was read on the 16:9 frame's diagonal: fx 8 % short, the field of view too wide."""
    video, srt = _flight(tmp_path, frames=4)
    make_bundle(_opts(tmp_path / "plain", video, srt))
    make_bundle(_opts(tmp_path / "table", video, srt, camera="Mavic 3"))  # a 17.902 x 13.358 mm sensor
    plain = camera_for_frame(load_bundle(tmp_path / "plain" / "bundle").camera, 160, 90)
    table = camera_for_frame(load_bundle(tmp_path / "table" / "bundle").camera, 160, 90)
    assert plain.fx == pytest.approx(table.fx, rel=0.005)  # the table's sensor is 1.340:1, not 4:3
    assert plain.fov_deg()[0] == pytest.approx(2 * math.degrees(math.atan(80 / (24.0 * 200 / 43.2666))), rel=1e-4)


def test_portrait_video_says_which_camera_it_was_taken_as_and_a_turned_sensor_agrees_with_the_srt_alone(
    tmp_path: Path,
) -> None:
    """A portrait frame comes from a camera turned on its gimbal (True Vertical Shooting) or from a
    crop of a landscape sensor, about a third narrower across: the SRT's focal_len alone is taken as
    the turned camera, a landscape sensor given as the crop, and the note says so and how to give the
    other; the sensor given turned is the same camera as the SRT alone."""
    video, srt = _flight(tmp_path, frames=4, size=(90, 160))
    runs = {"plain": {}, "landscape": {"sensor_mm": (6.4, 4.8)}, "turned": {"sensor_mm": (4.8, 6.4)}}
    cams, notes = {}, {}
    for name, kw in runs.items():
        make_bundle(_opts(tmp_path / name, video, srt, **kw))
        meta = json.loads((tmp_path / name / "bundle" / "bundle.json").read_text())
        notes[name] = [n for n in meta["warnings"] if n.startswith("portrait frames")]
        cams[name] = camera_for_frame(load_bundle(tmp_path / name / "bundle").camera, 90, 160)
    assert cams["turned"].fx == pytest.approx(cams["plain"].fx, rel=1e-9)
    assert cams["landscape"].fx == pytest.approx(cams["plain"].fx * 4 / 3, rel=1e-9)  # the crop: narrower
    (plain,), (landscape,), (turned,) = notes["plain"], notes["landscape"], notes["turned"]
    assert "turned" in plain and "give --sensor W H" in plain
    assert "crop" in landscape and "--sensor 4.8 6.4" in landscape
    assert "turned" in turned
    (tmp_path / "wide").mkdir()
    make_bundle(_opts(tmp_path / "wide", *_flight(tmp_path / "wide", frames=4), sensor_mm=(6.4, 4.8)))
    wide = json.loads((tmp_path / "wide" / "bundle" / "bundle.json").read_text())["warnings"]
    assert not [n for n in wide if n.startswith("portrait frames")]  # a landscape frame has none


def test_bundle_check_reads_the_truth_as_process_scores_it(tmp_path: Path) -> None:
    """A truth that is JSON but no GeoJSON (here a list) was an AttributeError traceback in `bundle
    check`, and `semmap process` failed on it only after the whole run."""
    video, srt = _flight(tmp_path)
    make_bundle(_opts(tmp_path, video, srt))
    meta_path = tmp_path / "bundle" / "bundle.json"
    meta = json.loads(meta_path.read_text())
    (tmp_path / "bundle" / "truth.geojson").write_text("[1, 2]")
    meta_path.write_text(json.dumps({**meta, "truth": "truth.geojson"}))
    rep = check_bundle(tmp_path / "bundle")
    errors = [f.text for f in rep.findings if f.part == "truth" and f.level == "error"]
    assert not rep.ok and errors and "truth.geojson: not a GeoJSON FeatureCollection" in errors[0], rep.format()


def test_bundle_check_says_a_frame_count_too_large_to_time(made_bundle: Path, tmp_path: Path) -> None:
    """2**64 frames: np.arange of their times was a ValueError traceback (Maximum allowed size exceeded)."""
    bundle = tmp_path / "b"
    shutil.copytree(made_bundle, bundle)
    meta = json.loads((bundle / "bundle.json").read_text())
    (bundle / "bundle.json").write_text(json.dumps({**meta, "frames": 2**64}))
    rep = check_bundle(bundle)
    errors = [f.text for f in rep.findings if f.part == "timing" and f.level == "error"]
    assert errors == ["18446744073709551616 frames is more than 2**31 (100 days at 240 fps): not timed"], rep.format()


def test_bundle_check_decodes_the_overview_as_the_previews_do(tmp_path: Path) -> None:
    """A damaged overview.png, or one without the extent that places it, was passed over by `bundle
    check`: the previews of `semmap process` and the ground station went without it later."""
    video, srt = _flight(tmp_path)
    make_bundle(_opts(tmp_path, video, srt))
    meta_path = tmp_path / "bundle" / "bundle.json"
    meta = json.loads(meta_path.read_text())
    picture = cv2.imencode(".png", np.full((40, 60, 3), 90, np.uint8))[1].tobytes()
    (tmp_path / "bundle" / "overview.png").write_bytes(picture)
    extent = {"x": [-30.0, 30.0], "y": [-20.0, 20.0]}
    meta_path.write_text(json.dumps({**meta, "overview": "overview.png", "overview_extent": extent}))
    rep = check_bundle(tmp_path / "bundle")
    got = rep.as_dict()["overview"]
    assert got == {"file": "overview.png", "size": [60, 40], "x_m": [-30.0, 30.0], "y_m": [-20.0, 20.0]}, got
    assert "  size                   60x40\n  x_m                    -30.0..30.0" in rep.format(), rep.format()
    assert not [f for f in rep.findings if f.part == "overview"], rep.format()
    (tmp_path / "bundle" / "overview.png").write_bytes(picture[: len(picture) // 2])  # cut
    rep = check_bundle(tmp_path / "bundle")
    said = [f.text for f in rep.findings if f.part == "overview" and f.level == "warning"]
    assert rep.ok and said == ["overview.png does not decode as an image (damaged?): previews go without it"]
    (tmp_path / "bundle" / "overview.png").write_bytes(picture)
    meta_path.write_text(json.dumps({**meta, "overview": "overview.png"}))
    said = [f.text for f in check_bundle(tmp_path / "bundle").findings if f.part == "overview"]
    assert said == ["overview.png without an overview_extent to place it: previews go without it"]


@pytest.fixture(scope="module")
def made_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("made")
    video, srt = _flight(tmp, frames=4)
    make_bundle(_opts(tmp, video, srt))
    return tmp / "bundle"


@pytest.mark.parametrize(
    ("field", "value", "says"),
    [
        ("clock", 5, "bundle.json's 'clock' must be an object, got 5"),
        ("flight", [1], r"bundle.json's 'flight' must be an object, got \[1\]"),
        ("terrain", ["terrain.npz"], r"bundle.json's 'terrain' must be an object, got \['terrain.npz'\]"),
        ("telemetry", 7, "bundle.json's 'telemetry' must be a file name or an object, got 7"),
        ("clock", {"offset_s": "abc"}, "clock.offset_s must be a number, got 'abc'"),
        ("clock", {"utc_offset_s": "x"}, "clock.utc_offset_s must be a number, got 'x'"),
        ("video_start_ns", 1e30, r"video_start_ns must be ns since the epoch \(0 to 2\*\*63 - 1\), got 1e\+30"),
        ("video_start_ns", -1, "video_start_ns must be ns since the epoch .*, got -1"),
        # a float: 2.5 was taken as 2 ns, and one of a 2026 stamp holds it only to 256 ns
        (
            "video_start_ns",
            1.781e18,
            r"video_start_ns must be a whole number of ns written as a JSON integer "
            r"\(a float is exact only up to 2\*\*53 ns, 1970-04-15\), got 1.781e\+18",
        ),
        ("video_start_ns", 2.5, "video_start_ns must be a whole number of ns written as a JSON integer .*, got 2.5"),
        ("frames", 2.5, "frames must be a whole number >= 0, got 2.5"),
        # bundle check's OverflowError and AttributeError tracebacks
        ("clock", {"offset_s": 2.0**64}, r"the clock offset must be within \+-4611686018 s \(146 years\), got 1.8"),
        ("takeoff", [0, 0, 35.0], r"bundle.json's 'takeoff' must be an object, got \[0, 0, 35.0\]"),
        ("takeoff", {"h_ellipsoid": "35"}, "takeoff.h_ellipsoid must be a number, got '35'"),
        # past a double's range: np.isfinite's TypeError traceback
        pytest.param("frames", 10**400, "frames must be a number, got an integer of 401 digits", id="frames-1e400"),
        pytest.param("fps", -(10**400), "fps must be a number, got an integer of 401 digits", id="fps--1e400"),
        # float() of an integer past a double, int() of inf: OverflowError tracebacks
        ("origin", {"lat": 10**400, "lon": 22.9}, "bad origin .*: int too large to convert to float"),
        (
            "camera",
            {"width": float("inf"), "height": 720, "focal_mm": 6.72, "sensor_w_mm": 9.6, "sensor_h_mm": 5.4},
            "bad camera .*: cannot convert float infinity to integer",
        ),
        # an OSError (File name too long) traceback
        (
            "video",
            "v" * 300 + ".mp4",
            r"the video 'vvvv.*\.\.\. is not a file name this system takes: .*File name too long",
        ),
        ("drone", "a/b", r"bundle.json's drone must match \[A-Za-z0-9_-\]\+ .*, got 'a/b'"),
        ("drone", 7, "bundle.json's drone must match .*, got 7"),
        # a layout of another semmap read as this one's, without a word
        ("version", 2, r"bundle.json's version 2 is not one this semmap reads \(1\)"),
        ("version", "1", r"bundle.json's version '1' is not one this semmap reads \(1\)"),
        ("version", None, r"bundle.json's version None is not one this semmap reads \(1\)"),
        # read only where the preview was drawn, after the whole flight: KeyError / TypeError tracebacks
        ("overview_extent", {"x": [0, 10]}, r"overview_extent must be \{\"x\": \[x0, x1\], .*, got \{'x': \[0, 10\]\}"),
        ("overview_extent", {"x": [0, 10], "y": 5}, r"overview_extent must be .*, got \{'x': \[0, 10\], 'y': 5\}"),
        ("overview_extent", {"x": [10, 0], "y": [0, 5]}, r"overview_extent must be .* x0 < x1 and y0 < y1, got"),
        ("overview_extent", {"x": [0, "a"], "y": [0, 5]}, "overview_extent.x must be a number, got 'a'"),
        ("overview_extent", [0, 1, 2, 3], r"overview_extent must be .*, got \[0, 1, 2, 3\]"),
    ],
)
def test_a_bundle_json_field_of_the_wrong_kind_is_named_with_its_value(
    made_bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], field: str, value: object, says: str
) -> None:
    """`semmap bundle check` (and `process`, the projector's --bundle) went up as an AttributeError
    traceback for a 'clock', 'flight' or 'telemetry' that was no object, as an OverflowError for a
    video_start_ns beyond the clock, said "could not convert string to float: 'abc'" for a clock
    offset, and took a drone id no key can hold, a negative start and 2.5 frames."""
    from services.cli import main

    bundle = tmp_path / "b"
    shutil.copytree(made_bundle, bundle)
    meta = json.loads((bundle / "bundle.json").read_text())
    (bundle / "bundle.json").write_text(json.dumps({**meta, field: value}))
    with pytest.raises(BundleError, match=f"bundle {bundle}: {says}"):
        load_bundle(bundle)
    assert main(["bundle", "check", str(bundle)]) == 1
    out = capsys.readouterr().out
    assert re.search(f"ERROR   bundle: bundle {bundle}: {says}", out), out


def test_a_bundle_json_with_a_number_python_will_not_read_is_named(made_bundle: Path, tmp_path: Path) -> None:
    """A number of over 4,300 digits is JSON, but Python's json refuses it with a ValueError that is
    no JSONDecodeError: it was an error line that named neither the bundle nor its bundle.json."""
    bundle = tmp_path / "b"
    shutil.copytree(made_bundle, bundle)
    text = (bundle / "bundle.json").read_text()
    (bundle / "bundle.json").write_text(text.replace('"frames": ', '"frames": 1' + "0" * 5000 + ', "was": ', 1))
    says = rf"bundle {bundle}: cannot read bundle.json: Exceeds the limit \(4300 digits\)"
    with pytest.raises(BundleError, match=says):
        load_bundle(bundle)


def test_a_bundle_json_nested_past_pythons_recursion_limit_is_named(made_bundle: Path, tmp_path: Path) -> None:
    """Python's json reads nested arrays by recursion: 5,000 deep was a RecursionError traceback."""
    bundle = tmp_path / "b"
    shutil.copytree(made_bundle, bundle)
    text = (bundle / "bundle.json").read_text()
    (bundle / "bundle.json").write_text(
        text.replace('"frames": ', '"was": ' + "[" * 5000 + "]" * 5000 + ', "frames": ', 1)
    )
    with pytest.raises(BundleError, match=rf"bundle {bundle}: cannot read bundle.json: nested too deep"):
        load_bundle(bundle)


def test_a_frame_count_is_read_exactly(made_bundle: Path, tmp_path: Path) -> None:
    """It was read through a float: 2**53 + 1 frames came back as 2**53."""
    bundle = tmp_path / "b"
    shutil.copytree(made_bundle, bundle)
    meta = json.loads((bundle / "bundle.json").read_text())
    (bundle / "bundle.json").write_text(json.dumps({**meta, "frames": 2**53 + 1}))
    assert load_bundle(bundle).frames == 2**53 + 1


@pytest.mark.parametrize(("written", "read"), [(START_NS + 123, START_NS + 123), (1e9, 10**9)], ids=["int", "float"])
def test_video_start_ns_is_read_exactly(made_bundle: Path, tmp_path: Path, written: float, read: int) -> None:
    """It was read through a float: 1781000000000000123 came back 123 ns early (a double steps by
    256 ns there), and every frame's stamp with it. A whole float small enough to be exact is taken."""
    bundle = tmp_path / "b"
    shutil.copytree(made_bundle, bundle)
    meta = json.loads((bundle / "bundle.json").read_text())
    (bundle / "bundle.json").write_text(json.dumps({**meta, "video_start_ns": written}))
    b = load_bundle(bundle)
    assert type(b.video_start_ns) is int and b.video_start_ns == read
    assert b.frame_stamp_ns(3) == read + 1_500_000_000  # 2 fps


def test_a_bundle_json_without_a_version_is_refused_naming_the_field(made_bundle: Path, tmp_path: Path) -> None:
    """The version was never read. Every writer (simulate, bundle make) has written 1 since the first
    bundle, so a bundle.json without one is no semmap bundle; those of earlier code load."""
    bundle = tmp_path / "b"
    shutil.copytree(made_bundle, bundle)
    meta = json.loads((bundle / "bundle.json").read_text())
    assert meta["version"] == BUNDLE_VERSION == 1
    load_bundle(bundle)
    del meta["version"]
    (bundle / "bundle.json").write_text(json.dumps(meta))
    with pytest.raises(BundleError, match=rf"bundle {bundle}: bundle.json has no 'version' \(semmap writes 1 into"):
        load_bundle(bundle)


def test_a_bundle_json_that_is_not_text_is_named(made_bundle: Path, tmp_path: Path) -> None:
    """It said only "'utf-8' codec can't decode byte 0x89 in position 0", not which file."""
    bundle = tmp_path / "b"
    shutil.copytree(made_bundle, bundle)
    (bundle / "bundle.json").write_bytes(b"\x89PNG\r\n\x1a\n")
    with pytest.raises(BundleError, match=f"bundle {bundle}: cannot read bundle.json: 'utf-8' codec"):
        load_bundle(bundle)


def test_bundle_check_says_a_folder_that_is_not_there(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`semmap bundle check nonexist` said "is not a flight bundle: no bundle.json"."""
    from services.cli import main

    assert main(["bundle", "check", str(tmp_path / "nonexist")]) == 1
    assert f"ERROR   bundle: bundle folder {tmp_path / 'nonexist'} does not exist" in capsys.readouterr().out
    (tmp_path / "video.mp4").write_bytes(b"")
    with pytest.raises(BundleError, match=r"video.mp4 is a file, not a bundle folder"):
        load_bundle(tmp_path / "video.mp4")
    with pytest.raises(BundleError, match=r"is not a flight bundle: no bundle.json"):
        load_bundle(tmp_path)  # a folder without one


def test_a_local_terrain_without_origin_is_a_warning_of_bundle_check(tmp_path: Path) -> None:
    """The take-off point assumed as a local terrain's origin can misplace it by any distance: bundle
    check listed it as INFO only (what make assumed), beside the harmless notes."""
    video, srt = _flight(tmp_path, frames=4)
    heights = tmp_path / "heights.npz"
    np.savez(heights, heights=np.full((81, 81), 3.0), origin_xy=np.array([-40.0, -40.0]), cell_size=1.0)
    make_bundle(_opts(tmp_path, video, srt, terrain=str(heights)))
    assert load_bundle(tmp_path / "bundle").meta["terrain"]["origin_given"] is False
    rep = check_bundle(tmp_path / "bundle")
    warned = [f.text for f in rep.findings if f.part == "terrain" and f.level == "warning"]
    assert rep.ok and any("no --origin was given" in t and "off by the distance" in t for t in warned), rep.format()
    assert "WARNING terrain: terrain.npz is in a local frame" in rep.format()
    made = [f.text for f in rep.findings if f.part == "made"]
    assert any("misplaces the terrain by the distance from there to its true origin" in t for t in made)
    # the same terrain with its origin (here the first fix's take-off point, where it truly lies)
    make_bundle(_opts(tmp_path, video, srt, terrain=str(heights), origin=(LAT0, LON0, GROUND_H), out=tmp_path / "o"))
    rep = check_bundle(tmp_path / "o")
    assert rep.ok and not [f for f in rep.findings if "--origin" in f.text], rep.format()


def test_bundle_check_json_gives_the_focal_length_as_a_number(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`bundle check --json` gave "focal_mm35": "24" (text) while its other numbers are numbers."""
    from services.cli import main

    video, srt = _flight(tmp_path, frames=4)
    make_bundle(_opts(tmp_path, video, srt))
    assert main(["bundle", "check", str(tmp_path / "bundle"), "--json"]) == 0
    tel = json.loads(capsys.readouterr().out)["telemetry"]
    assert tel["focal_mm35"] == 24.0 and isinstance(tel["focal_mm35"], float)
    assert "focal_mm35_min" not in tel  # one focal length: no range
    # a zooming flight: its median (what make takes for the camera) and the range, all numbers
    text = srt.read_text()
    blocks = text.split("\n\n")
    zoomed = "\n\n".join(b.replace("[focal_len: 24.00]", "[focal_len: 48.00]") if i % 2 else b
                         for i, b in enumerate(blocks))  # fmt: skip
    assert zoomed != text
    srt.write_text(zoomed)
    make_bundle(_opts(tmp_path, video, srt, out=tmp_path / "zoom"))
    tel = check_bundle(tmp_path / "zoom").parts["telemetry"]
    assert (tel["focal_mm35_min"], tel["focal_mm35_max"]) == (24.0, 48.0)
    assert isinstance(tel["focal_mm35"], float) and 24.0 <= tel["focal_mm35"] <= 48.0


def test_bundle_check_json_gives_sizes_and_ranges_as_numbers_and_the_text_as_before(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`bundle check --json` wrote "160x90", "-120..120", "12/12" as text: a program reading it had
    to parse them. Now two numbers each; the text report shows them as it did."""
    from services.cli import main

    video, srt = _flight(tmp_path)
    make_bundle(_opts(tmp_path, video, srt))
    assert main(["bundle", "check", str(tmp_path / "bundle"), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["video"]["size"] == [160, 90] and rep["camera"]["size"] == [160, 90]
    w, h = rep["camera"]["sensor_mm"]
    assert w / h == pytest.approx(160 / 120, rel=1e-3)  # the 4:3 sensor the 35 mm equivalent implies
    hfov, vfov = rep["camera"]["fov_deg"]
    assert hfov > vfov > 0
    assert rep["terrain"]["fixes_over_terrain"] == [12, 12]
    for k in ("x_m", "y_m", "z_m", "height_above_ground_m"):
        lo, hi = rep["terrain"][k]
        assert isinstance(lo, float) and lo <= hi, (k, lo, hi)
    assert rep["terrain"]["height_above_ground_m"] == pytest.approx([80.0, 80.0], abs=0.6)  # 80 m up, flat
    assert main(["bundle", "check", str(tmp_path / "bundle")]) == 0
    text = capsys.readouterr().out
    assert re.search(r"^  size +160x90$", text, re.M) and re.search(r"^  fixes_over_terrain +12/12$", text, re.M)
    assert re.search(r"^  height_above_ground_m +\d+\.\d\.\.\d+\.\d$", text, re.M), text
    assert re.search(r"^  fov_deg +\d+\.\d x \d+\.\d$", text, re.M), text
