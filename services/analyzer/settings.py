"""Settings of the analyzer (section ``[analyzer]``, ``SEMMAP_ANALYZER_*``, ``semmap run analyzer --...``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from common.bus import MAX_BYTES
from common.config import ConfigError, check_bounds
from common.files import output_folder_problem
from common.keys import check_name
from common.limits import PARKED_BYTES
from common.model.layers import BACKENDS
from common.model.views import VIEWS
from services.clock import check_clock_settings


@dataclass(frozen=True, kw_only=True)
class AnalyzerSettings:
    models: tuple[str, ...] = field(
        default=("crowd=",), metadata={"help": "LABEL=WEIGHTS pairs, one per model (empty weights: the shipped ones)"}
    )
    lossless: bool = field(default=False, metadata={"help": "refuse (and count) rather than drop frames when full"})
    queue: int = field(default=0, metadata={"help": "frames queued per drone (0: 2 live, 32 lossless)"})
    queue_bytes: int = field(default=MAX_BYTES, metadata={"help": "bytes of frames queued, all drones together"})
    batch: int = field(default=1, metadata={"help": "frames of different drones run in one pass, at most"})
    bundle: str = field(default="", metadata={"help": "take the telemetry clock offset from this bundle (empty: none)"})
    clock_offset_s: float | None = field(
        default=None, metadata={"help": "telemetry clock minus video clock, s (default: the bundle's, else 0)"}
    )
    drone_clock_offsets: tuple[str, ...] = field(
        default=(), metadata={"help": "DRONE=SECONDS: a clock offset for one drone (overrides clock_offset_s)"}
    )
    scale: str = field(
        default="telemetry",
        metadata={"help": "inference scale: telemetry (aims at --target-gsd), default (--max-side) or a factor 0.05-2"},
    )
    target_gsd: float = field(default=0.12, metadata={"help": "ground sampling distance (m/px) the scale aims at"})
    max_side: int = field(
        default=700,
        metadata={"help": "longest side of the working image at the default scale (also without telemetry), pixels"},
    )
    threads: int = field(default=0, metadata={"help": "torch threads (0: torch's default)"})
    nice: int = field(
        default=10, metadata={"help": "niceness added to the detector's threads (0: none): inference yields to I/O"}
    )
    backend: str = field(
        default="auto",
        metadata={"help": "detector backend: auto (the fastest measured correct here), eager, compile, onnx, int8",
                  "choices": ["auto", "eager", "compile", "onnx", "int8"]},
    )  # fmt: skip
    bf16: str = field(
        default="auto", metadata={"help": "bf16 autocast: auto, on or off", "choices": ["auto", "on", "off"]}
    )
    share: bool = field(default=True, metadata={"help": "share drones with the other live analyzers (rendezvous hash)"})
    handover_buffer: int = field(
        default=16, metadata={"help": "frames kept per unassigned drone for a handover (0 is taken as 1)"}
    )
    handover_bytes: int = field(
        default=PARKED_BYTES,
        metadata={"help": "bytes of frames kept for a handover, all drones together (the first kept goes first)"},
    )
    alive_delay_s: float = field(
        default=0.0, metadata={"help": "apply the others' liveliness changes this late, s (rehearses a slow network)"}
    )
    drone_idle_s: float = field(
        default=600.0,
        metadata={"help": "a drone that sent nothing for this long gives its place (one of 256) to a new one, s"},
    )
    overlay_port: int = field(
        default=0, metadata={"help": "serve the newest frame + heatmap as MJPEG on this TCP port (0: no server)"}
    )
    overlay_dir: str = field(
        default="", metadata={"help": "write the newest frame + heatmap as PNGs in this folder (empty: none)"}
    )
    views: int = field(
        default=1, metadata={"help": "turns and mirrorings of each frame averaged: 1, 2, 4 or 8 (that many passes)"}
    )
    heatmap_cache: str = field(
        default="",
        metadata={
            "help": "keep heatmaps in this folder by network input and reuse them (a flight mapped again; empty: none)"
        },
    )

    def __post_init__(self) -> None:
        if not (math.isfinite(self.alive_delay_s) and self.alive_delay_s >= 0):
            raise ConfigError(f"analyzer.alive_delay_s must be a number >= 0, got {self.alive_delay_s!r}")
        for m in self.models:
            label, sep, _ = m.partition("=")
            if not sep:
                raise ConfigError(f"analyzer.models entries must be LABEL=WEIGHTS, got {m!r}")
            try:
                check_name("label", label)
            except ValueError as err:
                raise ConfigError(f"analyzer.models: {err}") from None
        check_clock_settings("analyzer", self.clock_offset_s, self.drone_clock_offsets)
        for name in ("overlay_dir", "heatmap_cache"):  # a file in the way failed each write, frame after frame
            folder = getattr(self, name)
            if folder and (why := output_folder_problem(folder)):
                raise ConfigError(f"analyzer.{name} {folder!r}: {why}")
        if self.scale not in ("telemetry", "default"):
            try:
                s = float(self.scale)
            except ValueError:
                raise ConfigError(
                    f"analyzer.scale must be telemetry, default or a number, got {self.scale!r}"
                ) from None
            if not 0.05 <= s <= 2.0:
                raise ConfigError(f"analyzer.scale must be within [0.05, 2], got {self.scale!r}")
        if self.backend not in ("auto", *BACKENDS):
            raise ConfigError(f"analyzer.backend must be auto, eager, compile, onnx or int8, got {self.backend!r}")
        if self.bf16 not in ("auto", "on", "off"):
            raise ConfigError(f"analyzer.bf16 must be auto, on or off, got {self.bf16!r}")
        check_bounds("analyzer", self, at_least={"max_side": 64, "threads": 0, "queue": 0, "queue_bytes": 1, "batch": 1,
                                                 "handover_buffer": 0, "handover_bytes": 0},
                     above={"drone_idle_s": 0})  # fmt: skip
        if not 0 <= self.nice <= 19:
            raise ConfigError(f"analyzer.nice must be within [0, 19], got {self.nice}")
        if self.views not in VIEWS:
            raise ConfigError(f"analyzer.views must be 1, 2, 4 or 8, got {self.views!r}")
        if not 0 <= self.overlay_port <= 65535:
            raise ConfigError(f"analyzer.overlay_port must be a TCP port, got {self.overlay_port}")

    @property
    def queue_size(self) -> int:
        return self.queue or (32 if self.lossless else 2)

    def model_list(self) -> list[tuple[str, str]]:
        return [(m.partition("=")[0], m.partition("=")[2]) for m in self.models]
