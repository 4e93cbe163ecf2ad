"""Grid files: our own ``.npz`` and OctoMap's binary ``.bt`` (``OcTree::writeBinary``).

OctoMap binary tree facts (FORMATS.md): a text header (``# Octomap OcTree binary file``, comments,
``id OcTree``, ``size N``, ``res R``, ``data``), then the tree depth first, 2 bytes per node that has
children, 2 bits per child (child i at bits 2i, 2i+1 of the 16-bit little-endian pair):
(1,0) = 1 free leaf, (0,1) = 2 occupied leaf, (1,1) = 3 has children, (0,0) = 0 unknown.
Depth 16; keys are ``floor(coord / res) + 32768``; a child's index is ``x + 2y + 4z`` of the key bits at
position ``15 - depth`` of the parent. The tree is maximum-likelihood and pruned: eight equal leaves
become one leaf of their parent.
"""

from __future__ import annotations

import logging
import math
import tokenize
import zipfile
import zlib
from dataclasses import fields
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ..files import atomic_path, write_atomic
from . import _kernels as K
from .errors import BtFormatError, VoxelError
from .grid import OccupancyParams, VoxelGrid

__all__ = ["NPZ_ERRORS", "check_npz", "load_npz", "read_bt", "save_npz", "write_bt"]

log = logging.getLogger(__name__)

BT_MAGIC = "# Octomap OcTree binary file"
TREE_DEPTH = 16
KEY_OFFSET = 32768
_NPZ_VERSION = 1
_FREE, _OCC, _INNER = 1, 2, 3
#: What numpy, zipfile and the conversions of a damaged .npz raise: a cut file (``BadZipFile``,
#: ``EOFError``), a damaged member (``zlib.error``), a missing array (``KeyError``), a bad header
#: (``ValueError``, or ``TokenError`` where the .npy header dict is cut), an array of the wrong shape
#: or a non-finite integer (``TypeError`` / ``OverflowError``: ``int()`` of [1, 2] or of inf), a zip
#: member's unknown compression method (``NotImplementedError``).
NPZ_ERRORS = (
    OSError, EOFError, KeyError, ValueError, TypeError, OverflowError, NotImplementedError,
    zipfile.BadZipFile, zlib.error, tokenize.TokenError,
)  # fmt: skip
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")  # a zip's first member, or an empty zip


# -- npz ------------------------------------------------------------------------------------------
def save_npz(grid: VoxelGrid, path: str | Path) -> None:
    """Write the grid's observed voxels and parameters to ``path`` (numpy .npz, compressed), whole or
    not at all (:mod:`common.files`)."""
    vox, vals = grid.known_voxels()
    p = grid.params
    # into an open file: given a path, numpy would add ".npz" to the temporary file's name
    with atomic_path(path) as tmp, tmp.open("wb") as f:
        np.savez_compressed(
            f,
            version=np.int64(_NPZ_VERSION),
            resolution=np.float64(grid.resolution),
            key_lower=grid.key_lower,
            shape=grid.shape,
            block=np.int64(grid.block),
            params=np.array([p.prob_hit, p.prob_miss, p.clamp_min, p.clamp_max, p.occupancy_threshold]),
            voxels=vox.astype(np.int32),
            values=vals,
        )


def check_npz(path: str | Path) -> None:
    """:class:`VoxelError` naming ``path`` if it is not a ``.npz`` archive (a zip file) at all: numpy
    would take any other file for a pickle and say it holds "pickled (object) data"."""
    try:
        with Path(path).open("rb") as f:
            head = f.read(4)
    except OSError as err:
        msg = f"could not read {path}: {err}"
        raise VoxelError(msg) from err
    if head not in _ZIP_MAGIC:
        what = "it is empty" if not head else f"its first bytes are {head!r}"
        msg = f"{path} is not a .npz file (a zip archive of numpy arrays): {what}"
        raise VoxelError(msg)


def load_npz(path: str | Path) -> VoxelGrid:
    """Read a grid written by :func:`save_npz`; :class:`VoxelError` naming the file for one that is
    not such a grid, cut short or damaged."""
    check_npz(path)
    try:
        with np.load(Path(path), allow_pickle=False) as z:
            version = int(z["version"])
            if version != _NPZ_VERSION:
                msg = f"{path}: unsupported grid file version {version} (expected {_NPZ_VERSION})"
                raise VoxelError(msg)
            n_params = len(fields(OccupancyParams))
            if z["params"].shape != (n_params,):  # fewer were filled in with defaults, silently
                msg = (
                    f"{path}: params must be {n_params} probabilities (OccupancyParams), got shape {z['params'].shape}"
                )
                raise VoxelError(msg)
            params = OccupancyParams(*(float(x) for x in z["params"]))
            grid = VoxelGrid(float(z["resolution"]), z["key_lower"], z["shape"], block=int(z["block"]), params=params)
            grid.set_values(z["voxels"].astype(np.int64), z["values"])
    except NPZ_ERRORS as err:
        if isinstance(err, VoxelError):  # the grid's own checks (a probability out of range) name no file
            if str(path) in str(err):
                raise
            msg = f"{path}: {err}"
            raise VoxelError(msg) from err
        msg = f"could not read grid file {path}: {type(err).__name__}: {err}"
        raise VoxelError(msg) from err
    return grid


# -- Morton codes -----------------------------------------------------------------------------------
def _spread(v: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """Spread the 16 low bits of v to every third bit."""
    out = np.zeros_like(v)
    for b in range(TREE_DEPTH):
        out |= ((v >> np.uint64(b)) & np.uint64(1)) << np.uint64(3 * b)
    return out


def _compact(code: NDArray[np.uint64]) -> NDArray[np.uint64]:
    out = np.zeros_like(code)
    for b in range(TREE_DEPTH):
        out |= ((code >> np.uint64(3 * b)) & np.uint64(1)) << np.uint64(b)
    return out


def morton(keys: NDArray[np.int64]) -> NDArray[np.uint64]:
    """OctoMap keys (N, 3) in [0, 65536) -> 48-bit codes whose 3-bit groups are child indices."""
    k = keys.astype(np.uint64)
    code = _spread(k[:, 0]) | (_spread(k[:, 1]) << np.uint64(1)) | (_spread(k[:, 2]) << np.uint64(2))
    return np.asarray(code, dtype=np.uint64)


def unmorton(codes: NDArray[np.uint64]) -> NDArray[np.int64]:
    """Inverse of :func:`morton`."""
    return np.stack([_compact(codes), _compact(codes >> np.uint64(1)), _compact(codes >> np.uint64(2))], axis=1).astype(
        np.int64
    )


# -- .bt writing --------------------------------------------------------------------------------------
def _tree_records(codes: NDArray[np.uint64], occ: NDArray[np.bool_]) -> tuple[bytes, int]:
    """Pruned tree stream (depth-first records) and node count for leaves at depth 16."""
    order = np.argsort(codes, kind="stable")
    cur_codes = codes[order]
    cur_types = np.where(occ[order], _OCC, _FREE).astype(np.uint8)
    rec_depth: list[NDArray[np.int64]] = []
    rec_code: list[NDArray[np.uint64]] = []
    rec_bytes: list[NDArray[np.uint8]] = []
    n_leaf_nodes = 0
    for depth in range(TREE_DEPTH, 0, -1):
        parents, inv = np.unique(cur_codes >> np.uint64(3), return_inverse=True)
        desc = np.zeros((len(parents), 8), dtype=np.uint8)
        desc[inv, (cur_codes & np.uint64(7)).astype(np.int64)] = cur_types
        if depth > 1:
            all_free = np.all(desc == _FREE, axis=1)
            all_occ = np.all(desc == _OCC, axis=1)
        else:  # the root always stays a node with records
            all_free = all_occ = np.zeros(len(parents), dtype=bool)
        inner = ~(all_free | all_occ)
        d_in = desc[inner].astype(np.uint16)
        shifts = (2 * (np.arange(8) % 4)).astype(np.uint16)
        lo = (d_in[:, :4] << shifts[:4]).sum(axis=1).astype(np.uint8)
        hi = (d_in[:, 4:] << shifts[4:]).sum(axis=1).astype(np.uint8)
        rec_depth.append(np.full(int(inner.sum()), depth - 1, dtype=np.int64))
        rec_code.append(parents[inner])
        rec_bytes.append(np.stack([lo, hi], axis=1))
        n_leaf_nodes += int(np.count_nonzero((d_in == _FREE) | (d_in == _OCC)))
        cur_codes = parents
        cur_types = np.where(all_free, _FREE, np.where(all_occ, _OCC, _INNER)).astype(np.uint8)
    depth_a = np.concatenate(rec_depth)
    code_a = np.concatenate(rec_code)
    padded = code_a << (np.uint64(3) * (np.uint64(TREE_DEPTH) - depth_a.astype(np.uint64)))
    pre = np.lexsort((depth_a, padded))  # preorder: a node before its descendants, children in order
    data = np.concatenate(rec_bytes)[pre]
    return data.tobytes(), len(code_a) + n_leaf_nodes


def write_bt(grid: VoxelGrid, path: str | Path) -> None:
    """Write ``grid`` as an OctoMap binary tree: occupied voxels as occupied leaves, observed free
    voxels as free leaves, unknown voxels absent; pruned like OctoMap's ``writeBinary``. Whole or not
    at all (:mod:`common.files`)."""
    vox, vals = grid.known_voxels()
    keys = vox + grid.key_lower + KEY_OFFSET
    if len(keys) and (keys.min() < 0 or keys.max() >= 2**TREE_DEPTH):
        msg = (
            f"grid keys {keys.min()}..{keys.max()} exceed OctoMap's 16-bit key range at resolution "
            f"{grid.resolution} m (about +-{KEY_OFFSET * grid.resolution:.0f} m from the frame origin)"
        )
        raise VoxelError(msg)
    if len(keys):
        data, size = _tree_records(morton(keys), vals >= grid.params.threshold_q)
    else:
        data, size = b"", 0
    header = f"{BT_MAGIC}\n# written by semmap\nid OcTree\nsize {size}\nres {grid.resolution!r}\ndata\n"
    write_atomic(path, header.encode("ascii") + data)


# -- .bt reading -----------------------------------------------------------------------------------------
def _parse_header(raw: bytes, path: str | Path) -> tuple[float, int, int]:
    """(resolution, size, offset of the tree data) from a .bt file's header."""
    pos = 0
    lineno = 0
    res: float | None = None
    size: int | None = None
    tree_id: str | None = None
    while True:
        end = raw.find(b"\n", pos)
        if end < 0 and lineno == 0 and not raw.startswith(BT_MAGIC.encode("ascii")):
            # an empty file, or a binary one with no newline (a gzipped .bt): name line 1, not the 'data' line
            msg = f"{path}: line 1 must be {BT_MAGIC!r}, got {raw[:28]!r}"
            raise BtFormatError(msg)
        if end < 0:
            msg = f"{path}: header ended without a 'data' line (after line {lineno})"
            raise BtFormatError(msg)
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        lineno += 1
        pos = end + 1
        if lineno == 1:
            if not line.startswith(BT_MAGIC):
                msg = f"{path}: line 1 must be {BT_MAGIC!r}, got {line[:60]!r}"
                raise BtFormatError(msg)
            continue
        if not line or line.startswith("#"):
            continue
        word, _, rest = line.partition(" ")
        if word == "data":
            break
        try:
            if word == "id":
                tree_id = rest.strip()
            elif word == "size":
                size = int(rest)
            elif word == "res":
                res = float(rest)
            else:
                log.warning("%s: line %d: unknown header item %r ignored", path, lineno, word)
        except ValueError:
            msg = f"{path}: line {lineno}: bad value for {word!r}: {rest!r}"
            raise BtFormatError(msg) from None
    if tree_id not in ("OcTree", None):
        msg = f"{path}: id {tree_id!r} is not an OcTree (only OcTree .bt files are supported)"
        raise BtFormatError(msg)
    if res is None or not (math.isfinite(res) and res > 0):
        msg = f"{path}: header has no valid 'res' (got {res!r})"
        raise BtFormatError(msg)
    if size is None or size < 0:
        msg = f"{path}: header has no valid 'size' (got {size!r})"
        raise BtFormatError(msg)
    return res, size, pos


def read_bt(
    path: str | Path,
    *,
    keep_free: bool = True,
    max_voxels: int = 200_000_000,
    block: int = 8,
) -> VoxelGrid:
    """Read an OctoMap binary tree into a :class:`VoxelGrid` in the file's own metric frame.

    Leaves above the deepest level are expanded into voxels. ``keep_free=False`` drops free leaves
    (rays treat unknown as free by default anyway), which bounds memory for maps with large carved
    free volumes; ``max_voxels`` refuses files that would expand beyond it.
    """
    try:
        raw = Path(path).read_bytes()
    except OSError as err:
        msg = f"could not read {path}: {err}"
        raise BtFormatError(msg) from err
    res, size, offset = _parse_header(raw, path)
    data = np.frombuffer(raw, dtype=np.uint8, offset=offset)
    if size == 0:
        return VoxelGrid(res, (0, 0, 0), (1, 1, 1), block=block)
    cap = max(len(data) // 2 * 8, 8)
    codes = np.zeros(cap, dtype=np.uint64)
    depths = np.zeros(cap, dtype=np.int64)
    occ = np.zeros(cap, dtype=np.bool_)
    n_leaves, n_nodes, used = K.parse_bt_tree(data, codes, depths, occ)
    if used == -1:
        msg = f"{path}: tree data ended early ({len(data)} bytes for a tree of {size} nodes)"
        raise BtFormatError(msg)
    if used == -2:
        msg = f"{path}: tree is deeper than {TREE_DEPTH} levels"
        raise BtFormatError(msg)
    if n_nodes != size:
        log.warning("%s: header says %d nodes, the tree holds %d", path, size, n_nodes)
    if used != len(data):
        log.warning("%s: %d bytes after the tree ignored", path, len(data) - used)
    codes, depths, occ = codes[:n_leaves], depths[:n_leaves], occ[:n_leaves]
    if not keep_free:
        codes, depths, occ = codes[occ], depths[occ], occ[occ]
    span = (1 << (TREE_DEPTH - depths)).astype(np.int64)
    total = int(np.sum(span**3))
    if total > max_voxels:
        msg = f"{path}: the tree expands to {total} voxels, more than max_voxels={max_voxels}"
        raise BtFormatError(msg)
    keys_parts: list[NDArray[np.int64]] = []
    occ_parts: list[NDArray[np.bool_]] = []
    for d in np.unique(depths):
        sel = depths == d
        s = 1 << (TREE_DEPTH - int(d))
        base = unmorton(codes[sel] << np.uint64(3 * (TREE_DEPTH - int(d))))
        if s == 1:
            keys_parts.append(base)
            occ_parts.append(occ[sel])
            continue
        g = np.arange(s)
        off = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
        keys_parts.append((base[:, None, :] + off[None, :, :]).reshape(-1, 3))
        occ_parts.append(np.repeat(occ[sel], len(off)))
    if not keys_parts:
        return VoxelGrid(res, (0, 0, 0), (1, 1, 1), block=block)
    keys = np.concatenate(keys_parts) - KEY_OFFSET
    is_occ = np.concatenate(occ_parts)
    kmin, kmax = keys.min(axis=0), keys.max(axis=0)
    grid = VoxelGrid(res, kmin, kmax - kmin + 1, block=block)
    p = grid.params
    grid.set_values(keys - kmin, np.where(is_occ, p.max_q, p.min_q).astype(np.int8))
    return grid
