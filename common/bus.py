"""The Zenoh session of a service, bridged to asyncio.

Zenoh 1.x calls subscriber, queryable and liveliness callbacks on its own threads. Here a callback
only copies the sample's bytes, stamps its arrival time and hands them to the session's
:class:`~common.bridge.Bridge`, which runs them on the event loop in the order they came, with one
loop callback pending at most; a sample for a bounded :class:`Intake` (overflow policy explicit and
counted) is staged there under that intake's own bound, so a busy loop holds a bounded number of
payloads. Nothing ever blocks a Zenoh thread and nothing sleeps to wait for a peer: readiness is a
liveliness token, and a publisher can wait for its first subscriber with :meth:`Bus.wait_matching`.

Control records and liveliness changes keep their order. Zenoh-python runs a callback on a thread
of its own by default, one per subscriber, so a record and a token's end that came in that order
could reach the loop in the other (a handover then did again what the record said was done):
:meth:`Bus.listen` and :meth:`Bus.watch_alive` run theirs on the Zenoh thread that received the
sample, in the order it received them (the callback only stages it in the bridge). And a token's
end travels at Zenoh's control priority, ahead of records queued before it: a bus that declared a
token first asks every session's ``@sync`` queryable, at each priority it published at, when it
closes (:meth:`Bus.close`), so its last records are in each peer's bridge before its token goes.

Streams (:class:`Qos`) pick congestion control and priority: live video frames may be dropped by
the transport when the network is congested (``LIVE``); everything else blocks rather than drops
(``DATA``: lossless frames, telemetry, heatmaps, regions; ``CONTROL``: maps, progress, stats).
"""

from __future__ import annotations

import asyncio
import collections
import enum
import json
import logging
import re
import time
from collections.abc import Awaitable, Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import zenoh
from zenoh import ext as zenoh_ext

from .bridge import Bridge, GroupBytes
from .config import DEFAULT_ENDPOINT, BusConfig, ConfigError
from .counters import Counters
from .keys import Keys
from .messages import HEADER_BYTES, Message, encode

__all__ = ["MAX_BYTES", "MAX_GROUPS", "Bus", "Delivery", "Intake", "Overflow", "Qos", "zenoh_config"]

log = logging.getLogger(__name__)

SYNC_TIMEOUT_S = 2.0  # a closing bus waits this long at most for the peers' @sync replies
HEARTBEAT_S = 1.0  # advanced publishers tell their newest sample number this often (loss detection)
MAX_GROUPS = 256  # groups (drones, streams) an Intake holds items of at once, by default
# payload bytes an Intake holds at once, its groups together, by default (and as much again staged
# in the bridge while the loop is busy): 32 raw 1080p frames of each of 256 drones were 50 GB
# (JPEGs 6.5 GB); 512 MiB hold the live analyzer's 2 JPEG frames (0.8 MB) of every one of 256
# drones, the lossless replay's window (6 frames) of 111 JPEG drones or 14 raw ones, and are far
# above what the intakes of small messages (telemetry, regions, maps, progress) hold by count
MAX_BYTES = 512 << 20


def zenoh_error(err: BaseException) -> str:
    """Zenoh's error text without its Rust source location (`` at /root/.cargo/.../x.rs:388.``) and
    debug wrappings (``Str("unknown key")``, ``[Single(tcp/...)]``): what a user can act on."""
    text = re.sub(r"\s+at \S+\.rs:\d+(:\d+)?\.?(?=\]|$)", "", str(err).strip())  # its causes' too
    text = re.sub(r'^Str\("(.*)"\)$', r"\1", text)
    return re.sub(r"Single\(([^()]*)\)", r"\1", text)


def _endpoints(conf: zenoh.Config, key: str, mode: str) -> list[str]:
    """The endpoints ``conf`` holds under ``key`` for ``mode`` (Zenoh keeps a list, or one per mode)."""
    try:
        got = json.loads(conf.get_json(key))
    except Exception:  # only for a message: say nothing rather than fail on it
        return []
    got = got.get(mode, []) if isinstance(got, dict) else got
    return [str(e) for e in got] if isinstance(got, list) else []


def _where(conf: zenoh.Config) -> str:
    """The mode and endpoints a session of ``conf`` uses (defaults and the Zenoh file included)."""
    try:
        mode = json.loads(conf.get_json("mode")) or "peer"
    except Exception:  # only for a message
        mode = "peer"
    connect, listen = _endpoints(conf, "connect/endpoints", mode), _endpoints(conf, "listen/endpoints", mode)
    return f"{mode} mode; connect to {', '.join(connect) or 'none'}; listen on {', '.join(listen) or 'none'}"


def zenoh_config(cfg: BusConfig) -> zenoh.Config:
    """The Zenoh configuration of ``cfg``: file, then mode and endpoints, then ``cfg`` insertions."""
    try:
        conf = zenoh.Config.from_file(cfg.zenoh_config) if cfg.zenoh_config else zenoh.Config()
    except Exception as err:  # zenoh raises ZError for a bad file
        msg = f"bus.zenoh_config {cfg.zenoh_config!r}: {zenoh_error(err)}"
        raise ConfigError(msg) from err
    listen, connect = list(cfg.listen), list(cfg.connect)
    mode = cfg.mode or ("" if cfg.zenoh_config else "peer")  # empty: the file's own mode
    if not listen and not connect and not cfg.zenoh_config:
        if mode == "router":
            listen = [DEFAULT_ENDPOINT]
        elif mode == "peer":
            # the first peer on the machine takes the meeting point, the others a free port
            listen, connect = [DEFAULT_ENDPOINT, "tcp/127.0.0.1:0"], [DEFAULT_ENDPOINT]
        else:
            connect = [DEFAULT_ENDPOINT]
    settings: list[tuple[str, str]] = [("mode", json.dumps(mode))] if mode else []
    if not cfg.multicast:
        settings.append(("scouting/multicast/enabled", "false"))
    if listen:
        # an endpoint asked for (--listen, a router's own) that cannot be bound (a port in use, an
        # address not on this host) fails the start, naming it; only the default meeting point may
        # be taken already, by the first peer on the machine, the others listening on a free port
        # (a router's default is its own: one that cannot listen there is reachable by nobody)
        strict = json.dumps(bool(cfg.listen) or mode == "router")
        settings += [("listen/endpoints", json.dumps(listen)), ("listen/exit_on_failure", strict)]
    if connect:
        settings.append(("connect/endpoints", json.dumps(connect)))
        if mode != "router":
            settings.append(("connect/exit_on_failure", "false"))
    for item in cfg.cfg:
        key, _, value = item.partition(":")
        settings.append((key.strip(), value.strip()))
    for key, value in settings:
        try:
            conf.insert_json5(key, value)
        except Exception as err:  # zenoh raises ZError for an unknown key or bad value
            msg = f"zenoh setting {key}={value}: {zenoh_error(err)}"
            raise ConfigError(msg) from err
    return conf


class Overflow(enum.Enum):
    """What an :class:`Intake` does when it is full."""

    DROP_OLDEST = "drop_oldest"  # live: the newest data matters; the oldest is dropped and counted
    REJECT_NEW = "reject_new"  # lossless: nothing is overwritten; the refused item is counted as lost


class Qos(enum.Enum):
    """Congestion control and priority of a stream."""

    LIVE = (zenoh.CongestionControl.DROP, zenoh.Priority.DATA_LOW)
    DATA = (zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA)
    CONTROL = (zenoh.CongestionControl.BLOCK, zenoh.Priority.INTERACTIVE_HIGH)


@dataclass(frozen=True)
class Delivery:
    """One sample as handed to asyncio: key, payload bytes, wall-clock arrival (ns, for records and
    latencies), and the monotonic clock's arrival (ns, made with the Delivery: for what compares
    arrivals with moments of this process, which a step of the wall clock must not reorder)."""

    key: str
    payload: bytes
    arrive_ns: int
    arrive_mono_ns: int = field(default_factory=time.monotonic_ns, compare=False)


class Intake:
    """A bounded intake queue, one FIFO per group (e.g. per drone), served round-robin.

    ``maxsize`` bounds each group's FIFO, and what the bus's bridge stages for it while the event
    loop is busy. Overflow is counted as ``<name>.dropped.overflow`` (``DROP_OLDEST``) or
    ``<name>.dropped.lost`` (``REJECT_NEW``), with one warning per episode (from the first drop
    until the group drains).

    ``max_groups`` bounds how many groups have items queued at once (and staged in the bridge): an
    item of one more group is dropped, counted ``<name>.dropped.groups``, with one warning per
    episode (until a group drains). A group's FIFO goes when it drains. Groups come from the keys,
    that is from the network: before 2026-12-24 every group ever seen kept its FIFO (a drone that
    went away, a publisher inventing drone ids), and a flood of new ids queued an item each, however
    many, past every bound.

    ``max_bytes`` bounds the payload bytes queued, every group together (and, apart, what the
    bridge stages): an item that would take them past it is refused (``REJECT_NEW``, counted
    ``.dropped.lost``), or the oldest item of the group holding the most bytes is dropped until it
    fits (``DROP_OLDEST``, counted ``.dropped.overflow``), with one warning per episode (until the
    intake drains). Of the group holding the most, not the oldest overall: the groups are served
    round-robin so that one drone cannot starve the others, and by age a drone sending more, or
    bigger, frames pushed the others' out (theirs are the older ones); so each keeps its newest, a
    fair share of the bytes. An item is taken whatever its size into an intake that holds no
    bytes, so one frame bigger than the bound cannot wedge a lossless stream. Until 2026-12-24 the
    bounds were in items only: the analyzer's lossless 32 frames of each of 256 drones, 50 GB of
    raw 1080p frames.

    A consumer can hold back a group (:meth:`hold`, :meth:`release`): its items stay queued, in
    order, under every bound above (a held group that fills its FIFO, or the bytes, has new items
    refused or dropped, counted, as ever), and the round-robin serves the other groups meanwhile;
    ``get`` on an intake holding only held items waits, and wakes when a group is released or an
    item of a group not held comes. ``hold_by`` names what a hold names: by default the group
    itself, or a coarser unit of it (the projector's groups are drone/label streams, its holds
    drones: one hold covers every label of the drone). Holds end when the intake closes: what is
    queued, held or not, is then served (so a consumer draining at stop sees every item). The
    projector holds a lossless drone whose heatmaps wait for its telemetry: until 2026-12-24 it
    took nothing more from the intake until they left, and every other drone's heatmaps waited too.

    ``on_refused`` (``REJECT_NEW`` only) is told, on the event loop, of every item refused (for its
    group's ``maxsize``, ``max_bytes`` or ``max_groups``, here or in the bridge): with the item's
    key, arrival and the first :data:`~common.messages.HEADER_BYTES` of its payload (its seq and
    stamp, for :func:`~common.messages.peek_seq`), so that a lossless stage can tell the sender
    that nothing was done with it (a Progress record ``refused``) and it must come again. It
    returns whether it told (counted ``<name>.refusals.noticed``, else ``.refusals.unnoticed``,
    as are refusals the bridge had no room to hand over: :data:`~common.bridge.MAX_NOTICES`).
    Without a notice the sender, which waits for the item's record, learnt nothing: a lossless
    replay waited ``idle_timeout_s`` and failed (until 2026-12-24).

    ``on_room`` (with ``on_refused``) is told when there is room again for a group refused while
    none of its items was queued (refused for ``max_bytes`` or ``max_groups``, which every group
    shares; a group with items queued needs nothing: their own records come): such groups, once
    ``on_refused`` told of them, wait in the order refused, each with the notice of its first such
    refusal, and each item taken (:meth:`get`) gives the first of them room, ``on_room(notice)`` on
    the event loop (counted ``<name>.refusals.room``, or ``.refusals.room_untold`` where it did
    not tell). A group leaves that list when an item of it is accepted, when it is given room (refused
    again with nothing of it queued, it waits its turn again) or when the intake closes; at most
    ``max_groups`` wait (further ones counted ``.refusals.room_unkept``). Not on a timer. Until
    2026-12-24 such a group's sender had no record to wait for (the stage took nothing of it): a
    lossless replay waited ``idle_timeout_s`` and failed.

    ``room_by`` names what that bookkeeping calls a group: by default the group itself, or another
    unit of the items (the mapper's intake is one FIFO for every drone, its unit the drone of the
    key: a drone none of whose items is queued, refused, waits for room however many of the others'
    are queued). With ``on_room`` the intake counts the items queued per unit (:meth:`pending_room`).
    """

    def __init__(
        self,
        name: str,
        maxsize: int,
        overflow: Overflow,
        counters: Counters,
        group: Callable[[Delivery], str] | None = None,
        max_groups: int = MAX_GROUPS,
        max_bytes: int = MAX_BYTES,
        hold_by: Callable[[str], str] | None = None,
        on_refused: Callable[[Delivery], bool] | None = None,
        on_room: Callable[[Delivery], bool] | None = None,
        room_by: Callable[[Delivery], str] | None = None,
    ) -> None:
        if maxsize < 1 or max_groups < 1 or max_bytes < 1:
            msg = (f"intake {name}: maxsize, max_groups and max_bytes must be >= 1, got {maxsize}, {max_groups}"
                   f" and {max_bytes}")  # fmt: skip
            raise ValueError(msg)
        if on_refused is not None and overflow is not Overflow.REJECT_NEW:
            msg = f"intake {name}: on_refused needs Overflow.REJECT_NEW (nothing is refused), got {overflow.name}"
            raise ValueError(msg)
        if on_room is not None and on_refused is None:
            msg = f"intake {name}: on_room needs on_refused (it answers the groups refused), got none"
            raise ValueError(msg)
        self.name = name
        self.maxsize = maxsize
        self.max_groups = max_groups
        self.max_bytes = max_bytes
        self.overflow = overflow
        self.counters = counters
        self._group = group or (lambda d: "")
        # the groups with items queued (never an empty FIFO), in the order they are served
        self._fifos: collections.OrderedDict[str, collections.deque[Delivery]] = collections.OrderedDict()
        self._warned: set[str] = set()  # groups in an overflow episode (of ``_fifos``)
        self._too_many = False  # in an episode of too many groups
        self._held = GroupBytes()  # payload bytes queued, per group
        self._too_big = False  # in an episode of too many bytes
        self._ready = asyncio.Event()
        self._closed = False
        self._hold_by = hold_by or (lambda g: g)
        self._holds: set[str] = set()  # the units held (see :meth:`hold`)
        self._units: dict[str, str] = {}  # the unit of groups with items queued, once asked (of ``_fifos``)
        self._on_refused = on_refused
        self._on_room = on_room
        # the groups refused (and told of) while none of their items was queued, in the order
        # refused, each with the notice of its first such refusal: each item taken gives the first room
        self._roomless: collections.OrderedDict[str, Delivery] = collections.OrderedDict()
        self._room_by = room_by or self._group
        self._room_queued: dict[str, int] = {}  # with on_room: the items queued per unit of ``room_by``

    def put(self, item: Delivery) -> None:
        """Add ``item`` (on the event loop's thread)."""
        if not self._arrived(1):
            return
        g = self._group(item)
        fifo = self._fifos.get(g)
        if fifo is None and len(self._fifos) >= self.max_groups:
            self._warned.discard(g)  # (its episode, if the bridge dropped some of it, ends here)
            self._refused(1)
            self._notice(item)
            return
        if fifo is not None and len(fifo) >= self.maxsize:
            self._overflowed(g, 1)
            if self.overflow is Overflow.REJECT_NEW:
                self._notice(item)
                return
            self._popleft(g, fifo)  # (its place in the round stays)
        size = len(item.payload)
        if self._held.total > 0 and self._held.total + size > self.max_bytes:
            if self.overflow is Overflow.REJECT_NEW:
                if fifo is None:  # nothing of it queued: its episode, if the bridge dropped some, ends here
                    self._warned.discard(g)
                self._bytes_overflowed(1)
                self._notice(item)
                return
            while self._held.total > 0 and self._held.total + size > self.max_bytes:
                self._drop_largest(g)
                self._bytes_overflowed(1)
            fifo = self._fifos.get(g)
        if fifo is None:
            self._too_many = False
            fifo = self._fifos[g] = collections.deque()
        fifo.append(item)
        self._held.add(g, size)
        if self._on_room is not None:
            unit = self._room_by(item)
            self._room_queued[unit] = self._room_queued.get(unit, 0) + 1
            if self._roomless:  # an item of it taken: its own record will come
                self._roomless.pop(unit, None)
        if not self._is_held(g):
            self._ready.set()

    def _drop_largest(self, keep: str) -> None:
        """Drop the oldest item of the group holding the most bytes; an emptied group goes, but for
        ``keep`` (the new item's: it keeps its place in the round)."""
        g = self._held.largest()
        assert g is not None  # (called while some group holds bytes)
        fifo = self._fifos[g]
        self._popleft(g, fifo)
        if not fifo and g != keep:
            self._forget(g)

    def _popleft(self, g: str, fifo: collections.deque[Delivery]) -> Delivery:
        """The oldest item of group ``g`` (its FIFO ``fifo``) leaves: its bytes, and its unit's count."""
        item = fifo.popleft()
        self._held.remove(g, len(item.payload))
        self._left(item)
        return item

    def _left(self, item: Delivery) -> None:
        """``item`` left the queue (taken or dropped): one fewer of its unit queued (with ``on_room``)."""
        if self._on_room is None:
            return
        unit = self._room_by(item)
        left = self._room_queued[unit] - 1
        if left:
            self._room_queued[unit] = left
        else:
            del self._room_queued[unit]

    def pending_room(self) -> dict[str, int]:
        """The items queued per unit of ``room_by`` (with ``on_room``; empty without)."""
        return dict(self._room_queued)

    @property
    def held_bytes(self) -> int:
        """The payload bytes queued now, every group."""
        return self._held.total

    @property
    def drops_oldest(self) -> bool:
        return self.overflow is Overflow.DROP_OLDEST

    def group_of(self, item: Delivery) -> str:
        return self._group(item)

    def size_of(self, item: Delivery) -> int:
        return len(item.payload)

    def notice_of(self, item: Delivery) -> Delivery | None:
        """What :meth:`refused` is to be told of ``item``, refused (any thread: the bridge calls it
        on Zenoh's): its key, arrival and first payload bytes (a copy of at most
        :data:`~common.messages.HEADER_BYTES`, not the payload it refused); None without
        ``on_refused``."""
        if self._on_refused is None:
            return None
        return Delivery(item.key, item.payload[:HEADER_BYTES], item.arrive_ns, item.arrive_mono_ns)

    def refused(self, notice: Delivery) -> None:
        """An item was refused, ``notice`` (:meth:`notice_of`) standing for it (on the event loop's
        thread): ``on_refused`` is told, counted ``refusals.noticed`` or ``.unnoticed``. Its error
        is logged and counted, not raised: the item is refused whatever the notice does. Once the
        intake is closed (its service stopping, its bus about to close) nobody is told."""
        told = False
        if self._on_refused is not None and not self._closed:
            try:
                told = self._on_refused(notice)
            except Exception:  # a notice is a courtesy: the intake goes on
                log.exception("%s: the notice of a refused item on %s failed", self.name, notice.key)
        self.counters.inc(f"{self.name}.refusals.{'noticed' if told else 'unnoticed'}")
        if told and self._on_room is not None:
            self._wait_room(notice)

    def _wait_room(self, notice: Delivery) -> None:
        """The unit of ``notice`` (``room_by``), refused and told of, waits for room if none of its
        items is queued (and it does not wait already); past ``max_groups`` waiting, counted
        ``room_unkept``."""
        g = self._room_by(notice)
        if g in self._room_queued or g in self._roomless:
            return
        if len(self._roomless) >= self.max_groups:
            self.counters.inc(f"{self.name}.refusals.room_unkept")
            return
        self._roomless[g] = notice

    def _give_room(self) -> None:
        """An item was taken: the first group waiting for room is given it (``on_room``, counted);
        its error is logged and counted, not raised."""
        _, notice = self._roomless.popitem(last=False)
        assert self._on_room is not None  # (groups wait only with on_room)
        told = False
        try:
            told = self._on_room(notice)
        except Exception:  # a notice is a courtesy: the intake goes on
            log.exception("%s: the room notice for %s failed", self.name, notice.key)
        self.counters.inc(f"{self.name}.refusals.{'room' if told else 'room_untold'}")

    def unnoticed(self, count: int) -> None:
        """``count`` items refused in the bus's bridge that it had no room to hand a notice of over
        (on the event loop's thread): counted ``refusals.unnoticed``."""
        if self._on_refused is not None:
            self.counters.inc(f"{self.name}.refusals.unnoticed", count)

    def _notice(self, item: Delivery) -> None:
        notice = self.notice_of(item)
        if notice is not None:
            self.refused(notice)

    def dropped_before_put(self, group: str, count: int) -> None:
        """``count`` items of ``group`` that the bus's bridge dropped under this intake's bound and
        policy before they reached :meth:`put` (on the event loop's thread): counted as received and
        dropped, as :meth:`put` counts its own overflow."""
        if self._arrived(count):
            self._overflowed(group, count)

    def refused_groups(self, count: int) -> None:
        """``count`` items of groups beyond ``max_groups`` that the bus's bridge dropped before they
        reached :meth:`put` (on the event loop's thread): counted as received and dropped."""
        if self._arrived(count):
            self._refused(count)

    def dropped_for_bytes(self, count: int) -> None:
        """``count`` items that the bus's bridge dropped (or refused) under ``max_bytes`` before
        they reached :meth:`put` (on the event loop's thread): counted as received and dropped, as
        :meth:`put` counts its own."""
        if self._arrived(count):
            self._bytes_overflowed(count)

    def _arrived(self, count: int) -> bool:
        """Count ``count`` items (one put, or those the bridge dropped before :meth:`put`) as
        received; False (counted ``dropped.closed`` instead) once the intake is closed."""
        if self._closed:
            self.counters.inc(f"{self.name}.dropped.closed", count)
            return False
        self.counters.inc(f"{self.name}.received", count)
        return True

    @property
    def _drop_reason(self) -> str:
        """What an item this intake has no room for is counted as: dropped (live) or lost."""
        return "overflow" if self.overflow is Overflow.DROP_OLDEST else "lost"

    def _bytes_overflowed(self, count: int) -> None:
        reason = self._drop_reason
        self.counters.inc(f"{self.name}.dropped.{reason}", count)
        if not self._too_big:
            self._too_big = True
            what = "dropping the oldest of the group holding the most" if reason == "overflow" else "refusing new items"
            log.warning(
                "%s: consumer too slow, %d bytes queued, the most it holds: %s", self.name, self.max_bytes, what
            )

    def _refused(self, count: int) -> None:
        self.counters.inc(f"{self.name}.dropped.groups", count)
        if not self._too_many:
            self._too_many = True
            log.warning("%s: items of %d groups queued, the most it holds: items of further groups are dropped",
                        self.name, self.max_groups)  # fmt: skip

    def _overflowed(self, group: str, count: int) -> None:
        reason = self._drop_reason
        self.counters.inc(f"{self.name}.dropped.{reason}", count)
        if group not in self._warned:
            self._warned.add(group)
            what = "dropping the oldest" if reason == "overflow" else "refusing new items"
            log.warning("%s: consumer too slow for %r, %s (queue of %d)", self.name, group, what, self.maxsize)

    def hold(self, unit: str) -> None:
        """Serve no item of the groups of ``unit`` (see ``hold_by``) until :meth:`release` (or
        :meth:`close`); they stay queued, in order, under the intake's bounds."""
        self._holds.add(unit)

    def release(self, unit: str) -> None:
        """Serve the groups of ``unit`` again, at their places in the round (nothing if not held)."""
        if unit in self._holds:
            self._holds.discard(unit)
            self._ready.set()

    def holding(self, unit: str) -> bool:
        return unit in self._holds

    def _is_held(self, g: str) -> bool:
        """Whether group ``g`` (with items queued) is held back now."""
        if not self._holds or self._closed:
            return False
        unit = self._units.get(g)
        if unit is None:
            unit = self._units[g] = self._hold_by(g)
        return unit in self._holds

    def _forget(self, g: str) -> None:
        """Group ``g``'s FIFO, drained, goes (a group of a drone that went away is not kept)."""
        del self._fifos[g]
        self._warned.discard(g)
        self._units.pop(g, None)

    def _pop(self) -> Delivery | None:
        if self._holds and not self._closed:
            # the first group in the round not held (the held ones keep their places)
            g = next((g for g in self._fifos if not self._is_held(g)), None)
            if g is None:
                return None
            fifo = self._fifos[g]
        elif self._fifos:
            g, fifo = next(iter(self._fifos.items()))
        else:
            return None
        item = self._popleft(g, fifo)
        if fifo:
            self._fifos.move_to_end(g)  # round-robin: this group goes to the back
        else:  # drained: its FIFO goes
            self._forget(g)
            if not self._fifos:
                self._too_big = False
        if self._roomless and not self._closed:  # room freed: one group refused with nothing queued
            self._give_room()
        return item

    def get_nowait(self) -> Delivery | None:
        item = self._pop()
        if item is None:
            self._ready.clear()
        return item

    async def get(self) -> Delivery | None:
        """The next item (of a group not held); ``None`` once the intake is closed and empty."""
        while True:
            item = self.get_nowait()
            if item is not None:
                return item
            if self._closed:
                return None
            await self._ready.wait()

    def drain_group(self, group: str) -> list[Delivery]:
        """Take every queued item of one group (e.g. all frames of one drone), held or not (a hold
        names a unit, which stays held)."""
        fifo = self._fifos.pop(group, None)
        self._warned.discard(group)
        self._units.pop(group, None)
        self._held.discard(group)
        if not self._fifos:
            self._too_big = False
        taken = list(fifo) if fifo else []
        for item in taken:
            self._left(item)
        return taken

    def pending(self) -> dict[str, int]:
        return {g: len(f) for g, f in self._fifos.items()}

    def __len__(self) -> int:
        return sum(len(f) for f in self._fifos.values())

    def close(self) -> None:
        """No more items are accepted; ``get`` returns what is queued (held or not), then ``None``
        (no unit waits for room: what is queued stays counted until taken)."""
        self._closed = True
        self._roomless.clear()
        self._ready.set()

    def __aiter__(self) -> Intake:
        return self

    async def __anext__(self) -> Delivery:
        item = await self.get()
        if item is None:
            raise StopAsyncIteration
        return item


QueryHandler = Callable[[str, dict[str, str]], Awaitable[list[tuple[str, bytes]]]]


async def _set_within(ev: asyncio.Event, timeout: float | None) -> bool:
    """Whether ``ev`` is set within ``timeout`` seconds (None: no bound)."""
    try:
        await asyncio.wait_for(ev.wait(), timeout)
    except TimeoutError:
        return False
    return True


class Bus:
    """A service's Zenoh session: publishers per key, subscribers into intakes, queryables,
    liveliness. Open with :meth:`open`, close with :meth:`close` (idempotent)."""

    def __init__(self, session: zenoh.Session, keys: Keys, loop: asyncio.AbstractEventLoop) -> None:
        self.session = session
        self.keys = keys
        self.loop = loop
        self.bridge = Bridge(loop)  # every Zenoh callback hands over through it
        self._publishers: dict[str, Any] = {}
        self._keys_of_drone: dict[str, set[str]] = collections.defaultdict(set)  # the publishers' keys, per drone
        self._declared: list[Any] = []
        self._query_tasks: set[asyncio.Task[None]] = set()
        self._qos_used: set[Qos] = set()  # the streams' priorities published at (the close's sync)
        self._tokens = 0
        self._closed = False
        self._declared.append(self._answer_sync())

    @classmethod
    async def open(cls, cfg: BusConfig) -> Bus:
        conf = zenoh_config(cfg)
        try:
            session = await asyncio.to_thread(zenoh.open, conf)
        except Exception as err:  # ZError: bad endpoint, port in use in router mode, ...
            msg = f"could not open a Zenoh session ({_where(conf)}): {zenoh_error(err)}"
            raise ConfigError(msg) from err
        return cls(session, Keys(cfg.root), asyncio.get_running_loop())

    # -- publishing ----------------------------------------------------------------------------
    def publisher(self, key: str, qos: Qos = Qos.DATA, history: int = 0) -> Any:
        """The publisher of ``key`` (declared on first use). With ``history`` > 0 it is a Zenoh
        advanced publisher keeping its last ``history`` samples: a subscriber that joins later
        (a restarted map manager) or lost samples (a cut radio link) gets them from that cache."""
        pub = self._publishers.get(key)
        if pub is None:
            cc, prio = qos.value
            if history > 0:
                pub = zenoh_ext.declare_advanced_publisher(
                    self.session, key, congestion_control=cc, priority=prio,
                    cache=zenoh_ext.CacheConfig(history),
                    sample_miss_detection=zenoh_ext.MissDetectionConfig(heartbeat=HEARTBEAT_S, sporadic_heartbeat=None),
                    publisher_detection=True,
                )  # fmt: skip
            else:
                pub = self.session.declare_publisher(key, congestion_control=cc, priority=prio)
            self._publishers[key] = pub
            self._qos_used.add(qos)
            if drone := self.keys.drone_of(key):
                self._keys_of_drone[drone].add(key)
        return pub

    def forget_drone(self, drone: str) -> int:
        """Undeclare the publishers of ``drone``'s keys (a drone the service no longer keeps state
        for: :class:`common.limits.NameLimit`), with their caches; a later put declares them again.
        The number undeclared."""
        keys = self._keys_of_drone.pop(drone, set())
        for key in keys:
            pub = self._publishers.pop(key)
            try:
                pub.undeclare()
            except Exception as err:  # already gone with a closed session
                log.debug("undeclare publisher: %s", err)
        return len(keys)

    def put(self, key: str, msg: Message, qos: Qos = Qos.DATA, history: int = 0) -> int:
        """Publish ``msg`` on ``key`` (see :meth:`publisher` for ``history``); the encoded size in bytes."""
        payload = encode(msg)
        self.publisher(key, qos, history).put(payload)
        return len(payload)

    def put_bytes(self, key: str, payload: bytes, qos: Qos = Qos.DATA) -> None:
        self.publisher(key, qos).put(payload)

    async def wait_matching(self, key: str, qos: Qos = Qos.DATA, timeout: float | None = None) -> bool:
        """Wait until some subscriber matches ``key`` (a matching listener, no polling)."""
        pub = self.publisher(key, qos)
        if pub.matching_status.matching:
            return True
        ev = asyncio.Event()
        bridge = self.bridge

        def on_status(status: Any) -> None:  # on a zenoh thread
            if status.matching:
                bridge.call(ev.set)

        listener = pub.declare_matching_listener(on_status)
        try:
            return bool(pub.matching_status.matching) or await _set_within(ev, timeout)
        finally:
            listener.undeclare()

    # -- subscribing ---------------------------------------------------------------------------
    def subscribe(self, key_expr: str, intake: Intake, *, history: int = 0) -> Any:
        """Feed every sample on ``key_expr`` into ``intake``. With ``history`` > 0 the subscriber
        is a Zenoh advanced subscriber: at start (and when a publisher appears) it fetches up to
        ``history`` samples per key from the advanced publishers' caches, and it detects samples it
        missed (the publishers' heartbeats) and fetches them: after a restart or a cut link it
        catches up on what was published meanwhile. Samples may then come twice: the consumer
        deduplicates. While the event loop is busy, at most ``intake.maxsize`` samples per group, and
        ``intake.max_bytes`` of payload, wait in the bridge (its policy applies there, counted by the
        intake when the loop comes back)."""
        bridge = self.bridge
        return self._declare(key_expr, lambda item: bridge.offer(intake, item), history)

    def listen(self, key_expr: str, on_delivery: Callable[[Delivery], None], *, history: int = 0) -> Any:
        """Call ``on_delivery`` on the event loop for every sample on ``key_expr`` (``history`` as in
        :meth:`subscribe`). With no queue in between, it suits small control records that must be
        applied in their order of arrival relative to liveliness changes (``watch_alive`` callbacks
        come through the same bridge, in the order Zenoh's threads handed them over); such a callback
        must be quick and must not raise. Nothing is dropped: while the loop is busy every sample
        waits in the bridge."""
        bridge = self.bridge
        return self._declare(key_expr, lambda item: bridge.call(on_delivery, item), history, direct=True)

    def _declare(self, key_expr: str, hand_over: Callable[[Delivery], None], history: int, *,
                 direct: bool = False) -> Any:  # fmt: skip
        def on_sample(sample: zenoh.Sample) -> None:  # on a zenoh thread
            if sample.kind != zenoh.SampleKind.PUT:
                return
            hand_over(Delivery(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

        handler: Any = _direct(on_sample) if direct else on_sample

        sub: Any
        if history > 0:
            sub = zenoh_ext.declare_advanced_subscriber(
                self.session, key_expr, handler,
                history=zenoh_ext.HistoryConfig(detect_late_publishers=True, max_samples=history),
                recovery=zenoh_ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
                subscriber_detection=True,
            )  # fmt: skip
        else:
            sub = self.session.declare_subscriber(key_expr, handler)
        self._declared.append(sub)
        return sub

    def watch_alive(self, key_expr: str, on_change: Callable[[str, bool], None]) -> Any:
        """Call ``on_change(key, alive)`` on the event loop for every liveliness token matching
        ``key_expr``: those present now, then each that appears or goes."""
        bridge = self.bridge

        def on_sample(sample: zenoh.Sample) -> None:
            alive = sample.kind == zenoh.SampleKind.PUT
            bridge.call(on_change, str(sample.key_expr), alive)

        sub = self.session.liveliness().declare_subscriber(key_expr, _direct(on_sample), history=True)
        self._declared.append(sub)
        return sub

    async def wait_alive(self, services: Sequence[str], timeout: float | None = None, count: int = 1) -> set[str]:
        """Wait until ``count`` instances of each of ``services`` hold their liveliness token; the
        services still missing when ``timeout`` seconds pass (empty when all are there)."""
        alive: dict[str, set[str]] = {s: set() for s in services}
        ev = asyncio.Event()

        def missing() -> set[str]:
            return {s for s, inst in alive.items() if len(inst) < count}

        def on_change(key: str, up: bool) -> None:
            pk = self.keys.parse(key)
            if pk.service in alive:
                (alive[pk.service].add if up else alive[pk.service].discard)(pk.instance)
                if not missing():
                    ev.set()

        subs = [self.watch_alive(self.keys.alive_of(s), on_change) for s in services]
        try:
            if missing():
                await _set_within(ev, timeout)
        finally:
            for sub in subs:
                sub.undeclare()
                self._declared.remove(sub)
        return missing()

    async def wait_gone(self, key_expr: str, timeout: float | None = None) -> bool:
        """Wait until no liveliness token matches ``key_expr``; False if one still does after
        ``timeout`` seconds."""
        held: set[str] = set()
        ev = asyncio.Event()

        def on_change(key: str, up: bool) -> None:
            (held.add if up else held.discard)(key)
            if not held:
                ev.set()

        sub = self.watch_alive(key_expr, on_change)  # the tokens held now come first, then changes
        try:
            held.update(await self.alive_now(key_expr))  # complete, where the watch's history may lag
            return not held or await _set_within(ev, timeout)
        finally:
            sub.undeclare()
            self._declared.remove(sub)

    async def alive_now(self, key_expr: str, timeout: float = 5.0) -> list[str]:
        """The keys of the liveliness tokens matching ``key_expr`` held now (a liveliness query:
        complete when it returns, where a subscriber's history comes in its own time)."""
        replies, _ = await self._replies(lambda h: self.session.liveliness().get(key_expr, h, timeout=timeout))
        return sorted({key for key, _ in replies})

    def declare_token(self, key: str) -> Any:
        token = self.session.liveliness().declare_token(key)
        self._declared.append(token)
        self._tokens += 1
        return token

    def _answer_sync(self) -> Any:
        """This session's ``@sync`` queryable: an empty reply at once, on the Zenoh thread that
        received the query, so after every sample that thread received before it (each handed
        to the bridge already: :meth:`listen`, :meth:`watch_alive`)."""
        key = self.keys.sync(str(self.session.zid()))

        def on_query(query: zenoh.Query) -> None:  # on a zenoh thread
            try:
                query.reply(key, b"")
            except Exception as err:  # a session closing under it: the querier's timeout tells
                log.debug("sync reply: %s", err)

        return self.session.declare_queryable(key, _direct(on_query))

    async def sync(self, timeout: float = SYNC_TIMEOUT_S) -> int:
        """Ask every other session's ``@sync`` queryable, once at each priority this bus published
        at (each priority is a queue of its own on a link): when it returns, what this bus put
        before it has reached every peer that replied. The number of replies (at most ``timeout``
        s each)."""
        streams = self._qos_used or {Qos.CONTROL}  # (each Qos its own priority)

        def query(prio: zenoh.Priority) -> Awaitable[tuple[list[tuple[str, bytes]], list[str]]]:
            return self._replies(lambda h: self.session.get(
                self.keys.all_sync, h, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                timeout=timeout, priority=prio, congestion_control=zenoh.CongestionControl.BLOCK,
                allowed_destination=zenoh.Locality.REMOTE,
            ))  # fmt: skip

        answers = await asyncio.gather(*(query(q.value[1]) for q in streams))
        return min(len(replies) for replies, _ in answers)

    # -- queries -------------------------------------------------------------------------------
    def queryable(self, key_expr: str, handler: QueryHandler) -> Any:
        """Answer queries on ``key_expr`` with ``await handler(key, parameters)`` -> replies
        ``[(key, payload)]``; an exception becomes an error reply naming it."""
        loop = self.loop

        def start(query: zenoh.Query) -> None:  # on the event loop
            task = loop.create_task(self._answer(query, handler))
            self._query_tasks.add(task)
            task.add_done_callback(self._query_tasks.discard)

        def on_query(query: zenoh.Query) -> None:  # on a zenoh thread
            self.bridge.call(start, query)

        q = self.session.declare_queryable(key_expr, on_query)
        self._declared.append(q)
        return q

    async def _answer(self, query: zenoh.Query, handler: QueryHandler) -> None:
        try:
            params = dict(_params(query.parameters))
            replies = await handler(str(query.key_expr), params)
            for key, payload in replies:
                query.reply(key, payload)
        except Exception as err:  # a handler's failure is the querier's answer, not our crash
            log.warning("query %s failed: %s", query.selector, err)
            query.reply_err(str(err).encode())
        finally:
            query.drop()  # type: ignore[no-untyped-call]

    async def get(self, selector: str, timeout: float = 5.0) -> list[tuple[str, bytes]]:
        """Replies to a query on ``selector`` (``key?param=value``): ``[(key, payload)]``; error
        replies raise ``RuntimeError`` with their text."""
        replies, errors = await self._replies(lambda h: self.session.get(selector, h, timeout=timeout))
        if errors and not replies:
            msg = f"query {selector}: {'; '.join(errors)}"
            raise RuntimeError(msg)
        return replies

    async def _replies(self, start: Callable[[Any], Any]) -> tuple[list[tuple[str, bytes]], list[str]]:
        """Every reply of the query ``start(handler)`` sends, once Zenoh says there are no more:
        ``[(key, payload)]`` and the error replies' texts (gathered on the loop, in order)."""
        bridge = self.bridge
        fut: asyncio.Future[None] = self.loop.create_future()
        replies: list[tuple[str, bytes]] = []
        errors: list[str] = []

        def on_reply(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                item = (str(reply.ok.key_expr), reply.ok.payload.to_bytes())
                bridge.call(replies.append, item)
            elif reply.err is not None:
                bridge.call(errors.append, reply.err.payload.to_string())

        def finish() -> None:
            if not fut.done():
                fut.set_result(None)

        def on_done() -> None:  # also after the loop closed (a query cancelled, then the session closed)
            bridge.call(finish)

        start(zenoh.handlers.Callback(on_reply, drop=on_done))
        await fut
        return replies, errors

    # -- lifecycle -----------------------------------------------------------------------------
    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._tokens:  # the others react to its token's end: what it put goes first
            try:
                await self.sync()
            except Exception as err:  # a session already failing: its token goes as it can
                log.warning("sync before close: %s", err)
        for task in list(self._query_tasks):
            task.cancel()
        for obj in reversed(self._declared):
            try:
                obj.undeclare()
            except Exception as err:  # already gone with a closed session
                log.debug("undeclare: %s", err)
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except Exception as err:
                log.debug("undeclare publisher: %s", err)
        await asyncio.to_thread(self.session.close)


def _direct(callback: Callable[[Any], None]) -> Any:
    """``callback`` run on the Zenoh thread that received the sample, in that thread's order."""
    return zenoh.handlers.Callback(callback, indirect=False)


def _params(parameters: Any) -> Iterator[tuple[str, str]]:
    text = str(parameters)
    for part in text.split(";"):
        if part:
            k, _, v = part.partition("=")
            yield k, v
