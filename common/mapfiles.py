"""The map as files: GeoJSON (RFC 7946) and KML 2.2 (simplekml), written atomically.

Polygons come as WGS84 (lon, lat) shapely polygons. Each region is written with its exterior
counter-clockwise and holes clockwise, whatever the winding it came with (a MapState's rings have
none in the contract), and a region across the antimeridian is cut in two there (RFC 7946 3.1.9:
as it comes, lon jumping from +180 to -180, a reader sees a band around the globe, clockwise):
GeoJSON one Feature per region (a MultiPolygon when cut), KML one styled Placemark per region (a
MultiGeometry when cut), ``clampToGround`` with
``tessellate`` so it drapes over the terrain, a description with its area and the contributing
drones. A file is written to a temporary name beside it, fsynced and renamed, so readers (Google
Earth's NetworkLink, a GIS) never see half a file and a failed write leaves the last good file.

simplekml builds the KML; :func:`kml_document` serialises it valid against OGC KML 2.2's schema
(``ogckml22.xsd``), which simplekml's own output is not: it numbers its ``id`` attributes from a
counter that runs on through the process (``id="1"``: not an ``xs:ID``, and another number in every
file written) and puts a Document's ``Style`` before its ``name``. Strict readers (schema
validators, some GIS importers) refuse that; Google Earth and GDAL read both.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import simplekml
from numpy.typing import NDArray
from shapely.geometry import MultiPolygon, Polygon, box, mapping
from shapely.geometry.base import BaseGeometry
from shapely.geometry.polygon import orient

from . import files
from .geodesy import GeoOrigin
from .geopolygons import lonlat_to_enu
from .messages import GeoPolygon, Source

__all__ = ["areas_m2", "file_parts", "geo_to_lonlat", "geojson_text", "kml_document", "kml_text", "write_atomic"]

STYLE = {"crowd": ("7f0000ff", "ff0000ff")}  # aabbggrr: fill, line
DEFAULT_STYLE = ("7f00a5ff", "ff00a5ff")


KML_NS = "http://www.opengis.net/kml/2.2"
GX_NS = "http://www.google.com/kml/ext/2.2"
# A Document's or Folder's children in the order of ogckml22.xsd: the feature's own elements
# (AbstractFeatureType: name ... styleUrl), its StyleSelectors, Region, ExtendedData, then the
# container's Schemas and features.
_HEAD = ("name", "visibility", "open", "address", "phoneNumber", "Snippet", "description", "Camera", "LookAt",
         "TimeStamp", "TimeSpan", "styleUrl")  # fmt: skip
_AFTER_HEAD = ("Style", "StyleMap", "Region", "Metadata", "ExtendedData", "Schema")


def _rank(el: ET.Element) -> int:
    tag = el.tag.rpartition("}")[2]
    if tag in _HEAD:
        return _HEAD.index(tag)
    if tag in _AFTER_HEAD:
        return len(_HEAD) + _AFTER_HEAD.index(tag)
    return len(_HEAD) + len(_AFTER_HEAD)  # the features (and anything else) last, in their order


def kml_document(kml: simplekml.Kml) -> str:
    """``kml`` as the text of a KML 2.2 file that validates against ``ogckml22.xsd``: the ``id``
    attributes dropped but a shared Style's (``style-1``, ``style-2`` ... in the file's order, and
    every ``styleUrl`` pointing at it), each Document's and Folder's children in the schema's order,
    each hole of a Polygon in an ``innerBoundaryIs`` of its own (simplekml put every hole's
    ``LinearRing`` in one, which the schema refuses: until 2026-12-24, a region with two holes).
    The same map gives the same text in any process."""
    ET.register_namespace("", KML_NS)
    ET.register_namespace("gx", GX_NS)
    root = ET.fromstring(kml.kml())
    styles: dict[str, str] = {}
    for el in root.iter():
        old = el.attrib.pop("id", None)
        if el.tag in (f"{{{KML_NS}}}Style", f"{{{KML_NS}}}StyleMap") and old is not None:
            styles[old] = el.attrib["id"] = f"style-{len(styles) + 1}"
    for el in root.iter(f"{{{KML_NS}}}styleUrl"):
        ref = (el.text or "").strip()
        if ref.startswith("#") and ref[1:] in styles:
            el.text = f"#{styles[ref[1:]]}"
    for polygon in root.iter(f"{{{KML_NS}}}Polygon"):  # one innerBoundaryIs a hole, as the schema has it
        at = 0
        for boundary in list(polygon):
            at += 1
            if boundary.tag == f"{{{KML_NS}}}innerBoundaryIs":
                for ring in list(boundary)[1:]:
                    boundary.remove(ring)
                    one = ET.Element(boundary.tag)
                    one.append(ring)
                    polygon.insert(at, one)
                    at += 1
    for tag in ("Document", "Folder"):
        for container in root.iter(f"{{{KML_NS}}}{tag}"):
            children = sorted(container, key=_rank)  # stable: features keep their order
            container[:] = children
    ET.indent(root, space="  ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def _sources_text(sources: Sequence[Source]) -> str:
    return ", ".join(f"{s.drone} ({s.frames} frames)" for s in sources) or "none"


def _unwrapped(coords: object, near: float) -> NDArray[np.float64]:
    """A ring's vertices with longitudes made continuous (no step over 180 degrees), the first
    within 180 degrees of ``near``."""
    a = np.array(coords, dtype=np.float64)
    a[:, 0] = np.unwrap(a[:, 0], period=360.0)
    a[:, 0] -= 360.0 * np.round((a[0, 0] - near) / 360.0)
    return a


def _shifted(coords: object, dlon: float) -> NDArray[np.float64]:
    a = np.array(coords, dtype=np.float64)
    a[:, 0] += dlon
    return a


def _polygon_parts(geom: BaseGeometry) -> list[Polygon]:
    return [g for g in getattr(geom, "geoms", [geom]) if isinstance(g, Polygon) and not g.is_empty]


def file_parts(p: Polygon) -> list[Polygon]:
    """``p`` as the files hold it: exterior counter-clockwise, holes clockwise, longitudes within
    [-180, 180]; two parts (or more) where it crosses the antimeridian, cut there (none when such
    a region has no area)."""
    lon0 = float(p.exterior.coords[0][0])
    u = Polygon(_unwrapped(p.exterior.coords, lon0), [_unwrapped(h.coords, lon0) for h in p.interiors])
    minx, _, maxx, _ = u.bounds
    if minx >= -180.0 and maxx <= 180.0:
        return [orient(u, sign=1.0)]
    parts = []
    for shift in (-360.0, 0.0, 360.0):  # the world east of +180, the world, the world west of -180
        cut = u.intersection(box(-180.0 - shift, -90.0, 180.0 - shift, 90.0))
        for q in _polygon_parts(cut):
            q = Polygon(_shifted(q.exterior.coords, shift), [_shifted(h.coords, shift) for h in q.interiors])
            parts.append(orient(q, sign=1.0))
    return parts


def _geometry(parts: list[Polygon]) -> dict[str, Any]:
    return dict(mapping(parts[0] if len(parts) == 1 else MultiPolygon(parts)))


def geojson_text(label: str, polys: Sequence[Polygon], areas: Sequence[float], sources: Sequence[Source],
                 version: int, fusion: str) -> str:  # fmt: skip
    regions = [(i + 1, file_parts(p), a) for i, (p, a) in enumerate(zip(polys, areas, strict=True))]
    features: list[dict[str, Any]] = [
        {
            "type": "Feature",
            "properties": {"label": label, "region": n, "area_m2": round(a, 2)},
            "geometry": _geometry(parts),
        }
        for n, parts, a in regions
        if parts
    ]
    doc = {
        "type": "FeatureCollection",
        "name": f"semmap {label}",
        "properties": {
            "label": label,
            "version": version,
            "fusion": fusion,
            "area_m2": round(float(sum(areas)), 2),  # 0.0 for an empty map, a number as every other
            "sources": [{"drone": s.drone, "frames": s.frames, "last_stamp_ns": s.last_stamp_ns} for s in sources],
        },
        "features": features,
    }
    return json.dumps(doc, indent=1)


def kml_text(label: str, polys: Sequence[Polygon], areas: Sequence[float], sources: Sequence[Source],
             version: int, fusion: str) -> str:  # fmt: skip
    kml = simplekml.Kml(name=f"semmap: {label}")
    kml.document.description = (f"{len(polys)} regions, {sum(areas):.0f} m2, map version {version}, "
                                f"fusion {fusion}; from {_sources_text(sources)}")  # fmt: skip
    fill, line = STYLE.get(label, DEFAULT_STYLE)
    style = simplekml.Style()
    style.polystyle.color = fill
    style.linestyle.color = line
    style.linestyle.width = 2
    for i, (p, a) in enumerate(zip(polys, areas, strict=True)):
        parts = file_parts(p)
        if not parts:
            continue
        place = kml if len(parts) == 1 else kml.newmultigeometry()
        for q in parts:
            pol = place.newpolygon(
                outerboundaryis=list(q.exterior.coords),
                innerboundaryis=[list(h.coords) for h in q.interiors],
            )
            pol.altitudemode = simplekml.AltitudeMode.clamptoground
            pol.tessellate = 1
        feature = pol if len(parts) == 1 else place
        feature.name = f"{label} {i + 1}"
        feature.style = style
        feature.description = f"{label}: {a:.0f} m2; seen by {_sources_text(sources)}"  # simplekml escapes it
    return kml_document(kml)


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` (its folder made if missing) through a temporary file of this
    writer's own, fsynced and renamed (:func:`common.files.write_atomic`)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    files.write_atomic(path, text)


def geo_to_lonlat(polys: Sequence[GeoPolygon]) -> list[Polygon]:
    """Message polygons (rows of lat, lon, h) -> shapely (lon, lat) polygons."""
    return [Polygon(g.exterior[:, 1::-1], [h[:, 1::-1] for h in g.holes]) for g in polys]


def areas_m2(polys: Sequence[Polygon]) -> list[float]:
    """Areas (m2) of (lon, lat) polygons, each measured in an ENU frame about its first vertex."""
    out = []
    for p in polys:
        lon, lat = p.exterior.coords[0][:2]
        out.append(float(lonlat_to_enu(p, GeoOrigin(lat, lon, 0.0)).area))
    return out
