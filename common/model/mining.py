"""Hard negatives mined from the real background photos by the network being trained.

The photos of ``--backgrounds`` show no crowd (that is the contract of such a folder), so every
heatmap cell the network calls crowd there is a false alarm. :class:`NegativeMiner` runs the
network over every photo at a few zooms and 90-degree turns, takes the receptive field (128 px
window) of the cells with the highest p above ``min_p``, and hands them back as negatives; the
training loop mixes them into its batches (through the same augmentation as the generated
patches). Deterministic for a given model and generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from numpy.typing import NDArray

from .backgrounds import BackgroundLibrary, nodata_share
from .dronenet import RECEPTIVE_FIELD, STRIDE, DroneNet
from .train import preprocess_batch

__all__ = ["NegativeMiner"]

U8 = NDArray[np.uint8]


@dataclass(frozen=True)
class NegativeMiner:
    """Windows of ``library``'s photos that the network calls crowd (at most ``per_round`` a round)."""

    library: BackgroundLibrary
    zooms: tuple[float, ...] = (0.2, 0.3, 0.45, 0.65, 1.0)
    per_round: int = 600
    min_p: float = 0.3

    def mine(self, model: DroneNet, rng: np.random.Generator, bf16: bool) -> U8:
        """Up to ``per_round`` windows (n, 128, 128, 3) BGR uint8, the most confident false alarms first
        across all photos and zooms (each photo and zoom contributes at most a fair share)."""
        found: list[tuple[float, U8]] = []
        share = max(self.per_round // max(len(self.library.images) * len(self.zooms) // 2, 1), 8)
        was_training = model.training
        model.eval()
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            for img in self.library.images:
                for zoom in self.zooms:
                    h, w = img.shape[:2]
                    nw, nh = round(w * zoom), round(h * zoom)
                    if min(nw, nh) < RECEPTIVE_FIELD:
                        continue
                    resized = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA if zoom < 1 else cv2.INTER_LINEAR)
                    small: U8 = np.ascontiguousarray(np.rot90(resized, int(rng.integers(0, 4))), dtype=np.uint8)
                    prob = model.probabilities(preprocess_batch(small[None]))[0].float().numpy()
                    ii, jj = np.nonzero(prob > self.min_p)
                    if len(ii) == 0:
                        continue
                    order = np.argsort(-prob[ii, jj])[:share]
                    for k in order:
                        y0, x0 = STRIDE * int(ii[k]), STRIDE * int(jj[k])
                        win = small[y0 : y0 + RECEPTIVE_FIELD, x0 : x0 + RECEPTIVE_FIELD]
                        if win.shape[:2] == (RECEPTIVE_FIELD, RECEPTIVE_FIELD) and nodata_share(win) <= 0.01:
                            found.append((float(prob[ii[k], jj[k]]), np.ascontiguousarray(win)))
        model.train(was_training)
        found.sort(key=lambda t: -t[0])
        wins = [w for _, w in found[: self.per_round]]
        if not wins:
            return np.zeros((0, RECEPTIVE_FIELD, RECEPTIVE_FIELD, 3), np.uint8)
        return np.stack(wins)
