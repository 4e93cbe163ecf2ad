"""Zenoh's threads to one asyncio event loop: one ordered hand-over, bounded where the receiver is.

Zenoh 1.x runs every callback on a thread of its own. A callback hands its work to the
:class:`Bridge` of its event loop and returns at once: the bridge stages it in one FIFO (the order
in which Zenoh's threads handed it over, across every subscription, liveliness watch and query of a
session) and keeps at most one callback pending on the loop, which runs everything staged by then,
in that order. With one ``call_soon_threadsafe`` per sample the loop's own callback queue was the
buffer: while the loop was busy (a slow handler, a long synchronous step) every sample waited there
with its payload, however full its intake, and the intake's bound applied only once the loop came
back.

A sample for a bounded receiver (an :class:`~common.bus.Intake`) is staged under that receiver's
bound and policy, per group: at most ``maxsize`` of a group wait here; beyond that the oldest staged
one is dropped (``drops_oldest``) or the new one refused, exactly the samples the receiver would
drop once they reached it. The receiver counts them on the loop, at the next flush, as its own
overflow (``received`` and ``dropped.*`` keep their meaning). Items of at most ``max_groups``
groups wait per receiver; one of a further group is dropped and counted by the receiver as such
(the groups come from the network: a flood of new drone ids staged an item each, however many).
And at most ``max_bytes`` of payload wait per receiver, its groups together: beyond that the
oldest staged item of the group staging the most bytes is dropped until the new one fits
(``drops_oldest``), or the new one refused, as the receiver does with what it holds; an item is
staged whatever its size where nothing of its receiver is staged, as the receiver takes one into
an empty queue; counted by the receiver on the loop as its own overflow too. Until 2026-12-24 the
bounds were in items only: 32 raw 1080p frames (6.2 MB each) of each of 256 drones, 50 GB, could
wait here on top of what the receiver held. Plain calls (control records, liveliness changes, query
replies) are not bounded: they are small and must not be lost.

A receiver that is told of what it refuses (a lossless stage's intake, ``on_refused``) gets, for an
item refused here, a small stand-in (``notice_of``: its key and first payload bytes, not its
payload) handed to its ``refused`` on the loop, in order with the rest; at most
:data:`MAX_NOTICES` of them wait per receiver, a refusal beyond that goes without one, counted by
the receiver (``unnoticed``) at the next flush.

Once the loop is closed, what Zenoh still hands over (a late reply, a sample, a liveliness change)
is dropped and counted (:meth:`Bridge.stats` ``late``): ``call_soon_threadsafe`` would raise on
Zenoh's thread.
"""

from __future__ import annotations

import asyncio
import collections
import heapq
import logging
import threading
from collections.abc import Callable
from typing import Any, Protocol

__all__ = ["MAX_NOTICES", "Bridge", "GroupBytes", "Receiver"]

log = logging.getLogger(__name__)

_COMPACT_MIN = 1024  # dropped entries tolerated in the FIFO before it is rebuilt without them
# refusal notices staged per receiver at most (each a key and HEADER_BYTES of payload: 0.4 MB), the
# refusals of a loop busy through more than a thousand items; further ones go without a notice
MAX_NOTICES = 1024


class Receiver(Protocol):
    """A bounded receiver on the loop (an :class:`~common.bus.Intake`)."""

    maxsize: int
    max_groups: int
    max_bytes: int

    @property
    def drops_oldest(self) -> bool: ...

    def group_of(self, item: Any) -> str: ...

    def size_of(self, item: Any) -> int:
        """The payload bytes of ``item`` (any thread)."""

    def put(self, item: Any) -> None: ...

    def dropped_before_put(self, group: str, count: int) -> None:
        """``count`` items of ``group`` were dropped before they reached ``put`` (on the loop)."""

    def refused_groups(self, count: int) -> None:
        """``count`` items of groups beyond ``max_groups`` were dropped before ``put`` (on the loop)."""

    def dropped_for_bytes(self, count: int) -> None:
        """``count`` items were dropped (or refused) under ``max_bytes`` before ``put`` (on the loop)."""

    def notice_of(self, item: Any) -> Any | None:
        """A small stand-in of ``item``, refused, for :meth:`refused`; None: no notice (any thread)."""

    def refused(self, notice: Any) -> None:
        """An item was refused before ``put``; ``notice`` stands for it (on the loop)."""

    def unnoticed(self, count: int) -> None:
        """``count`` items were refused before ``put`` with no room left for their notices (on the loop)."""


class GroupBytes:
    """Payload bytes held per group, their total, and the group holding the most.

    The most is found in a heap, O(log n) a change, where a scan of 4,096 groups (the projector's
    streams) took 160 us an item. A group's entries go stale as its bytes change (each change
    pushes a new one, the heap is rebuilt when stale entries outnumber the live ones); of groups
    holding as much, the one whose bytes changed longest ago comes first. A group holding no bytes
    is not kept. Not thread-safe: the owner's lock or thread.
    """

    def __init__(self) -> None:
        self.total = 0
        self._of: dict[str, tuple[int, int]] = {}  # group -> (bytes, tick of its live heap entry)
        self._heap: list[tuple[int, int, str]] = []  # (-bytes, tick, group), stale ones included
        self._tick = 0

    def add(self, group: str, n: int) -> None:
        self.total += n
        self._set(group, self.get(group) + n)

    def remove(self, group: str, n: int) -> None:
        self.total -= n
        self._set(group, self.get(group) - n)

    def discard(self, group: str) -> None:
        """Forget ``group`` and its bytes (all its items went)."""
        n, _ = self._of.pop(group, (0, 0))
        self.total -= n

    def get(self, group: str) -> int:
        return self._of.get(group, (0, 0))[0]

    def largest(self) -> str | None:
        """The group holding the most bytes; None when none holds any."""
        heap = self._heap
        while heap:
            _, tick, group = heap[0]
            if self._of.get(group, (0, 0))[1] == tick:
                return group
            heapq.heappop(heap)  # stale
        return None

    def _set(self, group: str, n: int) -> None:
        if n <= 0:
            self._of.pop(group, None)
            return
        self._tick += 1
        self._of[group] = (n, self._tick)
        heapq.heappush(self._heap, (-n, self._tick, group))
        if len(self._heap) > 2 * len(self._of) + 64:
            self._heap = [(-b, t, g) for g, (b, t) in self._of.items()]
            heapq.heapify(self._heap)


class _Entry:
    """One staged call; ``fn`` is None once dropped (its payload released); ``size`` the payload
    bytes of a bounded receiver's item (0 for a plain call)."""

    __slots__ = ("args", "fn", "size")

    def __init__(self, fn: Callable[..., object], args: tuple[Any, ...], size: int = 0) -> None:
        self.fn: Callable[..., object] | None = fn
        self.args = args
        self.size = size


class Bridge:
    """Hands calls from any thread to ``loop``, in order, with at most one loop callback pending."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._lock = threading.Lock()
        self._fifo: collections.deque[_Entry] = collections.deque()
        # per bounded receiver, per group: its live staged entries, and how many it dropped
        self._groups: dict[Receiver, dict[str, collections.deque[_Entry]]] = {}
        self._dropped: dict[Receiver, dict[str, int]] = {}
        self._refused: dict[Receiver, int] = {}  # per receiver: items of groups beyond its max_groups
        # per bounded receiver: the payload bytes staged per group, and the items dropped for its max_bytes
        self._bytes: dict[Receiver, GroupBytes] = {}
        self._over_bytes: dict[Receiver, int] = {}
        # per receiver: refusal notices staged, and refusals past MAX_NOTICES that went without one
        self._notices: dict[Receiver, int] = {}
        self._unnoticed: dict[Receiver, int] = {}
        self._live = 0  # entries in _fifo not dropped
        self._peak = 0
        self._staged_bytes = 0  # payload bytes of the live entries of bounded receivers
        self._bytes_peak = 0
        self._late = 0
        self._scheduled = False
        self._loop_closed = False

    def call(self, fn: Callable[..., object], *args: Any) -> None:
        """Run ``fn(*args)`` on the loop, after everything handed over before (any thread)."""
        with self._lock:
            if self._refused_late():
                return
            self._append(_Entry(fn, args))
            schedule = self._take_schedule()
        if schedule:
            self._schedule()

    def offer(self, receiver: Receiver, item: Any) -> None:
        """``receiver.put(item)`` on the loop, like :meth:`call`, but with at most
        ``receiver.maxsize`` items of the item's group, items of at most ``receiver.max_groups``
        groups and at most ``receiver.max_bytes`` of payload staged (any thread)."""
        try:
            group = receiver.group_of(item)
            size = receiver.size_of(item)
        except Exception:  # its error is for the loop, where put raises it, as before
            self.call(receiver.put, item)
            return
        with self._lock:
            if self._refused_late():
                return
            groups = self._groups.setdefault(receiver, {})
            staged = groups.get(group)
            if staged is None and len(groups) >= receiver.max_groups:
                # (items are staged: a flush is pending to count it)
                self._refused[receiver] = self._refused.get(receiver, 0) + 1
                self._notice(receiver, item)
                return
            held = self._bytes.get(receiver)
            if held is None:  # (not setdefault: it built a GroupBytes for every sample, on a Zenoh thread)
                held = self._bytes[receiver] = GroupBytes()
            if staged is not None and len(staged) >= receiver.maxsize:
                dropped = self._dropped.setdefault(receiver, {})
                dropped[group] = dropped.get(group, 0) + 1
                if not receiver.drops_oldest:
                    self._notice(receiver, item)
                    return  # refused; a flush is pending (items are staged): it counts this one
                self._drop_staged(held, staged, group)
            if held.total > 0 and held.total + size > receiver.max_bytes:
                # (items of the receiver are staged: a flush is pending to count what goes here)
                if not receiver.drops_oldest:
                    self._over_bytes[receiver] = self._over_bytes.get(receiver, 0) + 1
                    self._notice(receiver, item)
                    return
                while held.total > 0 and held.total + size > receiver.max_bytes:
                    victim = held.largest()
                    assert victim is not None  # (some group holds the bytes)
                    oldest = groups[victim]
                    self._drop_staged(held, oldest, victim)
                    over = 1
                    if not oldest and victim != group:  # (the item's own group keeps its place)
                        del groups[victim]
                        # nothing of it reaches the receiver: what it dropped under maxsize is
                        # counted with these (the same counter), not as an episode of a group it
                        # does not hold (kept there for good)
                        over += self._dropped.get(receiver, {}).pop(victim, 0)
                    self._over_bytes[receiver] = self._over_bytes.get(receiver, 0) + over
            if staged is None:
                staged = groups[group] = collections.deque()
            entry = _Entry(receiver.put, (item,), size)
            staged.append(entry)
            held.add(group, size)
            self._staged_bytes += size
            self._bytes_peak = max(self._bytes_peak, self._staged_bytes)
            self._append(entry)
            schedule = self._take_schedule()
        if schedule:
            self._schedule()

    def stats(self) -> dict[str, int]:
        """Calls staged now, the most ever staged at once, the payload bytes of the samples staged
        for bounded receivers now and at most, and calls dropped after the loop closed."""
        with self._lock:
            return {"staged": self._live, "staged_peak": self._peak, "staged_bytes": self._staged_bytes,
                    "staged_bytes_peak": self._bytes_peak, "late": self._late}  # fmt: skip

    # -- under the lock ------------------------------------------------------------------------
    def _append(self, entry: _Entry) -> None:
        self._fifo.append(entry)
        self._live += 1
        self._peak = max(self._peak, self._live)

    def _notice(self, receiver: Receiver, item: Any) -> None:
        """``item`` was refused: its notice, if ``receiver`` wants one, goes to the loop after what is
        staged (a flush is pending: items of the receiver are staged), while fewer than
        :data:`MAX_NOTICES` of the receiver's wait; beyond, it is counted for the receiver."""
        staged = self._notices.get(receiver, 0)
        if staged >= MAX_NOTICES:
            self._unnoticed[receiver] = self._unnoticed.get(receiver, 0) + 1
            return
        notice = receiver.notice_of(item)  # (a copy of a few hundred bytes)
        if notice is not None:
            self._notices[receiver] = staged + 1
            self._append(_Entry(receiver.refused, (notice,)))

    def _drop_staged(self, held: GroupBytes, staged: collections.deque[_Entry], group: str) -> None:
        """Drop the oldest of ``staged``, the entries of ``group`` (its payload released)."""
        oldest = staged.popleft()
        oldest.fn, oldest.args = None, ()
        held.remove(group, oldest.size)
        self._staged_bytes -= oldest.size
        self._live -= 1
        self._compact()

    def _take_schedule(self) -> bool:
        """Whether this caller must schedule the flush (none pending yet)."""
        if self._scheduled:
            return False
        self._scheduled = True
        return True

    def _refused_late(self) -> bool:
        """Whether the loop is closed (a call now is dropped and counted)."""
        if not self._loop_closed and self._scheduled and self._loop.is_closed():
            self._drop_all()  # closed with a flush pending, which will never run
        if self._loop_closed:
            self._late += 1
            log.debug("bus bridge: the event loop is closed; a late call is dropped")
            return True
        return False

    def _drop_all(self) -> None:
        self._loop_closed = True
        self._late += self._live
        self._fifo.clear()
        self._groups.clear()
        self._dropped.clear()
        self._refused.clear()
        self._bytes.clear()
        self._over_bytes.clear()
        self._notices.clear()
        self._unnoticed.clear()
        self._live = 0
        self._staged_bytes = 0

    def _compact(self) -> None:
        holes = len(self._fifo) - self._live
        if holes >= _COMPACT_MIN and holes * 2 > len(self._fifo):
            self._fifo = collections.deque(e for e in self._fifo if e.fn is not None)

    # -- scheduling and the flush --------------------------------------------------------------
    def _schedule(self) -> None:
        try:
            self._loop.call_soon_threadsafe(self._flush)
        except RuntimeError:  # the loop is closed: nothing staged will run
            with self._lock:
                self._drop_all()
            log.debug("bus bridge: the event loop is closed; late calls are dropped")

    def _flush(self) -> None:
        """Run everything staged, in order (on the loop)."""
        with self._lock:
            batch, self._fifo = self._fifo, collections.deque()
            dropped, self._dropped = self._dropped, {}
            refused, self._refused = self._refused, {}
            over_bytes, self._over_bytes = self._over_bytes, {}
            unnoticed, self._unnoticed = self._unnoticed, {}
            self._notices = {}
            self._groups = {}
            self._bytes = {}
            self._live = 0
            self._staged_bytes = 0
            self._scheduled = False
        for receiver, count in refused.items():
            receiver.refused_groups(count)
        for receiver, count in over_bytes.items():
            receiver.dropped_for_bytes(count)
        for receiver, per_group in dropped.items():
            for group, count in per_group.items():
                receiver.dropped_before_put(group, count)
        for receiver, count in unnoticed.items():
            receiver.unnoticed(count)
        for entry in batch:
            fn = entry.fn
            if fn is None:
                continue
            try:
                fn(*entry.args)
            except Exception as err:  # as the loop reports a callback's error, and go on with the next
                self._loop.call_exception_handler({"message": f"Exception in bus callback {fn!r}", "exception": err})
