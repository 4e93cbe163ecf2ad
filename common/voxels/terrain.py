"""Terrain builders: flat ground, heightmaps, point clouds.

A terrain column is occupied from its surface voxel down to the lowest surface voxel of its four
neighbours (at least ``thickness`` voxels), so that the surface is closed: a ray cannot slip between
two voxels of a slope. The surface voxel at height h is the one whose lower face is below h
(key ``ceil(h / res) - 1``), so flat ground at a multiple of the resolution has its top face at h.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import VoxelError
from .grid import VoxelGrid

__all__ = ["MAX_COLUMNS", "check_columns", "flat_ground", "heightmap_ground", "point_cloud_grid", "sample_heightmap"]

_HEADROOM_M = 10.0
#: Ground columns a terrain builder makes at most: 10 x 10 km at 1 m, some 20 GB of grid (about 210
#: bytes a column). A finer resolution or a wider extent asked arrays numpy refused as "too big" (or
#: exabytes of memory) before it said which setting made them so.
MAX_COLUMNS = 10**8


def _column_grid(
    top_key: NDArray[np.int64],
    x_key0: int,
    y_key0: int,
    resolution: float,
    z_top: float | None,
    thickness: int,
    block: int,
) -> VoxelGrid:
    """A grid whose columns (nx, ny) are filled from ``top_key`` (global z keys) down."""
    pad = np.pad(top_key, 1, mode="edge")
    neigh_min = np.minimum.reduce([pad[1:-1, 1:-1], pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]])
    low_key = np.minimum(neigh_min, top_key - (thickness - 1))
    z0 = int(low_key.min())
    z_hi = int(top_key.max()) + 1
    if z_top is not None:
        z_hi = max(z_hi, int(math.ceil(z_top / resolution)))
    else:
        z_hi += int(math.ceil(_HEADROOM_M / resolution))
    nx, ny = top_key.shape
    grid = VoxelGrid(resolution, (x_key0, y_key0, z0), (nx, ny, z_hi - z0), block=block)
    depth = (top_key - low_key + 1).astype(np.int64)
    gi, gj = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    ii, jj, dd, tk = gi.ravel(), gj.ravel(), depth.ravel(), top_key.ravel()
    rep_i = np.repeat(ii, dd)
    rep_j = np.repeat(jj, dd)
    starts = np.repeat(np.cumsum(dd) - dd, dd)
    k = np.repeat(tk, dd) - (np.arange(int(dd.sum())) - starts) - z0
    grid.set_values(np.stack([rep_i, rep_j, k], axis=1), grid.params.max_q)
    return grid


def _xy_keys(x_range: tuple[float, float], y_range: tuple[float, float], res: float) -> tuple[int, int, int, int]:
    (x0, x1), (y0, y1) = x_range, y_range
    if not (x1 > x0 and y1 > y0):
        msg = f"x_range {x_range} and y_range {y_range} must be increasing"
        raise VoxelError(msg)
    if not (math.isfinite(res) and res > 0):
        msg = f"resolution must be a positive number of metres, got {res!r}"
        raise VoxelError(msg)
    nx, ny = (x1 - x0) / res, (y1 - y0) / res
    if not nx * ny <= MAX_COLUMNS:  # before the keys: an infinite range has none
        msg = (f"{x1 - x0:g} x {y1 - y0:g} m at a resolution of {res:g} m is {nx:.3g} x {ny:.3g} ground columns, "
               f"more than {MAX_COLUMNS:.0e}: a coarser resolution or a smaller extent")  # fmt: skip
        raise VoxelError(msg)
    kx0, ky0 = math.floor(x0 / res), math.floor(y0 / res)
    return kx0, ky0, max(math.ceil(x1 / res) - kx0, 1), max(math.ceil(y1 / res) - ky0, 1)


def check_columns(x_range: tuple[float, float], y_range: tuple[float, float], resolution: float) -> None:
    """:class:`VoxelError` (saying the sizes) where a terrain over the ranges (m) at ``resolution``
    (m) would not be increasing ranges of at most :data:`MAX_COLUMNS` ground columns."""
    _xy_keys(x_range, y_range, resolution)


def flat_ground(
    height: float,
    x_range: tuple[float, float],
    y_range: tuple[float, float],
    resolution: float,
    *,
    z_top: float | None = None,
    thickness: int = 1,
    block: int = 8,
) -> VoxelGrid:
    """Flat ground with its surface at ``height`` metres; the box reaches ``z_top`` (m) if given."""
    if not math.isfinite(height):
        msg = f"height must be finite, got {height!r}"
        raise VoxelError(msg)
    kx0, ky0, nx, ny = _xy_keys(x_range, y_range, resolution)
    top = np.full((nx, ny), math.ceil(height / resolution) - 1, dtype=np.int64)
    return _column_grid(top, kx0, ky0, resolution, z_top, thickness, block)


def sample_heightmap(
    heights: NDArray[np.float64], origin_xy: tuple[float, float], cell_size: float, x: ArrayLike, y: ArrayLike
) -> NDArray[np.float64]:
    """Bilinear height (m) at metric (x, y) of a heightmap (see :func:`heightmap_ground`); edges clamp."""
    ny, nx = heights.shape
    fx = np.clip((np.asarray(x, float) - origin_xy[0]) / cell_size, 0.0, nx - 1.0)
    fy = np.clip((np.asarray(y, float) - origin_xy[1]) / cell_size, 0.0, ny - 1.0)
    i0 = np.minimum(np.floor(fx).astype(np.int64), max(nx - 2, 0))
    j0 = np.minimum(np.floor(fy).astype(np.int64), max(ny - 2, 0))
    i1 = np.minimum(i0 + 1, nx - 1)
    j1 = np.minimum(j0 + 1, ny - 1)
    ax, ay = fx - i0, fy - j0
    h00, h10 = heights[j0, i0], heights[j0, i1]
    h01, h11 = heights[j1, i0], heights[j1, i1]
    return np.asarray((1 - ay) * ((1 - ax) * h00 + ax * h10) + ay * ((1 - ax) * h01 + ax * h11), dtype=np.float64)


def heightmap_ground(
    heights: ArrayLike,
    origin_xy: tuple[float, float],
    cell_size: float,
    resolution: float,
    *,
    z_top: float | None = None,
    thickness: int = 1,
    block: int = 8,
) -> VoxelGrid:
    """Terrain from ``heights[j, i]`` (m) at ``x = origin_xy[0] + i * cell_size``,
    ``y = origin_xy[1] + j * cell_size``; sampled bilinearly at each voxel column's centre."""
    h = np.asarray(heights, dtype=np.float64)
    if h.ndim != 2 or min(h.shape) < 1:
        msg = f"heights must be a 2-D array, got shape {h.shape}"
        raise VoxelError(msg)
    if not np.all(np.isfinite(h)):
        msg = "heights must be finite"
        raise VoxelError(msg)
    if not (math.isfinite(cell_size) and cell_size > 0):
        msg = f"cell_size must be positive, got {cell_size!r}"
        raise VoxelError(msg)
    ny, nx = h.shape
    x_range = (origin_xy[0], origin_xy[0] + max(nx - 1, 1) * cell_size)
    y_range = (origin_xy[1], origin_xy[1] + max(ny - 1, 1) * cell_size)
    kx0, ky0, gx, gy = _xy_keys(x_range, y_range, resolution)
    xc = (kx0 + np.arange(gx) + 0.5) * resolution
    yc = (ky0 + np.arange(gy) + 0.5) * resolution
    X, Y = np.meshgrid(xc, yc, indexing="ij")
    surface = sample_heightmap(h, origin_xy, cell_size, X, Y)
    top = (np.ceil(surface / resolution) - 1).astype(np.int64)
    return _column_grid(top, kx0, ky0, resolution, z_top, thickness, block)


def point_cloud_grid(
    points: ArrayLike,
    sensor_origin: ArrayLike,
    resolution: float,
    *,
    max_range: float = -1.0,
    margin: float = 1.0,
    block: int = 8,
) -> VoxelGrid:
    """A grid sized to hold ``points`` (N, 3) and the sensor, with the cloud inserted (free-space carving)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    org = np.asarray(sensor_origin, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        msg = "points must hold at least one point"
        raise VoxelError(msg)
    allp = np.concatenate([pts, org])
    grid = VoxelGrid.empty(allp.min(axis=0) - margin, allp.max(axis=0) + margin, resolution, block=block)
    grid.insert_points(pts, org, max_range=max_range)
    return grid
