"""numba kernels of the voxel grid: DDA ray casting, segment tracing, OctoMap tree parsing.

Only ``@njit`` code lives here. The Python API in ``grid.py``/``raycast.py``/``io.py`` validates
inputs, allocates outputs and documents shapes; kernels fill caller-allocated arrays in one batched
call. Coordinates inside a kernel are *grid units*: ``p = (p_metric - lower) / resolution``, so voxel
``(i, j, k)`` is the unit cube ``[i, i+1) x [j, j+1) x [k, k+1)``.

Voxel values (int8): quantised log-odds (``LOGODDS_SCALE`` steps per nat), with ``UNKNOWN`` (-128)
for voxels never observed. A voxel is occupied when its value is >= the quantised threshold.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

UNKNOWN = -128

# What a ray does on reaching an unknown voxel.
UNKNOWN_FREE = 0  # pass through (unknown treated as free; empty blocks are skipped whole)
UNKNOWN_OCCUPIED = 1  # stop there with a hit
UNKNOWN_STOP = 2  # stop there with no hit (OctoMap's castRay with ignoreUnknown=false)

# Dense state grid codes (the benchmark's dense uint8 baseline).
DENSE_UNKNOWN = 0
DENSE_FREE = 1
DENSE_OCCUPIED = 2

_INF = np.inf


@njit(cache=True, nogil=True, inline="always")
def _clip_to_box(p, d, shape):  # type: ignore[no-untyped-def]
    """Ray p + t d against the box [0, shape): (t_enter, t_exit); t_enter > t_exit if it misses."""
    t0 = 0.0
    t1 = _INF
    for a in range(3):
        if d[a] == 0.0:
            if p[a] < 0.0 or p[a] >= shape[a]:
                return 1.0, 0.0
        else:
            ta = (0.0 - p[a]) / d[a]
            tb = (shape[a] - p[a]) / d[a]
            if ta > tb:
                ta, tb = tb, ta
            t0 = max(t0, ta)
            t1 = min(t1, tb)
    return t0, t1


@njit(cache=True, nogil=True, inline="always")
def _axis_setup(p, d, t0, n):  # type: ignore[no-untyped-def]
    """DDA state on one axis for the voxel entered at parameter t0: (index, step, t_max, t_delta)."""
    i = int(np.floor(p + t0 * d))
    i = min(max(i, 0), n - 1)
    if d > 0.0:
        return i, 1, (i + 1 - p) / d, 1.0 / d
    if d < 0.0:
        return i, -1, (i - p) / d, -1.0 / d
    return i, 0, _INF, _INF


@njit(cache=True, nogil=True, inline="always")
def _block_exit(i, st, tm, td, bmask):  # type: ignore[no-untyped-def]
    """Parameter at which the ray leaves the current block on one axis."""
    if st > 0:
        return tm + (bmask - (i & bmask)) * td
    if st < 0:
        return tm + (i & bmask) * td
    return _INF


@njit(cache=True, nogil=True, inline="always")
def _advance_to(i, st, tm, td, t):  # type: ignore[no-untyped-def]
    """Step one axis over every boundary crossed before parameter t: (index, t_max, steps)."""
    if not tm < t:
        return i, tm, 0
    k = int((t - tm) / td) + 1
    tm2 = tm + k * td
    while k > 0 and tm2 - td >= t:
        k -= 1
        tm2 -= td
    while tm2 < t:
        k += 1
        tm2 += td
    return i + st * k, tm2, k


@njit(cache=True, nogil=True)
def _cast_sparse_one(index, blocks, shift, shape, p, d, t_limit, unknown_mode, thr):  # type: ignore[no-untyped-def]
    """One ray through the block grid: (hit, t_entry, ix, iy, iz, steps)."""
    t0, t1 = _clip_to_box(p, d, shape)
    if t0 > t1 or t0 > t_limit:
        return False, 0.0, 0, 0, 0, 0
    nx, ny, nz = shape[0], shape[1], shape[2]
    ix, sx, tmx, tdx = _axis_setup(p[0], d[0], t0, nx)
    iy, sy, tmy, tdy = _axis_setup(p[1], d[1], t0, ny)
    iz, sz, tmz, tdz = _axis_setup(p[2], d[2], t0, nz)
    bmask = (1 << shift) - 1
    t_cur = t0
    steps = 0
    while True:
        slot = index[ix >> shift, iy >> shift, iz >> shift]
        if slot < 0:
            if unknown_mode == UNKNOWN_OCCUPIED:
                return True, t_cur, ix, iy, iz, steps
            if unknown_mode == UNKNOWN_STOP:
                return False, t_cur, ix, iy, iz, steps
            # Skip the empty block whole: leave it on the axis that reaches its boundary first.
            bx = _block_exit(ix, sx, tmx, tdx, bmask)
            by = _block_exit(iy, sy, tmy, tdy, bmask)
            bz = _block_exit(iz, sz, tmz, tdz, bmask)
            if bx < by:
                m, best = (0, bx) if bx < bz else (2, bz)
            else:
                m, best = (1, by) if by < bz else (2, bz)
            if best > t_limit:
                return False, t_cur, ix, iy, iz, steps
            if m == 0:
                k = (bmask - (ix & bmask)) + 1 if sx > 0 else (ix & bmask) + 1
                ix += sx * k
                tmx = best + tdx
                iy, tmy, ky = _advance_to(iy, sy, tmy, tdy, best)
                iz, tmz, kz = _advance_to(iz, sz, tmz, tdz, best)
                steps += k + ky + kz
                if ix < 0 or ix >= nx:
                    return False, best, ix, iy, iz, steps
            elif m == 1:
                k = (bmask - (iy & bmask)) + 1 if sy > 0 else (iy & bmask) + 1
                iy += sy * k
                tmy = best + tdy
                ix, tmx, kx = _advance_to(ix, sx, tmx, tdx, best)
                iz, tmz, kz = _advance_to(iz, sz, tmz, tdz, best)
                steps += k + kx + kz
                if iy < 0 or iy >= ny:
                    return False, best, ix, iy, iz, steps
            else:
                k = (bmask - (iz & bmask)) + 1 if sz > 0 else (iz & bmask) + 1
                iz += sz * k
                tmz = best + tdz
                ix, tmx, kx = _advance_to(ix, sx, tmx, tdx, best)
                iy, tmy, ky = _advance_to(iy, sy, tmy, tdy, best)
                steps += k + kx + ky
                if iz < 0 or iz >= nz:
                    return False, best, ix, iy, iz, steps
            t_cur = best
            continue
        # Inside an allocated block: step voxel by voxel on the flat block array until the ray
        # leaves the block (then the outer loop looks the next block up).
        b = bmask + 1
        jx, jy = sx * b * b, sy * b
        off = slot * b * b * b + ((ix & bmask) * b + (iy & bmask)) * b + (iz & bmask)
        while True:
            v = blocks[off]
            if v == UNKNOWN:
                if unknown_mode == UNKNOWN_OCCUPIED:
                    return True, t_cur, ix, iy, iz, steps
                if unknown_mode == UNKNOWN_STOP:
                    return False, t_cur, ix, iy, iz, steps
            elif v >= thr:
                return True, t_cur, ix, iy, iz, steps
            steps += 1
            if tmx < tmy:
                a = 0 if tmx < tmz else 2
            else:
                a = 1 if tmy < tmz else 2
            if a == 0:
                t_cur = tmx
                ix += sx
                tmx += tdx
                if t_cur > t_limit or ix < 0 or ix >= nx:
                    return False, t_cur, ix, iy, iz, steps
                if (ix & bmask) == (0 if sx > 0 else bmask):
                    break
                off += jx
            elif a == 1:
                t_cur = tmy
                iy += sy
                tmy += tdy
                if t_cur > t_limit or iy < 0 or iy >= ny:
                    return False, t_cur, ix, iy, iz, steps
                if (iy & bmask) == (0 if sy > 0 else bmask):
                    break
                off += jy
            else:
                t_cur = tmz
                iz += sz
                tmz += tdz
                if t_cur > t_limit or iz < 0 or iz >= nz:
                    return False, t_cur, ix, iy, iz, steps
                if (iz & bmask) == (0 if sz > 0 else bmask):
                    break
                off += sz


@njit(cache=True, nogil=True)
def _cast_dense_one(state, shape, p, d, t_limit, unknown_mode):  # type: ignore[no-untyped-def]
    """One ray through a dense uint8 state grid (raveled, C order), voxel by voxel:
    (hit, t_entry, ix, iy, iz, steps)."""
    t0, t1 = _clip_to_box(p, d, shape)
    if t0 > t1 or t0 > t_limit:
        return False, 0.0, 0, 0, 0, 0
    nx, ny, nz = shape[0], shape[1], shape[2]
    ix, sx, tmx, tdx = _axis_setup(p[0], d[0], t0, nx)
    iy, sy, tmy, tdy = _axis_setup(p[1], d[1], t0, ny)
    iz, sz, tmz, tdz = _axis_setup(p[2], d[2], t0, nz)
    jx, jy, jz = sx * ny * nz, sy * nz, sz  # steps of the flat index
    flat = (ix * ny + iy) * nz + iz
    t_cur = t0
    steps = 0
    while True:
        s = state[flat]
        if s == DENSE_OCCUPIED:
            return True, t_cur, ix, iy, iz, steps
        if s == DENSE_UNKNOWN:
            if unknown_mode == UNKNOWN_OCCUPIED:
                return True, t_cur, ix, iy, iz, steps
            if unknown_mode == UNKNOWN_STOP:
                return False, t_cur, ix, iy, iz, steps
        steps += 1
        if tmx < tmy:
            a = 0 if tmx < tmz else 2
        else:
            a = 1 if tmy < tmz else 2
        if a == 0:
            t_cur = tmx
            ix += sx
            tmx += tdx
            flat += jx
            if t_cur > t_limit or ix < 0 or ix >= nx:
                return False, t_cur, ix, iy, iz, steps
        elif a == 1:
            t_cur = tmy
            iy += sy
            tmy += tdy
            flat += jy
            if t_cur > t_limit or iy < 0 or iy >= ny:
                return False, t_cur, ix, iy, iz, steps
        else:
            t_cur = tmz
            iz += sz
            tmz += tdz
            flat += jz
            if t_cur > t_limit or iz < 0 or iz >= nz:
                return False, t_cur, ix, iy, iz, steps


@njit(cache=True, nogil=True, inline="always")
def _store_ray(r, ray, out_voxel, out_t, out_hit, out_steps):  # type: ignore[no-untyped-def]
    """Write ray ``r``'s ``(hit, t_entry, ix, iy, iz, steps)`` into the caller's outputs."""
    hit, t, ix, iy, iz, steps = ray
    out_hit[r] = hit
    out_t[r] = t
    out_steps[r] = steps
    out_voxel[r, 0] = ix
    out_voxel[r, 1] = iy
    out_voxel[r, 2] = iz


@njit(cache=True, nogil=True, parallel=True)
def raycast_sparse(  # type: ignore[no-untyped-def]
    index, blocks, shift, shape, p, d, t_limit, unknown_mode, thr, out_voxel, out_t, out_hit, out_steps
):
    """Cast rays p[n] + t d[n] (grid units, d unit length) through a block grid.

    index (nbx, nby, nbz) int32: block slot or -1; blocks: the (nslots, B, B, B) int8 block array
    raveled (C order); shift = log2(B);
    shape (3,) int64 voxels; t_limit: the largest entry parameter that counts (grid units).
    Fills out_voxel (N, 3) int64, out_t (N,) entry parameter, out_hit (N,) bool, out_steps (N,) int64.
    """
    for r in prange(p.shape[0]):
        ray = _cast_sparse_one(index, blocks, shift, shape, p[r], d[r], t_limit, unknown_mode, thr)
        _store_ray(r, ray, out_voxel, out_t, out_hit, out_steps)


@njit(cache=True, nogil=True, parallel=True)
def raycast_dense(state, shape, p, d, t_limit, unknown_mode, out_voxel, out_t, out_hit, out_steps):  # type: ignore[no-untyped-def]
    """As :func:`raycast_sparse` over a dense uint8 state grid (DENSE_* codes), raveled in C order."""
    for r in prange(p.shape[0]):
        ray = _cast_dense_one(state, shape, p[r], d[r], t_limit, unknown_mode)
        _store_ray(r, ray, out_voxel, out_t, out_hit, out_steps)


@njit(cache=True, nogil=True, inline="always")
def _next_axis(tmax):  # type: ignore[no-untyped-def]
    """The axis whose boundary the ray crosses next, with OctoMap's tie-breaking."""
    if tmax[0] < tmax[1]:
        return 0 if tmax[0] < tmax[2] else 2
    return 1 if tmax[1] < tmax[2] else 2


@njit(cache=True, nogil=True)
def trace_segments(p, d, lengths, start_voxel, end_voxel, offsets, out_keys):  # type: ignore[no-untyped-def]
    """Voxels crossed by segments p + t d, t in [0, length] (grid units), end voxel excluded.

    start_voxel/end_voxel (N, 3) int64 are the voxels of the segment ends; offsets (N+1,) int64 the
    prefix sum of the Manhattan distances between them (an upper bound of the voxels crossed).
    Fills out_keys[offsets[n]:offsets[n+1]] and returns the count written per segment (N,).
    """
    n = p.shape[0]
    counts = np.zeros(n, np.int64)
    ix = np.empty(3, np.int64)
    step = np.empty(3, np.int64)
    tmax = np.empty(3, np.float64)
    tdelta = np.empty(3, np.float64)
    for r in range(n):
        budget = offsets[r + 1] - offsets[r]
        for a in range(3):
            ix[a] = start_voxel[r, a]
            if d[r, a] > 0.0:
                step[a] = 1
                tdelta[a] = 1.0 / d[r, a]
                tmax[a] = (ix[a] + 1 - p[r, a]) / d[r, a]
            elif d[r, a] < 0.0:
                step[a] = -1
                tdelta[a] = -1.0 / d[r, a]
                tmax[a] = (ix[a] - p[r, a]) / d[r, a]
            else:
                step[a] = 0
                tdelta[a] = _INF
                tmax[a] = _INF
        c = 0
        base = offsets[r]
        while c < budget:
            if ix[0] == end_voxel[r, 0] and ix[1] == end_voxel[r, 1] and ix[2] == end_voxel[r, 2]:
                break
            for a in range(3):
                out_keys[base + c, a] = ix[a]
            c += 1
            a = _next_axis(tmax)
            if tmax[a] > lengths[r]:
                break
            ix[a] += step[a]
            tmax[a] += tdelta[a]
        counts[r] = c
    return counts


@njit(cache=True, nogil=True)
def parse_bt_tree(data, out_code, out_depth, out_occ):  # type: ignore[no-untyped-def]
    """Walk an OctoMap binary tree stream (depth first, 2 bytes per node with children).

    Fills the leaves: out_code (Morton code of the leaf at its depth), out_depth (1..16),
    out_occ (True = occupied). Returns (n_leaves, n_nodes, bytes_used); bytes_used = -1 if the data
    ended before the tree did, -2 if the tree is deeper than 16 levels.
    """
    stack_code = np.empty(16 * 8 + 8, np.uint64)
    stack_depth = np.empty(16 * 8 + 8, np.int64)
    sp = 0
    stack_code[0] = 0
    stack_depth[0] = 0
    sp = 1
    pos = 0
    n_leaves = 0
    n_nodes = 1
    n = data.shape[0]
    while sp > 0:
        sp -= 1
        code = stack_code[sp]
        depth = stack_depth[sp]
        if pos + 2 > n:
            return n_leaves, n_nodes, -1
        b0 = np.uint64(data[pos])
        b1 = np.uint64(data[pos + 1])
        pos += 2
        bits = b0 | (b1 << np.uint64(8))
        # Push inner children in reverse so that child 0 is read next, as the stream is ordered.
        for i in range(7, -1, -1):
            v = (bits >> np.uint64(2 * i)) & np.uint64(3)
            if v == 0:
                continue
            child = (code << np.uint64(3)) | np.uint64(i)
            n_nodes += 1
            if v == 3:
                if depth + 1 >= 16:
                    return n_leaves, n_nodes, -2
                stack_code[sp] = child
                stack_depth[sp] = depth + 1
                sp += 1
            else:
                out_code[n_leaves] = child
                out_depth[n_leaves] = depth + 1
                out_occ[n_leaves] = v == 2
                n_leaves += 1
    return n_leaves, n_nodes, pos
