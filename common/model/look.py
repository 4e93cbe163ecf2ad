"""The generator's second look: people, crowds, look-alikes and a camera closer to real drone photos.

Issue 9 found the issue-3 patches (saturated clothes, an ellipse per person, crowds filling the
view) too unlike the world: the shipped weights missed a real nadir street lined with a dense crowd
in muted clothes with long shadows. :func:`common.model.data.make_patch` draws the share
``real_look`` of its patches (``semmap train --real-look``) the other way, with these routines:

- people (:func:`draw_people_real`): muted clothing (black, grey, navy, denim, beige, white) as well as
  bright, hair of several tones, a cap or bare skin now and then, arms' skin at the shoulders;
  standing figures foreshortened by the view's tilt (legs, torso, head along the image's up); one sun
  per patch, each person's shadow as long as the sun's elevation makes it, the sun-side of the body
  lit; near figures drawn over far ones, so dense crowds overlap;
- crowd layouts (:func:`crowd_layout`): a crowd filling the view, bands lining a street (one side or
  both), clustered groups, the edge of a crowd that holds the patch's centre; densities 0.3-4 per m2;
- grounds: a crop of a real photo (``backgrounds``, the ``train/`` photos: scale, turn and colour
  randomised) or the procedural materials;
- look-alikes among the negatives: sparse walkers (up to a dozen, at most 0.04 per m2), bird
  colonies (many small bright blobs with shadows), flower beds, market stalls and umbrellas, dead
  wood, roof clutter, city blocks, packed roofs; car parks' cars seen from above
  (:func:`top_view_cars`) under trees' shadows (:func:`canopy_shadows`);
- the camera (:func:`camera`): white balance, saturation, haze, vignetting, motion blur and defocus,
  sensor noise, JPEG, and now and then a random 3x3 convolution (a domain randomisation, so the
  network cannot lean on the renderer's look).

Every routine draws with the generator it is given and nothing else, so a seed gives one patch.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray

from .backgrounds import nodata_share
from .data import _SCALE, _SHIFT, CarPainter, _ellipse, _log_uniform, _pt

__all__ = [
    "camera",
    "canopy_shadows",
    "crowd_layout",
    "draw_look_alike",
    "draw_people_real",
    "real_ground",
    "top_view_cars",
    "walker_count",
]

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]

# BGR; muted clothes first (most people wear them), then bright ones
_MUTED = np.array(
    [
        (25, 25, 28), (45, 45, 50), (70, 70, 72), (115, 115, 118), (160, 160, 160), (225, 225, 228),
        (70, 40, 30), (120, 85, 55), (150, 110, 80), (60, 85, 75), (45, 65, 95), (150, 180, 200),
        (110, 150, 165), (85, 105, 120),
    ],
    dtype=np.float32,
)  # fmt: skip
_BRIGHT = np.array(
    [
        (40, 40, 200), (200, 60, 30), (30, 160, 230), (60, 140, 60), (150, 60, 150), (0, 200, 255),
        (200, 200, 80), (90, 40, 160), (80, 80, 230), (180, 130, 240),
    ],
    dtype=np.float32,
)  # fmt: skip
_HAIR = np.array([(20, 22, 25), (25, 35, 50), (40, 60, 90), (70, 110, 150), (120, 120, 125), (15, 15, 15)],
                 dtype=np.float32)  # fmt: skip
_HAIR_P = np.array([0.35, 0.25, 0.15, 0.08, 0.07, 0.10])
# corrugated tin, rust, tarpaulin blue, painted green and red, white, concrete (BGR)
_ROOF_PAINT = np.array(
    [(150, 150, 150), (185, 185, 180), (40, 70, 140), (60, 90, 150), (160, 90, 30), (70, 120, 60), (50, 50, 170),
     (220, 220, 220), (120, 130, 135), (90, 95, 100)],
    dtype=np.float32,
)  # fmt: skip
_SKIN = np.array([(150, 180, 230), (120, 155, 210), (90, 120, 170), (60, 85, 125), (45, 60, 90)], dtype=np.float32)


def _fill_box(img: F32, centre: tuple[float, float], size: tuple[float, float], angle_deg: float,
              colour: float | list[float]) -> NDArray[np.float32]:  # fmt: skip
    """Fill the rectangle ``size`` turned by ``angle_deg`` about ``centre`` (``cv2.boxPoints``), anti-aliased
    at the generator's sub-pixel precision; its four corners."""
    box = cv2.boxPoints((centre, size, angle_deg))
    cv2.fillPoly(img, [np.round(box * _SCALE).astype(np.int32)], colour, cv2.LINE_AA, _SHIFT)
    return np.asarray(box, np.float32)


def _away_from_sun(sun_azimuth: float) -> NDArray[np.float64]:
    """The unit vector in the image along which shadows fall: away from the sun at ``sun_azimuth``
    (radians, 0 = the sun towards +x)."""
    return np.array([-math.cos(sun_azimuth), -math.sin(sun_azimuth)])


def _colours(rng: np.random.Generator, n: int, muted: float) -> F32:
    pick_muted = rng.random(n) < muted
    out = np.where(
        pick_muted[:, None],
        _MUTED[rng.integers(0, len(_MUTED), n)],
        _BRIGHT[rng.integers(0, len(_BRIGHT), n)],
    )
    return np.asarray(out * rng.uniform(0.8, 1.1, (n, 1)), np.float32)


def draw_people_real(
    img: F32,
    xy_px: NDArray[np.float64],
    gsd: float,
    rng: np.random.Generator,
    *,
    sun_azimuth: float,
    sun_elevation: float,
    tilt: float = 0.0,
    muted: float = 0.7,
) -> None:
    """Paint standing people whose feet are at pixel positions ``xy_px`` (N, 2) of ``img`` (float32
    BGR, in place), at ``gsd`` metres per pixel.

    ``sun_azimuth`` (radians, in the image: 0 = the sun towards +x) and ``sun_elevation`` (radians
    above the horizon) set every shadow's direction (away from the sun) and length (1.7 m /
    tan(elevation)); ``tilt`` (radians from nadir) foreshortens the figures along the image's up
    (-y); ``muted``: the share of people in muted clothes.
    """
    n = len(xy_px)
    if n == 0:
        return
    tall = 1.7 * math.sin(tilt) / gsd  # a standing person's projected height, px
    sh = 0.46 / gsd
    size = rng.uniform(0.85, 1.15, n)
    top = _colours(rng, n, muted)
    legs = _colours(rng, n, 0.9)
    hair = _HAIR[rng.choice(len(_HAIR), n, p=_HAIR_P)]
    skin = _SKIN[rng.integers(0, len(_SKIN), n)]
    head_kind = rng.random(n)  # < 0.08: a cap in a clothing colour, < 0.16: bare skin (bald, or a face)
    facing = rng.uniform(0, 180, n)
    sx, sy = (float(v) for v in _away_from_sun(sun_azimuth))
    shadow_len = 1.7 / max(math.tan(sun_elevation), 0.2) / gsd
    shadow = np.zeros(img.shape[:2], np.float32)
    for (x, y), s in zip(xy_px, size, strict=True):
        length = shadow_len * s
        _ellipse(shadow, x + sx * length * 0.5, y + sy * length * 0.5, max(length * 0.5, 0.6),
                 max(sh * 0.33 * s, 0.5), math.degrees(math.atan2(sy, sx)), np.array([1.0], np.float32))  # fmt: skip
    dark = rng.uniform(0.35, 0.6)
    img *= (1.0 - dark * np.clip(shadow, 0, 1))[..., None]
    lit = -_away_from_sun(sun_azimuth) * sh * 0.12  # the sun-side of each body
    for i in np.argsort(xy_px[:, 1], kind="stable"):  # far (top) first: near figures cover them
        x, y = float(xy_px[i, 0]), float(xy_px[i, 1])
        s = float(size[i])
        if sh * s < 1.3:  # a person of a pixel or two: a soft blob and its shadow only
            cv2.circle(img, _pt(x, y - tall * 0.5 * s), max(round(0.5 * sh * s * _SCALE), 6), top[i].tolist(), -1,
                       cv2.LINE_AA, _SHIFT)  # fmt: skip
            continue
        if tall * s > 1.5:  # legs, visible only when the view is tilted
            _ellipse(img, x, y - tall * 0.25 * s, sh * 0.3 * s, tall * 0.25 * s, 0.0, legs[i])
        body_y = y - tall * 0.62 * s
        angle = float(facing[i]) * (1.0 - min(tilt / 0.8, 1.0))
        _ellipse(img, x, body_y, sh * 0.5 * s, max(sh * 0.28 * s, tall * 0.2 * s), angle, top[i])
        _ellipse(img, x + lit[0], body_y + lit[1], sh * 0.3 * s, max(sh * 0.16 * s, tall * 0.12 * s), angle,
                 np.minimum(top[i] * 1.18 + 8, 255))  # fmt: skip
        if head_kind[i] > 0.8:  # bare arms at the shoulders
            for side in (-1.0, 1.0):
                a = math.radians(angle)
                _ellipse(img, x + side * sh * 0.48 * s * math.cos(a), body_y + side * sh * 0.48 * s * math.sin(a),
                         sh * 0.09 * s, sh * 0.09 * s, 0.0, skin[i])  # fmt: skip
        head_col = top[i] if head_kind[i] < 0.08 else skin[i] if head_kind[i] < 0.16 else hair[i]
        hr = 0.1 / gsd * s
        _ellipse(img, x, y - tall * 0.94 * s, hr, hr * (1.0 + 0.2 * math.sin(tilt)), 0.0, head_col)


def crowd_layout(rng: np.random.Generator, size: int, gsd: float) -> tuple[NDArray[np.float64], str]:
    """Where the people of a crowd patch of ``size`` px stand (pixel positions (N, 2)), and which
    layout: ``fill``, ``street`` (bands along one or both sides of a street), ``groups`` or ``edge``
    (a crowd whose boundary passes near the centre, the centre inside). The centre of the patch is
    always crowd, so the patch's label (its central cell) is."""
    area = (size * gsd) ** 2
    density = _log_uniform(rng, 0.3, 4.0)
    kind = str(rng.choice(["fill", "street", "groups", "edge"], p=[0.35, 0.3, 0.15, 0.2]))
    c = size / 2

    def uniform(k: int) -> NDArray[np.float64]:
        return rng.uniform(-4, size + 4, (k, 2))

    if kind == "fill":
        pts = uniform(max(int(rng.poisson(density * area)), 12))
    elif kind == "street":
        theta = rng.uniform(0, math.pi)
        u, v = np.array([math.cos(theta), math.sin(theta)]), np.array([-math.sin(theta), math.cos(theta)])
        width = rng.uniform(2.5, 8.0) / gsd
        bands = [rng.uniform(-0.2, 0.2) * width]
        if rng.random() < 0.5:  # the other side of the street
            bands.append(bands[0] + rng.choice([-1.0, 1.0]) * (width + rng.uniform(6.0, 14.0) / gsd))
        pts_l = []
        for off in bands:
            k = max(int(rng.poisson(density * width * gsd * size * 1.5 * gsd)), 8)
            along = rng.uniform(-0.75, 0.75, k) * size
            across = off + rng.uniform(-0.5, 0.5, k) * width
            pts_l.append(c + along[:, None] * u + across[:, None] * v)
        pts = np.concatenate(pts_l)
    elif kind == "groups":
        n_groups = max(int(area * density / 12), 3)
        centres = np.concatenate([[[c, c]], uniform(n_groups - 1)])
        per = rng.integers(5, 20, n_groups)
        spread = rng.uniform(0.8, 2.0) / gsd
        pts = np.concatenate([g + rng.normal(0, spread, (k, 2)) for g, k in zip(centres, per, strict=True)])
    else:  # edge: the crowd on one side of a wavy line that passes 2-20 % of the patch beyond the centre
        pts = uniform(max(int(rng.poisson(density * area)), 24))
        theta = rng.uniform(0, 2 * math.pi)
        normal = np.array([math.cos(theta), math.sin(theta)])
        d = (pts - c) @ normal
        along = (pts - c) @ np.array([-normal[1], normal[0]])
        wave = rng.uniform(0.02, 0.08) * size * np.sin(along / size * rng.uniform(3, 9) + rng.uniform(0, 6))
        pts = pts[d < rng.uniform(0.05, 0.2) * size + wave]
    return np.asarray(pts, np.float64), kind


def real_ground(photos: tuple[U8, ...], size: int, rng: np.random.Generator) -> F32 | None:
    """A (size, size, 3) float32 crop of one of ``photos`` at a random zoom, turn and colour, or None
    where the crop would hold the photo's no-data border (white or black)."""
    img = photos[int(rng.integers(0, len(photos)))]
    h, w = img.shape[:2]
    zoom = _log_uniform(rng, 0.2, 1.2)
    side = min(round(size / zoom), h, w)
    y0, x0 = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
    crop = img[y0 : y0 + side, x0 : x0 + side]
    if nodata_share(crop) > 0.01:
        return None
    crop = np.rot90(cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA if side > size else cv2.INTER_LINEAR),
                    int(rng.integers(0, 4)))  # fmt: skip
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    return np.ascontiguousarray(crop, np.float32) * rng.uniform(0.9, 1.1, 3).astype(np.float32)


def walker_count(rng: np.random.Generator, h: int, w: int, gsd: float) -> int:
    """How many sparse walkers an (h, w) px negative at ``gsd`` holds: 1 up to a dozen, at most 0.04
    per m2 (more would be a crowd)."""
    return int(rng.integers(1, int(min(12, max(1, math.floor(0.04 * h * w * gsd * gsd)))) + 1))


def draw_look_alike(img: F32, gsd: float, rng: np.random.Generator, kind: str, sun_azimuth: float,
                    sun_elevation: float) -> int:  # fmt: skip
    """A negative's look-alike of a crowd over ``img`` (in place): ``walkers`` (up to a dozen people,
    at most 0.04 per m2), ``birds`` (a colony of small bright blobs), ``flowers`` (a bed of small
    coloured dots), ``stalls`` (market stalls and umbrellas), ``branches`` (dead wood and driftwood:
    a tangle of pale and dark sticks with their shadows), ``clutter`` (a roof's or a yard's boxes,
    vents and pipes), ``city`` (blocks of roofs with clutter, cars in the streets between; for
    10-50 cm/px), ``roofs`` (a packed quarter of small corrugated roofs of many colours) or
    ``market`` (a street market: umbrellas and tarpaulins in a row along one or both sides of a
    shaded street, a wall behind them). Returns the people drawn (walkers)."""
    h, w = img.shape[:2]
    if kind == "branches":
        shade = np.zeros(img.shape[:2], np.float32)
        sticks = []
        for _ in range(int(rng.integers(1, 4))):  # a few heaps, each of many sticks
            cx, cy = rng.uniform(0, [w, h])
            for _ in range(int(rng.integers(10, 60))):
                length = rng.uniform(0.5, 4.0) / gsd
                ang = rng.uniform(0, math.pi)
                x0, y0 = cx + rng.normal(0, 0.25 * w), cy + rng.normal(0, 0.25 * h)
                x1, y1 = x0 + length * math.cos(ang), y0 + length * math.sin(ang)
                sticks.append((x0, y0, x1, y1, max(round(rng.uniform(0.03, 0.15) / gsd), 1)))
        off = _away_from_sun(sun_azimuth) * max(0.15 / gsd, 1.0)
        for x0, y0, x1, y1, t in sticks:
            cv2.line(shade, _pt(x0 + off[0], y0 + off[1]), _pt(x1 + off[0], y1 + off[1]), 1.0, t, cv2.LINE_AA, _SHIFT)
        img *= (1.0 - 0.45 * np.clip(shade, 0, 1))[..., None]
        for x0, y0, x1, y1, t in sticks:
            col = np.array([200, 205, 210], np.float32) * rng.uniform(0.5, 1.1) if rng.random() < 0.6 else (
                np.array([50, 70, 90], np.float32) * rng.uniform(0.6, 1.3))  # fmt: skip
            cv2.line(img, _pt(x0, y0), _pt(x1, y1), col.tolist(), t, cv2.LINE_AA, _SHIFT)
        return 0
    if kind == "city":  # blocks of roofs with their clutter, streets between them with cars
        from .data import Ground, car_paint, ground_texture

        car = top_view_cars(sun_azimuth)

        street = rng.uniform(8, 16) / gsd
        x = -rng.uniform(0, 30) / gsd
        while x < w:
            bw = rng.uniform(8, 35) / gsd
            y = -rng.uniform(0, 30) / gsd
            while y < h:
                bh = rng.uniform(8, 35) / gsd
                x0, y0, x1, y1 = (int(max(v, 0)) for v in (x, y, min(x + bw, w), min(y + bh, h)))
                if x1 > x0 and y1 > y0:
                    roof = ground_texture(Ground.ROOF, y1 - y0, x1 - x0, rng, gsd)
                    img[y0:y1, x0:x1] = roof
                    draw_look_alike(img[y0:y1, x0:x1], gsd, rng, "clutter", sun_azimuth, sun_elevation)
                for _ in range(int(rng.integers(0, 6))):  # cars along the street below the block
                    cx, cy = rng.uniform(x, x + bw), y + bh + rng.uniform(0.2, 0.8) * street
                    paint = car_paint(rng)
                    car(img, float(cx), float(cy), rng.normal(0, 3), gsd, rng, paint)
                y += bh + street
            x += bw + street
        return 0
    if kind == "roofs":  # a packed informal quarter: small corrugated roofs of many colours, dark gaps
        theta = rng.uniform(0, 180)
        cell = rng.uniform(2.5, 7.0) / gsd
        c, s_ = math.cos(math.radians(theta)), math.sin(math.radians(theta))
        img *= rng.uniform(0.3, 0.6)  # the alleys between the roofs are in shade
        reach = int(math.hypot(w, h) / cell) + 2
        for i in range(-reach, reach + 1):
            for j in range(-reach, reach + 1):
                x = w / 2 + (i * c - j * s_) * cell + rng.normal(0, 0.15) * cell
                y = h / 2 + (i * s_ + j * c) * cell + rng.normal(0, 0.15) * cell
                if not (-cell < x < w + cell and -cell < y < h + cell):
                    continue
                col = _ROOF_PAINT[int(rng.integers(0, len(_ROOF_PAINT)))] * rng.uniform(0.7, 1.15)
                size = (cell * rng.uniform(0.6, 1.0), cell * rng.uniform(0.6, 1.0))
                box = _fill_box(img, (x, y), size, theta + rng.normal(0, 6), col.tolist())
                if cell > 8:  # corrugation
                    for k in range(1, 5):
                        a, b = box[0] + (box[1] - box[0]) * k / 5, box[3] + (box[2] - box[3]) * k / 5
                        cv2.line(img, _pt(*a), _pt(*b), (col * 0.8).tolist(), 1, cv2.LINE_AA, _SHIFT)
        return 0
    if kind == "clutter":
        for _ in range(int(rng.integers(10, 60))):
            x, y = rng.uniform(0, [w, h])
            bw, bh = rng.uniform(0.3, 2.0, 2) / gsd
            col = _MUTED[int(rng.integers(0, len(_MUTED)))] * rng.uniform(0.8, 1.15)
            corners = cv2.boxPoints(((x, y), (bw, bh), rng.uniform(0, 90)))
            sh = corners + _away_from_sun(sun_azimuth) * max(0.3 / gsd, 1.0)
            cv2.fillPoly(img, [np.round(sh * _SCALE).astype(np.int32)], (img[int(y) % h, int(x) % w] * 0.6).tolist(),
                         cv2.LINE_AA, _SHIFT)  # fmt: skip
            cv2.fillPoly(img, [np.round(corners * _SCALE).astype(np.int32)], col.tolist(), cv2.LINE_AA, _SHIFT)
        return 0
    if kind == "walkers":
        k = walker_count(rng, h, w, gsd)
        draw_people_real(img, rng.uniform(0, [w, h], (k, 2)), gsd, rng, sun_azimuth=sun_azimuth,
                         sun_elevation=sun_elevation)  # fmt: skip
        return k
    if kind == "birds":
        k = int(rng.integers(15, 80))
        body = rng.uniform(0.4, 1.6) / gsd  # gulls to pelicans
        shade = np.zeros(img.shape[:2], np.float32)
        pts = rng.uniform(0, [w, h], (k, 2))
        off = _away_from_sun(sun_azimuth) * body * 0.6
        for x, y in pts:
            _ellipse(shade, x + off[0], y + off[1], body * 0.5, body * 0.25, 0.0, np.array([1.0], np.float32))
        img *= (1.0 - 0.4 * np.clip(shade, 0, 1))[..., None]
        for x, y in pts:
            col = np.array([235, 235, 235], np.float32) * rng.uniform(0.8, 1.05)
            _ellipse(img, x, y, body * 0.5, body * 0.28, float(rng.uniform(0, 180)), col)
        return 0
    if kind == "flowers":  # a bed: green foliage, blossoms of one or two colours, no shadows
        foliage = np.array([40, 90, 45], np.float32) * rng.uniform(0.7, 1.2)
        x0, y0 = rng.uniform(-0.3, 0.5, 2) * [w, h]
        x1, y1 = x0 + rng.uniform(0.5, 1.3) * w, y0 + rng.uniform(0.5, 1.3) * h
        bed = (round(x0), round(y0)), (round(x1), round(y1))
        cv2.rectangle(img, bed[0], bed[1], foliage.tolist(), -1)
        cols = _BRIGHT[rng.integers(0, len(_BRIGHT), 2)]
        area = max(x1 - x0, 1) * max(y1 - y0, 1)
        k = int(min(area * 0.05, rng.uniform(5, 30) * area * gsd * gsd))
        r = max(0.05 / gsd, 0.5)
        for x, y in rng.uniform([x0, y0], [x1, y1], (k, 2)):
            col = cols[int(rng.integers(0, 2))] * rng.uniform(0.85, 1.1)
            cv2.circle(img, _pt(x, y), max(round(r * rng.uniform(0.6, 1.4) * _SCALE), 6), col.tolist(), -1,
                       cv2.LINE_AA, _SHIFT)  # fmt: skip
        return 0
    if kind == "market":  # a street market: umbrellas and tarpaulins in a row along a street, a wall behind
        from .data import Ground, ground_texture

        theta = rng.uniform(0, math.pi)
        u, v = np.array([math.cos(theta), math.sin(theta)]), np.array([-math.sin(theta), math.cos(theta)])
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        across = (xx - w / 2) * v[0] + (yy - h / 2) * v[1] + rng.uniform(-0.25, 0.25) * min(w, h)
        street = rng.uniform(4.0, 9.0) / gsd
        img[np.abs(across) < street / 2] *= rng.uniform(0.4, 0.75)  # the street, in the buildings' shade
        wall = (across > street / 2) & (across < street / 2 + rng.uniform(1.0, 4.0) / gsd)
        img[wall] = ground_texture(Ground.ROOF, h, w, rng, gsd)[wall] * rng.uniform(1.0, 1.4)
        sides = (1.0,) if rng.random() < 0.6 else (1.0, -1.0)
        row_reach = math.hypot(w, h)
        for side in sides:
            along = -row_reach / 2
            while along < row_reach / 2:
                span = rng.uniform(1.5, 3.0) / gsd
                along += span * rng.uniform(0.8, 1.6)
                if rng.random() < 0.2:
                    continue  # a gap in the row
                c0 = np.array([w / 2, h / 2]) + u * along + v * side * (street / 2 - span * rng.uniform(0.3, 0.7))
                col = (_BRIGHT if rng.random() < 0.6 else _MUTED)[int(rng.integers(0, 6))] * rng.uniform(0.7, 1.1)
                if rng.random() < 0.5:  # an umbrella
                    cv2.circle(img, _pt(*c0), round(span * 0.5 * _SCALE), col.tolist(), -1, cv2.LINE_AA, _SHIFT)
                else:  # a tarpaulin or an awning
                    _fill_box(img, (float(c0[0]), float(c0[1])), (span, span * rng.uniform(0.6, 1.0)),
                              math.degrees(theta) + rng.normal(0, 8), col.tolist())  # fmt: skip
        return 0
    # stalls: a grid of awnings (2-3 m) and round umbrellas, bright and striped
    step = rng.uniform(2.5, 4.0) / gsd
    theta = rng.uniform(0, 180)
    c, s = math.cos(math.radians(theta)), math.sin(math.radians(theta))
    for i in range(-int(w / step) - 2, int(w / step) + 3):
        for j in range(-int(h / step) - 2, int(h / step) + 3):
            if rng.random() < 0.3:
                continue
            x = w / 2 + (i * c - j * s) * step
            y = h / 2 + (i * s + j * c) * step
            col = _BRIGHT[int(rng.integers(0, len(_BRIGHT)))] if rng.random() < 0.7 else _MUTED[5]
            if rng.random() < 0.4:
                cv2.circle(img, _pt(x, y), round(step * 0.4 * _SCALE), col.tolist(), -1, cv2.LINE_AA, _SHIFT)
            else:
                _fill_box(img, (x, y), (step * 0.85, step * 0.85), theta, col.tolist())
    return 0


def top_view_cars(sun_azimuth: float) -> CarPainter:
    """A car painter for :func:`common.model.data.draw_car_park` as a car is seen from above: its roof,
    bonnet and boot in the body's paint, the windscreen and the rear window as dark bands across it,
    a van now and then (a longer roof, a short bonnet), its shadow falling away from the sun at
    ``sun_azimuth`` (radians, as for :func:`draw_people_real`). The first look's
    :func:`common.model.data.draw_car` paints one dark window over the middle of the roof instead,
    which at 30-80 cm/px makes every car a dark blob in a pale rim: the real car park of the
    validation set (docs/benchmarks.md) is rows of roofs in their paint."""
    away = _away_from_sun(sun_azimuth)

    def paint(img: F32, x: float, y: float, angle_deg: float, gsd: float, rng: np.random.Generator,
              colour: NDArray[np.float32]) -> None:  # fmt: skip
        van = rng.random() < 0.15
        length = (rng.uniform(4.8, 5.5) if van else rng.uniform(3.8, 5.0)) / gsd
        width = (rng.uniform(1.85, 2.0) if van else rng.uniform(1.6, 1.9)) / gsd
        a = math.radians(angle_deg)
        u = np.array([math.cos(a), math.sin(a)])  # towards the front

        def band(t0: float, t1: float, across: float, col: NDArray[np.float32], at: NDArray[np.float64]) -> None:
            c = at + u * length * (t0 + t1) / 2
            _fill_box(img, (float(c[0]), float(c[1])), ((t1 - t0) * length, across * width), angle_deg, col.tolist())

        centre = np.array([x, y])
        shade = np.zeros(img.shape[:2], np.float32)
        sc = centre + away * width * rng.uniform(0.3, 0.8)
        _fill_box(shade, (float(sc[0]), float(sc[1])), (length, width), angle_deg, 1.0)
        img *= (1.0 - 0.45 * shade)[..., None]
        band(-0.5, 0.5, 1.0, colour * 0.9, centre)  # the body's sides, a little in shade
        glass = np.array([45, 40, 38], np.float32) * rng.uniform(0.7, 1.4)
        front, roof_end = (0.38, 0.28) if van else (0.25, 0.1)
        band(front, 0.5, 0.9, colour, centre)  # bonnet
        band(roof_end, front, 0.85, glass, centre)  # windscreen
        band(-0.3, roof_end, 0.85, np.minimum(colour * 1.06 + 6, 255), centre)  # roof, catching the sky
        band(-0.4, -0.3, 0.8, glass, centre)  # rear window
        band(-0.5, -0.4, 0.9, colour, centre)  # boot

    return paint


def canopy_shadows(img: F32, gsd: float, rng: np.random.Generator, sun_azimuth: float) -> None:
    """The shadows of one to four trees standing beside ``img`` (in place): soft dark crowns 3-8 m
    across, cast away from the sun at ``sun_azimuth`` over whatever lies there (a car park's rows)."""
    h, w = img.shape[:2]
    shade = np.zeros((h, w), np.float32)
    away = _away_from_sun(sun_azimuth)
    for _ in range(int(rng.integers(1, 5))):
        r = rng.uniform(1.5, 4.0) / gsd
        c = rng.uniform(0, [w, h]) + away * r
        for _ in range(int(rng.integers(3, 7))):  # a crown is a few overlapping clumps
            cx, cy = c + rng.normal(0, 0.35 * r, 2)
            _ellipse(shade, float(cx), float(cy), r * rng.uniform(0.4, 0.7), r * rng.uniform(0.4, 0.7),
                     float(rng.uniform(0, 180)), np.array([1.0], np.float32))  # fmt: skip
    soft = cv2.GaussianBlur(shade, (0, 0), max(0.3 / gsd, 0.6))
    img *= (1.0 - rng.uniform(0.35, 0.6) * np.clip(soft, 0, 1))[..., None]


def camera(img: F32, rng: np.random.Generator, *, tilt: float) -> U8:
    """What a drone's camera does to the scene ``img`` (float32 BGR): white balance, saturation,
    haze (more in tilted views), vignetting, motion blur, defocus, exposure, sensor noise, a random
    3x3 convolution now and then, and JPEG. Returns uint8 BGR."""
    h, w = img.shape[:2]
    img = img * rng.normal(1.0, 0.06, 3).clip(0.8, 1.2).astype(np.float32)  # white balance
    grey = img.mean(axis=2, keepdims=True)
    img = grey + (img - grey) * rng.uniform(0.55, 1.1)  # real photos are less saturated than renders
    if rng.random() < 0.2 + 0.5 * min(tilt, 1.0):
        haze = np.array([205, 200, 195], np.float32) * rng.uniform(0.85, 1.05)
        a = rng.uniform(0.05, 0.35)
        img = img * (1 - a) + haze * a
    if rng.random() < 0.4:  # the patch is somewhere in a vignetted frame
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        cx, cy = rng.uniform(-1.5, 2.5) * w, rng.uniform(-1.5, 2.5) * h
        r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (4 * w * w)
        img = img * (1 - rng.uniform(0.05, 0.3) * np.clip(r2, 0, 1))[..., None]
    if rng.random() < 0.2:  # motion blur along a random direction
        n = int(rng.integers(2, 6))
        k = np.zeros((n, n), np.float32)
        k[n // 2, :] = 1.0 / n
        rot = cv2.getRotationMatrix2D(((n - 1) / 2, (n - 1) / 2), rng.uniform(0, 180), 1.0)
        kr = np.asarray(cv2.warpAffine(k, rot, (n, n)), np.float32)
        img = np.asarray(cv2.filter2D(img, -1, kr / max(float(kr.sum()), 1e-6)), np.float32)
    if rng.random() < 0.35:
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.2)), np.float32)
    if rng.random() < 0.15:  # a random convolution, half mixed in
        k = np.zeros((3, 3), np.float32)
        k[1, 1] = 1.0
        k = k + rng.normal(0, 0.15, (3, 3)).astype(np.float32)
        k /= float(k.sum()) if abs(float(k.sum())) > 0.3 else 1.0
        img = 0.5 * img + 0.5 * np.asarray(cv2.filter2D(img, -1, k), np.float32)
    img = img * rng.uniform(0.75, 1.25) + rng.uniform(-20, 20)
    img = img + rng.standard_normal(img.shape).astype(np.float32) * rng.uniform(1, 5)
    out = np.clip(img, 0, 255).astype(np.uint8)
    if rng.random() < 0.7:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(35, 92))])
        dec = cv2.imdecode(buf, cv2.IMREAD_COLOR) if ok else None
        if dec is not None:
            out = np.asarray(dec, np.uint8)
    return out
