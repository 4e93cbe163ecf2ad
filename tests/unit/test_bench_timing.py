"""services.bench.timing.best_time: the shortest of several timed calls, as both benchmarks time."""

from __future__ import annotations

import math
import time

from services.bench.timing import best_time


def test_best_time_is_the_shortest_run_and_calls_fn_once_a_repeat() -> None:
    waits = iter([0.03, 0.0, 0.02])
    calls: list[float] = []

    def fn() -> None:
        w = next(waits)
        calls.append(w)
        end = time.perf_counter() + w
        while time.perf_counter() < end:
            pass

    best = best_time(fn, 3)
    assert calls == [0.03, 0.0, 0.02]
    assert 0.0 <= best < 0.02


def test_no_repeat_is_inf_and_no_call() -> None:
    calls: list[int] = []
    assert math.isinf(best_time(lambda: calls.append(1), 0))
    assert calls == []
