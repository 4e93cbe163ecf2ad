"""The preview picture of a map: north up, metres to scale, over the bundle's overview if there is one.

Polygons are given in WGS84 and drawn in a local ENU frame: the bundle's (its ``overview.png``
covers ``overview_extent`` metres about the bundle origin) or, without a bundle, one about the
map's centre with a plain background sized to the map plus a margin. Truth (red) and map (green)
are outlined; a scale bar and a legend say what is what (top and bottom left), the title is at the
bottom right, clear of the caption that a simulated bundle's overview has at its bottom left.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry import Polygon

from common.geodesy import GeoOrigin
from common.geopolygons import lonlat_to_enu

__all__ = ["Background", "draw_preview"]

U8 = NDArray[np.uint8]


class Background:
    """An image of the ground, north up, spanning x0..x1, y0..y1 metres ENU about ``origin``."""

    def __init__(self, image: U8, origin: GeoOrigin, extent: tuple[float, float, float, float]) -> None:
        self.image, self.origin, self.extent = image, origin, extent

    @classmethod
    def from_file(cls, path: Path, origin: GeoOrigin, extent: tuple[float, float, float, float]) -> Background | None:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        return None if img is None else cls(np.asarray(img, np.uint8), origin, extent)


def draw_preview(
    layers: Sequence[tuple[Sequence[Polygon], tuple[int, int, int], str]],
    *,
    background: Background | None = None,
    size: int = 1000,
    title: str = "",
) -> U8:
    """A BGR picture (size x size) of ``layers``: (polygons in lon/lat, BGR colour, legend)."""
    polys_all = [p for polys, _, _ in layers for p in polys]
    if background is not None:
        origin = background.origin
        x0, x1, y0, y1 = background.extent
        img = cv2.resize(background.image, (size, size), interpolation=cv2.INTER_AREA)
    else:
        if polys_all:
            minx, miny, maxx, maxy = shapely.total_bounds(polys_all)
            origin = GeoOrigin((miny + maxy) / 2, (minx + maxx) / 2, 0.0)
        else:
            origin = GeoOrigin(0.0, 0.0, 0.0)
        enu = [lonlat_to_enu(p, origin) for p in polys_all]
        half = max([50.0] + [max(abs(c) for c in e.bounds) * 1.15 for e in enu])
        x0, x1, y0, y1 = -half, half, -half, half
        img = np.full((size, size, 3), 40, np.uint8)
    kx, ky = size / (x1 - x0), size / (y1 - y0)

    def px(xy: NDArray[np.float64]) -> NDArray[np.int32]:
        return np.round(np.column_stack([(xy[:, 0] - x0) * kx, (y1 - xy[:, 1]) * ky]) * 16).astype(np.int32)

    for row, (polys, colour, label) in enumerate(layers):
        for p in polys:
            e = lonlat_to_enu(p, origin)
            cv2.polylines(img, [px(np.asarray(e.exterior.coords))], True, colour, 2, cv2.LINE_AA, 4)
            for hole in e.interiors:
                cv2.polylines(img, [px(np.asarray(hole.coords))], True, colour, 1, cv2.LINE_AA, 4)
        cv2.putText(img, label, (10, 25 + 22 * row), cv2.FONT_HERSHEY_SIMPLEX, 0.7, colour, 2, cv2.LINE_AA)
    bar = 10 ** np.floor(np.log10((x1 - x0) / 4))
    cv2.line(img, (10, size - 30), (10 + round(bar * kx), size - 30), (255, 255, 255), 3)
    cv2.putText(img, f"{bar:.0f} m", (10, size - 38), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
    if title:  # bottom right: a bundle's overview has its own caption at the bottom left
        (w, _), _ = cv2.getTextSize(title, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
        cv2.putText(img, title, (max(10, size - 10 - w), size - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
    return np.asarray(img, dtype=np.uint8)
