"""Batched ray casting over a :class:`VoxelGrid` (the Python side of the DDA kernels)."""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _kernels as K
from .errors import VoxelError

if TYPE_CHECKING:
    from .grid import VoxelGrid

__all__ = ["RayHits", "Unknown", "cast_rays", "cast_rays_dense", "clip_segments", "raycast"]


class Unknown(enum.Enum):
    """What a ray does on reaching a voxel that was never observed."""

    FREE = K.UNKNOWN_FREE  # pass through (default; empty blocks are skipped whole)
    OCCUPIED = K.UNKNOWN_OCCUPIED  # counts as a hit
    STOP = K.UNKNOWN_STOP  # ends the ray without a hit (OctoMap castRay, ignoreUnknown=false)


@dataclass(frozen=True)
class RayHits:
    """Per-ray results, N rows each.

    ``hit``: a first occupied voxel was found within range; ``voxel``: its local index;
    ``centre``: its metric centre (OctoMap's convention); ``entry``: where the ray enters it (the
    ray's origin if it starts inside); ``distance``: metres from the origin to ``entry``;
    ``steps``: voxels traversed by the DDA. Rows without a hit hold NaN in the metric fields.
    """

    hit: NDArray[np.bool_]
    voxel: NDArray[np.int64]
    centre: NDArray[np.float64]
    entry: NDArray[np.float64]
    distance: NDArray[np.float64]
    steps: NDArray[np.int64]


def _prepare(origins: ArrayLike, directions: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    o = np.ascontiguousarray(np.asarray(origins, dtype=np.float64))
    d = np.ascontiguousarray(np.asarray(directions, dtype=np.float64))
    if o.ndim == 1 and o.shape == (3,):
        o = o[None, :]
    if d.ndim == 1 and d.shape == (3,):
        d = d[None, :]
    if o.ndim != 2 or o.shape[1] != 3:
        msg = f"origins must have shape (N, 3), got {o.shape}"
        raise VoxelError(msg)
    if d.ndim != 2 or d.shape[1] != 3:
        msg = f"directions must have shape (N, 3), got {d.shape}"
        raise VoxelError(msg)
    if len(o) == 1 and len(d) > 1:
        o = np.ascontiguousarray(np.broadcast_to(o, d.shape))
    if o.shape != d.shape:
        msg = f"origins {o.shape} and directions {d.shape} must have the same number of rays"
        raise VoxelError(msg)
    if not (np.all(np.isfinite(o)) and np.all(np.isfinite(d))):
        msg = "origins and directions must be finite"
        raise VoxelError(msg)
    norm = np.linalg.norm(d, axis=1)
    if np.any(norm == 0):
        msg = f"directions must be non-zero (row {int(np.argmax(norm == 0))} is zero)"
        raise VoxelError(msg)
    return o, d / norm[:, None]


def _finish(
    grid: VoxelGrid,
    o: NDArray[np.float64],
    d: NDArray[np.float64],
    voxel: NDArray[np.int64],
    t: NDArray[np.float64],
    hit: NDArray[np.bool_],
    steps: NDArray[np.int64],
) -> RayHits:
    dist = t * grid.resolution
    centre = grid.centres(voxel)
    entry = o + d * dist[:, None]
    centre[~hit] = np.nan
    entry[~hit] = np.nan
    dist = np.where(hit, dist, np.nan)
    return RayHits(hit=hit, voxel=voxel, centre=centre, entry=entry, distance=dist, steps=steps)


def _limit(grid: VoxelGrid, max_range: float) -> float:
    if not np.isfinite(max_range):
        msg = f"max_range must be finite (use <= 0 for no limit), got {max_range!r}"
        raise VoxelError(msg)
    return float(max_range) / grid.resolution if max_range > 0 else np.inf


def _run(
    grid: VoxelGrid,
    origins: ArrayLike,
    directions: ArrayLike,
    kernel: Callable[[NDArray[np.float64], NDArray[np.float64], tuple[NDArray[Any], ...]], None],
) -> RayHits:
    """Validate rays, convert them to grid units, let ``kernel(p, d, outputs)`` fill the outputs."""
    o, d = _prepare(origins, directions)
    n = len(o)
    p = np.ascontiguousarray((o - grid.lower) / grid.resolution)
    voxel = np.zeros((n, 3), dtype=np.int64)
    t = np.zeros(n, dtype=np.float64)
    hit = np.zeros(n, dtype=np.bool_)
    steps = np.zeros(n, dtype=np.int64)
    if n:
        kernel(p, d, (voxel, t, hit, steps))
    return _finish(grid, o, d, voxel, t, hit, steps)


def cast_rays(
    grid: VoxelGrid,
    origins: ArrayLike,
    directions: ArrayLike,
    max_range: float = -1.0,
    *,
    unknown: Unknown = Unknown.FREE,
) -> RayHits:
    """Cast rays from metric ``origins`` (N, 3) along ``directions`` (N, 3, any length) through
    ``grid``; the first occupied voxel each meets within ``max_range`` metres (<= 0: unlimited)."""
    limit = _limit(grid, max_range)
    blocks = grid.blocks.reshape(-1)

    def kernel(p: NDArray[np.float64], d: NDArray[np.float64], out: tuple[NDArray[Any], ...]) -> None:
        K.raycast_sparse(
            grid.index, blocks, grid.shift, grid.shape, p, d, limit, unknown.value, grid.params.threshold_q, *out
        )

    return _run(grid, origins, directions, kernel)


def cast_rays_dense(
    grid: VoxelGrid,
    state: NDArray[np.uint8],
    origins: ArrayLike,
    directions: ArrayLike,
    max_range: float = -1.0,
    *,
    unknown: Unknown = Unknown.FREE,
) -> RayHits:
    """As :func:`cast_rays` over ``state = grid.to_dense_state()`` (a dense uint8 grid, voxel by voxel)."""
    if state.shape != tuple(int(x) for x in grid.shape) or state.dtype != np.uint8:
        msg = f"state must be a uint8 array of shape {grid.shape.tolist()}, got {state.dtype} {state.shape}"
        raise VoxelError(msg)
    limit = _limit(grid, max_range)
    flat = state.ravel()

    def kernel(p: NDArray[np.float64], d: NDArray[np.float64], out: tuple[NDArray[Any], ...]) -> None:
        K.raycast_dense(flat, grid.shape, p, d, limit, unknown.value, *out)

    return _run(grid, origins, directions, kernel)


def raycast(
    grid: VoxelGrid,
    origins: ArrayLike,
    directions: ArrayLike,
    max_range: float = -1.0,
    *,
    unknown: Unknown = Unknown.FREE,
    entry: bool = False,
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """DESIGN.md's raycast: ``(points (N, 3), hit (N,))``.

    ``points`` are the centres of the first occupied voxels (OctoMap's ``castRay``), or with
    ``entry=True`` the exact points where the rays enter them; NaN where ``hit`` is False.
    """
    res = cast_rays(grid, origins, directions, max_range, unknown=unknown)
    return (res.entry if entry else res.centre), res.hit


def clip_segments(
    grid: VoxelGrid,
    origins: NDArray[np.float64],
    directions: NDArray[np.float64],
    lengths: NDArray[np.float64],
) -> NDArray[np.int64]:
    """Local voxels (M, 3) crossed by segments origin + t * direction, t in [0, length] metres,
    clipped to the grid box, excluding each segment's end voxel."""
    if len(origins) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    p = (origins - grid.lower) / grid.resolution
    L = lengths / grid.resolution
    shape = grid.shape.astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = np.where(directions != 0, (0.0 - p) / directions, -np.inf)
        tb = np.where(directions != 0, (shape - p) / directions, np.inf)
    inside_par = (directions != 0) | ((p >= 0) & (p < shape))
    t0 = np.maximum(np.max(np.minimum(ta, tb), axis=1), 0.0)
    t1 = np.minimum(np.min(np.maximum(ta, tb), axis=1), L)
    keep = np.all(inside_par, axis=1) & (t0 < t1)
    p, d, t0, t1, Lk = p[keep], directions[keep], t0[keep], t1[keep], L[keep]
    if len(p) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    start = p + d * t0[:, None]
    hi = grid.shape - 1
    sv = np.clip(np.floor(start).astype(np.int64), 0, hi)
    ev_raw = np.floor(p + d * Lk[:, None]).astype(np.int64)
    ends_inside = t1 >= Lk
    # Segments leaving the box keep every voxel up to the boundary: the end voxel is then outside.
    end_exit = np.clip(np.floor(p + d * t1[:, None]).astype(np.int64), 0, hi)
    ev = np.where(ends_inside[:, None], ev_raw, end_exit)
    budget = np.abs(ev - sv).sum(axis=1) + np.where(ends_inside, 0, 1)
    offsets = np.zeros(len(p) + 1, dtype=np.int64)
    np.cumsum(budget, out=offsets[1:])
    out = np.zeros((int(offsets[-1]), 3), dtype=np.int64)
    limits = np.where(ends_inside, Lk, t1)
    stop = np.where(ends_inside[:, None], ev, -1)
    counts = K.trace_segments(
        np.ascontiguousarray(p), np.ascontiguousarray(d), limits, sv, np.ascontiguousarray(stop), offsets, out
    )
    mask = np.arange(int(offsets[-1])) - np.repeat(offsets[:-1], budget) < np.repeat(counts, budget)
    return np.asarray(out[mask], dtype=np.int64)
