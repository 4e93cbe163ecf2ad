"""A contact sheet: generated patches beside windows of real photos at the network's input scale
(``semmap model sheet``), to look at the generator next to the world (issue 9 §2).

Rows of ``cols`` patches: first crowd patches, then negatives, then (with ``real``) 128-px windows of
the real photos, each photo at a few zooms so that its people, cars and trees come out at the sizes
the generated ones span. A label strip over each row says what it holds.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import cv2
import numpy as np
from numpy.typing import NDArray

from .data import make_patch

if TYPE_CHECKING:
    from .cutouts import Cutout

__all__ = ["contact_sheet"]

U8 = NDArray[np.uint8]
_ZOOMS = (1.0, 0.5, 0.25)


def _label(text: str, width: int) -> U8:
    strip = np.full((18, width, 3), 40, np.uint8)
    cv2.putText(strip, text, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (235, 235, 235), 1, cv2.LINE_AA)
    return strip


def _real_windows(photos: Sequence[U8], n: int, rng: np.random.Generator) -> list[U8]:
    out: list[U8] = []
    for k in range(n):
        img = photos[k % len(photos)]
        zoom = _ZOOMS[(k // len(photos)) % len(_ZOOMS)]
        small = cv2.resize(img, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_AREA) if zoom < 1 else img
        h, w = small.shape[:2]
        if min(h, w) < 128:
            continue
        y, x = int(rng.integers(0, h - 127)), int(rng.integers(0, w - 127))
        out.append(np.ascontiguousarray(small[y : y + 128, x : x + 128]))
    return out


def contact_sheet(
    seed: int,
    rows: int = 3,
    cols: int = 10,
    *,
    real_look: float = 0.0,
    car_parks: float = 0.0,
    photos: Sequence[U8] = (),
    people: tuple[Cutout, ...] = (),
    real: Sequence[U8] = (),
) -> U8:
    """The sheet (BGR uint8): ``rows`` rows of crowd patches, ``rows`` of negatives (the generator's
    settings as in :func:`common.model.data.make_patch`), then ``rows`` of windows of ``real`` photos."""
    rng = np.random.default_rng(seed)
    width = cols * 128
    blocks: list[U8] = []
    for crowd, name in ((True, "crowd patches"), (False, "negatives")):
        blocks.append(_label(f"{name} (real look {real_look:g}, car parks {car_parks:g})", width))
        for _ in range(rows):
            tiles = [make_patch(rng, crowd, 128, car_parks=car_parks, real_look=real_look, photos=tuple(photos),
                                people=people)[0] for _ in range(cols)]  # fmt: skip
            blocks.append(np.hstack(tiles))
    if real:
        wins = _real_windows(real, rows * cols, rng)
        blocks.append(_label("real photos, zoom 1, 0.5, 0.25", width))
        for r in range(0, len(wins), cols):
            tiles = wins[r : r + cols]
            tiles += [np.zeros((128, 128, 3), np.uint8)] * (cols - len(tiles))
            blocks.append(np.hstack(tiles))
    return np.vstack(blocks)
