"""Small value parsers shared by the text formats: every failure names file, line, field and value."""

from __future__ import annotations

import math
from pathlib import Path

from .errors import TelemetryParseError

__all__ = ["MAX_STAMP_NS", "check_lat_lon", "check_stamp", "parse_float", "parse_int"]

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


def check_stamp(ns: int, *, path: Path, line: int, name: str, shown: str) -> int:
    """An absolute time in ns since the epoch that fits ``stamp_ns`` (1970 to 2262), else an error."""
    if not 0 <= ns <= MAX_STAMP_NS:
        raise TelemetryParseError(path, line, f"{name} {shown!r} is outside the years 1970-2262")
    return ns
