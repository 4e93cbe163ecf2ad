"""The :class:`Track`: one row per telemetry sample, in file order, in degrees and metres."""

from __future__ import annotations

import enum
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from common.choices import parse_member
from common.geodesy import HeightRef

from .errors import TelemetryError

__all__ = ["NO_STAMP", "Clock", "TelemetryFormat", "Track", "make_track"]

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

NO_STAMP = -1
"""``stamp_ns`` of a sample without an absolute time."""


class TelemetryFormat(enum.Enum):
    """Which parser read a file (``Track.format``); also the names ``read_track(format=...)`` takes."""

    GENERIC_CSV = "generic_csv"
    """semmap's own CSV (``common/sim/bundle.py::write_telemetry_csv``, :func:`~.csv.write_generic_csv`)."""
    DJI_SRT = "dji_srt"
    """DJI video subtitles, every generation (2017 ``GPS(..)`` lines to 2021+ ``[latitude: ..]`` blocks)."""
    DJI_FLIGHT_CSV = "dji_flight_csv"
    """A DJI flight record (``.txt``) exported to CSV (``OSD.latitude``, ``CUSTOM.updateTime`` ...)."""
    AIRDATA_CSV = "airdata_csv"
    """An Airdata UAV flight CSV export (``time(millisecond)``, ``datetime(utc)``, ``latitude`` ...)."""
    AIRSIM = "airsim"
    """An AirSim recording (``airsim_rec.txt``: tab-separated NED poses)."""
    ULOG = "ulog"
    """A PX4 ULog (``.ulg``)."""

    @classmethod
    def parse(cls, value: str | TelemetryFormat) -> TelemetryFormat:
        """Accept a member or its string value; name the bad value and the choices otherwise."""
        return parse_member(cls, value, "format", TelemetryError)


class Clock(enum.Enum):
    """What ``Track.stamp_ns`` counts."""

    UTC = "utc"
    """Nanoseconds since the Unix epoch, UTC."""
    LOCAL = "local"
    """The aircraft's local wall clock written without a zone (DJI SRT date lines, DJI CSV ``updateTime``),
    counted as if it were UTC. Pass ``utc_offset_s`` to :func:`read_track` to turn it into UTC."""
    SIM = "sim"
    """A simulator's clock in ns since the Unix epoch as the simulator counts it (AirSim: the host's
    wall clock at start, possibly scaled); not a real capture time."""
    NONE = "none"
    """The file has no absolute clock: every ``stamp_ns`` is -1."""


def _f64(name: str, value: object, n: int) -> F64:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (n,):
        msg = f"Track.{name} must have shape ({n},), got {arr.shape}"
        raise TelemetryError(msg)
    return arr


@dataclass(frozen=True, eq=False)
class Track:
    """Telemetry samples of one file, one row per sample (block, record) in file order.

    Every array has shape (N,). Units are degrees and metres; NaN marks a value the sample lacks.

    - ``t_video``: seconds on the video's clock (a subtitle's start time; from the recording flag or a
      given video start for logs, see :mod:`.sync`); NaN where the file has none.
    - ``stamp_ns``: int64 ns since the Unix epoch on the clock named by ``clock``; -1 where none.
    - ``lat``, ``lon``: WGS84 degrees; NaN where the sample has no fix.
    - ``alt``: metres above ``alt_ref`` (one reference for the whole track).
    - ``rel_alt``: metres above the take-off point (DJI ``rel_alt``, ``H``, ``OSD.height``); NaN where absent.
    - ``yaw``, ``pitch``, ``roll``: degrees, drone convention: yaw clockwise from north, pitch 0 = horizon
      and -90 = nadir, roll positive = right side down. The gimbal's, unless ``attitude_of`` says "body".
    - ``focal_mm35``: 35 mm-equivalent focal length including digital zoom (mm); NaN where absent.
    - ``format``: the parser that read the file; ``clock``: what ``stamp_ns`` counts; ``utc_offset_s``:
      the offset added to a local clock to get UTC when the caller gave one (then ``clock`` is UTC).
    - ``attitude_of``: "gimbal" (the camera's gimbal) or "body" (the vehicle: AirSim, ULog).
    - ``warnings``: what was skipped, repaired or assumed while reading (a truncated last block dropped,
      how ``t_video`` was derived, a height that looks wrong), one sentence each.
    - ``source``: the file read (None for a track built in memory).
    """

    t_video: F64
    stamp_ns: I64
    lat: F64
    lon: F64
    alt: F64
    alt_ref: HeightRef
    rel_alt: F64
    yaw: F64
    pitch: F64
    roll: F64
    focal_mm35: F64
    format: TelemetryFormat
    clock: Clock
    utc_offset_s: float | None = None
    attitude_of: str = "gimbal"
    warnings: tuple[str, ...] = ()
    source: Path | None = field(default=None)

    FLOAT_FIELDS: ClassVar[tuple[str, ...]] = (
        "t_video",
        "lat",
        "lon",
        "alt",
        "rel_alt",
        "yaw",
        "pitch",
        "roll",
        "focal_mm35",
    )

    def __post_init__(self) -> None:
        stamp = np.asarray(self.stamp_ns)
        if stamp.ndim != 1 or not np.issubdtype(stamp.dtype, np.integer):
            msg = f"Track.stamp_ns must be a 1-D integer array, got {stamp.dtype} of shape {stamp.shape}"
            raise TelemetryError(msg)
        n = int(stamp.shape[0])
        object.__setattr__(self, "stamp_ns", stamp.astype(np.int64, copy=False))
        for name in self.FLOAT_FIELDS:
            object.__setattr__(self, name, _f64(name, getattr(self, name), n))
        object.__setattr__(self, "alt_ref", HeightRef.parse(self.alt_ref))
        object.__setattr__(self, "format", TelemetryFormat.parse(self.format))
        object.__setattr__(self, "clock", Clock(self.clock))
        if self.attitude_of not in ("gimbal", "body"):
            msg = f"Track.attitude_of must be 'gimbal' or 'body', got {self.attitude_of!r}"
            raise TelemetryError(msg)
        if self.clock is Clock.NONE and np.any(self.stamp_ns != NO_STAMP):
            msg = "Track.clock is 'none' but stamp_ns holds times"
            raise TelemetryError(msg)

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])

    @property
    def has_fix(self) -> NDArray[np.bool_]:
        """(N,) bool: the samples with a position (finite lat and lon)."""
        return np.isfinite(self.lat) & np.isfinite(self.lon)

    def takeoff_height(self) -> float:
        """Height of the take-off point above ``alt_ref`` (metres): first fix with both ``alt`` and
        ``rel_alt``, ``alt - rel_alt``; NaN where no sample has both."""
        ok = np.flatnonzero(self.has_fix & np.isfinite(self.alt) & np.isfinite(self.rel_alt))
        if ok.size == 0:
            return float("nan")
        i = int(ok[0])
        return float(self.alt[i] - self.rel_alt[i])


def make_track(
    columns: Mapping[str, Sequence[float] | F64],
    stamp_ns: Sequence[int] | I64,
    *,
    alt_ref: HeightRef,
    format: TelemetryFormat,
    clock: Clock,
    warnings: Sequence[str] = (),
    source: Path | None = None,
    attitude_of: str = "gimbal",
) -> Track:
    """A :class:`Track` from per-field columns (``t_video``, ``lat``, ...); a field not given is all NaN."""
    unknown = set(columns) - set(Track.FLOAT_FIELDS)
    if unknown:
        msg = f"make_track: unknown column(s) {sorted(unknown)}"
        raise TelemetryError(msg)
    stamps = np.asarray(stamp_ns, dtype=np.int64)
    n = stamps.shape[0]
    arrays = {
        k: np.asarray(columns[k], dtype=np.float64) if k in columns else np.full(n, np.nan) for k in Track.FLOAT_FIELDS
    }
    if clock is not Clock.NONE and n and np.all(stamps == NO_STAMP):
        clock = Clock.NONE
    return Track(
        t_video=arrays["t_video"],
        stamp_ns=stamps,
        lat=arrays["lat"],
        lon=arrays["lon"],
        alt=arrays["alt"],
        alt_ref=alt_ref,
        rel_alt=arrays["rel_alt"],
        yaw=arrays["yaw"],
        pitch=arrays["pitch"],
        roll=arrays["roll"],
        focal_mm35=arrays["focal_mm35"],
        format=format,
        clock=clock,
        attitude_of=attitude_of,
        warnings=tuple(warnings),
        source=source,
    )
