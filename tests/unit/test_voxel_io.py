"""Grid files: npz round trip, OctoMap .bt round trip, and compatibility with OctoMap itself."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest

from common.voxels import BtFormatError, VoxelError, VoxelGrid, load_npz, read_bt, save_npz, write_bt
from common.voxels.io import morton, unmorton


def _random_grid(seed: int, res: float = 0.5) -> VoxelGrid:
    rng = np.random.default_rng(seed)
    g = VoxelGrid(res, (-20, -13, -7), (40, 30, 20), block=8)
    occ = np.column_stack([rng.integers(0, s, 600) for s in g.shape])
    free = np.column_stack([rng.integers(0, s, 400) for s in g.shape])
    g.set_values(free, g.params.min_q)
    g.set_values(occ, g.params.max_q)
    # a solid 4x4x4 occupied cube and an 8x8x8 free cube: both prune into coarser leaves
    cube = np.stack(np.meshgrid(*[np.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3) + [4, 4, 4]
    g.set_values(cube, g.params.max_q)
    fcube = np.stack(np.meshgrid(*[np.arange(8)] * 3, indexing="ij"), -1).reshape(-1, 3) + [20, 13, 7]
    g.set_values(fcube, g.params.min_q)
    return g


def _state_set(g: VoxelGrid) -> tuple[set[tuple[int, ...]], set[tuple[int, ...]]]:
    vox, vals = g.known_voxels()
    keys = vox + g.key_lower
    occ = vals >= g.params.threshold_q
    return {tuple(k) for k in keys[occ]}, {tuple(k) for k in keys[~occ]}


def test_morton_round_trip() -> None:
    rng = np.random.default_rng(1)
    keys = rng.integers(0, 2**16, (1000, 3))
    np.testing.assert_array_equal(unmorton(morton(keys)), keys)
    # the top 3-bit group is the root's child index x + 2y + 4z of key bit 15
    assert int(morton(np.array([[2**15, 0, 0]]))[0] >> np.uint64(45)) == 1
    assert int(morton(np.array([[0, 0, 2**15]]))[0] >> np.uint64(45)) == 4


def test_npz_round_trip(tmp_path: Path) -> None:
    g = _random_grid(3)
    save_npz(g, tmp_path / "t.npz")
    h = load_npz(tmp_path / "t.npz")
    assert h.resolution == g.resolution
    np.testing.assert_array_equal(h.key_lower, g.key_lower)
    assert _state_set(h) == _state_set(g)


@pytest.mark.parametrize(
    ("content", "says"),
    [
        (b"", r"is not a \.npz file \(a zip archive of numpy arrays\): it is empty"),
        (b"hello world\n", r"is not a \.npz file \(a zip archive of numpy arrays\): its first bytes are b'hell'"),
        (b"\x89PNG\r\n\x1a\n", "is not a .npz file"),
        ("cut", "could not read grid file .*: BadZipFile"),
        ("no arrays", "could not read grid file .*: KeyError: 'version"),
    ],
)
def test_a_file_that_is_not_a_grid_npz_is_named_with_what_is_wrong(
    tmp_path: Path, content: bytes | str, says: str
) -> None:
    """An empty file (EOFError) and a cut one (zipfile.BadZipFile) went up as tracebacks through
    `semmap bundle check`, `semmap bundle make --terrain` and the projector; any other file was
    said to hold "pickled (object) data"."""
    p = tmp_path / "terrain.npz"
    if content == "cut":
        save_npz(_random_grid(3), p)
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    elif content == "no arrays":
        np.savez(p, other=np.zeros(3))
    else:
        assert isinstance(content, bytes)
        p.write_bytes(content)
    with pytest.raises(VoxelError, match=says) as err:
        load_npz(p)
    assert str(p) in str(err.value)


def test_a_grid_npz_whose_parameters_the_grid_refuses_is_named(tmp_path: Path) -> None:
    """The grid's own check said "prob_miss must be a probability in (0, 1), got -0.4", naming no file."""
    p = tmp_path / "terrain.npz"
    save_npz(_random_grid(3), p)
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["params"][1] = -0.4
    np.savez(p, **arrays)
    with pytest.raises(VoxelError, match=rf"^{p}: prob_miss must be a probability in \(0, 1\), got -0.4"):
        load_npz(p)


def test_a_grid_npz_with_four_of_its_five_parameters_is_refused(tmp_path: Path) -> None:
    """The grid took the default of the missing fifth (occupancy_threshold 0.5), silently."""
    p = tmp_path / "terrain.npz"
    save_npz(_random_grid(3), p)
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    np.savez(p, **{**arrays, "params": arrays["params"][:4]})
    with pytest.raises(VoxelError, match=rf"^{p}: params must be 5 probabilities .*, got shape \(4,\)"):
        load_npz(p)


def _npy(header: bytes) -> bytes:
    """A .npy member of format 1.0 whose header dict is ``header`` (padded as numpy pads it)."""
    header += b" " * (-(10 + len(header) + 1) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header


@pytest.mark.parametrize(
    ("damage", "says"),
    [
        ({"resolution": np.array([0.5, 0.5])}, "TypeError: only 0-dimensional arrays"),
        ({"version": np.array([1, 2])}, "TypeError: only 0-dimensional arrays"),
        ({"block": np.array(np.inf)}, "OverflowError: cannot convert float infinity to integer"),
        ("compression", "NotImplementedError: That compression method is not supported"),
        ("header", "TokenError"),
    ],
)
def test_a_damaged_grid_npz_is_named_with_what_is_wrong(
    tmp_path: Path, damage: dict[str, object] | str, says: str
) -> None:
    """An array of the wrong shape or value, an unknown zip compression method and a damaged .npy header
    raised what numpy and zipfile raise (TypeError, OverflowError, NotImplementedError, TokenError):
    tracebacks, through `semmap bundle check` and the projector's terrain."""
    p = tmp_path / "terrain.npz"
    save_npz(_random_grid(3), p)
    if isinstance(damage, dict):
        with np.load(p) as z:
            arrays = {k: z[k] for k in z.files}
        np.savez(p, **{**arrays, **damage})
    elif damage == "compression":
        raw = bytearray(p.read_bytes())
        at = raw.index(b"PK\x01\x02")  # the first central directory entry: its method at +10
        raw[at + 10 : at + 12] = (99).to_bytes(2, "little")
        p.write_bytes(bytes(raw))
    else:
        with zipfile.ZipFile(p, "w") as zf:
            zf.writestr("version.npy", _npy(b"{'descr': '<i8', 'fortran_order': False, 'shape': (}"))
    with pytest.raises(VoxelError, match=f"could not read grid file {p}: {says}"):
        load_npz(p)


def test_bt_round_trip(tmp_path: Path) -> None:
    g = _random_grid(4)
    write_bt(g, tmp_path / "t.bt")
    raw = (tmp_path / "t.bt").read_bytes()
    assert raw.startswith(b"# Octomap OcTree binary file\n")
    h = read_bt(tmp_path / "t.bt")
    assert h.resolution == 0.5
    assert _state_set(h) == _state_set(g)


def test_bt_prunes_equal_children(tmp_path: Path) -> None:
    g = VoxelGrid(0.5, (-8, 0, 8), (16, 16, 16))
    cube = np.stack(np.meshgrid(*[np.arange(8)] * 3, indexing="ij"), -1).reshape(-1, 3) + [8, 0, 0]
    g.set_values(cube, g.params.max_q)  # global keys 0..7 + 32768: one aligned 8^3 cube
    write_bt(g, tmp_path / "c.bt")
    raw = (tmp_path / "c.bt").read_bytes()
    # 13 inner nodes from the root down to depth 12, and one occupied leaf at depth 13
    assert b"\nsize 14\n" in raw
    assert len(raw.split(b"data\n", 1)[1]) == 13 * 2
    h = read_bt(tmp_path / "c.bt")
    assert _state_set(h) == _state_set(g)


def test_bt_keeps_metric_frame(tmp_path: Path) -> None:
    g = VoxelGrid.flat(12.3, (-30.0, 10.0), (5.0, 25.0), 0.25)
    write_bt(g, tmp_path / "f.bt")
    h = read_bt(tmp_path / "f.bt", keep_free=False)
    np.testing.assert_allclose(np.sort(h.occupied_centres(), axis=0), np.sort(g.occupied_centres(), axis=0))
    assert h.ground_height([0.0], [10.0])[0] == pytest.approx(12.5)  # top face of the voxel holding 12.3


def test_bt_errors_name_the_problem(tmp_path: Path) -> None:
    p = tmp_path / "bad.bt"
    p.write_bytes(b"# Not an octomap\nid OcTree\nsize 1\nres 0.1\ndata\n\x00\x00")
    with pytest.raises(BtFormatError, match="line 1"):
        read_bt(p)
    p.write_bytes(b"# Octomap OcTree binary file\nid OcTree\nsize 3\nres abc\ndata\n")
    with pytest.raises(BtFormatError, match="line 4: bad value for 'res'"):
        read_bt(p)
    p.write_bytes(b"# Octomap OcTree binary file\nid ColorOcTree\nsize 3\nres 0.1\ndata\n\xff\xff")
    with pytest.raises(BtFormatError, match="ColorOcTree"):
        read_bt(p)
    g = _random_grid(5)
    write_bt(g, tmp_path / "t.bt")
    truncated = (tmp_path / "t.bt").read_bytes()[:-40]
    p.write_bytes(truncated)
    with pytest.raises(BtFormatError, match="ended early"):
        read_bt(p)


def test_bt_without_any_newline_names_line_1(tmp_path: Path) -> None:
    p = tmp_path / "bad.bt"
    for raw in (b"", b"\x1f\x8b\x08\x00\x00\x00"):  # empty, gzipped: no newline at all
        p.write_bytes(raw)
        with pytest.raises(BtFormatError, match="line 1 must be"):
            read_bt(p)


try:  # OctoMap itself, for the compatibility tests (in the dev extra; optional elsewhere)
    import pyoctomap
except ImportError:  # pragma: no cover - depends on the environment
    pyoctomap = None

needs_octomap = pytest.mark.skipif(pyoctomap is None, reason="pyoctomap is not installed")


def _octomap_leaves(tree) -> tuple[set[tuple[int, ...]], set[tuple[int, ...]]]:  # type: ignore[no-untyped-def]
    """Every depth-16 voxel key (metric floor / res) of a pyoctomap tree, occupied and free."""
    res = tree.getResolution()
    occ: set[tuple[int, ...]] = set()
    free: set[tuple[int, ...]] = set()
    for leaf in tree.begin_leafs():
        c = np.asarray(leaf.getCoordinate(), dtype=float)
        size = leaf.getSize()
        n = round(size / res)
        lo = np.floor((c - size / 2) / res + 0.5).astype(int)
        target = occ if tree.isNodeOccupied(leaf) else free
        for dx in range(n):
            for dy in range(n):
                for dz in range(n):
                    target.add((lo[0] + dx, lo[1] + dy, lo[2] + dz))
    return occ, free


@needs_octomap
def test_reads_a_file_written_by_octomap(tmp_path: Path) -> None:
    rng = np.random.default_rng(11)
    tree = pyoctomap.OcTree(0.2)
    pts = rng.uniform(-5, 5, (800, 3))
    for p in pts:
        tree.updateNode(p, True)
    for p in rng.uniform(-5, 5, (300, 3)):
        tree.updateNode(p, False)
    # a solid block OctoMap will prune into coarser leaves
    for x in np.arange(0.1, 1.6, 0.2):
        for y in np.arange(0.1, 1.6, 0.2):
            for z in np.arange(2.1, 3.6, 0.2):
                tree.updateNode(np.array([x, y, z]), True)
    tree.writeBinary(str(tmp_path / "om.bt"))
    ours = read_bt(tmp_path / "om.bt")
    tree2 = pyoctomap.OcTree(0.1)
    tree2.readBinary(str(tmp_path / "om.bt"))  # what OctoMap itself reads back from its file
    occ, free = _octomap_leaves(tree2)
    got_occ, got_free = _state_set(ours)
    assert got_occ == occ
    assert got_free == free


@needs_octomap
def test_octomap_reads_our_file(tmp_path: Path) -> None:
    g = _random_grid(6, res=0.25)
    write_bt(g, tmp_path / "ours.bt")
    tree = pyoctomap.OcTree(0.1)
    assert tree.readBinary(str(tmp_path / "ours.bt"))
    assert tree.getResolution() == 0.25
    occ, free = _octomap_leaves(tree)
    want_occ, want_free = _state_set(g)
    assert occ == want_occ
    assert free == want_free
    size = int((tmp_path / "ours.bt").read_bytes().split(b"size ")[1].split(b"\n")[0])
    assert tree.size() == size
