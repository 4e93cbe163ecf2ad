"""Latency figures over a long run (common.counters.Latencies)."""

from __future__ import annotations

import pytest

from common.counters import Latencies


def test_a_long_run_s_figures_are_of_all_of_it_not_of_its_start() -> None:
    """Only the first ``keep`` durations were kept: after a run whose first third was fast, the
    count, the percentiles and the max all described that third."""
    lat = Latencies(keep=1000)
    for _ in range(1000):
        lat.add("stage", 1.0)
    for _ in range(2000):
        lat.add("stage", 10.0)
    lat.add("stage", 50.0)
    s = lat.summary()["stage"]
    assert s["count"] == 3001
    assert s["max_ms"] == 50.0
    assert s["mean_ms"] == pytest.approx((1000 * 1.0 + 2000 * 10.0 + 50.0) / 3001)
    assert s["p50_ms"] == 10.0 and s["p95_ms"] == 10.0  # two thirds of the run, sampled uniformly


def test_figures_are_exact_up_to_keep_and_the_same_for_the_same_durations() -> None:
    def run() -> dict[str, float]:
        lat = Latencies(keep=100)
        for i in range(100):
            lat.add("a", float(i))
        return lat.summary()["a"]

    s = run()
    assert (s["count"], s["max_ms"], s["p50_ms"], s["mean_ms"]) == (100, 99.0, 49.5, 49.5)
    assert s["p95_ms"] == pytest.approx(94.05)
    assert run() == s
    big = Latencies(keep=10)
    again = Latencies(keep=10)
    for i in range(1000):
        big.add("b", float(i % 37))
        again.add("b", float(i % 37))
    assert big.summary() == again.summary()  # seeded: a report is reproducible
