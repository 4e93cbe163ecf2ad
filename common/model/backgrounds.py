"""Real aerial photographs without crowds, for mining hard negatives (``semmap train --backgrounds DIR``).

A :class:`BackgroundLibrary` holds the .jpg/.png files of a folder, read once, in name order, so
that a seed gives the same training for the same folder. The files' names and SHA-256 are recorded
in the weights' metadata.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from .errors import ModelError

__all__ = ["BackgroundLibrary"]

U8 = NDArray[np.uint8]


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

    def manifest(self) -> list[dict[str, str]]:
        """Names and SHA-256 of the photos (for the weights' metadata)."""
        return [{"file": n, "sha256": h} for n, h in zip(self.names, self.sha256, strict=True)]
