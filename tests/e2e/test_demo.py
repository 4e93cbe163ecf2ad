"""`semmap demo` end to end, as a user runs it: simulate, detect, project, map, score."""

from __future__ import annotations

import json
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import pytest
from shapely.geometry import shape

from common.model.detector import DEFAULT_WEIGHTS


def test_demo_finds_the_crowds_and_writes_kml_geojson_preview_and_score(tmp_path: Path) -> None:
    assert DEFAULT_WEIGHTS.is_file(), "the shipped weights are part of the repository"
    out = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "demo", "--out", str(out), "--frames", "60"],
        capture_output=True,
        text=True,
        check=True,
    )
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    score = json.loads((out / "score.json").read_text())
    assert score["iou"] == pytest.approx(summary["iou"], abs=1e-4)
    # the synthetic crowds are found where they are: a real end-to-end check of the geometry chain
    # (measured on this flight with the shipped weights: iou 0.40, precision 0.77, recall 0.45)
    assert score["precision"] > 0.6, score
    assert score["recall"] > 0.3, score
    assert score["iou"] > 0.25, score
    gj = json.loads((out / "map.geojson").read_text())
    geoms = [shape(f["geometry"]) for f in gj["features"]]
    assert geoms and all(g.is_valid for g in geoms)
    lon, lat = geoms[0].exterior.coords[0][:2]
    assert 22.9 < lon < 23.0 and 40.6 < lat < 40.7  # longitude first, near the map origin
    root = ET.parse(out / "map.kml").getroot()
    ns = {"k": "http://www.opengis.net/kml/2.2"}
    coords = root.findall(".//k:Polygon/k:outerBoundaryIs/k:LinearRing/k:coordinates", ns)
    assert len(coords) == len(geoms)
    first = coords[0].text.split()
    assert first[0] == first[-1] and len(first) >= 4  # closed ring
    assert cv2.imread(str(out / "preview.png")).shape == (1000, 1000, 3)
    assert (out / "bundle" / "truth.geojson").is_file()
