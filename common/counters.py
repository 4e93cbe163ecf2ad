"""Counters and latency figures a service keeps, prints on exit and answers on ``@stats``.

Counter names are dotted: ``<stream>.received``, ``<stream>.dropped.<reason>``; the reason of a
bad message is its :class:`common.messages.MessageError` ``reason`` (``range``, ``size``, ...).
"""

from __future__ import annotations

import math
import random
import threading
from collections import defaultdict
from typing import Any

import numpy as np

__all__ = ["Counters", "Latencies"]


class Counters:
    """Named integer counters; safe to bump from any thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._c: dict[str, int] = defaultdict(int)

    def inc(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._c[name] += n

    def get(self, name: str) -> int:
        with self._lock:
            return self._c.get(name, 0)

    def total(self, prefix: str) -> int:
        """The sum of every counter named ``prefix`` or ``prefix.<anything>``."""
        with self._lock:
            return sum(v for k, v in self._c.items() if k == prefix or k.startswith(prefix + "."))

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(sorted(self._c.items()))

    def summary(self) -> str:
        snap = self.snapshot()
        return ", ".join(f"{k}={v}" for k, v in snap.items()) if snap else "nothing counted"


class _Figures:
    """One name's durations: count, sum and max of all of them, and a uniform sample of at most
    ``keep`` of them for the percentiles (reservoir sampling)."""

    __slots__ = ("count", "max", "sample", "total")

    def __init__(self) -> None:
        self.count = 0
        self.total = 0.0
        self.max = -math.inf
        self.sample: list[float] = []


class Latencies:
    """Durations (milliseconds) per name, summarised as count, mean, p50, p95 and max.

    Count, mean and max are of every duration; p50 and p95 of all of them up to ``keep`` per name,
    then of a uniform random sample of ``keep`` of them (Vitter's algorithm R, seeded: the same
    durations give the same figures). Until 2026-12-24 only the first ``keep`` were kept at all:
    after a long run every figure, the count too, described its first ``keep`` durations."""

    def __init__(self, keep: int = 100_000) -> None:
        self._lock = threading.Lock()
        self._v: dict[str, _Figures] = defaultdict(_Figures)
        self._keep = keep
        self._rng = random.Random(0)

    def add(self, name: str, ms: float) -> None:
        ms = float(ms)
        with self._lock:
            f = self._v[name]
            f.count += 1
            f.total += ms
            f.max = max(f.max, ms)
            if len(f.sample) < self._keep:
                f.sample.append(ms)
            elif (i := self._rng.randrange(f.count)) < self._keep:
                f.sample[i] = ms

    def summary(self) -> dict[str, dict[str, Any]]:
        with self._lock:
            items = {k: (f.count, f.total, f.max, np.asarray(f.sample)) for k, f in self._v.items() if f.count}
        return {
            k: {
                "count": count,
                "p50_ms": float(np.percentile(a, 50)),
                "p95_ms": float(np.percentile(a, 95)),
                "max_ms": top,
                "mean_ms": total / count,
            }
            for k, (count, total, top, a) in sorted(items.items())
        }
