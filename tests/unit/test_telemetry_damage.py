"""Damaged inputs never escape as anything but a TelemetryError (one line, file named): every real sample
cut, spliced and sprinkled with garbage at random places, and files of no supported format."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.telemetry import FormatDetectionError, TelemetryError, Track, read_track
from tests.conftest import SHARED

REAL = SHARED / "realdata"
OURS = Path(__file__).resolve().parent.parent / "data" / "telemetry"
TEXT_SAMPLES = [
    REAL / "dji_srt" / "air2s.srt",
    REAL / "dji_srt" / "Avata360_clip.SRT",
    REAL / "dji_srt" / "mavic_pro.SRT.first600lines",
    REAL / "dji_srt" / "p4p_sample.SRT",
    REAL / "dji_srt" / "broken_incomplete2.SRT",
    REAL / "airsim" / "airsim_rec_px4.txt",
    OURS / "rtk_p4rtk.SRT",
    OURS / "gps_lat_lon_altM_m300.SRT",
    OURS / "airdata_sample.csv",
]
_DATA = {p.name: p.read_bytes() for p in TEXT_SAMPLES}
_DJI_CSV = (REAL / "dji_log_csv" / "phantom4pro_txtlog_excerpt.csv").read_bytes()[:60_000]
_DATA["dji.csv"] = _DJI_CSV[: _DJI_CSV.rindex(b"\n") + 1]
_ULOG = (REAL / "px4_ulog" / "sample_log_small.ulg").read_bytes()


@st.composite
def damaged(draw: st.DrawFn, data: bytes) -> bytes:
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["cut", "delete", "insert", "flip"]))
        at = draw(st.integers(0, max(len(out) - 1, 0)))
        if kind == "cut":
            del out[at:]
        elif kind == "delete":
            del out[at : at + draw(st.integers(1, 200))]
        elif kind == "insert":
            junk = draw(st.one_of(st.binary(min_size=1, max_size=40), st.text(min_size=1, max_size=40).map(str.encode)))
            out[at:at] = junk
        elif out:
            out[at] = draw(st.integers(0, 255))
    return bytes(out)


def _read_or_refuse(path: Path) -> None:
    try:
        t = read_track(path)
    except TelemetryError as err:
        msg = str(err)
        assert "\n" not in msg and msg, msg
        return
    assert isinstance(t, Track) and len(t) > 0


@pytest.mark.parametrize("name", sorted(_DATA))
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_damaged_text_samples_are_read_or_refused_cleanly(name: str, data: st.DataObject, tmp_path: Path) -> None:
    p = tmp_path / name
    p.write_bytes(data.draw(damaged(_DATA[name])))
    _read_or_refuse(p)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_damaged_ulog_is_read_or_refused_cleanly(data: st.DataObject, tmp_path: Path) -> None:
    head = data.draw(st.integers(16, 200_000))
    p = tmp_path / "d.ulg"
    p.write_bytes(data.draw(damaged(_ULOG[:head])))
    _read_or_refuse(p)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b'<?xml version="1.0"?>\n<kml xmlns="http://www.opengis.net/kml/2.2"/>\n', "x.dat line 1: '<?xml vers"),
        (b"a,b,c\n1,2,3\n", "x.dat line 1: 'a,b,c' starts none of the supported formats (generic_csv, dji_srt,"),
        (b"1\nhello\n", "x.dat line 1: '1' starts none of the supported formats"),
    ],
)
def test_a_file_of_no_supported_format_is_named_as_such(tmp_path: Path, content: bytes, message: str) -> None:
    p = tmp_path / "x.dat"
    p.write_bytes(content)
    with pytest.raises(FormatDetectionError) as err:
        read_track(p)
    assert str(err.value).startswith(message)


def test_a_directory_is_not_a_file(tmp_path: Path) -> None:
    with pytest.raises(TelemetryError, match=r"could not read .*: Is a directory"):
        read_track(tmp_path)


# --- a bad value deep in a real file: the error names the line the value stands on ----------------------------
# (not the first line of its SRT block, nor the CSV record's number when a quoted cell above holds a line break)


def _damage(path: Path, line: int, old: str, new: str) -> list[str]:
    lines = path.read_text().split("\n")
    assert old in lines[line - 1], (path.name, line, lines[line - 1][:80])
    lines[line - 1] = lines[line - 1].replace(old, new, 1)
    return lines


def _write(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines))
    return path


def _refusal(path: Path, lines: list[str]) -> str:
    with pytest.raises(TelemetryError) as err:
        read_track(_write(path, lines))
    return str(err.value)


@pytest.mark.parametrize(
    ("name", "line", "old", "new", "message"),
    [
        # bracketed 2018-2021 (block 40 of 200: index line 235, the fields on line 239)
        (
            "m2zoom.SRT.first1200lines",
            239,
            "latitude : 31.452013",
            "latitude : 95.0",
            "latitude 95.0 is outside [-90, 90]",
        ),
        (
            "m2zoom.SRT.first1200lines",
            239,
            "longtitude : 74.398751",
            "longtitude : 191.2",
            "longitude 191.2 is outside [-180, 180]",
        ),
        (
            "m2zoom.SRT.first1200lines",
            239,
            "[longtitude : 74.398751] ",
            "",
            "block 40 has a position without its longitude",
        ),
        (
            "m2zoom.SRT.first1200lines",
            239,
            "[latitude : 31.452013] ",
            "",
            "block 40 has a position without its latitude",
        ),
        # block 10 of 25: index line 55, the fields on line 59
        ("mavic_air2.srt", 59, "longitude: 2.162162", "longitude: 191.2", "longitude 191.2 is outside [-180, 180]"),
        # 2021+ (block 4: index line 19, the fields on line 23)
        ("Avata360_clip.SRT", 23, "latitude: 53.365080", "latitude: -95.0", "latitude -95.0 is outside [-90, 90]"),
        # 2017 GPS(lon, lat, sats) (block 40 of 100: index line 235, GPS on line 238)
        (
            "mavic_pro.SRT.first600lines",
            238,
            "GPS(149.0253,-20.2534,16)",
            "GPS(149.0253,95.0,16)",
            "latitude 95.0 is outside [-90, 90]",
        ),
        # one line (block 40 of 50: index line 157, the fields on line 159)
        (
            "mavic_mini.SRT.first200lines",
            159,
            "GPS (-121.7462,",
            "GPS (-191.2,",
            "longitude -191.2 is outside [-180, 180]",
        ),
    ],
)
def test_a_range_error_deep_in_a_real_srt_names_the_line_of_its_value(
    tmp_path: Path, name: str, line: int, old: str, new: str, message: str
) -> None:
    got = _refusal(tmp_path / name, _damage(REAL / "dji_srt" / name, line, old, new))
    assert got == f"{name} line {line}: {message}"


@pytest.mark.parametrize(
    ("old", "new", "line", "message"),
    [
        ("[latitude : 31.452013]", "[latitude : 95.0]", 239, "latitude 95.0 is outside [-90, 90]"),
        ("[longtitude : 74.398751]", "[longtitude : 191.2]", 240, "longitude 191.2 is outside [-180, 180]"),
        ("[latitude : 31.452013] ", "", 240, "block 40 has a position without its latitude"),
    ],
)
def test_latitude_and_longitude_on_two_lines_of_a_block_each_name_their_own(
    tmp_path: Path, old: str, new: str, line: int, message: str
) -> None:
    lines = _damage(REAL / "dji_srt" / "m2zoom.SRT.first1200lines", 239, old, new)
    at = lines[238].index("[longtitude")
    lines[238:239] = [lines[238][:at].rstrip(), lines[238][at:]]  # block 40's fields wrapped onto two lines
    assert _refusal(tmp_path / "m2zoom.SRT", lines) == f"m2zoom.SRT line {line}: {message}"
