"""The generic CSV of our bundles: hand-checked rows, round trips, and one clear error per damage."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.geodesy import HeightRef
from common.sim.bundle import write_telemetry_csv
from common.sim.flight import Telemetry
from common.telemetry import (
    Clock,
    EmptyFileError,
    TelemetryError,
    TelemetryFormat,
    TelemetryParseError,
    Track,
    read_track,
    write_generic_csv,
)
from common.telemetry._values import RANGES

# The header and first two rows of a real `semmap simulate` run, as quoted in docs/formats.md.
BUNDLE_CSV = """stamp_ns,t_video,lat,lon,alt,alt_ref,rel_alt,gimbal_yaw,gimbal_pitch,gimbal_roll,focal_mm35
1781000000120000000,0.000,40.63202937,22.95063139,134.926,ellipsoid,99.925,-0.12,-75.14,-0.70,26.40
1781000000220000000,0.100,40.63203436,22.95063278,134.925,ellipsoid,99.924,0.15,-75.01,-0.26,26.40
"""


def _write(tmp_path: Path, text: str | bytes, name: str = "telemetry.csv") -> Path:
    p = tmp_path / name
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_text(text)
    return p


def test_bundle_rows_read_as_written(tmp_path: Path) -> None:
    t = read_track(_write(tmp_path, BUNDLE_CSV))
    assert t.format is TelemetryFormat.GENERIC_CSV and len(t) == 2
    assert t.clock is Clock.UTC and t.alt_ref is HeightRef.ELLIPSOID and t.attitude_of == "gimbal"
    assert t.stamp_ns.dtype == np.int64 and t.stamp_ns.tolist() == [1781000000120000000, 1781000000220000000]
    assert t.t_video.tolist() == [0.0, 0.1]
    assert t.lat.tolist() == [40.63202937, 40.63203436] and t.lon.tolist() == [22.95063139, 22.95063278]
    assert t.alt.tolist() == [134.926, 134.925] and t.rel_alt.tolist() == [99.925, 99.924]
    assert t.yaw.tolist() == [-0.12, 0.15] and t.pitch.tolist() == [-75.14, -75.01] and t.roll.tolist() == [-0.7, -0.26]
    assert t.focal_mm35.tolist() == [26.4, 26.4]
    assert t.takeoff_height() == pytest.approx(134.926 - 99.925)
    assert t.warnings == ()


def test_the_simulators_writer_round_trips(tmp_path: Path) -> None:
    n = 7
    rng = np.random.default_rng(3)
    tel = Telemetry(
        stamp_ns=1781000000_120000000 + np.arange(n, dtype=np.int64) * 100_000_000,
        t_video=np.arange(n) * 0.1,
        lat=40.6 + rng.uniform(0, 1e-3, n),
        lon=22.9 + rng.uniform(0, 1e-3, n),
        alt=rng.uniform(100, 140, n),
        rel_alt=rng.uniform(60, 100, n),
        yaw=rng.uniform(-180, 180, n),
        pitch=rng.uniform(-90, 0, n),
        roll=rng.uniform(-2, 2, n),
    )
    p = tmp_path / "telemetry.csv"
    write_telemetry_csv(tel, 26.397, p)
    t = read_track(p)
    assert t.stamp_ns.tolist() == tel.stamp_ns.tolist()
    np.testing.assert_allclose(t.t_video, tel.t_video, atol=5e-4)
    np.testing.assert_allclose(t.lat, tel.lat, atol=5e-9)
    np.testing.assert_allclose(t.lon, tel.lon, atol=5e-9)
    np.testing.assert_allclose(t.alt, tel.alt, atol=5e-4)
    np.testing.assert_allclose(t.rel_alt, tel.rel_alt, atol=5e-4)
    np.testing.assert_allclose(t.yaw, tel.yaw, atol=5e-3)
    np.testing.assert_allclose(t.pitch, tel.pitch, atol=5e-3)
    np.testing.assert_allclose(t.roll, tel.roll, atol=5e-3)
    assert np.all(t.focal_mm35 == 26.4)


def _maybe_in(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.one_of(st.just(math.nan), st.floats(lo, hi, allow_nan=False, allow_infinity=False))


_maybe = _maybe_in(-1e6, 1e6)
# heights and angles over the whole range a reader takes (common.telemetry._values.RANGES, what a
# message carries), ends included
_ranged = {field: _maybe_in(lo, hi) for field, (lo, hi, _) in RANGES.items()}


@st.composite
def tracks(draw: st.DrawFn) -> Track:
    n = draw(st.integers(1, 12))

    def col(elems: st.SearchStrategy[float]) -> list[float]:
        return draw(st.lists(elems, min_size=n, max_size=n))

    lat_e = st.one_of(st.just(math.nan), st.floats(-90, 90, allow_nan=False))
    lon_e = st.one_of(st.just(math.nan), st.floats(-180, 180, allow_nan=False))
    stamps = draw(st.lists(st.one_of(st.just(-1), st.integers(0, 2**62)), min_size=n, max_size=n))
    if all(s == -1 for s in stamps):
        stamps[0] = 0
    return Track(
        t_video=np.array(col(_maybe)),
        stamp_ns=np.array(stamps, dtype=np.int64),
        lat=np.array(col(lat_e)),
        lon=np.array(col(lon_e)),
        alt=np.array(col(_ranged["alt"])),
        alt_ref=draw(st.sampled_from(list(HeightRef))),
        rel_alt=np.array(col(_ranged["rel_alt"])),
        yaw=np.array(col(_ranged["yaw"])),
        pitch=np.array(col(_ranged["pitch"])),
        roll=np.array(col(_ranged["roll"])),
        focal_mm35=np.array(col(_maybe)),
        format=TelemetryFormat.GENERIC_CSV,
        clock=Clock.UTC,
    )


@given(track=tracks())
def test_generic_csv_round_trip_is_exact(track: Track, tmp_path_factory: pytest.TempPathFactory) -> None:
    p = tmp_path_factory.mktemp("rt") / "t.csv"
    write_generic_csv(track, p)
    back = read_track(p, require_fix=False)
    assert back.format is TelemetryFormat.GENERIC_CSV and back.alt_ref is track.alt_ref
    assert back.stamp_ns.tolist() == track.stamp_ns.tolist()
    for name in Track.FLOAT_FIELDS:
        np.testing.assert_array_equal(getattr(back, name), getattr(track, name), err_msg=name)


def test_columns_in_any_order_with_spaces_and_missing_optional_ones(tmp_path: Path) -> None:
    text = " LON , lat ,t_video, yaw\n22.5, 40.25 ,1.5,\n22.75,40.5,1.6,12.5\n"
    t = read_track(_write(tmp_path, text))
    assert t.lat.tolist() == [40.25, 40.5] and t.lon.tolist() == [22.5, 22.75] and t.t_video.tolist() == [1.5, 1.6]
    assert math.isnan(t.yaw[0]) and t.yaw[1] == 12.5
    assert t.clock is Clock.NONE and t.stamp_ns.tolist() == [-1, -1]
    assert np.isnan(t.alt).all() and np.isnan(t.focal_mm35).all()


def test_truncated_last_row_is_dropped_and_said(tmp_path: Path) -> None:
    text = BUNDLE_CSV + "1781000000320000000,0.200,40.632"
    t = read_track(_write(tmp_path, text))
    assert len(t) == 2
    assert t.warnings == ("truncated last row dropped at line 4 (3 of 11 cells)",)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (BUNDLE_CSV.replace("40.63203436", "abc"), "telemetry.csv line 3: lat 'abc' is not a number"),
        (BUNDLE_CSV.replace("40.63203436", "inf"), "telemetry.csv line 3: lat 'inf' is not finite"),
        (BUNDLE_CSV.replace("40.63203436", "95.5"), "telemetry.csv line 3: latitude 95.5 is outside [-90, 90]"),
        (BUNDLE_CSV.replace("1781000000220000000", "17810.5"), "telemetry.csv line 3: stamp_ns '17810.5' is not an"),
        (BUNDLE_CSV.replace("ellipsoid,99.924", "amsl,99.924"), "line 3: alt_ref 'amsl' differs from 'ellipsoid' of"),
        (BUNDLE_CSV.replace("ellipsoid,99.924", "geoid,99.924"), "line 3: alt_ref 'geoid' is not one of ellipsoid"),
        (BUNDLE_CSV + "garbage line\n", "telemetry.csv line 4: 1 cells, the header has 11"),
        # a quote left open: the csv module's own error (a traceback) at its field limit
        (BUNDLE_CSV + '"0.5,' + "x" * 140_000 + "\n", "telemetry.csv line 4: a cell runs on past 131,072 characters"),
        (BUNDLE_CSV.replace(",alt_ref", ",ref"), "line 1: column alt needs an alt_ref column"),
        ("t_video,lat\n0.0,40.5\n", "telemetry.csv line 1: header lacks column(s) lon"),
        ("lat,lon,lat\n1,2,3\n", "telemetry.csv line 1: column 'lat' appears twice"),
        ("lat,lon\n1,2\n", "line 1: header needs a t_video or a stamp_ns column"),
    ],
)
def test_damaged_csv_gives_one_precise_error(tmp_path: Path, text: str, expected: str) -> None:
    with pytest.raises(TelemetryParseError) as err:
        read_track(_write(tmp_path, text), format="generic_csv")
    assert expected in str(err.value)


def test_header_only_empty_and_non_utf8_files_are_refused(tmp_path: Path) -> None:
    with pytest.raises(EmptyFileError, match=r"telemetry.csv: a header but no samples"):
        read_track(_write(tmp_path, BUNDLE_CSV.splitlines()[0] + "\n"))
    with pytest.raises(EmptyFileError, match=r"empty.csv: the file is empty"):
        read_track(_write(tmp_path, b"", "empty.csv"))
    latin1 = BUNDLE_CSV.replace("ellipsoid,99.924", "ellipsoid,99.924").encode() + "é\n".encode("latin-1")
    with pytest.raises(TelemetryError, match=r"line 4: byte 0xe9 at offset \d+ is not UTF-8"):
        read_track(_write(tmp_path, latin1))
    with pytest.raises(TelemetryError, match=r"could not read .*missing.csv"):
        read_track(tmp_path / "missing.csv")


def test_utf16_with_bom_and_crlf_lines_are_read(tmp_path: Path) -> None:
    p = _write(tmp_path, BUNDLE_CSV.replace("\n", "\r\n").encode("utf-16"))
    t = read_track(p)
    assert t.lat.tolist() == [40.63202937, 40.63203436]


def test_writer_refuses_a_local_clock(tmp_path: Path) -> None:
    t = read_track(_write(tmp_path, BUNDLE_CSV))
    import dataclasses

    local = dataclasses.replace(t, clock=Clock.LOCAL)
    with pytest.raises(TelemetryError, match="stamp_ns must be UTC"):
        write_generic_csv(local, tmp_path / "out.csv")


def test_utc_offset_is_not_applied_to_a_utc_file(tmp_path: Path) -> None:
    t = read_track(_write(tmp_path, BUNDLE_CSV), utc_offset_s=10800)
    assert t.stamp_ns[0] == 1781000000120000000 and t.clock is Clock.UTC
    assert t.warnings == ("utc_offset_s=10800 ignored: generic_csv stamps are on the utc clock",)


def test_unknown_format_name_lists_the_choices(tmp_path: Path) -> None:
    with pytest.raises(TelemetryError, match=r"format must be one of generic_csv, dji_srt, .*got 'kml'"):
        read_track(_write(tmp_path, BUNDLE_CSV), format="kml")
