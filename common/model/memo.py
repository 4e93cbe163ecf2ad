"""Heatmaps kept on disk by the exact network input they came from, so that a recorded flight mapped
again (another clock offset, gimbal calibration, terrain or fusion rule) does not run the network again.

A record is named by a hash of: the weights and input mean (:func:`~common.model.cache.net_digest`),
the backend and its arithmetic, the versions of the inference graph and of the int8 model, the
threads, the machine and library versions
(:func:`~common.model.cache.machine_key`), and the pixels of the working-scale image the network is
given (after resizing). Two frames share a record only when the network would see the same input on
the same backend, so a hit returns what this detector would compute. A record that cannot be read is
a miss and is written again. Records are ``<dir>/<key[:2]>/<key>.npy`` (float32 probabilities,
a few tens of KB per frame); nothing is evicted: the folder is the user's, to delete when done.
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ..files import atomic_path

__all__ = ["HeatmapMemo"]

log = logging.getLogger(__name__)


class HeatmapMemo:
    """Network outputs (probabilities, (h, w) float32) by network input, under ``directory``."""

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        self.hits = 0
        self.misses = 0
        self.write_errors = 0

    def key(self, context: str, image: NDArray[np.uint8]) -> str:
        """The record name of the network input ``image`` (working scale, BGR uint8) on the network
        and backend that ``context`` names."""
        h = hashlib.blake2b(digest_size=20)
        h.update(context.encode())
        h.update(repr(image.shape).encode())
        h.update(np.ascontiguousarray(image).data)
        return h.hexdigest()

    def _path(self, key: str) -> Path:
        return self.directory / key[:2] / f"{key}.npy"

    def get(self, key: str) -> NDArray[np.float32] | None:
        """The probabilities recorded under ``key``, or None."""
        path = self._path(key)
        try:
            prob = np.load(path, allow_pickle=False)
        except FileNotFoundError:
            self.misses += 1
            return None
        except (OSError, ValueError, EOFError) as err:  # EOFError: an empty file (its bytes lost to a power cut)
            log.warning("heatmap record %s unreadable (%s): computing it again", path, err)
            self.misses += 1
            return None
        if prob.dtype != np.float32 or prob.ndim != 2:
            log.warning("heatmap record %s holds %s %s: computing it again", path, prob.dtype, prob.shape)
            self.misses += 1
            return None
        self.hits += 1
        return np.asarray(prob, dtype=np.float32)

    def put(self, key: str, prob: NDArray[np.float32]) -> None:
        """Record ``prob`` under ``key`` (written whole or not at all: a temporary file renamed). A
        record that cannot be written (a full disk, a folder that is a file) is logged once and
        counted in ``write_errors``: the heatmap itself is not lost, only its reuse."""
        path = self._path(key)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            # not fsynced: one record a frame, and a record lost to a power cut is only computed again
            with atomic_path(path, fsync=False) as tmp, tmp.open("wb") as f:
                np.save(f, np.ascontiguousarray(prob, dtype=np.float32), allow_pickle=False)
        except OSError as err:
            if not self.write_errors:
                log.warning("heatmap cache %s: cannot write records (%s); going on without", self.directory, err)
            self.write_errors += 1
