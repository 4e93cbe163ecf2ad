"""`semmap demo` end to end, as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

from shapely.geometry import shape

from common.voxels import read_bt


def test_demo_writes_coverage_kml_geojson_and_terrain(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "demo", "--out", str(out)], capture_output=True, text=True, check=True
    )
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["frames"] == 48
    assert 0.5 < summary["hit_fraction"] <= 1.0
    gj = json.loads((out / "coverage.geojson").read_text())
    geoms = [shape(f["geometry"]) for f in gj["features"]]
    assert geoms and all(g.is_valid for g in geoms)
    lon, lat = geoms[0].exterior.coords[0][:2]
    assert 22.9 < lon < 23.0 and 40.6 < lat < 40.7  # longitude first, near the map origin
    # the survey covers a good part of the 400 m x 400 m terrain, and no more than all of it
    assert 0.3 * 400 * 400 < summary["covered_area_m2"] <= 1.2 * 400 * 400
    root = ET.parse(out / "coverage.kml").getroot()
    ns = {"k": "http://www.opengis.net/kml/2.2"}
    coords = root.findall(".//k:Polygon/k:outerBoundaryIs/k:LinearRing/k:coordinates", ns)
    assert coords
    first = coords[0].text.split()
    assert first[0] == first[-1]  # closed ring
    assert read_bt(out / "terrain.bt").n_occupied > 100_000
