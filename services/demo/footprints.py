"""Camera footprints of a synthetic survey flight, cast through the terrain voxel grid.

What `semmap demo` runs until the detection pipeline exists: a hilly terrain grid (also written as
npz and OctoMap .bt), a lawn-mower flight at 100 m with a gimbal at -70 degrees, and for each frame the
rays through the image border cast into the grid; the hit points (ENU) become the frame's ground
footprint, geo-located through the map origin, merged by union, and written as GeoJSON and KML.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
import simplekml
from numpy.typing import NDArray
from shapely.geometry import MultiPolygon, Polygon, mapping

from common.camera import Camera, gimbal_to_cam2world
from common.geodesy import GeoOrigin
from common.voxels import heightmap_ground, raycast, save_npz, write_bt
from services.bench.raycast import hilly_heights

log = logging.getLogger(__name__)

ORIGIN = GeoOrigin(40.6301, 22.9563, 35.0)


@dataclass(frozen=True)
class FootprintResult:
    frames: int
    covered_area_m2: float
    rays: int
    hit_fraction: float
    geojson: Path
    kml: Path


def border_pixels(cam: Camera, per_side: int = 16) -> NDArray[np.float64]:
    """Pixels (4 * per_side, 2) around the image border, clockwise from the top-left corner."""
    w, h = cam.width - 1.0, cam.height - 1.0
    t = np.linspace(0.0, 1.0, per_side, endpoint=False)
    top = np.column_stack([t * w, np.zeros_like(t)])
    right = np.column_stack([np.full_like(t, w), t * h])
    bottom = np.column_stack([w - t * w, np.full_like(t, h)])
    left = np.column_stack([np.zeros_like(t), h - t * h])
    return np.concatenate([top, right, bottom, left])


def survey_poses(n_lines: int = 4, per_line: int = 12) -> list[tuple[NDArray[np.float64], float]]:
    """Lawn-mower positions (ENU, 100 m up) and flight headings (degrees clockwise from north)."""
    poses = []
    for k in range(n_lines):
        x = -120.0 + k * 80.0
        ys = np.linspace(-130.0, 130.0, per_line)
        heading = 0.0 if k % 2 == 0 else 180.0
        for y in ys if k % 2 == 0 else ys[::-1]:
            poses.append((np.array([x, y, 100.0]), heading))
    return poses


def run(out: Path) -> FootprintResult:
    out.mkdir(parents=True, exist_ok=True)
    n, cell = 81, 5.0
    grid = heightmap_ground(hilly_heights(), (-(n - 1) / 2 * cell,) * 2, cell, 0.5, z_top=110.0)
    save_npz(grid, out / "terrain.npz")
    write_bt(grid, out / "terrain.bt")
    cam = Camera.from_sensor(8.8, 13.2, 8.8, 1920, 1280)
    uv = border_pixels(cam)
    polys = []
    n_rays = n_hits = 0
    for pos, heading in survey_poses():
        rays = cam.pixel_rays(uv, gimbal_to_cam2world(heading, -70.0, 0.0))
        pts, hit = raycast(grid, np.tile(pos, (len(rays), 1)), rays, max_range=600.0, entry=True)
        n_rays += len(rays)
        n_hits += int(hit.sum())
        if hit.sum() >= 3:
            ring = Polygon(pts[hit][:, :2])
            polys.append(ring.buffer(0))
    covered = shapely.union_all(polys)
    area = float(covered.area)
    parts = list(covered.geoms) if isinstance(covered, MultiPolygon) else [covered]
    features = []
    kml = simplekml.Kml(name="semmap demo: camera coverage")
    for part in parts:
        part = shapely.geometry.polygon.orient(part, sign=1.0)  # exterior counter-clockwise
        ext = np.asarray(part.exterior.coords)
        lat, lon, _ = ORIGIN.to_geodetic(np.column_stack([ext, np.zeros(len(ext))]))
        ring = list(zip(lon.tolist(), lat.tolist(), strict=True))
        holes = []
        for interior in part.interiors:
            hi = np.asarray(interior.coords)
            hlat, hlon, _ = ORIGIN.to_geodetic(np.column_stack([hi, np.zeros(len(hi))]))
            holes.append(list(zip(hlon.tolist(), hlat.tolist(), strict=True)))
        features.append(
            {"type": "Feature", "properties": {"area_m2": part.area}, "geometry": mapping(Polygon(ring, holes))}
        )
        pol = kml.newpolygon(name="covered", outerboundaryis=ring, innerboundaryis=holes)
        pol.altitudemode = simplekml.AltitudeMode.clamptoground
        pol.tessellate = 1
        pol.style.polystyle.color = "4d00ff00"
    geojson = out / "coverage.geojson"
    geojson.write_text(json.dumps({"type": "FeatureCollection", "features": features}, indent=1))
    kml_path = out / "coverage.kml"
    kml.save(str(kml_path))
    return FootprintResult(
        frames=len(survey_poses()),
        covered_area_m2=area,
        rays=n_rays,
        hit_fraction=n_hits / max(n_rays, 1),
        geojson=geojson,
        kml=kml_path,
    )
