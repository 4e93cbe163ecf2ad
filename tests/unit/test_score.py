"""Scoring against polygons with known answers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import simplekml
from shapely.geometry import Polygon, mapping

from common.geodesy import GeoOrigin
from common.sim.score import ScoreError, read_regions, score_files, score_regions

ORIGIN = GeoOrigin(40.63, 22.95, 0.0)


def _geo(poly_enu: Polygon) -> Polygon:
    def ring(c: object) -> list[tuple[float, float]]:
        a = np.asarray(c)
        lat, lon, _ = ORIGIN.to_geodetic(np.column_stack([a, np.zeros(len(a))]))
        return list(zip(lon, lat, strict=True))

    return Polygon(ring(poly_enu.exterior.coords), [ring(h.coords) for h in poly_enu.interiors])


def _square(x0: float, y0: float, s: float) -> Polygon:
    return Polygon([(x0, y0), (x0 + s, y0), (x0 + s, y0 + s), (x0, y0 + s)])


def test_identical_regions_score_one() -> None:
    t = [_geo(_square(0, 0, 20))]
    s = score_regions(t, t)
    assert s.iou == pytest.approx(1.0) and s.precision == pytest.approx(1.0) and s.recall == pytest.approx(1.0)
    assert s.truth_area_m2 == pytest.approx(400.0, rel=1e-6)
    assert s.boundary_distance_m == pytest.approx(0.0, abs=1e-6)


def test_shifted_squares_hand_computed() -> None:
    # 20 m squares shifted by 5 m east: overlap 15 x 20 = 300, union 500
    s = score_regions([_geo(_square(0, 0, 20))], [_geo(_square(5, 0, 20))])
    assert s.iou == pytest.approx(300 / 500, rel=1e-5)
    assert s.precision == pytest.approx(300 / 400, rel=1e-5)
    assert s.recall == pytest.approx(300 / 400, rel=1e-5)
    # a prediction inside the truth: precision 1, recall = its share
    s = score_regions([_geo(_square(0, 0, 20))], [_geo(_square(5, 5, 10))])
    assert s.precision == pytest.approx(1.0, rel=1e-6) and s.recall == pytest.approx(100 / 400, rel=1e-5)
    # boundary distance of two squares shifted by 5 m: on the shifted sides 5 m, elsewhere mixed
    assert 0 < score_regions([_geo(_square(0, 0, 20))], [_geo(_square(5, 0, 20))]).boundary_distance_m < 5


def test_holes_count_and_disjoint_prediction_scores_zero() -> None:
    ring = Polygon(_square(0, 0, 30).exterior.coords, [_square(10, 10, 10).exterior.coords])
    s = score_regions([_geo(ring)], [_geo(_square(0, 0, 30))])
    assert s.truth_area_m2 == pytest.approx(800, rel=1e-5)
    assert s.precision == pytest.approx(800 / 900, rel=1e-5) and s.recall == pytest.approx(1.0, rel=1e-6)
    far = score_regions([_geo(ring)], [_geo(_square(100, 100, 10))])
    assert far.iou == 0.0 and far.precision == 0.0 and far.recall == 0.0
    empty = score_regions([_geo(ring)], [])
    assert empty.iou == 0.0 and empty.pred_area_m2 == 0.0 and np.isnan(empty.boundary_distance_m)


def test_reads_geojson_and_kml(tmp_path: Path) -> None:
    t = _geo(_square(0, 0, 20))
    p = _geo(_square(5, 0, 20))
    (tmp_path / "t.geojson").write_text(
        json.dumps(
            {"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {}, "geometry": mapping(t)}]}
        )
    )
    kml = simplekml.Kml()
    kml.newpolygon(outerboundaryis=list(p.exterior.coords))
    kml.save(str(tmp_path / "p.kml"))
    assert len(read_regions(tmp_path / "p.kml")) == 1
    s = score_files(tmp_path / "t.geojson", tmp_path / "p.kml")
    assert s.iou == pytest.approx(0.6, rel=1e-5)


def test_bad_files_are_named(tmp_path: Path) -> None:
    (tmp_path / "bad.geojson").write_text("{ not json")
    with pytest.raises(ScoreError, match="bad.geojson: not valid JSON: line 1"):
        read_regions(tmp_path / "bad.geojson")
    (tmp_path / "bad.kml").write_text(
        '<kml xmlns="http://www.opengis.net/kml/2.2"><Polygon><outerBoundaryIs><LinearRing>'
        "<coordinates>1,2 x,y</coordinates></LinearRing></outerBoundaryIs></Polygon></kml>"
    )
    with pytest.raises(ScoreError, match="bad KML coordinate tuple 'x,y'"):
        read_regions(tmp_path / "bad.kml")


def test_regions_cut_at_the_antimeridian_are_scored_where_they_are() -> None:
    """The map files cut a region across +-180 in two; the scorer's local frame must hold both parts
    together (a frame about the extent's middle, lon 0, put them 20,000 km apart and measured them
    in a frame bent over half the globe)."""
    origin = GeoOrigin(-16.8, 179.9995, 0.0)

    def geo(poly_enu: Polygon) -> list[Polygon]:
        a = np.asarray(poly_enu.exterior.coords)
        lat, lon, _ = origin.to_geodetic(np.column_stack([a, np.zeros(len(a))]))
        whole = Polygon(zip(np.unwrap(lon, period=360.0), lat, strict=True))
        east = whole.intersection(Polygon([(0, -90), (180, -90), (180, 90), (0, 90)]))
        west = whole.intersection(Polygon([(180, -90), (360, -90), (360, 90), (180, 90)]))
        west = Polygon([(x - 360.0, y) for x, y in west.exterior.coords])
        return [east, west]

    truth = geo(_square(-50, -30, 110))
    assert min(p.bounds[0] for p in truth) < -179.99 and max(p.bounds[2] for p in truth) > 179.99  # both sides
    s = score_regions(truth, geo(_square(5, -30, 110)))  # shifted 55 m east: half overlaps
    assert s.truth_area_m2 == pytest.approx(110 * 110, rel=1e-3)
    assert s.iou == pytest.approx(55 / 165, abs=1e-3) and s.recall == pytest.approx(0.5, abs=1e-3)


@pytest.mark.parametrize(
    ("text", "got"),
    [
        ('{"frames": 10, "iou": 0.5}', "'type' None"),  # a report.json
        ("[1, 2]", "a JSON list"),
        ('{"type": "Topology"}', "'type' 'Topology'"),
    ],
)
def test_a_json_that_is_no_geojson_is_named_as_such(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, got: str
) -> None:
    """`semmap score --pred report.json` said "feature 0: bad geometry: 'NoneType' object has no
    attribute 'lower'" (shapely's words about a dict it took for a geometry)."""
    from services.cli import main

    t = _geo(_square(0, 0, 20))
    truth = tmp_path / "t.geojson"
    truth.write_text(json.dumps({"type": "Feature", "properties": {}, "geometry": mapping(t)}))
    (tmp_path / "report.json").write_text(text)
    assert main(["score", "--truth", str(truth), "--pred", str(tmp_path / "report.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"semmap score: error: {tmp_path / 'report.json'}: not a GeoJSON FeatureCollection")
    assert got in err and "lower" not in err and "Traceback" not in err


def test_a_feature_without_a_geometry_object_is_named(tmp_path: Path) -> None:
    doc = {"type": "FeatureCollection", "features": [{"type": "Feature", "geometry": None}, {"type": "Feature",
           "geometry": {"kind": "Polygon"}}]}  # fmt: skip
    (tmp_path / "f.geojson").write_text(json.dumps(doc))
    with pytest.raises(ScoreError, match=r"f.geojson: feature 1: not a GeoJSON geometry \(got 'type' None\)"):
        read_regions(tmp_path / "f.geojson")
    (tmp_path / "g.geojson").write_text(json.dumps({"type": "FeatureCollection", "features": {"a": 1}}))
    with pytest.raises(ScoreError, match="g.geojson: 'features' must be a list, got dict"):
        read_regions(tmp_path / "g.geojson")


@pytest.mark.parametrize(
    ("name", "content", "says"),
    [
        ("map.png", b"\x89PNG\r\n\x1a\n\x00\x00", r"map.png: not a text file \(GeoJSON or KML\)"),
        ("short.kml", b'<kml xmlns="http://www.opengis.net/kml/2.2"><Polygon><outerBoundaryIs><LinearRing>'
         b"<coordinates>1,2 3,4</coordinates></LinearRing></outerBoundaryIs></Polygon></kml>",
         "short.kml: Polygon 0: bad ring: A linearring requires at least 4 coordinates"),
        ("nan.geojson", b'{"type": "Polygon", "coordinates": [[[0, 0], [NaN, 1], [1, 0], [0, 0]]]}',
         "nan.geojson: feature 0: a vertex is not a WGS84 lon, lat within .*: lon nan, lat 1.0"),
        ("lat.geojson", b'{"type": "Polygon", "coordinates": [[[0, 0], [0, 100], [1, 0], [0, 0]]]}',
         "lat.geojson: feature 0: a vertex is not a WGS84 lon, lat within .*: lon 0.0, lat 100.0"),
        ("lon.kml", b'<kml xmlns="http://www.opengis.net/kml/2.2"><Polygon><outerBoundaryIs><LinearRing>'
         b"<coordinates>0,0 1,1 200,0 0,0</coordinates></LinearRing></outerBoundaryIs></Polygon></kml>",
         "lon.kml: Polygon 0: a vertex is not a WGS84 lon, lat within .*: lon 200.0, lat 0.0"),
        # an OverflowError traceback, and Python's int limit's words without the file
        ("big.geojson", b'{"type": "Polygon", "coordinates": [[[0, 0], [1' + b"0" * 400 + b', 1], [1, 0], [0, 0]]]}',
         "big.geojson: feature 0: bad geometry: int too large to convert to float"),
        ("huge.geojson", b'{"type": "Polygon", "coordinates": [[[0, 0], [1' + b"0" * 5000 + b', 1], [1, 0], [0, 0]]]}',
         r"huge.geojson: not JSON Python reads: Exceeds the limit \(4300 digits\)"),
        ("deep.geojson", b'{"type": "Polygon", "coordinates": ' + b"[" * 5000 + b"]" * 5000 + b"}",
         "deep.geojson: not JSON Python reads: nested too deep"),  # was a RecursionError traceback
        # shapely's KeyError and GEOSException (a NaN first vertex: "not a closed linestring") tracebacks
        ("nocoords.geojson", b'{"type": "Polygon"}', "nocoords.geojson: feature 0: bad geometry: 'coordinates'"),
        ("emptycoords.geojson", b'{"type": "Polygon", "coordinates": ""}',
         "emptycoords.geojson: feature 0: bad geometry: string index out of range"),
        ("open.geojson", b'{"type": "Polygon", "coordinates": [[[NaN, 0], [0, 1], [1, 0], [0, 0]]]}',
         "open.geojson: feature 0: bad geometry: IllegalArgumentException: Points of LinearRing do not form a closed"),
        ("nan.kml", b'<kml xmlns="http://www.opengis.net/kml/2.2"><Polygon><outerBoundaryIs><LinearRing>'
         b"<coordinates>0,nan 1,1 1,0 0,0</coordinates></LinearRing></outerBoundaryIs></Polygon></kml>",
         r"nan.kml: bad KML coordinate tuple '0,nan' \(expected lon,lat\[,alt\] of finite numbers\)"),
    ],
)  # fmt: skip
def test_a_region_file_that_cannot_be_regions_is_named_with_what_is_wrong(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str, content: bytes, says: str
) -> None:
    """`semmap score` (and `semmap bundle check`, `semmap process` on a bundle's truth) said only
    "'utf-8' codec can't decode byte 0x89", "A linearring requires at least 4 coordinates." or
    "lat must be within [-90, 90] degrees, got np.float64(100.0)", without the file."""
    from services.cli import main

    (tmp_path / name).write_bytes(content)
    with pytest.raises(ScoreError, match=says):
        read_regions(tmp_path / name)
    truth = tmp_path / "t.geojson"
    truth.write_text(json.dumps({"type": "Feature", "properties": {}, "geometry": mapping(_geo(_square(0, 0, 20)))}))
    for argv in (["--truth", str(tmp_path / name), "--pred", str(truth)], ["--truth", str(truth), "--pred",
                                                                         str(tmp_path / name)]):  # fmt: skip
        assert main(["score", *argv]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"semmap score: error: {tmp_path / name}: ") and err.count("\n") == 1, err
