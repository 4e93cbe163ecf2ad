"""A sparse, block-structured occupancy grid storing log-odds like OctoMap.

Layout: the grid covers ``shape`` voxels of edge ``resolution`` metres starting at the integer voxel
key ``key_lower`` (voxel boundaries lie on multiples of the resolution, as in OctoMap, so a voxel
here is the same cube as OctoMap's voxel of the same key). Voxels are stored in cubic blocks of
``block`` voxels per edge; a dense int32 block index maps block coordinates to a storage slot or -1
for a block with no observed voxel. A 16^3-voxel block costs 4 KiB, an 8^3 block 512 bytes; only
blocks that hold an observed voxel exist.

Values are log-odds quantised to int8 (``LOGODDS_SCALE`` steps per nat; -128 = unknown), updated by
OctoMap's rules: a new voxel starts at 0 (p = 0.5), a hit adds ``log(p_hit / (1 - p_hit))``, a miss
adds ``log(p_miss / (1 - p_miss))``, the result is clamped, and a voxel is occupied when its
log-odds is >= the threshold's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _kernels as K
from .errors import VoxelError

__all__ = ["LOGODDS_SCALE", "OccupancyParams", "VoxelGrid"]

LOGODDS_SCALE = 32.0  # int8 steps per nat of log-odds


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


@dataclass(frozen=True)
class OccupancyParams:
    """Sensor model and thresholds as probabilities (OctoMap's defaults)."""

    prob_hit: float = 0.7
    prob_miss: float = 0.4
    clamp_min: float = 0.1192
    clamp_max: float = 0.971
    occupancy_threshold: float = 0.5

    def __post_init__(self) -> None:
        for name in ("prob_hit", "prob_miss", "clamp_min", "clamp_max", "occupancy_threshold"):
            value = getattr(self, name)
            if not 0.0 < value < 1.0:
                msg = f"{name} must be a probability in (0, 1), got {value!r}"
                raise VoxelError(msg)
        if not self.clamp_min <= self.occupancy_threshold <= self.clamp_max:
            msg = (
                f"occupancy_threshold {self.occupancy_threshold} must lie within the clamping range "
                f"[{self.clamp_min}, {self.clamp_max}]"
            )
            raise VoxelError(msg)

    @staticmethod
    def _q(logodds: float) -> int:
        return int(np.clip(round(logodds * LOGODDS_SCALE), -127, 127))

    @property
    def hit_q(self) -> int:
        return self._q(_logit(self.prob_hit))

    @property
    def miss_q(self) -> int:
        return self._q(_logit(self.prob_miss))

    @property
    def min_q(self) -> int:
        return self._q(_logit(self.clamp_min))

    @property
    def max_q(self) -> int:
        return self._q(_logit(self.clamp_max))

    @property
    def threshold_q(self) -> int:
        return self._q(_logit(self.occupancy_threshold))


def _as_points(name: str, value: ArrayLike) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == 3:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3:
        msg = f"{name} must have shape (N, 3), got {arr.shape}"
        raise VoxelError(msg)
    if not np.all(np.isfinite(arr)):
        msg = f"{name} must be finite"
        raise VoxelError(msg)
    return arr


class VoxelGrid:
    """Occupancy grid over a fixed box of the ENU frame (metres).

    ``resolution``: voxel edge (m); ``key_lower`` (3,) int: key of voxel (0, 0, 0), i.e. its lower
    corner is ``key_lower * resolution``; ``shape`` (3,) int: voxels per axis; ``block``: voxels per
    block edge, a power of two.
    """

    def __init__(
        self,
        resolution: float,
        key_lower: ArrayLike,
        shape: ArrayLike,
        *,
        block: int = 8,
        params: OccupancyParams | None = None,
    ) -> None:
        if not (math.isfinite(resolution) and resolution > 0):
            msg = f"resolution must be a positive number of metres, got {resolution!r}"
            raise VoxelError(msg)
        if block < 1 or block & (block - 1):
            msg = f"block must be a power of two, got {block!r}"
            raise VoxelError(msg)
        kl = np.asarray(key_lower, dtype=np.int64).reshape(3)
        sh = np.asarray(shape, dtype=np.int64).reshape(3)
        if np.any(sh <= 0):
            msg = f"shape must be positive voxel counts, got {sh.tolist()}"
            raise VoxelError(msg)
        self.resolution = float(resolution)
        self.key_lower = kl
        self.shape = sh
        self.block = int(block)
        self.shift = int(block).bit_length() - 1
        self.params = params or OccupancyParams()
        nb = (sh + block - 1) // block
        if int(np.prod(nb)) > 2**31 - 1:
            msg = f"grid of {sh.tolist()} voxels needs too many blocks; use a coarser resolution"
            raise VoxelError(msg)
        self.index = np.full(tuple(int(x) for x in nb), -1, dtype=np.int32)
        self.blocks = np.full((0, block, block, block), K.UNKNOWN, dtype=np.int8)
        self.block_keys = np.zeros((0, 3), dtype=np.int64)
        self.n_blocks = 0

    # -- construction --------------------------------------------------------------------------
    @classmethod
    def empty(
        cls,
        lower: ArrayLike,
        upper: ArrayLike,
        resolution: float,
        *,
        block: int = 8,
        params: OccupancyParams | None = None,
    ) -> VoxelGrid:
        """A grid of unknown voxels covering the metric box [lower, upper] (ENU metres)."""
        lo = _as_points("lower", lower)[0]
        hi = _as_points("upper", upper)[0]
        if np.any(hi <= lo):
            msg = f"upper {hi.tolist()} must exceed lower {lo.tolist()} on every axis"
            raise VoxelError(msg)
        k0 = np.floor(lo / resolution).astype(np.int64)
        k1 = np.ceil(hi / resolution).astype(np.int64)
        return cls(resolution, k0, np.maximum(k1 - k0, 1), block=block, params=params)

    @classmethod
    def flat(
        cls,
        height: float,
        x_range: tuple[float, float],
        y_range: tuple[float, float],
        resolution: float,
        *,
        z_top: float | None = None,
        block: int = 8,
    ) -> VoxelGrid:
        """Flat ground with its surface at ``height`` (m) over ``x_range`` x ``y_range`` (m)."""
        from .terrain import flat_ground

        return flat_ground(height, x_range, y_range, resolution, z_top=z_top, block=block)

    @classmethod
    def from_heightmap(
        cls,
        heights: ArrayLike,
        origin_xy: tuple[float, float],
        cell_size: float,
        resolution: float,
        *,
        z_top: float | None = None,
        block: int = 8,
    ) -> VoxelGrid:
        """Terrain from a heightmap: ``heights[j, i]`` is the surface height (m) at
        ``x = origin_xy[0] + i * cell_size``, ``y = origin_xy[1] + j * cell_size`` (row j goes north)."""
        from .terrain import heightmap_ground

        return heightmap_ground(heights, origin_xy, cell_size, resolution, z_top=z_top, block=block)

    # -- coordinates ------------------------------------------------------------------------------
    @property
    def lower(self) -> NDArray[np.float64]:
        """Metric lower corner (3,) of the grid box."""
        return np.asarray(self.key_lower * self.resolution, dtype=np.float64)

    @property
    def upper(self) -> NDArray[np.float64]:
        """Metric upper corner (3,) of the grid box."""
        return np.asarray((self.key_lower + self.shape) * self.resolution, dtype=np.float64)

    def voxel_of(self, points: ArrayLike) -> NDArray[np.int64]:
        """Metric points (N, 3) -> local voxel indices (N, 3) (may lie outside the grid)."""
        pts = _as_points("points", points)
        return np.asarray(np.floor(pts / self.resolution).astype(np.int64) - self.key_lower, dtype=np.int64)

    def centres(self, voxels: ArrayLike) -> NDArray[np.float64]:
        """Local voxel indices (N, 3) -> metric voxel centres (N, 3)."""
        v = np.asarray(voxels, dtype=np.int64).reshape(-1, 3)
        return np.asarray((v + self.key_lower + 0.5) * self.resolution, dtype=np.float64)

    def inside(self, voxels: NDArray[np.int64]) -> NDArray[np.bool_]:
        return np.asarray(np.all((voxels >= 0) & (voxels < self.shape), axis=1))

    # -- storage ----------------------------------------------------------------------------------
    def _ensure_blocks(self, voxels: NDArray[np.int64]) -> NDArray[np.int64]:
        """Allocate the blocks holding ``voxels`` (N, 3 local, inside); return each voxel's slot."""
        bk = voxels >> self.shift
        slots = self.index[bk[:, 0], bk[:, 1], bk[:, 2]].astype(np.int64)
        missing = slots < 0
        if np.any(missing):
            # the distinct missing blocks in lexicographic order, as np.unique(axis=0) gives them,
            # by marking the block index (a row-wise unique sorts N rows: 4 s for 4 M voxels)
            mark = np.zeros(self.index.shape, dtype=np.bool_)
            mb = bk[missing]
            mark[mb[:, 0], mb[:, 1], mb[:, 2]] = True
            new = np.argwhere(mark)
            need = self.n_blocks + len(new)
            if need > len(self.blocks):
                cap = max(need, 2 * len(self.blocks), 64)
                grown = np.full((cap, self.block, self.block, self.block), K.UNKNOWN, dtype=np.int8)
                grown[: self.n_blocks] = self.blocks[: self.n_blocks]
                keys = np.zeros((cap, 3), dtype=np.int64)
                keys[: self.n_blocks] = self.block_keys[: self.n_blocks]
                self.blocks, self.block_keys = grown, keys
            ids = np.arange(self.n_blocks, need)
            self.index[new[:, 0], new[:, 1], new[:, 2]] = ids
            self.block_keys[self.n_blocks : need] = new
            self.n_blocks = need
            slots = self.index[bk[:, 0], bk[:, 1], bk[:, 2]].astype(np.int64)
        return np.asarray(slots, dtype=np.int64)

    def _values_at(self, voxels: NDArray[np.int64]) -> NDArray[np.int8]:
        """Raw int8 values of local voxels (N, 3) inside the grid; UNKNOWN where no block exists."""
        out = np.full(len(voxels), K.UNKNOWN, dtype=np.int8)
        if len(voxels) == 0:
            return out
        bk = voxels >> self.shift
        slots = self.index[bk[:, 0], bk[:, 1], bk[:, 2]]
        have = slots >= 0
        m = self.block - 1
        v = voxels[have]
        out[have] = self.blocks[slots[have], v[:, 0] & m, v[:, 1] & m, v[:, 2] & m]
        return out

    def set_values(self, voxels: ArrayLike, values: ArrayLike) -> None:
        """Write raw int8 log-odds values at local voxels (N, 3); voxels outside are an error."""
        vox = np.asarray(voxels, dtype=np.int64).reshape(-1, 3)
        vals = np.broadcast_to(np.asarray(values, dtype=np.int8), (len(vox),))
        if len(vox) == 0:
            return
        if not np.all(self.inside(vox)):
            bad = vox[~self.inside(vox)][0]
            msg = f"voxel {bad.tolist()} lies outside the grid of shape {self.shape.tolist()}"
            raise VoxelError(msg)
        slots = self._ensure_blocks(vox)
        m = self.block - 1
        self.blocks[slots, vox[:, 0] & m, vox[:, 1] & m, vox[:, 2] & m] = vals

    def update(self, voxels: ArrayLike, occupied: bool) -> None:
        """One hit (``occupied``) or miss update at each of the distinct local voxels (N, 3)."""
        vox = np.unique(np.asarray(voxels, dtype=np.int64).reshape(-1, 3), axis=0)
        if len(vox) == 0:
            return
        p = self.params
        old = self._values_at(vox).astype(np.int16)
        base = np.where(old == K.UNKNOWN, 0, old)
        new = np.clip(base + (p.hit_q if occupied else p.miss_q), p.min_q, p.max_q)
        self.set_values(vox, new.astype(np.int8))

    def fill_unknown(self, value: int) -> None:
        """Set every unknown voxel of the box to the raw int8 log-odds ``value`` (e.g. ``params.min_q``
        to declare all space not yet observed free, so that rays can stop at truly unknown space)."""
        nb = self.index.shape
        missing = np.argwhere(self.index < 0)
        if len(missing):
            need = self.n_blocks + len(missing)
            grown = np.full((need, self.block, self.block, self.block), K.UNKNOWN, dtype=np.int8)
            grown[: self.n_blocks] = self.blocks[: self.n_blocks]
            keys = np.zeros((need, 3), dtype=np.int64)
            keys[: self.n_blocks] = self.block_keys[: self.n_blocks]
            keys[self.n_blocks :] = missing
            self.index[missing[:, 0], missing[:, 1], missing[:, 2]] = np.arange(self.n_blocks, need, dtype=np.int32)
            self.blocks, self.block_keys, self.n_blocks = grown, keys, need
        data = self.blocks[: self.n_blocks]
        data[data == K.UNKNOWN] = np.int8(value)
        # voxels of edge blocks that lie outside the box stay unknown
        b = self.block
        for axis in range(3):
            edge = int(self.shape[axis]) - (nb[axis] - 1) * b
            if edge < b:
                on_edge = self.block_keys[: self.n_blocks, axis] == nb[axis] - 1
                sl: list[slice | NDArray[np.bool_]] = [on_edge, slice(None), slice(None), slice(None)]
                sl[axis + 1] = slice(edge, None)
                data[tuple(sl)] = K.UNKNOWN

    def mark_occupied(self, points: ArrayLike) -> None:
        """Set the voxels containing metric points (N, 3) to the occupied clamp (maximum likelihood)."""
        vox = self.voxel_of(points)
        vox = vox[self.inside(vox)]
        self.set_values(vox, self.params.max_q)

    def insert_points(
        self,
        points: ArrayLike,
        sensor_origin: ArrayLike,
        *,
        max_range: float = -1.0,
    ) -> None:
        """Integrate a point cloud (N, 3 metric) seen from ``sensor_origin`` (3,) or (N, 3).

        OctoMap's ``insertPointCloud``: voxels crossed by each sensor ray are updated free once, the
        end points' voxels occupied once, and a voxel both crossed and hit in this scan counts as hit
        only. Points beyond ``max_range`` (m, if > 0) carve free space up to that range and add no hit.
        Rays are clipped to the grid box; end points outside it add no hit.
        """
        from .raycast import clip_segments

        pts = _as_points("points", points)
        org = _as_points("sensor_origin", sensor_origin)
        org = np.broadcast_to(org, pts.shape) if len(org) == 1 else org
        if org.shape != pts.shape:
            msg = f"sensor_origin must have shape (3,) or {pts.shape}, got {org.shape}"
            raise VoxelError(msg)
        seg = pts - org
        length = np.linalg.norm(seg, axis=1)
        keep = length > 0
        pts, org, seg, length = pts[keep], org[keep], seg[keep], length[keep]
        direction = seg / length[:, None]
        is_hit = np.ones(len(pts), dtype=bool)
        if max_range > 0:
            far = length > max_range
            length = np.where(far, max_range, length)
            is_hit &= ~far
        end = org + direction * length[:, None]
        end_vox = self.voxel_of(end) if len(end) else np.zeros((0, 3), np.int64)
        is_hit &= self.inside(end_vox)
        free = clip_segments(self, org, direction, length)
        occ = end_vox[is_hit]
        if len(free):
            free = np.unique(free, axis=0)
            if len(occ):
                occ_u = np.unique(occ, axis=0)
                free = _setdiff_rows(free, occ_u)
        self.update(free, occupied=False)
        self.update(occ, occupied=True)

    # -- queries ----------------------------------------------------------------------------------
    def occupied_mask(self, voxels: NDArray[np.int64]) -> NDArray[np.bool_]:
        """Which local voxels (N, 3) are occupied (False outside the grid)."""
        ins = self.inside(voxels)
        out = np.zeros(len(voxels), dtype=bool)
        out[ins] = self._values_at(voxels[ins]) >= self.params.threshold_q
        return out

    def is_occupied(self, points: ArrayLike) -> NDArray[np.bool_]:
        """Which metric points (N, 3) lie in occupied voxels."""
        return self.occupied_mask(self.voxel_of(points))

    def known_voxels(self) -> tuple[NDArray[np.int64], NDArray[np.int8]]:
        """All observed voxels: local indices (M, 3) and their raw int8 values (M,)."""
        blocks = self.blocks[: self.n_blocks]
        s, lx, ly, lz = np.nonzero(blocks != K.UNKNOWN)
        vox = self.block_keys[s] * self.block + np.stack([lx, ly, lz], axis=1)
        return np.asarray(vox, dtype=np.int64), blocks[s, lx, ly, lz]

    def occupied_voxels(self) -> NDArray[np.int64]:
        """Local indices (M, 3) of every occupied voxel."""
        vox, vals = self.known_voxels()
        return vox[vals >= self.params.threshold_q]

    def occupied_centres(self) -> NDArray[np.float64]:
        """Metric centres (M, 3) of every occupied voxel."""
        return self.centres(self.occupied_voxels())

    @property
    def n_occupied(self) -> int:
        return int(np.count_nonzero(self.blocks[: self.n_blocks] >= self.params.threshold_q))

    @property
    def nbytes(self) -> int:
        """Bytes held by the grid's arrays (the block index and the allocated blocks)."""
        return int(self.index.nbytes + self.n_blocks * (self.block**3 + 3 * 8))

    @property
    def dense_nbytes(self) -> int:
        """Bytes a dense uint8 grid of the same box would take."""
        return int(np.prod(self.shape))

    def bytes_per_occupied(self) -> float:
        n = self.n_occupied
        return float("inf") if n == 0 else self.nbytes / n

    def compact(self) -> None:
        """Release unused block capacity."""
        self.blocks = self.blocks[: self.n_blocks].copy()
        self.block_keys = self.block_keys[: self.n_blocks].copy()

    def to_dense_state(self) -> NDArray[np.uint8]:
        """A dense uint8 grid (shape) of DENSE_UNKNOWN / DENSE_FREE / DENSE_OCCUPIED codes."""
        state = np.full(tuple(int(x) for x in self.shape), K.DENSE_UNKNOWN, dtype=np.uint8)
        vox, vals = self.known_voxels()
        state[vox[:, 0], vox[:, 1], vox[:, 2]] = np.where(
            vals >= self.params.threshold_q, K.DENSE_OCCUPIED, K.DENSE_FREE
        )
        return state

    def ground_height(self, x: ArrayLike, y: ArrayLike) -> NDArray[np.float64]:
        """Top (m) of the highest occupied voxel in the columns at metric (x, y); NaN where none."""
        from .raycast import raycast

        xs, ys = np.broadcast_arrays(np.atleast_1d(np.asarray(x, float)), np.atleast_1d(np.asarray(y, float)))
        top = self.upper[2] + self.resolution
        origins = np.stack([xs, ys, np.full(xs.shape, top)], axis=-1).reshape(-1, 3)
        dirs = np.tile([0.0, 0.0, -1.0], (len(origins), 1))
        pts, hit = raycast(self, origins, dirs, max_range=-1.0, entry=True)
        out = np.where(hit, pts[:, 2], np.nan)
        return np.asarray(out.reshape(xs.shape), dtype=np.float64)

    def __repr__(self) -> str:
        return (
            f"VoxelGrid(resolution={self.resolution}, lower={self.lower.tolist()}, shape={self.shape.tolist()}, "
            f"blocks={self.n_blocks}, occupied={self.n_occupied})"
        )


def _setdiff_rows(a: NDArray[np.int64], b: NDArray[np.int64]) -> NDArray[np.int64]:
    """Rows of a (unique) not in b (unique), for int64 (N, 3) arrays."""
    dt = np.dtype((np.void, a.dtype.itemsize * 3))
    av = np.ascontiguousarray(a).view(dt).ravel()
    bv = np.ascontiguousarray(b).view(dt).ravel()
    return np.asarray(a[~np.isin(av, bv)], dtype=np.int64)
