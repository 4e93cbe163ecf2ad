"""Every Zenoh key expression of semmap is built and parsed here, and only here (DESIGN.md).

| key | publisher | payload |
|---|---|---|
| ``<root>/<drone>/camera/frame`` | sources | Frame |
| ``<root>/<drone>/telemetry/gps`` | sources | Gps |
| ``<root>/<drone>/telemetry/gimbal`` | sources | Gimbal |
| ``<root>/<drone>/telemetry/camera`` | sources | CameraInfo |
| ``<root>/<drone>/semantic/<label>/heatmap`` | analyzer | Heatmap |
| ``<root>/<drone>/semantic/<label>/regions`` | projector | Regions |
| ``<root>/map/<label>`` | mapper (put on change, and a queryable) | MapState |
| ``<root>/@alive/<service>/<instance>`` | every service (liveliness token) | - |
| ``<root>/@stats/<service>/<instance>`` | every service (queryable) | counters (msgpack map) |
| ``<root>/<drone>/@progress/<stage>`` | analyzer, projector, mapper | Progress |
| ``<root>/@share/<service>/<instance>`` | analyzer, projector (the last one kept for late joiners) | ShareView |
| ``<root>/@sync/<session>`` | every bus (queryable, answered on Zenoh's thread) | empty |

``<drone>``, ``<label>``, ``<service>`` and ``<instance>`` are ``[A-Za-z0-9_-]+``; a drone may not be
called ``map`` (it would share keys with the map). The root is one or more such chunks joined by
``/`` (``semmap`` by default). Chunks starting with ``@`` are Zenoh's verbatim chunks: no ``*``
matches them, so the bookkeeping keys never reach the data subscribers.
"""

from __future__ import annotations

import enum
import re
from dataclasses import dataclass

__all__ = [
    "DEFAULT_ROOT",
    "KeyExprError",
    "Keys",
    "ParsedKey",
    "Stream",
    "check_name",
    "intersects",
]

DEFAULT_ROOT = "semmap"
_NAME = re.compile(r"[A-Za-z0-9_-]+")
MAX_NAME = 64  # characters of a drone, label, service or instance name
_RESERVED_DRONES = frozenset({"map"})


class KeyExprError(ValueError):
    """A key expression or a name in one that is not valid (names the part and the value)."""


def intersects(expr: str, key: str) -> bool:
    """Whether key expression ``expr`` (wildcards allowed) matches some key that ``key`` matches."""
    import zenoh

    return bool(zenoh.KeyExpr(expr).intersects(zenoh.KeyExpr(key)))


def check_name(kind: str, value: str) -> str:
    """``value`` if it is a valid ``kind`` name (``[A-Za-z0-9_-]{1,64}``), else :class:`KeyExprError`."""
    if not isinstance(value, str) or not _NAME.fullmatch(value) or len(value) > MAX_NAME:
        shown = value if not isinstance(value, str) or len(value) <= 80 else value[:77] + "..."
        msg = f"{kind} must match [A-Za-z0-9_-]+ and be at most {MAX_NAME} characters, got {shown!r}"
        raise KeyExprError(msg)
    if kind == "drone" and value in _RESERVED_DRONES:
        msg = f"drone may not be called {value!r} (reserved for the map's keys)"
        raise KeyExprError(msg)
    return value


class Stream(enum.Enum):
    """What a key carries; ``Keys.parse`` tells which one a concrete key is."""

    FRAME = "frame"
    GPS = "gps"
    GIMBAL = "gimbal"
    CAMERA = "camera"
    HEATMAP = "heatmap"
    REGIONS = "regions"
    MAP = "map"
    PROGRESS = "progress"
    ALIVE = "alive"
    STATS = "stats"
    SHARE = "share"
    SYNC = "sync"


@dataclass(frozen=True)
class ParsedKey:
    """The parts of a concrete key: its stream and the names in it (empty where the key has none)."""

    stream: Stream
    drone: str = ""
    label: str = ""
    service: str = ""
    instance: str = ""
    stage: str = ""


_TELEMETRY = {"gps": Stream.GPS, "gimbal": Stream.GIMBAL, "camera": Stream.CAMERA}
_BOOKKEEPING = {"@alive": Stream.ALIVE, "@stats": Stream.STATS, "@share": Stream.SHARE}


@dataclass(frozen=True)
class Keys:
    """Key expressions under one root (``semmap`` unless configured)."""

    root: str = DEFAULT_ROOT

    def __post_init__(self) -> None:
        chunks = self.root.split("/")
        if not chunks or not all(_NAME.fullmatch(c) for c in chunks):
            msg = f"key root must be one or more [A-Za-z0-9_-]+ chunks joined by '/', got {self.root!r}"
            raise KeyExprError(msg)

    # -- concrete keys -------------------------------------------------------------------------
    def frame(self, drone: str) -> str:
        return f"{self.root}/{check_name('drone', drone)}/camera/frame"

    def gps(self, drone: str) -> str:
        return f"{self.root}/{check_name('drone', drone)}/telemetry/gps"

    def gimbal(self, drone: str) -> str:
        return f"{self.root}/{check_name('drone', drone)}/telemetry/gimbal"

    def camera_info(self, drone: str) -> str:
        return f"{self.root}/{check_name('drone', drone)}/telemetry/camera"

    def heatmap(self, drone: str, label: str) -> str:
        return f"{self.root}/{check_name('drone', drone)}/semantic/{check_name('label', label)}/heatmap"

    def regions(self, drone: str, label: str) -> str:
        return f"{self.root}/{check_name('drone', drone)}/semantic/{check_name('label', label)}/regions"

    def map(self, label: str) -> str:
        return f"{self.root}/map/{check_name('label', label)}"

    def alive(self, service: str, instance: str) -> str:
        return f"{self.root}/@alive/{check_name('service', service)}/{check_name('instance', instance)}"

    def stats(self, service: str, instance: str) -> str:
        return f"{self.root}/@stats/{check_name('service', service)}/{check_name('instance', instance)}"

    def sync(self, session: str) -> str:
        """The sync queryable of one Zenoh session (``session``: its id, hex)."""
        return f"{self.root}/@sync/{check_name('session', session)}"

    def share(self, service: str, instance: str) -> str:
        return f"{self.root}/@share/{check_name('service', service)}/{check_name('instance', instance)}"

    def progress(self, drone: str, stage: str) -> str:
        return f"{self.root}/{check_name('drone', drone)}/@progress/{check_name('stage', stage)}"

    # -- wildcards (what services subscribe to) --------------------------------------------------
    @property
    def all_frames(self) -> str:
        return f"{self.root}/*/camera/frame"

    @property
    def all_telemetry(self) -> str:
        return f"{self.root}/*/telemetry/*"

    @property
    def all_heatmaps(self) -> str:
        return f"{self.root}/*/semantic/*/heatmap"

    @property
    def all_regions(self) -> str:
        return f"{self.root}/*/semantic/*/regions"

    @property
    def all_maps(self) -> str:
        return f"{self.root}/map/*"

    @property
    def all_sync(self) -> str:
        return f"{self.root}/@sync/*"

    @property
    def all_stats(self) -> str:
        return f"{self.root}/@stats/**"

    def alive_of(self, service: str) -> str:
        """Liveliness tokens of every instance of ``service``."""
        return f"{self.root}/@alive/{check_name('service', service)}/*"

    def shares_of(self, service: str) -> str:
        """The ShareView records of every instance of ``service``."""
        return f"{self.root}/@share/{check_name('service', service)}/*"

    @property
    def all_alive(self) -> str:
        return f"{self.root}/@alive/**"

    def progress_of(self, drone: str | None = None) -> str:
        """Progress of every stage, for one drone or (``None``) all drones."""
        d = "*" if drone is None else check_name("drone", drone)
        return f"{self.root}/{d}/@progress/*"

    def progress_of_stage(self, stage: str) -> str:
        """Progress of one stage, for every drone."""
        return f"{self.root}/*/@progress/{check_name('stage', stage)}"

    # -- parsing ---------------------------------------------------------------------------------
    def parse(self, key: str) -> ParsedKey:
        """The stream and names of a concrete key under this root; :class:`KeyExprError` otherwise."""
        prefix = self.root + "/"
        if not key.startswith(prefix):
            msg = f"key {key!r} is not under the root {self.root!r}"
            raise KeyExprError(msg)
        parts = key[len(prefix) :].split("/")
        try:
            return self._parse_parts(parts)
        except KeyExprError as err:
            msg = f"key {key!r}: {err}"
            raise KeyExprError(msg) from None

    def drone_of(self, key: str) -> str:
        """The drone a concrete key under this root names; ``""`` for a key that names none (a map's,
        a service's, another root's): what a consumer groups a drone's items by (the bus's cached
        publishers, an intake's holds and room notices)."""
        try:
            return self.parse(key).drone
        except KeyExprError:
            return ""

    def _parse_parts(self, p: list[str]) -> ParsedKey:
        n = len(p)
        if n == 2 and p[0] == "map":
            return ParsedKey(Stream.MAP, label=check_name("label", p[1]))
        if n == 3 and p[0] in _BOOKKEEPING:
            stream = _BOOKKEEPING[p[0]]
            return ParsedKey(stream, service=check_name("service", p[1]), instance=check_name("instance", p[2]))
        if n == 2 and p[0] == "@sync":
            return ParsedKey(Stream.SYNC, instance=check_name("session", p[1]))
        if n == 3 and p[1] == "camera" and p[2] == "frame":
            return ParsedKey(Stream.FRAME, drone=check_name("drone", p[0]))
        if n == 3 and p[1] == "telemetry" and p[2] in _TELEMETRY:
            return ParsedKey(_TELEMETRY[p[2]], drone=check_name("drone", p[0]))
        if n == 3 and p[1] == "@progress":
            return ParsedKey(Stream.PROGRESS, drone=check_name("drone", p[0]), stage=check_name("stage", p[2]))
        if n == 4 and p[1] == "semantic" and p[3] in ("heatmap", "regions"):
            stream = Stream.HEATMAP if p[3] == "heatmap" else Stream.REGIONS
            return ParsedKey(stream, drone=check_name("drone", p[0]), label=check_name("label", p[2]))
        msg = "not a semmap key"
        raise KeyExprError(msg)
