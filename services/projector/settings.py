"""Settings of the projector (``[projector]``, ``SEMMAP_PROJECTOR_*``, ``semmap run projector --...``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from common.config import ConfigError, check_bounds
from common.limits import PARKED_BYTES
from services.clock import check_clock_settings, parse_drone_offsets


@dataclass(frozen=True, kw_only=True)
class ProjectorSettings:
    bundle: str = field(
        default="", metadata={"help": "take terrain, map origin and clock offset from this bundle (empty: none)"}
    )
    terrain: str = field(
        default="",
        metadata={"help": "terrain voxel grid: terrain.npz or an OctoMap .bt (empty: the bundle's, else flat ground)"},
    )
    origin: str = field(
        default="",
        metadata={"help": "the terrain's geographic origin: LAT,LON,H[,GEOID_N] (deg, m; --terrain without --bundle)"},
    )
    geoid_undulation: float = field(default=0.0, metadata={"help": "geoid height N (m) for amsl heights"})
    ground_h: float | None = field(
        default=None, metadata={"help": "without terrain: the ground's ellipsoidal height (default: from rel_alt)"}
    )
    clock_offset_s: float | None = field(
        default=None, metadata={"help": "telemetry clock minus video clock, s (default: the bundle's, else 0)"}
    )
    drone_clock_offsets: tuple[str, ...] = field(
        default=(), metadata={"help": "DRONE=SECONDS: a clock offset for one drone (overrides clock_offset_s)"}
    )
    threshold: float = field(
        default=0.5, metadata={"help": "a heatmap cell is the label where its probability p >= this, within (0, 1)"}
    )
    simplify_px: float = field(
        default=2.0, metadata={"help": "Ramer-Douglas-Peucker tolerance of the heatmap polygons, pixels (0: none)"}
    )
    densify_px: float = field(default=40.0, metadata={"help": "longest polygon edge before casting, pixels"})
    max_range_m: float = field(
        default=1000.0, metadata={"help": "a ray that hits no ground within this, metres, sees nothing"}
    )
    wait_s: float = field(default=2.0, metadata={"help": "longest wait for the telemetry sample after a frame, s"})
    max_gap_s: float = field(
        default=1.0, metadata={"help": "longest gap between the telemetry samples around a frame, s"}
    )
    keep_s: float = field(default=60.0, metadata={"help": "telemetry kept per drone, seconds"})
    flat_extent_m: float = field(
        default=1000.0, metadata={"help": "without terrain: half-size of the flat ground, metres"}
    )
    flat_resolution_m: float = field(
        default=1.0, metadata={"help": "without terrain: voxel size of the flat ground, metres"}
    )
    regions_history: int = field(
        default=1000,
        metadata={"help": "Regions kept per drone and label for a map manager that restarts or was cut off (0: none)"},
    )
    lossless: bool = field(default=False, metadata={"help": "refuse (and count) rather than drop heatmaps when full"})
    queue: int = field(default=0, metadata={"help": "heatmaps queued per drone (0: 8 live, 64 lossless)"})
    share: bool = field(default=True, metadata={"help": "share drones with the other live projectors"})
    handover_buffer: int = field(
        default=32, metadata={"help": "heatmaps kept per unassigned stream for a handover (0 is taken as 1)"}
    )
    handover_bytes: int = field(
        default=PARKED_BYTES,
        metadata={"help": "bytes of heatmaps kept for a handover, all streams together (the first kept goes first)"},
    )
    alive_delay_s: float = field(
        default=0.0, metadata={"help": "apply the others' liveliness changes this late, s (rehearses a slow network)"}
    )
    drone_idle_s: float = field(
        default=600.0,
        metadata={"help": "a drone that sent nothing for this long gives its place (one of 256) to a new one, s"},
    )

    def __post_init__(self) -> None:
        if not (math.isfinite(self.alive_delay_s) and self.alive_delay_s >= 0):
            raise ConfigError(f"projector.alive_delay_s must be a number >= 0, got {self.alive_delay_s!r}")
        if self.origin:
            self.origin_tuple()
        for name in ("wait_s", "max_gap_s", "keep_s", "max_range_m", "flat_extent_m", "flat_resolution_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"projector.{name} must be a positive number, got {v!r}")
        check_clock_settings("projector", self.clock_offset_s, self.drone_clock_offsets)
        check_bounds("projector", self, at_least={"simplify_px": 0, "regions_history": 0, "queue": 0,
                                                  "handover_buffer": 0, "handover_bytes": 0},
                     above={"densify_px": 0, "drone_idle_s": 0})  # fmt: skip
        if self.drone_idle_s <= self.wait_s:  # (its heatmaps waiting are no input of the drone's)
            raise ConfigError(f"projector.drone_idle_s must be longer than projector.wait_s ({self.wait_s!r} s): "
                              f"a drone whose heatmaps wait for its telemetry would give its place back while they "
                              f"wait, got {self.drone_idle_s!r}")  # fmt: skip
        if not 0.0 < self.threshold < 1.0:
            raise ConfigError(f"projector.threshold must be within (0, 1), got {self.threshold!r}")

    def origin_tuple(self) -> tuple[float, float, float, float]:
        try:
            parts = [float(x) for x in self.origin.split(",")]
        except ValueError:
            parts = []
        if len(parts) not in (3, 4) or not all(math.isfinite(p) for p in parts):
            raise ConfigError(f"projector.origin must be LAT,LON,H[,GEOID_N], got {self.origin!r}")
        return parts[0], parts[1], parts[2], parts[3] if len(parts) == 4 else self.geoid_undulation

    def offsets(self) -> dict[str, float]:
        return parse_drone_offsets("projector", self.drone_clock_offsets)

    @property
    def queue_size(self) -> int:
        return self.queue or (64 if self.lossless else 8)
