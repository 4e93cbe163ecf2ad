"""The bus's bridge from Zenoh's threads to the event loop, without a network: order, bounds, counters,
a callback's error, a closed loop."""

from __future__ import annotations

import asyncio
import functools
import random
import threading
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from common.bridge import MAX_NOTICES, Bridge, GroupBytes
from common.bus import Delivery, Intake, Overflow
from common.counters import Counters
from common.messages import HEADER_BYTES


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
    assert bridge.stats() == {"staged": 0, "staged_peak": 5, "staged_bytes": 0, "staged_bytes_peak": 3, "late": 0}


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
    assert bridge.stats() == {"staged": 0, "staged_peak": 1, "staged_bytes": 0, "staged_bytes_peak": 0, "late": 3}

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


# -- payload bytes: the bounds in items let 32 raw 1080p frames (6.2 MB) of each of 256 drones wait


def _f(drone: str, i: int, size: int) -> Delivery:
    """Frame ``i`` of ``drone``, ``size`` payload bytes (its number in the first byte)."""
    return Delivery(drone, bytes([i]) * size, i)


def _held(intake: Intake) -> list[tuple[str, int]]:
    return [(d.key, d.payload[0]) for d in iter(intake.get_nowait, None)]


def test_drop_oldest_keeps_the_bytes_queued_within_max_bytes_the_group_holding_the_most_paying(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """A drone sending bigger frames loses its own oldest, not the other drones' (older) frames;
    the newest item always goes in; one warning for the episode, which ends when the intake drains."""
    c = Counters()
    frames = Intake("frames", 32, Overflow.DROP_OLDEST, c, group=lambda d: d.key, max_bytes=1_000)
    for i in range(3):
        frames.put(_f("a", i, 100))
        frames.put(_f("b", i, 100))
    frames.put(_f("big", 0, 400))
    assert frames.held_bytes == 1_000 and c.get("frames.dropped.overflow") == 0  # exactly full: kept
    frames.put(_f("big", 1, 400))  # "big" holds the most: its oldest goes, a's and b's older ones stay
    assert frames.held_bytes == 1_000 and c.get("frames.dropped.overflow") == 1
    frames.put(_f("a", 3, 100))  # "big" (400) still holds the most: its only frame goes, and its turn
    assert frames.held_bytes == 700 and frames.pending() == {"a": 4, "b": 3}
    frames.put(_f("b", 3, 300))  # fits
    assert frames.held_bytes == 1_000 and c.get("frames.received") == 10 and c.get("frames.dropped.overflow") == 2
    frames.put(_f("a", 4, 200))  # now b (600) holds the most: its oldest go until 200 more fit
    assert frames.pending() == {"a": 5, "b": 2} and frames.held_bytes == 1_000
    assert c.get("frames.dropped.overflow") == 4
    warned = [r for r in caplog.records if "bytes queued" in r.getMessage()]
    assert len(warned) == 1 and "1000 bytes" in warned[0].getMessage()
    assert _held(frames) == [("a", 0), ("b", 2), ("a", 1), ("b", 3), ("a", 2), ("a", 3), ("a", 4)]
    assert frames.held_bytes == 0
    frames.put(_f("a", 5, 900))
    frames.put(_f("a", 6, 900))  # a new episode: warned again
    assert len([r for r in caplog.records if "bytes queued" in r.getMessage()]) == 2
    assert _held(frames) == [("a", 6)] and c.get("frames.dropped.overflow") == 5


def test_reject_new_refuses_what_would_pass_max_bytes_but_takes_any_item_into_an_empty_intake() -> None:
    """Lossless: nothing queued is dropped for the bound, the new item is refused (lost, the sender
    sends it again); a frame bigger than the bound is taken when the intake is empty, so it cannot
    wedge the stream, and the next ones wait for it to be taken."""
    c = Counters()
    held = Intake("held", 32, Overflow.REJECT_NEW, c, group=lambda d: d.key, max_bytes=1_000)
    for i in range(4):
        held.put(_f("a", i, 300))  # the fourth would make 1,200
    assert held.held_bytes == 900 and c.get("held.dropped.lost") == 1
    held.put(_f("b", 0, 100))  # exactly full
    held.put(_f("b", 1, 1))
    assert held.pending() == {"a": 3, "b": 1} and c.get("held.dropped.lost") == 2
    assert _held(held) == [("a", 0), ("b", 0), ("a", 1), ("a", 2)]
    held.put(_f("a", 9, 5_000))  # bigger than the bound, into an empty intake: taken
    held.put(_f("a", 10, 1))  # refused while it is queued
    assert held.pending() == {"a": 1} and held.held_bytes == 5_000 and c.get("held.dropped.lost") == 3
    assert _held(held) == [("a", 9)]
    held.put(_f("a", 10, 300))  # sent again: taken
    assert held.pending() == {"a": 1} and c.get("held.received") == 9 and c.get("held.dropped.lost") == 3


def test_drop_oldest_takes_an_item_bigger_than_max_bytes_dropping_everything_else() -> None:
    c = Counters()
    frames = Intake("frames", 2, Overflow.DROP_OLDEST, c, group=lambda d: d.key, max_bytes=1_000)
    frames.put(_f("a", 0, 500))
    frames.put(_f("b", 0, 500))
    frames.put(_f("a", 1, 2_000))
    assert _held(frames) == [("a", 1)] and c.get("frames.dropped.overflow") == 2


def test_a_group_that_lost_its_items_to_the_bytes_bound_keeps_no_fifo_nor_its_turn() -> None:
    c = Counters()
    frames = Intake("frames", 4, Overflow.DROP_OLDEST, c, group=lambda d: d.key, max_bytes=300)
    frames.put(_f("a", 0, 200))
    frames.put(_f("b", 0, 100))
    frames.put(_f("c", 0, 100))  # a holds the most: its only frame goes, with its FIFO
    assert list(frames._fifos) == ["b", "c"] and frames.held_bytes == 200
    frames.put(_f("a", 1, 100))  # back, at the end of the round
    assert _held(frames) == [("b", 0), ("c", 0), ("a", 1)] and not frames._fifos


def test_drain_group_releases_its_bytes() -> None:
    c = Counters()
    frames = Intake("frames", 4, Overflow.REJECT_NEW, c, group=lambda d: d.key, max_bytes=1_000)
    frames.put(_f("a", 0, 600))
    frames.put(_f("b", 0, 400))
    assert [d.payload[0] for d in frames.drain_group("a")] == [0]
    assert frames.held_bytes == 400
    frames.put(_f("b", 1, 600))  # fits in what a's frame left
    frames.put(_f("b", 2, 1))  # does not
    assert frames.pending() == {"b": 2} and c.get("frames.dropped.lost") == 1


def test_max_bytes_must_be_positive() -> None:
    with pytest.raises(ValueError, match="max_bytes must be >= 1, got 2, 256 and 0"):
        Intake("frames", 2, Overflow.DROP_OLDEST, Counters(), max_bytes=0)


def test_the_bridge_stages_at_most_max_bytes_for_an_intake_the_group_staging_the_most_paying(
    loop: asyncio.AbstractEventLoop,
) -> None:
    """While the loop is busy, 64 drones send 32 frames each (maxsize 32, as the lossless analyzer's):
    what waits in the bridge is bounded in bytes too; each drone keeps its newest; the intake counts
    every one once the loop is back."""
    bridge = Bridge(loop)
    c = Counters()
    max_bytes, size = 100_000, 1_000
    frames = Intake("frames", 32, Overflow.DROP_OLDEST, c, group=lambda d: d.key, max_bytes=max_bytes)
    seen_peak = 0

    def zenoh_side() -> None:
        nonlocal seen_peak
        for i in range(32):
            for d in range(64):
                bridge.offer(frames, _f(f"d{d}", i, size))
                seen_peak = max(seen_peak, bridge.stats()["staged_bytes"])

    _from_a_thread(zenoh_side)
    stats = bridge.stats()
    assert stats["staged_bytes"] == max_bytes and stats["staged_bytes_peak"] == max_bytes == seen_peak
    assert stats["staged"] == 100
    _run_pending(loop)
    assert frames.held_bytes == max_bytes and len(frames) == 100
    assert c.get("frames.received") == 64 * 32 and c.get("frames.dropped.overflow") == 64 * 32 - 100
    # the newest of every drone: the last one or two of each (100 over 64 drones)
    newest = {}
    for d in iter(frames.get_nowait, None):
        newest.setdefault(d.key, []).append(d.payload[0])
    assert len(newest) == 64 and all(v[-1] == 31 and v == sorted(v) and len(v) <= 2 for v in newest.values())
    assert bridge.stats()["staged_bytes"] == 0


def test_the_bridge_refuses_beyond_max_bytes_for_a_lossless_intake_and_stages_a_big_item_alone(
    loop: asyncio.AbstractEventLoop,
) -> None:
    bridge = Bridge(loop)
    c = Counters()
    held = Intake("held", 32, Overflow.REJECT_NEW, c, group=lambda d: d.key, max_bytes=1_000)

    def zenoh_side() -> None:
        bridge.offer(held, _f("a", 0, 5_000))  # nothing staged for it: staged, whatever its size
        bridge.offer(held, _f("a", 1, 1))  # refused
        bridge.offer(held, _f("b", 0, 1))

    _from_a_thread(zenoh_side)
    assert bridge.stats()["staged_bytes"] == 5_000 and bridge.stats()["staged"] == 1
    _run_pending(loop)
    assert c.get("held.received") == 3 and c.get("held.dropped.lost") == 2
    _from_a_thread(lambda: [bridge.offer(held, _f("a", i, 300)) for i in range(2, 8)])
    assert bridge.stats()["staged_bytes"] == 900  # three of 300; the intake, then, refuses them all
    _run_pending(loop)
    assert _held(held) == [("a", 0)] and c.get("held.received") == 9 and c.get("held.dropped.lost") == 8


def test_a_drone_the_bridge_dropped_frames_of_ends_its_episode_once_none_of_it_is_queued(
    loop: asyncio.AbstractEventLoop, caplog: pytest.LogCaptureFixture
) -> None:
    """The bridge drops a frame of a drone under its own bound (the intake counts it on the loop, in
    that drone's episode); then the rest of its frames go under the bytes bound, dropped in the
    bridge (live) or refused by the full intake (lossless): nothing of the drone is queued, so its
    episode is over, as for a drained one. Before, every such drone id (from the network) stayed in
    the intake's episodes for good, 100 of them here, and its next overflow went unwarned."""
    bridge = Bridge(loop)
    c = Counters()
    live = Intake("frames", 2, Overflow.DROP_OLDEST, c, group=lambda d: d.key, max_bytes=1_000)
    lossless = Intake("held", 2, Overflow.REJECT_NEW, c, group=lambda d: d.key, max_bytes=1_000)
    lossless.put(_f("a", 0, 1_000))  # full: what the bridge stages for it is refused

    def zenoh_side(drone: str) -> None:
        for i in range(3):  # one more than its bound: the oldest dropped, the newest refused
            bridge.offer(live, _f(drone, i, 10))
            bridge.offer(lossless, _f(drone, i, 10))
        bridge.offer(live, _f("big", 0, 1_000))  # the drone's two staged frames go for it

    for d in range(100):
        _from_a_thread(functools.partial(zenoh_side, f"v{d}"))
        _run_pending(loop)
        assert _held(live) == [("big", 0)]
    assert c.get("frames.received") == 400 and c.get("frames.dropped.overflow") == 300
    assert c.get("held.received") == 301 and c.get("held.dropped.lost") == 300
    assert not live._warned and not lossless._warned
    assert _held(lossless) == [("a", 0)]
    caplog.clear()
    for intake in (live, lossless):
        for i in range(3):
            intake.put(_f("v0", i, 1))  # a new episode of v0: warned
    warned = [r.getMessage() for r in caplog.records if "too slow for 'v0'" in r.getMessage()]
    assert len(warned) == 2 and warned[0].startswith("frames:") and warned[1].startswith("held:")


def test_group_bytes_finds_the_group_holding_the_most_as_a_scan_does() -> None:
    """The heap's answer after every change equals a scan's (of equals, the group whose bytes
    changed longest ago), through stale entries and rebuilds."""
    rng = random.Random(7)
    gb = GroupBytes()
    held: dict[str, int] = {}
    changed: dict[str, int] = {}
    for t in range(20_000):
        g = f"g{rng.randrange(40)}"
        n = rng.choice([1, 2, 3, 100])
        if g in held and rng.random() < 0.5:
            n = min(n, held[g])
            gb.remove(g, n)
            held[g] -= n
        elif g in held and rng.random() < 0.05:
            gb.discard(g)
            held[g] = 0
        else:
            gb.add(g, n)
            held[g] = held.get(g, 0) + n
        changed[g] = t
        held = {k: v for k, v in held.items() if v > 0}
        want = min(held, key=lambda k: (-held[k], changed[k])) if held else None
        assert gb.largest() == want and gb.total == sum(held.values()) and gb.get(g) == held.get(g, 0)
    assert len(gb._heap) <= 2 * len(gb._of) + 64


# -- a lossless intake tells of what it refuses (on_refused): the refusal notices


def _told(intake: Intake, order: list[str] | None = None) -> list[Delivery]:
    """What ``intake``'s ``on_refused`` is told, in order (also written into ``order``); it says it told."""
    told: list[Delivery] = []

    def on_refused(notice: Delivery) -> bool:
        told.append(notice)
        if order is not None:
            order.append(f"told {notice.key}{notice.payload[0]}")
        return True

    intake._on_refused = on_refused
    return told


def _seen_puts(intake: Intake, order: list[str]) -> None:
    """Write each item put into ``intake`` into ``order`` (``put <key><first byte>``), then put it."""
    put = intake.put

    def seen_put(item: Delivery) -> None:
        order.append(f"put {item.key}{item.payload[0]}")
        put(item)

    intake.put = seen_put  # type: ignore[method-assign]


def test_a_lossless_intake_tells_of_every_item_it_refuses_with_its_key_and_first_bytes_only() -> None:
    """For its group's maxsize, its max_bytes and its max_groups; a live intake cannot be told."""
    c = Counters()
    held = Intake("held", 1, Overflow.REJECT_NEW, c, group=lambda d: d.key, max_bytes=10_000, max_groups=2)
    told = _told(held)
    held.put(_f("a", 0, 9_000))
    held.put(_f("a", 1, 5_000))  # its group full
    held.put(_f("b", 2, 5_000))  # the bytes
    held.put(_f("b", 3, 10))
    held.put(_f("c", 4, 10))  # one group more
    assert [(n.key, n.payload, n.arrive_ns) for n in told] == [
        ("a", bytes([1]) * HEADER_BYTES, 1), ("b", bytes([2]) * HEADER_BYTES, 2), ("c", bytes([4]) * 10, 4),
    ]  # fmt: skip
    assert c.get("held.dropped.lost") == 2 and c.get("held.dropped.groups") == 1
    assert c.get("held.refusals.noticed") == 3 and c.get("held.refusals.unnoticed") == 0
    assert _held(held) == [("a", 0), ("b", 3)]
    with pytest.raises(ValueError, match="on_refused needs Overflow.REJECT_NEW"):
        Intake("live", 1, Overflow.DROP_OLDEST, c, on_refused=lambda n: True)


def test_a_notice_not_told_or_failing_is_counted_and_the_intake_goes_on(caplog: pytest.LogCaptureFixture) -> None:
    c = Counters()
    answers: list[bool | Exception] = [False, ValueError("no bus")]

    def on_refused(notice: Delivery) -> bool:
        answer = answers.pop(0)
        if isinstance(answer, Exception):
            raise answer
        return answer

    held = Intake("held", 1, Overflow.REJECT_NEW, c, on_refused=on_refused)
    for i in range(3):
        held.put(_d("a", i))
    assert c.get("held.refusals.unnoticed") == 2 and c.get("held.dropped.lost") == 2
    assert "the notice of a refused item on a failed" in caplog.text
    assert _held(held) == [("a", 0)]


def test_the_bridge_hands_over_a_notice_of_each_item_it_refuses_after_what_it_staged_and_bounded(
    loop: asyncio.AbstractEventLoop,
) -> None:
    """While the loop is busy the bridge refuses for a lossless intake (its bounds): each refused item
    is handed to the loop as a notice (its first bytes, not its payload) in the order it came, after
    what was staged before it; beyond MAX_NOTICES waiting, a refusal goes without one, counted."""
    bridge = Bridge(loop)
    c = Counters()
    held = Intake("held", 2, Overflow.REJECT_NEW, c, group=lambda d: d.key, max_bytes=100_000)
    order: list[str] = []
    told = _told(held, order)
    _seen_puts(held, order)

    def zenoh_side() -> None:
        bridge.offer(held, _f("a", 0, 50_000))
        bridge.offer(held, _f("a", 1, 10))
        bridge.offer(held, _f("a", 2, 10))  # its group: refused
        bridge.offer(held, _f("b", 3, 60_000))  # the bytes: refused
        bridge.call(order.append, "call")

    _from_a_thread(zenoh_side)
    assert bridge.stats()["staged_bytes"] == 50_010  # the notices hold no payload
    _run_pending(loop)
    assert order == ["put a0", "put a1", "told a2", "told b3", "call"]
    assert [len(n.payload) for n in told] == [10, HEADER_BYTES]
    assert c.get("held.refusals.noticed") == 2 and c.get("held.dropped.lost") == 2

    many = MAX_NOTICES + 5
    _from_a_thread(lambda: [bridge.offer(held, _f("c", i % 256, 1)) for i in range(2 + many)])
    assert bridge.stats()["staged"] == 2 + MAX_NOTICES
    _run_pending(loop)
    assert c.get("held.refusals.noticed") == 2 + MAX_NOTICES and c.get("held.refusals.unnoticed") == 5
    assert c.get("held.dropped.lost") == 2 + many

    _from_a_thread(lambda: [bridge.offer(held, _f("d", i, 1)) for i in range(3)])
    held.close()  # stopping: what the bridge refused before is told to nobody
    told.clear()
    _run_pending(loop)
    assert told == [] and c.get("held.refusals.unnoticed") == 6


def test_the_bridge_hands_over_a_notice_of_an_item_of_one_group_more_than_a_lossless_intake_holds(
    loop: asyncio.AbstractEventLoop,
) -> None:
    """The bridge's third refusal (max_groups, while the loop is busy) is told too, after what was
    staged before it, and counted with the intake's ``dropped.groups``."""
    bridge = Bridge(loop)
    c = Counters()
    held = Intake("held", 2, Overflow.REJECT_NEW, c, group=lambda d: d.key, max_groups=2)
    order: list[str] = []
    told = _told(held, order)
    _seen_puts(held, order)

    def zenoh_side() -> None:
        bridge.offer(held, _d("a", 0))
        bridge.offer(held, _d("b", 1))
        bridge.offer(held, _d("c", 2))  # a third group: refused
        bridge.offer(held, _d("a", 3))

    _from_a_thread(zenoh_side)
    _run_pending(loop)
    assert order == ["put a0", "put b1", "told c2", "put a3"]
    assert [(n.key, n.payload, n.arrive_ns) for n in told] == [("c", bytes([2]), 2)]
    assert c.get("held.dropped.groups") == 1 and c.get("held.refusals.noticed") == 1
    assert c.get("held.refusals.unnoticed") == 0
