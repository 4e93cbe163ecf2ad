"""Real people cut out of a real drone frame, pasted into the second look's crowds.

``../shared/realdata/images/train/uvify_crossing_sparse_pedestrians.jpg`` (CC BY 4.0, NCSOFT & UVify;
its README allows its people as cut-outs) shows about twenty pedestrians from 20-30 m, obliquely, in
winter coats. :data:`PEOPLE` names where seventeen of them stand (picked by eye, one cut-out each;
a pole and a person half under a tent were left out). :func:`cutouts` cuts each as a 44 x 56 px
window, its mask the pixels that differ from the pavement around the body, within a soft
ellipse (the shadow stays behind; one whose body the mask misses, a dark coat on dark asphalt,
is dropped), and :func:`paste_people` scales them to a patch's ground sampling distance
and pastes them, near figures over far ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from .backgrounds import BackgroundLibrary

__all__ = ["PEOPLE", "Cutout", "cutouts", "paste_people"]

F32 = NDArray[np.float32]


@dataclass(frozen=True)
class _Frame:
    file: str
    sha256: str
    shape: tuple[int, int]
    gsd: float  # metres per pixel at the people (shoulders about 22 px)
    centres: tuple[tuple[int, int], ...]  # pixel (x, y) of each body's centre


PEOPLE = (
    _Frame(
        "uvify_crossing_sparse_pedestrians.jpg",
        "0d18a62ef9856cea1fda44f89561b47a608aa6368cf5916185d7b27fe08e8f5b",
        (900, 1600),
        0.021,
        ((82, 197), (340, 96), (525, 230), (489, 258), (500, 291), (540, 291), (483, 318), (593, 346), (604, 406),
         (538, 461), (714, 335), (903, 445), (923, 587), (868, 631), (483, 835), (989, 873), (719, 109)),
    ),
)  # fmt: skip


@dataclass(frozen=True)
class Cutout:
    """A person: ``bgr`` (h, w, 3) float32, ``alpha`` (h, w) in 0-1, at ``gsd`` metres per pixel."""

    bgr: F32
    alpha: F32
    gsd: float


def cutouts(library: BackgroundLibrary) -> tuple[Cutout, ...]:
    """The people of :data:`PEOPLE` in the photos of ``library`` (matched by name and SHA-256; none
    where the folder does not hold that frame)."""
    h, w = 56, 44
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    ellipse = np.clip((1.0 - np.hypot((xx - w / 2) / 12.0, (yy - h / 2) / 26.0)) * 4.0, 0, 1)
    out: list[Cutout] = []
    for frame in PEOPLE:
        for name, sha, img in zip(library.names, library.sha256, library.images, strict=True):
            if name != frame.file or sha != frame.sha256 or img.shape[:2] != frame.shape:
                continue
            for x, y in frame.centres:
                y0 = min(max(y - h // 2, 0), img.shape[0] - h)  # a window inside the frame
                x0 = min(max(x - w // 2, 0), img.shape[1] - w)
                win = np.asarray(img[y0 : y0 + h, x0 : x0 + w], np.float32)
                ground = np.median(win[ellipse == 0], axis=0)  # the pavement around the body
                apart = np.clip((np.abs(win - ground).sum(axis=2) - 90.0) / 60.0, 0, 1)
                apart = cv2.morphologyEx(apart, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
                alpha = np.asarray(cv2.GaussianBlur(apart * ellipse, (0, 0), 0.7), np.float32)
                if float(alpha[20:36, 16:28].mean()) >= 0.3:  # else a dark coat on dark asphalt: no mask
                    out.append(Cutout(win, alpha, frame.gsd))
    return tuple(out)


def paste_people(
    img: F32, xy_px: NDArray[np.float64], gsd: float, people: tuple[Cutout, ...], rng: np.random.Generator
) -> None:
    """Paste a random cut-out (scaled to ``gsd``, mirrored at random) with its body's centre a little
    above each pixel position of ``xy_px`` (N, 2) (feet there), far (top) first, into ``img`` (in place)."""
    hh, ww = img.shape[:2]
    for i in np.argsort(xy_px[:, 1], kind="stable"):
        c = people[int(rng.integers(0, len(people)))]
        s = c.gsd / gsd * float(rng.uniform(0.85, 1.15))
        ph, pw = max(round(c.bgr.shape[0] * s), 2), max(round(c.bgr.shape[1] * s), 2)
        interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
        bgr = np.asarray(cv2.resize(c.bgr, (pw, ph), interpolation=interp), np.float32)
        alpha = np.asarray(cv2.resize(c.alpha, (pw, ph), interpolation=interp), np.float32)
        if rng.random() < 0.5:
            bgr, alpha = bgr[:, ::-1], alpha[:, ::-1]
        x0 = int(math.floor(xy_px[i, 0] - pw / 2))
        y0 = int(math.floor(xy_px[i, 1] - ph * 0.8))
        ys, xs = slice(max(y0, 0), min(y0 + ph, hh)), slice(max(x0, 0), min(x0 + pw, ww))
        if ys.start >= ys.stop or xs.start >= xs.stop:
            continue
        a = alpha[ys.start - y0 : ys.stop - y0, xs.start - x0 : xs.stop - x0, None]
        src = bgr[ys.start - y0 : ys.stop - y0, xs.start - x0 : xs.stop - x0]
        img[ys, xs] = img[ys, xs] * (1 - a) + src * a
