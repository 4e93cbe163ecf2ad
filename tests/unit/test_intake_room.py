"""A lossless intake's room notices: the groups it refused while none of their items was queued
(which get no record of their own) are given room, in the order refused, one per item taken."""

from __future__ import annotations

import asyncio

import pytest

from common.bridge import Bridge
from common.bus import Delivery, Intake, Overflow
from common.counters import Counters


def _f(drone: str, i: int, size: int) -> Delivery:
    """Frame ``i`` of ``drone``, ``size`` payload bytes (its number in the first byte)."""
    return Delivery(drone, bytes([i]) * size, i)


def _intake(c: Counters, room: list[str], **kw: int) -> Intake:
    """A lossless intake grouped by key whose ``on_room`` writes ``<key><first byte>`` into ``room``."""

    def on_room(notice: Delivery) -> bool:
        room.append(f"{notice.key}{notice.payload[0]}")
        return True

    return Intake("held", kw.pop("maxsize", 4), Overflow.REJECT_NEW, c, group=lambda d: d.key,
                  on_refused=lambda n: True, on_room=on_room, **kw)  # fmt: skip


def test_groups_refused_with_nothing_queued_are_given_room_in_order_one_per_item_taken() -> None:
    c, room = Counters(), []
    held = _intake(c, room, max_bytes=100)
    held.put(_f("a", 0, 60))
    held.put(_f("a", 1, 30))
    held.put(_f("b", 2, 50))  # the bytes, none of b queued: waits for room, with this notice
    held.put(_f("a", 3, 50))  # a has items queued: its own records come
    held.put(_f("c", 4, 50))
    held.put(_f("b", 5, 50))  # b waits already: its first notice stays
    assert c.get("held.dropped.lost") == 4 and room == []
    assert held.get_nowait() is not None
    assert room == ["b2"] and c.get("held.refusals.room") == 1
    assert held.get_nowait() is not None
    assert room == ["b2", "c4"] and c.get("held.refusals.room") == 2
    assert held.get_nowait() is None and room == ["b2", "c4"]  # nothing taken, nothing given


def test_a_group_accepted_waits_no_more_and_one_given_room_and_refused_again_waits_its_turn_again() -> None:
    c, room = Counters(), []
    held = _intake(c, room, max_bytes=100)
    held.put(_f("a", 0, 90))
    held.put(_f("b", 1, 50))
    held.put(_f("c", 2, 50))
    held.put(_f("d", 3, 50))
    held.put(_f("b", 4, 10))  # accepted: b waits no more
    held.get_nowait()  # a0: room for c
    held.put(_f("c", 5, 95))  # c refused again (b4 queued): waits again, after d
    held.get_nowait()  # b4: room for d
    held.get_nowait()  # nothing
    assert room == ["c2", "d3"]
    held.put(_f("e", 6, 200))  # an empty intake takes any item
    held.put(_f("d", 7, 1))  # d refused again: after c
    held.get_nowait()
    held.get_nowait()
    assert room == ["c2", "d3", "c5"]
    held.put(_f("a", 8, 1))
    assert held.get_nowait() is not None and room == ["c2", "d3", "c5", "d7"]


def test_a_refusal_of_a_group_full_or_not_told_waits_for_no_room() -> None:
    c, room = Counters(), []
    held = _intake(c, room, maxsize=1)
    held.put(_f("a", 0, 1))
    held.put(_f("a", 1, 1))  # its own FIFO full: its records come
    untold = Intake("untold", 1, Overflow.REJECT_NEW, c, group=lambda d: d.key, max_bytes=1,
                    on_refused=lambda n: False, on_room=lambda n: bool(room.append("x")))  # fmt: skip
    untold.put(_f("a", 0, 1))
    untold.put(_f("b", 1, 1))  # not told: nobody waits for b's record
    assert held.get_nowait() is not None and untold.get_nowait() is not None
    assert room == [] and c.get("held.refusals.room") == 0
    with pytest.raises(ValueError, match="on_room needs on_refused"):
        Intake("x", 1, Overflow.REJECT_NEW, c, on_room=lambda n: True)


def test_at_most_max_groups_wait_for_room_and_closing_forgets_them() -> None:
    c, room = Counters(), []
    held = _intake(c, room, max_groups=2, max_bytes=10)
    held.put(_f("a", 0, 10))
    for i, g in enumerate("bcd", 1):
        held.put(_f(g, i, 1))  # the bytes: b and c wait, d is one more
    assert c.get("held.refusals.room_unkept") == 1
    held.get_nowait()
    held.put(_f("a", 4, 10))
    held.get_nowait()
    held.put(_f("a", 5, 10))
    held.get_nowait()
    assert room == ["b1", "c2"]
    held.put(_f("a", 6, 10))
    held.put(_f("e", 7, 1))
    held.close()
    assert held.get_nowait() is not None and room == ["b1", "c2"]


def test_a_failing_room_notice_is_counted_and_the_intake_goes_on(caplog: pytest.LogCaptureFixture) -> None:
    c = Counters()

    def on_room(notice: Delivery) -> bool:
        raise ValueError("no bus")

    held = Intake("held", 2, Overflow.REJECT_NEW, c, group=lambda d: d.key, max_bytes=1,
                  on_refused=lambda n: True, on_room=on_room)  # fmt: skip
    held.put(_f("a", 0, 1))
    held.put(_f("b", 1, 1))
    assert held.get_nowait() is not None
    assert c.get("held.refusals.room_untold") == 1 and "the room notice for b failed" in caplog.text


def test_a_group_the_bridge_refused_with_nothing_of_it_queued_is_given_room_too() -> None:
    loop = asyncio.new_event_loop()
    try:
        bridge, c, room = Bridge(loop), Counters(), []
        held = _intake(c, room, maxsize=2, max_bytes=10)
        bridge.offer(held, _f("a", 0, 10))
        bridge.offer(held, _f("a", 1, 1))  # a's: its group queued (staged)
        bridge.offer(held, _f("b", 2, 1))  # the bytes: b waits for room
        loop.run_until_complete(asyncio.sleep(0))
        assert c.get("held.dropped.lost") == 2 and room == []
        held.get_nowait()
        assert room == ["b2"]
        held.get_nowait()
        assert room == ["b2"]
    finally:
        loop.close()


def _one_fifo(c: Counters, room: list[str], **kw: int) -> Intake:
    """A lossless intake of one FIFO for every key (no ``group``) whose room notices go by key
    (``room_by``), ``on_room`` writing ``<key><first byte>`` into ``room``."""

    def on_room(notice: Delivery) -> bool:
        room.append(f"{notice.key}{notice.payload[0]}")
        return True

    return Intake("one", kw.pop("maxsize", 2), Overflow.REJECT_NEW, c, on_refused=lambda n: True,
                  on_room=on_room, room_by=lambda d: d.key, **kw)  # fmt: skip


def test_one_fifo_by_room_unit_a_unit_refused_with_none_of_it_queued_is_given_room() -> None:
    """The mapper's intake: one FIFO, full of a's, refuses b (none of b queued: b waits for room)
    and a (a's queued: their records come); by group (one group, always queued) nobody waited."""
    c, room = Counters(), []
    one = _one_fifo(c, room)
    one.put(_f("a", 0, 1))
    one.put(_f("a", 1, 1))
    one.put(_f("b", 2, 1))  # the FIFO full, none of b queued: waits for room
    one.put(_f("a", 3, 1))  # a has items queued: waits for nothing
    assert c.get("one.dropped.lost") == 2 and room == []
    assert one.pending() == {"": 2} and one.pending_room() == {"a": 2}
    assert one.get_nowait() is not None
    assert room == ["b2"] and c.get("one.refusals.room") == 1 and one.pending_room() == {"a": 1}
    assert one.get_nowait() is not None
    assert room == ["b2"] and one.pending_room() == {}  # nobody waits


def test_one_fifo_a_unit_accepted_waits_no_more() -> None:
    c, room = Counters(), []
    one = _one_fifo(c, room, maxsize=1)
    one.put(_f("a", 0, 1))
    one.put(_f("b", 1, 1))  # b and c wait, in the order refused
    one.put(_f("c", 2, 1))
    assert one.get_nowait() is not None and room == ["b1"]
    one.put(_f("c", 3, 1))  # accepted: c waits no more
    assert one.pending_room() == {"c": 1}
    assert one.get_nowait() is not None and room == ["b1"] and one.pending_room() == {}
    one.put(_f("d", 4, 1))
    one.put(_f("c", 5, 1))  # refused with none of c queued (c3 taken): waits again
    assert one.get_nowait() is not None and room == ["b1", "c5"]


def test_one_fifo_counts_per_room_unit_follow_refusals_drains_and_close() -> None:
    c, room = Counters(), []
    one = _one_fifo(c, room, maxsize=3, max_bytes=10)
    one.put(_f("a", 0, 4))
    one.put(_f("b", 1, 4))
    one.put(_f("a", 2, 1))
    one.put(_f("c", 3, 4))  # the bytes: refused, c waits
    one.put(_f("a", 4, 1))  # the FIFO: refused
    assert c.get("one.dropped.lost") == 2 and one.pending_room() == {"a": 2, "b": 1}
    assert [d.key for d in one.drain_group("")] == ["a", "b", "a"] and one.pending_room() == {}
    one.put(_f("d", 5, 1))
    one.put(_f("d", 6, 1))
    one.put(_f("e", 7, 1))
    one.close()
    assert one.pending_room() == {"d": 2, "e": 1} and room == []
    taken = [one.get_nowait() for _ in range(4)]
    assert [d.key for d in taken if d is not None] == ["d", "d", "e"] and taken[-1] is None
    assert one.pending_room() == {} and room == []  # closed: nobody waits, nobody is given room


def test_without_room_notices_no_unit_is_counted() -> None:
    one = Intake("one", 2, Overflow.REJECT_NEW, Counters(), on_refused=lambda n: True, room_by=lambda d: d.key)
    one.put(_f("a", 0, 1))
    assert one.pending_room() == {} and one.get_nowait() is not None
