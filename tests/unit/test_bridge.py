"""The bus's bridge from Zenoh's threads to the event loop, without a network: order, bounds, counters,
a callback's error, a closed loop."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from common.bridge import Bridge
from common.bus import Delivery, Intake, Overflow
from common.counters import Counters


@pytest.fixture
def loop() -> Iterator[asyncio.AbstractEventLoop]:
    lp = asyncio.new_event_loop()
    yield lp
    if not lp.is_closed():
        lp.close()


def _from_a_thread(work: Callable[[], None]) -> None:
    t = threading.Thread(target=work)
    t.start()
    t.join()


def _run_pending(loop: asyncio.AbstractEventLoop) -> None:
    loop.run_until_complete(asyncio.sleep(0))  # one pass: the bridge's flush (due before) runs


def _d(key: str, i: int) -> Delivery:
    return Delivery(key, bytes([i]), i)


def test_calls_and_bounded_samples_run_in_the_order_handed_over_with_one_loop_callback(
    loop: asyncio.AbstractEventLoop,
) -> None:
    bridge = Bridge(loop)
    c = Counters()
    frames = Intake("frames", 2, Overflow.DROP_OLDEST, c, group=lambda d: d.key)
    seen: list[str] = []
    real_put = frames.put

    def put(item: Delivery) -> None:
        seen.append(f"{item.key}{item.payload[0]}")
        real_put(item)

    frames.put = put  # type: ignore[method-assign]

    def zenoh_side() -> None:
        bridge.call(seen.append, "t0")  # telemetry before the frames: applied before them
        for i in range(5):
            bridge.offer(frames, _d("a", i))
        bridge.call(seen.append, "t1")
        bridge.offer(frames, _d("b", 9))

    _from_a_thread(zenoh_side)
    assert len(loop._ready) == 1  # type: ignore[attr-defined]  # CPython's queue of due callbacks
    assert bridge.stats()["staged"] == 5  # two of "a" (the newest), "b", and two calls
    _run_pending(loop)
    assert seen == ["t0", "a3", "a4", "t1", "b9"]
    assert c.get("frames.received") == 6 and c.get("frames.dropped.overflow") == 3
    assert [(d.key, d.payload[0]) for d in iter(frames.get_nowait, None)] == [("a", 3), ("b", 9), ("a", 4)]
    assert bridge.stats() == {"staged": 0, "staged_peak": 5, "late": 0}


def test_reject_new_refuses_beyond_the_bound_and_the_intake_counts_it_as_lost(loop: asyncio.AbstractEventLoop) -> None:
    bridge = Bridge(loop)
    c = Counters()
    held = Intake("held", 3, Overflow.REJECT_NEW, c)
    held.put(_d("a", 0))  # one queued already: the intake itself refuses one more of the staged
    _from_a_thread(lambda: [bridge.offer(held, _d("a", i)) for i in range(1, 6)])
    assert bridge.stats()["staged"] == 3
    _run_pending(loop)
    assert [d.payload[0] for d in iter(held.get_nowait, None)] == [0, 1, 2]
    assert c.get("held.received") == 6 and c.get("held.dropped.lost") == 3


def test_a_closed_intake_counts_what_the_bridge_dropped_for_it_as_closed(loop: asyncio.AbstractEventLoop) -> None:
    bridge = Bridge(loop)
    c = Counters()
    live = Intake("frames", 1, Overflow.DROP_OLDEST, c)
    _from_a_thread(lambda: [bridge.offer(live, _d("a", i)) for i in range(3)])
    live.close()
    _run_pending(loop)
    assert c.get("frames.dropped.closed") == 3 and c.get("frames.received") == 0


def test_a_raising_callback_is_reported_and_the_rest_still_runs(loop: asyncio.AbstractEventLoop) -> None:
    bridge = Bridge(loop)
    reported: list[dict[str, Any]] = []
    loop.set_exception_handler(lambda _loop, context: reported.append(context))
    seen: list[int] = []

    def bad(_: int) -> None:
        raise ValueError("bad record")

    _from_a_thread(lambda: [bridge.call(bad, 0), bridge.call(seen.append, 1)])
    _run_pending(loop)
    assert seen == [1]
    assert [type(r["exception"]) for r in reported] == [ValueError]


def test_after_the_loop_closed_calls_are_dropped_and_counted_not_raised(loop: asyncio.AbstractEventLoop) -> None:
    bridge = Bridge(loop)
    intake = Intake("frames", 2, Overflow.DROP_OLDEST, Counters())
    _from_a_thread(lambda: bridge.call(print, "never"))  # a flush pending when the loop closes
    loop.close()
    _from_a_thread(lambda: [bridge.offer(intake, _d("a", 1)), bridge.call(print, "late")])
    assert bridge.stats() == {"staged": 0, "staged_peak": 1, "late": 3}

    fresh = asyncio.new_event_loop()
    fresh.close()
    other = Bridge(fresh)  # closed with nothing pending: call_soon_threadsafe's refusal is the signal
    _from_a_thread(lambda: [other.call(print, "late"), other.call(print, "late")])
    assert other.stats()["late"] == 2


# -- groups come from the keys, that is from the network (drone ids): their number is bounded too


def test_a_drained_group_leaves_the_intake(loop: asyncio.AbstractEventLoop) -> None:
    """10,000 drones, one frame each, each taken before the next: nothing of them stays queued
    (until 2026-12-24 every group ever seen kept its FIFO, and every take walked them all)."""
    c = Counters()
    frames = Intake("frames", 2, Overflow.DROP_OLDEST, c, group=lambda d: d.key)
    for i in range(10_000):
        frames.put(_d(f"d{i}", i % 256))
        assert frames.get_nowait() is not None
    assert len(frames._fifos) == 0 and not frames._warned and len(frames) == 0


def test_items_of_at_most_256_groups_are_queued_and_the_rest_counted(loop: asyncio.AbstractEventLoop) -> None:
    """A flood of new drone ids queued an item each, past every bound (each group's own bound is
    never reached). At most 256 groups have items queued; an item of one more is dropped, counted;
    once groups drain, new ones are taken again."""
    c = Counters()
    frames = Intake("frames", 2, Overflow.DROP_OLDEST, c, group=lambda d: d.key)
    for i in range(10_000):
        frames.put(_d(f"d{i}", i % 256))
    assert len(frames) == 256 and len(frames._fifos) == 256
    assert c.get("frames.received") == 10_000 and c.get("frames.dropped.groups") == 10_000 - 256
    frames.put(_d("d0", 1))  # a group already queued takes more, within its own bound
    assert len(frames) == 257
    assert frames.get_nowait() is not None and frames.get_nowait() is not None  # d0's two
    frames.put(_d("new", 1))
    assert len(frames) == 256 and c.get("frames.dropped.groups") == 10_000 - 256


def test_the_bridge_stages_items_of_at_most_256_groups_while_the_loop_is_busy(loop: asyncio.AbstractEventLoop) -> None:
    bridge = Bridge(loop)
    c = Counters()
    frames = Intake("frames", 2, Overflow.DROP_OLDEST, c, group=lambda d: d.key)
    _from_a_thread(lambda: [bridge.offer(frames, _d(f"d{i}", i % 256)) for i in range(10_000)])
    assert bridge.stats()["staged"] == 256
    _run_pending(loop)
    assert len(frames) == 256
    assert c.get("frames.received") == 10_000 and c.get("frames.dropped.groups") == 10_000 - 256
