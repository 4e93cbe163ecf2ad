"""The telemetry clock against the video clock, per drone: telemetry time = a frame's ``stamp_ns``
(video clock) + the drone's offset. One rule for every service that looks up a frame's telemetry:
the projector for its pose, the analyzer for its inference scale.

The offset of a drone is, first to last: ``DRONE=SECONDS`` in ``drone_clock_offsets``,
``clock_offset_s``, the ``clock.offset_s`` of the flight bundle given, 0.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from common.config import ConfigError
from common.keys import KeyExprError, check_name

__all__ = ["ClockOffsets", "check_clock_settings", "parse_drone_offsets"]


def parse_drone_offsets(section: str, items: Iterable[str]) -> dict[str, float]:
    """``DRONE=SECONDS`` entries -> {drone: seconds}; a :class:`ConfigError` naming ``section`` and
    the entry for anything else."""
    out: dict[str, float] = {}
    for item in items:
        drone, sep, value = item.partition("=")
        try:
            seconds = float(value)
        except ValueError:
            seconds = math.nan
        if not sep or not drone or not math.isfinite(seconds):
            raise ConfigError(f"{section}.drone_clock_offsets entries must be DRONE=SECONDS, got {item!r}")
        try:  # a drone id no key can carry would never match a drone: the offset silently unused
            check_name("drone", drone)
        except KeyExprError as err:
            raise ConfigError(f"{section}.drone_clock_offsets entry {item!r}: {err}") from None
        out[drone] = seconds
    return out


def check_clock_settings(section: str, clock_offset_s: float | None, drone_clock_offsets: Iterable[str]) -> None:
    """A :class:`ConfigError` naming ``section``'s field for a clock offset that is not a number or
    a ``drone_clock_offsets`` entry that is not ``DRONE=SECONDS``."""
    parse_drone_offsets(section, drone_clock_offsets)
    if clock_offset_s is not None and not math.isfinite(clock_offset_s):
        raise ConfigError(f"{section}.clock_offset_s must be a number, got {clock_offset_s!r}")


@dataclass(frozen=True)
class ClockOffsets:
    """Telemetry clock minus video clock (ns): ``default_ns`` for any drone, ``drones_ns`` for some."""

    default_ns: int = 0
    drones_ns: Mapping[str, int] = field(default_factory=dict)

    @classmethod
    def resolve(
        cls,
        section: str,
        *,
        bundle: str = "",
        clock_offset_s: float | None = None,
        drone_clock_offsets: Iterable[str] = (),
    ) -> ClockOffsets:
        """The offsets a service's settings give (reads the bundle's ``clock.offset_s`` when it is
        named and ``clock_offset_s`` is not)."""
        offset = clock_offset_s
        if offset is None and bundle:
            from common.bundle import load_bundle

            offset = load_bundle(bundle).clock_offset_s
        drones = parse_drone_offsets(section, drone_clock_offsets)
        return cls(round((offset or 0.0) * 1e9), {d: round(v * 1e9) for d, v in drones.items()})

    def of(self, drone: str) -> int:
        """The drone's offset, ns."""
        return self.drones_ns.get(drone, self.default_ns)

    def telemetry_ns(self, drone: str, video_stamp_ns: int) -> int:
        """The telemetry clock's time of the drone's frame stamped ``video_stamp_ns``."""
        return video_stamp_ns + self.of(drone)
