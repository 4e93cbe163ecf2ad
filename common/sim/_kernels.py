"""numba kernels of the renderer: camera rays against a heightfield (independent of the voxel grid).

Ray marching in fixed steps between the heightfield's top and bottom planes, then bisection: the
simulator must not share code with the projector's voxel raycaster, so that an error in one cannot
cancel in the other.
"""

from __future__ import annotations

from numba import njit, prange


@njit(cache=True, nogil=True, inline="always")
def _height(heights, x0, y0, cell, x, y):  # type: ignore[no-untyped-def]
    ny, nx = heights.shape
    fx = min(max((x - x0) / cell, 0.0), nx - 1.0)
    fy = min(max((y - y0) / cell, 0.0), ny - 1.0)
    i0 = min(int(fx), nx - 2)
    j0 = min(int(fy), ny - 2)
    ax = fx - i0
    ay = fy - j0
    h00 = heights[j0, i0]
    h10 = heights[j0, i0 + 1]
    h01 = heights[j0 + 1, i0]
    h11 = heights[j0 + 1, i0 + 1]
    return (1 - ay) * ((1 - ax) * h00 + ax * h10) + ay * ((1 - ax) * h01 + ax * h11)


@njit(cache=True, nogil=True, inline="always")
def _above(heights, x0, y0, cell, origin, dx, dy, dz, t):  # type: ignore[no-untyped-def]
    """How far the ray point at parameter t lies above the terrain (m)."""
    return origin[2] + t * dz - _height(heights, x0, y0, cell, origin[0] + t * dx, origin[1] + t * dy)


@njit(cache=True, nogil=True, parallel=True)
def march_heightfield(  # type: ignore[no-untyped-def]
    origin, dirs, heights, x0, y0, cell, z_lo, z_hi, step, out_xyz, out_hit
):
    """First intersection of rays origin + t dirs[n] with the bilinear heightfield.

    heights[j, i] at (x0 + i cell, y0 + j cell); z_lo/z_hi bound the terrain; ``step`` (m) is the
    marching step along the ray before 10 bisection steps and a final secant step.
    Fills out_xyz (N, 3) and out_hit (N,).
    """
    for r in prange(dirs.shape[0]):
        dx, dy, dz = dirs[r, 0], dirs[r, 1], dirs[r, 2]
        out_hit[r] = False
        if dz >= -1e-9:
            continue
        t_prev = max((z_hi - origin[2]) / dz, 0.0)
        t1 = (z_lo - origin[2]) / dz
        f_prev = _above(heights, x0, y0, cell, origin, dx, dy, dz, t_prev)
        t_hit = t_prev if f_prev <= 0.0 else -1.0  # the ray starts below the surface
        t = t_prev
        while t_hit < 0.0 and t < t1:
            t = min(t + step, t1)
            f = _above(heights, x0, y0, cell, origin, dx, dy, dz, t)
            if f <= 0.0:
                a, b, fa, fb = t_prev, t, f_prev, f
                for _ in range(10):
                    m = 0.5 * (a + b)
                    fm = _above(heights, x0, y0, cell, origin, dx, dy, dz, m)
                    if fm > 0.0:
                        a, fa = m, fm
                    else:
                        b, fb = m, fm
                t_hit = a + (b - a) * fa / (fa - fb) if fa != fb else 0.5 * (a + b)  # secant on the last bracket
            t_prev = t
            f_prev = f
        if t_hit >= 0.0:
            out_hit[r] = True
            out_xyz[r, 0] = origin[0] + t_hit * dx
            out_xyz[r, 1] = origin[1] + t_hit * dy
            out_xyz[r, 2] = origin[2] + t_hit * dz
