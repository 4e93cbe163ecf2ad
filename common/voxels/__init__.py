"""Occupancy voxel grid of the terrain, OctoMap-compatible files, and the batched DDA raycaster."""

from .errors import BtFormatError, VoxelError
from .grid import LOGODDS_SCALE, OccupancyParams, VoxelGrid
from .io import load_npz, read_bt, save_npz, write_bt
from .raycast import RayHits, Unknown, cast_rays, cast_rays_dense, raycast
from .terrain import flat_ground, heightmap_ground, point_cloud_grid, sample_heightmap

__all__ = [
    "LOGODDS_SCALE",
    "BtFormatError",
    "OccupancyParams",
    "RayHits",
    "Unknown",
    "VoxelError",
    "VoxelGrid",
    "cast_rays",
    "cast_rays_dense",
    "flat_ground",
    "heightmap_ground",
    "load_npz",
    "point_cloud_grid",
    "raycast",
    "read_bt",
    "sample_heightmap",
    "save_npz",
    "write_bt",
]
