"""Handing a drone over between instances (services.share.DroneShare), the parts that need no network:
which parked inputs the new owner takes, that one its old owner finished meanwhile is not
processed twice, and that a newcomer waits until the others' views name it. The real handover
across processes is tests/integration/test_scaleout.py."""

from __future__ import annotations

import asyncio
import time
from types import SimpleNamespace
from typing import Any

import msgpack
import pytest

from common.bus import Delivery
from common.counters import Counters
from common.keys import Keys
from common.messages import MessageError, ShareView, decode, encode
from services.analyzer.assign import owner
from services.share import MINE_KEPT, DroneShare

KEYS = Keys()


def _share(me: str, others: list[str], **kw: Any) -> tuple[DroneShare, list[Delivery], Any]:
    share = DroneShare("analyzer", me, enabled=True, buffer=8, counters=Counters(), name="frames", **kw)
    taken: list[Delivery] = []
    share._reinject = taken.append
    bus = SimpleNamespace(keys=KEYS)
    for inst in others:
        share._on_alive(bus, KEYS.alive("analyzer", inst), True)  # type: ignore[arg-type]
    return share, taken, bus


def _drone_of(victim: str, heir: str) -> str:
    """A drone that ``victim`` holds while both are live and that goes to ``heir`` once it leaves."""
    for i in range(1000):
        d = f"d{i}"
        if owner(d, [victim, heir]) == victim:
            return d
    raise AssertionError("no drone found")


def _ns(seq: int, numbering: int = 0) -> int:
    """The stamp of input ``seq``: 0.1 s apart, a drone's numbering after a restart an hour later."""
    return 1_000 + seq * 100_000_000 + numbering * 3600 * 10**9


def _item(drone: str, seq: int) -> Delivery:
    return Delivery(KEYS.frame(drone), seq.to_bytes(4, "big"), 0)


def test_the_heir_takes_the_parked_frames_its_old_owner_never_finished() -> None:
    share, taken, bus = _share("b", ["a"])
    drone = _drone_of("a", "b")
    for seq in range(5):
        assert not share.accept(drone, drone, seq, _ns(seq), _item(drone, seq))
    share.finished(drone, 0, _ns(0), "a")
    share.finished(drone, 1, _ns(1), "a")
    share._on_alive(bus, KEYS.alive("analyzer", "a"), False)
    assert [int.from_bytes(t.payload, "big") for t in taken] == [2, 3, 4]
    assert all(share.accept(drone, drone, s, _ns(s), _item(drone, s)) for s in (2, 3, 4))
    assert share.counters.get("frames.handed_over") == 3


def test_the_heir_takes_the_parked_inputs_below_one_its_old_owner_told_out_of_order() -> None:
    """The old owner finished 0 and told 3 dropped as it took it (malformed: ``in_order`` false),
    before 1 and 2 it had taken: the floor stays 0, so the heir takes 1 and 2, and 3 (finished) is
    not processed again. Until 2026-12-24 every record raised the floor: the heir took 4 only."""
    share, taken, bus = _share("b", ["a"])
    drone = _drone_of("a", "b")
    for seq in range(5):
        assert not share.accept(drone, drone, seq, _ns(seq), _item(drone, seq))
    share.finished(drone, 0, _ns(0), "a")
    share.finished(drone, 3, _ns(3), "a", in_order=False)
    share._on_alive(bus, KEYS.alive("analyzer", "a"), False)
    assert _of(taken) == [1, 2, 3, 4]
    assert [share.accept(drone, drone, s, _ns(s), _item(drone, s)) for s in range(1, 5)] == [True, True, False, True]
    assert share.counters.get("frames.done_elsewhere") == 1 and not share.counters.get("frames.duplicates")


def test_a_frame_finished_while_its_handover_was_queued_is_not_processed_twice() -> None:
    share, taken, bus = _share("b", ["a"])
    drone = _drone_of("a", "b")
    for seq in range(3):
        share.accept(drone, drone, seq, _ns(seq), _item(drone, seq))
    share.finished(drone, 0, _ns(0), "a")
    share._on_alive(bus, KEYS.alive("analyzer", "a"), False)  # the token goes before seq 1's record is applied
    assert [int.from_bytes(t.payload, "big") for t in taken] == [1, 2]
    share.finished(drone, 1, _ns(1), "a")
    assert not share.accept(drone, drone, 1, _ns(1), taken[0])
    assert share.accept(drone, drone, 2, _ns(2), taken[1])
    assert share.counters.get("frames.done_elsewhere") == 1


def test_a_replayed_flight_with_the_same_numbers_is_processed_again() -> None:
    share, _, _ = _share("b", [])
    share.finished("d0", 0, _ns(0), "b")
    assert share.accept("d0", "d0", 0, _ns(0), _item("d0", 0))


def _arrived(drone: str, seq: int, arrive_mono_ns: int, arrive_ns: int = 0) -> Delivery:
    return Delivery(KEYS.frame(drone), seq.to_bytes(4, "big"), arrive_ns, arrive_mono_ns)


@pytest.mark.parametrize("enabled", [True, False])
def test_a_copy_of_an_input_this_instance_holds_is_dropped_and_one_after_it_finished_is_taken(
    enabled: bool,
) -> None:
    """The lossless replay sends an input again (a token came up) while this instance holds it:
    taken and not finished (a heatmap waiting for telemetry), or finished after the copy arrived (a
    frame in a batch, the copy queued behind it). The copy is dropped (``frames.copies``); the
    same input arriving after it was finished (a flight replayed again) is taken. Alone or not
    sharing, the same. Until 2026-12-24 the copies were taken: processed twice."""
    share = DroneShare("analyzer", "b", enabled=enabled, buffer=8, counters=Counters(), name="frames")
    now = time.monotonic_ns()
    assert share.accept("d0", "d0", 0, _ns(0), _arrived("d0", 0, now))
    assert not share.accept("d0", "d0", 0, _ns(0), _arrived("d0", 0, now + 1))  # held: not finished
    queued = _arrived("d0", 0, time.monotonic_ns())  # arrived while held (queued behind it)
    share.finished("d0", 0, _ns(0), "b")
    assert not share.accept("d0", "d0", 0, _ns(0), queued)
    assert share.counters.get("frames.copies") == 2
    assert share.accept("d0", "d0", 0, _ns(0), _arrived("d0", 0, time.monotonic_ns()))  # after it finished
    assert share.accept("d0", "d0", 1, _ns(1), _arrived("d0", 1, now))  # another input: no copy
    assert share.counters.get("frames.copies") == 2


def test_a_step_of_the_wall_clock_does_not_turn_a_copy_into_a_new_input_nor_the_reverse() -> None:
    """The wall clock steps (a companion computer setting its clock from GPS or NTP after boot):
    arrivals and finishes are compared on the monotonic clock. Until 2026-12-24 on the wall clock: a
    copy that arrived, queued, an hour before the clock stepped back was taken, processed twice."""
    share = DroneShare("analyzer", "b", enabled=False, buffer=8, counters=Counters(), name="frames")
    wall = time.time_ns()
    hour = 3600 * 10**9
    assert share.accept("d0", "d0", 0, _ns(0), _arrived("d0", 0, time.monotonic_ns(), wall + hour))
    queued = Delivery(KEYS.frame("d0"), (0).to_bytes(4, "big"), wall + hour)  # the wall clock an hour fast
    share.finished("d0", 0, _ns(0), "b")  # and stepped back before the finish
    assert not share.accept("d0", "d0", 0, _ns(0), queued)
    assert share.counters.get("frames.copies") == 1
    # the same input sent again after the finish, its wall arrival before it: a new input, taken
    assert share.accept("d0", "d0", 0, _ns(0), Delivery(KEYS.frame("d0"), (0).to_bytes(4, "big"), wall - hour))
    assert share.counters.get("frames.copies") == 1


def test_a_copy_of_an_input_this_instance_refused_is_taken() -> None:
    """A refused input is not held (the intake refused it before the share saw it): the copy the
    replay sends again is taken, also one that arrived before another instance finished it."""
    share, _, _ = _share("b", [])
    share.refused("d0", 0, _ns(0), "b")
    assert share.accept("d0", "d0", 0, _ns(0), _arrived("d0", 0, 0))
    assert not share.counters.get("frames.copies")


def _view(instance: str, live: list[str], taken: dict[str, int] | None = None, numbering: int = 0,
          retaken: dict[str, list[int]] | None = None) -> Delivery:  # fmt: skip
    taken = taken or {}
    stamps = tuple(_ns(q, numbering) for q in taken.values())
    again = [(s, q) for s, qs in (retaken or {}).items() for q in qs]
    view = ShareView(stamp_ns=1, instance=instance, live=tuple(live), streams=tuple(taken),
                     taken=tuple(taken.values()), taken_ns=stamps, retaken_streams=tuple(s for s, _ in again),
                     retaken=tuple(q for _, q in again),
                     retaken_ns=tuple(_ns(q, numbering) for _, q in again))  # fmt: skip
    return Delivery(KEYS.share("analyzer", instance), encode(view), 0)


def test_a_newcomer_holds_its_drones_until_the_old_owner_names_it_then_starts_after_what_that_took() -> None:
    share, taken, _ = _share("b", ["a"])
    drone = _drone_of("b", "a")  # b wins it; a held it before b came
    assert owner(drone, ["a", "b"]) == "b"
    for seq in range(4):
        assert not share.accept(drone, drone, seq, _ns(seq), _item(drone, seq))
    assert share.counters.get("frames.held") == 4
    share._on_view(_view("a", ["a"], {drone: 3}))  # a's view from before it saw b
    assert taken == [] and not share.accept(drone, drone, 4, _ns(4), _item(drone, 4))
    share._on_view(_view("a", ["a", "b"], {drone: 2}))  # a saw b; it took up to seq 2 and finishes those
    assert [int.from_bytes(t.payload, "big") for t in taken] == [3, 4]
    assert all(share.accept(drone, drone, s, _ns(s), _item(drone, s)) for s in (3, 4, 5))
    assert share.counters.get("frames.handed_over") == 2


def test_the_old_owner_stops_taking_a_drone_once_it_sees_the_winner_and_says_what_it_took() -> None:
    share, _, bus = _share("a", [])
    views: list[ShareView] = []
    share._publish = views.append
    drone = _drone_of("b", "a")
    assert share.accept(drone, drone, 0, _ns(0), _item(drone, 0)) and share.accept(
        drone, drone, 1, _ns(1), _item(drone, 1)
    )
    share._on_alive(bus, KEYS.alive("analyzer", "b"), True)
    assert not share.accept(drone, drone, 2, _ns(2), _item(drone, 2))
    assert views[-1].live == ("a", "b") and dict(zip(views[-1].streams, views[-1].taken, strict=True)) == {drone: 1}
    share._on_alive(bus, KEYS.alive("analyzer", "b"), True)  # the same token again: nothing new to say
    assert len(views) == 1


def test_a_newcomer_whose_old_owner_leaves_before_naming_it_takes_what_nobody_finished() -> None:
    share, taken, bus = _share("b", ["a"])
    drone = _drone_of("b", "a")
    for seq in range(3):
        share.accept(drone, drone, seq, _ns(seq), _item(drone, seq))
    share.finished(drone, 0, _ns(0), "a")
    share._on_alive(bus, KEYS.alive("analyzer", "a"), False)
    assert [int.from_bytes(t.payload, "big") for t in taken] == [1, 2]


def test_a_bad_view_is_counted_and_dropped_and_a_view_must_be_consistent() -> None:
    share, _, _ = _share("b", ["a"])
    share._on_view(Delivery(KEYS.share("analyzer", "a"), b"\xc1", 0))
    assert share.counters.get("frames.views_dropped.not_msgpack") == 1 and not share.cleared()
    with pytest.raises(MessageError, match="'taken'"):
        encode(ShareView(stamp_ns=1, instance="a", live=("a", "b"), streams=("d1",), taken=()))
    with pytest.raises(MessageError, match="'live'"):
        encode(ShareView(stamp_ns=1, instance="a", live=("b",)))
    with pytest.raises(MessageError, match="'taken_ns'"):  # stamps, where given, one per stream
        encode(ShareView(stamp_ns=1, instance="a", live=("a", "b"), streams=("d1", "d2"), taken=(3, 4), taken_ns=(5,)))
    empty = {"v": 1, "kind": "share", "stamp_ns": 1, "instance": "a", "live": ["a", "b"], "streams": [], "taken": []}
    assert decode(msgpack.packb(empty), ShareView).taken_ns == ()  # naming no stream, it still reads


def test_a_view_names_the_streams_taken_most_recently_when_there_are_more_than_it_holds(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr("services.share.MAX_STREAMS", 2)
    share, _, bus = _share("a", [])
    views: list[ShareView] = []
    share._publish = views.append
    for d, seq in (("d1", 7), ("d2", 7), ("d3", 7), ("d1", 8)):
        assert share.accept(d, d, seq, _ns(seq), _item(d, seq))
    share._on_alive(bus, KEYS.alive("analyzer", "zz"), True)
    assert views[-1].streams == ("d1", "d3")


def test_every_other_live_instance_must_name_the_newcomer_not_just_one() -> None:
    share, taken, _ = _share("b", ["a", "c"])
    drone = next(f"d{i}" for i in range(1000) if owner(f"d{i}", ["a", "b", "c"]) == "b")
    assert not share.accept(drone, drone, 0, _ns(0), _item(drone, 0))
    share._on_view(_view("a", ["a", "b", "c"]))
    assert not share.cleared() and taken == [] and not share.accept(drone, drone, 1, _ns(1), _item(drone, 1))
    share._on_view(_view("c", ["a", "b", "c"]))
    assert share.cleared() and [int.from_bytes(t.payload, "big") for t in taken] == [0, 1]


def test_an_input_another_instance_took_is_not_processed_when_it_reaches_the_newcomer_late() -> None:
    share, _, _ = _share("b", ["a"])
    drone = _drone_of("b", "a")
    share.drone_of_stream[drone] = drone  # known, nothing parked yet
    share._on_view(_view("a", ["a", "b"], {drone: 5}))
    assert not share.accept(drone, drone, 4, _ns(4), _item(drone, 4))  # still queued when the view came
    assert share.counters.get("frames.done_elsewhere") == 1
    assert share.accept(drone, drone, 6, _ns(6), _item(drone, 6))


def test_a_newcomer_starts_after_what_the_old_owner_took_of_a_stream_it_had_not_seen_yet() -> None:
    """The old owner's view naming the newcomer came before any input of the drone did (a view
    is small and goes first; the lossless replay sends the unfinished frames again as the token
    comes up): the newcomer knew no stream of the drone when it was cleared, and one input the old
    owner took and finishes reaches it later. Until 2026-12-24 no floor was set for a stream not
    seen yet, and the newcomer processed it again (``frames.duplicates``; an analyzer's join in
    tests/integration, found in review)."""
    share, taken, _ = _share("b", ["a"])
    drone = _drone_of("b", "a")
    share._on_view(_view("a", ["a", "b"], {drone: 5}))
    assert taken == []
    assert not share.accept(drone, drone, 4, _ns(4), _item(drone, 4))
    assert not share.accept(drone, drone, 5, _ns(5), _item(drone, 5))
    assert share.counters.get("frames.done_elsewhere") == 2
    assert share.accept(drone, drone, 6, _ns(6), _item(drone, 6))


def test_a_stream_first_seen_after_a_join_of_a_drone_this_instance_holds_all_along_is_taken_whole() -> None:
    """Only a drone that becomes this instance's gets a floor from the others' views: one it held
    before a view came (nobody else takes it) takes every input, whatever a stale view says."""
    share, _, _ = _share("b", [])
    drone = _drone_of("b", "a")
    share._on_view(_view("a", ["a", "b"], {drone: 5}))  # a's view, its token not seen: not live
    assert share.accept(drone, drone, 4, _ns(4), _item(drone, 4))


def test_the_view_of_an_instance_that_is_not_live_does_not_move_the_handover() -> None:
    share, taken, _ = _share("b", ["a"])
    drone = _drone_of("b", "a")
    for seq in range(4):
        share.accept(drone, drone, seq, _ns(seq), _item(drone, seq))
    share._on_view(_view("z", ["b", "z"], {drone: 100}))  # z's token is gone, or never came
    share._on_view(_view("a", ["a", "b"], {drone: 1}))
    assert [int.from_bytes(t.payload, "big") for t in taken] == [2, 3]


def test_a_parked_input_pushed_out_of_the_buffer_is_counted() -> None:
    share, _, _ = _share("b", ["a"])
    drone = _drone_of("a", "b")
    for seq in range(10):
        share.accept(drone, drone, seq, _ns(seq), _item(drone, seq))
    assert share.counters.get("frames.parked_dropped") == 2  # a buffer of 8


def test_a_token_that_goes_while_the_live_set_is_queried_is_not_kept_as_live() -> None:
    share = DroneShare("analyzer", "b", enabled=True, buffer=8, counters=Counters(), name="frames")
    put: list[Any] = []

    class Bus:
        keys = KEYS
        loop: Any = None

        def listen(self, key: str, cb: Any, history: int = 0) -> None:
            pass

        def watch_alive(self, key: str, cb: Any) -> None:
            self.on_change = cb

        async def alive_now(self, key: str) -> list[str]:
            self.on_change(KEYS.alive("analyzer", "x"), True)  # the subscriber's history ...
            self.on_change(KEYS.alive("analyzer", "x"), False)  # ... then x goes, before the answer
            return [KEYS.alive("analyzer", "x")]  # the query saw it still there

        def put(self, key: str, view: Any, qos: Any, history: int = 0) -> None:
            put.append(view)

    asyncio.run(share.attach(Bus(), lambda d: None))  # type: ignore[arg-type]
    assert share.assignment.live == {"b"} and share.cleared()
    assert put[-1].live == ("b",)


# -- a drone whose numbering starts again from 0 (its ingest or video source restarted mid-flight),
# its stamps going on: until 2026-12-24 the share compared seqs alone and took the new numbering's
# inputs for old ones at a handover


def _restart(drone: str, share: DroneShare, old: int, new: int, finisher: str) -> list[Delivery]:
    """``old`` inputs of the first numbering, all finished by ``finisher``, then ``new`` inputs of
    the second (seq 0.., an hour later), none finished yet; the second numbering's items."""
    for q in range(old):
        share.accept(drone, drone, q, _ns(q), _item(drone, q))
        share.finished(drone, q, _ns(q), finisher)
    items = [_item(drone, q) for q in range(new)]
    for q, item in enumerate(items):
        share.accept(drone, drone, q, _ns(q, 1), item)
    return items


def test_after_a_drones_restart_the_heir_takes_the_new_numbering_its_old_owner_never_finished() -> None:
    share, taken, bus = _share("b", ["a"])
    drone = _drone_of("a", "b")
    items = _restart(drone, share, 10, 6, "a")  # the first numbering's seqs 0-9 are all recent
    for q in range(3):
        share.finished(drone, q, _ns(q, 1), "a")
    share._on_alive(bus, KEYS.alive("analyzer", "a"), False)
    assert taken == items[3:]
    assert all(share.accept(drone, drone, q, _ns(q, 1), items[q]) for q in (3, 4, 5))
    assert all(share.accept(drone, drone, q, _ns(q, 1), _item(drone, q)) for q in (6, 7))  # live again
    assert share.counters.get("frames.done_elsewhere") == 0 and share.counters.get("frames.handed_over") == 3


def test_a_drone_restarting_after_a_handover_is_taken_before_its_new_numbers_pass_the_old() -> None:
    share, taken, bus = _share("b", ["a"])
    drone = _drone_of("a", "b")
    _restart(drone, share, 10, 0, "a")
    share._on_alive(bus, KEYS.alive("analyzer", "a"), False)  # b's floor: a's last input, seq 9
    assert taken == []
    assert all(share.accept(drone, drone, q, _ns(q, 1), _item(drone, q)) for q in range(4))
    assert share.counters.get("frames.done_elsewhere") == 0


def test_a_newcomer_starts_after_what_the_old_owner_took_of_a_restarted_numbering() -> None:
    share, taken, _ = _share("b", ["a"])
    drone = _drone_of("b", "a")
    items = _restart(drone, share, 50, 5, "a")
    share._on_view(_view("a", ["a", "b"], {drone: 2}, numbering=1))  # a took up to the new seq 2
    assert taken == items[3:]
    assert not share.accept(drone, drone, 2, _ns(2, 1), items[2])  # queued when the view came: a took it
    assert all(share.accept(drone, drone, q, _ns(q, 1), items[q]) for q in (3, 4))
    assert share.counters.get("frames.done_elsewhere") == 1


def test_the_old_owner_says_what_it_took_of_a_restarted_numbering_and_counts_no_duplicate() -> None:
    share, _, bus = _share("a", [])
    views: list[ShareView] = []
    share._publish = views.append
    drone = _drone_of("b", "a")
    for q in range(5):  # a processed the first numbering itself
        assert share.accept(drone, drone, q, _ns(q), _item(drone, q))
        share.finished(drone, q, _ns(q), "a")
    assert share.accept(drone, drone, 0, _ns(0, 1), _item(drone, 0))
    assert share.accept(drone, drone, 1, _ns(1, 1), _item(drone, 1))
    share.finished(drone, 1, _ns(1, 1), "c")  # another instance's record of a new input: not one of a's
    assert share.counters.get("frames.duplicates") == 0
    share._on_alive(bus, KEYS.alive("analyzer", "b"), True)
    assert dict(zip(views[-1].streams, zip(views[-1].taken, views[-1].taken_ns, strict=True), strict=True)) == {
        drone: (1, _ns(1, 1))
    }


def _old_view(instance: str, live: list[str], taken: dict[str, int]) -> Delivery:
    """A view as an instance of before 2026-12-24 writes it: seqs, no stamps."""
    wire = {"v": 1, "kind": "share", "stamp_ns": 1, "instance": instance, "live": live, "streams": list(taken),
            "taken": list(taken.values())}  # fmt: skip
    return Delivery(KEYS.share("analyzer", instance), msgpack.packb(wire), 0)


def test_a_view_of_an_older_release_clears_the_newcomer_in_a_rolling_upgrade() -> None:
    """Such a view (streams, no stamps) was refused: the newcomer was never cleared while the old
    instance lived, and the old one gave up the drones the newcomer won: nobody processed them."""
    share, taken, _ = _share("b", ["a"])
    drone = _drone_of("b", "a")
    for seq in range(4):
        assert not share.accept(drone, drone, seq, _ns(seq), _item(drone, seq))
    share.finished(drone, 1, _ns(1), "a")
    share._on_view(_old_view("a", ["a", "b"], {drone: 2}))  # it took up to 2, finished 1 of them
    assert share.counters.get("frames.views_dropped.size") == 0 and share.cleared()
    # seq 2's stamp is known from its parked copy: the old instance finishes it, the newcomer goes on after it
    assert [int.from_bytes(t.payload, "big") for t in taken] == [3]
    assert all(share.accept(drone, drone, s, _ns(s), _item(drone, s)) for s in (3, 4))
    # a seq this instance never saw is taken as older than every stamped input: it holds nothing back
    other = next(f"e{i}" for i in range(1000) if owner(f"e{i}", ["a", "b"]) == "b")
    share._on_view(_old_view("a", ["a", "b"], {drone: 2, other: 7}))
    assert share.views["a"].taken[other] == (0, 7) and share.accept(other, other, 0, _ns(0), _item(other, 0))


def test_what_an_instance_finished_is_kept_for_the_newest_inputs_only_and_a_late_duplicate_still_counts() -> None:
    """A long flight: the inputs this instance finished are kept per stream for the newest few
    thousand only (a set of every frame grew without bound); another instance finishing one of the
    newest is still counted as a duplicate."""
    share, _, _ = _share("b", [])
    frames = 3 * MINE_KEPT
    for seq in range(frames):
        assert share.accept("d0", "d0", seq, _ns(seq), _item("d0", seq))
        share.finished("d0", seq, _ns(seq), "b")
    assert len(share.mine_done["d0"]) == MINE_KEPT
    late = frames - MINE_KEPT // 2
    share.finished("d0", late, _ns(late), "a")
    assert share.counters.get("frames.duplicates") == 1
    share.finished("d0", 5, _ns(5), "a")  # long forgotten: not told apart from a frame nobody here took
    assert share.counters.get("frames.duplicates") == 1


def test_views_of_instances_that_are_not_live_are_kept_for_the_newest_16_only() -> None:
    """A view's instance name comes from the view: one whose token went before it came, or a name
    no token has, was kept for good (each view up to 4,096 streams). The newest 16 such are kept, so
    one that comes before its token still counts once the token is seen; a live one's always."""
    share, _, bus = _share("b", ["a"])
    drone = _drone_of("b", "a")
    share._on_view(_view("a", ["a", "b"], {drone: 1}))
    share._on_view(_view("c", ["a", "b", "c"]))  # before c's token
    for i in range(1000):
        share._on_view(_view(f"x{i}", ["b", f"x{i}"], {drone: i}))
    assert len(share.views) == 1 + 16 and "a" in share.views and "x999" in share.views and "c" not in share.views
    share._on_view(_view("c", ["a", "b", "c"]))  # its view again, then its token
    share._on_alive(bus, KEYS.alive("analyzer", "c"), True)
    assert share.cleared()


# -- the bytes parked over every stream: bounded per stream only, an analyzer parked 16 frames of
# every drone it did not own, 24 GiB of raw 1080p frames for 255 drones


def _sized(drone: str, seq: int, size: int) -> Delivery:
    """Input ``seq`` of ``drone``, its payload ``size`` bytes (the seq first)."""
    return Delivery(KEYS.frame(drone), seq.to_bytes(4, "big").ljust(size, b"\0"), 0)


def _parked(share: DroneShare) -> dict[str, list[int]]:
    """The seqs parked per stream."""
    return {s: [int.from_bytes(p.item.payload[:4], "big") for p in q] for s, q in share.parked.items() if q}


def _bytes(share: DroneShare) -> int:
    """The payload bytes parked, every stream."""
    return sum(len(p.item.payload) for q in share.parked.values() for p in q)


def test_the_bytes_parked_over_every_stream_stay_within_the_budget_the_first_parked_going_first() -> None:
    share, taken, bus = _share("b", ["a"], max_bytes=1000)
    stopped, small, big = [d for d in (f"d{i}" for i in range(100)) if owner(d, ["a", "b"]) == "a"][:3]
    for seq in range(3):  # a drone that stopped sending: its inputs are the oldest
        share.accept(stopped, stopped, seq, _ns(seq), _sized(stopped, seq, 100))
    for seq in range(3, 7):  # 100 and 300 bytes an input: 1,900 bytes come in all
        for d, size in ((small, 100), (big, 300)):
            share.accept(d, d, seq, _ns(seq), _sized(d, seq, size))
            assert _bytes(share) <= 1000 and share.parked_bytes == _bytes(share)
    # the stopped drone's went first, then the oldest of the others: the same span of each is kept
    assert _parked(share) == {small: [5, 6], big: [5, 6]} and share.stats()["parked_bytes"] == 800
    assert share.counters.get("frames.parked_dropped.budget") == 7
    assert share.counters.get("frames.parked_dropped") == 0  # no stream's buffer of 8 was full
    share.finished(small, 5, _ns(5), "a")
    share._on_alive(bus, KEYS.alive("analyzer", "a"), False)  # what is kept is handed over
    assert [(t.key, int.from_bytes(t.payload[:4], "big")) for t in taken] == [
        (KEYS.frame(small), 6), (KEYS.frame(big), 5), (KEYS.frame(big), 6)
    ]  # fmt: skip
    assert share.parked_bytes == 0 and share.counters.get("frames.handed_over") == 3


def test_the_inputs_of_a_stream_this_instance_owns_are_not_dropped_for_the_budget() -> None:
    """A newcomer holds the drones it won until the others' views name it: those inputs are to be
    processed, and only the others' go to keep within the budget (their own buffers bound them)."""
    share, taken, _ = _share("b", ["a"], max_bytes=500)
    held = _drone_of("b", "a")
    other = _drone_of("a", "b")
    for seq in range(3):
        assert not share.accept(held, held, seq, _ns(seq), _sized(held, seq, 100))
    for seq in range(5):
        assert not share.accept(other, other, seq, _ns(seq), _sized(other, seq, 100))
        assert _bytes(share) <= 500 and share.parked_bytes == _bytes(share)
    assert _parked(share) == {held: [0, 1, 2], other: [3, 4]}  # the held ones were parked first
    for seq in range(3, 6):
        share.accept(held, held, seq, _ns(seq), _sized(held, seq, 100))
    assert _parked(share) == {held: [0, 1, 2, 3, 4, 5]} and share.parked_bytes == 600  # nothing else to drop
    assert share.counters.get("frames.parked_dropped.budget") == 5
    share._on_view(_view("a", ["a", "b"]))  # a names b: b takes its drone, every input it held
    assert [int.from_bytes(t.payload[:4], "big") for t in taken] == [0, 1, 2, 3, 4, 5]
    assert share.parked_bytes == 0
    assert not share.accept(other, other, 5, _ns(5), _sized(other, 5, 100)) and share.parked_bytes == 100


def test_a_drone_forgotten_leaves_no_stream_and_its_parked_inputs_are_counted() -> None:
    """A drone given up (idle for drone_idle_s: ``NameLimit``) leaves nothing: its parked inputs go,
    counted ``parked_dropped.evicted``, with what any instance finished or took of it; the projector's
    ``drone/label`` streams go with it, another drone's stay. Back later, it is a stream never seen:
    its old owner's leaving hands over nothing of before."""
    share, taken, bus = _share("b", ["a"])
    gone, kept = [d for d in (f"d{i}" for i in range(100)) if owner(d, ["a", "b"]) == "a"][:2]
    for seq in range(3):
        for d in (gone, kept):
            assert not share.accept(d, d, seq, _ns(seq), _sized(d, seq, 100))
    share.finished(gone, 0, _ns(0), "a")
    share.finished(f"{gone}/crowd", 0, _ns(0), "a")  # (a projector's stream of that drone)
    share.forget(gone)
    streams = [*share.drone_of_stream, *share.done, *share.recent, *share.mine_done, *share.parked, *share.taken]
    assert not [s for s in streams if s.partition("/")[0] == gone], streams
    assert _parked(share) == {kept: [0, 1, 2]} and share.parked_bytes == 300
    assert share.counters.get("frames.parked_dropped.evicted") == 3
    assert not share.accept(gone, gone, 3, _ns(3), _sized(gone, 3, 100))  # back: parked afresh
    share._on_alive(bus, KEYS.alive("analyzer", "a"), False)
    assert sorted((t.key, int.from_bytes(t.payload[:4], "big")) for t in taken) == sorted(
        [(KEYS.frame(gone), 3)] + [(KEYS.frame(kept), s) for s in range(3)]
    )


def test_a_drone_forgotten_tells_the_parked_inputs_it_held_that_no_other_instance_took() -> None:
    """A drone this instance owns and holds (another live instance's view does not name it yet) has
    its inputs parked here, to be processed here. Forgotten (evicted), those no other instance took
    (newer than what any finished and what any other's view says it took: what a handover would
    take) go to ``report``, for the service's record ``evicted``: nobody else tells them; the rest,
    and the parked inputs of a drone another instance owns (which that one tells), are counted
    ``parked_dropped.evicted``. Until 2026-12-24 all were counted only: a lossless replay waited
    ``idle_timeout_s`` for the records of the held ones and failed."""
    share, _, _ = _share("b", ["a"])
    held, other = _drone_of("b", "a"), _drone_of("a", "b")
    for seq in range(4):
        assert not share.accept(held, held, seq, _ns(seq), _item(held, seq))
        assert not share.accept(other, other, seq, _ns(seq), _item(other, seq))
    assert share.counters.get("frames.held") == 4 and share.counters.get("frames.not_mine") == 4
    share.finished(held, 0, _ns(0), "a")  # a, not knowing b, takes b's drone: it finished 0, took 1
    share._on_view(_view("a", ["a"], {held: 1}))
    told: list[tuple[str, int, int, int]] = []

    def report(stream: str, seq: int, stamp_ns: int, item: Delivery) -> None:
        told.append((stream, seq, stamp_ns, int.from_bytes(item.payload, "big")))

    share.forget(held, report)
    share.forget(other, report)
    assert told == [(held, 2, _ns(2), 2), (held, 3, _ns(3), 3)], told
    assert share.counters.get("frames.parked_dropped.evicted") == 2 + 4
    streams = [*share.drone_of_stream, *share.done, *share.recent, *share.mine_done, *share.parked, *share.taken]
    assert not streams and share.parked_bytes == 0, streams


def test_a_drone_forgotten_does_not_tell_a_held_input_another_instance_told_out_of_order() -> None:
    """As above, with a's record of 3 out of order (dropped as a took it, malformed): above the
    newest input finished in order (0), yet finished, so not told ``evicted`` again."""
    share, _, _ = _share("b", ["a"])
    held = _drone_of("b", "a")
    for seq in range(4):
        assert not share.accept(held, held, seq, _ns(seq), _item(held, seq))
    share.finished(held, 0, _ns(0), "a")
    share.finished(held, 3, _ns(3), "a", in_order=False)
    told: list[int] = []
    share.forget(held, lambda stream, seq, stamp_ns, item: told.append(seq))
    assert told == [1, 2], told
    assert share.counters.get("frames.parked_dropped.evicted") == 2


# -- an input refused by the instance taking its stream (its full intake): nobody took it, whatever
# that instance took or finished after it. Until 2026-12-24 a handover's floor (the newest input
# any instance finished or took) covered it: the heir dropped its parked copy, or the copy sent again
# (done_elsewhere), no record came, and the lossless replay waited for it and failed


def _of(taken: list[Delivery]) -> list[int]:
    return [int.from_bytes(t.payload, "big") for t in taken]


def test_the_heir_takes_a_parked_input_its_old_owner_refused_below_the_newest_it_finished() -> None:
    share, taken, bus = _share("b", ["a"])
    drone = _drone_of("a", "b")
    share._on_view(_view("a", ["a", "b"]))
    for seq in range(5):
        assert not share.accept(drone, drone, seq, _ns(seq), _item(drone, seq))
    share.refused(drone, 1, _ns(1), "a")  # a's intake refused 1 and took 2 (a smaller frame) ...
    share.refused(drone, 3, _ns(3), "a")  # ... and 3, which it took again once sent again
    for seq in (0, 2, 3):
        share.finished(drone, seq, _ns(seq), "a")
    share._on_alive(bus, KEYS.alive("analyzer", "a"), False)  # the floor: 3
    assert _of(taken) == [1, 4]
    assert share.accept(drone, drone, 1, _ns(1), taken[0])
    assert not share.accept(drone, drone, 1, _ns(1), _item(drone, 1))  # a copy sent again: taken already
    assert share.accept(drone, drone, 4, _ns(4), taken[1])
    # (this instance holds 1: the copy is one of its own, not done elsewhere)
    assert share.counters.get("frames.copies") == 1 and not share.counters.get("frames.done_elsewhere")


def test_an_input_its_old_owner_refused_that_comes_again_after_the_handover_is_taken_once() -> None:
    """The heir never parked it (its own intake refused it too, as an instance not taking the drone:
    nothing to the floor): the copy the replay sends again, at or below the floor, is taken."""
    share, taken, bus = _share("b", ["a"])
    drone = _drone_of("a", "b")
    share._on_view(_view("a", ["a", "b"]))
    for seq in (0, 2):
        assert not share.accept(drone, drone, seq, _ns(seq), _item(drone, seq))
    share.refused(drone, 1, _ns(1), "b")
    share.refused(drone, 1, _ns(1), "a")
    share.finished(drone, 0, _ns(0), "a")
    share.finished(drone, 2, _ns(2), "a")
    share._on_alive(bus, KEYS.alive("analyzer", "a"), False)
    assert taken == []
    assert share.accept(drone, drone, 1, _ns(1), _item(drone, 1))
    assert not share.accept(drone, drone, 1, _ns(1), _item(drone, 1))  # sent again twice: once is enough
    assert share.accept(drone, drone, 3, _ns(3), _item(drone, 3))


def test_a_newcomer_takes_what_the_old_owner_refused_below_what_its_view_says_it_took() -> None:
    """b wins the drone from a; a refused 1 (before it knew b) and took 2: its view says 2, and 1
    is handed over with 3."""
    share, taken, _ = _share("b", ["a"])
    drone = _drone_of("b", "a")
    for seq in range(4):
        assert not share.accept(drone, drone, seq, _ns(seq), _item(drone, seq))
    share.refused(drone, 1, _ns(1), "a")  # a holds it for b's sake: the one b takes it over from
    share._on_view(_view("a", ["a", "b"], {drone: 2}))
    assert _of(taken) == [1, 3]
    assert not share.accept(drone, drone, 2, _ns(2), _item(drone, 2))  # a took 2
    assert all(share.accept(drone, drone, s, _ns(s), t) for s, t in zip((1, 3), taken, strict=True))


def test_an_owner_takes_its_own_refused_input_parked_while_a_newcomers_view_had_not_named_it() -> None:
    """a keeps its drone when c joins, but holds it until c's view names a; the copy of an input it
    refused, sent again meanwhile, is parked, and the floor when a goes on is above it (a finished
    2; c's view says it took up to 3)."""
    share, taken, bus = _share("a", ["b"])
    drone = next(f"d{i}" for i in range(1000) if owner(f"d{i}", ["a", "b", "c"]) == "a")
    share._on_view(_view("b", ["a", "b"]))
    assert share.accept(drone, drone, 0, _ns(0), _item(drone, 0))
    share.refused(drone, 1, _ns(1), "a")  # its own intake, while it takes the drone
    assert share.accept(drone, drone, 2, _ns(2), _item(drone, 2))
    share.finished(drone, 0, _ns(0), "a")
    share.finished(drone, 2, _ns(2), "a")
    share._on_alive(bus, KEYS.alive("analyzer", "c"), True)
    assert not share.accept(drone, drone, 1, _ns(1), _item(drone, 1))  # held
    share._on_view(_view("b", ["a", "b", "c"]))
    share._on_view(_view("c", ["a", "b", "c"], {drone: 3}))
    assert _of(taken) == [1] and share.accept(drone, drone, 1, _ns(1), taken[0])
    assert share.counters.get("frames.duplicates") == 0


def test_a_refusal_by_an_instance_not_taking_the_input_does_not_hand_it_over_twice() -> None:
    """Every instance gets every input, and a busy one refuses those of drones it does not own,
    which their owner takes: such a refusal (c's, or b's own while a owned the drone) says nothing of
    the owner, and a refusal that comes after the input was finished (a copy sent again) nothing."""
    share, taken, bus = _share("b", ["a", "c"])
    drone = next(f"d{i}" for i in range(1000) if owner(f"d{i}", ["a", "b", "c"]) == "a"
                 and owner(f"d{i}", ["b", "c"]) == "b")  # fmt: skip
    share._on_view(_view("a", ["a", "b", "c"]))
    share._on_view(_view("c", ["a", "b", "c"]))
    for seq in range(4):
        assert not share.accept(drone, drone, seq, _ns(seq), _item(drone, seq))
    share.refused(drone, 1, _ns(1), "c")
    share.refused(drone, 2, _ns(2), "b")
    share.finished(drone, 0, _ns(0), "a")
    share.finished(drone, 3, _ns(3), "a")
    share.refused(drone, 0, _ns(0), "a")  # a copy of 0 sent again, refused: 0 is done
    share._on_view(_view("a", ["a", "b", "c"], {drone: 3}))  # a took 1 and 2 (and finishes them)
    share._on_alive(bus, KEYS.alive("analyzer", "a"), False)
    assert taken == []
    assert not any(share.accept(drone, drone, s, _ns(s), _item(drone, s)) for s in range(3))
    assert share.counters.get("frames.done_elsewhere") == 3


def test_the_analyzer_and_the_projector_tell_their_share_of_a_refused_input_not_of_a_room_notice() -> None:
    from common.messages import REFUSED, ROOM, Progress
    from services.analyzer.service import Analyzer
    from services.analyzer.settings import AnalyzerSettings
    from services.projector.service import Projector
    from services.projector.settings import ProjectorSettings

    services: list[tuple[Any, str, str]] = [
        (Analyzer(AnalyzerSettings()), "analyzer", ""), (Projector(ProjectorSettings()), "projector", "crowd")
    ]  # fmt: skip
    for service, stage, label in services:
        share, _, _ = _share("b", ["a"])
        service.share = share
        drone = _drone_of("a", "b")
        stream = f"{drone}/{label}" if label else drone
        for status, seq in ((REFUSED, 1), (ROOM, 2)):
            p = Progress(drone=drone, seq=seq, stamp_ns=_ns(seq), stage=stage, label=label, status=status,
                         instance="a", arrive_ns=1, done_ns=2)  # fmt: skip
            service._on_progress(Delivery(KEYS.progress(drone, stage), encode(p), 0))
        assert list(share.unclaimed[stream]) == [(_ns(1), 1)], (stage, share.unclaimed)


def test_an_input_parked_twice_is_handed_over_once() -> None:
    """The lossless replay sends a refused frame again to every instance: the heir has it parked
    twice. Until 2026-12-24 a handover below it handed both copies over, and the heir analyzed it twice
    (the first one taken ends the handover: the second was taken as a new input)."""
    share, taken, bus = _share("b", ["a"])
    drone = _drone_of("a", "b")
    share._on_view(_view("a", ["a", "b"]))
    for seq in (0, 1, 2, 1):
        assert not share.accept(drone, drone, seq, _ns(seq), _item(drone, seq))
    share.refused(drone, 1, _ns(1), "a")
    share.finished(drone, 0, _ns(0), "a")
    share._on_alive(bus, KEYS.alive("analyzer", "a"), False)
    assert _of(taken) == [1, 2] and share.counters.get("frames.handed_over") == 2
    assert all(share.accept(drone, drone, s, _ns(s), t) for s, t in zip((1, 2), taken, strict=True))


def test_a_newcomer_takes_what_the_old_owner_took_below_its_floor_once_that_goes_without_finishing_it() -> None:
    """b wins the drone from a in a join; a's view says it took up to 2, so b hands over 3 and keeps
    0-2 for a (``owed``). a finishes 0 and refuses 1 (its copy sent again is b's, as unclaimed); then
    a is killed, its token goes without a record of 2: b takes 2 from what it parked. Until
    2026-12-24 b dropped 0-2 at the handover, and 2 was lost."""
    share, taken, bus = _share("b", ["a"])
    drone = _drone_of("b", "a")
    for seq in range(4):
        assert not share.accept(drone, drone, seq, _ns(seq), _item(drone, seq))
    share._on_view(_view("a", ["a", "b"], {drone: 2}))
    assert _of(taken) == [3] and share.accept(drone, drone, 3, _ns(3), taken[0])
    assert sorted(p[1] for p in share.owed[drone]) == [0, 1, 2]
    share.finished(drone, 0, _ns(0), "a")
    share.refused(drone, 1, _ns(1), "a")
    assert sorted(p[1] for p in share.owed[drone]) == [2]
    share._on_alive(bus, KEYS.alive("analyzer", "a"), False)
    assert _of(taken) == [3, 2] and share.accept(drone, drone, 2, _ns(2), taken[1])
    assert share.accept(drone, drone, 1, _ns(1), _item(drone, 1))  # the refused one's copy, sent again
    assert share.counters.get("frames.taken_owed") == 1 and not share.owed


def test_what_an_old_owner_took_is_not_taken_while_another_that_may_have_taken_it_lives() -> None:
    """c wins the drone in a join with a and b live, both of whose views say they took up to 1 (a
    rolling handover): when a goes, 0 and 1 stay owed to b; when b goes too, c takes them."""
    share, taken, bus = _share("c", ["a", "b"])
    drone = next(f"d{i}" for i in range(1000) if owner(f"d{i}", ["a", "b", "c"]) == "c")
    for seq in range(2):
        assert not share.accept(drone, drone, seq, _ns(seq), _item(drone, seq))
    share._on_view(_view("a", ["a", "b", "c"], {drone: 1}))
    share._on_view(_view("b", ["a", "b", "c"], {drone: 1}))
    assert taken == [] and len(share.owed[drone]) == 2
    share._on_alive(bus, KEYS.alive("analyzer", "a"), False)
    assert taken == [] and len(share.owed[drone]) == 2
    share._on_alive(bus, KEYS.alive("analyzer", "b"), False)
    assert _of(taken) == [0, 1] and share.counters.get("frames.taken_owed") == 2


def test_what_is_owed_to_an_old_owner_is_bounded_by_the_parked_bytes_budget_and_leaves_nothing_counted() -> None:
    """The inputs kept for an old owner (``owed``) leave the parked bytes; they have a budget of
    their own, ``max_bytes``: past it one is not kept (``owed_dropped.budget``), and the bytes
    counted go back to 0 as each is finished, taken or forgotten."""
    share, taken, bus = _share("b", ["a"], max_bytes=1000)
    drone = _drone_of("b", "a")
    for seq in range(4):
        assert not share.accept(drone, drone, seq, _ns(seq), _sized(drone, seq, 300))
    share._on_view(_view("a", ["a", "b"], {drone: 3}))  # a took all four: 900 of their 1,200 bytes kept
    assert sorted(p[1] for p in share.owed[drone]) == [0, 1, 2] and share.owed_bytes == 900
    assert share.counters.get("frames.owed_dropped.budget") == 1 and share.parked_bytes == 0
    share.finished(drone, 0, _ns(0), "a")
    assert share.owed_bytes == 600 and share.stats()["owed_bytes"] == 600
    share._on_alive(bus, KEYS.alive("analyzer", "a"), False)
    assert [int.from_bytes(t.payload[:4], "big") for t in taken] == [1, 2] and share.owed_bytes == 0
    assert not share.owed


def test_a_drone_forgotten_drops_what_was_owed_of_it() -> None:
    share, taken, _ = _share("b", ["a"], max_bytes=1000)
    drone = _drone_of("b", "a")
    for seq in range(2):
        assert not share.accept(drone, drone, seq, _ns(seq), _sized(drone, seq, 300))
    share._on_view(_view("a", ["a", "b"], {drone: 1}))
    assert share.owed_bytes == 600
    share.forget(drone)
    assert share.owed_bytes == 0 and not share.owed and taken == []


@pytest.mark.parametrize("view_first", [False, True])
def test_an_input_the_old_owner_refused_then_took_again_is_not_taken_by_the_newcomer_too(view_first: bool) -> None:
    """a refused 1 (its full intake), then took the copy sent again, and has not finished it when
    b wins the drone: a's view names 1 taken again, so b does not take it as unclaimed (nobody's),
    whichever of the view and a's refusal it sees first; it keeps it for a (owed). Until 2026-12-24
    b took it too: processed twice, counted ``duplicates``."""
    share, taken, _ = _share("b", ["a"])
    drone = _drone_of("b", "a")
    for seq in range(4):
        assert not share.accept(drone, drone, seq, _ns(seq), _item(drone, seq))
    view = _view("a", ["a", "b"], {drone: 2}, retaken={drone: [1]})
    if view_first:
        share._on_view(view)
        share.refused(drone, 1, _ns(1), "a")  # (a's record of the refusal, older than its view)
    else:
        share.refused(drone, 1, _ns(1), "a")
        share._on_view(view)
    assert _of(taken) == [3]
    assert not share.accept(drone, drone, 1, _ns(1), _item(drone, 1))  # a copy sent again: a's
    assert sorted(p[1] for p in share.owed[drone]) == [0, 1, 2]


def test_a_view_names_the_inputs_taken_again_until_they_are_finished() -> None:
    share, _, bus = _share("a", [])
    views: list[ShareView] = []
    share._publish = views.append
    drone = _drone_of("b", "a")
    assert share.accept(drone, drone, 0, _ns(0), _item(drone, 0))
    share.refused(drone, 1, _ns(1), "a")  # its own intake refused 1
    assert share.accept(drone, drone, 1, _ns(1), _item(drone, 1))  # the copy sent again: taken
    share._on_alive(bus, KEYS.alive("analyzer", "b"), True)
    assert list(zip(views[-1].retaken_streams, views[-1].retaken, views[-1].retaken_ns, strict=True)) == [
        (drone, 1, _ns(1))
    ]
    share.finished(drone, 1, _ns(1), "a")
    share._on_alive(bus, KEYS.alive("analyzer", "c"), True)
    assert views[-1].retaken == () and views[-1].retaken_streams == ()


def test_what_was_owed_to_an_instance_that_goes_while_this_one_holds_the_stream_is_handed_over_later() -> None:
    """b won the drone from a (owed 0-2 to it); c joins, and b holds the drone until c's view names
    it; a goes meanwhile: 0-2 are parked as nobody's, and handed over once c's view names b."""
    share, taken, bus = _share("b", ["a"])
    drone = next(f"d{i}" for i in range(1000) if owner(f"d{i}", ["a", "b"]) == owner(f"d{i}", ["a", "b", "c"]) == "b")
    for seq in range(3):
        assert not share.accept(drone, drone, seq, _ns(seq), _item(drone, seq))
    share._on_view(_view("a", ["a", "b"], {drone: 2}))
    assert taken == [] and len(share.owed[drone]) == 3
    share._on_alive(bus, KEYS.alive("analyzer", "c"), True)
    share._on_alive(bus, KEYS.alive("analyzer", "a"), False)
    assert taken == [] and _parked(share) == {drone: [0, 1, 2]} and share.counters.get("frames.taken_owed") == 3
    share._on_view(_view("c", ["b", "c"]))
    assert _of(taken) == [0, 1, 2] and all(
        share.accept(drone, drone, s, _ns(s), t) for s, t in zip(range(3), taken, strict=True)
    )


def test_what_was_owed_of_a_drone_that_moved_on_is_dropped_and_counted() -> None:
    share, taken, bus = _share("b", ["a"])
    drone = next(
        f"d{i}" for i in range(1000) if owner(f"d{i}", ["a", "b"]) == "b" and owner(f"d{i}", ["a", "b", "c"]) == "c"
    )
    for seq in range(2):
        assert not share.accept(drone, drone, seq, _ns(seq), _item(drone, seq))
    share._on_view(_view("a", ["a", "b"], {drone: 1}))
    share._on_alive(bus, KEYS.alive("analyzer", "c"), True)  # c wins it from b
    share._on_alive(bus, KEYS.alive("analyzer", "a"), False)
    assert taken == [] and not share.owed and share.counters.get("frames.owed_dropped.not_mine") == 2
