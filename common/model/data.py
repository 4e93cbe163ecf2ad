"""Procedural aerial imagery: ground materials, people and crowds, hard negatives.

Shared by the detector's training data (:func:`make_patch`, :func:`make_dataset`) and the flight
simulator, which paints whole scenes with the same routines (:func:`ground_texture`,
:func:`draw_people`, :func:`draw_car`, :func:`draw_tree`, :func:`draw_road_marking`).

Scales are ground sampling distances (``gsd``, metres per pixel): a person is ~0.45 m across the
shoulders, so at the authors' working scale (100 m altitude, ~0.15-0.3 m/px) a person covers only
2-4 pixels and a crowd is mostly texture. Images are BGR uint8 (OpenCV), drawn with anti-aliasing
and sub-pixel positions.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from .cutouts import Cutout

__all__ = [
    "GSD_RANGE",
    "Ground",
    "PatchSpec",
    "crowd_positions",
    "draw_car",
    "draw_car_park",
    "draw_people",
    "draw_road_marking",
    "draw_tree",
    "ground_texture",
    "make_dataset",
    "make_patch",
    "real_patch",
]

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]
# draws one car: (img, x, y, angle_deg, gsd, rng, colour) as draw_car does
CarPainter = Callable[[F32, float, float, float, float, np.random.Generator, NDArray[np.float32]], None]

GSD_RANGE = (0.02, 0.30)  # metres per pixel
_SHIFT = 4  # cv2 sub-pixel bits
_SCALE = 1 << _SHIFT

_CLOTHES = np.array(
    [
        (40, 40, 200), (200, 60, 30), (30, 160, 230), (230, 230, 230), (30, 30, 30), (60, 140, 60),
        (150, 60, 150), (0, 200, 255), (120, 120, 120), (20, 60, 120), (200, 200, 80), (90, 40, 160),
    ],
    dtype=np.float32,
)  # fmt: skip
_HAIR = np.array([(20, 25, 30), (30, 45, 70), (60, 110, 160), (15, 15, 15), (90, 90, 90)], dtype=np.float32)


class Ground(enum.Enum):
    GRASS = "grass"
    ASPHALT = "asphalt"
    PAVING = "paving"
    SAND = "sand"
    ROOF = "roof"
    GRAVEL = "gravel"
    WATER = "water"
    SOIL = "soil"
    PHOTO = "photo"  # a crop of a real photograph (the second look's grounds)


# -- textures --------------------------------------------------------------------------------------
def _noise(h: int, w: int, rng: np.random.Generator, scale_px: float) -> F32:
    """Smooth noise ~N(0, 1) with features about ``scale_px`` pixels wide."""
    gh, gw = max(2, int(h / max(scale_px, 1.0)) + 2), max(2, int(w / max(scale_px, 1.0)) + 2)
    small = rng.standard_normal((gh, gw)).astype(np.float32)
    big = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    sd = float(big.std()) or 1.0
    return np.asarray(big / sd, dtype=np.float32)


def _fbm(h: int, w: int, rng: np.random.Generator, gsd: float, scales_m: tuple[float, ...]) -> F32:
    out = np.zeros((h, w), np.float32)
    for i, s in enumerate(scales_m):
        out += _noise(h, w, rng, s / gsd) / (i + 1)
    return out


def _over(
    base: NDArray[np.float64], value: F32, gain: tuple[float, float, float] = (1.0, 1.0, 1.0), less: F32 | None = None
) -> F32:
    """``base + value[..., None] * gain - less[..., None]`` in float64, rounded to float32: the numbers of
    that broadcast, worked one channel at a time so that no (h, w, 3) float64 image is made (a scene's
    3000 x 3000 grass spent 0.7 s of its 1 s on it)."""
    v = value.astype(np.float64)
    out = np.empty((*value.shape, 3), np.float32)
    for c in range(3):
        plane = base[c] + (v * gain[c] if gain[c] != 1.0 else v)
        out[..., c] = plane if less is None else plane - less
    return out


def ground_texture(kind: Ground, h: int, w: int, rng: np.random.Generator, gsd: float) -> F32:
    """A ground material (h, w, 3) float32 BGR in 0-255, at ``gsd`` metres per pixel."""
    jitter = rng.uniform(0.85, 1.15, 3).astype(np.float32)
    if kind is Ground.GRASS:
        base = np.array([50, 125, 80]) * jitter
        n = _fbm(h, w, rng, gsd, (8.0, 2.0, 0.5))
        fine = rng.standard_normal((h, w)).astype(np.float32) * (6 if gsd > 0.08 else 12)
        img = _over(base, n * 12 + fine, (0.6, 1.0, 0.7))
    elif kind is Ground.ASPHALT:
        base = np.array([92, 92, 95]) * jitter.mean()
        n = _fbm(h, w, rng, gsd, (6.0, 1.0))
        img = _over(base, n * 6 + rng.standard_normal((h, w)).astype(np.float32) * 5)
    elif kind is Ground.PAVING:
        base = np.array([150, 160, 170]) * jitter
        n = _fbm(h, w, rng, gsd, (5.0, 1.0))
        v = n * 8 + rng.standard_normal((h, w)).astype(np.float32) * 4
        tile = rng.uniform(0.3, 0.8) / gsd
        joints = None
        if tile >= 3:
            off = rng.uniform(0, tile, 2)
            # the joints: a column or a row within a pixel of a tile's edge (per column and per row,
            # then broadcast: the same values as over a full grid of coordinates, without one)
            cols, rows = np.mod(np.arange(w) + off[0], tile) < 1.0, np.mod(np.arange(h) + off[1], tile) < 1.0
            joints = (cols[None, :] | rows[:, None]).astype(np.float32) * 25
        img = _over(base, v, less=joints)
    elif kind is Ground.SAND:
        base = np.array([150, 190, 210]) * jitter
        n = _fbm(h, w, rng, gsd, (10.0, 2.0))
        img = _over(base, n * 8 + rng.standard_normal((h, w)).astype(np.float32) * 3)
    elif kind is Ground.ROOF:
        red = rng.random() < 0.5
        base = (np.array([50, 70, 170]) if red else np.array([120, 120, 125])) * jitter
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        ang = rng.uniform(0, math.pi)
        period = max(rng.uniform(0.2, 0.5) / gsd, 2.0)
        ridge = np.sin((xx * math.cos(ang) + yy * math.sin(ang)) * 2 * math.pi / period)
        img = _over(base, ridge * 12 + rng.standard_normal((h, w)).astype(np.float32) * 4)
    elif kind is Ground.GRAVEL:
        base = np.array([130, 135, 140]) * jitter
        stones = rng.standard_normal((h, w)).astype(np.float32)
        stones = np.asarray(cv2.GaussianBlur(stones, (0, 0), max(0.03 / gsd, 0.5)), np.float32)
        stones /= float(stones.std()) or 1.0
        img = _over(base, stones * 30)
    elif kind is Ground.WATER:
        base = np.array([110, 85, 40]) * jitter
        n = _fbm(h, w, rng, gsd, (15.0, 3.0))
        img = _over(base, n * 8)
        glints = rng.random((h, w)) < rng.uniform(0.001, 0.02)
        img[glints] = rng.uniform(200, 255)
    else:  # SOIL
        base = np.array([60, 90, 120]) * jitter
        n = _fbm(h, w, rng, gsd, (4.0, 1.0))
        img = _over(base, n * 10 + rng.standard_normal((h, w)).astype(np.float32) * 6)
    return np.asarray(img, dtype=np.float32)


# -- objects -----------------------------------------------------------------------------------------
def _pt(x: float, y: float) -> tuple[int, int]:
    return round(x * _SCALE), round(y * _SCALE)


def _ellipse(img: F32, cx: float, cy: float, ax: float, ay: float, angle: float, colour: NDArray[np.float32]) -> None:
    axes = (max(round(ax * _SCALE), 1), max(round(ay * _SCALE), 1))
    cv2.ellipse(img, _pt(cx, cy), axes, angle, 0, 360, colour.tolist(), -1, cv2.LINE_AA, _SHIFT)


def draw_people(
    img: F32,
    xy_px: NDArray[np.float64],
    gsd: float,
    rng: np.random.Generator,
    *,
    shadow_dir: tuple[float, float] = (0.7, 0.4),
    oblique: float = 0.0,
) -> None:
    """Paint people seen from above (``oblique`` 0) or obliquely (up to 1: standing figures) at pixel
    positions ``xy_px`` (N, 2) of ``img`` (float32 BGR, modified in place)."""
    if len(xy_px) == 0:
        return
    sh = 0.46 / gsd  # shoulder width, px
    head = 0.2 / gsd
    tall = oblique * 1.5 / gsd
    sdx, sdy = shadow_dir
    n = len(xy_px)
    clothes = _CLOTHES[rng.integers(0, len(_CLOTHES), n)] * rng.uniform(0.7, 1.1, (n, 1)).astype(np.float32)
    hair = _HAIR[rng.integers(0, len(_HAIR), n)]
    facing = rng.uniform(0, 180, n)
    size = rng.uniform(0.85, 1.15, n)
    # shadows first (so they never cover a neighbour's body), then bodies, then heads
    shadow = np.zeros(img.shape[:2], np.float32)
    for (x, y), s in zip(xy_px, size, strict=True):
        length = (0.5 + 0.6 * (1 - oblique)) / gsd * s
        cx, cy = x + sdx * length * 0.6, y + sdy * length * 0.6
        ang = math.degrees(math.atan2(sdy, sdx))
        _ellipse(shadow, cx, cy, max(length * 0.55, 0.5), max(sh * 0.35 * s, 0.4), ang, np.array([1.0], np.float32))
    img *= (1.0 - 0.35 * np.clip(shadow, 0, 1))[..., None]
    for i, ((x, y), s) in enumerate(zip(xy_px, size, strict=True)):
        if sh * s < 1.2:
            # a person smaller than a pixel or two: a soft dot of clothing with a darker centre
            cv2.circle(
                img, _pt(x, y), max(round(0.55 * sh * s * _SCALE), 6), clothes[i].tolist(), -1, cv2.LINE_AA, _SHIFT
            )
            continue
        by = y + tall * 0.35
        _ellipse(
            img, x, by, sh * 0.5 * s, max(sh * 0.3 * s, tall * 0.45 * s), float(facing[i]) * (1 - oblique), clothes[i]
        )
        hy = y - tall * 0.25
        _ellipse(img, x, hy, head * 0.5 * s, head * 0.5 * s, 0.0, hair[i])


def draw_car(
    img: F32, x: float, y: float, angle_deg: float, gsd: float, rng: np.random.Generator,
    colour: NDArray[np.float32] | None = None,
) -> None:  # fmt: skip
    """A car (about 1.8 m x 4.5 m) centred at pixel (x, y), with windows and a shadow; its body
    ``colour`` (BGR) random among bright ones unless given."""
    length, width = rng.uniform(3.8, 5.0) / gsd, rng.uniform(1.6, 1.9) / gsd
    if colour is None:
        colour = _CLOTHES[rng.integers(0, len(_CLOTHES))] * rng.uniform(0.6, 1.0)
    rect = ((x + 0.3 * width, y + 0.2 * width), (length, width), angle_deg)
    # the shadow darkens only its bounding box (elsewhere the factor is exactly 1): on a scene's
    # 3000 x 3000 ortho image a car no longer costs a pass over the whole image
    corners = cv2.boxPoints(rect)
    h, w = img.shape[:2]
    c0, r0 = (max(0, int(math.floor(v)) - 2) for v in corners.min(axis=0))
    c1, r1 = (int(math.ceil(v)) + 3 for v in corners.max(axis=0))
    c1, r1 = min(c1, w), min(r1, h)
    if c0 < c1 and r0 < r1:
        shade = np.zeros((r1 - r0, c1 - c0), np.float32)
        pts = np.round((corners - (c0, r0)) * _SCALE).astype(np.int32)
        cv2.fillPoly(shade, [pts], 1.0, cv2.LINE_AA, _SHIFT)
        img[r0:r1, c0:c1] *= (1.0 - 0.4 * shade)[..., None]
    body = cv2.boxPoints(((x, y), (length, width), angle_deg))
    cv2.fillPoly(img, [np.round(body * _SCALE).astype(np.int32)], colour.tolist(), cv2.LINE_AA, _SHIFT)
    wind = cv2.boxPoints(((x, y), (length * 0.45, width * 0.8), angle_deg))
    cv2.fillPoly(img, [np.round(wind * _SCALE).astype(np.int32)], (40, 35, 30), cv2.LINE_AA, _SHIFT)


# what parked cars are painted: mostly white, silver, grey and black, some colours (BGR)
_CAR_PAINT = np.array(
    [
        (235, 235, 235), (225, 228, 230), (190, 190, 185), (160, 160, 160), (110, 110, 110), (35, 35, 35),
        (25, 25, 30), (40, 40, 170), (140, 70, 30), (60, 80, 50), (150, 185, 200), (30, 30, 110),
    ],
    dtype=np.float32,
)  # fmt: skip
_CAR_PAINT_P = np.array([0.2, 0.1, 0.14, 0.1, 0.1, 0.12, 0.06, 0.06, 0.04, 0.03, 0.03, 0.02])


def car_paint(rng: np.random.Generator) -> NDArray[np.float32]:
    """A parked car's body colour (BGR): one of ``_CAR_PAINT`` by its share, a little lighter or darker."""
    return np.asarray(_CAR_PAINT[rng.choice(len(_CAR_PAINT), p=_CAR_PAINT_P)] * rng.uniform(0.85, 1.05), np.float32)


def draw_car_park(
    img: F32, gsd: float, rng: np.random.Generator, *, car: CarPainter | None = None, lines: bool = True,
    skew_deg: float = 2.0,
) -> int:  # fmt: skip
    """Rows of parked cars over the whole of ``img`` (float32 BGR, modified in place): stalls 2.4-2.8 m
    wide with painted lines (unless not ``lines``), rows back to back across aisles of 6-7 m, most
    stalls taken, each car turned ``skew_deg`` (sd) off its stall, the cars' paint mostly white, grey
    and black, each drawn by ``car`` (:func:`draw_car` by default). A look-alike of a dense crowd at a
    coarse scale (many similar blobs packed in a grid) that is not one. Returns the number of cars
    drawn."""
    car = car or draw_car
    h, w = img.shape[:2]
    theta = rng.uniform(0, math.pi)
    u = np.array([math.cos(theta), math.sin(theta)])  # along a row
    v = np.array([-u[1], u[0]])  # across the rows
    stall, depth, aisle = rng.uniform(2.4, 2.8) / gsd, rng.uniform(4.8, 5.4) / gsd, rng.uniform(6.0, 7.0) / gsd
    taken = rng.uniform(0.6, 0.97)
    line = np.array([225, 225, 225], np.float32) * rng.uniform(0.8, 1.0)
    centre = np.array([w / 2, h / 2]) + rng.uniform(-0.5, 0.5, 2) * [stall, depth]
    reach = math.hypot(w, h) / 2 + depth
    period = 2 * depth + aisle  # two rows back to back, then an aisle
    n_along = int(reach / stall) + 1
    cars = 0
    for k in range(-int(reach / period) - 1, int(reach / period) + 2):
        for side in (-0.5, 0.5):  # the two rows of a pair, their fronts towards the aisles
            row = centre + v * (k * period + side * depth)
            for i in range(-n_along, n_along + 1):
                a = row + u * (i * stall)
                end = a + u * (stall / 2)
                p0, p1 = end - v * depth / 2, end + v * depth / 2
                if lines:
                    cv2.line(img, _pt(*p0), _pt(*p1), line.tolist(), max(round(0.12 / gsd), 1), cv2.LINE_AA, _SHIFT)
                if not (-depth < a[0] < w + depth and -depth < a[1] < h + depth) or rng.random() > taken:
                    continue
                paint = car_paint(rng)
                jitter = rng.normal(0, 0.1 / gsd, 2)
                angle = math.degrees(theta) + 90.0 + rng.normal(0, skew_deg)
                car(img, float(a[0] + jitter[0]), float(a[1] + jitter[1]), angle, gsd, rng, paint)
                cars += 1
    return cars


def draw_tree(img: F32, x: float, y: float, radius_m: float, gsd: float, rng: np.random.Generator) -> None:
    """A tree canopy (or a bush, for a small radius): a disc of fine, busy leaf texture with a shadow."""
    r = radius_m / gsd
    h, w = img.shape[:2]
    x0, x1 = int(max(0, x - 2 * r - 2)), int(min(w, x + 2 * r + 3))
    y0, y1 = int(max(0, y - 2 * r - 2)), int(min(h, y + 2 * r + 3))
    if x1 <= x0 or y1 <= y0:
        return
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
    wobble = 1.0 + 0.15 * _noise(y1 - y0, x1 - x0, rng, max(r / 2, 1.0))
    dist = np.hypot(xx - x, yy - y) / max(r, 0.5)
    canopy = np.clip((wobble - dist) * max(r, 1.0), 0, 1)
    sdist = np.hypot(xx - x - 0.6 * r, yy - y - 0.4 * r) / max(r, 0.5)
    shadow = np.clip((1.0 - sdist) * max(r, 1.0), 0, 1) * (1 - canopy)
    patch = img[y0:y1, x0:x1]
    patch *= (1.0 - 0.45 * shadow)[..., None]
    leaves = rng.standard_normal((y1 - y0, x1 - x0)).astype(np.float32)
    leaves = np.asarray(cv2.GaussianBlur(leaves, (0, 0), max(0.08 / gsd, 0.4)), np.float32)
    leaves /= float(leaves.std()) or 1.0
    base = np.array([35, 95, 50], np.float32) * rng.uniform(0.7, 1.2)
    tex = base + (leaves * 22)[..., None] * np.array([0.5, 1.0, 0.6], np.float32)
    tex *= (1.0 - 0.35 * np.clip(dist, 0, 1))[..., None]  # darker at the rim
    patch[:] = patch * (1 - canopy[..., None]) + tex * canopy[..., None]


def draw_road_marking(img: F32, gsd: float, rng: np.random.Generator) -> None:
    """Dashed lane lines or a zebra crossing across the image."""
    h, w = img.shape[:2]
    colour = (235, 235, 235) if rng.random() < 0.8 else (40, 200, 230)
    ang = rng.uniform(0, math.pi)
    c, s = math.cos(ang), math.sin(ang)
    cx, cy = rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h
    if rng.random() < 0.5:  # zebra crossing: parallel bars
        bar, gap, length = 0.5 / gsd, 0.5 / gsd, 3.0 / gsd
        for k in range(-8, 9):
            ox, oy = cx + k * (bar + gap) * c, cy + k * (bar + gap) * s
            box = cv2.boxPoints(((ox, oy), (bar, length), math.degrees(ang)))
            cv2.fillPoly(img, [np.round(box * _SCALE).astype(np.int32)], colour, cv2.LINE_AA, _SHIFT)
    else:  # dashed line
        dash, gap, width = 3.0 / gsd, 6.0 / gsd, 0.15 / gsd
        for k in range(-20, 21):
            ox, oy = cx + k * (dash + gap) * c, cy + k * (dash + gap) * s
            box = cv2.boxPoints(((ox, oy), (dash, max(width, 1.0)), math.degrees(ang)))
            cv2.fillPoly(img, [np.round(box * _SCALE).astype(np.int32)], colour, cv2.LINE_AA, _SHIFT)


def crowd_positions(area_m2: float, density: float, rng: np.random.Generator, min_spacing_m: float = 0.45) -> int:
    """How many people of a crowd of ``density`` people/m^2 fit in ``area_m2`` (capped by spacing)."""
    cap = area_m2 / (math.pi * (min_spacing_m / 2) ** 2) * 0.6
    return int(min(rng.poisson(density * area_m2), cap))


# -- patches ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PatchSpec:
    """What a generated patch shows (for inspection and tests)."""

    crowd: bool
    gsd: float
    ground: Ground
    people: int
    distractors: tuple[str, ...]
    oblique_horizon: bool
    look: str = "classic"  # or "real": the second look (common.model.look)
    layout: str = ""  # the second look's crowd layout (fill, street, groups, edge)


def _draw_scenery(img: F32, kind: str, extent: int, gsd: float, rng: np.random.Generator) -> None:
    """A distractor of either class at a random place within ``extent`` px: a ``car``, a ``tree``,
    one to five bushes (``bush``) or a road ``marking``."""
    if kind == "car":
        x, y = rng.uniform(0, extent, 2)
        draw_car(img, float(x), float(y), rng.uniform(0, 180), gsd, rng)
    elif kind == "tree":
        x, y = rng.uniform(0, extent, 2)
        draw_tree(img, float(x), float(y), rng.uniform(1.5, 5.0), gsd, rng)
    elif kind == "bush":
        for _ in range(int(rng.integers(1, 6))):
            x, y = rng.uniform(0, extent, 2)
            draw_tree(img, float(x), float(y), rng.uniform(0.4, 1.2), gsd, rng)
    else:
        draw_road_marking(img, gsd, rng)


def _sample_gsd(rng: np.random.Generator) -> float:
    return _log_uniform(rng, *GSD_RANGE)


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _positions_in(rng: np.random.Generator, n: int, h: int, w: int, margin: float = 0.0) -> NDArray[np.float64]:
    return np.column_stack([rng.uniform(-margin, w + margin, n), rng.uniform(-margin, h + margin, n)])


def make_patch(
    rng: np.random.Generator,
    crowd: bool,
    size: int = 128,
    *,
    car_parks: float = 0.0,
    real_look: float = 0.0,
    photos: tuple[U8, ...] = (),
    people: tuple[Cutout, ...] = (),
) -> tuple[U8, PatchSpec]:
    """One training patch (size, size, 3) BGR uint8: a crowd filling the view, or a hard negative;
    ``car_parks`` of the negatives are car parks (0, the default, draws the same patches as before
    car parks existed: those of the issue-3 training; the shipped fine-tune used 0.1). ``real_look``
    of the patches are drawn with the second look (:func:`real_patch`), on crops of ``photos`` (real
    photographs without crowds) and with real ``people`` cut out for part of them; 0, the default,
    draws the patches drawn before."""
    if real_look > 0 and rng.random() < real_look:
        return real_patch(rng, crowd, size, car_parks=car_parks, photos=photos, people=people)
    gsd = _sample_gsd(rng)
    pad = 16
    h = w = size + 2 * pad  # drawn larger and cropped, so objects can cross the border
    grounds = [Ground.GRASS, Ground.ASPHALT, Ground.PAVING, Ground.SAND, Ground.SOIL]
    if not crowd:
        grounds += [Ground.ROOF, Ground.GRAVEL, Ground.WATER, Ground.GRASS, Ground.GRAVEL]
    car_park = not crowd and car_parks > 0 and rng.random() < car_parks
    if car_park:  # from far enough that whole cars are in view
        gsd = _log_uniform(rng, 0.06, GSD_RANGE[1])
        grounds = [Ground.ASPHALT, Ground.PAVING]
    ground = grounds[rng.integers(0, len(grounds))]
    img = ground_texture(ground, h, w, rng, gsd)
    distractors: list[str] = []
    if car_park:
        draw_car_park(img, gsd, rng)
        distractors.append("car_park")
    n_people = 0
    oblique = 0.0
    horizon = False
    shadow_dir = (math.cos(rng.uniform(0, 2 * math.pi)), math.sin(rng.uniform(0, 2 * math.pi)))
    # distractors appear in both classes, so that neither class is told apart by them
    n_distract = int(rng.integers(0, 3 if crowd else 5))
    for _ in range(n_distract):
        kind = rng.choice(["car", "tree", "bush", "marking", "people"] if not crowd else ["car", "tree", "marking"])
        if kind == "people":  # a handful of isolated people: not a crowd
            k = int(rng.integers(1, 4))
            draw_people(img, _positions_in(rng, k, h, w), gsd, rng, shadow_dir=shadow_dir)
            n_people += k
        else:
            _draw_scenery(img, str(kind), w, gsd, rng)
        distractors.append(str(kind))
    if crowd:
        area = (w * gsd) * (h * gsd)
        density = _log_uniform(rng, 0.3, 3.0)
        n = max(crowd_positions(area, density, rng), int(rng.integers(12, 25)))
        oblique = float(rng.uniform(0, 0.6)) if rng.random() < 0.3 else 0.0
        if rng.random() < 0.3:  # a crowd with a ragged edge or a gap: still a crowd patch
            pts = _positions_in(rng, n * 2, h, w)
            cx, cy = rng.uniform(0.3, 0.7, 2) * [w, h]
            keep = np.hypot(pts[:, 0] - cx, pts[:, 1] - cy) < rng.uniform(0.55, 0.8) * w
            pts = pts[keep][:n]
        else:
            pts = _positions_in(rng, n, h, w, margin=4)
        draw_people(img, pts, gsd, rng, shadow_dir=shadow_dir, oblique=oblique)
        n_people += len(pts)
    elif rng.random() < 0.12:
        # an oblique view: sky above a horizon, ground compressed below it
        horizon = True
        hy = int(rng.uniform(0.2, 0.7) * h)
        sky = np.linspace(1.0, 0.0, hy, dtype=np.float32)[:, None, None]
        top = np.array([235, 215, 190], np.float32) * sky + np.array([250, 235, 215], np.float32) * (1 - sky)
        img[:hy] = top + rng.standard_normal((hy, w, 1)).astype(np.float32) * 2
        distractors.append("horizon")
    blur = rng.uniform(0, 1.2) if rng.random() < 0.5 else 0.0
    if blur > 0.2:
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), blur), np.float32)
    img = img * rng.uniform(0.75, 1.25) + rng.uniform(-20, 20)  # exposure
    img += rng.standard_normal(img.shape).astype(np.float32) * rng.uniform(1, 4)  # sensor noise
    out = np.clip(img[pad : pad + size, pad : pad + size], 0, 255).astype(np.uint8)
    spec = PatchSpec(crowd, gsd, ground, n_people, tuple(distractors), horizon)
    return out, spec


def make_dataset(
    n: int,
    seed: int,
    size: int = 128,
    crowd_fraction: float = 0.5,
    *,
    car_parks: float = 0.0,
    real_look: float = 0.0,
    photos: tuple[U8, ...] = (),
    people: tuple[Cutout, ...] = (),
) -> tuple[U8, NDArray[np.int64]]:
    """``n`` patches (n, size, size, 3) BGR uint8 and labels (n,) (1 = crowd), deterministic in ``seed``
    (and ``photos``, ``people``); ``car_parks``, ``real_look``, ``photos``, ``people``: see :func:`make_patch`."""
    root = np.random.SeedSequence(seed)
    children = root.spawn(n)
    images = np.zeros((n, size, size, 3), np.uint8)
    labels = np.zeros(n, np.int64)
    for i, ss in enumerate(children):
        rng = np.random.default_rng(ss)
        crowd = bool(rng.random() < crowd_fraction)
        images[i], _ = make_patch(rng, crowd, size, car_parks=car_parks, real_look=real_look, photos=photos,
                                  people=people)  # fmt: skip
        labels[i] = int(crowd)
    return images, labels


# the second look's look-alikes among its negatives, and how often each is drawn
_LOOK_ALIKES = ("walkers", "birds", "flowers", "stalls", "branches", "clutter", "city", "roofs", "market")
_LOOK_ALIKE_P = (0.18, 0.09, 0.09, 0.09, 0.09, 0.09, 0.13, 0.13, 0.11)
# the second look's crowds are drawn at 2-12 cm/px (people 14 px long and more): finer detail than the
# first look's, whose crowds span the whole GSD_RANGE; tiny realistic people on real grounds taught
# the network that any busy texture is crowd (docs/benchmarks.md, a1 against rl4)
_REAL_CROWD_GSD = (GSD_RANGE[0], 0.12)
# the coarsest view of the second look's negatives (car parks, city blocks, packed roofs, street markets):
# a frame brought to the working scale without telemetry can be at 50-80 cm/px, where nothing is a crowd
_REAL_COARSEST = 0.8


def real_patch(
    rng: np.random.Generator,
    crowd: bool,
    size: int = 128,
    *,
    car_parks: float = 0.0,
    photos: tuple[U8, ...] = (),
    people: tuple[Cutout, ...] = (),
) -> tuple[U8, PatchSpec]:
    """A patch of the second look (:mod:`common.model.look`): people under one sun, foreshortened by
    a tilted view, in crowd layouts (filling, lining a street, groups, an edge); on a crop of one of
    ``photos`` (40 % of the patches, where given) or a procedural ground; a third of the crowds and
    of the walkers made of real ``people`` cut out (where given), the rest drawn; negatives with
    look-alikes (60 %: walkers, birds, flowers, stalls, branches, clutter, city blocks, packed roofs,
    street markets) and ``car_parks`` car parks (seen from 6-80 cm/px, cars from above,
    :func:`look.top_view_cars`); through the camera."""
    from .cutouts import paste_people
    from .look import (
        camera,
        canopy_shadows,
        crowd_layout,
        draw_look_alike,
        draw_people_real,
        real_ground,
        top_view_cars,
        walker_count,
    )

    gsd = _sample_gsd(rng)
    pad = 16
    big = size + 2 * pad
    car_park = not crowd and car_parks > 0 and rng.random() < car_parks
    if car_park:  # also from higher than people are drawn: a car park seen from afar is crowd-like
        gsd = _log_uniform(rng, 0.06, _REAL_COARSEST)
    elif crowd and gsd > _REAL_CROWD_GSD[1]:
        gsd = _log_uniform(rng, *_REAL_CROWD_GSD)
    look_alike = ""  # chosen before the ground, so that the ground is drawn at the look-alike's scale
    if not crowd and not car_park and rng.random() < 0.6:
        look_alike = str(rng.choice(_LOOK_ALIKES, p=_LOOK_ALIKE_P))
        if look_alike == "city":  # seen from higher up: blocks are tens of metres
            gsd = _log_uniform(rng, 0.12, _REAL_COARSEST)
        elif look_alike in ("roofs", "market"):
            gsd = _log_uniform(rng, 0.06, _REAL_COARSEST)
    sun_az = rng.uniform(0, 2 * math.pi)
    sun_el = math.radians(rng.uniform(15, 75))
    tilt = math.radians(rng.uniform(10, 55)) if rng.random() < 0.4 else math.radians(rng.uniform(0, 8))
    img = None
    if photos and not car_park and rng.random() < 0.4:
        for _ in range(3):
            img = real_ground(photos, big, rng)
            if img is not None:
                break
    grounds = [Ground.GRASS, Ground.ASPHALT, Ground.PAVING, Ground.SAND, Ground.SOIL]
    if not crowd:
        grounds += [Ground.ROOF, Ground.GRAVEL, Ground.WATER, Ground.GRASS, Ground.GRAVEL]
    if car_park:
        grounds = [Ground.ASPHALT, Ground.PAVING]
    ground = Ground.PHOTO if img is not None else grounds[int(rng.integers(0, len(grounds)))]
    if img is None:
        img = ground_texture(ground, big, big, rng, gsd)
    distractors: list[str] = []
    n_people = 0
    if car_park:  # cars seen from above in their paint, in rows with or without lines, under trees' shadows
        draw_car_park(img, gsd, rng, car=top_view_cars(sun_az), lines=bool(rng.random() < 0.5),
                      skew_deg=rng.uniform(2.0, 10.0))  # fmt: skip
        if rng.random() < 0.5:
            canopy_shadows(img, gsd, rng, sun_az)
        distractors.append("car_park")
    for _ in range(int(rng.integers(0, 3))):
        kind = str(rng.choice(["car", "tree", "bush", "marking"]))
        _draw_scenery(img, kind, big, gsd, rng)
        distractors.append(kind)
    layout = ""
    if crowd:
        pts, layout = crowd_layout(rng, big, gsd)
        if people and rng.random() < 1 / 3:
            paste_people(img, pts, gsd, people, rng)
            layout += "/cut"
        else:
            draw_people_real(img, pts, gsd, rng, sun_azimuth=sun_az, sun_elevation=sun_el, tilt=tilt,
                             muted=rng.uniform(0.5, 0.95))  # fmt: skip
        n_people += len(pts)
    elif look_alike:
        kind = look_alike
        if kind == "walkers" and people and rng.random() < 1 / 3:
            k = walker_count(rng, big, big, gsd)
            paste_people(img, rng.uniform(0, big, (k, 2)), gsd, people, rng)
            n_people += k
            kind = "walkers/cut"
        else:
            n_people += draw_look_alike(img, gsd, rng, kind, sun_az, sun_el)
        distractors.append(kind)
    out = camera(img, rng, tilt=tilt / (math.pi / 2))[pad : pad + size, pad : pad + size]
    spec = PatchSpec(crowd, gsd, ground, n_people, tuple(distractors), False, "real", layout)
    return np.ascontiguousarray(out), spec
