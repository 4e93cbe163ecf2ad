"""Damaged inputs never escape as anything but a TelemetryError (one line, file named): every real sample
cut, spliced and sprinkled with garbage at random places, and files of no supported format."""

from __future__ import annotations

import functools
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.messages import encode
from common.telemetry import FormatDetectionError, TelemetryError, Track, read_track, write_generic_csv
from services.sources.replay import telemetry_messages
from tests.conftest import SHARED

REAL = SHARED / "realdata"
VIDEO_START_NS = 1_700_000_000 * 10**9  # a video of 2023, for samples on its clock only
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
    """Read cleanly, and every sample read can be sent (its messages encode: until 2026-12-24 a
    height of 1e300 m or a latitude of 200 was read), or refused with one line."""
    try:
        t = read_track(path)
    except TelemetryError as err:
        msg = str(err)
        assert "\n" not in msg and msg, msg
        return
    assert isinstance(t, Track) and len(t) > 0
    for _, _, m in telemetry_messages(t, "d1", VIDEO_START_NS):
        encode(m)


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


def _set_cell(lines: list[str], line: int, column: str, value: str) -> None:
    """Cell ``column`` of ``lines[line - 1]`` (a CSV without quotes) := ``value``."""
    cells = lines[line - 1].split(",")
    cells[lines[0].split(",").index(column)] = value
    lines[line - 1] = ",".join(cells)


_DJI_CSV_PATH = REAL / "dji_log_csv" / "phantom4pro_txtlog_excerpt.csv"


def _dji_csv_with_a_two_line_tip() -> list[str]:
    """The real flight record whose app tip on line 20 is a quoted cell with a line break: every later
    record starts one line further down than its number."""
    lines = _DJI_CSV_PATH.read_text().split("\n")
    _set_cell(lines, 20, "APP_TIP.tip", '"Battery low.\nReturning to home."')
    return lines


@pytest.mark.parametrize(
    ("column", "record", "value", "message"),
    [
        ("OSD.latitude", 200, "95.0", "latitude 95.0 is outside [-90, 90]"),
        ("OSD.longitude", 250, "-180.5", "longitude -180.5 is outside [-180, 180]"),
        ("OSD.height [m]", 250, "1O.8", "OSD.height [m] '1O.8' is not a number"),
        (
            "CUSTOM.updateTime",
            300,
            "2318/07/04 09:22:51.056",
            "CUSTOM.updateTime '2318/07/04 09:22:51.056' is outside the years 1970-2262",
        ),
    ],
)
def test_a_bad_value_in_a_real_dji_csv_after_a_two_line_cell_names_its_physical_line(
    tmp_path: Path, column: str, record: int, value: str, message: str
) -> None:
    lines = _dji_csv_with_a_two_line_tip()
    _set_cell(lines, record, column, value)
    assert _refusal(tmp_path / "flight.csv", lines) == f"flight.csv line {record + 1}: {message}"


def test_a_real_dji_csv_with_a_two_line_cell_reads_the_same_and_warns_with_physical_lines(tmp_path: Path) -> None:
    p = tmp_path / "flight.csv"
    p.write_text("\n".join(_dji_csv_with_a_two_line_tip()))
    a, b = read_track(_DJI_CSV_PATH), read_track(p)
    for f in ("stamp_ns", *Track.FLOAT_FIELDS):
        assert getattr(a, f).tobytes() == getattr(b, f).tobytes(), f
    assert b.warnings == (
        "23 rows repeat the previous CUSTOM.updateTime (first at line 3); kept in file order",
        "t_video from CUSTOM.isVideo = Recording at line 28 (recording 1 of 1, lines 28-197)",
    )


_AIRDATA = OURS / "airdata_sample.csv"


@pytest.mark.parametrize(
    ("column", "record", "value", "message"),
    [
        ("latitude", 6, "95.0", "latitude 95.0 is outside [-90, 90]"),
        (
            "datetime(utc)",
            6,
            "5024-05-01 07:00:17",
            "datetime(utc) '5024-05-01 07:00:17' is outside the years 1970-2262",
        ),
        ("time(millisecond)", 7, "-1", "time(millisecond) '-1' is out of range"),
    ],
)
def test_a_bad_value_in_an_airdata_csv_after_a_two_line_cell_names_its_physical_line(
    tmp_path: Path, column: str, record: int, value: str, message: str
) -> None:
    # our Airdata sample (there is no real one to ship): row 2's message is a quoted cell with a line break
    lines = _AIRDATA.read_text().split("\n")
    _set_cell(lines, 3, "message", '"Home point recorded.\nMind the wind."')
    _set_cell(lines, record, column, value)
    assert _refusal(tmp_path / "airdata.csv", lines) == f"airdata.csv line {record + 1}: {message}"


def _bundle_csv_from_real_srt(tmp_path: Path) -> list[str]:
    """A bundle's telemetry.csv written from a real SRT (m2zoom, 200 rows) plus a ``note`` column whose
    record 10 holds a quoted line break."""
    src = tmp_path / "src.csv"
    write_generic_csv(read_track(REAL / "dji_srt" / "m2zoom.SRT.first1200lines", utc_offset_s=0), src)
    lines = src.read_text().split("\n")
    lines[0] += ",note"
    for i in range(1, len(lines)):
        if lines[i]:
            lines[i] += ',"reframed\nby hand"' if i == 9 else ","
    return lines


@pytest.mark.parametrize(
    ("column", "record", "value", "message"),
    [
        ("lat", 41, "95.0", "latitude 95.0 is outside [-90, 90]"),
        ("gimbal_yaw", 60, "l2.5", "gimbal_yaw 'l2.5' is not a number"),
        ("stamp_ns", 100, "99999999999999999999", "stamp_ns '99999999999999999999' is outside the years 1970-2262"),
        ("alt_ref", 150, "takeoff", "alt_ref 'takeoff' differs from 'amsl' of line 2"),
    ],
)
def test_a_bad_value_in_a_generic_csv_after_a_two_line_cell_names_its_physical_line(
    tmp_path: Path, column: str, record: int, value: str, message: str
) -> None:
    lines = _bundle_csv_from_real_srt(tmp_path)
    _set_cell(lines, record, column, value)
    assert _refusal(tmp_path / "telemetry.csv", lines) == f"telemetry.csv line {record + 1}: {message}"


def _dji_csv_with_split_date() -> list[str]:
    """The real flight record in the newer exports' layout: ``CUSTOM.date`` and ``CUSTOM.updateTime`` apart."""
    lines = _DJI_CSV_PATH.read_text().split("\n")
    lines[0] = "CUSTOM.date," + lines[0]
    for i in range(1, len(lines)):
        if lines[i]:
            lines[i] = lines[i].replace(" ", ",", 1)  # "2018/07/04 09:22:30.776" -> "2018/07/04,09:22:30.776"
    return lines


@pytest.mark.parametrize(
    ("date", "time", "line", "message"),
    [
        # the date is wrong: its own line (the record's first), not the time's line below it
        ('"2018/13/04\n"', "09:22:51.056", 200, "CUSTOM.updateTime '2018/13/04 09:22:51.056' is not a valid date"),
        ('"2318/07/04\n"', "09:22:51.056", 200, "CUSTOM.updateTime '2318/07/04 09:22:51.056' is outside the years"),
        ('"2018/07/0x\n"', "09:22:51.056", 200, "CUSTOM.updateTime '2018/07/0x 09:22:51.056' is not a date and time"),
        # the time is wrong: the line it stands on
        ('"2018/07/04\n"', "09:62:51.056", 201, "CUSTOM.updateTime '2018/07/04 09:62:51.056' is not a valid date"),
        ('"2018/07/04\n"', "09:2x:51.056", 201, "CUSTOM.updateTime '2018/07/04 09:2x:51.056' is not a date and time"),
    ],
)
def test_a_time_from_a_date_and_a_time_cell_on_two_lines_names_the_line_of_the_wrong_part(
    tmp_path: Path, date: str, time: str, line: int, message: str
) -> None:
    lines = _dji_csv_with_split_date()
    assert (
        read_track(_write(tmp_path / "ok.csv", lines)).stamp_ns.tolist() == read_track(_DJI_CSV_PATH).stamp_ns.tolist()
    )
    _set_cell(lines, 200, "CUSTOM.date", date)  # a date cell holding a line break: the time starts on line 201
    _set_cell(lines, 200, "CUSTOM.updateTime", time)
    assert _refusal(tmp_path / "flight.csv", lines).startswith(f"flight.csv line {line}: {message}")


# --- a height or an angle no message can carry: refused, naming its line (1e300 m was read until 2026-12-24) ---


@pytest.mark.parametrize(
    ("name", "line", "old", "new", "message"),
    [
        # altitude is abs_alt: the alt range
        (
            "m2zoom.SRT.first1200lines",
            239,
            "[altitude: 213.983994]",
            "[altitude: 1e300]",
            "altitude 1e+300 is outside [-1000, 100000] m",
        ),
        (
            "mavic_air2.srt",
            59,
            "[altitude: 28.800000]",
            "[altitude: -2000]",
            "altitude -2000.0 is outside [-1000, 100000] m",
        ),
        ("Avata360_clip.SRT", 23, "gb_yaw: -162.8", "gb_yaw: 400", "gb_yaw 400.0 is outside [-360, 360] degrees"),
        ("Avata360_clip.SRT", 23, "gb_pitch: 0.0", "gb_pitch: -200", "gb_pitch -200.0 is outside [-180, 180] degrees"),
        (
            "Avata360_clip.SRT",
            23,
            "rel_alt: 5.400",
            "rel_alt: 200000",
            "rel_alt 200000.0 is outside [-10000, 100000] m",
        ),
        # no abs_alt in the file: the take-off height is alt too, held to the alt range
        (
            "mavic_pro.SRT.first600lines",
            238,
            "BAROMETER:59.2",
            "BAROMETER:-5000",
            "BAROMETER -5000.0 is outside [-1000, 100000] m",
        ),
        ("mavic_mini.SRT.first200lines", 159, "H 200.80m", "H 1e9m", "H 1000000000.0 is outside [-10000, 100000] m"),
    ],
)
def test_a_height_or_angle_out_of_range_in_a_real_srt_names_its_line(
    tmp_path: Path, name: str, line: int, old: str, new: str, message: str
) -> None:
    got = _refusal(tmp_path / name, _damage(REAL / "dji_srt" / name, line, old, new))
    assert got == f"{name} line {line}: {message}"


@pytest.mark.parametrize(
    ("column", "value", "message"),
    [
        ("OSD.height [m]", "1e300", "OSD.height [m] 1e+300 is outside [-1000, 100000] m"),  # alt, and rel_alt
        ("GIMBAL.yaw", "720", "GIMBAL.yaw 720.0 is outside [-360, 360] degrees"),
        ("GIMBAL.roll", "-181", "GIMBAL.roll -181.0 is outside [-180, 180] degrees"),
    ],
)
def test_a_height_or_angle_out_of_range_in_a_real_dji_csv_names_its_line(
    tmp_path: Path, column: str, value: str, message: str
) -> None:
    lines = _dji_csv_with_a_two_line_tip()
    _set_cell(lines, 150, column, value)
    assert _refusal(tmp_path / "flight.csv", lines) == f"flight.csv line 151: {message}"


@pytest.mark.parametrize(
    ("column", "value", "message"),
    [
        # feet, held to the range in metres
        (
            "altitude_above_seaLevel(feet)",
            "400000",
            "altitude_above_seaLevel(feet) in metres 121920.0 is outside [-1000, 100000] m",
        ),
        (
            "height_above_takeoff(feet)",
            "-40000",
            "height_above_takeoff(feet) in metres -12192.0 is outside [-10000, 100000] m",
        ),
        ("gimbal_pitch(degrees)", "270", "gimbal_pitch(degrees) 270.0 is outside [-180, 180] degrees"),
    ],
)
def test_a_height_or_angle_out_of_range_in_an_airdata_csv_names_its_line(
    tmp_path: Path, column: str, value: str, message: str
) -> None:
    lines = _AIRDATA.read_text().split("\n")
    _set_cell(lines, 6, column, value)
    assert _refusal(tmp_path / "airdata.csv", lines) == f"airdata.csv line 6: {message}"


@pytest.mark.parametrize(
    ("column", "value", "message"),
    [
        ("alt", "1e300", "alt 1e+300 is outside [-1000, 100000] m"),
        ("rel_alt", "-20000", "rel_alt -20000.0 is outside [-10000, 100000] m"),
        ("gimbal_pitch", "-190", "gimbal_pitch -190.0 is outside [-180, 180] degrees"),
    ],
)
def test_a_height_or_angle_out_of_range_in_a_generic_csv_names_its_line(
    tmp_path: Path, column: str, value: str, message: str
) -> None:
    lines = _bundle_csv_from_real_srt(tmp_path)
    _set_cell(lines, 80, column, value)
    assert _refusal(tmp_path / "telemetry.csv", lines) == f"telemetry.csv line 81: {message}"


def test_a_height_out_of_range_in_a_real_airsim_log_names_its_line(tmp_path: Path) -> None:
    lines = (REAL / "airsim" / "airsim_rec_px4.txt").read_text().split("\n")
    cells = lines[9].split("\t")
    cells[4] = "-200000"  # POS_Z: 200 km up, within the 1000 km of the spawn point that the local frame takes
    lines[9] = "\t".join(cells)
    got = _refusal(tmp_path / "airsim_rec.txt", lines)
    assert got == "airsim_rec.txt line 10: -POS_Z 200000.0 is outside [-10000, 100000] m"


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("alt_ellipsoid", 2_000_000_000, "vehicle_gps_position altitude 2000000.0 is outside [-1000, 100000] m"),  # mm
        ("lat", 2_000_000_000, "vehicle_gps_position latitude 200.0 is outside [-90, 90]"),  # 1e-7 degrees
        ("lon", -2_000_000_000, "vehicle_gps_position longitude -200.0 is outside [-180, 180]"),
    ],
)
def test_a_value_out_of_range_in_a_real_ulog_names_its_sample(
    tmp_path: Path, field: str, value: int, message: str
) -> None:
    """Until 2026-12-24 each was read (a latitude of 200 degrees, a height of 2000 km)."""
    from pyulog import ULog

    gps = ULog(str(REAL / "px4_ulog" / "sample_log_small.ulg"), ["vehicle_gps_position"]).data_list[0].data
    k = 10  # a sample with a fix: its field set to ``value`` in the raw message
    at = _ULOG.index(int(gps["timestamp"][k]).to_bytes(8, "little"))
    old = int(gps[field][k]).to_bytes(4, "little", signed=True)
    where = _ULOG.index(old, at, at + 120)
    data = bytearray(_ULOG)
    data[where : where + 4] = value.to_bytes(4, "little", signed=True)
    p = tmp_path / "log.ulg"
    p.write_bytes(bytes(data))
    with pytest.raises(TelemetryError) as err:
        read_track(p)
    assert str(err.value) == f"log.ulg: sample {k + 1}: {message}"


@functools.cache
def _ulog_fields() -> list[tuple[int, str, int]]:
    """(sample, field, byte offset in the file) of the 4-byte GPS fields of every sample of the real ULog."""
    from pyulog import ULog

    gps = ULog(str(REAL / "px4_ulog" / "sample_log_small.ulg"), ["vehicle_gps_position"]).data_list[0].data
    out = []
    for k in range(len(gps["timestamp"])):
        at = _ULOG.index(int(gps["timestamp"][k]).to_bytes(8, "little"))
        for field in ("lat", "lon", "alt", "alt_ellipsoid"):
            out.append((k, field, _ULOG.index(int(gps[field][k]).to_bytes(4, "little", signed=True), at, at + 120)))
    return out


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_a_real_ulog_with_any_values_in_its_gps_fields_is_read_or_refused_cleanly(
    data: st.DataObject, tmp_path: Path
) -> None:
    """Not random bytes (which mostly break the framing): whole values, any int32, in the positions
    and heights of a few samples; what is read can be sent."""
    fields = _ulog_fields()
    out = bytearray(_ULOG)
    for _ in range(data.draw(st.integers(1, 4))):
        _, _, at = data.draw(st.sampled_from(fields))
        out[at : at + 4] = data.draw(st.integers(-(2**31), 2**31 - 1)).to_bytes(4, "little", signed=True)
    p = tmp_path / "v.ulg"
    p.write_bytes(bytes(out))
    _read_or_refuse(p)
