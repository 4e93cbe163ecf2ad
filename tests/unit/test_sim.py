"""The synthetic world: scenes, the renderer's geometry, flights and telemetry."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.bundle import load_bundle
from common.camera import gimbal_to_cam2world
from common.sim.bundle import default_camera, simulate
from common.sim.flight import FlightPlan, cover_frames, fly, sample_telemetry
from common.sim.render import Renderer, ground_points
from common.sim.scene import build_scene
from common.voxels import cast_rays, heightmap_ground


@pytest.fixture(scope="module")
def hills():  # type: ignore[no-untyped-def]
    return build_scene("hills", 1)


@pytest.fixture(scope="module")
def square():  # type: ignore[no-untyped-def]
    return build_scene("square", 1)


def test_presets_have_their_crowds(hills, square) -> None:  # type: ignore[no-untyped-def]
    assert len(square.crowds) == 2 and float(np.ptp(square.heights)) == 0.0
    assert len(hills.crowds) == 3 and float(np.ptp(hills.heights)) > 10.0
    # hills' crowds stand on slopes: the ground rises across each of them
    for c in hills.crowds:
        minx, miny, maxx, maxy = c.polygon.bounds
        xs, ys = np.array([minx, maxx, minx, maxx]), np.array([miny, miny, maxy, maxy])
        assert float(np.ptp(hills.height_at(xs, ys))) > 0.3
    fest = build_scene("festival", 1)
    assert len(fest.crowds) == 1 and len(fest.crowds[0].polygon.interiors) == 1
    assert fest.crowds[0].polygon.area > 3000
    # isolated people stay away from the crowds
    for x, y in square.isolated:
        from shapely.geometry import Point

        assert all(c.polygon.distance(Point(x, y)) > 10 for c in square.crowds)
    with pytest.raises(ValueError, match="scene must be one of"):
        build_scene("moon")


def test_renderer_geometry_agrees_with_the_independent_voxel_raycaster(hills) -> None:  # type: ignore[no-untyped-def]
    cam, _ = default_camera(320, 180)
    grid = heightmap_ground(hills.heights, (hills.hx0, hills.hx0), hills.cell, 0.5, z_top=150.0)
    origin = np.array([-10.0, -20.0, float(hills.heights.max()) + 80.0])
    rot = gimbal_to_cam2world(30.0, -60.0, 2.0)
    v, u = np.mgrid[0:180:9, 0:320:9]
    dirs = cam.pixel_rays(np.column_stack([u.ravel(), v.ravel()]).astype(float), rot)
    xyz, hit = ground_points(hills, origin, dirs)
    vox = cast_rays(grid, np.tile(origin, (len(dirs), 1)), dirs)
    inside = hit & np.all(np.abs(xyz[:, :2]) < hills.half - 1.0, axis=1)  # the grid ends with the scene
    assert inside.mean() > 0.5
    assert vox.hit[inside].all()
    both = inside
    err = np.linalg.norm(xyz[both] - vox.entry[both], axis=1)
    assert np.median(err) < 0.5 and err.max() < 2.5  # within the voxelisation of the surface
    np.testing.assert_allclose(xyz[hit, 2], hills.height_at(xyz[hit, 0], xyz[hit, 1]), atol=1e-3)


def test_oblique_view_shows_distant_ground_smaller(square) -> None:  # type: ignore[no-untyped-def]
    cam, _ = default_camera(640, 360)
    rot = gimbal_to_cam2world(0.0, -45.0, 0.0)
    origin = np.array([0.0, 0.0, 100.0])

    def row_width(v: float) -> float:
        uv = np.array([[0.0, v], [cam.width - 1.0, v]])
        xyz, hit = ground_points(square, origin, cam.pixel_rays(uv, rot))
        assert hit.all()
        return float(np.linalg.norm(xyz[0] - xyz[1]))

    assert row_width(0.0) > 1.5 * row_width(cam.height - 1.0)  # top of the image: far and wide


def test_rendered_frame_shows_the_ortho_at_the_ray_hits(square) -> None:  # type: ignore[no-untyped-def]
    cam, _ = default_camera(320, 180)
    r = Renderer(square, cam)
    origin = np.array([-12.0, 12.0, 60.0])
    rot = gimbal_to_cam2world(0.0, -90.0, 0.0)
    img = r.render(origin, rot)
    assert img.shape == (180, 320, 3)
    # nadir over the paved-square crowd: the frame's centre shows the ortho pixel under the camera
    c, rr = square.xy_to_ortho(origin[None, :2])[0]
    level = 2 ** int(np.clip(np.floor(np.log2(60.0 / cam.fx / square.gsd)), 0, 3))
    patch = square.ortho[int(rr) - 3 * level : int(rr) + 3 * level, int(c) - 3 * level : int(c) + 3 * level]
    centre = img[87:93, 157:163].reshape(-1, 3).mean(0)
    assert np.abs(centre - patch.reshape(-1, 3).mean(0)).max() < 40


def test_flight_and_noisy_telemetry(square) -> None:  # type: ignore[no-untyped-def]
    plan = FlightPlan(altitude=90.0, pitch=-60.0, gps_sigma_h=1.0, angle_sigma=0.5, clock_offset_s=0.25)
    traj = fly(square, plan, 100)
    assert np.allclose(traj.pos[:, 2], 90.0)
    speed = np.linalg.norm(np.diff(traj.pos[:, :2], axis=0), axis=1) / 0.01
    assert np.median(speed) == pytest.approx(plan.speed, rel=0.05)
    tel = sample_telemetry(square, traj, plan, 10.0, seed=3)
    assert len(tel.t_video) == 100  # 10 Hz for 10 s
    true = traj.at(tel.t_video)
    enu = square.origin.to_enu(tel.lat, tel.lon, tel.alt)
    err = np.linalg.norm(enu[:, :2] - true.pos[:, :2], axis=1)
    assert 0.1 < float(np.std(enu[:, 0] - true.pos[:, 0])) < 3.0 and err.max() < 6.0
    assert np.all(np.diff(tel.stamp_ns) > 0)
    assert (tel.stamp_ns[0] - plan.start_ns) / 1e9 == pytest.approx(0.25)
    assert np.std(tel.pitch - true.pitch) == pytest.approx(0.5, rel=0.35)
    with pytest.raises(ValueError, match="pitch must be within"):
        FlightPlan(pitch=-10.0)


COVER = FlightPlan(pattern="cover", speed=40.0, fps=0.5)  # a few frames, small ones


@pytest.fixture(scope="module")
def cover_bundle(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """The whole cover flight (``frames=0``) of small frames, and what ``simulate`` returned."""
    out = tmp_path_factory.mktemp("cover") / "b"
    return out, simulate(out, frames=0, width=96, height=54, plan=COVER, progress=False)


def test_frames_0_is_the_whole_cover_flight_and_needs_the_cover_pattern(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], cover_bundle
) -> None:  # type: ignore[no-untyped-def]
    from services.cli import main

    b, res = cover_bundle
    whole = cover_frames(res.scene, COVER)
    assert whole > 1 and res.frames == whole  # the count is the test
    assert json.loads((b / "bundle.json").read_text())["frames"] == whole
    video = cv2.VideoCapture(str(b / "video.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == whole
    with pytest.raises(ValueError, match="frames=0 .* needs the cover pattern, got pattern='lawnmower'"):
        simulate(tmp_path / "l", frames=0, plan=FlightPlan(pattern="lawnmower"), progress=False)
    assert not (tmp_path / "l").exists()  # refused before anything was written
    cli = ["simulate", "--out", str(tmp_path / "c"), "--frames", "0", "--pattern", "lawnmower"]
    assert main(cli) == 2
    err = capsys.readouterr().err
    says = "--frames 0 (as many as the flight takes) needs --pattern cover, got --pattern lawnmower"
    assert err == f"semmap simulate: error: {says}\n"  # the one error line every command prints


def test_the_simulators_srt_focal_len_makes_its_own_camera_again(tmp_path: Path, cover_bundle) -> None:  # type: ignore[no-untyped-def]
    """The SRT writes focal_len as a drone does (the nominal equivalent, of a 4:3 sensor): a bundle
    made from it without a camera table entry has the simulator's camera back, to the rounding of
    focal_len's two decimals."""
    from common.bundle import load_bundle
    from common.bundle_make import MakeOptions, make_bundle
    from common.camera import camera_for_frame

    sim, _ = cover_bundle
    meta = json.loads((sim / "bundle.json").read_text())
    make_bundle(MakeOptions(video=sim / "video.mp4", telemetry=sim / "video.SRT", out=tmp_path / "b",
                            utc_offset_s=meta["clock"]["utc_offset_s"], extent_m=60.0))  # fmt: skip
    made = camera_for_frame(load_bundle(tmp_path / "b").camera, 96, 54)
    # focal_len is written to two decimals: 24.23 for 24.2293 (3e-5 of fx); 2e-4 the bound
    assert made.fx == pytest.approx(camera_for_frame(load_bundle(sim).camera, 96, 54).fx, rel=2e-4)


def test_the_overview_extent_a_simulation_writes_is_read_as_the_scene_it_covers(cover_bundle) -> None:  # type: ignore[no-untyped-def]
    """The preview places overview.png by it: read by load_bundle now, checked there, once."""
    b, res = cover_bundle
    bundle = load_bundle(b)
    half = res.scene.half
    assert bundle.overview is not None and bundle.overview_extent == (-half, half, -half, half)
