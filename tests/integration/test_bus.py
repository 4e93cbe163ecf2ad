"""The bus on real Zenoh peers: messages through intakes, overflow policies, queries, liveliness."""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import Callable
from typing import Any

import msgpack
import pytest
import zenoh

from common.bus import Bus, Delivery, Intake, Overflow, Qos, zenoh_config
from common.counters import Counters
from common.keys import Keys
from common.messages import Gps, MessageError, decode

from .conftest import peer_cfg


def _gps(i: int, drone: str = "d1") -> Gps:
    return Gps(drone=drone, stamp_ns=1_000 + i, lat=40.0 + i * 1e-5, lon=22.0, alt=100.0)


async def _pair(endpoint: str) -> tuple[Bus, Bus]:
    a = await Bus.open(peer_cfg(endpoint, first=True))
    b = await Bus.open(peer_cfg(endpoint, first=False))
    return a, b


async def _burst(
    a: Bus, b: Bus, keys: list[str], end: str, n: int, size: int
) -> tuple[Any, Callable[[], threading.Thread]]:
    """Ready to send, from ``a``, ``n`` samples of ``size`` bytes (each its number, repeated) round
    ``keys``, then ``end``, while the caller's loop is blocked: the ping queryable (to undeclare),
    and ``send``, which returns its thread once all is sent and a ping answered on ``b``'s Zenoh
    thread came back: its round trip says b's session has received all that was sent before it
    (same link, same priority)."""
    ping_key = b.keys.map("ping")
    ping = b.session.declare_queryable(ping_key, lambda q: q.reply(ping_key, b"pong"))
    for key in [*keys, end]:
        assert await a.wait_matching(key, timeout=10.0)
    pubs, end_pub = [a.publisher(k) for k in keys], a.publisher(end)
    sent = threading.Event()

    def publish() -> None:
        for i in range(n):
            pubs[i % len(pubs)].put(i.to_bytes(4, "big") * (size // 4))
        end_pub.put(b"end")
        assert list(a.session.get(ping_key, timeout=10.0))
        sent.set()

    def send() -> threading.Thread:
        thread = threading.Thread(target=publish)
        thread.start()
        assert sent.wait(30.0)
        return thread

    return ping, send


def test_messages_cross_between_two_peers_in_order_through_an_intake(endpoint: str) -> None:
    async def main() -> list[Gps]:
        a, b = await _pair(endpoint)
        try:
            counters = Counters()
            intake = Intake("gps", 100, Overflow.REJECT_NEW, counters)
            b.subscribe(b.keys.all_telemetry, intake)
            key = a.keys.gps("d1")
            assert await a.wait_matching(key, timeout=10.0)
            for i in range(20):
                a.put(key, _gps(i))
            got = []
            for _ in range(20):
                item = await asyncio.wait_for(intake.get(), 10.0)
                assert item is not None and item.key == key
                got.append(decode(item.payload, Gps))
            assert counters.get("gps.received") == 20
            return got
        finally:
            await a.close()
            await b.close()

    got = asyncio.run(main())
    assert [g.stamp_ns for g in got] == [1_000 + i for i in range(20)]
    assert got[3].lat == pytest.approx(40.00003)


def test_queryable_answers_and_liveliness_reports_tokens_coming_and_going(endpoint: str) -> None:
    async def main() -> None:
        a, b = await _pair(endpoint)
        try:
            keys = Keys()

            async def handler(key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
                if params.get("format") == "bad":
                    raise ValueError("format must be msgpack")
                return [(key, msgpack.packb({"format": params.get("format", "")}))]

            a.queryable(keys.map("crowd"), handler)
            events: list[tuple[str, bool]] = []
            changed = asyncio.Event()

            def on_change(key: str, alive: bool) -> None:
                events.append((key, alive))
                changed.set()

            b.watch_alive(keys.alive_of("mapper"), on_change)
            token = a.declare_token(keys.alive("mapper", "m1"))
            await asyncio.wait_for(changed.wait(), 10.0)
            assert events == [(keys.alive("mapper", "m1"), True)]
            replies = await b.get(keys.map("crowd") + "?format=geojson", timeout=10.0)
            assert [msgpack.unpackb(p) for _, p in replies] == [{"format": "geojson"}]
            with pytest.raises(RuntimeError, match="format must be msgpack"):
                await b.get(keys.map("crowd") + "?format=bad", timeout=10.0)
            changed.clear()
            token.undeclare()
            await asyncio.wait_for(changed.wait(), 10.0)
            assert events[-1] == (keys.alive("mapper", "m1"), False)
        finally:
            await a.close()
            await b.close()

    asyncio.run(main())


def test_intake_overflow_policies_count_what_they_drop() -> None:
    async def main() -> None:
        c = Counters()
        live = Intake("frames", 3, Overflow.DROP_OLDEST, c, group=lambda d: d.key)
        lossless = Intake("held", 3, Overflow.REJECT_NEW, c)
        for i in range(5):
            live.put(Delivery("a", bytes([i]), i))
            lossless.put(Delivery("a", bytes([i]), i))
        live.put(Delivery("b", b"\x09", 9))
        # drop-oldest keeps the newest three of "a"; groups are served round-robin
        got = [(await live.get()) for _ in range(4)]
        assert [(d.key, d.payload) for d in got if d] == [
            ("a", b"\x02"),
            ("b", b"\x09"),
            ("a", b"\x03"),
            ("a", b"\x04"),
        ]
        assert [(await lossless.get()).payload for _ in range(3)] == [b"\x00", b"\x01", b"\x02"]  # type: ignore[union-attr]
        assert c.get("frames.dropped.overflow") == 2 and c.get("held.dropped.lost") == 2
        live.close()
        assert await live.get() is None

    asyncio.run(main())


def test_a_bad_payload_is_refused_with_the_field_named() -> None:
    bad = msgpack.packb(
        {"v": 1, "kind": "gps", "drone": "d1", "stamp_ns": 1, "lat": "north", "lon": 0.0, "alt": 1.0, "alt_ref": "amsl"}
    )
    with pytest.raises(MessageError, match="'lat'") as err:
        decode(bad, Gps)
    assert err.value.reason == "type"
    assert Qos.LIVE.value[0] != Qos.DATA.value[0]


@pytest.mark.parametrize("overflow", [Overflow.DROP_OLDEST, Overflow.REJECT_NEW])
def test_a_blocked_loop_holds_no_more_samples_than_the_intake_bound(endpoint: str, overflow: Overflow) -> None:
    """While the event loop is blocked (a long synchronous step), N >> maxsize samples come in: the
    loop's callback queue holds one bridge flush (not one callback, and payload, per sample), the
    bridge holds at most ``maxsize`` of them, and once the loop is back the intake has counted every
    one: received == delivered + dropped, in order, the policy's own choice delivered."""
    n, maxsize, size = 2_000, 4, 10_000

    async def main() -> None:
        a, b = await _pair(endpoint)
        ping = None
        try:
            loop = asyncio.get_running_loop()
            counters = Counters()
            intake = Intake("frames", maxsize, overflow, counters, group=lambda d: d.key)
            b.subscribe(b.keys.all_frames, intake)  # one subscriber, so one order for both keys
            data, end = b.keys.frame("d1"), b.keys.frame("end")
            ping, send = await _burst(a, b, [data], end, n, size)
            before = len(loop._ready)  # type: ignore[attr-defined]
            thread = send()  # the loop blocked: no callback runs until it is done
            # CPython's asyncio keeps the callbacks due to run in loop._ready (a detail, read here
            # on the loop's own thread to measure what a blocked loop holds)
            pending = len(loop._ready) - before  # type: ignore[attr-defined]
            flushes = sum(getattr(h, "_callback", None) == b.bridge._flush for h in loop._ready)  # type: ignore[attr-defined]
            # one flush of b's bridge, whatever the samples; the publishing session's own bridge
            # (the ping's reply, a matching status) may add a flush of its own (seen on a loaded
            # machine: 2 callbacks, both bridges' flushes), not one a sample
            waiting = [getattr(h, "_callback", h) for h in loop._ready]  # type: ignore[attr-defined]
            assert flushes == 1 and pending <= 3, f"{pending} callbacks ({flushes} flushes) wait: {waiting}"
            assert b.bridge.stats()["staged"] <= maxsize + 1  # the data group's bound, and the end marker
            thread.join()
            got: list[int] = []
            while True:
                item = await asyncio.wait_for(intake.get(), 10.0)
                assert item is not None
                if item.key == end:
                    break
                got.append(int.from_bytes(item.payload[:4], "big"))
            while (item := intake.get_nowait()) is not None:
                got.append(int.from_bytes(item.payload[:4], "big"))
            assert counters.get("frames.received") == n + 1  # the end marker too
            reason = "overflow" if overflow is Overflow.DROP_OLDEST else "lost"
            assert len(got) + counters.get(f"frames.dropped.{reason}") == n
            assert got == sorted(got) and len(got) >= maxsize
            if overflow is Overflow.DROP_OLDEST:
                assert got[-1] == n - 1  # the newest kept
            else:
                assert got[:maxsize] == list(range(maxsize))  # the first kept, the rest refused
            assert b.bridge.stats()["staged_peak"] <= maxsize + 2
        finally:
            if ping is not None:
                ping.undeclare()
            await a.close()
            await b.close()

    asyncio.run(main())


@pytest.mark.parametrize("overflow", [Overflow.DROP_OLDEST, Overflow.REJECT_NEW])
def test_a_blocked_loop_holds_no_more_payload_bytes_than_the_intake_bound(endpoint: str, overflow: Overflow) -> None:
    """As above, with 8 drones of 20 kB frames, 32 queued per drone (the lossless analyzer's queue),
    and ``max_bytes`` for 10 of them: the bridge stages at most ``max_bytes`` however many drones
    send (until 2026-12-24, 32 per drone: 5 MB here, 50 GB of raw 1080p frames of 256 drones), and
    the intake then holds at most as much; every sample is counted."""
    drones, per_drone, maxsize, size = 8, 100, 32, 20_000
    n = drones * per_drone
    max_bytes = 10 * size + 3  # ten frames, and the end marker

    async def main() -> None:
        a, b = await _pair(endpoint)
        ping = None
        try:
            counters = Counters()
            intake = Intake("frames", maxsize, overflow, counters, group=lambda d: d.key, max_bytes=max_bytes)
            held_peak = 0
            put = intake.put

            def put_and_measure(item: Delivery) -> None:  # what the intake holds after each put
                nonlocal held_peak
                put(item)
                held_peak = max(held_peak, intake.held_bytes)

            intake.put = put_and_measure  # type: ignore[method-assign]
            b.subscribe(b.keys.all_frames, intake)
            keys, end = [b.keys.frame(f"d{j}") for j in range(drones)], b.keys.frame("end")
            ping, send = await _burst(a, b, keys, end, n, size)
            send().join()  # the loop blocked meanwhile
            got: dict[str, list[int]] = {}

            def take(item: Delivery) -> None:
                got.setdefault(item.key, []).append(int.from_bytes(item.payload[:4], "big"))

            while True:
                item = await asyncio.wait_for(intake.get(), 10.0)
                assert item is not None
                if item.key == end:
                    break
                take(item)
            while (item := intake.get_nowait()) is not None:
                take(item)
            # the intake held at most the bound after every put (measured at the put: a flush of
            # samples that came late can run between an item's take and the test's look at it)
            assert 0 < held_peak <= max_bytes, held_peak
            staged = b.bridge.stats()
            # ten frames and the end marker at most (and a plain call), where 32 of each drone waited
            assert staged["staged_peak"] <= 10 + 2, f"{staged['staged_peak']} samples of {size} bytes staged"
            assert staged["staged_bytes_peak"] <= max_bytes and staged["staged_bytes"] == 0
            delivered = sum(len(v) for v in got.values())
            assert counters.get("frames.received") == n + 1
            reason = "overflow" if overflow is Overflow.DROP_OLDEST else "lost"
            assert delivered + counters.get(f"frames.dropped.{reason}") == n
            assert all(v == sorted(v) for v in got.values())
            if overflow is Overflow.DROP_OLDEST:  # the group staging the most paid: every drone's newest kept
                assert sorted(got) == sorted(keys)
                assert all(v[-1] == n - drones + j for j, k in enumerate(keys) for v in [got[k]])
            else:  # the first ten sent kept (the rest refused while they were queued)
                assert sorted(i for v in got.values() for i in v)[:10] == list(range(10))
        finally:
            if ping is not None:
                ping.undeclare()
            await a.close()
            await b.close()

    asyncio.run(main())


def test_a_reply_after_the_event_loop_closed_is_dropped_not_raised_on_a_zenoh_thread(
    endpoint: str, caplog: pytest.LogCaptureFixture
) -> None:
    """A query in flight when the loop ends (cancelled, the session still open): its late reply and
    its end come on Zenoh's threads after the loop closed; they are dropped and counted, where
    ``call_soon_threadsafe`` raised 'Event loop is closed' there (logged by zenoh as a callback error)."""
    caplog.set_level(logging.DEBUG, logger="common.bridge")
    keys = Keys()
    key = keys.map("late")
    holder = zenoh.open(zenoh_config(peer_cfg(endpoint, first=True)))
    held: list[zenoh.Query] = []
    asked = threading.Event()

    def on_query(query: zenoh.Query) -> None:  # kept unanswered until the loop is gone
        held.append(query)
        asked.set()

    queryable = holder.declare_queryable(key, on_query)
    token = holder.liveliness().declare_token(keys.alive("holder", "h1"))  # after the queryable: seen after it

    async def main() -> Bus:
        b = await Bus.open(peer_cfg(endpoint, first=False))
        assert not await b.wait_alive(["holder"], timeout=10.0)
        query = asyncio.create_task(b.get(key, timeout=30.0))
        assert await asyncio.to_thread(asked.wait, 10.0)
        query.cancel()
        with pytest.raises(asyncio.CancelledError):
            await query
        return b  # not closed: the loop ends with the query in flight

    b = asyncio.run(main())
    seen: list[logging.LogRecord] = []
    done = threading.Condition()

    class Seen(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            with done:
                seen.append(record)
                done.notify_all()

    handler = Seen(logging.DEBUG)
    watched = [logging.getLogger("zenoh.handlers"), logging.getLogger("common.bridge")]
    for logger in watched:
        logger.addHandler(handler)
    try:
        held[0].reply(key, b"late")  # b's reply callback, then its end (the query's drop)
        held.pop().drop()  # type: ignore[no-untyped-call]
        with done:  # one record per late call: the bridge's (dropped) or zenoh's (the callback raised)
            assert done.wait_for(lambda: len(seen) >= 2, 10.0), [r.getMessage() for r in seen]
        assert [r.name for r in seen] == ["common.bridge", "common.bridge"], [r.getMessage() for r in seen]
        assert b.bridge.stats()["late"] == 2
    finally:
        for logger in watched:
            logger.removeHandler(handler)
        b.session.close()
        token.undeclare()
        queryable.undeclare()
        holder.close()


def test_the_records_a_peer_put_before_its_token_went_reach_the_loop_before_the_token_goes(endpoint: str) -> None:
    """A handover reacts to a token's end and trusts the records that came before it: the records
    a closing bus put just before reach a watcher's loop first. Before 2026-12-24 about one close in
    three (on a quiet machine) or in twelve (a busy one) ended its token first: zenoh-python ran
    each subscriber's callback on a thread of its own, and the token's end travels at Zenoh's
    control priority, ahead of records still queued."""
    trials, records = 30, 20

    async def main() -> list[int]:
        watcher = await Bus.open(peer_cfg(endpoint, first=True))
        got: list[str] = []
        gone: dict[str, asyncio.Event] = {}

        def on_change(key: str, alive: bool) -> None:
            got.append(f"{'up' if alive else 'gone'} {key}")
            if not alive:
                gone[key].set()

        try:
            watcher.listen(watcher.keys.progress_of_stage("projector"), lambda d: got.append(d.key))
            watcher.watch_alive(watcher.keys.alive_of("projector"), on_change)
            seen_before: list[int] = []
            for t in range(trials):
                got.clear()
                peer = await Bus.open(peer_cfg(endpoint, first=False))
                token = peer.keys.alive("projector", f"p{t}")
                gone[token] = asyncio.Event()
                peer.declare_token(token)
                up = asyncio.Event()
                watcher.watch_alive(token, lambda key, alive, up=up: up.set() if alive else None)
                await asyncio.wait_for(up.wait(), 10.0)
                keys = [peer.keys.progress(f"d{i}", "projector") for i in range(records)]
                for i, key in enumerate(keys):
                    peer.put_bytes(key, b"%d" % i, Qos.CONTROL)
                await peer.close()
                await asyncio.wait_for(gone[token].wait(), 10.0)
                end = got.index(f"gone {token}")
                seen_before.append(sum(1 for k in got[:end] if k in keys))
            return seen_before
        finally:
            await watcher.close()

    seen_before = asyncio.run(main())
    assert seen_before == [records] * trials, seen_before
