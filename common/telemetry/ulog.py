"""PX4 ULog (``.ulg``, read with pyulog) -> :class:`~.track.Track`, one row per GPS sample.

Topics: ``vehicle_gps_position`` (PX4 up to v1.13) or ``sensor_gps`` (v1.14+), and ``vehicle_attitude``.

- Position: ``lat``/``lon`` in 1e-7 degrees (or ``latitude_deg``/``longitude_deg``); a sample with
  ``fix_type`` < 2 (no fix) or 0, 0 has no position (NaN).
- Height: ``alt_ellipsoid`` (mm above the WGS84 ellipsoid, or ``altitude_ellipsoid_m``) when the log has
  it, else ``alt`` (mm above mean sea level, or ``altitude_msl_m``) with ``alt_ref`` amsl. ULog has no
  take-off height in these topics: ``rel_alt`` is NaN.
- Time: ``timestamp`` is microseconds since boot; ``stamp_ns`` is the GPS's ``time_utc_usec`` (UTC; -1
  where the receiver had no time yet). ``t_video`` is NaN unless ``read_track(video_start_ns=...)``.
- Attitude: ``vehicle_attitude.q`` (w, x, y, z, body FRD to NED) of the sample nearest in boot time to
  each GPS sample -> yaw, pitch, roll of the *vehicle body* (``Track.attitude_of == "body"``); no gimbal,
  no focal length.
"""

from __future__ import annotations

import contextlib
import io
import math
import struct
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.geodesy import HeightRef

from ._attitude import quat_ned_to_ypr
from ._values import check_column, check_lat_lon_columns
from .errors import EmptyFileError, TelemetryParseError
from .sync import t_video_from_start
from .track import NO_STAMP, Clock, TelemetryFormat, Track, make_track

__all__ = ["ULOG_MAGIC", "is_ulog", "parse_ulog"]

ULOG_MAGIC = b"ULog\x01\x12\x35"
_HEADER_BYTES = 16
_GPS_TOPICS = ("vehicle_gps_position", "sensor_gps")


def is_ulog(data: bytes) -> bool:
    """True when ``data`` starts with the ULog file magic."""
    return data.startswith(ULOG_MAGIC)


_MESSAGE_TYPES = frozenset(b"BIMFPQARDLCOS")


def _framed_prefix(data: bytes) -> tuple[int, str]:
    """Length of the prefix of ``data`` made of whole messages of known types, and why it ends there.

    pyulog (1.3) can loop forever on a damaged header near the end of a file (it seeks back by the
    header's size to resynchronise), so it is only ever given such a prefix. The reason is "" for a
    file that ends exactly after a whole message.
    """
    pos, n = _HEADER_BYTES, len(data)
    while pos + 3 <= n:
        size, kind = struct.unpack_from("<HB", data, pos)
        if kind not in _MESSAGE_TYPES:
            return pos, f"damaged at byte {pos} (message type 0x{kind:02x} is not a ULog message)"
        if pos + 3 + size > n:
            break
        pos += 3 + size
    return pos, "" if pos == n else "cut"


def _field(d: dict[str, NDArray[Any]], *names: str) -> NDArray[Any] | None:
    for name in names:
        if name in d:
            return d[name]
    return None


def parse_ulog(data: bytes, path: Path, video_start_ns: int | None = None) -> Track:
    """Parse a ULog's bytes read from ``path`` (named in errors)."""
    from pyulog import ULog

    if not is_ulog(data):
        raise TelemetryParseError(path, None, f"does not start with the ULog magic (got {data[:7]!r})")
    if len(data) < _HEADER_BYTES:
        raise TelemetryParseError(path, None, f"{len(data)} bytes: shorter than the 16-byte ULog header")
    end, why = _framed_prefix(data)
    said = io.StringIO()
    try:
        with contextlib.redirect_stdout(said):
            ulog = ULog(io.BytesIO(data[:end]), [*_GPS_TOPICS, "vehicle_attitude"])
    except Exception as err:  # pyulog raises whatever its struct reads hit on damaged bytes
        raise TelemetryParseError(path, None, f"not a readable ULog ({type(err).__name__}: {err})") from err
    warnings: list[str] = []
    if why == "cut":
        warnings.append(f"truncated last message dropped (the last {len(data) - end} byte(s) of the file)")
    elif why:
        warnings.append(f"{why}: kept the {end} bytes before it, dropped the {len(data) - end} after")
    if getattr(ulog, "file_corruption", False):
        note = said.getvalue().strip().replace("\n", " ")
        warnings.append("pyulog found corrupt data and skipped it" + (f" ({note})" if note else ""))
    topics = {d.name: d for d in ulog.data_list}
    gps_name = next((t for t in _GPS_TOPICS if t in topics), None)
    if gps_name is None:
        damage = f" ({'; '.join(warnings)})" if warnings else ""
        msg = f"{path.name}: no GPS topic ({' or '.join(_GPS_TOPICS)}) in this ULog{damage}"
        raise EmptyFileError(msg)
    gps = topics[gps_name].data
    n = len(gps["timestamp"])
    lat_i, lon_i = _field(gps, "lat"), _field(gps, "lon")
    if lat_i is not None and lon_i is not None:
        lat, lon = lat_i.astype(np.float64) * 1e-7, lon_i.astype(np.float64) * 1e-7
    else:
        lat_d, lon_d = _field(gps, "latitude_deg"), _field(gps, "longitude_deg")
        if lat_d is None or lon_d is None:
            msg = f"{path.name}: {gps_name} has neither lat/lon nor latitude_deg/longitude_deg"
            raise TelemetryParseError(path, None, msg)
        lat, lon = lat_d.astype(np.float64), lon_d.astype(np.float64)
    fix = _field(gps, "fix_type")
    no_fix = (lat == 0) & (lon == 0)
    if fix is not None:
        no_fix |= fix.astype(np.int64) < 2
    lat, lon = np.where(no_fix, np.nan, lat), np.where(no_fix, np.nan, lon)
    check_lat_lon_columns(lat, lon, path=path, shown=gps_name)  # until 2026-12-24 a latitude of 200 was read
    ell_mm, ell_m = _field(gps, "alt_ellipsoid"), _field(gps, "altitude_ellipsoid_m")
    if ell_mm is not None and np.any(ell_mm != 0):
        alt, ref = ell_mm.astype(np.float64) / 1000.0, HeightRef.ELLIPSOID
    elif ell_m is not None and np.any(ell_m != 0):
        alt, ref = ell_m.astype(np.float64), HeightRef.ELLIPSOID
    else:
        msl_mm, msl_m = _field(gps, "alt"), _field(gps, "altitude_msl_m")
        if msl_mm is not None:
            alt = msl_mm.astype(np.float64) / 1000.0
        elif msl_m is not None:
            alt = msl_m.astype(np.float64)
        else:
            alt = np.full(n, math.nan)
        ref = HeightRef.AMSL
    alt = np.where(no_fix, np.nan, alt)
    check_column("alt", alt, path=path, shown=f"{gps_name} altitude")
    utc = _field(gps, "time_utc_usec")
    stamps = np.full(n, NO_STAMP, dtype=np.int64)
    if utc is not None:
        u = utc.astype(np.int64)
        stamps = np.where(u > 0, u * 1000, NO_STAMP).astype(np.int64)
    yaw = pitch = roll = np.full(n, math.nan)
    if "vehicle_attitude" in topics:
        att = topics["vehicle_attitude"].data
        ta = att["timestamp"].astype(np.int64)
        if ta.size:
            tg = gps["timestamp"].astype(np.int64)
            j = np.clip(np.searchsorted(ta, tg), 1, max(ta.size - 1, 1)) if ta.size > 1 else np.zeros(n, np.int64)
            if ta.size > 1:
                j = np.where(np.abs(ta[j - 1] - tg) <= np.abs(ta[j] - tg), j - 1, j)
            yaw, pitch, roll = quat_ned_to_ypr(att["q[0]"][j], att["q[1]"][j], att["q[2]"][j], att["q[3]"][j])
    else:
        warnings.append("no vehicle_attitude topic: yaw, pitch, roll are NaN")
    t_video = np.full(n, math.nan) if video_start_ns is None else t_video_from_start(stamps, video_start_ns)
    return make_track(
        {"t_video": t_video, "lat": lat, "lon": lon, "alt": alt, "yaw": yaw, "pitch": pitch, "roll": roll},
        stamps,
        alt_ref=ref,
        format=TelemetryFormat.ULOG,
        clock=Clock.UTC,
        warnings=warnings,
        source=path,
        attitude_of="body",
    )
