"""The preview picture of a map: north up, metres to scale, over the bundle's overview if there is one.

Shapes are given in WGS84 (lon, lat) and drawn in a local ENU frame: the bundle's (its
``overview.png`` covers ``overview_extent`` metres about the bundle origin) or, without an
overview, one about the shapes' centre with a plain background sized to them plus a margin.
Polygons are outlined (a layer may also fill them lightly), lines drawn as polylines; a scale bar
and a legend say what is what (top and bottom left), the title is at the bottom right, clear of
the caption that a simulated bundle's overview has at its bottom left.

A simulated bundle's overview already shows the flight track (yellow) and the camera footprints
(cyan); without one, the callers draw what the run knows in the same colours: the coverage (the
union of the footprints, ``<label>.coverage.geojson``) and the track of the bundle's telemetry
(:func:`bundle_track`).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry import LineString, Polygon

from common.bundle import Bundle
from common.geodesy import GeoOrigin
from common.geopolygons import lonlat_line_to_enu, lonlat_to_enu

__all__ = [
    "COVERAGE",
    "MAP_COLOURS",
    "TRACK",
    "TRUTH",
    "Background",
    "Layer",
    "bundle_track",
    "draw_preview",
    "scale_bar_m",
]

log = logging.getLogger(__name__)
U8 = NDArray[np.uint8]
BGR = tuple[int, int, int]
TRACK: BGR = (0, 255, 255)  # yellow, as the simulator's overview draws the flight
COVERAGE: BGR = (255, 255, 0)  # cyan, as the overview draws the camera footprints
TRUTH: BGR = (0, 0, 255)  # red
# the maps, one colour a label in turn: green, blue, magenta, white; each far from the track's,
# the footprints' and the truth's colours (the third was orange, hard to tell from the yellow track)
MAP_COLOURS: tuple[BGR, ...] = ((0, 220, 0), (255, 90, 0), (255, 0, 255), (255, 255, 255))


def scale_bar_m(width_m: float) -> float:
    """The scale bar's length for a picture ``width_m`` metres wide: the longest 1, 2 or 5 times a
    power of ten metres that is at most a quarter of the width (a tenth of it at least)."""
    if not width_m > 0:
        msg = f"width_m must be positive, got {width_m}"
        raise ValueError(msg)
    power = 10.0 ** np.floor(np.log10(width_m / 4))
    return float(max(step * power for step in (1, 2, 5) if step * power <= width_m / 4 * (1 + 1e-9)))


class Background:
    """An image of the ground, north up, spanning x0..x1, y0..y1 metres ENU about ``origin``."""

    def __init__(self, image: U8, origin: GeoOrigin, extent: tuple[float, float, float, float]) -> None:
        self.image, self.origin, self.extent = image, origin, extent

    @classmethod
    def from_file(cls, path: Path, origin: GeoOrigin, extent: tuple[float, float, float, float]) -> Background | None:
        """The picture in ``path`` (a bundle's overview); None, with a warning naming the file, where
        it does not decode (cut, damaged, no image): an optional picture, so the preview goes on
        without it, as for a bundle without one (until 2026-12-24 without a word)."""
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            log.warning("the overview %s does not decode as an image (damaged?): the preview is drawn without it", path)
            return None
        return cls(np.asarray(img, np.uint8), origin, extent)


@dataclass(frozen=True)
class Layer:
    """Shapes in (lon, lat) drawn in ``colour`` under ``label``; ``fill``: the opacity (0..1) of a
    fill under the polygons' outlines (0: outlines only)."""

    shapes: Sequence[Polygon | LineString]
    colour: BGR
    label: str
    fill: float = 0.0


def bundle_track(bundle: Bundle) -> LineString | None:
    """The drone's positions during the bundle's video, from its telemetry, as a (lon, lat) line;
    every fix when fewer than two fall in the video; None without two fixes or without readable
    telemetry (said in the log). A fix is placed in time as the replay places it (its stamp, else
    the video start plus its ``t_video``), shifted by the bundle's clock offset."""
    from common.telemetry import Clock, TelemetryError, apply_utc_offset, read_track

    try:
        track = read_track(bundle.telemetry)
        if track.clock is Clock.LOCAL and bundle.utc_offset_s is not None:
            track = apply_utc_offset(track, bundle.utc_offset_s)
    except TelemetryError as err:
        log.warning("no flight track in the preview: %s", err)
        return None
    t_video = np.where(np.isfinite(track.t_video), track.t_video, np.nan)
    stamp = np.where(track.stamp_ns >= 0, track.stamp_ns.astype(np.float64), bundle.video_start_ns + t_video * 1e9)
    t = (stamp - bundle.clock_offset_s * 1e9 - bundle.video_start_ns) / 1e9  # seconds into the video
    fix = track.has_fix
    during = fix & (t >= -1.0 / bundle.fps) & (t <= bundle.frames / bundle.fps)
    keep = during if during.sum() >= 2 else fix
    if keep.sum() < 2:
        return None
    return LineString(np.column_stack([track.lon[keep], track.lat[keep]]))


def _enu(shape: Polygon | LineString, origin: GeoOrigin) -> Polygon | LineString:
    return lonlat_to_enu(shape, origin) if isinstance(shape, Polygon) else lonlat_line_to_enu(shape, origin)


def draw_preview(
    layers: Sequence[Layer | tuple[Sequence[Polygon], BGR, str]],
    *,
    background: Background | None = None,
    size: int = 1000,
    title: str = "",
) -> U8:
    """A BGR picture (size x size) of ``layers`` (a :class:`Layer` or (polygons, colour, legend)),
    drawn in their order (the last on top), their legends in that order."""
    ls = [x if isinstance(x, Layer) else Layer(*x) for x in layers]
    shapes_all = [s for x in ls for s in x.shapes if not s.is_empty]
    if background is not None:
        origin = background.origin
        x0, x1, y0, y1 = background.extent
        img = cv2.resize(background.image, (size, size), interpolation=cv2.INTER_AREA)
    else:
        if shapes_all:
            minx, miny, maxx, maxy = shapely.total_bounds(shapes_all)
            origin = GeoOrigin((miny + maxy) / 2, (minx + maxx) / 2, 0.0)
        else:
            origin = GeoOrigin(0.0, 0.0, 0.0)
        enu = [_enu(s, origin) for s in shapes_all]
        half = max([50.0] + [max(abs(c) for c in e.bounds) * 1.15 for e in enu])
        x0, x1, y0, y1 = -half, half, -half, half
        img = np.full((size, size, 3), 40, np.uint8)
    kx, ky = size / (x1 - x0), size / (y1 - y0)

    def px(xy: NDArray[np.float64]) -> NDArray[np.int32]:
        return np.round(np.column_stack([(xy[:, 0] - x0) * kx, (y1 - xy[:, 1]) * ky]) * 16).astype(np.int32)

    for row, layer in enumerate(ls):
        drawn = [_enu(s, origin) for s in layer.shapes if not s.is_empty]
        polys = [e for e in drawn if isinstance(e, Polygon)]
        if layer.fill > 0 and polys:
            rings = [px(np.asarray(r.coords)) for e in polys for r in (e.exterior, *e.interiors)]
            filled = img.copy()
            cv2.fillPoly(filled, rings, layer.colour, cv2.LINE_AA, 4)  # holes (and overlaps) stay open
            img = cv2.addWeighted(filled, layer.fill, img, 1.0 - layer.fill, 0.0)
        for e in drawn:
            if isinstance(e, LineString):
                cv2.polylines(img, [px(np.asarray(e.coords))], False, layer.colour, 2, cv2.LINE_AA, 4)
                continue
            cv2.polylines(img, [px(np.asarray(e.exterior.coords))], True, layer.colour, 2, cv2.LINE_AA, 4)
            for hole in e.interiors:
                cv2.polylines(img, [px(np.asarray(hole.coords))], True, layer.colour, 1, cv2.LINE_AA, 4)
        cv2.putText(img, layer.label, (10, 25 + 22 * row), cv2.FONT_HERSHEY_SIMPLEX, 0.7, layer.colour, 2,
                    cv2.LINE_AA)  # fmt: skip
    bar = scale_bar_m(x1 - x0)
    cv2.line(img, (10, size - 30), (10 + round(bar * kx), size - 30), (255, 255, 255), 3)
    cv2.putText(img, f"{bar:g} m", (10, size - 38), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
    if title:  # bottom right: a bundle's overview has its own caption at the bottom left
        (w, _), _ = cv2.getTextSize(title, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
        cv2.putText(img, title, (max(10, size - 10 - w), size - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
    return np.asarray(img, dtype=np.uint8)
