"""How many drones and labels a service keeps state for.

Drone ids and labels come from the keys and the messages, that is from the network. A service keeps
state per drone (a telemetry buffer, a camera, the share's streams, a publisher per key) and per
label (a fused map and its files, a publisher with a cache): without a bound, a publisher inventing
ids (or a buggy one, numbering its drones) grew it for as long as new names came. So a service takes
the first :data:`MAX_DRONES` drones and :data:`MAX_LABELS` labels it sees and keeps them until it
stops; an input naming one more is dropped, counted ``<stream>.dropped.too_many_drones``
(``too_many_labels``), with one warning. ``MAX_DRONES * MAX_LABELS`` is
:data:`~common.messages.MAX_STREAMS`, so a share view can name every stream.

:data:`PARKED_BYTES` is the default bound on the bytes an instance parks for a handover, its
streams together (:class:`services.share.DroneShare`; ``handover_bytes`` of the analyzer and the
projector).
"""

from __future__ import annotations

import logging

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
    ``limit`` it sees."""

    def __init__(self, service: str, kind: str, limit: int, counters: Counters) -> None:
        self.service, self.kind, self.limit, self.counters = service, kind, limit, counters
        self._names: set[str] = set()
        self._warned = False

    def admit(self, name: str, stream: str) -> bool:
        """Whether the service keeps state for ``name``; an input of ``stream`` naming one more than
        ``limit`` is to be dropped, and is counted ``<stream>.dropped.too_many_<kind>s`` here."""
        if name in self._names:
            return True
        if len(self._names) < self.limit:
            self._names.add(name)
            return True
        self.counters.inc(f"{stream}.dropped.too_many_{self.kind}s")
        if not self._warned:  # once: the counters keep the rest
            self._warned = True
            log.warning("%s: %d %ss seen, the most it keeps state for: the inputs of %s %r and of any further "
                        "one are dropped (counted *.dropped.too_many_%ss)", self.service, self.limit, self.kind,
                        self.kind, name, self.kind)  # fmt: skip
        return False

    def fits(self, name: str) -> bool:
        """Whether :meth:`admit` would keep ``name``, taking nothing and counting nothing."""
        return name in self._names or len(self._names) < self.limit

    def keeps(self, name: str) -> bool:
        """Whether the service keeps state for ``name``, taking it if there is room, with nothing
        counted (for an input already dropped and counted for another reason)."""
        if name not in self._names and len(self._names) < self.limit:
            self._names.add(name)
        return name in self._names

    def add(self, name: str) -> None:
        """Keep ``name`` whatever the limit (state the service already holds: recovered from disk,
        its own configuration)."""
        self._names.add(name)

    def __contains__(self, name: object) -> bool:
        return name in self._names

    def __len__(self) -> int:
        return len(self._names)


def admit_all(stream: str, *names: tuple[NameLimit, str]) -> bool:
    """Whether the service keeps state for every ``(limit, name)``: all are taken, or none is.

    An input naming a drone and a label (a heatmap, a region) that one of its limits refuses takes
    no place in the other: it is dropped, counted for the first limit that refuses, and the drone's
    place stays free for a drone whose inputs are kept. Call it once the input is known to be valid,
    so that a malformed message takes no place either.
    """
    for limit, name in names:
        if not limit.fits(name):
            return limit.admit(name, stream)  # refused: counted and warned there
    for limit, name in names:
        limit.admit(name, stream)
    return True
