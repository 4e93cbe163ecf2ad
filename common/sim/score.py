"""`semmap score`: compare predicted regions with the truth, in square metres of a local metric frame.

Both files (GeoJSON or KML, WGS84 lon/lat) are projected to a local ENU frame about the centre of the
truth's bounding box (never measured in degrees); then: intersection over union, precision (the
share of the prediction inside the truth), recall (the share of the truth predicted), both areas,
and the mean distance between the boundaries (symmetric: the mean over points sampled every 0.5 m
along each boundary of their distance to the other boundary).
"""

from __future__ import annotations

import json
import math
import warnings
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon, shape
from shapely.geometry.base import BaseGeometry

from common.documents import json_loads
from common.geodesy import GeoOrigin
from common.geopolygons import lonlat_to_enu

__all__ = ["Score", "ScoreError", "read_regions", "score_files", "score_regions"]

KML_NS = "{http://www.opengis.net/kml/2.2}"
GEOMETRY_TYPES = ("Point", "MultiPoint", "LineString", "MultiLineString", "Polygon", "MultiPolygon",
                  "GeometryCollection")  # fmt: skip


class ScoreError(ValueError):
    """A region file that cannot be read (names the file and what is wrong)."""


@dataclass(frozen=True)
class Score:
    iou: float
    precision: float
    recall: float
    truth_area_m2: float
    pred_area_m2: float
    intersection_m2: float
    boundary_distance_m: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def _polys(geom: BaseGeometry) -> list[Polygon]:
    if isinstance(geom, Polygon):
        return [geom]
    if isinstance(geom, MultiPolygon):
        return list(geom.geoms)
    if hasattr(geom, "geoms"):
        return [p for g in geom.geoms for p in _polys(g)]
    return []


def _kml_ring(text: str | None, path: Path) -> list[tuple[float, float]]:
    pts = []
    for tup in (text or "").split():
        parts = tup.split(",")
        try:
            lon, lat = float(parts[0]), float(parts[1])
        except (IndexError, ValueError):
            lon = lat = math.nan
        if not (math.isfinite(lon) and math.isfinite(lat)):  # a NaN first vertex: GEOS's "not closed" traceback
            msg = f"{path}: bad KML coordinate tuple {tup!r} (expected lon,lat[,alt] of finite numbers)"
            raise ScoreError(msg) from None
        pts.append((lon, lat))
    return pts


def _checked(polys: list[Polygon], path: Path, where: str) -> list[Polygon]:
    """``polys`` if every vertex is a finite WGS84 lon, lat (|lon| <= 180, |lat| <= 90), else a
    :class:`ScoreError` naming ``path``, ``where`` (the feature or polygon) and the first bad vertex."""
    for poly in polys:
        for ring in (poly.exterior, *poly.interiors):
            ll = np.asarray(ring.coords, dtype=np.float64)[:, :2]
            bad = ~(np.isfinite(ll).all(axis=1) & (np.abs(ll[:, 0]) <= 180.0) & (np.abs(ll[:, 1]) <= 90.0))
            if bad.any():
                lon, lat = (float(v) for v in ll[int(np.argmax(bad))])
                msg = (f"{path}: {where}: a vertex is not a WGS84 lon, lat within +-180, +-90 degrees: "
                       f"lon {lon!r}, lat {lat!r}")  # fmt: skip
                raise ScoreError(msg)
    return polys


def read_regions(path: str | Path) -> list[Polygon]:
    """Polygons (lon, lat) of a GeoJSON (Feature, FeatureCollection or geometry) or a KML file;
    :class:`ScoreError` naming the file (and the feature or polygon) for anything else."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as err:
        msg = f"could not read {p}: {err}"
        raise ScoreError(msg) from err
    except UnicodeDecodeError as err:
        msg = f"{p}: not a text file (GeoJSON or KML): {err}"
        raise ScoreError(msg) from err
    if p.suffix.lower() == ".kml" or text.lstrip().startswith("<"):
        try:
            root = ET.fromstring(text)
        except ET.ParseError as err:
            msg = f"{p}: not valid KML: {err}"
            raise ScoreError(msg) from err
        out = []
        for i, poly in enumerate(root.iter(f"{KML_NS}Polygon")):
            outer = poly.find(f"{KML_NS}outerBoundaryIs/{KML_NS}LinearRing/{KML_NS}coordinates")
            if outer is None:
                msg = f"{p}: a Polygon without outerBoundaryIs/LinearRing/coordinates"
                raise ScoreError(msg)
            holes = [
                _kml_ring(h.text, p)
                for h in poly.findall(f"{KML_NS}innerBoundaryIs/{KML_NS}LinearRing/{KML_NS}coordinates")
            ]
            try:
                with warnings.catch_warnings():  # shapely warns of a NaN coordinate: _checked names it
                    warnings.simplefilter("ignore", RuntimeWarning)
                    polygon = Polygon(_kml_ring(outer.text, p), holes)
            except (ValueError, shapely.errors.GEOSException) as err:  # "requires at least 4 coordinates."
                msg = f"{p}: Polygon {i}: bad ring: {err}"
                raise ScoreError(msg) from err
            out += _checked([polygon], p, f"Polygon {i}")
        return out
    try:
        doc = json_loads(text)
    except json.JSONDecodeError as err:
        msg = f"{p}: not valid JSON: line {err.lineno}: {err.msg}"
        raise ScoreError(msg) from err
    except ValueError as err:  # a number of over 4,300 digits, nesting too deep (json_loads)
        msg = f"{p}: not JSON Python reads: {err}"
        raise ScoreError(msg) from err
    kind = doc.get("type") if isinstance(doc, dict) else None
    if kind not in ("FeatureCollection", "Feature", *GEOMETRY_TYPES):
        got = f"'type' {kind!r}" if isinstance(doc, dict) else f"a JSON {type(doc).__name__}"
        msg = f"{p}: not a GeoJSON FeatureCollection, Feature or geometry, nor a KML file of regions (got {got})"
        raise ScoreError(msg)
    feats = doc.get("features") if kind == "FeatureCollection" else [doc]
    if not isinstance(feats, list | None):
        msg = f"{p}: 'features' must be a list, got {type(feats).__name__}"
        raise ScoreError(msg)
    out = []
    for i, f in enumerate(feats or []):
        if not isinstance(f, dict):
            msg = f"{p}: feature {i}: not a GeoJSON object, got {f!r:.40}"
            raise ScoreError(msg)
        geom = f.get("geometry") if f.get("type") == "Feature" else f
        if geom is None:
            continue
        if not isinstance(geom, dict) or geom.get("type") not in GEOMETRY_TYPES:
            got = f"'type' {geom.get('type')!r}" if isinstance(geom, dict) else f"{geom!r:.40}"
            msg = f"{p}: feature {i}: not a GeoJSON geometry (got {got})"
            raise ScoreError(msg)
        try:
            with warnings.catch_warnings():  # shapely warns of a NaN coordinate: _checked names it
                warnings.simplefilter("ignore", RuntimeWarning)
                polys = _polys(shape(geom))
        # Overflow: a coordinate 1e400; KeyError: a geometry without "coordinates" (or "geometries"); IndexError:
        # coordinates of "" or []
        except (
            ValueError, TypeError, AttributeError, OverflowError, KeyError, IndexError, shapely.errors.GEOSException
        ) as err:  # fmt: skip
            msg = f"{p}: feature {i}: bad geometry: {err}"
            raise ScoreError(msg) from err
        out += _checked(polys, p, f"feature {i}")
    return out


def _centre(polys: list[Polygon]) -> GeoOrigin:
    """The middle of the polygons' extent, with longitudes taken about the first vertex's: regions
    cut at the antimeridian (parts at +179.99 and -179.99) are together, not a globe apart."""
    ll = np.concatenate([np.asarray(p.exterior.coords, dtype=np.float64)[:, :2] for p in polys])
    lon = ll[:, 0]
    if lon.max() - lon.min() > 180.0:
        lon = (lon - lon[0] + 180.0) % 360.0 - 180.0 + lon[0]
    mid = float(lon.min() + lon.max()) / 2
    if abs(mid) > 180.0:
        mid = (mid + 180.0) % 360.0 - 180.0
    return GeoOrigin(float(ll[:, 1].min() + ll[:, 1].max()) / 2, mid, 0.0)


def _to_local(polys: list[Polygon], origin: GeoOrigin) -> BaseGeometry:
    local = [lonlat_to_enu(p, origin).buffer(0) for p in polys]
    return shapely.union_all(local) if local else Polygon()


def _boundary_distance(a: BaseGeometry, b: BaseGeometry, step: float = 0.5) -> float:
    if a.is_empty or b.is_empty:
        return math.nan

    def sample(g: BaseGeometry) -> list[shapely.Point]:
        line = g.boundary
        n = max(int(line.length / step), 4)
        return [line.interpolate(i / n, normalized=True) for i in range(n)]

    ba, bb = a.boundary, b.boundary
    da = [bb.distance(pt) for pt in sample(a)]
    db = [ba.distance(pt) for pt in sample(b)]
    return float(np.mean(da + db))


def score_regions(truth: list[Polygon], pred: list[Polygon], within: list[Polygon] | None = None) -> Score:
    """Scores of predicted vs true polygons (lon, lat); with ``within`` (lon, lat polygons, e.g.
    the union of the camera footprints), both are first cut to that area: the score of what was
    seen, which separates detection errors from places never looked at."""
    if not truth:
        msg = "the truth holds no polygon"
        raise ScoreError(msg)
    origin = _centre(truth)
    t = _to_local(truth, origin)
    p = _to_local(pred, origin)
    if within is not None:
        area = _to_local(within, origin)
        t, p = t.intersection(area), p.intersection(area)
    inter = t.intersection(p).area if not p.is_empty else 0.0
    union = t.union(p).area
    return Score(
        iou=inter / union if union > 0 else 0.0,
        precision=inter / p.area if p.area > 0 else 0.0,
        recall=inter / t.area if t.area > 0 else 0.0,
        truth_area_m2=float(t.area),
        pred_area_m2=float(p.area),
        intersection_m2=float(inter),
        boundary_distance_m=_boundary_distance(t, p),
    )


def score_files(truth: str | Path, pred: str | Path, within: str | Path | None = None) -> Score:
    """Scores of two region files; ``within``: a third file whose polygons bound the comparison."""
    return score_regions(read_regions(truth), read_regions(pred), None if within is None else read_regions(within))
