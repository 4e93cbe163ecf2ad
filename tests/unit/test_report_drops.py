"""`semmap process`'s report: the inputs a lossless intake refused and told the sender of (which a
lossless replay sends again) are listed as refused, not as drops; the rest of its drops stay."""

from __future__ import annotations

from common.bus import Delivery, Intake, Overflow
from common.counters import Counters
from services.process import drop_counts, refusal_counts


def _frame(drone: str, i: int) -> Delivery:
    return Delivery(f"semmap/frames/{drone}", bytes([i]) * 10, i)


def _lossless(c: Counters, told: bool) -> Intake:
    """A lossless intake of two frames a drone, one drone at a time, whose notices ``told`` or not."""
    return Intake("frames", 2, Overflow.REJECT_NEW, c, group=lambda d: d.key, max_groups=1,
                  on_refused=lambda n: told)  # fmt: skip


def test_refusals_told_to_the_sender_are_not_drops_and_untold_ones_and_other_drops_are() -> None:
    a, b = Counters(), Counters()
    tells, silent = _lossless(a, True), _lossless(b, False)
    for intake in (tells, silent):
        for i in range(5):  # 2 taken, 3 refused for the queue
            intake.put(_frame("d0", i))
        intake.put(_frame("d1", 9))  # refused: one drone at a time (max_groups)
    a.inc("frames.dropped.image")  # a frame that did not decode: dropped, told or not
    stats = {"analyzer/a": {"counters": a.snapshot()}, "analyzer/b": {"counters": b.snapshot()}}
    assert a.get("frames.refusals.noticed") == 4 and b.get("frames.refusals.unnoticed") == 4
    assert drop_counts(stats, [{"drops": {"analyzer.image": 1}}]) == {
        "analyzer.frames.dropped.lost": 3,  # b's, untold: the sender never learnt
        "analyzer.frames.dropped.groups": 1,
        "analyzer.frames.dropped.image": 1,
        "pipeline.analyzer.image": 1,
    }
    assert refusal_counts(stats) == {"analyzer.frames.refused": 4}


def test_a_live_intake_drops_what_it_has_no_room_for_and_refuses_nothing() -> None:
    c = Counters()
    live = Intake("heatmaps", 2, Overflow.DROP_OLDEST, c, group=lambda d: d.key)
    for i in range(5):
        live.put(_frame("d0", i))
    stats = {"projector/p": {"counters": c.snapshot()}}
    assert drop_counts(stats, []) == {"projector.heatmaps.dropped.overflow": 3}
    assert refusal_counts(stats) == {}
