"""DJI video subtitles (``.SRT``), every generation, -> :class:`~.track.Track`, one row per block.

A block is an index line, a timecode line ``HH:MM:SS,mmm --> HH:MM:SS,mmm`` and body lines up to the
next index + timecode pair (blank lines inside a body are allowed). The generations we read:

- 2017 (Phantom 4, Mavic Pro)::

      HOME(149.0251,-20.2532) 2017.08.05 14:11:51
      GPS(149.0251,-20.2533,16) BAROMETER:1.9           (or ``Hb:1.9 Hs:1.9``)

  ``GPS(lon, lat, satellites)``; ``BAROMETER``/``Hb`` metres above take-off.
- Matrice 300 style: ``GPS(lat, lon, altM) BAROMETER:0.3M``: the ``M`` suffix on the third value marks
  lat/lon in the other order (its altitude is ignored: 0.0M in every file we know).
- One line (Mavic Mini, Phantom 4 Pro/RTK, Mavic 2 Enterprise)::

      F/2.8, SS 30.15, ISO 260, EV -1.7, GPS (-121.7458, 48.0771, 17), D 221.21m, H 200.70m, ...
      ..., RTK (120.083799, 30.213635, 28), HOME (...), H 76.19m, F.PRY (-5.3°, 2.1°, 28.3°),
      G.PRY (-40.0°, 0.0°, 28.2°)

  ``GPS``/``RTK (lon, lat, n)`` (``RTK`` preferred), ``H`` metres above take-off, ``G.PRY`` the gimbal's
  (pitch, roll, yaw), ``F.PRY`` the aircraft's (not used: the Track holds the gimbal).
- Bracketed, 2018-2021 (Mavic Air/2/2S, Mavic 2)::

      <font size="36">SrtCnt : 1, DiffTime : 33ms
      2022-08-07 13:40:40,774,808
      [iso : 100] ... [fnum : 280] [focal_len : 240] [latitude: 41.424724] [longitude: 2.234156]
      [altitude: 117.000000] </font>

  ``longtitude`` (sic) in some firmwares; legacy scaling ``fnum`` x100, ``focal_len`` x10,
  ``dzoom_ratio`` x10000; ``altitude`` above sea level; date ``s,mmm,uuu``.
- Bracketed, 2021+ (Mini 3/4/5, Air 3, Avata, Neo, Mavic 3)::

      <font size="28">FrameCnt: 1, DiffTime: 41ms
      2026-05-27 13:10:00.015
      [focal_len: 28.00] [dzoom_ratio: 1.00], [latitude: 53.365080] [longitude: 6.460739]
      [rel_alt: 5.400 abs_alt: -124.744] [gb_yaw: -162.8 gb_pitch: 0.0 gb_roll: 0.0] </font>

Rules: ``t_video`` is the block's start timecode (never FrameCnt or a sum of DiffTime); ``stamp_ns``
is the date line read as the aircraft's local clock (``Clock.LOCAL``); ``focal_mm35`` is ``focal_len``
(35 mm equivalent, digital zoom included); ``alt`` is the absolute height (``abs_alt``/``altitude``,
``amsl``) when the file has one, else the take-off height (``takeoff``); ``rel_alt`` is the take-off
height; latitude and longitude both 0 mean no fix (NaN). A last block cut short is dropped, a cut
block inside the file keeps its complete fields; both are reported in ``Track.warnings``.
"""

from __future__ import annotations

import datetime as dt
import math
import re
from pathlib import Path

from common.geodesy import HeightRef

from ._values import check_lat_lon, check_range, check_stamp
from .errors import EmptyFileError, TelemetryParseError
from .track import NO_STAMP, Clock, TelemetryFormat, Track, make_track

__all__ = ["is_srt", "parse_srt"]

_INDEX = re.compile(r"\d+")
# hours: at most 6 digits (114 years), so a damaged one is refused as a timecode, not passed to int()
# (over 308 digits overflowed the float sum, over 4,300 were Python's own ValueError without the file)
_TIMECODE = re.compile(
    r"\s*(\d{1,6}):(\d{1,2}):(\d{1,2})[,.](\d{1,3})\s*-->\s*(\d{1,6}):(\d{1,2}):(\d{1,2})[,.](\d{1,3})\s*"
)
_TAG = re.compile(r"</?font[^>]*>", re.IGNORECASE)
# key: value pairs of the bracketed and colon styles ("[latitude : 1.5]", "BAROMETER:1.9", "rel_alt: 5 abs_alt: 6");
# a key starts a word (the look-behind): tried at every letter, a long line of letters took quadratic time
_KV = re.compile(r"(?<![A-Za-z_])([A-Za-z][A-Za-z_]*)\s*:\s*([^\s\[\]:,]*)")
# a value that goes on past a comma or colon ("[altitude: 213,983002]"): read whole, so it is refused, not cut
_KV_GOES_ON = re.compile(r"[,:][^\s\[\],:]")
_KV_WHOLE_END = re.compile(r"[\s\[\]]")
_TUPLE = re.compile(r"\b(GPS|RTK|HOME)\s*\(([^()]*)\)", re.IGNORECASE)
_PRY = re.compile(r"\b([FG])\.PRY\s*\(([^()]*)\)", re.IGNORECASE)
# the one-line format's "H 200.70m": the whole value up to the next comma or space, so a damaged one is named
_H = re.compile(r"(?:^|[\s,])H\s+([^\s,]+)")
_ONE_LINE = re.compile(r"(?:^|[\s,])(?:F/[\d.]+|SS\s+[\d.]+|ISO\s+\d+|D\s+[-\d.]+m)")
_DATE = re.compile(
    r"(\d{4})[-./](\d{1,2})[-./](\d{1,2})[ T]+(\d{1,2}):(\d{2}):(\d{2})(?:[.,](\d{1,9}))?(?:,(\d{3}))?(?!\d)"
)
# a date line's "date time" tokens (``2017.08.05 14:11:51``, ``2020-04-02 15:19:58,720,764``): each must be
# all of a _DATE, so a damaged time is an error, not a block without a stamp
_DATE_TOKENS = re.compile(r"(?<![\w.])\d{4}[-./]\d{1,2}[-./]\d{1,2}[ T]+\S+")
_EPOCH = dt.datetime(1970, 1, 1)

# key (lower case) of a "key: value" pair -> the block field it fills
_KEY_FIELD = {
    "latitude": "lat",
    "lat": "lat",
    "longitude": "lon",
    "longtitude": "lon",
    "lon": "lon",
    "lng": "lon",
    "abs_alt": "abs",
    "altitude": "abs",
    "rel_alt": "rel",
    "barometer": "rel",
    "hb": "rel",
    "hs": "hs",
    "gb_yaw": "yaw",
    "gb_pitch": "pitch",
    "gb_roll": "roll",
    "focal_len": "focal",
}
_NAMES = {"longtitude": "longitude", "lat": "latitude", "lon": "longitude", "lng": "longitude", "hb": "Hb", "hs": "Hs"}

# fields of one block, in the order of _Block.values
_FIELDS = ("lat", "lon", "abs", "rel", "yaw", "pitch", "roll", "focal")


def is_srt(lines: list[str]) -> bool:
    """True when the first two non-blank lines are a subtitle index and a timecode."""
    return len(lines) >= 2 and _INDEX.fullmatch(lines[0]) is not None and _TIMECODE.fullmatch(lines[1]) is not None


def _seconds(h: str, m: str, s: str, ms: str) -> float:
    return int(h) * 3600 + int(m) * 60 + int(s) + int(ms.ljust(3, "0")) / 1000.0


def _number(text: str, *, path: Path, line: int, name: str) -> float:
    s = text.strip().rstrip("mM°").strip()
    try:
        v = float(s)
    except ValueError:
        raise TelemetryParseError(path, line, f"{name} {text.strip()!r} is not a number") from None
    if not math.isfinite(v):
        raise TelemetryParseError(path, line, f"{name} {text.strip()!r} is not finite")
    return v


def _date_ns(m: re.Match[str], *, path: Path, line: int) -> int:
    y, mo, d, h, mi, s = (int(m.group(i)) for i in range(1, 7))
    frac, micro = m.group(7), m.group(8)
    try:
        t = dt.datetime(y, mo, d, h, mi, s)
    except ValueError:
        raise TelemetryParseError(path, line, f"date {m.group(0)!r} is not a valid date and time") from None
    ns = (t - _EPOCH) // dt.timedelta(microseconds=1) * 1000
    if frac:
        ns += int(frac.ljust(9, "0")[:9])
    if micro:
        ns += int(micro) * 1000
    return check_stamp(ns, path=path, line=line, name="date", shown=m.group(0))


def _cut_at(text: str) -> int | None:
    """Index of the first bracket or parenthesis in ``text`` left open at its end, else None."""
    if text.count("[") <= text.count("]") and text.count("(") <= text.count(")"):
        return None
    stack: list[int] = []
    for i, c in enumerate(text):
        if c in "[(":
            stack.append(i)
        elif c in "])" and stack:
            stack.pop()
    return stack[0] if stack else None


class _Block:
    """The parsed fields of one subtitle block."""

    __slots__ = ("cut", "index_line", "lines", "names", "stamp", "t_video", "values")

    def __init__(self, index_line: int, t_video: float) -> None:
        self.index_line = index_line
        self.t_video = t_video
        self.stamp = NO_STAMP
        self.values = dict.fromkeys(_FIELDS, math.nan)
        # field -> the (1-based) line its value was read from, so a check made on the whole block
        # (a latitude out of range, a position without its longitude) names the line the value is on
        self.lines: dict[str, int] = {}
        self.names: dict[str, str] = {}  # field -> its key as the file writes it, for messages
        self.cut: str | None = None

    def set(self, field: str, value: float, line: int, name: str = "") -> None:
        self.values[field] = value
        self.lines[field] = line
        self.names[field] = name or field


def _parse_tuple(kind: str, body: str, *, path: Path, line: int) -> tuple[float, float, float | None, bool]:
    """``GPS(a, b, c)`` -> (lat, lon, third, swapped?) following the tuple's order rule."""
    parts = [p.strip() for p in body.split(",")]
    name = kind.upper()
    if len(parts) < 2:
        raise TelemetryParseError(path, line, f"{name}({body}) needs at least longitude and latitude")
    a = _number(parts[0], path=path, line=line, name=f"{name} first value")
    b = _number(parts[1], path=path, line=line, name=f"{name} second value")
    third = None
    lat_first = False
    if len(parts) >= 3 and parts[2]:
        lat_first = parts[2].rstrip().endswith(("M", "m"))
        third = _number(parts[2], path=path, line=line, name=f"{name} third value")
    return (a, b, third, True) if lat_first else (b, a, third, False)


def _parse_body_line(blk: _Block, raw: str, *, path: Path, line: int) -> None:
    text = _TAG.sub(" ", raw).replace("\u00b0", "")
    if not text.strip():
        return
    vals = blk.values
    recognised = False
    gps: tuple[float, float] | None = None
    rtk: tuple[float, float] | None = None
    for m in _TUPLE.finditer(text) if "(" in text else ():
        recognised = True
        kind = m.group(1).upper()
        if kind == "HOME":
            continue
        lat, lon, _, _ = _parse_tuple(kind, m.group(2), path=path, line=line)
        if kind == "RTK":
            rtk = (lat, lon)
        else:
            gps = (lat, lon)
    pos = rtk or gps
    if pos is not None:
        blk.set("lat", pos[0], line)
        blk.set("lon", pos[1], line)
    for m in _PRY.finditer(text) if "PRY" in text else ():
        recognised = True
        if m.group(1).upper() != "G":
            continue
        parts = m.group(2).split(",")
        if len(parts) != 3:
            raise TelemetryParseError(path, line, f"G.PRY({m.group(2)}) needs pitch, roll, yaw")
        for p, axis in zip(parts, ("pitch", "roll", "yaw"), strict=True):
            blk.set(axis, _number(p, path=path, line=line, name=f"G.PRY {axis}"), line, f"G.PRY {axis}")
    m_h = _H.search(text) if "H " in text else None
    if m_h:
        recognised = True
        if m_h.group(1).lower() != "n/a":
            blk.set("rel", _number(m_h.group(1), path=path, line=line, name="H"), line, "H")
    if not recognised and _ONE_LINE.search(text):
        recognised = True
    hs = math.nan
    for m in _KV.finditer(text):
        recognised = True
        key, value = m.group(1), m.group(2)
        field = _KEY_FIELD.get(key.lower())
        if field is None:
            continue
        if _KV_GOES_ON.match(text, m.end()):
            value = _KV_WHOLE_END.split(text[m.start(2) :], maxsplit=1)[0]
        name = _NAMES.get(key.lower(), key)
        v = _number(value, path=path, line=line, name=name)
        if field == "focal":
            blk.set("focal", v if "." in value else v / 10.0, line, name)  # legacy files store focal_len x10
        elif field == "hs":
            hs = v
        else:
            blk.set(field, v, line, name)
    if math.isnan(vals["rel"]) and not math.isnan(hs):
        blk.set("rel", hs, line, "Hs")
    if blk.stamp == NO_STAMP and _date_line(blk, text, path=path, line=line):
        recognised = True
    if not recognised:
        shown = raw.strip() if len(raw.strip()) <= 40 else raw.strip()[:37] + "..."
        raise TelemetryParseError(path, line, f"{shown!r} is not a subtitle telemetry line")


def _date_line(blk: _Block, text: str, *, path: Path, line: int) -> bool:
    """Set ``blk.stamp`` from the date and time in ``text``; False when it has none, an error when damaged."""
    m_t = _DATE_TOKENS.search(text)
    if m_t is None:
        m_d = _DATE.search(text)
    else:
        m_d = _DATE.fullmatch(m_t.group(0))
        if m_d is None:
            raise TelemetryParseError(path, line, f"date {m_t.group(0)!r} is not a date and time")
    if m_d is None:
        return False
    blk.stamp = _date_ns(m_d, path=path, line=line)
    return True


def _block_starts(lines: list[str]) -> list[int]:
    starts = []
    n = len(lines)
    for i in range(n - 1):
        s = lines[i]
        if s[:1].isdigit() and "-->" in lines[i + 1] and _INDEX.fullmatch(s.strip()):
            starts.append(i)
    return starts


def parse_srt(text: str, path: Path) -> Track:
    """Parse DJI subtitle ``text`` read from ``path`` (named in errors); see the module's rules."""
    lines = text.splitlines()
    starts = _block_starts(lines)
    if not starts:
        if any(line.strip() for line in lines):
            first = next(i for i, line in enumerate(lines) if line.strip())
            raise TelemetryParseError(path, first + 1, f"{lines[first].strip()[:40]!r} starts no subtitle block")
        msg = f"{path.name}: no subtitle blocks"
        raise EmptyFileError(msg)
    for i in range(starts[0]):
        if lines[i].strip():
            raise TelemetryParseError(path, i + 1, f"{lines[i].strip()[:40]!r} comes before the first subtitle block")
    warnings: list[str] = []
    blocks: list[_Block] = []
    ends = [*starts[1:], len(lines)]
    n_blocks = len(starts)
    ends_clean = text.endswith(("\n", "\r"))
    for k, (s, e) in enumerate(zip(starts, ends, strict=True)):
        tc = _TIMECODE.fullmatch(lines[s + 1])
        if tc is None:
            raise TelemetryParseError(
                path, s + 2, f"timecode {lines[s + 1].strip()!r} is not HH:MM:SS,mmm --> HH:MM:SS,mmm"
            )
        blk = _Block(s + 1, _seconds(*tc.group(1, 2, 3, 4)))
        body = [(j, lines[j]) for j in range(s + 2, e) if lines[j].strip()]
        is_last = k == n_blocks - 1
        cut_line, cut_text = _find_cut(body)
        if not body:
            blk.cut = "no body"
        elif cut_line is not None:
            blk.cut = f"line {cut_line + 1} ends inside {cut_text!r}"
        if is_last and blk.cut is not None and (body or not ends_clean):
            warnings.append(f"truncated last block dropped at line {s + 1} (block {k + 1}: {blk.cut})")
            break
        for j, raw in body:
            if cut_line is not None and j == cut_line:
                at = _cut_at(raw)
                raw = raw if at is None else raw[:at]
            elif cut_line is not None and j > cut_line:
                break
            _parse_body_line(blk, raw, path=path, line=j + 1)
        if blk.cut is not None:
            kept = "kept its complete fields" if body else "kept without values"
            warnings.append(f"block {k + 1} at line {s + 1} is cut short ({blk.cut}): {kept}")
        blocks.append(blk)
    if not blocks:
        msg = f"{path.name}: no complete subtitle block"
        raise EmptyFileError(msg)
    return _to_track(blocks, path, warnings)


def _find_cut(body: list[tuple[int, str]]) -> tuple[int | None, str]:
    """(line index, text) where a block's body is cut short: an open bracket or an unclosed <font>."""
    if not body:
        return None, ""
    opened = any("<font" in raw.lower() for _, raw in body)
    closed = any("</font>" in raw.lower() for _, raw in body)
    for j, raw in body:
        at = _cut_at(raw)
        if at is not None:
            return j, raw[at : at + 12]
    if opened and not closed:
        j, raw = body[-1]
        return j, raw.strip()[-12:]
    return None, ""


def _to_track(blocks: list[_Block], path: Path, warnings: list[str]) -> Track:
    n = len(blocks)
    cols: dict[str, list[float]] = {f: [math.nan] * n for f in _FIELDS}
    t_video = [0.0] * n
    stamps = [NO_STAMP] * n
    back = 0
    for i, b in enumerate(blocks):
        t_video[i] = b.t_video
        stamps[i] = b.stamp
        v = b.values
        lat, lon = v["lat"], v["lon"]
        half = math.isnan(lat) != math.isnan(lon)
        if (lat == 0.0 and lon == 0.0) or (half and b.cut is not None):
            v["lat"] = v["lon"] = math.nan
        elif half:
            missing, present = ("longitude", "lat") if math.isnan(lon) else ("latitude", "lon")
            raise TelemetryParseError(
                path, b.lines.get(present, b.index_line), f"block {i + 1} has a position without its {missing}"
            )
        else:
            check_lat_lon(
                lat,
                lon,
                path=path,
                lat_line=b.lines.get("lat", b.index_line),
                lon_line=b.lines.get("lon", b.index_line),
            )
        for f in _FIELDS:
            cols[f][i] = v[f]
        if i and b.t_video < blocks[i - 1].t_video:
            back += 1
            if back == 1:
                warnings.append(
                    f"timecode goes back at line {b.index_line} ({blocks[i - 1].t_video:.3f} s -> {b.t_video:.3f} s): "
                    "blocks kept in file order"
                )
    has_abs = any(not math.isnan(x) for x in cols["abs"])
    alt = cols["abs"] if has_abs else cols["rel"]
    # each height and angle within what a message carries; without abs_alt, rel_alt is alt as well
    ranged = {"abs": ("alt",), "rel": ("rel_alt",) if has_abs else ("rel_alt", "alt"), "yaw": ("yaw",),
              "pitch": ("pitch",), "roll": ("roll",)}  # fmt: skip
    for b in blocks:
        for f, fields in ranged.items():
            for field in fields:
                shown = b.names.get(f, f)
                check_range(field, b.values[f], path=path, line=b.lines.get(f, b.index_line), shown=shown)
    if has_abs:
        _check_abs_alt(cols["abs"], cols["rel"], cols["lat"], warnings)
    return make_track(
        {
            "t_video": t_video,
            "lat": cols["lat"],
            "lon": cols["lon"],
            "alt": alt,
            "rel_alt": cols["rel"],
            "yaw": cols["yaw"],
            "pitch": cols["pitch"],
            "roll": cols["roll"],
            "focal_mm35": cols["focal"],
        },
        stamps,
        alt_ref=HeightRef.AMSL if has_abs else HeightRef.TAKEOFF,
        format=TelemetryFormat.DJI_SRT,
        clock=Clock.LOCAL,
        warnings=warnings,
        source=path,
    )


LOWEST_GROUND_AMSL = -100.0
"""Take-off ground below this (metres above sea level) makes ``abs_alt`` suspect: only the Dead Sea and
Turpan depressions lie lower."""


def _check_abs_alt(abs_alt: list[float], rel: list[float], lat: list[float], warnings: list[str]) -> None:
    for a, r, la in zip(abs_alt, rel, lat, strict=True):
        if not (math.isnan(a) or math.isnan(r) or math.isnan(la)):
            ground = a - r
            if ground < LOWEST_GROUND_AMSL:
                warnings.append(
                    f"abs_alt - rel_alt puts the take-off ground at {ground:.1f} m above sea level: abs_alt looks "
                    "wrong; use rel_alt with the terrain's take-off height"
                )
            return
