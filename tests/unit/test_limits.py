"""The per-name limits: the first names are kept, one more is refused and counted, and a pair of
names is taken all or nothing."""

from __future__ import annotations

import pytest

from common.counters import Counters
from common.limits import NameLimit, admit_all


def _limits(drones: int, labels: int) -> tuple[Counters, NameLimit, NameLimit]:
    counters = Counters()
    return counters, NameLimit("svc", "drone", drones, counters), NameLimit("svc", "label", labels, counters)


def test_the_first_names_are_kept_and_one_more_is_counted() -> None:
    counters, drones, _ = _limits(2, 1)
    assert drones.admit("a", "frames") and drones.admit("b", "frames") and drones.admit("a", "frames")
    assert not drones.admit("c", "frames")
    assert counters.snapshot().get("frames.dropped.too_many_drones") == 1
    assert "c" not in drones and len(drones) == 2


def test_fits_takes_nothing() -> None:
    counters, drones, _ = _limits(1, 1)
    assert drones.fits("a") and drones.fits("b")
    assert len(drones) == 0
    drones.admit("a", "frames")
    assert drones.fits("a") and not drones.fits("b")
    assert counters.snapshot() == {}


def test_a_refused_label_takes_no_drone_place() -> None:
    counters, drones, labels = _limits(1, 1)
    assert admit_all("heatmaps", (drones, "d0"), (labels, "crowd"))
    assert not admit_all("heatmaps", (drones, "d1"), (labels, "crowd"))  # a second drone: refused
    assert not admit_all("heatmaps", (drones, "d0"), (labels, "cars"))  # a second label: refused
    assert counters.snapshot() == {"heatmaps.dropped.too_many_drones": 1, "heatmaps.dropped.too_many_labels": 1}
    counters2, drones2, labels2 = _limits(2, 1)
    labels2.admit("crowd", "heatmaps")
    assert not admit_all("heatmaps", (drones2, "d0"), (labels2, "cars"))
    assert "d0" not in drones2  # the refused label took no place for its drone
    assert admit_all("heatmaps", (drones2, "d1"), (labels2, "crowd"))
    assert admit_all("heatmaps", (drones2, "d2"), (labels2, "crowd"))
    assert counters2.snapshot() == {"heatmaps.dropped.too_many_labels": 1}


class _Clock:
    """A monotonic clock the test moves by hand (seconds)."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _idle_limit(limit: int, idle_s: float | None = 10.0) -> tuple[Counters, NameLimit, _Clock, list[str]]:
    counters, clock, evicted = Counters(), _Clock(), []
    names = NameLimit("svc", "drone", limit, counters, idle_s=idle_s, on_evict=evicted.append, clock=clock)
    return counters, names, clock, evicted


def test_a_name_idle_for_idle_s_gives_its_place_to_a_new_one_and_not_before() -> None:
    """Full with two drones: a third is refused while neither has been idle for idle_s, and takes
    the place of the one admitted least recently once it has (an admission, not a first sight,
    counts: "a" admitted again at 5 s is the more recent). Until 2026-12-24 a name kept its place
    until the service stopped, however long it had been quiet."""
    counters, drones, clock, evicted = _idle_limit(2)
    assert drones.admit("a", "frames") and drones.admit("b", "frames")  # both at 0 s
    clock.now = 5.0
    assert drones.admit("a", "frames")  # a seen again: b is the least recent
    clock.now = 9.9
    assert not drones.fits("c") and not drones.admit("c", "frames") and not drones.keeps("c")
    assert evicted == [] and counters.get("frames.dropped.too_many_drones") == 1
    clock.now = 10.0  # b idle for 10 s, a for 5 s
    assert drones.fits("c") and evicted == [] and "b" in drones  # fits evicts nothing
    assert drones.admit("c", "frames")
    assert evicted == ["b"] and "b" not in drones and "a" in drones and "c" in drones and len(drones) == 2
    assert counters.get("drones.evicted") == 1
    clock.now = 14.9
    assert not drones.admit("b", "frames")  # back, but a (5 s) and c (10 s) are not idle for 10 s yet
    clock.now = 15.0
    assert drones.keeps("b") and evicted == ["b", "a"]  # keeps takes an idle name's place too
    assert counters.get("drones.evicted") == 2 and counters.get("frames.dropped.too_many_drones") == 2


def test_without_idle_s_and_for_names_added_no_place_is_given_back() -> None:
    counters, drones, clock, evicted = _idle_limit(2, idle_s=None)
    assert drones.admit("a", "frames") and drones.admit("b", "frames")
    clock.now = 1e9
    assert not drones.fits("c") and not drones.admit("c", "frames") and evicted == []
    counters, drones, clock, evicted = _idle_limit(2)
    drones.add("own")  # (the ingest's --drone, state recovered from disk): kept however long idle
    assert drones.admit("a", "frames")
    clock.now = 100.0
    assert drones.admit("b", "frames") and evicted == ["a"]
    clock.now = 200.0
    assert drones.admit("c", "frames") and evicted == ["a", "b"] and "own" in drones
    assert counters.get("drones.evicted") == 2


def test_names_added_beyond_the_limit_leave_it_only_when_enough_are_idle() -> None:
    """Three names added, one admitted, a limit of two: a new name needs three places back, and the
    added ones give none."""
    counters, drones, clock, evicted = _idle_limit(2)
    for name in ("k0", "k1"):
        drones.add(name)
    assert not drones.admit("a", "frames") and counters.get("frames.dropped.too_many_drones") == 1
    counters, drones, clock, evicted = _idle_limit(3)
    assert drones.admit("a", "frames") and drones.admit("b", "frames")
    clock.now = 5.0
    assert drones.admit("b", "frames")
    drones.add("k0")
    drones.add("k1")  # four names kept where three fit
    clock.now = 12.0  # a idle for 12 s, b for 7 s: one place back is not enough for one more
    assert not drones.fits("c") and not drones.admit("c", "frames") and evicted == []
    clock.now = 15.0
    assert drones.admit("c", "frames") and evicted == ["a", "b"] and len(drones) == 3
    assert counters.snapshot() == {"drones.evicted": 2, "frames.dropped.too_many_drones": 1}


def test_an_input_refused_by_one_limit_evicts_nothing_in_the_other() -> None:
    """admit_all with a drone idle long enough to give its place: a heatmap of a new drone and a
    refused label evicts no drone; one of a kept label does, once."""
    counters, drones, clock, evicted = _idle_limit(1)
    labels = NameLimit("svc", "label", 1, counters)
    assert admit_all("heatmaps", (drones, "d0"), (labels, "crowd"))
    clock.now = 60.0
    assert not admit_all("heatmaps", (drones, "d1"), (labels, "cars"))
    assert evicted == [] and "d0" in drones and "d1" not in drones
    assert admit_all("heatmaps", (drones, "d1"), (labels, "crowd"))
    assert evicted == ["d0"] and "d1" in drones
    assert counters.snapshot() == {"drones.evicted": 1, "heatmaps.dropped.too_many_labels": 1}


def test_an_idle_time_of_zero_or_less_is_refused() -> None:
    for idle_s in (0.0, -1.0):
        with pytest.raises(ValueError, match=f"got {idle_s}"):
            NameLimit("svc", "drone", 1, Counters(), idle_s=idle_s)
