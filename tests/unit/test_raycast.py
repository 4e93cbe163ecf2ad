"""The DDA raycaster against hand-computed geometry and a brute-force slab-test reference."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.voxels import Unknown, VoxelError, VoxelGrid, cast_rays, cast_rays_dense, raycast


def _grid(occupied: list[tuple[int, int, int]], shape=(10, 10, 10), res=1.0, key_lower=(0, 0, 0), block=4) -> VoxelGrid:
    g = VoxelGrid(res, key_lower, shape, block=block)
    g.set_values(np.array(occupied, dtype=np.int64).reshape(-1, 3), g.params.max_q)
    return g


def reference_cast(grid: VoxelGrid, origin: np.ndarray, direction: np.ndarray, max_range: float):
    """Slow reference: slab-test every occupied voxel; the smallest entry distance wins.

    Returns (hit, t_entry, candidate voxels within 1e-9 of that entry)."""
    d = direction / np.linalg.norm(direction)
    vox = grid.occupied_voxels()
    if len(vox) == 0:
        return False, np.nan, vox
    lo = grid.centres(vox) - grid.resolution / 2
    hi = lo + grid.resolution
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - origin) / d
        t2 = (hi - origin) / d
    par = d == 0
    tmin = np.where(par, np.where((origin >= lo) & (origin < hi), -np.inf, np.inf), np.minimum(t1, t2))
    tmax = np.where(par, np.where((origin >= lo) & (origin < hi), np.inf, -np.inf), np.maximum(t1, t2))
    t_in = np.max(tmin, axis=1)
    t_out = np.min(tmax, axis=1)
    ok = (t_out > np.maximum(t_in, 0.0)) & (np.maximum(t_in, 0) <= (max_range if max_range > 0 else np.inf))
    if not np.any(ok):
        return False, np.nan, vox[:0]
    t_in = np.maximum(t_in, 0.0)
    best = t_in[ok].min()
    cands = vox[ok & (t_in <= best + 1e-9)]
    return True, best, cands


def test_axis_aligned_rays_all_six_directions() -> None:
    g = _grid([(5, 5, 0), (5, 5, 9), (0, 5, 5), (9, 5, 5), (5, 0, 5), (5, 9, 5)])
    origin = np.array([5.5, 5.5, 5.5])
    dirs = np.array([[0, 0, -1], [0, 0, 1], [-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0]], dtype=float)
    res = cast_rays(g, np.tile(origin, (6, 1)), dirs)
    assert res.hit.all()
    np.testing.assert_array_equal(res.voxel, [[5, 5, 0], [5, 5, 9], [0, 5, 5], [9, 5, 5], [5, 0, 5], [5, 9, 5]])
    np.testing.assert_allclose(res.centre[0], [5.5, 5.5, 0.5])
    np.testing.assert_allclose(res.entry[0], [5.5, 5.5, 1.0])  # enters through the top face
    np.testing.assert_allclose(res.distance, [4.5, 3.5, 4.5, 3.5, 4.5, 3.5])


def test_diagonal_ray_hand_computed() -> None:
    g = _grid([(7, 7, 7)])
    o = np.array([[0.25, 0.25, 0.25]])
    res = cast_rays(g, o, [[1.0, 1.0, 1.0]])
    assert res.hit[0]
    np.testing.assert_array_equal(res.voxel[0], [7, 7, 7])
    np.testing.assert_allclose(res.entry[0], [7.0, 7.0, 7.0])
    assert res.distance[0] == pytest.approx(np.sqrt(3) * 6.75)
    # A 2-D diagonal in the plane z = 3.5 through voxel corners passes voxels (k, k).
    g2 = _grid([(6, 6, 3)])
    r2 = cast_rays(g2, [[0.5, 0.5, 3.5]], [[1.0, 1.0, 0.0]])
    assert r2.hit[0] and r2.voxel[0].tolist() == [6, 6, 3]


def test_grazing_ray_on_a_voxel_boundary_belongs_to_the_upper_voxel() -> None:
    # The ray runs along the plane x = 2.0 between voxel columns 1 and 2: floor() puts it in column 2.
    miss = cast_rays(_grid([(1, 5, 2)]), [[2.0, 0.5, 2.5]], [[0.0, 1.0, 0.0]])
    hit = cast_rays(_grid([(2, 5, 2)]), [[2.0, 0.5, 2.5]], [[0.0, 1.0, 0.0]])
    assert not miss.hit[0]
    assert hit.hit[0] and hit.voxel[0].tolist() == [2, 5, 2]


def test_starting_inside_an_occupied_voxel() -> None:
    g = _grid([(3, 3, 3)])
    res = cast_rays(g, [[3.2, 3.7, 3.1]], [[0.3, -1.0, 0.2]])
    assert res.hit[0]
    np.testing.assert_allclose(res.centre[0], [3.5, 3.5, 3.5])  # OctoMap: the start voxel's centre
    np.testing.assert_allclose(res.entry[0], [3.2, 3.7, 3.1])
    assert res.distance[0] == 0.0


def test_leaving_the_grid_and_origin_outside() -> None:
    g = _grid([(4, 4, 4)])
    assert not cast_rays(g, [[4.5, 4.5, 5.5]], [[0.0, 0.0, 1.0]]).hit[0]  # away from the voxel
    assert not cast_rays(g, [[-5.0, 4.5, 4.5]], [[0.0, 1.0, 0.0]]).hit[0]  # never enters the box
    res = cast_rays(g, [[-5.0, 4.5, 4.5]], [[1.0, 0.0, 0.0]])  # enters from outside
    assert res.hit[0] and res.voxel[0].tolist() == [4, 4, 4]
    np.testing.assert_allclose(res.entry[0], [4.0, 4.5, 4.5])
    assert res.distance[0] == pytest.approx(9.0)
    res = cast_rays(g, [[4.5, 4.5, 100.0]], [[0.0, 0.0, -1.0]])  # from far above
    assert res.hit[0] and res.distance[0] == pytest.approx(95.0)


def test_zero_components_and_max_range() -> None:
    g = _grid([(8, 2, 2)])
    assert cast_rays(g, [[0.5, 2.5, 2.5]], [[1.0, 0.0, 0.0]], max_range=7.5).hit[0]
    assert not cast_rays(g, [[0.5, 2.5, 2.5]], [[1.0, 0.0, 0.0]], max_range=7.4).hit[0]
    with pytest.raises(VoxelError, match="non-zero"):
        cast_rays(g, [[0.5, 2.5, 2.5]], [[0.0, 0.0, 0.0]])
    with pytest.raises(VoxelError, match=r"directions must have shape"):
        cast_rays(g, [[0.5, 2.5, 2.5]], [[1.0, 0.0]])


def test_unknown_policies() -> None:
    g = _grid([(8, 5, 5)], shape=(16, 16, 16), block=4)
    # observe voxels x = 0..3 as free along the row, the rest stays unknown
    g.set_values(np.array([[x, 5, 5] for x in range(4)]), g.params.min_q)
    o, d = [[0.5, 5.5, 5.5]], [[1.0, 0.0, 0.0]]
    free = cast_rays(g, o, d, unknown=Unknown.FREE)
    assert free.hit[0] and free.voxel[0].tolist() == [8, 5, 5]
    occ = cast_rays(g, o, d, unknown=Unknown.OCCUPIED)
    assert occ.hit[0] and occ.voxel[0].tolist() == [4, 5, 5]
    stop = cast_rays(g, o, d, unknown=Unknown.STOP)
    assert not stop.hit[0]
    # an empty block is unknown space too
    empty = _grid([(15, 15, 15)], shape=(16, 16, 16), block=4)
    assert cast_rays(empty, [[0.5, 0.5, 0.5]], [[1.0, 0.0, 0.0]], unknown=Unknown.OCCUPIED).voxel[0].tolist() == [
        0,
        0,
        0,
    ]


def test_key_lower_and_resolution_place_voxels_in_metres() -> None:
    g = _grid([(2, 3, 1)], shape=(8, 8, 8), res=0.5, key_lower=(-4, -4, -2))
    pts, hit = raycast(g, [[-0.74, -0.26, 10.0]], [[0.0, 0.0, -1.0]])
    assert hit[0]
    np.testing.assert_allclose(pts[0], [-0.75, -0.25, -0.25])
    pts, hit = raycast(g, [[-0.74, -0.26, 10.0]], [[0.0, 0.0, -1.0]], entry=True)
    np.testing.assert_allclose(pts[0], [-0.74, -0.26, 0.0])


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("axis", [0, 1, 2])
def test_max_range_limits_the_entry_distance_along_every_axis(axis: int, sign: float) -> None:
    # the ray starts half a voxel from one face of the box; the occupied voxel's near face is 7.5 m on
    g = _grid([tuple(8 if i == axis and sign > 0 else 1 if i == axis else 4 for i in range(3))])
    origin = np.full((1, 3), 4.5)
    origin[0, axis] = 0.5 if sign > 0 else 9.5
    d = np.zeros((1, 3))
    d[0, axis] = sign
    for res, short in ((cast_rays(g, origin, d, 7.5), cast_rays(g, origin, d, 7.4)),
                       (cast_rays_dense(g, g.to_dense_state(), origin, d, 7.5),
                        cast_rays_dense(g, g.to_dense_state(), origin, d, 7.4))):  # fmt: skip
        assert res.hit[0] and res.distance[0] == pytest.approx(7.5)
        assert not short.hit[0]


def test_a_ray_through_a_voxel_edge_steps_the_later_axis_first() -> None:
    # OctoMap's castRay breaks a tie between an x and a y boundary (the ray crosses a voxel edge) by
    # stepping y first: from (0.5, 0.5) along (1, 1) the ray goes (k, k) -> (k, k + 1) -> (k + 1, k + 1),
    # so it meets (k, k + 1), entering at the edge (k + 1, k + 1), and passes (k + 1, k) by (pyoctomap
    # says the same); inside a block of 4 (k = 1) and across blocks (k = 3: the empty block is skipped)
    o, d = np.array([[0.5, 0.5, 3.5]]), np.array([[1.0, 1.0, 0.0]])
    for k in (1, 3):
        for cell, hit in (((k, k + 1, 3), True), ((k + 1, k, 3), False)):
            g = _grid([cell])
            for res in (cast_rays(g, o, d), cast_rays_dense(g, g.to_dense_state(), o, d)):
                assert bool(res.hit[0]) is hit, (cell, res.voxel[0])
                if hit:
                    np.testing.assert_allclose(res.entry[0], [k + 1.0, k + 1.0, 3.5], atol=1e-12)


@given(
    seed=st.integers(0, 2**32 - 1),
    block=st.sampled_from([1, 2, 4, 8]),
    density=st.floats(0.002, 0.2),
    outside=st.booleans(),
)
def test_agrees_with_slow_reference_on_random_grids(seed: int, block: int, density: float, outside: bool) -> None:
    rng = np.random.default_rng(seed)
    shape = rng.integers(3, 20, 3)
    res = float(rng.choice([0.25, 0.5, 1.0]))
    key_lower = rng.integers(-10, 10, 3)
    g = VoxelGrid(res, key_lower, shape, block=block)
    n_occ = max(1, int(density * np.prod(shape)))
    g.set_values(np.column_stack([rng.integers(0, s, n_occ) for s in shape]), g.params.max_q)
    lo, hi = g.lower, g.upper
    span = hi - lo
    n = 40
    if outside:
        origins = lo - span + rng.uniform(0, 3, (n, 3)) * span
    else:
        origins = lo + rng.uniform(0, 1, (n, 3)) * span
    dirs = rng.normal(size=(n, 3))
    max_range = float(rng.choice([-1.0, float(np.linalg.norm(span)) * 0.5]))
    got = cast_rays(g, origins, dirs, max_range)
    dense = cast_rays_dense(g, g.to_dense_state(), origins, dirs, max_range)
    np.testing.assert_array_equal(got.hit, dense.hit)
    np.testing.assert_array_equal(got.voxel[got.hit], dense.voxel[dense.hit])
    np.testing.assert_allclose(dense.distance[dense.hit], got.distance[got.hit], atol=1e-9)  # both at the entry
    for i in range(n):
        hit, t, cands = reference_cast(g, origins[i], dirs[i], max_range)
        assert got.hit[i] == hit, f"ray {i}: hit {got.hit[i]} vs reference {hit}"
        if hit:
            assert got.distance[i] == pytest.approx(t, abs=1e-7)
            assert any((c == got.voxel[i]).all() for c in cands)


def test_fill_unknown_makes_known_free_space_and_keeps_hits() -> None:
    g = VoxelGrid.flat(0.0, (-10.0, 10.3), (-10.0, 10.0), 0.5, z_top=20.0)
    o = np.array([[0.3, 0.2, 15.0], [3.0, -4.0, 15.0]])
    d = np.array([[0.0, 0.1, -1.0], [0.2, 0.3, -1.0]])
    before = cast_rays(g, o, d)
    assert before.hit.all()
    g.fill_unknown(g.params.min_q)
    after = cast_rays(g, o, d, unknown=Unknown.STOP)
    np.testing.assert_array_equal(before.voxel, after.voxel)
    assert after.hit.all()
    vox, _ = g.known_voxels()
    assert len(vox) == np.prod(g.shape)  # every voxel of the box, none beyond it
    assert g.inside(vox).all()


try:
    import pyoctomap
except ImportError:  # pragma: no cover - depends on the environment
    pyoctomap = None


@pytest.mark.skipif(pyoctomap is None, reason="pyoctomap is not installed")
def test_hits_match_octomap_castray_on_hilly_terrain() -> None:
    from common.voxels import heightmap_ground
    from services.bench.raycast import hilly_heights

    grid = heightmap_ground(hilly_heights(3, n=21, cell=5.0), (-50.0, -50.0), 5.0, 0.5, z_top=60.0)
    tree = pyoctomap.OcTree(0.5)
    tree.updateNodes(grid.occupied_centres(), True)
    rng = np.random.default_rng(4)
    n = 400
    o = np.column_stack([rng.uniform(-30, 30, (n, 2)), np.full(n, 50.0)])
    off, az = np.radians(rng.uniform(0, 50, n)), rng.uniform(0, 2 * np.pi, n)
    d = np.column_stack([np.sin(off) * np.cos(az), np.sin(off) * np.sin(az), -np.cos(off)])
    ours = cast_rays(grid, o, d, max_range=150.0)
    end = np.zeros(3)
    same = 0
    for i in range(n):
        hit = tree.castRay(o[i], d[i], end, True, 150.0)
        same += hit == ours.hit[i] and (not hit or np.allclose(end, ours.centre[i]))
    assert ours.hit.mean() > 0.9
    assert same / n >= 0.999


def test_store_ray_writes_one_rays_result_into_the_outputs() -> None:
    """The kernel helper both batched casts (sparse and dense) write each ray's result with."""
    from common.voxels._kernels import _store_ray

    voxel = np.zeros((2, 3), dtype=np.int64)
    t = np.zeros(2)
    hit = np.zeros(2, dtype=np.bool_)
    steps = np.zeros(2, dtype=np.int64)
    _store_ray(1, (True, 2.5, 3, -1, 7, 11), voxel, t, hit, steps)
    assert voxel.tolist() == [[0, 0, 0], [3, -1, 7]] and t.tolist() == [0.0, 2.5]
    assert hit.tolist() == [False, True] and steps.tolist() == [0, 11]
