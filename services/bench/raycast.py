"""`semmap bench raycast`: our DDA raycaster vs a dense grid vs OctoMap's castRay, same rays, one run.

Terrains: a flat 400 m x 400 m ground and a hilly one (smooth random heightmap, ~40 m relief), both
at 0.5 m, the grid box reaching 110 m up so rays start inside it; and the flat one with all the air
above it observed free (no empty block to skip: the voxel-by-voxel cost of the sparse kernel).
Rays: from 100 m above the ground datum, 0-60 degrees off nadir, uniform azimuth, origins over the
central 300 m x 300 m.
"""

from __future__ import annotations

import contextlib
import os
import platform
import time
from collections.abc import Iterator
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from common.voxels import VoxelGrid, cast_rays, cast_rays_dense, heightmap_ground

from .timing import best_time

F64 = NDArray[np.float64]
RES = 0.5
HALF = 200.0
ALTITUDE = 100.0
MAX_RANGE = 400.0


def hilly_heights(seed: int = 0, n: int = 81, cell: float = 5.0) -> F64:
    """A smooth random heightmap (m) on an n x n lattice of ``cell`` metres centred on the origin."""
    rng = np.random.default_rng(seed)
    x = (np.arange(n) - (n - 1) / 2) * cell
    X, Y = np.meshgrid(x, x)
    h = np.zeros_like(X)
    for _ in range(12):
        cx, cy = rng.uniform(-HALF, HALF, 2)
        s = rng.uniform(30, 90)
        h += rng.uniform(-15, 25) * np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * s * s))
    return np.asarray(h, dtype=np.float64)


def make_terrain(name: str) -> VoxelGrid:
    if name == "flat":
        return VoxelGrid.flat(0.0, (-HALF, HALF), (-HALF, HALF), RES, z_top=ALTITUDE + 10)
    if name == "flat_known_free":
        # every voxel above the ground observed free (as after carving): no empty block to skip, so
        # this measures the voxel-by-voxel DDA of the sparse kernel
        g = VoxelGrid.flat(0.0, (-HALF, HALF), (-HALF, HALF), RES, z_top=ALTITUDE + 10)
        g.fill_unknown(g.params.min_q)
        return g
    n, cell = 81, 5.0
    return heightmap_ground(hilly_heights(), (-(n - 1) / 2 * cell,) * 2, cell, RES, z_top=ALTITUDE + 10)


def make_rays(n: int, seed: int = 1) -> tuple[F64, F64]:
    rng = np.random.default_rng(seed)
    o = np.column_stack([rng.uniform(-150, 150, (n, 2)), np.full(n, ALTITUDE)])
    off = np.radians(rng.uniform(0, 60, n))
    az = rng.uniform(0, 2 * np.pi, n)
    d = np.column_stack([np.sin(off) * np.cos(az), np.sin(off) * np.sin(az), -np.cos(off)])
    return o, d


@contextlib.contextmanager
def _quiet_stderr() -> Iterator[None]:
    """OctoMap's C++ warnings go straight to fd 2; silence them for the timed loop."""
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(devnull)
        os.close(saved)


def _octomap(grid: VoxelGrid, o: F64, d: F64) -> dict[str, Any] | None:
    try:
        import pyoctomap
    except ImportError:
        return None
    tree = pyoctomap.OcTree(grid.resolution)
    centres = grid.occupied_centres()
    tree.updateNodes(centres, True)
    end = np.zeros(3)
    hits = np.zeros(len(o), dtype=bool)
    pts = np.full((len(o), 3), np.nan)
    with _quiet_stderr():
        t0 = time.perf_counter()
        for i in range(len(o)):
            if tree.castRay(o[i], d[i], end, True, MAX_RANGE):
                hits[i] = True
                pts[i] = end
        dt = time.perf_counter() - t0
    return {"time": dt, "hit": hits, "points": pts, "bytes": int(tree.memoryUsage())}


def bench_terrain(name: str, n_rays: int, n_octomap: int, repeat: int = 3) -> dict[str, Any]:
    grid = make_terrain(name)
    grid.compact()
    state = grid.to_dense_state()
    o, d = make_rays(n_rays)
    threads = numba.get_num_threads()
    cast_rays(grid, o[:10], d[:10], MAX_RANGE)  # compile / load the cached kernels
    cast_rays_dense(grid, state, o[:10], d[:10], MAX_RANGE)

    numba.set_num_threads(threads)
    t_sparse = best_time(lambda: cast_rays(grid, o, d, MAX_RANGE), repeat)
    t_dense = best_time(lambda: cast_rays_dense(grid, state, o, d, MAX_RANGE), repeat)
    numba.set_num_threads(1)
    t_sparse_1 = best_time(lambda: cast_rays(grid, o, d, MAX_RANGE), repeat)
    t_dense_1 = best_time(lambda: cast_rays_dense(grid, state, o, d, MAX_RANGE), repeat)
    numba.set_num_threads(threads)

    ours = cast_rays(grid, o, d, MAX_RANGE)
    dense = cast_rays_dense(grid, state, o, d, MAX_RANGE)
    dense_steps = int(dense.steps.sum())
    out: dict[str, Any] = {
        "name": f"raycast_{name}",
        "terrain": name,
        "resolution_m": RES,
        "rays": n_rays,
        "threads": threads,
        "hit_fraction": float(ours.hit.mean()),
        "ours_rays_per_s": n_rays / t_sparse,
        "ours_rays_per_s_1thread": n_rays / t_sparse_1,
        "dense_rays_per_s": n_rays / t_dense,
        "dense_rays_per_s_1thread": n_rays / t_dense_1,
        "voxel_steps_per_ray": dense_steps / n_rays,
        "dense_voxel_steps_per_s_per_core": dense_steps / t_dense_1,
        "sparse_equiv_voxel_steps_per_s_per_core": float(ours.steps.sum()) / t_sparse_1,
        "sparse_vs_dense_time_ratio": t_sparse / t_dense,
        "sparse_dense_identical": bool(
            np.array_equal(ours.hit, dense.hit) and np.array_equal(ours.voxel[ours.hit], dense.voxel[dense.hit])
        ),
        "sparse_bytes": grid.nbytes,
        "dense_uint8_bytes": grid.dense_nbytes,
        "sparse_vs_dense_memory_ratio": grid.nbytes / grid.dense_nbytes,
        "occupied_voxels": grid.n_occupied,
        "bytes_per_occupied_voxel": grid.bytes_per_occupied(),
    }
    om = _octomap(grid, o[:n_octomap], d[:n_octomap])
    if om is not None:
        m = n_octomap
        same_hit = ours.hit[:m] == om["hit"]
        both = ours.hit[:m] & om["hit"]
        same_pt = np.zeros(m, dtype=bool)
        same_pt[both] = np.all(np.abs(ours.centre[:m][both] - om["points"][both]) < 1e-6, axis=1)
        identical = same_hit & (same_pt | ~ours.hit[:m])
        out.update(
            {
                "octomap_rays": m,
                "octomap_rays_per_s": m / om["time"],
                "speedup_vs_octomap": (n_rays / t_sparse) / (m / om["time"]),
                "speedup_vs_octomap_1thread": (n_rays / t_sparse_1) / (m / om["time"]),
                "identical_hit_fraction": float(identical.mean()),
                "octomap_bytes": om["bytes"],
            }
        )
    return out


def run(n_rays: int = 200_000, n_octomap: int = 20_000) -> list[dict[str, Any]]:
    machine = f"{platform.machine()} {os.cpu_count()} cpus, numba {numba.__version__}"
    results = []
    for name in ("flat", "hilly", "flat_known_free"):
        r = bench_terrain(name, n_rays, n_octomap)
        r["machine"] = machine
        results.append(r)
    return results
