"""AirSim recordings (``airsim_rec.txt``) -> :class:`~.track.Track`, one row per recorded pose.

The file is tab-separated with a header; the columns we use::

    VehicleName  TimeStamp  POS_X  POS_Y  POS_Z  Q_W  Q_X  Q_Y  Q_Z  ...  ImageFile

``TimeStamp`` is the simulator's clock in milliseconds since the Unix epoch (``Clock.SIM``).
``POS_*`` are the vehicle body's position in metres, north-east-down about the spawn point;
``Q_*`` the body-to-NED quaternion (its sign may flip between rows: harmless). There is no gimbal:
``yaw``, ``pitch``, ``roll`` are the *vehicle body's* (``Track.attitude_of == "body"``), and there is no
focal length. A geographic ``origin`` (lat, lon, h: degrees and metres above the WGS84 ellipsoid)
places the spawn point; the default is AirSim's own default home, :data:`AIRSIM_DEFAULT_ORIGIN`.
``alt`` is ellipsoidal (origin height minus ``POS_Z``), ``rel_alt`` = ``-POS_Z`` (the spawn point is the
take-off point), ``t_video`` = seconds since the first row (the recording's first image).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from common.geodesy import GeoError, GeoOrigin, HeightRef

from ._attitude import quat_ned_to_ypr
from ._values import check_column, check_stamp, parse_float, parse_int
from .errors import EmptyFileError, TelemetryError, TelemetryParseError
from .track import Clock, TelemetryFormat, Track, make_track

__all__ = ["AIRSIM_DEFAULT_ORIGIN", "is_airsim_header", "parse_airsim"]

AIRSIM_DEFAULT_ORIGIN = (47.641468, -122.140165, 122.0)
"""AirSim's default ``OriginGeopoint`` (lat, lon, altitude): used when no ``origin`` is given."""

_REQUIRED = ("TimeStamp", "POS_X", "POS_Y", "POS_Z", "Q_W", "Q_X", "Q_Y", "Q_Z")


def is_airsim_header(line: str) -> bool:
    """True for a tab-separated header naming AirSim's pose columns."""
    names = {c.strip() for c in line.split("\t")}
    return set(_REQUIRED) <= names


MAX_OFFSET_M = 1e6
"""The farthest a position may lie from the spawn point (1000 km): beyond it a local frame means nothing."""


def parse_airsim(text: str, path: Path, origin: tuple[float, float, float] | None = None) -> Track:
    """Parse an AirSim recording read from ``path``; ``origin`` = (lat, lon, h) of the spawn point."""
    lat0, lon0, h0 = origin if origin is not None else AIRSIM_DEFAULT_ORIGIN
    try:
        geo = GeoOrigin(float(lat0), float(lon0), float(h0))
    except (GeoError, TypeError, ValueError) as err:
        msg = f"origin {origin!r} must be (lat, lon, h) in degrees and metres: {err}"
        raise TelemetryError(msg) from None
    lines = text.splitlines()
    header_at = next((i for i, line in enumerate(lines) if line.strip()), None)
    if header_at is None:
        msg = f"{path.name}: the file is empty"
        raise EmptyFileError(msg)
    names = [c.strip() for c in lines[header_at].split("\t")]
    missing = [c for c in _REQUIRED if c not in names]
    if missing:
        raise TelemetryParseError(path, header_at + 1, f"header lacks column(s) {', '.join(missing)}")
    col = {n: i for i, n in enumerate(names)}
    width = len(names)
    ends_clean = text.endswith(("\n", "\r"))
    stamps: list[int] = []
    rows: list[int] = []  # the line of each sample
    vals: dict[str, list[float]] = {c: [] for c in _REQUIRED[1:]}
    warnings: list[str] = []
    last = len(lines)
    for i in range(header_at + 1, last):
        line = lines[i]
        if not line.strip():
            continue
        cells = line.split("\t")
        if len(cells) != width:
            if i == last - 1 and not ends_clean and len(cells) < width:
                warnings.append(f"truncated last row dropped at line {i + 1} ({len(cells)} of {width} cells)")
                break
            raise TelemetryParseError(path, i + 1, f"{len(cells)} tab-separated cells, the header has {width}")
        ms = parse_int(cells[col["TimeStamp"]], path=path, line=i + 1, name="TimeStamp")
        stamps.append(check_stamp(ms * 1_000_000, path=path, line=i + 1, name="TimeStamp", shown=str(ms)))
        rows.append(i + 1)
        for c in _REQUIRED[1:]:
            vals[c].append(parse_float(cells[col[c]], path=path, line=i + 1, name=c, blank_ok=False))
            if c.startswith("POS_") and abs(vals[c][-1]) > MAX_OFFSET_M:
                # the local frame's conversion overflowed: a NaN latitude and a made-up longitude, silently
                shown = cells[col[c]].strip()
                raise TelemetryParseError(path, i + 1, f"{c} {shown!r} m is more than 1000 km from the spawn point")
        q = [vals[c][-1] for c in ("Q_W", "Q_X", "Q_Y", "Q_Z")]
        norm = math.sqrt(math.fsum(v * v for v in q))
        if not abs(norm - 1.0) <= 0.01:  # off unit length by more than 1 % (as the MAVLink input)
            raise TelemetryParseError(path, i + 1, f"quaternion {q} is not of unit length (norm {norm:.4f})")
    if not stamps:
        msg = f"{path.name}: a header but no samples"
        raise EmptyFileError(msg)
    x, y, z = (np.asarray(vals[c]) for c in ("POS_X", "POS_Y", "POS_Z"))
    lat, lon, h = geo.to_geodetic(np.stack([y, x, -z], axis=1))  # NED -> ENU
    check_column("rel_alt", -z, path=path, shown="-POS_Z", lines=rows)
    check_column("alt", h, path=path, shown="the height (the origin's less POS_Z)", lines=rows)
    yaw, pitch, roll = quat_ned_to_ypr(vals["Q_W"], vals["Q_X"], vals["Q_Y"], vals["Q_Z"])
    st = np.asarray(stamps, dtype=np.int64)
    if origin is None:
        warnings.append(f"no origin given: the spawn point is placed at AirSim's default home {AIRSIM_DEFAULT_ORIGIN}")
    return make_track(
        {
            "t_video": (st - st[0]) / 1e9,
            "lat": lat,
            "lon": lon,
            "alt": h,
            "rel_alt": -z,
            "yaw": yaw,
            "pitch": pitch,
            "roll": roll,
        },
        st,
        alt_ref=HeightRef.ELLIPSOID,
        format=TelemetryFormat.AIRSIM,
        clock=Clock.SIM,
        warnings=warnings,
        source=path,
        attitude_of="body",
    )
