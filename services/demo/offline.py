"""`semmap demo` until the Zenoh services exist: the whole chain in one process, on a synthetic flight.

1. `semmap simulate`: an orbit over the `square` scene (two crowds at known places), 100 m up.
2. Every frame of the video through the shipped DroneNet weights (`Detector.infer`).
3. Each heatmap cell's centre pixel cast as a ray from the camera (pose interpolated from the bundle's
   telemetry CSV at the frame's video time) into the terrain voxel grid (`terrain.npz`).
4. The hits vote on a 1 m ground raster: a cell is crowd where most of its observations said crowd.
5. The crowd raster's contours, simplified (Ramer-Douglas-Peucker, 1 m), geo-located through the map
   origin and written as KML and GeoJSON; the prediction scored against `truth.geojson`; a preview
   PNG with truth (red) and prediction (green).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import shapely
import simplekml
from numpy.typing import NDArray
from shapely.geometry import Polygon, mapping
from tqdm import tqdm

from common.camera import Camera, gimbal_to_cam2world
from common.geodesy import GeoOrigin
from common.geopolygons import enu_to_lonlat
from common.model.detector import load_detector
from common.sim.bundle import simulate
from common.sim.flight import FlightPlan
from common.sim.overview import draw_overview
from common.sim.scene import build_scene
from common.sim.score import Score, score_files
from common.voxels import load_npz, raycast

log = logging.getLogger(__name__)

F64 = NDArray[np.float64]
RASTER_M = 1.0


@dataclass(frozen=True)
class DemoResult:
    score: Score
    frames: int
    regions: int
    kml: Path
    geojson: Path
    preview: Path


def _telemetry(path: Path) -> dict[str, F64]:
    data = np.genfromtxt(path, delimiter=",", names=True, dtype=None, encoding="utf-8")
    names = data.dtype.names or ()
    return {name: np.asarray(data[name], dtype=np.float64) for name in names if name != "alt_ref"}


def _pose_at(tel: dict[str, F64], origin: GeoOrigin, t: float) -> tuple[F64, F64]:
    """Camera position (3,) ENU and cam2world at video time t, interpolated from the telemetry."""
    tv = tel["t_video"]
    lat, lon, alt = (np.interp(t, tv, tel[k]) for k in ("lat", "lon", "alt"))
    pos = origin.to_enu(lat, lon, alt)[0]
    yr = np.radians(tel["gimbal_yaw"])
    yaw = float(np.degrees(np.arctan2(np.interp(t, tv, np.sin(yr)), np.interp(t, tv, np.cos(yr)))))
    pitch = float(np.interp(t, tv, tel["gimbal_pitch"]))
    rot = gimbal_to_cam2world(yaw, pitch, float(np.interp(t, tv, tel["gimbal_roll"])))
    return pos, rot


def _polygons(mask: NDArray[np.uint8], x0: float, y0: float) -> list[Polygon]:
    """Contours of a north-up raster (row 0 = north edge at y0, column 0 = west edge at x0)."""
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if hierarchy is None:
        return []
    out: list[Polygon] = []

    def to_xy(c: NDArray[Any]) -> F64:
        c = cv2.approxPolyDP(c, 1.0 / RASTER_M, True).reshape(-1, 2).astype(np.float64)
        return np.column_stack([x0 + (c[:, 0] + 0.5) * RASTER_M, y0 - (c[:, 1] + 0.5) * RASTER_M])

    for i, c in enumerate(contours):
        if hierarchy[0][i][3] != -1:
            continue  # holes are attached to their parents below
        ext = to_xy(c)
        if len(ext) < 3:  # simplified away to a sliver
            continue
        holes = [to_xy(h) for j, h in enumerate(contours) if hierarchy[0][j][3] == i]
        poly = Polygon(ext, [h for h in holes if len(h) >= 3]).buffer(0)
        if poly.area >= 20.0:
            out.extend(getattr(poly, "geoms", [poly]))
    return out


def _write_maps(polys: list[Polygon], origin: GeoOrigin, out: Path) -> tuple[Path, Path]:
    features = []
    kml = simplekml.Kml(name="semmap: crowds")
    for i, p in enumerate(polys):
        geo = enu_to_lonlat(p, origin)
        ext, holes = list(geo.exterior.coords), [list(h.coords) for h in geo.interiors]
        features.append(
            {"type": "Feature", "properties": {"label": "crowd", "area_m2": p.area}, "geometry": mapping(geo)}
        )
        pol = kml.newpolygon(name=f"crowd {i + 1}", outerboundaryis=ext, innerboundaryis=holes)
        pol.altitudemode = simplekml.AltitudeMode.clamptoground
        pol.tessellate = 1
        pol.style.polystyle.color = "7f0000ff"
        pol.style.linestyle.color = "ff0000ff"
    geojson = out / "map.geojson"
    geojson.write_text(json.dumps({"type": "FeatureCollection", "features": features}, indent=1))
    kml_path = out / "map.kml"
    kml.save(str(kml_path))
    return kml_path, geojson


def run(out: Path, frames: int = 100, threshold: float = 0.5) -> DemoResult:
    out.mkdir(parents=True, exist_ok=True)
    bundle = out / "bundle"
    plan = FlightPlan(pattern="orbit", altitude=100.0, pitch=-80.0, fps=10.0)
    simulate(bundle, scene_name="square", seed=0, frames=frames, plan=plan)
    meta = json.loads((bundle / "bundle.json").read_text())
    o = meta["origin"]
    origin = GeoOrigin(o["lat"], o["lon"], o["h"], o.get("geoid_undulation", 0.0))
    c = meta["camera"]
    cam = Camera.from_sensor(c["focal_mm"], c["sensor_w_mm"], c["sensor_h_mm"], c["width"], c["height"])
    tel = _telemetry(bundle / meta["telemetry"]["csv"])
    grid = load_npz(bundle / meta["terrain"]["npz"])
    det = load_detector()
    half = 130.0
    n = round(2 * half / RASTER_M)
    votes = np.zeros((n, n), np.float64)
    seen = np.zeros((n, n), np.float64)
    cap = cv2.VideoCapture(str(bundle / meta["video"]))
    for i in tqdm(range(meta["frames"]), desc="detect+project", unit="frame"):
        ok, frame = cap.read()
        if not ok:
            break
        hm = det.infer(np.asarray(frame, dtype=np.uint8))
        h, w = hm.prob.shape
        jj, ii = np.meshgrid(np.arange(w), np.arange(h))
        uv = hm.cell_to_pixel(np.column_stack([ii.ravel(), jj.ravel()]).astype(np.float64))
        pos, rot = _pose_at(tel, origin, i / meta["fps"])
        pts, hit = raycast(grid, np.tile(pos, (len(uv), 1)), cam.pixel_rays(uv, rot), max_range=600.0, entry=True)
        col = np.floor((pts[hit, 0] + half) / RASTER_M).astype(np.int64)
        row = np.floor((half - pts[hit, 1]) / RASTER_M).astype(np.int64)
        keep = (col >= 0) & (col < n) & (row >= 0) & (row < n)
        p = hm.prob.ravel()[hit][keep]
        np.add.at(votes, (row[keep], col[keep]), (p >= threshold).astype(np.float64))
        np.add.at(seen, (row[keep], col[keep]), 1.0)
    # a heatmap cell covers ~8 m on the ground: spread each vote over its neighbourhood
    k = 5
    votes_s = cv2.blur(votes, (k, k))
    seen_s = cv2.blur(seen, (k, k))
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(seen_s > 0, votes_s / seen_s, 0.0)
    mask = ((frac > 0.5) & (seen_s * k * k >= 3)).astype(np.uint8)
    polys = _polygons(mask, -half, half)
    kml, geojson = _write_maps(polys, origin, out)
    score = score_files(bundle / meta["truth"], geojson)
    scene = build_scene(meta["scene"]["name"], meta["scene"]["seed"])
    pred = shapely.union_all(polys) if polys else Polygon()
    preview = draw_overview(
        scene, layers=[([c.polygon for c in scene.crowds], (0, 0, 255), "truth"), ([pred], (0, 220, 0), "semmap")]
    )
    preview_path = out / "preview.png"
    cv2.imwrite(str(preview_path), preview)
    (out / "score.json").write_text(json.dumps(score.as_dict(), indent=1))
    return DemoResult(score, meta["frames"], len(polys), kml, geojson, preview_path)
