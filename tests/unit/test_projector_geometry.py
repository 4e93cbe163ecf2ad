"""project_heatmap against pinhole geometry computed by hand, on a real voxel grid.

The camera: 640 x 480 pixels, f = 400 px, principal point at the image centre; the heatmap: 60 x 80
cells at stride 8 px, offset 3.5 px, so cell (i, j) spans pixels u in [8j - 0.5, 8j + 7.5] and
v in [8i - 0.5, 8i + 7.5], and the cells tile the frame exactly. From 100 m above flat ground, nadir,
one pixel is 0.25 m and one cell 2 m.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from numpy.typing import NDArray
from shapely.geometry import Polygon

from common.camera import Camera, gimbal_to_cam2world
from common.voxels import VoxelGrid, flat_ground
from services.projector.geometry import GroundPolygon, project_heatmap

W, H, F = 640, 480, 400.0
CX, CY = (W - 1) / 2, (H - 1) / 2
STRIDE, OFFSET = (8.0, 8.0), (3.5, 3.5)
ROWS, COLS = 60, 80
CAMERA = Camera.from_pinhole(F, F, CX, CY, W, H)
GROUND_Z = 5.0
RES = 0.5


@pytest.fixture(scope="module")
def ground() -> VoxelGrid:
    return flat_ground(GROUND_Z, (-150.0, 150.0), (-150.0, 150.0), RES, z_top=200.0)


def _u(j: float) -> float:
    """The pixel column of the left edge of heatmap column ``j`` (j may be an edge index)."""
    return OFFSET[0] + STRIDE[0] * (j - 0.5)


def _v(i: float) -> float:
    return OFFSET[1] + STRIDE[1] * (i - 0.5)


def _nadir_ground_xy(u: float, v: float, cam: tuple[float, float, float], yaw: float) -> tuple[float, float]:
    """Where pixel (u, v) of a nadir camera at ``cam`` meets flat ground at GROUND_Z (pinhole,
    by hand): image right is east and image up north at yaw 0; yaw turns both clockwise."""
    k = (cam[2] - GROUND_Z) / F  # metres per pixel
    right, up = (u - CX) * k, (CY - v) * k
    c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    # image up points along the yaw heading (clockwise from north), image right 90 degrees further
    return cam[0] + up * s + right * c, cam[1] + up * c - right * s


def _shape(g: GroundPolygon) -> Polygon:
    return Polygon(g.exterior[:, :2], [h[:, :2] for h in g.holes])


@pytest.mark.parametrize("yaw", [0.0, 90.0, -135.0])
def test_a_block_of_crowd_cells_lands_where_the_pinhole_says(ground: VoxelGrid, yaw: float) -> None:
    cam = (12.0, -7.0, GROUND_Z + 100.0)
    prob = np.zeros((ROWS, COLS), np.float32)
    prob[20:30, 30:50] = 1.0  # 10 rows x 20 columns = 20 m x 40 m on the ground
    prob[40:45, 5:8] = 0.4  # below the threshold
    proj = project_heatmap(prob, STRIDE, OFFSET, CAMERA, np.array(cam), gimbal_to_cam2world(yaw, -90.0, 0.0), ground)
    assert proj.crowd_cells == 200 and proj.valid_cells == ROWS * COLS
    assert proj.confidence == pytest.approx(1.0)
    (region,) = proj.regions
    got = _shape(region)
    corners = [_nadir_ground_xy(_u(j), _v(i), cam, yaw) for i, j in ((20, 30), (20, 50), (30, 50), (30, 30))]
    want = Polygon(corners)
    assert want.area == pytest.approx(800.0)
    assert got.area == pytest.approx(800.0, abs=RES * want.length)
    assert got.symmetric_difference(want).area <= RES * want.length
    np.testing.assert_allclose(got.bounds, want.bounds, atol=RES)
    np.testing.assert_allclose(region.exterior[:, 2], GROUND_Z, atol=RES)
    # the footprint is the whole frame: 160 m x 120 m about the point below the camera
    (foot,) = proj.footprint
    frame = Polygon([_nadir_ground_xy(u, v, cam, yaw) for u, v in ((-0.5, -0.5), (639.5, -0.5), (639.5, 479.5),
                                                                    (-0.5, 479.5))])  # fmt: skip
    assert frame.area == pytest.approx(160.0 * 120.0)
    assert _shape(foot).symmetric_difference(frame).area <= RES * frame.length


def test_the_footprint_is_exactly_the_cells_whose_corners_meet_the_ground() -> None:
    # the grid ends at x = -41 m: heatmap columns j < 20 reach beyond it (their west corner
    # is at x = 2 j - 80 m) and are not valid; a crowd block across that edge is cut there
    grid = flat_ground(GROUND_Z, (-41.0, 150.0), (-150.0, 150.0), RES, z_top=200.0)
    cam = (0.0, 0.0, GROUND_Z + 100.0)
    prob = np.zeros((ROWS, COLS), np.float32)
    prob[10:20, 10:31] = 0.9
    proj = project_heatmap(prob, STRIDE, OFFSET, CAMERA, np.array(cam), gimbal_to_cam2world(0.0, -90.0, 0.0), grid)
    assert proj.valid_cells == ROWS * (COLS - 20)
    assert proj.crowd_cells == 10 * 11
    (foot,) = proj.footprint
    want = Polygon([_nadir_ground_xy(u, v, cam, 0.0) for u, v in ((_u(20), -0.5), (639.5, -0.5), (639.5, 479.5),
                                                                   (_u(20), 479.5))])  # fmt: skip
    assert want.bounds == pytest.approx((-40.0, -60.0, 80.0, 60.0))
    assert _shape(foot).symmetric_difference(want).area <= RES * want.length
    (region,) = proj.regions
    cut = Polygon([_nadir_ground_xy(_u(j), _v(i), cam, 0.0) for i, j in ((10, 20), (10, 31), (20, 31), (20, 20))])
    assert cut.bounds == pytest.approx((-40.0, 20.0, -18.0, 40.0))
    assert _shape(region).symmetric_difference(cut).area <= RES * cut.length
    # a frame that sees no ground at all has neither regions nor a footprint
    away = flat_ground(GROUND_Z, (400.0, 500.0), (400.0, 500.0), RES, z_top=200.0)
    none = project_heatmap(prob, STRIDE, OFFSET, CAMERA, np.array(cam), gimbal_to_cam2world(0.0, -90.0, 0.0), away)
    assert (none.regions, none.footprint, none.valid_cells, none.crowd_cells) == ([], [], 0, 0)


def _oblique_corners(pitch: float, height: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """For a camera at (0, 0, height) looking north, pitched ``pitch`` degrees: the ground (x, y)
    of every heatmap cell corner (ROWS + 1, COLS + 1, 2; NaN above the horizon) and each corner
    ray's length to the ground (inf above the horizon). By hand: the ray through normalised image
    point (xn, yn) is xn * east + yn * down_cam + forward, with forward = (0, cos a, -sin a) and
    the image's down = (0, -sin a, -cos a) for a camera pitched down by a."""
    a = math.radians(-pitch)
    i, j = np.mgrid[0 : ROWS + 1, 0 : COLS + 1].astype(np.float64)
    xn, yn = (_u(j) - CX) / F, (_v(i) - CY) / F  # type: ignore[arg-type]
    dx, dy, dz = xn, -yn * math.sin(a) + math.cos(a), -yn * math.cos(a) - math.sin(a)
    down = dz < 0
    t = np.where(down, height / np.where(down, -dz, 1.0), np.nan)
    length = np.where(down, t * np.sqrt(dx * dx + dy * dy + dz * dz), np.inf)
    return np.stack([dx * t, dy * t], axis=-1), length


def _cells(ok: NDArray[np.bool_]) -> NDArray[np.bool_]:
    return np.asarray(ok[:-1, :-1] & ok[:-1, 1:] & ok[1:, :-1] & ok[1:, 1:])


def _quads(xy: NDArray[np.float64], cells: NDArray[np.bool_]) -> shapely.Geometry:
    quads = [Polygon([xy[i, j], xy[i, j + 1], xy[i + 1, j + 1], xy[i + 1, j]]) for i, j in np.argwhere(cells)]
    return shapely.union_all(quads)


def test_an_oblique_camera_sees_the_ground_below_its_horizon_within_range() -> None:
    pitch, height, max_range, res = -20.0, 100.0, 400.0, 1.0
    grid = flat_ground(0.0, (-500.0, 500.0), (-500.0, 500.0), res, z_top=200.0)
    xy, length = _oblique_corners(pitch, height)
    above = _cells(np.isfinite(length)) == 0  # a corner at or above the horizon
    # the horizon crosses the frame at v = cy - f tan 20 deg = 93.9 px: cell rows 0..11
    assert np.flatnonzero(above.any(axis=1)).tolist() == list(range(12))
    sure = _cells(length <= max_range - 1.5 * res)
    maybe = _cells(length <= max_range + 1.5 * res)
    prob = np.ones((ROWS, COLS), np.float32)  # crowd everywhere, the sky included
    proj = project_heatmap(prob, STRIDE, OFFSET, CAMERA, np.zeros(3) + [0, 0, height],
                           gimbal_to_cam2world(0.0, pitch, 0.0), grid, max_range=max_range)  # fmt: skip
    assert sure.sum() <= proj.valid_cells <= maybe.sum()
    assert proj.valid_cells <= (~above).sum() < ROWS * COLS
    assert proj.crowd_cells == proj.valid_cells  # the regions are clipped to the valid cells
    (foot,) = proj.footprint
    fp = _shape(foot)
    inner, outer = _quads(xy, sure), _quads(xy, maybe)
    assert inner.difference(fp).area < 1e-6 * inner.area
    assert fp.difference(outer).area < 1e-6 * outer.area
    # every vertex is on the ground, in front of the camera and within range
    assert np.all(np.abs(foot.exterior[:, 2]) <= res)
    assert np.all(foot.exterior[:, 1] > 0)
    assert np.hypot(np.hypot(foot.exterior[:, 0], foot.exterior[:, 1]), height).max() <= max_range + res
    assert sum(_shape(r).area for r in proj.regions) == pytest.approx(fp.area, rel=1e-3)


def test_a_hole_in_the_heatmap_stays_a_hole_on_the_ground(ground: VoxelGrid) -> None:
    cam = (0.0, 0.0, GROUND_Z + 100.0)
    prob = np.zeros((ROWS, COLS), np.float32)
    prob[10:40, 20:60] = 1.0  # 60 m x 80 m
    prob[20:30, 35:45] = 0.0  # a 20 m x 20 m hole
    proj = project_heatmap(prob, STRIDE, OFFSET, CAMERA, np.array(cam), gimbal_to_cam2world(0.0, -90.0, 0.0), ground)
    (region,) = proj.regions
    assert len(region.holes) == 1
    hole = Polygon(region.holes[0][:, :2])
    want = Polygon([_nadir_ground_xy(_u(j), _v(i), cam, 0.0) for i, j in ((20, 35), (20, 45), (30, 45), (30, 35))])
    assert want.area == pytest.approx(400.0)
    assert hole.symmetric_difference(want).area <= RES * want.length
    assert region.area_m2() == pytest.approx(80.0 * 60.0 - 400.0, abs=RES * 400.0)
    assert proj.crowd_cells == 30 * 40 - 10 * 10


def test_straight_cell_edges_are_simplified_and_long_edges_densified(ground: VoxelGrid) -> None:
    # A 20 x 10 cell block is 160 x 80 px: the cell corners along its sides are collinear, so RDP
    # (2 px) keeps only its 4 corners, and densifying to 40 px puts a vertex every 40 px: 4 + 4 + 2 + 2
    # = 12 vertices, 10 m apart on the ground (0.25 m a pixel from 100 m up), and no others.
    cam = (0.0, 0.0, GROUND_Z + 100.0)
    prob = np.zeros((ROWS, COLS), np.float32)
    prob[20:30, 30:50] = 1.0
    proj = project_heatmap(prob, STRIDE, OFFSET, CAMERA, np.array(cam), gimbal_to_cam2world(0.0, -90.0, 0.0), ground)
    (region,) = proj.regions
    u0, u1, v0, v1 = _u(30), _u(50), _v(20), _v(30)
    want = {_nadir_ground_xy(u0 + 40 * k, v, cam, 0.0) for k in range(5) for v in (v0, v1)}
    want |= {_nadir_ground_xy(u, v0 + 40 * k, cam, 0.0) for k in range(3) for u in (u0, u1)}
    assert len(want) == 12
    got = region.exterior[:, :2]
    assert len(got) == 12
    dist = np.hypot(*(got[:, None, :] - np.array(sorted(want))[None, :, :]).transpose(2, 0, 1))
    assert dist.min(axis=1).max() <= RES and dist.min(axis=0).max() <= RES  # the same points, both ways
    edges = np.hypot(*(np.roll(got, -1, axis=0) - got).T)
    np.testing.assert_allclose(edges, 10.0, atol=2 * RES)
