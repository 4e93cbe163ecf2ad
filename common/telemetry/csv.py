"""CSV telemetry: semmap's generic CSV (our bundles), DJI flight records exported to CSV, Airdata CSV.

Column names are matched without case and surrounding spaces; a unit in brackets or parentheses at
the end of a name (``OSD.height [m]``, ``height_above_takeoff(feet)``) is read and lengths in feet are
converted to metres. A last row with fewer cells and no line end is a truncated row: dropped, and
said in ``Track.warnings``; any other row whose cell count differs from the header's is an error.
A quoted cell may hold line breaks: an error about a value names the line its cell starts on, one
about a whole row (and every warning) the row's first line.

Generic CSV (``telemetry.csv``; written by ``common/sim/bundle.py::write_telemetry_csv`` and
:func:`write_generic_csv`): a header, then one row per sample::

    stamp_ns,t_video,lat,lon,alt,alt_ref,rel_alt,gimbal_yaw,gimbal_pitch,gimbal_roll,focal_mm35

``lat`` and ``lon`` are required, and one of ``t_video`` / ``stamp_ns``; every other column may be
missing (NaN, or -1 for ``stamp_ns``). ``alt`` needs ``alt_ref`` (ellipsoid | amsl | takeoff), the same on
every row. An empty cell or ``nan`` is NaN. ``stamp_ns`` is UTC. Column order is free; names are
matched without case and surrounding spaces; ``yaw``/``pitch``/``roll`` are accepted for the gimbal columns.
"""

from __future__ import annotations

import csv as _csv
import datetime as dt
import io
import math
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.geodesy import HeightRef

from ._values import RANGES, check_lat_lon, check_range, check_stamp, parse_float, parse_int
from .errors import EmptyFileError, TelemetryError, TelemetryParseError
from .sync import recording_runs, t_video_from_start
from .track import NO_STAMP, Clock, TelemetryFormat, Track, make_track

__all__ = [
    "GENERIC_COLUMNS",
    "LogOptions",
    "is_airdata_header",
    "is_dji_flight_header",
    "is_generic_header",
    "parse_airdata_csv",
    "parse_dji_flight_csv",
    "parse_generic_csv",
    "write_generic_csv",
]

GENERIC_COLUMNS = (
    "stamp_ns",
    "t_video",
    "lat",
    "lon",
    "alt",
    "alt_ref",
    "rel_alt",
    "gimbal_yaw",
    "gimbal_pitch",
    "gimbal_roll",
    "focal_mm35",
)
_ALIASES = {"yaw": "gimbal_yaw", "pitch": "gimbal_pitch", "roll": "gimbal_roll"}
_FLOAT_COLUMNS = {
    "t_video": "t_video",
    "lat": "lat",
    "lon": "lon",
    "alt": "alt",
    "rel_alt": "rel_alt",
    "gimbal_yaw": "yaw",
    "gimbal_pitch": "pitch",
    "gimbal_roll": "roll",
    "focal_mm35": "focal_mm35",
}


def is_generic_header(cells: Sequence[str]) -> bool:
    """True when a CSV header names the generic CSV's required columns."""
    names = {c.strip().lower() for c in cells}
    return {"lat", "lon"} <= names and bool(names & {"t_video", "stamp_ns"})


_LINE_BREAK = re.compile(r"\r\n|\r|\n")


@dataclass(frozen=True, slots=True)
class _Row:
    """One CSV record: its cells and the (1-based) line it starts on; a quoted cell may hold line breaks,
    so a record can span lines and its cells then start on different lines (``cell_lines``)."""

    line: int
    cells: list[str]
    cell_lines: tuple[int, ...] | None = None  # None: the whole record is on ``line``

    def line_of(self, index: int) -> int:
        """The line cell ``index`` starts on: what an error about its value names."""
        return self.line if self.cell_lines is None else self.cell_lines[index]


def _rows(text: str, path: Path) -> list[_Row]:
    reader = _csv.reader(io.StringIO(text, newline=""))
    out: list[_Row] = []
    start = 1
    try:
        for cells in reader:
            cell_lines: tuple[int, ...] | None = None
            if reader.line_num > start:
                at, starts = start, []
                for c in cells:
                    starts.append(at)
                    at += len(_LINE_BREAK.findall(c))
                cell_lines = tuple(starts)
            out.append(_Row(start, cells, cell_lines))
            start = reader.line_num + 1
    except _csv.Error as err:  # a quote left open makes a cell of the rest of the file, past the field limit
        what = (
            f"a cell runs on past {_csv.field_size_limit():,} characters (a quote left open?)"
            if "field limit" in str(err)
            else f"not CSV: {err}"
        )
        raise TelemetryParseError(path, start, what) from None
    return out


def parse_generic_csv(text: str, path: Path) -> Track:
    """Parse the generic CSV ``text`` read from ``path`` (named in errors)."""
    rows = _rows(text, path)
    if not rows or not any(c.strip() for c in rows[0].cells):
        msg = f"{path.name}: no header line"
        raise EmptyFileError(msg)
    header = [_ALIASES.get(c.strip().lower(), c.strip().lower()) for c in rows[0].cells]
    seen: set[str] = set()
    for name in header:
        if name in seen:
            raise TelemetryParseError(path, 1, f"column {name!r} appears twice")
        seen.add(name)
    missing = [c for c in ("lat", "lon") if c not in seen]
    if missing:
        raise TelemetryParseError(path, 1, f"header lacks column(s) {', '.join(missing)}")
    if not seen & {"t_video", "stamp_ns"}:
        raise TelemetryParseError(path, 1, "header needs a t_video or a stamp_ns column")
    if "alt" in seen and "alt_ref" not in seen:
        raise TelemetryParseError(path, 1, "column alt needs an alt_ref column (ellipsoid, amsl or takeoff)")
    col = {name: i for i, name in enumerate(header)}
    ends_clean = text.endswith(("\n", "\r"))
    warnings: list[str] = []
    cols: dict[str, list[float]] = {k: [] for k in _FLOAT_COLUMNS.values()}
    stamps: list[int] = []
    alt_ref: HeightRef | None = None
    alt_ref_line = 0
    n_rows = len(rows)
    for k, row in enumerate(rows[1:], start=2):
        cells, line_of = row.cells, row.line_of
        if not any(c.strip() for c in cells):
            continue
        if len(cells) != len(header):
            if k == n_rows and not ends_clean and len(cells) < len(header):
                warnings.append(f"truncated last row dropped at line {row.line} ({len(cells)} of {len(header)} cells)")
                break
            raise TelemetryParseError(path, row.line, f"{len(cells)} cells, the header has {len(header)}")
        for cname, field in _FLOAT_COLUMNS.items():
            i = col.get(cname)
            v = math.nan if i is None else parse_float(cells[i], path=path, line=line_of(i), name=cname)
            if field in RANGES:
                check_range(field, v, path=path, line=None if i is None else line_of(i), shown=cname)
            cols[field].append(v)
        i = col.get("stamp_ns")
        s = cells[i].strip() if i is not None else ""
        if i is None or s in ("", "-1"):
            stamps.append(NO_STAMP)
        else:
            ns = parse_int(s, path=path, line=line_of(i), name="stamp_ns")
            stamps.append(check_stamp(ns, path=path, line=line_of(i), name="stamp_ns", shown=s))
        check_lat_lon(
            cols["lat"][-1], cols["lon"][-1], path=path, lat_line=line_of(col["lat"]), lon_line=line_of(col["lon"])
        )
        if "alt_ref" in col:
            ref_text = cells[col["alt_ref"]].strip()
            ref_line = line_of(col["alt_ref"])
            if ref_text:
                try:
                    ref = HeightRef.parse(ref_text)
                except ValueError:
                    raise TelemetryParseError(
                        path, ref_line, f"alt_ref {ref_text!r} is not one of ellipsoid, amsl, takeoff"
                    ) from None
                if alt_ref is None:
                    alt_ref, alt_ref_line = ref, ref_line
                elif ref is not alt_ref:
                    raise TelemetryParseError(
                        path, ref_line, f"alt_ref {ref_text!r} differs from {alt_ref.value!r} of line {alt_ref_line}"
                    )
            elif not math.isnan(cols["alt"][-1]):
                raise TelemetryParseError(
                    path, line_of(col["alt"]), f"alt {cells[col['alt']].strip()!r} has no alt_ref"
                )
    if not stamps:
        msg = f"{path.name}: a header but no samples"
        raise EmptyFileError(msg)
    return make_track(
        cols,
        stamps,
        alt_ref=alt_ref or HeightRef.ELLIPSOID,
        format=TelemetryFormat.GENERIC_CSV,
        clock=Clock.UTC,
        warnings=warnings,
        source=path,
    )


def _num(v: float) -> str:
    return "" if math.isnan(v) else repr(float(v))


def write_generic_csv(track: Track, path: Path) -> None:
    """Write ``track`` as a generic CSV that :func:`parse_generic_csv` reads back exactly.

    Floats are written with ``repr`` (shortest exact form), NaN as an empty cell, a missing stamp as -1.
    A track on a local clock is refused: the generic CSV's ``stamp_ns`` is UTC.
    """
    if track.clock not in (Clock.UTC, Clock.NONE):
        msg = f"write_generic_csv: stamp_ns must be UTC, the track's clock is {track.clock.value!r}"
        raise TelemetryParseError(path, None, msg)
    with path.open("w", newline="") as f:
        w = _csv.writer(f, lineterminator="\n")
        w.writerow(GENERIC_COLUMNS)
        for i in range(len(track)):
            w.writerow(
                [
                    int(track.stamp_ns[i]),
                    _num(track.t_video[i]),
                    _num(track.lat[i]),
                    _num(track.lon[i]),
                    _num(track.alt[i]),
                    track.alt_ref.value,
                    _num(track.rel_alt[i]),
                    _num(track.yaw[i]),
                    _num(track.pitch[i]),
                    _num(track.roll[i]),
                    _num(track.focal_mm35[i]),
                ]
            )


# --- flight logs: DJI flight record CSV and Airdata CSV -----------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class LogOptions:
    """How a flight log's rows get video time (see :mod:`.sync`).

    ``recording``: which recording run (0 = the first) starts the video; ``video_start_ns``: the
    video's start on the log's clock, which overrides the recording flag.
    """

    recording: int = 0
    video_start_ns: int | None = None


_UNIT = re.compile(r"^(.*?)\s*[\[(]\s*([^\])]*?)\s*[\])]\s*$")
_METRES = {"m": 1.0, "meter": 1.0, "meters": 1.0, "metre": 1.0, "metres": 1.0, "ft": 0.3048, "feet": 0.3048}
_FT = 0.3048


@dataclass(frozen=True)
class _Col:
    index: int
    name: str  # as written (stripped), for messages
    unit: str  # lower case, "" when none


def _columns(cells: Sequence[str]) -> dict[str, _Col]:
    out: dict[str, _Col] = {}
    for i, c in enumerate(cells):
        name = c.strip()
        m = _UNIT.match(name)
        base, unit = (m.group(1), m.group(2).strip().lower()) if m else (name, "")
        out.setdefault(base.strip().lower(), _Col(i, name, unit))
    return out


def is_dji_flight_header(cells: Sequence[str]) -> bool:
    """True for a DJI flight record CSV header (``OSD.latitude`` and ``OSD.longitude`` columns)."""
    cols = _columns(cells)
    return "osd.latitude" in cols and "osd.longitude" in cols


def is_airdata_header(cells: Sequence[str]) -> bool:
    """True for an Airdata CSV header (``datetime(utc)``, ``latitude``, ``longitude``)."""
    cols = _columns(cells)
    return {"datetime", "latitude", "longitude"} <= set(cols) and cols["datetime"].unit == "utc"


def _scale(col: _Col, path: Path) -> float:
    if col.unit == "":
        return 1.0
    try:
        return _METRES[col.unit]
    except KeyError:
        raise TelemetryParseError(path, 1, f"column {col.name!r} has unit {col.unit!r}, not m or ft") from None


class _Table:
    """A CSV's header columns and its data rows with their line numbers (truncated last row dropped)."""

    def __init__(self, text: str, path: Path, required: Sequence[str]) -> None:
        self.path = path
        self.rows = _rows(text, path)
        if not self.rows or not any(c.strip() for c in self.rows[0].cells):
            msg = f"{path.name}: no header line"
            raise EmptyFileError(msg)
        self.width = len(self.rows[0].cells)
        self.cols = _columns(self.rows[0].cells)
        missing = [c for c in required if c not in self.cols]
        if missing:
            raise TelemetryParseError(path, 1, f"header lacks column(s) {', '.join(missing)}")
        self.ends_clean = text.endswith(("\n", "\r"))
        self.warnings: list[str] = []

    def data(self) -> Iterator[_Row]:
        n = len(self.rows)
        for k, row in enumerate(self.rows[1:], start=2):
            cells = row.cells
            if not any(c.strip() for c in cells):
                continue
            if len(cells) != self.width:
                if k == n and not self.ends_clean and len(cells) < self.width:
                    self.warnings.append(
                        f"truncated last row dropped at line {row.line} ({len(cells)} of {self.width} cells)"
                    )
                    return
                raise TelemetryParseError(self.path, row.line, f"{len(cells)} cells, the header has {self.width}")
            yield row

    def cell(self, row: _Row, key: str) -> str:
        col = self.cols.get(key)
        return row.cells[col.index].strip() if col is not None else ""

    def line(self, row: _Row, key: str) -> int:
        """The line the cell of column ``key`` starts on (the row's first line when there is no such column)."""
        col = self.cols.get(key)
        return row.line if col is None else row.line_of(col.index)

    def number(self, row: _Row, key: str, scale: float = 1.0) -> float:
        col = self.cols.get(key)
        if col is None:
            return math.nan
        return parse_float(row.cells[col.index], path=self.path, line=row.line_of(col.index), name=col.name) * scale

    def position(self, row: _Row, lat_key: str, lon_key: str) -> tuple[float, float]:
        """The row's fix (NaN, NaN where it has none: 0, 0 or an empty cell); a latitude or
        longitude out of range names the line of its own cell."""
        lat, lon = self.number(row, lat_key), self.number(row, lon_key)
        if (lat == 0.0 and lon == 0.0) or math.isnan(lat) or math.isnan(lon):
            return math.nan, math.nan
        check_lat_lon(lat, lon, path=self.path, lat_line=self.line(row, lat_key), lon_line=self.line(row, lon_key))
        return lat, lon

    def add_sample(
        self,
        row: _Row,
        into: dict[str, list[float]],
        lat_lon: tuple[str, str],
        numbers: Mapping[str, tuple[str, float]],
    ) -> None:
        """Append the row's fix (:meth:`position` of the ``lat_lon`` columns) to ``into["lat"]`` and
        ``into["lon"]``, then each ``numbers`` entry, track column -> (CSV column, scale), in order;
        a value out of its track column's range (:data:`._values.RANGES`, after the scale) names its line."""
        lat, lon = self.position(row, *lat_lon)
        into["lat"].append(lat)
        into["lon"].append(lon)
        for name, (key, scale) in numbers.items():
            v = self.number(row, key, scale)
            if name in RANGES and key in self.cols:
                shown = self.cols[key].name if scale == 1.0 else f"{self.cols[key].name} in metres"
                check_range(name, v, path=self.path, line=self.line(row, key), shown=shown)
            into[name].append(v)


_DATE_YMD = re.compile(
    r"(\d{4})[-/.](\d{1,2})[-/.](\d{1,2})[ T]+(\d{1,2}):(\d{2}):(\d{2})(?:[.,](\d{1,9}))?\s*([AaPp][Mm])?(?:Z|UTC)?"
)
_DATE_MDY = re.compile(r"(\d{1,2})/(\d{1,2})/(\d{4})[ T]+(\d{1,2}):(\d{2}):(\d{2})(?:[.,](\d{1,9}))?\s*([AaPp][Mm])?")
_DATE_ONLY = re.compile(r"\d{4}[-/.]\d{1,2}[-/.]\d{1,2}|\d{1,2}/\d{1,2}/\d{4}")
_EPOCH = dt.datetime(1970, 1, 1)


def _wall_ns(text: str, *, path: Path, line: int, name: str, date: tuple[str, int] | None = None) -> int:
    """A date and time written without a zone -> ns since the epoch, as if the clock were UTC.

    ``date``: where ``text`` is a date cell joined to a time cell on ``line``, that date cell and its
    line (a quoted cell between them may hold a line break): an error in the date names the date's line.
    """
    s = text.strip()
    date_line = line if date is None else date[1]
    m = _DATE_YMD.fullmatch(s)
    if m:
        y, mo, d = int(m.group(1)), int(m.group(2)), int(m.group(3))
    else:
        m = _DATE_MDY.fullmatch(s)
        if m is None:
            bad_date = date is not None and _DATE_ONLY.fullmatch(date[0].strip()) is None
            raise TelemetryParseError(path, date_line if bad_date else line, f"{name} {s!r} is not a date and time")
        mo, d, y = int(m.group(1)), int(m.group(2)), int(m.group(3))
    h, mi, sec = int(m.group(4)), int(m.group(5)), int(m.group(6))
    ampm = (m.group(8) or "").lower()
    if ampm and not 1 <= h <= 12:
        raise TelemetryParseError(path, line, f"{name} {s!r} has hour {h} with {ampm.upper()}")
    if ampm == "pm" and h != 12:
        h += 12
    elif ampm == "am" and h == 12:
        h = 0
    try:
        t = dt.datetime(y, mo, d, h, mi, sec)
    except ValueError:
        at = line if _valid_date(y, mo, d) else date_line
        raise TelemetryParseError(path, at, f"{name} {s!r} is not a valid date and time") from None
    ns = (t - _EPOCH) // dt.timedelta(microseconds=1) * 1000
    frac = m.group(7)
    ns += int(frac.ljust(9, "0")[:9]) if frac else 0
    return check_stamp(ns, path=path, line=date_line, name=name, shown=s)  # out of range: the year is wrong


def _valid_date(y: int, mo: int, d: int) -> bool:
    try:
        dt.date(y, mo, d)
    except ValueError:
        return False
    return True


def _t_video(
    stamps: list[int],
    recording: list[bool],
    opts: LogOptions,
    flag: str,
    warnings: list[str],
    lines: list[int],
    path: Path,
) -> list[float] | np.ndarray:
    """Video time of each row: from ``opts.video_start_ns``, else from the chosen recording run."""
    if opts.video_start_ns is not None:
        return t_video_from_start(stamps, opts.video_start_ns)
    runs = recording_runs(recording)
    if not runs:
        warnings.append(f"no row has {flag}: t_video is NaN (pass video_start_ns to read_track)")
        return [math.nan] * len(stamps)
    if not 0 <= opts.recording < len(runs):
        msg = f"{path.name}: recording={opts.recording} but the log has {len(runs)} recording run(s)"
        raise TelemetryError(msg)
    first, stop = runs[opts.recording]
    if stamps[first] == NO_STAMP:
        raise TelemetryParseError(path, lines[first], "the recording starts on a row without a time")
    warnings.append(
        f"t_video from {flag} at line {lines[first]} (recording {opts.recording + 1} of {len(runs)}, "
        f"lines {lines[first]}-{lines[stop - 1]})"
    )
    return t_video_from_start(stamps, stamps[first])


def _stamp_warnings(stamps: list[int], lines: list[int], column: str, warnings: list[str]) -> None:
    arr = np.asarray(stamps, dtype=np.int64)
    if arr.size < 2:
        return
    d = np.diff(arr)
    same = np.flatnonzero(d == 0)
    if same.size:
        warnings.append(
            f"{same.size} rows repeat the previous {column} (first at line {lines[int(same[0]) + 1]}); "
            "kept in file order"
        )
    back = np.flatnonzero(d < 0)
    if back.size:
        warnings.append(f"{column} goes back {back.size} times (first at line {lines[int(back[0]) + 1]})")


def parse_dji_flight_csv(text: str, path: Path, opts: LogOptions | None = None) -> Track:
    """A DJI flight record exported to CSV (``CUSTOM.updateTime``, ``OSD.*``, ``GIMBAL.*``) -> Track.

    ``stamp_ns``: ``CUSTOM.updateTime`` (the aircraft's local clock, ``Clock.LOCAL``; with a separate
    ``CUSTOM.date`` column when updateTime holds only the time). Position ``OSD.latitude`` /
    ``OSD.longitude`` (0, 0 = no fix); ``alt`` = ``rel_alt`` = ``OSD.height`` (above take-off; m or ft);
    ``OSD.altitude`` is not used (its reference is not documented). Gimbal ``GIMBAL.yaw/pitch/roll``.
    ``t_video`` from ``CUSTOM.isVideo`` = ``Recording`` (see :mod:`.sync`). No focal length.
    """
    opts = opts or LogOptions()
    tab = _Table(text, path, ("custom.updatetime", "osd.latitude", "osd.longitude"))
    h_scale = _scale(tab.cols["osd.height"], path) if "osd.height" in tab.cols else 1.0
    time_col = tab.cols["custom.updatetime"]
    date_col = tab.cols.get("custom.date")
    numbers = {  # alt, read and checked in alt's range (within rel_alt's), is rel_alt too
        "alt": ("osd.height", h_scale),
        "yaw": ("gimbal.yaw", 1.0),
        "pitch": ("gimbal.pitch", 1.0),
        "roll": ("gimbal.roll", 1.0),
    }
    cols: dict[str, list[float]] = {k: [] for k in ("lat", "lon", *numbers)}
    stamps: list[int] = []
    recording: list[bool] = []
    lines: list[int] = []
    for row in tab.data():
        cells = row.cells
        tab.add_sample(row, cols, ("osd.latitude", "osd.longitude"), numbers)
        when = cells[time_col.index].strip()
        t_line = row.line_of(time_col.index)
        date: tuple[str, int] | None = None
        if date_col is not None and not re.search(r"\d{1,4}[-/.]\d{1,2}[-/.]\d{1,4}", when):
            date = (cells[date_col.index], row.line_of(date_col.index))
            when = f"{cells[date_col.index].strip()} {when}"
        stamps.append(_wall_ns(when, path=path, line=t_line, name=time_col.name, date=date) if when else NO_STAMP)
        recording.append(tab.cell(row, "custom.isvideo").lower() == "recording")
        lines.append(row.line)
    if not stamps:
        msg = f"{path.name}: a header but no samples"
        raise EmptyFileError(msg)
    warnings = tab.warnings
    _stamp_warnings(stamps, lines, time_col.name, warnings)
    t_video = _t_video(stamps, recording, opts, "CUSTOM.isVideo = Recording", warnings, lines, path)
    return make_track(
        {**cols, "rel_alt": cols["alt"], "t_video": t_video},
        stamps,
        alt_ref=HeightRef.TAKEOFF,
        format=TelemetryFormat.DJI_FLIGHT_CSV,
        clock=Clock.LOCAL,
        warnings=warnings,
        source=path,
    )


def parse_airdata_csv(text: str, path: Path, opts: LogOptions | None = None) -> Track:
    """An Airdata CSV export -> Track.

    ``stamp_ns`` (UTC): ``datetime(utc)`` holds whole seconds, ``time(millisecond)`` the time since the
    log started; the log's start is the latest ``datetime - time`` over the rows (each datetime is
    rounded down, so that bound is the tightest), and each row is that start plus its ``time``.
    ``alt``: ``altitude_above_seaLevel`` (``amsl``), ``rel_alt``: ``height_above_takeoff`` (feet or metres
    as the header says); gimbal ``gimbal_heading/pitch/roll(degrees)``; ``t_video`` from ``isVideo`` = 1.
    """
    opts = opts or LogOptions()
    tab = _Table(text, path, ("time", "datetime", "latitude", "longitude"))
    t_col, d_col = tab.cols["time"], tab.cols["datetime"]
    t_scale = {"millisecond": 1e6, "milliseconds": 1e6, "ms": 1e6, "s": 1e9, "second": 1e9, "seconds": 1e9}
    if t_col.unit not in t_scale:
        raise TelemetryParseError(path, 1, f"column {t_col.name!r} has unit {t_col.unit!r}, not millisecond or s")
    amsl = "altitude_above_sealevel" in tab.cols
    a_scale = _scale(tab.cols["altitude_above_sealevel"], path) if amsl else 1.0
    r_scale = _scale(tab.cols["height_above_takeoff"], path) if "height_above_takeoff" in tab.cols else 1.0
    # without a sea-level column, alt is the take-off height, read once and checked in alt's range
    # (within rel_alt's)
    heights = {"alt": ("altitude_above_sealevel", a_scale), "rel_alt": ("height_above_takeoff", r_scale)}
    numbers = {
        **(heights if amsl else {"alt": heights["rel_alt"]}),
        "yaw": ("gimbal_heading", 1.0),
        "pitch": ("gimbal_pitch", 1.0),
        "roll": ("gimbal_roll", 1.0),
    }
    cols: dict[str, list[float]] = {k: [] for k in ("lat", "lon", *numbers)}
    elapsed: list[int] = []
    wall: list[int] = []
    recording: list[bool] = []
    lines: list[int] = []
    for row in tab.data():
        cells = row.cells
        tab.add_sample(row, cols, ("latitude", "longitude"), numbers)
        t_line = row.line_of(t_col.index)
        ms = parse_float(cells[t_col.index], path=path, line=t_line, name=t_col.name, blank_ok=False)
        if not 0 <= ms * t_scale[t_col.unit] < 1e18:
            raise TelemetryParseError(path, t_line, f"{t_col.name} {cells[t_col.index].strip()!r} is out of range")
        elapsed.append(round(ms * t_scale[t_col.unit]))
        wall.append(_wall_ns(cells[d_col.index], path=path, line=row.line_of(d_col.index), name=d_col.name))
        flag = tab.cell(row, "isvideo")
        recording.append(flag not in ("", "0", "0.0", "false", "False"))
        lines.append(row.line)
    if not lines:
        msg = f"{path.name}: a header but no samples"
        raise EmptyFileError(msg)
    start = max(w - e for w, e in zip(wall, elapsed, strict=True))
    stamps = [
        check_stamp(start + e, path=path, line=r, name=t_col.name, shown=str(e))
        for r, e in zip(lines, elapsed, strict=True)
    ]
    warnings = tab.warnings
    _stamp_warnings(stamps, lines, t_col.name, warnings)
    t_video = _t_video(stamps, recording, opts, "isVideo = 1", warnings, lines, path)
    return make_track(
        {**cols, "rel_alt": cols["rel_alt"] if amsl else cols["alt"], "t_video": t_video},
        stamps,
        alt_ref=HeightRef.AMSL if amsl else HeightRef.TAKEOFF,
        format=TelemetryFormat.AIRDATA_CSV,
        clock=Clock.UTC,
        warnings=warnings,
        source=path,
    )
