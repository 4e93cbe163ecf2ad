"""Sharing drones among the live instances of a service (analyzers, projectors), without
duplicating work and without losing the inputs of a drone that changes hands.

Every instance subscribes to every drone. Each takes the drones that rendezvous hashing over the
live instances (their liveliness tokens) gives it (:mod:`services.analyzer.assign`); it parks the
newest inputs of the other drones in a short buffer per stream. Every instance follows the
stage's Progress records, so it knows the newest input of each stream some instance has finished.

- **Leave**: when an instance's token goes, the drones it held move; the new owner takes the parked
  inputs newer than the newest one any instance finished, so none is lost while the buffer holds
  them.
- **Join**: an instance publishes what it sees (a :class:`~common.messages.ShareView`: the live
  instances, and the newest input of each stream it took) whenever that changes. An instance works
  only while every other live instance's latest view names it: until then another one may not know
  it yet and still take its drones. Once they all do, none of them takes those drones again (the
  winner outranks every instance it sees), and the winner starts after the newest input any of them
  took, also in a stream it has not seen an input of yet (the views naming it may come first: the
  lossless replay sends its frames again as its token comes up; until 2026-12-24 such a stream got
  no floor, and the newcomer processed again an input the old owner took). So a join moves the
  drones at the cost of one round trip, processing nothing twice. (Instances that start within one
  round trip of each other, before either's liveliness query sees the other, can still both take an
  input; whoever sees the other's record counts it as ``duplicates``.) The instance that gave the
  drones up still finishes what it took; one that stops first with some of it unfinished (a
  projector's heatmaps waiting for telemetry) tells each ``refused`` (lossless: the winner takes it
  as unclaimed, below) or dropped (live: nothing sends it again), where it tells none of those of a
  drone it still owns (its heir's floor is below them: it takes them from its buffer). Until
  2026-12-24 it told none: the winner's floor covered them, nobody finished them, and the lossless
  replay waited ``idle_timeout_s`` for them and failed. One that is killed (or cancelled mid-batch)
  tells nothing: the winner keeps what it had parked below its floor that no instance finished
  (``owed``, with the instances that may have taken each), drops each as its record comes, and
  takes those left once the tokens of all that may have taken them are gone (``taken_owed``;
  ``max_bytes`` of them, as of what it parks).
  Until 2026-12-24 it dropped them at the handover, and they were lost.
- **Refused**: a lossless stage's full intake refuses an input (a Progress record ``refused``,
  :mod:`services.refused`), and the lossless replay sends it again later, so the instance taking a
  stream may take and finish inputs newer than one it refused (a smaller frame fitted in its
  ``queue_bytes``; the copy sent again found the queue full, the next frame did not). Where the
  record is of the instance taking the stream (its owner; to the owner, also the one it takes the
  stream over from, which may not know it yet; to this instance, its own while it takes the
  stream), nobody took that input: it is *unclaimed* until an instance finishes it or this one
  takes it, and a handover here hands it over, or takes its copy sent again, however far below the
  floor (the newest input finished or taken) it is. Until 2026-12-24 the floor covered it: the new
  owner dropped it (parked, or sent again: ``done_elsewhere``), no record came, and the lossless
  replay waited ``idle_timeout_s`` for it and failed. A refusal by another instance (each gets
  every input, and a busy one refuses those of drones it does not own, which their owner takes)
  says nothing of the owner: a handover skips those inputs as ever. An input its taker refused,
  then took (the copy sent again) and has not finished is named in its views (``retaken``), so
  that the instance taking the stream over does not take it as unclaimed too, whichever of the
  view and the refusal it sees first (it keeps it ``owed``, below). Until 2026-12-24 it did: the
  input was processed twice, counted ``duplicates``.

- **Out of order**: a stage finishes the inputs of a stream in their order (the analyzer a batch's
  frames, the projector a drone's heatmaps, which wait for the telemetry after them), except an
  input it drops as it takes it, ahead of those it took before: one that does not decode, or names
  another drone (or label) than its key (its record so that a lossless replay does not wait for it).
  Only an ``ok`` record raises the newest input any instance finished, the floor a handover starts
  after (:meth:`DroneShare.finished`'s ``in_order``): a record's status alone does not tell a drop
  as the input was taken from one in order (a projector's ``no_telemetry_after``), so no drop
  raises it; every record still keeps its input from being taken again (``recent``, which holds
  more than a stream parks: a handover skips what any instance finished above the floor as below
  it). Until 2026-12-24 every record raised it: a malformed heatmap told while the heatmaps before
  it waited for telemetry put the floor past them, and when its owner stopped, the heir dropped
  them as done elsewhere, no record came, and the lossless replay waited ``idle_timeout_s`` for
  them and failed. Left: an input told out of order by the old owner that the heir had not yet
  taken (so not parked, not handed over) when the token went, behind one the old owner had not
  finished (which ends the floor), is told again by the heir.

An input is placed in its stream by its capture time, then its number: ``(stamp_ns, seq)``
(:data:`Pos`), wherever "newer" or "the newest" is said here, in the views too. A drone's numbering
starts again from 0 when its source restarts mid-flight (``semmap run ingest`` or its video source
rebooted) while its stamps go on; by the number alone its new inputs were older than the first
numbering's, and a handover after the restart dropped them as done elsewhere until the new
numbers passed the old ones. Within one numbering stamps grow with the numbers, so the order is
the same as by number. A stream whose stamps go back (another flight replayed under the same
drone id, recorded earlier) is still taken as older at a handover.

An input is parked once: a copy that comes again (the lossless replay sends a refused frame
again to every instance, and every unfinished one when a service restarts) is not parked again;
until 2026-12-24 a handover below it handed both copies over, the first one taken ended the
handover, and the second was processed again.

- **Copies**: nor is an input taken twice by the instance that holds it. The lossless replay sends
  every unfinished frame again when a service's token comes up (a restart, a join), so the same
  input (its stream and ``(stamp_ns, seq)``) can come to an instance that took it and has not
  finished it (a projector's heatmap waiting for telemetry, an analyzer's frame in a batch), or
  that finished it after the copy arrived (the copy queued in its intake behind the first):
  :meth:`DroneShare.accept` drops such a copy, counted ``<name>.copies`` (``frames.copies``,
  ``heatmaps.copies``), and the first copy's record answers the replay. Sharing or not: the
  share is where a service takes its inputs. A copy that arrives after this instance finished the
  input (a flight replayed again with the same numbers; a frame sent again because a later stage
  refused its heatmap, which the analyzer computes again) is taken, as is one of an input this
  instance refused (the intake refused it before the share saw it: not held). Until 2026-12-24 the
  copy was taken too: a projector placed the heatmap twice (two Regions, two final records,
  counted ``duplicates`` by the replay), or told each of them ``refused`` at its stop; an analyzer
  analyzed the frame twice.

What is parked is bounded twice: the newest ``buffer`` inputs per stream (``parked_dropped``
counts what that pushes out), and ``max_bytes`` of payload over every stream together: past it the
input parked first, over every stream this instance does not own, goes
(``parked_dropped.budget``). Globally oldest rather than the oldest of the stream holding the most
bytes: a handover needs of each stream the inputs since the last one its old owner finished, about
the same span of time for every stream of one owner, and dropping the oldest keeps that span the
same for every stream, as long as the budget allows; dropping by stream size, a drone sending raw
frames (6 MB each at 1080p) would keep a fraction of the time a JPEG drone's 0.3-0.8 MB frames do,
and a stream that stopped its stale inputs while live ones lost theirs. The inputs of streams this
instance owns (held until the others' views name it) are never dropped for the budget: they are
to be processed, not a spare copy.

A stream is named by its drone, or ``<drone>/<more>`` (the projector's ``<drone>/<label>``):
:meth:`DroneShare.forget` drops every stream of a drone the service no longer keeps state for
(:class:`common.limits.NameLimit`, a drone idle for ``drone_idle_s``), so that it leaves nothing
behind, and starts afresh (a stream never seen) if it comes back. What it parked of a drone it owns
and holds (the others' views do not all name it yet) was this instance's to process, and those
inputs no other instance took go to the service first, for their records ``evicted``.
"""

from __future__ import annotations

import collections
import logging
import time
from collections.abc import Callable, Iterable
from typing import Any, NamedTuple

from common.bus import Bus, Delivery, Qos
from common.counters import Counters
from common.keys import KeyExprError
from common.limits import PARKED_BYTES
from common.messages import MAX_STREAMS, MessageError, ShareView, decode, peek_seq
from common.newest import NewestSet

from .analyzer.assign import Assignment, owner

__all__ = ["DroneShare"]

log = logging.getLogger(__name__)


Pos = tuple[int, int]  # an input's place in its stream: (stamp_ns, seq)
NONE: Pos = (-1, -1)  # before every input


class _Parked(NamedTuple):
    """An input parked for a handover, ``tick`` the order it was parked in over every stream."""

    pos: Pos
    item: Delivery
    tick: int


class _View(NamedTuple):
    """Another instance's latest ShareView: whom it sees, the newest input it took per stream, and
    the inputs it refused, then took again, and had not finished, per stream."""

    live: frozenset[str]
    taken: dict[str, Pos]
    retaken: dict[str, frozenset[Pos]]


MINE_KEPT = 4096  # at least this many of the inputs this instance finished are kept per stream
# views of instances not live (a token not seen yet, or gone before its view came) kept, the newest
UNSEEN_VIEWS = 16


class DroneShare:
    def __init__(self, service: str, me: str, *, enabled: bool, buffer: int, counters: Counters, name: str,
                 alive_delay_s: float = 0.0, max_bytes: int = PARKED_BYTES) -> None:  # fmt: skip
        self.service = service
        self.alive_delay_s = alive_delay_s
        self.enabled = enabled
        self.counters = counters
        self.name = name
        self.assignment = Assignment(me)
        self.done: dict[str, Pos] = {}  # newest finished input per stream (any instance)
        # recent finished inputs per stream (any instance): an input handed over that some instance
        # finished meanwhile is not processed twice
        self.recent: dict[str, collections.deque[Pos]] = collections.defaultdict(
            lambda: collections.deque(maxlen=4 * max(buffer, 1))
        )
        # the inputs this instance finished, per stream, the newest ``kept`` of them: as many as
        # ``recent`` holds at least (an input in ``recent`` that this instance finished is here), and
        # a few minutes of frames, so that another instance finishing one of them late is counted as
        # a duplicate. Bounded: a set of every input of a flight grew by about 170 bytes a frame,
        # 18 MB an hour of a 30 fps stream.
        kept = max(4 * max(buffer, 1), MINE_KEPT)
        self.mine_done: dict[str, NewestSet[Pos]] = collections.defaultdict(lambda: NewestSet(kept))
        # per stream: the inputs that the instance taking the stream refused (its full intake) and
        # that nobody finished or this instance took since, the newest ``kept``: nobody took them,
        # so a handover's floor does not cover them (:meth:`refused`)
        self._kept = kept
        self.unclaimed: dict[str, collections.OrderedDict[Pos, None]] = collections.defaultdict(collections.OrderedDict)
        # per stream: the inputs this instance took and has not finished; and of those it finished,
        # the newest ``kept``, with when it finished each (the monotonic clock, as a Delivery's arrive_mono_ns): a
        # copy that arrived before then came while this instance held the input (:meth:`_copy_of_held`)
        self.holding: dict[str, set[Pos]] = collections.defaultdict(set)
        # per stream: the inputs this instance took as unclaimed (refused by the one taking them) and
        # has not finished; its views name them, so that an instance taking the stream over does not
        # take them as unclaimed too (until 2026-12-24 it did: processed twice, counted ``duplicates``)
        self.retaken: dict[str, set[Pos]] = collections.defaultdict(set)
        self.held_until: dict[str, collections.OrderedDict[Pos, int]] = collections.defaultdict(collections.OrderedDict)
        # the newest ``buffer`` inputs per stream, ``max_bytes`` of payload over all of them: 16
        # frames of every drone not owned were bounded by the drones only (256 of them), 24 GiB of
        # raw 1080p frames
        self.buffer = max(buffer, 1)
        self.max_bytes = max_bytes
        self.parked: dict[str, collections.deque[_Parked]] = collections.defaultdict(collections.deque)
        self.parked_bytes = 0  # payload bytes parked, every stream
        # the stream of every parked input by tick, the first parked first
        self._parked_order: collections.OrderedDict[int, str] = collections.OrderedDict()
        self._tick = 0
        self._budget_logged = False
        self.handed: dict[str, set[Pos]] = collections.defaultdict(set)  # handed over, not yet accepted
        self.drone_of_stream: dict[str, str] = {}
        self._streams_of: dict[str, set[str]] = collections.defaultdict(set)  # every stream held, per drone
        # newest input of each stream this instance took, the stream taken last at the end
        self.taken: dict[str, Pos] = {}
        # the latest view of each other instance: every live one's, and those of the newest
        # UNSEEN_VIEWS that are not live (their instance names come from the views themselves: kept
        # until a token of that name went, a late view, or one of a name with no token, stayed)
        self.views: dict[str, _View] = {}
        # per stream that became this instance's: the newest input another one may have taken;
        # an input up to it that reaches the service afterwards is not processed again
        self.floor: dict[str, Pos] = {}
        # per stream that became this instance's: the inputs it had parked below the floor that no
        # instance finished, each with the live instances that may have taken it (their views'
        # newest taken is at or past it), the newest ``buffer``: if every one of those goes
        # without a record of it, nobody will finish it, and this instance takes it (:meth:`_take_owed`);
        # ``max_bytes`` of payload over every stream, as what is parked (past it: ``owed_dropped.budget``)
        self.owed: dict[str, collections.OrderedDict[Pos, tuple[Delivery, set[str]]]] = collections.defaultdict(
            collections.OrderedDict
        )
        self.owed_bytes = 0
        self._reinject: Callable[[Delivery], None] = lambda d: None
        self._publish: Callable[[ShareView], None] = lambda v: None
        self._held_logged = -1

    @property
    def me(self) -> str:
        return self.assignment.me

    async def attach(self, bus: Bus, reinject: Callable[[Delivery], None]) -> None:
        """Learn the live instances (a liveliness query, so the first inputs already go to the
        right one), follow their tokens and views, publish this one's; parked inputs taken over
        go to ``reinject``. Call before the service declares itself ready."""
        self._reinject = reinject
        if not self.enabled:
            return
        keys = bus.keys
        key = keys.share(self.service, self.me)

        def publish(view: ShareView) -> None:
            bus.put(key, view, Qos.CONTROL, history=1)

        self._publish = publish
        bus.listen(keys.shares_of(self.service), self._on_view, history=1)
        # the subscriber first, so a token that goes while the query runs is still seen going; its
        # changes are applied after the query's answer
        early: list[tuple[str, bool]] | None = []
        loop = bus.loop

        def on_change(key: str, alive: bool) -> None:
            if early is not None:
                early.append((key, alive))
            elif self.alive_delay_s > 0:  # rehearsing a slow network (tests)
                loop.call_later(self.alive_delay_s, self._on_alive, bus, key, alive)
            else:
                self._on_alive(bus, key, alive)

        bus.watch_alive(keys.alive_of(self.service), on_change)
        for k in await bus.alive_now(keys.alive_of(self.service)):
            self._on_alive(bus, k, True)
        changes, early = early or [], None
        for k, alive in changes:
            self._on_alive(bus, k, alive)
        self._publish_view()  # also when alone: a later instance's query may have missed this one

    def others_live(self) -> bool:
        return self.enabled and len(self.assignment.live) > 1

    def cleared(self) -> bool:
        """Whether every other live instance's latest view names this one."""
        return all(self._names_me(inst) for inst in self.assignment.live if inst != self.me)

    def _names_me(self, instance: str) -> bool:
        view = self.views.get(instance)
        return view is not None and self.me in view.live

    def _drone_of(self, stream: str) -> str:
        return self.drone_of_stream.get(stream) or stream.partition("/")[0]

    def _active(self, stream: str) -> bool:
        return self.assignment.mine(self._drone_of(stream)) and self.cleared()

    def _streams_to_hand(self) -> list[str]:
        """The streams a handover may concern: those this instance saw an input of, and those the
        live instances' views say they took (a stream it has not seen yet gets its floor too: the
        views naming it may come before its inputs; until 2026-12-24 such a stream had none, and an
        input the old owner took was processed again by the newcomer)."""
        named = [s for i, v in self.views.items() if i in self.assignment.live for s in v.taken]
        return list(dict.fromkeys([*self.drone_of_stream, *named]))

    def take_evicted(self, drone: str, stream: str, items: Iterable[Delivery],
                     report: Callable[[str, int, int, Delivery], None]) -> int:  # fmt: skip
        """Of ``items``, inputs of ``stream`` still queued for ``drone`` as it is evicted, hand those
        this instance takes to ``report(stream, seq, stamp_ns, item)`` (for the service's record
        ``evicted``), as :meth:`accept` decides when an input is taken: another's, or this one's
        held, are parked (told or counted by :meth:`forget`), one done elsewhere is dropped. The
        number of those whose seq and stamp cannot be read (the service counts them only)."""
        unread = 0
        for item in items:
            head = peek_seq(item.payload)
            if head is None:
                unread += 1
            elif self.accept(drone, stream, head[0], head[1], item):
                report(stream, head[0], head[1], item)
        return unread

    def accept(self, drone: str, stream: str, seq: int, stamp_ns: int, item: Delivery) -> bool:
        """Whether this instance processes ``item`` (input ``seq`` stamped ``stamp_ns``) now;
        otherwise it is parked (not ours, or not yet: another live instance may not know this one
        yet), or dropped: done elsewhere, or a copy of an input this instance holds
        (``<name>.copies``: see "Copies" in the module's docstring)."""
        self.drone_of_stream[stream] = drone
        self._streams_of[drone].add(stream)
        pos = (stamp_ns, seq)
        if self._copy_of_held(stream, pos, item.arrive_mono_ns):
            self.handed.get(stream, set()).discard(pos)  # (a parked copy handed over: nothing to wait for)
            self.counters.inc(f"{self.name}.copies")
            return False
        if not self._accept(stream, drone, pos, item):
            return False
        self.holding[stream].add(pos)
        return True

    def _copy_of_held(self, stream: str, pos: Pos, arrive_mono_ns: int) -> bool:
        """Whether an input ``pos`` of ``stream`` that arrived at ``arrive_mono_ns`` (the monotonic
        clock's) is a copy of one this instance holds: took and has not finished, or finished after
        that copy arrived (until 2026-12-24 compared on the wall clock, which a step back between the
        copy's arrival and the finish reordered: the copy was taken)."""
        if pos in self.holding.get(stream, ()):
            return True
        held = self.held_until.get(stream)
        finished_ns = held.get(pos) if held is not None else None
        return finished_ns is not None and arrive_mono_ns <= finished_ns

    def _accept(self, stream: str, drone: str, pos: Pos, item: Delivery) -> bool:
        """:meth:`accept` of an input that is not a copy of one this instance holds."""
        if not self.enabled:
            return True
        if pos in self.handed.get(stream, ()):
            self.handed[stream].discard(pos)
            if pos in self.recent[stream]:  # finished by its old owner while the handover was queued
                self.counters.inc(f"{self.name}.done_elsewhere")
                return False
        if self._active(stream):
            floor = self.floor.get(stream)
            unclaimed = self.unclaimed.get(stream)
            if unclaimed is not None and pos in unclaimed:  # refused by the one taking it: nobody took it
                del unclaimed[pos]  # taken now: a copy that comes again is this instance's
                self.retaken[stream].add(pos)  # (its views say so, until it is finished)
            elif floor is not None and (
                pos <= floor or (pos in self.recent[stream] and pos not in self.mine_done[stream])
            ):
                self.counters.inc(f"{self.name}.done_elsewhere")  # taken or finished by another
                return False
            if floor is not None and pos > floor:
                del self.floor[stream]  # inputs come in order: the handover is behind
            self.taken[stream] = max(pos, self.taken.pop(stream, NONE))  # (re)inserted last
            return True
        self._park(stream, pos, item)
        if not self.assignment.mine(drone):
            self.counters.inc(f"{self.name}.not_mine")
            return False
        self.counters.inc(f"{self.name}.held")
        if self._held_logged != self.assignment.generation:  # once per change of the live set
            self._held_logged = self.assignment.generation
            waiting = sorted(i for i in self.assignment.live if i != self.me and not self._names_me(i))
            log.info("%s: holding %s until the views of %s name this instance", self.me, stream, ", ".join(waiting))
        return False

    def _park(self, stream: str, pos: Pos, item: Delivery) -> None:
        parked = self.parked[stream]
        if any(p.pos == pos for p in parked):  # a copy sent again (refused, a service restarted): one is enough
            return
        if len(parked) >= self.buffer:
            self._unpark_oldest(stream)
            self.counters.inc(f"{self.name}.parked_dropped")  # the oldest goes: a handover will miss it
        self._tick += 1
        parked.append(_Parked(pos, item, self._tick))
        self._parked_order[self._tick] = stream
        self.parked_bytes += len(item.payload)
        if self.parked_bytes > self.max_bytes:
            self._trim()

    def _trim(self) -> None:
        """Drop the inputs parked first of the streams this instance does not own until the parked
        bytes are within ``max_bytes`` (or only its own streams' are left)."""
        excess = self.parked_bytes - self.max_bytes
        owned: dict[str, bool] = {}
        victims: dict[str, int] = collections.defaultdict(int)  # per stream: its oldest inputs to drop
        for stream in self._parked_order.values():
            if excess <= 0:
                break
            if stream not in owned:
                owned[stream] = self.assignment.mine(self.drone_of_stream.get(stream, ""))
            if owned[stream]:  # held: to be processed once the others' views name this instance
                continue
            excess -= len(self.parked[stream][victims[stream]].item.payload)
            victims[stream] += 1
        for stream, n in victims.items():
            for _ in range(n):
                self._unpark_oldest(stream)
            self.counters.inc(f"{self.name}.parked_dropped.budget", n)
        if victims and not self._budget_logged:
            self._budget_logged = True
            log.warning("%s: inputs parked for a handover past %d bytes: the oldest go (%s.parked_dropped.budget)",
                        self.me, self.max_bytes, self.name)  # fmt: skip

    def _unpark_oldest(self, stream: str) -> None:
        oldest = self.parked[stream].popleft()
        del self._parked_order[oldest.tick]
        self.parked_bytes -= len(oldest.item.payload)

    def _unpark_all(self, stream: str) -> list[_Parked]:
        parked = self.parked.pop(stream, collections.deque())
        for p in parked:
            del self._parked_order[p.tick]
            self.parked_bytes -= len(p.item.payload)
        return list(parked)

    def finished(self, stream: str, seq: int, stamp_ns: int, instance: str, *, in_order: bool = True) -> None:
        """A Progress record: ``instance`` finished input ``seq``, stamped ``stamp_ns``, of ``stream``.
        ``in_order``: whether that instance had finished every input of the stream it took before
        this one (the services pass whether the record is ``ok``: see "Out of order" in the module's
        docstring); only such a record raises the newest finished, a handover's floor. Any record
        makes the input one that a handover does not take again (``recent``)."""
        pos = (stamp_ns, seq)
        self._streams_of[stream.partition("/")[0]].add(stream)
        if instance == self.me:
            self.mine_done[stream].add(pos)
            if pos in self.holding.get(stream, ()):
                self.holding[stream].discard(pos)
                held = self.held_until[stream]
                held.pop(pos, None)  # (re)inserted last: the newest
                held[pos] = time.monotonic_ns()
                if len(held) > self._kept:
                    held.popitem(last=False)
        elif pos in self.mine_done.get(stream, ()):
            self.counters.inc(f"{self.name}.duplicates")
        if in_order and pos > self.done.get(stream, NONE):
            self.done[stream] = pos
        self.recent[stream].append(pos)
        if (unclaimed := self.unclaimed.get(stream)) is not None:
            unclaimed.pop(pos, None)
        if (retaken := self.retaken.get(stream)) is not None:
            retaken.discard(pos)
        self._unowe(stream, pos)

    def refused(self, stream: str, seq: int, stamp_ns: int, instance: str) -> None:
        """A Progress record ``refused``: ``instance``'s full intake refused input ``seq``, stamped
        ``stamp_ns``, of ``stream``. Where ``instance`` is the one taking the stream (this one while
        it processes the stream; another: the stream's owner, or, where this one owns it, the one
        that would own it without this one: the instance it takes the stream over from), nobody took
        that input, and a handover's floor does not cover it (:meth:`accept`, :meth:`_changing`)
        until an instance finishes it or this one takes it. A refusal by another instance is
        nothing to the stream's owner, which takes the input: a handover skips it as ever."""
        if not self.enabled:
            return
        pos = (stamp_ns, seq)
        drone = self.drone_of_stream.get(stream) or stream.partition("/")[0]
        self._streams_of[drone].add(stream)
        if pos in self.recent.get(stream, ()):  # a copy of an input finished (sent again meanwhile)
            return
        if any(pos in v.retaken.get(stream, ()) for v in self.views.values()):
            return  # a refusal older than the view of an instance that took the input again since
        owed = self.owed.get(stream)
        if owed is not None and pos in owed and instance in owed[pos][1]:
            self._unowe(stream, pos)  # its taker refused it: the copy sent again is taken as unclaimed
        if not self._taking(instance, drone):
            return
        unclaimed = self.unclaimed[stream]
        unclaimed[pos] = None
        unclaimed.move_to_end(pos)
        if len(unclaimed) > self._kept:
            unclaimed.popitem(last=False)

    def _taking(self, instance: str, drone: str) -> bool:
        """Whether ``instance`` is, as far as this one sees, the one taking the inputs of ``drone``."""
        if instance == self.me:
            return self.assignment.mine(drone) and self.cleared()
        first = self.assignment.owner(drone)
        if instance == first:
            return True
        # this one owns it, and may not be taking it yet: the one it takes the drone over from
        return first == self.me and instance == owner(drone, self.assignment.live - {self.me})

    def forget(self, drone: str, report: Callable[[str, int, int, Delivery], None] | None = None) -> None:
        """Drop every stream of ``drone``: what any instance finished of it, what this one took,
        and what it parked. Of a drone this instance owns and holds (the others' views do not all
        name it yet), the parked inputs no other instance took (those a handover would take:
        :meth:`_untaken`) are this one's to process, and nobody else tells them: each goes to
        ``report(stream, seq, stamp_ns, item)`` first, for the service's record ``evicted``. The
        rest, and every parked input without ``report``, are counted ``<name>.parked_dropped.evicted``
        (those of a drone another instance owns: that one tells them). Until 2026-12-24 the held
        ones were counted only, without the record a lossless replay waits for."""
        mine = self.assignment.mine(drone)
        for stream in sorted(self._streams_of.get(drone, ())):
            dropped = len(self.parked.get(stream, ()))
            if report is not None and mine:
                recent = self.recent.get(stream, ())
                # (finished: a record out of order, above the newest in order, is no less finished)
                for p in [p for p in self._untaken(stream) if p.pos not in recent]:
                    dropped -= 1
                    report(stream, p.pos[1], p.pos[0], p.item)
            self._unpark_all(stream)
            if dropped:
                self.counters.inc(f"{self.name}.parked_dropped.evicted", dropped)
        for stream in self._streams_of.pop(drone, set()):
            self.done.pop(stream, None)
            self.recent.pop(stream, None)
            self.mine_done.pop(stream, None)
            self.unclaimed.pop(stream, None)
            self.holding.pop(stream, None)
            self.held_until.pop(stream, None)
            self.retaken.pop(stream, None)
            for pos in list(self.owed.get(stream, ())):
                self._unowe(stream, pos)
            self.handed.pop(stream, None)
            self.drone_of_stream.pop(stream, None)
            self.taken.pop(stream, None)
            self.floor.pop(stream, None)

    def _position_of(self, stream: str, seq: int) -> Pos:
        """The place of input ``seq`` of ``stream`` named by a view without stamps (an instance of an
        older release): its stamp where this instance has seen that input finished or parked, else
        none (``(0, seq)``: before every stamped input, so the view holds back nothing; at worst an
        input it took and had not finished is processed again, counted ``duplicates``, rather than
        none of its drones' inputs being processed while it lives, as when such views were refused)."""
        seen = [p for p in self.recent.get(stream, ()) if p[1] == seq]
        seen += [p.pos for p in self.parked.get(stream, ()) if p.pos[1] == seq]
        return max(seen) if seen else (0, seq)

    def _taken_elsewhere(self, stream: str) -> Pos:
        """The newest input of ``stream`` that any instance finished, or any other live one took."""
        others = [v.taken.get(stream, NONE) for i, v in self.views.items() if i in self.assignment.live]
        return max([self.done.get(stream, NONE), *others])

    def _untaken(self, stream: str) -> list[_Parked]:
        """The inputs parked of ``stream`` (all of them go) that no other instance took: newer than
        :meth:`_taken_elsewhere`, or refused by the one taking it (nobody took it)."""
        return self._split(stream)[0]

    def _split(self, stream: str) -> tuple[list[_Parked], list[_Parked]]:
        """The inputs parked of ``stream`` (all of them go): those :meth:`_untaken` names, and of
        the rest those that no instance finished (another live one took them, and may not finish them)."""
        last = self._taken_elsewhere(stream)
        unclaimed = self.unclaimed.get(stream, collections.OrderedDict())
        done, recent = self.done.get(stream, NONE), self.recent.get(stream, ())
        untaken, unfinished = [], []
        for p in self._unpark_all(stream):
            if p.pos > last or p.pos in unclaimed:
                untaken.append(p)
            elif p.pos > done and p.pos not in recent:
                unfinished.append(p)
        return untaken, unfinished

    def _owe(self, stream: str, unfinished: list[_Parked]) -> None:
        """Keep ``unfinished`` (:meth:`_split`) with the live instances that may have taken each."""
        live = self.assignment.live
        for p in unfinished:
            takers = {
                i for i, v in self.views.items() if i in live and i != self.me and v.taken.get(stream, NONE) >= p.pos
            }
            if not takers:
                continue
            self._unowe(stream, p.pos)
            if self.owed_bytes + len(p.item.payload) > self.max_bytes:
                self.counters.inc(f"{self.name}.owed_dropped.budget")
                continue
            self.owed[stream][p.pos] = (p.item, takers)
            self.owed_bytes += len(p.item.payload)
        while len(self.owed.get(stream, ())) > self.buffer:
            self._unowe(stream, next(iter(self.owed[stream])))

    def _unowe(self, stream: str, pos: Pos) -> None:
        """Drop input ``pos`` of ``stream`` from :attr:`owed` (and its bytes from :attr:`owed_bytes`)."""
        owed = self.owed.get(stream)
        if owed is None:
            return
        got = owed.pop(pos, None)
        if not owed:
            del self.owed[stream]
        if got is not None:
            self.owed_bytes -= len(got[0].payload)

    def _take_owed(self, gone: str) -> None:
        """Instance ``gone``'s token went: of the inputs owed to this one (:attr:`owed`), those that
        no live instance may have taken any more are nobody's: this one takes each (unclaimed, so
        below its floor too) where the stream is still its own, counted ``<name>.taken_owed`` (held,
        where the others' views do not all name it yet: parked, for the handover then; another's
        now: dropped, counted ``<name>.owed_dropped.not_mine``). Until
        2026-12-24 they were dropped at the handover: an instance killed after giving its drones up
        in a join left its unfinished inputs to nobody, and the lossless replay waited
        ``idle_timeout_s`` for them and failed."""
        for stream, owed in list(self.owed.items()):
            free: list[tuple[Pos, Delivery]] = []
            for pos, (item, takers) in list(owed.items()):
                takers.discard(gone)
                if not takers & self.assignment.live:
                    self._unowe(stream, pos)
                    free.append((pos, item))
            if not free:
                continue
            if not self.assignment.mine(self._drone_of(stream)):  # another's now: its owner's floor decides
                self.counters.inc(f"{self.name}.owed_dropped.not_mine", len(free))
                continue
            for pos, item in free:
                self.unclaimed[stream][pos] = None  # nobody took it: below the floor too
                if not self._active(stream):  # this one's, held until the others' views name it
                    self._park(stream, pos, item)
                    continue
                self.handed[stream].add(pos)
                self._reinject(item)
            self.counters.inc(f"{self.name}.taken_owed", len(free))
            log.info("%s: %s went without finishing %d inputs of %s it took: taken here", self.me, gone, len(free),
                     stream)  # fmt: skip

    def _changing(self, change: Callable[[], bool]) -> bool:
        """Apply ``change`` (true if what this instance sees changed); hand the parked inputs of
        the streams that became this instance's to the service. Whether it changed."""
        live, cleared = frozenset(self.assignment.live), self.cleared()
        if not change():
            return False
        for stream in self._streams_to_hand():
            if (cleared and owner(self._drone_of(stream), live) == self.me) or not self._active(stream):
                continue  # this instance's already, or not yet
            last = self.floor[stream] = self._taken_elsewhere(stream)
            self._streams_of[self._drone_of(stream)].add(stream)  # (forget drops its floor)
            if not self.parked.get(stream):
                continue
            untaken, unfinished = self._split(stream)
            self._owe(stream, unfinished)
            taken = [(p.pos, p.item) for p in untaken]
            for pos, item in taken:
                self.handed[stream].add(pos)
                self._reinject(item)
            self.counters.inc(f"{self.name}.handed_over", len(taken))
            log.info("%s: took over %s after seq %d stamped %d (%d buffered inputs)", self.me, stream, last[1],
                     last[0], len(taken))  # fmt: skip
        return True

    def _on_alive(self, bus: Bus, key: str, alive: bool) -> None:
        try:
            inst = bus.keys.parse(key).instance
        except KeyExprError:
            return

        def change() -> bool:
            generation = self.assignment.generation
            self.assignment.update(inst, alive)
            if not alive:
                self.views.pop(inst, None)
            return self.assignment.generation != generation

        if self._changing(change):
            self._publish_view()
        if not alive:
            self._take_owed(inst)

    def _on_view(self, item: Delivery) -> None:
        try:
            view = decode(item.payload, ShareView)
        except MessageError as err:
            self.counters.inc(f"{self.name}.views_dropped.{err.reason}")
            log.warning("share view on %s dropped: %s", item.key, err)
            return
        if view.instance == self.me:
            return

        def change() -> bool:
            # a view of an instance whose token is gone (or not yet seen) is kept: it counts once the
            # token is seen, and is dropped when the token goes
            if view.taken_ns or not view.streams:
                taken = {s: (t, q) for s, t, q in zip(view.streams, view.taken_ns, view.taken, strict=True)}
            else:  # an instance of before 2026-12-24 (seqs only): during a rolling upgrade
                taken = {s: self._position_of(s, q) for s, q in zip(view.streams, view.taken, strict=True)}
            retaken: dict[str, set[Pos]] = collections.defaultdict(set)
            for s, q, t in zip(view.retaken_streams, view.retaken, view.retaken_ns, strict=True):
                retaken[s].add((t, q))
            for s, poss in retaken.items():  # taken again by that instance: not nobody's any more
                if (unclaimed := self.unclaimed.get(s)) is not None:
                    for pos in poss:
                        unclaimed.pop(pos, None)
            self.views.pop(view.instance, None)  # (re)inserted last: the newest
            self.views[view.instance] = _View(
                frozenset(view.live), taken, {s: frozenset(poss) for s, poss in retaken.items()}
            )
            unseen = [i for i in self.views if i not in self.assignment.live]
            for inst in unseen[: max(len(unseen) - UNSEEN_VIEWS, 0)]:
                del self.views[inst]
            return True

        self._changing(change)

    def _publish_view(self) -> None:
        # the streams taken most recently first, as many as a view holds
        streams = list(reversed(self.taken))[:MAX_STREAMS]
        # the inputs refused, then taken again and not finished, the newest first, as many as it holds
        retaken = sorted(((pos, s) for s, poss in self.retaken.items() for pos in poss), reverse=True)[:MAX_STREAMS]
        try:
            view = ShareView(stamp_ns=time.time_ns(), instance=self.me, live=tuple(sorted(self.assignment.live)),
                             streams=tuple(streams), taken=tuple(self.taken[s][1] for s in streams),
                             taken_ns=tuple(self.taken[s][0] for s in streams),
                             retaken_streams=tuple(s for _, s in retaken), retaken=tuple(p[1] for p, _ in retaken),
                             retaken_ns=tuple(p[0] for p, _ in retaken))  # fmt: skip
            self._publish(view)
        except Exception as err:  # e.g. Zenoh's error at shutdown: a callback must not raise
            self.counters.inc(f"{self.name}.views_unsent")
            log.error("%s: share view not sent: %s", self.me, err)

    def stats(self) -> dict[str, Any]:
        return {"live_instances": sorted(self.assignment.live), "cleared": self.cleared() if self.enabled else True,
                "parked_bytes": self.parked_bytes, "owed_bytes": self.owed_bytes}  # fmt: skip
