"""Settings of the map manager (``[mapper]``, ``SEMMAP_MAPPER_*``, ``semmap run mapper --...``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from common.config import ConfigError, check_bounds
from common.files import output_folder_problem

FUSIONS = ("union", "evidence")


@dataclass(frozen=True, kw_only=True)
class MapperSettings:
    out: str = field(default="map_out", metadata={"help": "folder for <label>.kml, <label>.geojson and the journal"})
    fusion: str = field(default="evidence", metadata={"help": "fusion rule", "choices": list(FUSIONS)})
    origin: str = field(default="", metadata={"help": "local metric frame origin LAT,LON,H (default: first region)"})
    cell_m: float = field(default=1.0, metadata={"help": "evidence: ground cell size, metres"})
    p_hit: float = field(default=0.65, metadata={"help": "evidence: P(crowd) a frame that saw crowd in a cell gives"})
    p_miss: float = field(default=0.35, metadata={"help": "evidence: P(crowd) a frame that saw the cell empty gives"})
    clamp: float = field(default=3.5, metadata={"help": "evidence: log-odds clamped to +-this"})
    simplify_m: float = field(
        default=0.5, metadata={"help": "map polygons simplified to this tolerance, metres (0: not simplified)"}
    )
    min_area_m2: float = field(
        default=4.0, metadata={"help": "map polygons smaller than this, m2, are dropped (0: keep all)"}
    )
    publish_interval_s: float = field(default=0.25, metadata={"help": "MapState put at most this often, s"})
    write_interval_s: float = field(default=1.0, metadata={"help": "KML/GeoJSON rewritten at most this often, s"})
    snapshot_every: int = field(default=500, metadata={"help": "snapshot the state every N journal records"})
    fsync: bool = field(default=True, metadata={"help": "fsync the journal after every record"})
    journal: bool = field(default=True, metadata={"help": "persist accepted updates (journal + snapshots)"})
    history: int = field(
        default=1000,
        metadata={
            "help": "Regions fetched per drone and label from the projectors' caches at start, after losses (0: none)"
        },
    )
    max_extent_m: float = field(
        default=4000.0,
        metadata={"help": "a region that would stretch the map beyond this, m east-west or north-south, is refused"},
    )
    queue: int = field(default=10_000, metadata={"help": "regions queued at most"})

    def __post_init__(self) -> None:
        if why := output_folder_problem(self.out):  # mkdir said "[Errno 17] File exists" once the bus was up
            raise ConfigError(f"mapper.out {self.out!r}: {why}")
        if self.fusion not in FUSIONS:
            raise ConfigError(f"mapper.fusion must be one of {', '.join(FUSIONS)}, got {self.fusion!r}")
        if not (0.0 < self.p_miss < 0.5 < self.p_hit < 1.0):
            raise ConfigError(
                f"mapper.p_miss and mapper.p_hit must be 0 < p_miss < 0.5 < p_hit < 1, got {self.p_miss}, {self.p_hit}"
            )
        for name in ("cell_m", "clamp", "publish_interval_s", "write_interval_s", "max_extent_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"mapper.{name} must be a positive number, got {v!r}")
        check_bounds("mapper", self, at_least={"simplify_m": 0, "min_area_m2": 0, "snapshot_every": 1, "history": 0,
                                               "queue": 1})  # fmt: skip
        if self.origin:
            self.origin_tuple()

    def origin_tuple(self) -> tuple[float, float, float]:
        try:
            parts = [float(x) for x in self.origin.split(",")]
        except ValueError:
            parts = []
        if len(parts) != 3 or not all(math.isfinite(p) for p in parts):
            raise ConfigError(f"mapper.origin must be LAT,LON,H, got {self.origin!r}")
        return parts[0], parts[1], parts[2]
