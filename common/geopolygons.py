"""Polygons between the local ENU frame (metres) and WGS84 (lon, lat degrees).

GeoJSON and KML want longitude first, exteriors counter-clockwise and holes clockwise; areas and
distances are measured in ENU, never in degrees.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray
from shapely.geometry import LineString, Polygon
from shapely.geometry.polygon import orient

from .geodesy import GeoOrigin

__all__ = ["enu_to_lonlat", "lonlat_line_to_enu", "lonlat_to_enu"]

HeightFn = Callable[[NDArray[np.float64], NDArray[np.float64]], NDArray[np.float64]]


def enu_to_lonlat(poly: Polygon, origin: GeoOrigin, height: HeightFn | None = None) -> Polygon:
    """An ENU polygon (x, y metres) -> (lon, lat) degrees, exterior counter-clockwise, holes clockwise.

    ``height(x, y)`` gives each vertex's ENU height (the terrain): the vertices are then
    (lon, lat, h) with ``h`` the ellipsoidal height (GeoJSON's optional third coordinate). Without
    it they are (lon, lat) at the origin's height.
    """

    def ring(coords: object) -> list[tuple[float, ...]]:
        xy = np.asarray(coords, dtype=np.float64)[:, :2]
        z = height(xy[:, 0], xy[:, 1]) if height is not None else np.zeros(len(xy))
        lat, lon, h = origin.to_geodetic(np.column_stack([xy, z]))
        if height is None:
            return list(zip(lon.tolist(), lat.tolist(), strict=True))
        return list(zip(lon.tolist(), lat.tolist(), h.tolist(), strict=True))

    poly = orient(poly, sign=1.0)
    return Polygon(ring(poly.exterior.coords), [ring(h.coords) for h in poly.interiors])


def _coords_to_enu(coords: object, origin: GeoOrigin) -> NDArray[np.float64]:
    a = np.asarray(coords, dtype=np.float64)[:, :2]
    return origin.to_enu(a[:, 1], a[:, 0], np.full(len(a), origin.h))[:, :2]


def lonlat_to_enu(poly: Polygon, origin: GeoOrigin) -> Polygon:
    """A (lon, lat) polygon -> ENU (x, y metres), its vertices taken at the origin's height."""
    return Polygon(
        _coords_to_enu(poly.exterior.coords, origin), [_coords_to_enu(h.coords, origin) for h in poly.interiors]
    )


def lonlat_line_to_enu(line: LineString, origin: GeoOrigin) -> LineString:
    """A (lon, lat) line (a flight track) -> ENU (x, y metres), as :func:`lonlat_to_enu` does a polygon."""
    return LineString(_coords_to_enu(line.coords, origin))
