"""The per-name limits: the first names are kept, one more is refused and counted, and a pair of
names is taken all or nothing."""

from __future__ import annotations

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
