"""The detector on real photographs without crowds: how much of each frame it calls crowd.

``semmap model eval --real DIR`` runs every .jpg/.png of ``DIR`` through a :class:`Detector` at
its default working scale (or a small pyramid of scales) and reports, per file and overall, the
fraction of heatmap cells called crowd (p > threshold) and the highest p. The cells tile the frame
evenly (stride 8 at the working scale), so the fraction of cells is the fraction of the frame's
analysed area. Such a folder holds frames without crowds: every fraction there is a false alarm,
and the target is at most 2 % of each frame.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from .detector import Detector, Heatmap
from .errors import ModelError

__all__ = ["TARGET_FRACTION", "RealFrameResult", "crowd_fraction", "evaluate_real", "real_images", "summarise"]

TARGET_FRACTION = 0.02  # of each frame, at most (the real validation set has no crowds)
_SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass(frozen=True)
class RealFrameResult:
    """One frame: its size, the heatmap's size, the fraction of cells above threshold and the max p."""

    file: str
    width: int
    height: int
    cells: int
    fraction: float
    max_p: float
    scales: tuple[float, ...]


def crowd_fraction(hm: Heatmap, threshold: float = 0.5) -> float:
    """Fraction of the heatmap's cells with p > ``threshold``."""
    return float(np.mean(hm.prob > threshold))


def real_images(folder: Path) -> list[Path]:
    """The .jpg/.png files of ``folder``, sorted by name; an error names a missing or empty folder."""
    if not folder.is_dir():
        msg = f"real image folder {folder} is a file, not a folder" if folder.exists() else \
            f"real image folder {folder} not found"  # fmt: skip
        raise ModelError(msg)
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in _SUFFIXES)
    if not files:
        msg = f"no .jpg/.png images in {folder}"
        raise ModelError(msg)
    return files


def _read(path: Path) -> NDArray[np.uint8]:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        msg = f"could not read image {path}"
        raise ModelError(msg)
    return np.asarray(img, dtype=np.uint8)


def evaluate_real(
    det: Detector, folder: Path, threshold: float = 0.5, pyramid: tuple[float, ...] = ()
) -> list[RealFrameResult]:
    """Every image of ``folder`` at the detector's working scale, or through ``det.infer_pyramid``
    with the relative ``pyramid`` scales (e.g. ``(1.0, 0.5)``) when given."""
    out: list[RealFrameResult] = []
    for path in real_images(folder):
        img = _read(path)
        hm = det.infer_pyramid(img, pyramid) if pyramid else det.infer(img)
        out.append(
            RealFrameResult(
                file=path.name,
                width=img.shape[1],
                height=img.shape[0],
                cells=int(hm.prob.size),
                fraction=crowd_fraction(hm, threshold),
                max_p=float(hm.prob.max()),
                scales=tuple(pyramid) if pyramid else (1.0,),
            )
        )
    return out


def summarise(results: list[RealFrameResult], threshold: float) -> dict[str, Any]:
    """One JSON-ready object: per file, then the worst and mean fractions, the max p, files over target."""
    fractions = [r.fraction for r in results]
    return {
        "threshold": threshold,
        "target_fraction": TARGET_FRACTION,
        "files": [asdict(r) for r in results],
        "n": len(results),
        "max_fraction": max(fractions),
        "mean_fraction": float(np.mean(fractions)),
        "max_p": max(r.max_p for r in results),
        "files_over_target": sum(f > TARGET_FRACTION for f in fractions),
    }
