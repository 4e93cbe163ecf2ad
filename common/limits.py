"""How many drones and labels a service keeps state for.

Drone ids and labels come from the keys and the messages, that is from the network. A service keeps
state per drone (a telemetry buffer, a camera, the share's streams, a publisher per key) and per
label (a fused map and its files, a publisher with a cache): without a bound, a publisher inventing
ids (or a buggy one, numbering its drones) grew it for as long as new names came. So a service takes
the first :data:`MAX_DRONES` drones and :data:`MAX_LABELS` labels it sees; an input naming one more
is dropped, counted ``<stream>.dropped.too_many_drones`` (``too_many_labels``), with one warning.
``MAX_DRONES * MAX_LABELS`` is :data:`~common.messages.MAX_STREAMS`, so a share view can name every
stream.

A limit with ``idle_s`` gives a place back: when it is full and a new name comes, the name admitted
least recently gives its place to it if it has not been admitted for ``idle_s`` seconds (its
service's ``on_evict(name)`` drops that name's state; counted ``<kind>s.evicted``, logged). So a
ground station running for months with drones coming and going takes the 257th drone once one of
the 256 has gone quiet, where until 2026-12-24 every name kept its place until the service stopped
(``idle_s`` None: still so, for the mapper's drones and every label).

:data:`PARKED_BYTES` is the default bound on the bytes an instance parks for a handover, its
streams together (:class:`services.share.DroneShare`; ``handover_bytes`` of the analyzer and the
projector).
"""

from __future__ import annotations

import collections
import itertools
import logging
import time
from collections.abc import Callable

from .counters import Counters

__all__ = ["MAX_DRONES", "MAX_LABELS", "PARKED_BYTES", "NameLimit", "admit_all"]

log = logging.getLogger(__name__)

MAX_DRONES = 256  # drone ids a service keeps state for
MAX_LABELS = 16  # labels a service keeps state for (a label is a model: one or two in practice)
# payload bytes parked for a handover, all streams together: 16 frames of each of 255 drones not
# owned were 24 GiB of raw 1080p frames (3 GiB of JPEGs); 256 MiB are 40 raw frames, 300 JPEGs
PARKED_BYTES = 256 << 20


class NameLimit:
    """The names of one ``kind`` (``drone``, ``label``) a service keeps state for: the first
    ``limit`` it sees; with ``idle_s``, a name not admitted for that long (``clock``: seconds,
    monotonic) gives its place to a new one when the limit is full, the least recently admitted
    first, and ``on_evict(name)`` is called (once, after the name left) for the service to drop
    its state. Each admission is O(1) (an ordered dict, the least recent first)."""

    def __init__(
        self,
        service: str,
        kind: str,
        limit: int,
        counters: Counters,
        *,
        idle_s: float | None = None,
        on_evict: Callable[[str], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if idle_s is not None and not idle_s > 0:
            msg = f"{service}: the idle time of a {kind} must be > 0 s (None: never), got {idle_s!r}"
            raise ValueError(msg)
        self.service, self.kind, self.limit, self.counters = service, kind, limit, counters
        self.idle_s, self.on_evict, self.clock = idle_s, on_evict, clock
        # the names that may give their place back, with when each was last admitted: least recent first
        self._seen: collections.OrderedDict[str, float] = collections.OrderedDict()
        self._kept: set[str] = set()  # kept however long idle, whatever the limit (add)
        self._warned = False

    def admit(self, name: str, stream: str) -> bool:
        """Whether the service keeps state for ``name`` (taking a place, or that of a name idle for
        ``idle_s``); an input of ``stream`` naming one more than ``limit`` is to be dropped, and is
        counted ``<stream>.dropped.too_many_<kind>s`` here."""
        return self._take(name) or self._refused(name, stream)

    def _refused(self, name: str, stream: str) -> bool:
        """False, with the input of ``stream`` naming ``name`` counted and the first one warned of."""
        self.counters.inc(f"{stream}.dropped.too_many_{self.kind}s")
        if not self._warned:  # once: the counters keep the rest
            self._warned = True
            idle = "" if self.idle_s is None else f" (none of them idle for {self.idle_s:g} s)"
            log.warning("%s: %d %ss seen, the most it keeps state for%s: the inputs of %s %r and of any further "
                        "one are dropped (counted *.dropped.too_many_%ss)", self.service, self.limit, self.kind,
                        idle, self.kind, name, self.kind)  # fmt: skip
        return False

    def fits(self, name: str) -> bool:
        """Whether :meth:`admit` would keep ``name``, taking nothing, evicting nothing and counting
        nothing."""
        return name in self or self._to_evict(self.clock()) is not None

    def keeps(self, name: str) -> bool:
        """Whether the service keeps state for ``name``, taking it if there is room (or an idle
        name's place), with nothing counted but an eviction (for an input already dropped and
        counted for another reason)."""
        return self._take(name)

    def add(self, name: str) -> None:
        """Keep ``name`` whatever the limit and however long it stays idle (state the service
        already holds: recovered from disk, its own configuration)."""
        self._seen.pop(name, None)
        self._kept.add(name)

    def _take(self, name: str) -> bool:
        """Whether ``name`` is kept: admitted now (evicting idle names if need be), or before."""
        if name in self._kept:
            return True
        now = self.clock()
        if name in self._seen:
            self._seen[name] = now
            self._seen.move_to_end(name)
            return True
        n = self._to_evict(now)
        if n is None:
            return False
        for _ in range(n):
            self._evict(now)
        self._seen[name] = now
        return True

    def _to_evict(self, now: float) -> int | None:
        """How many names must give their place back for one more (0: there is room), or None if
        not enough have been idle for ``idle_s`` (or the limit has none)."""
        excess = len(self) + 1 - self.limit
        if excess <= 0:
            return 0
        if self.idle_s is None or excess > len(self._seen):
            return None
        # the least recent first: the excess-th is idle, so are those before it (one, but where add
        # took names beyond the limit)
        last = next(itertools.islice(self._seen.values(), excess - 1, None))
        return excess if now - last >= self.idle_s else None

    def _evict(self, now: float) -> None:
        name, last = self._seen.popitem(last=False)
        self.counters.inc(f"{self.kind}s.evicted")
        log.info("%s: %s %r idle for %.0f s gives its place to a new %s: its state is dropped (a later input "
                 "of it starts afresh)", self.service, self.kind, name, now - last, self.kind)  # fmt: skip
        if self.on_evict is not None:
            self.on_evict(name)

    def __contains__(self, name: object) -> bool:
        return name in self._seen or name in self._kept

    def __len__(self) -> int:
        return len(self._seen) + len(self._kept)


def admit_all(stream: str, *names: tuple[NameLimit, str]) -> bool:
    """Whether the service keeps state for every ``(limit, name)``: all are taken, or none is.

    An input naming a drone and a label (a heatmap, a region) that one of its limits refuses takes
    no place in the other: it is dropped, counted for the first limit that refuses, and the drone's
    place stays free for a drone whose inputs are kept. Call it once the input is known to be valid,
    so that a malformed message takes no place either. A name idle long enough gives its place only
    once every limit has room: an input refused evicts nothing.
    """
    for limit, name in names:
        if not limit.fits(name):
            # counted and warned there, not admitted again: by then a name of this limit may have
            # become idle enough, and it took a place while the others were asked nothing
            return limit._refused(name, stream)
    for limit, name in names:
        limit.admit(name, stream)
    return True
