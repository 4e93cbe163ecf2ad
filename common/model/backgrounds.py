"""Real aerial photographs without crowds, for mining hard negatives (``semmap train --backgrounds DIR``).

A :class:`BackgroundLibrary` holds the .jpg/.png files of a folder, read once, in name order, so
that a seed gives the same training for the same folder. The files' names and SHA-256 are recorded
in the weights' metadata.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from .data import _log_uniform
from .errors import ModelError

__all__ = ["BackgroundLibrary", "nodata_share"]

U8 = NDArray[np.uint8]


def nodata_share(img: NDArray[Any]) -> float:
    """The share of ``img``'s pixels that are a photo's no-data fill: pure white or pure black."""
    return float(((img.min(axis=2) >= 250) | (img.max(axis=2) <= 4)).mean())


@dataclass(frozen=True)
class BackgroundLibrary:
    """Real photos (BGR uint8) and their file names and hashes."""

    images: tuple[U8, ...]
    names: tuple[str, ...]
    sha256: tuple[str, ...]

    @classmethod
    def from_folder(cls, folder: str | Path) -> BackgroundLibrary:
        from .realeval import real_images  # the same folder rules as `model eval --real`

        files = real_images(Path(folder))
        images, hashes = [], []
        for path in files:
            data = path.read_bytes()
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                msg = f"could not read background image {path}"
                raise ModelError(msg)
            images.append(np.asarray(img, dtype=np.uint8))
            hashes.append(hashlib.sha256(data).hexdigest())
        return cls(tuple(images), tuple(p.name for p in files), tuple(hashes))

    def windows(self, n: int, rng: np.random.Generator, zooms: tuple[float, float] = (0.2, 1.0)) -> U8:
        """``n`` random 128-px windows (n, 128, 128, 3) BGR uint8 of the photos: a photo at random, a
        zoom log-uniform in ``zooms``, a quarter turn, a place; windows with more than 1 % no-data
        (pure white or black) are drawn again. Deterministic in ``rng``."""
        size = 128
        if n < 1 or not self.images:
            msg = f"windows need n >= 1 and photos, got n={n} and {len(self.images)} photos"
            raise ModelError(msg)
        out = np.zeros((n, size, size, 3), np.uint8)
        k = 0
        for _ in range(50 * n):
            if k == n:
                break
            img = self.images[int(rng.integers(0, len(self.images)))]
            zoom = _log_uniform(rng, *zooms)
            h, w = img.shape[:2]
            if min(h, w) * zoom < size:
                continue
            cw = int(size / zoom)  # the window's side in the photo's pixels
            y0, x0 = int(rng.integers(0, h - cw + 1)), int(rng.integers(0, w - cw + 1))
            crop = cv2.resize(img[y0 : y0 + cw, x0 : x0 + cw], (size, size), interpolation=cv2.INTER_AREA)
            win = np.rot90(crop, int(rng.integers(0, 4)))
            if nodata_share(win) <= 0.01:
                out[k] = win
                k += 1
        if k < n:
            msg = f"only {k} of {n} windows without no-data found in {list(self.names)}"
            raise ModelError(msg)
        return out

    def manifest(self) -> list[dict[str, str]]:
        """Names and SHA-256 of the photos (for the weights' metadata)."""
        return [{"file": n, "sha256": h} for n, h in zip(self.names, self.sha256, strict=True)]
