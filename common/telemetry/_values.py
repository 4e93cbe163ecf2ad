"""Small value parsers shared by the text formats: every failure names file, line, field and value."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from common.messages import ALT_RANGE_M, REL_ALT_RANGE_M, TILT_RANGE_DEG, YAW_RANGE_DEG

from .errors import TelemetryParseError

__all__ = [
    "MAX_STAMP_NS",
    "RANGES",
    "check_column",
    "check_lat_lon",
    "check_range",
    "check_stamp",
    "parse_float",
    "parse_int",
]

MAX_STAMP_NS = 2**63 - 1
"""The last ns an int64 ``stamp_ns`` holds (2262-04-11)."""

_NAN_WORDS = frozenset({"", "nan", "n/a", "na", "none", "null", "-"})


def parse_float(text: str, *, path: Path, line: int, name: str, blank_ok: bool = True) -> float:
    """A decimal number -> float; blank / ``nan`` / ``n/a`` -> NaN when ``blank_ok``; inf is refused."""
    s = text.strip()
    if s.lower() in _NAN_WORDS:
        if blank_ok:
            return math.nan
        raise TelemetryParseError(path, line, f"{name} is missing")
    try:
        v = float(s)
    except ValueError:
        raise TelemetryParseError(path, line, f"{name} {s!r} is not a number") from None
    if math.isinf(v):
        raise TelemetryParseError(path, line, f"{name} {s!r} is not finite")
    return v


def parse_int(text: str, *, path: Path, line: int, name: str) -> int:
    """A decimal integer -> int (no blanks, no fractions)."""
    s = text.strip()
    try:
        return int(s)
    except ValueError:
        raise TelemetryParseError(path, line, f"{name} {s!r} is not an integer") from None


def check_lat_lon(lat: float, lon: float, *, path: Path, lat_line: int, lon_line: int) -> None:
    """|lat| <= 90 and |lon| <= 180 (NaN passes: no fix); each error names the line its value was read from."""
    if abs(lat) > 90.0:
        raise TelemetryParseError(path, lat_line, f"latitude {lat!r} is outside [-90, 90]")
    if abs(lon) > 180.0:
        raise TelemetryParseError(path, lon_line, f"longitude {lon!r} is outside [-180, 180]")


RANGES: dict[str, tuple[float, float, str]] = {
    "alt": (*ALT_RANGE_M, "m"),
    "rel_alt": (*REL_ALT_RANGE_M, "m"),
    "yaw": (*YAW_RANGE_DEG, "degrees"),
    "pitch": (*TILT_RANGE_DEG, "degrees"),
    "roll": (*TILT_RANGE_DEG, "degrees"),
}
"""Track field -> (lo, hi, unit): the values a Gps or Gimbal message may carry (common.messages), so
that every sample a reader returns can be sent; until 2026-12-24 a height of 1e300 m was read, and the
replay failed on the message it made."""


def check_range(field: str, value: float, *, path: Path, line: int | None, shown: str) -> None:
    """A value of Track field ``field`` (in the track's units) within :data:`RANGES` (NaN passes: no
    value); the error names the column or key as the file spells it (``shown``) and ``line``."""
    lo, hi, unit = RANGES[field]
    if not lo <= value <= hi and not math.isnan(value):
        raise TelemetryParseError(path, line, f"{shown} {value!r} is outside [{lo:g}, {hi:g}] {unit}")


def check_column(field: str, values: ArrayLike, *, path: Path, shown: str, lines: Sequence[int] | None = None) -> None:
    """:func:`check_range` over a whole column of a binary or converted format: the first value out
    of range names its line (``lines[k]``) or, without lines, its sample (1-based)."""
    lo, hi, _ = RANGES[field]
    v = np.asarray(values, dtype=np.float64)
    bad = np.flatnonzero(~((v >= lo) & (v <= hi)) & ~np.isnan(v))
    if bad.size:
        k = int(bad[0])
        line = None if lines is None else lines[k]
        check_range(
            field, float(v[k]), path=path, line=line, shown=shown if lines is not None else f"sample {k + 1}: {shown}"
        )


def check_lat_lon_columns(lat: ArrayLike, lon: ArrayLike, *, path: Path, shown: str) -> None:
    """:func:`check_lat_lon` over the columns of a format without lines: the first sample out of
    range is named (1-based), ``shown`` before the field (``vehicle_gps_position``)."""
    for name, values, bound in (("latitude", lat, 90.0), ("longitude", lon, 180.0)):
        v = np.asarray(values, dtype=np.float64)
        bad = np.flatnonzero(np.abs(v) > bound)
        if bad.size:
            k = int(bad[0])
            raise TelemetryParseError(path, None, f"sample {k + 1}: {shown} {name} {float(v[k])!r} is outside "
                                                  f"[{-bound:g}, {bound:g}]")  # fmt: skip


def check_stamp(ns: int, *, path: Path, line: int, name: str, shown: str) -> int:
    """An absolute time in ns since the epoch that fits ``stamp_ns`` (1970 to 2262), else an error."""
    if not 0 <= ns <= MAX_STAMP_NS:
        raise TelemetryParseError(path, line, f"{name} {shown!r} is outside the years 1970-2262")
    return ns
