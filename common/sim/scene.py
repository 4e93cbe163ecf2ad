"""Synthetic worlds with ground truth: terrain, ground materials, distractors and crowds.

A scene is a square of ``2 * half`` metres about a geographic origin (local ENU, metres), with a
terrain heightmap and a top-down texture (an "orthophoto", north up) painted with the detector's
patch-generator routines (``common.model.data``), so that the crowds the simulator films look like
the crowds the network was trained on. Crowd regions are polygons (shapely, ENU metres) filled with
people at a density of their own; isolated people outside them are *not* crowd.

Presets (``build_scene(name, seed)``): ``square`` (flat, two crowds on a paved square and a lawn),
``hills`` (three crowds on slopes), ``festival`` (one large irregular crowd with a hole in it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import shapely
import shapely.affinity
from numpy.typing import NDArray
from shapely.geometry import Point, Polygon, box
from shapely.geometry.base import BaseGeometry

from common.geodesy import GeoOrigin
from common.model.data import Ground, draw_car, draw_people, draw_road_marking, draw_tree, ground_texture
from common.voxels.terrain import sample_heightmap

__all__ = ["SCENES", "Crowd", "Scene", "build_scene"]

F64 = NDArray[np.float64]
SCENES = ("square", "hills", "festival")


@dataclass(frozen=True)
class Crowd:
    """A crowd region: a polygon (ENU metres, holes allowed) and its density (people per m^2)."""

    name: str
    polygon: Polygon
    density: float


@dataclass
class Scene:
    """Terrain, texture and truth. ``heights[j, i]`` at ``x = hx0 + i * cell``, ``y = hy0 + j * cell``;
    ortho pixel (r, c) has its centre at ``x = -half + (c + 0.5) * gsd``, ``y = half - (r + 0.5) * gsd``."""

    name: str
    seed: int
    origin: GeoOrigin
    half: float
    heights: F64
    cell: float
    ortho: NDArray[np.uint8]
    gsd: float
    crowds: list[Crowd]
    isolated: F64 = field(default_factory=lambda: np.zeros((0, 2)))
    people: int = 0

    @property
    def hx0(self) -> float:
        """x (m) of the heightmap's first column."""
        return -self.half

    @property
    def hy0(self) -> float:
        """y (m) of the heightmap's first row."""
        return -self.half

    def height_at(self, x: F64, y: F64) -> F64:
        """Terrain height (m, ENU z) at metric (x, y)."""
        return sample_heightmap(self.heights, (self.hx0, self.hy0), self.cell, x, y)

    def xy_to_ortho(self, xy: F64) -> F64:
        """ENU (N, 2) -> ortho pixel coordinates (N, 2) as (column, row)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        return np.column_stack([(xy[:, 0] + self.half) / self.gsd - 0.5, (self.half - xy[:, 1]) / self.gsd - 0.5])


def _hills(rng: np.random.Generator, n: int, cell: float, half: float, relief: float) -> F64:
    x = -half + np.arange(n) * cell
    X, Y = np.meshgrid(x, x)
    h = np.zeros_like(X)
    for _ in range(7):
        cx, cy = rng.uniform(-half, half, 2)
        s = rng.uniform(35, 80)
        h += rng.uniform(0.3, 1.0) * relief * np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * s * s))
    return np.asarray(h - h.min(), dtype=np.float64)


def _mask(scene: Scene, geom: BaseGeometry) -> NDArray[np.uint8]:
    """A uint8 mask (ortho size) of a polygon (ENU), anti-aliased edges at 0..255."""
    h, w = scene.ortho.shape[:2]
    out = np.zeros((h, w), np.uint8)
    polys = list(geom.geoms) if hasattr(geom, "geoms") else [geom]
    for poly in polys:
        if poly.is_empty:
            continue
        ext = np.round(scene.xy_to_ortho(np.asarray(poly.exterior.coords)[:, :2]) * 16).astype(np.int32)
        cv2.fillPoly(out, [ext], 255, cv2.LINE_AA, 4)
        for hole in poly.interiors:
            hi = np.round(scene.xy_to_ortho(np.asarray(hole.coords)[:, :2]) * 16).astype(np.int32)
            cv2.fillPoly(out, [hi], 0, cv2.LINE_AA, 4)
    return out


def _paint(img: NDArray[np.float32], mask: NDArray[np.uint8], tex: NDArray[np.float32]) -> None:
    """``tex`` blended into ``img`` by ``mask`` (0..255), over the mask's bounding box only: where the
    mask is 0 the blend leaves a pixel as it is."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if len(rows) == 0:
        return
    box = np.s_[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1]
    a = (mask[box].astype(np.float32) / 255.0)[..., None]
    img[box] *= 1 - a
    img[box] += tex[box] * a


def _people_in(poly: BaseGeometry, density: float, rng: np.random.Generator, spacing: float = 0.5) -> F64:
    """People positions (N, 2) ENU in a polygon: a jittered lattice thinned to the density."""
    minx, miny, maxx, maxy = poly.bounds
    xs = np.arange(minx, maxx, spacing)
    ys = np.arange(miny, maxy, spacing)
    X, Y = np.meshgrid(xs, ys)
    pts = np.column_stack([X.ravel(), Y.ravel()]) + rng.uniform(-0.2, 0.2, (X.size, 2)) * spacing
    keep = rng.random(len(pts)) < min(density * spacing * spacing, 1.0)
    pts = pts[keep]
    inside = shapely.contains_xy(poly, pts[:, 0], pts[:, 1])
    return np.asarray(pts[inside], dtype=np.float64)


def _blob(rng: np.random.Generator, cx: float, cy: float, r: float, wobble: float = 0.25, n: int = 48) -> Polygon:
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    k = rng.uniform(-1, 1, (4, 2))
    rad = r * (1 + wobble * sum(k[i, 0] * np.sin((i + 2) * ang + k[i, 1] * 3) for i in range(4)) / 2)
    return Polygon(np.column_stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)])).buffer(0)


def build_scene(name: str, seed: int = 0, *, gsd: float = 0.08, half: float = 120.0) -> Scene:
    """One of :data:`SCENES`, varied by ``seed``."""
    if name not in SCENES:
        msg = f"scene must be one of {', '.join(SCENES)}, got {name!r}"
        raise ValueError(msg)
    rng = np.random.default_rng([seed, SCENES.index(name)])
    n_cells, cell = 49, 2 * half / 48
    relief = 30.0 if name == "hills" else 0.0
    heights = _hills(rng, n_cells, cell, half, relief) if relief else np.zeros((n_cells, n_cells))
    size = round(2 * half / gsd)
    origin = GeoOrigin(40.6301 + rng.uniform(-0.01, 0.01), 22.9563 + rng.uniform(-0.01, 0.01), 35.0)
    scene = Scene(name, seed, origin, half, heights, cell, np.zeros((size, size, 3), np.uint8), gsd, [])
    base = {"square": Ground.GRASS, "hills": Ground.GRASS, "festival": Ground.GRASS}[name]
    img = ground_texture(base, size, size, rng, gsd)
    whole = box(-half, -half, half, half)

    def paint(geom: BaseGeometry, kind: Ground) -> None:
        _paint(img, _mask(scene, geom), ground_texture(kind, size, size, rng, gsd))

    # roads: two crossing strips (a curving one on hills)
    a = rng.uniform(-0.3, 0.3)
    road1 = shapely.affinity.rotate(box(-half * 1.5, -4, half * 1.5, 4), math.degrees(a), origin=(0, 0))
    road1 = shapely.affinity.translate(road1, 0, rng.uniform(-60, -30))
    road2 = shapely.affinity.rotate(box(-4, -half * 1.5, 4, half * 1.5), math.degrees(a), origin=(0, 0))
    road2 = shapely.affinity.translate(road2, rng.uniform(40, 70), 0)
    roads = road1.union(road2).intersection(whole)
    crowds: list[Crowd] = []
    if name == "square":
        sq = box(-40, -20, 20, 40)
        paint(sq, Ground.PAVING)
        crowds.append(Crowd("square", _blob(rng, -12, 12, 14, 0.2), float(rng.uniform(1.2, 2.0))))
        lawn = shapely.affinity.rotate(box(-30, 60, 5, 80), rng.uniform(-20, 20))
        crowds.append(Crowd("lawn", lawn, float(rng.uniform(0.4, 0.8))))
    elif name == "hills":
        paint(_blob(rng, -60, 60, 40, 0.3).intersection(whole), Ground.SOIL)
        for i, (cx, cy) in enumerate(((-50, 40), (10, -10), (-10, 80))):
            crowds.append(
                Crowd(
                    f"slope{i + 1}",
                    _blob(rng, cx + rng.uniform(-8, 8), cy, rng.uniform(9, 14), 0.3),
                    float(rng.uniform(0.5, 2.0)),
                )
            )
    else:  # festival
        ground = _blob(rng, -10, 10, 75, 0.15).intersection(whole)
        paint(ground, Ground.SAND)
        outer = _blob(rng, -10, 10, 45, 0.35)
        stage = _blob(rng, -10, 10, 12, 0.15)
        crowds.append(Crowd("festival", outer.difference(stage), float(rng.uniform(1.0, 2.5))))
        paint(stage, Ground.ROOF)
    paint(roads, Ground.ASPHALT)
    crowd_union = shapely.union_all([c.polygon for c in crowds])
    busy = crowd_union.buffer(4).union(roads.buffer(2))
    # buildings
    for _ in range(int(rng.integers(3, 7))):
        cx, cy = rng.uniform(-half + 15, half - 15, 2)
        b = shapely.affinity.rotate(box(cx - 8, cy - 6, cx + 8, cy + 6), rng.uniform(0, 90))
        if not b.intersects(busy):
            paint(b, Ground.ROOF)
            busy = busy.union(b.buffer(2))
    # markings and cars on the roads, trees beside them
    road_px = _mask(scene, roads)
    cars = 0
    while cars < 10:
        x, y = rng.uniform(-half, half, 2)
        if roads.contains(Point(x, y)):
            c, r = scene.xy_to_ortho(np.array([[x, y]]))[0]
            draw_car(img, c, r, math.degrees(-a) + (90 if road2.contains(Point(x, y)) else 0), gsd, rng)
            cars += 1
    for _ in range(3):
        strip = np.zeros_like(img)
        draw_road_marking(strip, gsd, rng)
        # painted in any channel; a maximum over the three planes, not numpy's slow reduction over the
        # last (size 3) axis of a 3000 x 3000 image
        m = (np.maximum(np.maximum(strip[..., 0], strip[..., 1]), strip[..., 2]) > 0) & (road_px > 128)
        img[m] = strip[m]
    trees = 0
    for _ in range(400):
        x, y = rng.uniform(-half, half, 2)
        if not busy.contains(Point(x, y)):
            c, r = scene.xy_to_ortho(np.array([[x, y]]))[0]
            draw_tree(img, c, r, rng.uniform(1.0, 4.5), gsd, rng)
            trees += 1
            if trees >= 60:
                break
    # people: crowds, then isolated walkers outside them
    shadow = (math.cos(rng.uniform(0, 2 * np.pi)), math.sin(rng.uniform(0, 2 * np.pi)))
    n_people = 0
    for c in crowds:
        pts = _people_in(c.polygon, c.density, rng)
        draw_people(img, scene.xy_to_ortho(pts), gsd, rng, shadow_dir=shadow)
        n_people += len(pts)
    iso: list[tuple[float, float]] = []
    while len(iso) < 25:
        x, y = rng.uniform(-half + 5, half - 5, 2)
        if crowd_union.distance(Point(x, y)) > 15:
            iso.append((x, y))
    isolated = np.asarray(iso)
    draw_people(img, scene.xy_to_ortho(isolated), gsd, rng, shadow_dir=shadow)
    if relief:  # hill shading, so that slopes read as slopes
        gy, gx = np.gradient(heights, cell)
        light = np.clip(0.85 + 0.6 * (-gx * 0.6 + gy * 0.4) / np.sqrt(1 + gx**2 + gy**2), 0.6, 1.15)
        img *= cv2.resize(light.astype(np.float32)[::-1], (size, size), interpolation=cv2.INTER_CUBIC)[..., None]
    scene.ortho = np.clip(img, 0, 255).astype(np.uint8)
    scene.crowds = crowds
    scene.isolated = isolated
    scene.people = n_people + len(isolated)
    return scene
