"""The projector's world: the terrain voxel grid and the geographic origin of its metric frame.

Given a bundle (``--bundle``: its ``terrain.npz`` or ``.bt`` and its origin) or a terrain file and
an origin, the world is fixed at start. Without terrain the ground is flat at the take-off height:
its grid (:func:`flat_grid`, which the fix does not change) is built at start, before the projector
declares itself alive, so that a grid the settings cannot make stops the start with the settings
named; the world is made from it at the first position fix, with its origin there and the ground at
that fix's ellipsoidal height minus its height above take-off (``rel_alt``) or at ``ground_h``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from common.bundle import load_bundle
from common.config import ConfigError
from common.geodesy import GeoOrigin
from common.messages import Gps
from common.voxels import VoxelError, VoxelGrid, flat_ground, load_npz, read_bt

from .settings import ProjectorSettings
from .sync import Pose

__all__ = ["World", "flat_grid", "flat_ground_of", "load_world"]

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class World:
    origin: GeoOrigin
    grid: VoxelGrid
    takeoff_h: float | None  # ellipsoidal height (m) of the take-off ground, for `takeoff` heights

    def camera_in_world(self, pose: Pose) -> F64:
        """The camera position (3,) in the grid's ENU frame."""
        h = self.origin.height_to_ellipsoid(pose.alt, pose.alt_ref, takeoff_h=self.takeoff_h)[0]
        return np.asarray(self.origin.to_enu(pose.lat, pose.lon, h)[0], dtype=np.float64)

    def to_geodetic(self, enu: F64) -> F64:
        """ENU points (N, 3) -> rows of (lat, lon, ellipsoidal h)."""
        lat, lon, h = self.origin.to_geodetic(enu)
        return np.column_stack([lat, lon, h])


def _read_grid(path: Path) -> VoxelGrid:
    return read_bt(path, keep_free=False) if path.suffix.lower() == ".bt" else load_npz(path)


def load_world(s: ProjectorSettings) -> World | None:
    """The configured world, or ``None`` for flat ground made at the first fix."""
    if s.bundle:
        b = load_bundle(s.bundle)
        terrain = Path(s.terrain) if s.terrain else b.terrain
        if terrain is None:
            return None
        takeoff = b.meta.get("takeoff", {}).get("h_ellipsoid")
        return World(b.origin, _read_grid(terrain), None if takeoff is None else float(takeoff))
    if s.terrain:
        if not s.origin:
            raise ConfigError("projector.terrain needs projector.origin (LAT,LON,H of the grid's frame)")
        lat, lon, h, n = s.origin_tuple()
        return World(GeoOrigin(lat, lon, h, n), _read_grid(Path(s.terrain)), s.ground_h)
    return None


def flat_ground_of(first: Gps, s: ProjectorSettings) -> tuple[GeoOrigin, float]:
    """The origin and ground height of flat ground about the first fix (quick); ``ConfigError`` if
    the fix cannot tell where the ground is. The world is then ``World(origin, flat_grid(s), ground)``."""
    probe = GeoOrigin(first.lat, first.lon, 0.0, s.geoid_undulation)
    if s.ground_h is not None:
        ground = float(s.ground_h)
    elif first.rel_alt is not None and first.alt_ref != "takeoff":
        ground = float(probe.height_to_ellipsoid(first.alt, first.alt_ref)[0]) - first.rel_alt
    else:
        msg = (f"drone {first.drone}: no terrain, no ground_h and no rel_alt in the first fix: "
               "cannot tell where the ground is")  # fmt: skip
        raise ConfigError(msg)
    return GeoOrigin(first.lat, first.lon, ground, s.geoid_undulation), ground


def flat_grid(s: ProjectorSettings) -> VoxelGrid:
    """Flat ground at height 0 over +-``flat_extent_m`` at ``flat_resolution_m`` (about a second for
    the default 2 x 2 km at 1 m); ``ConfigError`` naming both settings if no grid can be made so."""
    e = s.flat_extent_m
    try:
        return flat_ground(0.0, (-e, e), (-e, e), s.flat_resolution_m, z_top=1000.0)
    except (VoxelError, MemoryError) as err:
        msg = (f"projector.flat_extent_m {e!r} with projector.flat_resolution_m {s.flat_resolution_m!r}: "
               f"cannot make the flat ground ({type(err).__name__}: {err})")  # fmt: skip
        raise ConfigError(msg) from err
