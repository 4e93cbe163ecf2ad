"""Timing a call for a benchmark: the best wall time of several runs."""

from __future__ import annotations

import time
from collections.abc import Callable

__all__ = ["best_time"]


def best_time(fn: Callable[[], object], repeat: int) -> float:
    """The shortest of ``repeat`` timed calls of ``fn`` (seconds, ``perf_counter``); inf if ``repeat`` < 1.

    A caller that needs a warm-up (compilation, caches) calls ``fn`` once before.
    """
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best
