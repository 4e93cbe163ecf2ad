"""Which frames of one drone and label the mapper applied, so that each is fused once.

A frame is its ``(seq, stamp_ns)``. A sample that comes again (an advanced subscriber recovering
what it missed, a replay's resend, a second replay of the same flight) has both the same and is
not applied again. The same ``seq`` with another stamp is another frame: a second flight published
under the same drone id (another video replayed, numbered from 0 again), or an edge drone whose
video source numbered again after a reboot; it is applied.

Seqs recorded without their stamps (``any_stamp``: the snapshots of mappers until 2026-12-24, which
kept seqs only) match a frame of that seq whatever its stamp, as they did there: a resend of those
frames is still not fused twice, and only another flight's frames of those seqs are taken for them.

Memory grows with the frames applied, as a set of seqs did, but smaller: two sorted int64 columns
(16 bytes a frame) and a dict of the latest frames, merged into them once it holds a sixteenth as
many (at least 4,096), about 26 bytes a frame in all against a Python set's 65.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["Applied"]

I64 = NDArray[np.int64]
MERGE_MIN = 4096  # the latest frames held as a set before they go into the sorted columns


def _has(sorted_values: I64, value: int) -> bool:
    if not len(sorted_values):
        return False
    i = int(sorted_values.searchsorted(value))
    return i < len(sorted_values) and int(sorted_values[i]) == value


class Applied:
    """The frames applied of one drone and label (see the module's doc)."""

    def __init__(self, frames: I64 | None = None, any_stamp: I64 | None = None) -> None:
        """``frames``: (N, 2) rows of (seq, stamp_ns); ``any_stamp``: seqs that match any stamp."""
        pairs = np.zeros((0, 2), np.int64) if frames is None else np.asarray(frames, np.int64).reshape(-1, 2)
        order = np.lexsort((pairs[:, 1], pairs[:, 0]))
        self._seq: I64 = np.ascontiguousarray(pairs[order, 0])
        self._stamp: I64 = np.ascontiguousarray(pairs[order, 1])
        self._any: I64 = np.unique(np.asarray(() if any_stamp is None else any_stamp, np.int64))
        self._recent: dict[int, tuple[int, ...]] = {}  # seq -> its stamps, of the latest frames

    def __len__(self) -> int:
        return len(self._seq) + sum(map(len, self._recent.values())) + len(self._any)

    def __contains__(self, frame: tuple[int, int]) -> bool:
        seq, stamp = frame
        if stamp in self._recent.get(seq, ()) or _has(self._any, seq):
            return True
        i, n = int(self._seq.searchsorted(seq)), len(self._seq)
        while i < n and int(self._seq[i]) == seq:  # a seq has one stamp a flight under this drone id
            if int(self._stamp[i]) == stamp:
                return True
            i += 1
        return False

    def has_seq(self, seq: int) -> bool:
        """Whether a frame of ``seq`` was applied, whatever its stamp."""
        return seq in self._recent or _has(self._seq, seq) or _has(self._any, seq)

    def add(self, seq: int, stamp: int) -> None:
        if (seq, stamp) in self:
            return
        self._recent[seq] = (*self._recent.get(seq, ()), stamp)
        if len(self._recent) >= max(MERGE_MIN, len(self._seq) // 16):
            self._merge()

    def _merge(self) -> None:
        if not self._recent:
            return
        new = np.array([(q, t) for q, ts in self._recent.items() for t in ts], np.int64).reshape(-1, 2)
        seq, stamp = np.concatenate([self._seq, new[:, 0]]), np.concatenate([self._stamp, new[:, 1]])
        order = np.lexsort((stamp, seq))
        self._seq, self._stamp = seq[order], stamp[order]
        self._recent.clear()

    def frames(self) -> I64:
        """(N, 2) rows of (seq, stamp_ns), sorted."""
        self._merge()
        return np.column_stack([self._seq, self._stamp])

    def any_stamp(self) -> I64:
        """The seqs that match any stamp (from an old snapshot), sorted."""
        return self._any.copy()
