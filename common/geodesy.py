"""WGS84 geodetic coordinates <-> the map's local ENU frame.

The world frame of semmap is local East-North-Up (metres) about a map origin given as WGS84
latitude/longitude (degrees) and an ellipsoidal height (metres). Conversions are pymap3d's.

Heights always carry their reference (:class:`HeightRef`):

- ``ellipsoid``: above the WGS84 ellipsoid (GNSS receivers, ROS NavSatFix);
- ``amsl``: above mean sea level (the geoid). Converted with a constant geoid undulation ``N``
  (``h_ellipsoid = h_amsl + N``) held by the origin: over the few kilometres a flight covers the geoid
  varies by centimetres, and no geoid model ships with semmap. ``N`` is 0 unless configured;
- ``takeoff``: above the take-off point (DJI ``rel_alt``, ``OSD.height``). Converting it needs the
  ellipsoidal height of the ground at the take-off point, which the terrain grid supplies
  (:meth:`common.voxels.VoxelGrid.ground_height`).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
import pymap3d
from numpy.typing import ArrayLike, NDArray

from .choices import parse_member

__all__ = ["GeoError", "GeoOrigin", "HeightRef"]

F64 = NDArray[np.float64]


class GeoError(ValueError):
    """A coordinate or height that cannot be converted (bad range, missing reference data)."""


class HeightRef(enum.Enum):
    """What a height is measured from."""

    ELLIPSOID = "ellipsoid"
    AMSL = "amsl"
    TAKEOFF = "takeoff"

    @classmethod
    def parse(cls, value: str | HeightRef) -> HeightRef:
        """Accept an enum member or its string value; name the bad value otherwise."""
        return parse_member(cls, value, "alt_ref", GeoError)


def _as_f64(name: str, value: ArrayLike) -> F64:
    arr = np.atleast_1d(np.asarray(value, dtype=np.float64))
    if arr.ndim != 1:
        msg = f"{name} must be a scalar or a 1-D array, got shape {arr.shape}"
        raise GeoError(msg)
    return arr


@dataclass(frozen=True)
class GeoOrigin:
    """The map origin: WGS84 ``lat``, ``lon`` (degrees) and ellipsoidal height ``h`` (metres).

    ``geoid_undulation`` (metres) is the geoid height ``N`` used for ``amsl`` heights.
    """

    lat: float
    lon: float
    h: float = 0.0
    geoid_undulation: float = 0.0

    def __post_init__(self) -> None:
        for name in ("lat", "lon", "h", "geoid_undulation"):
            if not np.isfinite(getattr(self, name)):
                msg = f"origin {name} must be finite, got {getattr(self, name)!r}"
                raise GeoError(msg)
        if abs(self.lat) > 90.0:
            msg = f"origin lat must be within [-90, 90] degrees, got {self.lat!r}"
            raise GeoError(msg)
        if abs(self.lon) > 180.0:
            msg = f"origin lon must be within [-180, 180] degrees, got {self.lon!r}"
            raise GeoError(msg)

    def height_to_ellipsoid(
        self,
        h: ArrayLike,
        ref: str | HeightRef,
        *,
        takeoff_h: float | None = None,
    ) -> F64:
        """Heights (metres, reference ``ref``) -> heights above the WGS84 ellipsoid (metres).

        ``takeoff_h`` is the ellipsoidal height of the take-off point, required for ``takeoff``.
        """
        heights = _as_f64("h", h)
        kind = HeightRef.parse(ref)
        if kind is HeightRef.ELLIPSOID:
            return heights
        if kind is HeightRef.AMSL:
            return heights + self.geoid_undulation
        if takeoff_h is None or not np.isfinite(takeoff_h):
            msg = f"a take-off relative height needs the take-off point's ellipsoidal height, got {takeoff_h!r}"
            raise GeoError(msg)
        return heights + float(takeoff_h)

    def to_enu(self, lat: ArrayLike, lon: ArrayLike, h: ArrayLike) -> F64:
        """WGS84 degrees and ellipsoidal metres (N,) -> ENU metres (N, 3) about this origin."""
        lat_a, lon_a, h_a = _as_f64("lat", lat), _as_f64("lon", lon), _as_f64("h", h)
        lat_a, lon_a, h_a = np.broadcast_arrays(lat_a, lon_a, h_a)
        if not (np.all(np.isfinite(lat_a)) and np.all(np.isfinite(lon_a)) and np.all(np.isfinite(h_a))):
            msg = "lat, lon and h must be finite"
            raise GeoError(msg)
        if np.any(np.abs(lat_a) > 90.0):
            bad = lat_a[np.abs(lat_a) > 90.0][0]
            msg = f"lat must be within [-90, 90] degrees, got {bad!r}"
            raise GeoError(msg)
        e, n, u = pymap3d.geodetic2enu(lat_a, lon_a, h_a, self.lat, self.lon, self.h)
        return np.stack([np.asarray(e), np.asarray(n), np.asarray(u)], axis=-1).astype(np.float64)

    def to_geodetic(self, enu: ArrayLike) -> tuple[F64, F64, F64]:
        """ENU metres (N, 3) or (3,) -> (lat, lon, h): WGS84 degrees and ellipsoidal metres, each (N,)."""
        pts = np.asarray(enu, dtype=np.float64)
        if pts.ndim == 1:
            pts = pts[None, :]
        if pts.ndim != 2 or pts.shape[1] != 3:
            msg = f"enu must have shape (N, 3), got {pts.shape}"
            raise GeoError(msg)
        if not np.all(np.isfinite(pts)):
            msg = "enu must be finite"
            raise GeoError(msg)
        lat, lon, h = pymap3d.enu2geodetic(pts[:, 0], pts[:, 1], pts[:, 2], self.lat, self.lon, self.h)
        return (
            np.atleast_1d(np.asarray(lat, dtype=np.float64)),
            np.atleast_1d(np.asarray(lon, dtype=np.float64)),
            np.atleast_1d(np.asarray(h, dtype=np.float64)),
        )
