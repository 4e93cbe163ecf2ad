"""An Intake's holds: a held group's items stay queued, in order and under the bounds, while the
other groups are served; ``get`` waits on an intake holding only held items and wakes when one is
released or an item of another group comes; closing ends the holds."""

from __future__ import annotations

import asyncio

from common.bus import Delivery, Intake, Overflow
from common.counters import Counters


def _d(stream: str, i: int, size: int = 1) -> Delivery:
    """Item ``i`` of ``stream`` (``drone/label``), ``size`` payload bytes (its number in the first)."""
    return Delivery(stream, bytes([i]) * size, i)


def _intake(c: Counters, maxsize: int = 8, max_bytes: int = 1_000) -> Intake:
    """Groups by stream, holds by drone (the stream's first part), as the projector's."""
    return Intake("heat", maxsize, Overflow.REJECT_NEW, c, group=lambda d: d.key, max_bytes=max_bytes,
                  hold_by=lambda g: g.split("/")[0])  # fmt: skip


def _taken(intake: Intake) -> list[tuple[str, int]]:
    return [(d.key, d.payload[0]) for d in iter(intake.get_nowait, None)]


def test_a_held_drone_keeps_its_items_in_order_while_the_other_drones_are_served() -> None:
    c = Counters()
    heat = _intake(c)
    for i in range(3):
        heat.put(_d("a/crowd", i))
        heat.put(_d("a/car", i))
        heat.put(_d("b/crowd", i))
    assert heat.get_nowait() == _d("a/crowd", 0)
    heat.hold("a")  # both of a's streams
    assert heat.holding("a") and not heat.holding("b")
    assert _taken(heat) == [("b/crowd", 0), ("b/crowd", 1), ("b/crowd", 2)]
    assert heat.pending() == {"a/crowd": 2, "a/car": 3} and len(heat) == 5  # still queued
    heat.put(_d("a/car", 3))  # queued behind the others, not served
    heat.put(_d("b/crowd", 3))
    assert _taken(heat) == [("b/crowd", 3)]
    heat.release("a")
    heat.release("a")  # (not held: nothing)
    assert _taken(heat) == [("a/car", 0), ("a/crowd", 1), ("a/car", 1), ("a/crowd", 2), ("a/car", 2), ("a/car", 3)]
    assert c.get("heat.received") == 11 and c.get("heat.dropped.lost") == 0 and not heat._units


def test_a_held_drone_counts_against_the_bounds_and_the_policy_refuses_past_them() -> None:
    """Lossless: a held drone's FIFO full has its new items refused (counted lost); its bytes count
    with the others', so held items that fill the intake have the others' new ones refused too."""
    c = Counters()
    heat = _intake(c, maxsize=2, max_bytes=1_000)
    heat.hold("a")
    heat.put(_d("a/crowd", 0, 400))
    heat.put(_d("a/crowd", 1, 400))
    heat.put(_d("a/crowd", 2, 1))  # its FIFO is full
    assert c.get("heat.dropped.lost") == 1 and heat.held_bytes == 800
    heat.put(_d("b/crowd", 0, 300))  # past max_bytes with a's held ones
    assert c.get("heat.dropped.lost") == 2 and heat.pending() == {"a/crowd": 2}
    heat.put(_d("b/crowd", 1, 200))  # exactly full: taken, and served
    assert _taken(heat) == [("b/crowd", 1)]
    heat.release("a")
    assert _taken(heat) == [("a/crowd", 0), ("a/crowd", 1)] and heat.held_bytes == 0


def test_get_waits_on_held_items_only_and_wakes_on_a_release_or_another_drones_item() -> None:
    async def main() -> tuple[list[tuple[str, int]], int]:
        heat = _intake(Counters())
        pops = 0
        real_pop = heat._pop

        def counted_pop() -> Delivery | None:
            nonlocal pops
            pops += 1
            return real_pop()

        heat._pop = counted_pop  # type: ignore[method-assign]
        heat.hold("a")
        heat.put(_d("a/crowd", 0))
        got: list[tuple[str, int]] = []
        waiting = asyncio.create_task(heat.get())
        for _ in range(10):  # loop turns, not time: the task runs, finds only held items, waits
            await asyncio.sleep(0)
        assert not waiting.done() and pops == 1
        heat.put(_d("a/crowd", 1))  # held too: no wake-up
        for _ in range(10):
            await asyncio.sleep(0)
        assert not waiting.done() and pops == 1
        heat.put(_d("b/crowd", 0))  # another drone's: served at once
        item = await waiting
        assert item is not None
        got.append((item.key, item.payload[0]))
        waiting = asyncio.create_task(heat.get())
        for _ in range(10):
            await asyncio.sleep(0)
        assert not waiting.done()
        heat.release("a")
        item = await waiting
        assert item is not None
        got.append((item.key, item.payload[0]))
        return got, len(heat)

    got, left = asyncio.run(main())
    assert got == [("b/crowd", 0), ("a/crowd", 0)] and left == 1


def test_closing_ends_the_holds_every_queued_item_is_served_then_none() -> None:
    async def main() -> list[tuple[str, int]]:
        heat = _intake(Counters())
        heat.put(_d("a/crowd", 0))
        heat.put(_d("a/crowd", 1))
        heat.hold("a")
        waiting = asyncio.create_task(heat.get())
        for _ in range(10):
            await asyncio.sleep(0)
        assert not waiting.done()
        heat.close()
        first = await waiting
        assert first is not None
        return [(first.key, first.payload[0])] + [(d.key, d.payload[0]) async for d in heat]

    assert asyncio.run(main()) == [("a/crowd", 0), ("a/crowd", 1)]


def test_drain_group_takes_a_held_groups_items_and_the_drone_stays_held() -> None:
    c = Counters()
    heat = _intake(c)
    heat.hold("a")
    heat.put(_d("a/crowd", 0, 100))
    heat.put(_d("a/car", 0, 100))
    assert [d.payload[0] for d in heat.drain_group("a/crowd")] == [0]
    assert heat.held_bytes == 100 and heat.pending() == {"a/car": 1}
    heat.put(_d("a/crowd", 1))
    assert heat.get_nowait() is None  # still held
    heat.release("a")
    assert _taken(heat) == [("a/car", 0), ("a/crowd", 1)]
