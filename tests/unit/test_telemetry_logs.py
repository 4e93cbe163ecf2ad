"""Flight logs: DJI flight-record CSV, Airdata CSV, AirSim, PX4 ULog, and joining their time to video
time (sync.py). Values checked by hand against the files."""

from __future__ import annotations

import datetime as dt
import math
from pathlib import Path

import numpy as np
import pytest

from common.geodesy import GeoOrigin, HeightRef
from common.telemetry import (
    Clock,
    EmptyFileError,
    NoPositionError,
    TelemetryError,
    TelemetryFormat,
    TelemetryParseError,
    read_track,
)
from common.telemetry._attitude import quat_ned_to_ypr
from common.telemetry.sync import (
    align_to_video,
    clock_offset_ns,
    recording_runs,
    stamp_at,
    t_video_at,
    t_video_from_start,
    with_video_start,
)
from tests.conftest import SHARED

REAL = SHARED / "realdata"
DJI_CSV = REAL / "dji_log_csv" / "phantom4pro_txtlog_excerpt.csv"
AIRSIM = REAL / "airsim" / "airsim_rec_px4.txt"
ULOG = REAL / "px4_ulog" / "sample_log_small.ulg"
OURS = Path(__file__).resolve().parent.parent / "data" / "telemetry"
FT = 0.3048


def _ns(y: int, mo: int, d: int, h: int, mi: int, s: int, ns: int = 0) -> int:
    return int(dt.datetime(y, mo, d, h, mi, s, tzinfo=dt.UTC).timestamp()) * 1_000_000_000 + ns


# --- DJI flight record CSV ------------------------------------------------------------------------------------


def test_dji_flight_csv_rows_checked_by_hand() -> None:
    t = read_track(DJI_CSV)
    assert (t.format, t.clock, t.alt_ref, len(t)) == (
        TelemetryFormat.DJI_FLIGHT_CSV,
        Clock.LOCAL,
        HeightRef.TAKEOFF,
        320,
    )
    # line 2: 2018/07/04 09:19:31.701, OSD 55.507158 10.717078, height 0, GIMBAL pitch 0 roll 0 yaw 135.4
    assert t.stamp_ns[0] == _ns(2018, 7, 4, 9, 19, 31, 701_000_000)
    assert (t.lat[0], t.lon[0], t.alt[0], t.rel_alt[0]) == (55.507158, 10.717078, 0.0, 0.0)
    assert (t.yaw[0], t.pitch[0], t.roll[0]) == (135.4, 0.0, 0.0)
    # line 22 (the excerpt jumps to the original row 1700): 09:22:22.892, height 10.7, gimbal pitch -5.5 yaw 134.4
    assert t.stamp_ns[20] == _ns(2018, 7, 4, 9, 22, 22, 892_000_000)
    assert (t.lat[20], t.lon[20], t.rel_alt[20], t.pitch[20], t.yaw[20]) == (55.507433, 10.717509, 10.7, -5.5, 134.4)
    # line 27: the first CUSTOM.isVideo = Recording, 09:22:23.412 -> video time 0
    assert t.t_video[25] == 0.0 and t.stamp_ns[25] == _ns(2018, 7, 4, 9, 22, 23, 412_000_000)
    # line 101: 09:22:30.776, Recording, height 10.8, gimbal pitch -45 yaw 134.7
    assert t.t_video[99] == pytest.approx(30.776 - 23.412, abs=1e-9)
    assert (t.lat[99], t.lon[99], t.rel_alt[99], t.pitch[99], t.yaw[99]) == (55.507436, 10.717505, 10.8, -45.0, 134.7)
    # line 321, the last: 09:22:53.162, yaw 54.4, pitch -0.8; rows before the recording have negative video time
    assert t.t_video[-1] == pytest.approx(53.162 - 23.412, abs=1e-9) and t.t_video[0] < 0
    assert (t.yaw[-1], t.pitch[-1]) == (54.4, -0.8)
    assert np.isnan(t.focal_mm35).all()
    assert t.warnings == (
        "23 rows repeat the previous CUSTOM.updateTime (first at line 3); kept in file order",
        "t_video from CUSTOM.isVideo = Recording at line 27 (recording 1 of 1, lines 27-196)",
    )


def test_dji_flight_csv_video_start_and_recording_choice() -> None:
    start = _ns(2018, 7, 4, 9, 22, 30, 776_000_000)
    t = read_track(DJI_CSV, video_start_ns=start)
    assert t.t_video[99] == 0.0 and "t_video from" not in " ".join(t.warnings)
    with pytest.raises(
        TelemetryError, match=r"phantom4pro_txtlog_excerpt.csv: recording=1 but the log has 1 recording"
    ):
        read_track(DJI_CSV, recording=1)
    utc = read_track(DJI_CSV, utc_offset_s=2 * 3600)  # Denmark in July: UTC+2
    assert utc.clock is Clock.UTC and utc.stamp_ns[0] == _ns(2018, 7, 4, 7, 19, 31, 701_000_000)
    assert utc.t_video[99] == pytest.approx(30.776 - 23.412, abs=1e-9)  # video time does not move with the zone


def _dji_text() -> str:
    return DJI_CSV.read_text()


def test_dji_flight_csv_stray_spaces_feet_and_us_dates(tmp_path: Path) -> None:
    text = (
        " CUSTOM.date [local] , CUSTOM.updateTime [local] ,OSD.latitude , OSD.longitude,OSD.height [ft],"
        "GIMBAL.pitch,GIMBAL.roll,GIMBAL.yaw,CUSTOM.isVideo\n"
        "7/4/2018, 9:19:31.70 AM , 55.507158 ,10.717078, 32.8084 ,-5.5,0,134.4, \n"
        "7/4/2018,12:00:00.10 PM,55.507159,10.717079,33,-5.5,0,134.4, Recording \n"
        "7/4/2018,12:30:00.20 AM,0,0,33,-5.5,0,134.4,Recording\n"
    )
    p = tmp_path / "flight.csv"
    p.write_text(text)
    t = read_track(p)
    assert t.format is TelemetryFormat.DJI_FLIGHT_CSV
    assert t.stamp_ns.tolist() == [
        _ns(2018, 7, 4, 9, 19, 31, 700_000_000),
        _ns(2018, 7, 4, 12, 0, 0, 100_000_000),
        _ns(2018, 7, 4, 0, 30, 0, 200_000_000),
    ]
    assert t.rel_alt[0] == pytest.approx(32.8084 * FT) and t.lat[0] == 55.507158
    assert np.isnan(t.lat[2]) and np.isnan(t.lon[2])  # 0, 0: no fix
    assert t.t_video[1] == 0.0
    assert "CUSTOM.updateTime [local] goes back 1 times (first at line 4)" in t.warnings


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda s: s.replace("55.507436", "55.5x7436", 1), "line 101: OSD.latitude '55.5x7436' is not a number"),
        (lambda s: s.replace("2018/07/04 09:22:30.776", "2018/13/04 09:22:30.776"), "line 100: CUSTOM.updateTime"),
        (lambda s: s + "garbage,line\n", "line 322: 2 cells, the header has 246"),
        (lambda s: s.replace("OSD.latitude,", "OSD.lat,", 1), "header lacks column(s) osd.latitude"),
        (lambda s: s.replace("OSD.height [m]", "OSD.height [yd]", 1), "column 'OSD.height [yd]' has unit 'yd'"),
    ],
)
def test_damaged_dji_flight_csv_gives_one_precise_error(tmp_path: Path, edit, message: str) -> None:  # type: ignore[no-untyped-def]
    p = tmp_path / "flight.csv"
    p.write_text(edit(_dji_text()))
    with pytest.raises(TelemetryParseError) as err:
        read_track(p, format="dji_flight_csv")
    assert message in str(err.value) and str(err.value).startswith("flight.csv")


def test_dji_flight_csv_truncated_last_row_is_dropped(tmp_path: Path) -> None:
    text = _dji_text()
    p = tmp_path / "flight.csv"
    p.write_text(text[: text.rindex("\n", 0, len(text) - 1) + 300])  # 300 characters into the last row
    t = read_track(p)
    assert len(t) == 319 and t.warnings[0].startswith("truncated last row dropped at line 321 (")


# --- Airdata CSV (our file, after Airdata's header) -----------------------------------------------------------


def test_airdata_feet_utc_and_sub_second_times() -> None:
    t = read_track(OURS / "airdata_sample.csv")
    assert (t.format, t.clock, t.alt_ref) == (TelemetryFormat.AIRDATA_CSV, Clock.UTC, HeightRef.AMSL)
    # datetime(utc) has whole seconds; the row at 300 ms already reads 07:00:17, so the log began at 16.7 s
    assert t.stamp_ns.tolist() == [
        _ns(2024, 5, 1, 7, 0, 16, 700_000_000) + ms * 1_000_000 for ms in (0, 100, 300, 400, 500, 600)
    ]
    assert np.isnan(t.lat[0])  # 0.0, 0.0: no fix yet
    # line 5: 328.084 ft above take-off, 442.913 ft above sea level, gimbal 91.2 / -90.0 / 0.5
    assert t.rel_alt[3] == pytest.approx(328.084 * FT) and t.alt[3] == pytest.approx(442.913 * FT)
    assert (t.lat[3], t.lon[3], t.yaw[3], t.pitch[3], t.roll[3]) == (40.632035, 22.950640, 91.2, -90.0, 0.5)
    # isVideo = 1 from the row at 300 ms
    np.testing.assert_allclose(t.t_video, [-0.3, -0.2, 0.0, 0.1, 0.2, 0.3], atol=1e-12)


# --- AirSim ---------------------------------------------------------------------------------------------------


def test_airsim_rows_checked_by_hand() -> None:
    t = read_track(AIRSIM)
    assert (t.format, t.clock, t.alt_ref, t.attitude_of, len(t)) == (
        TelemetryFormat.AIRSIM,
        Clock.SIM,
        HeightRef.ELLIPSOID,
        "body",
        158,
    )
    assert t.warnings == (
        "no origin given: the spawn point is placed at AirSim's default home (47.641468, -122.140165, 122.0)",
    )
    # row 1: TimeStamp 1726962106112 ms, POS -0.0859381 -0.0884584 -2.83123 (NED)
    assert t.stamp_ns[0] == 1726962106112 * 1_000_000 and t.t_video[0] == 0.0
    assert t.rel_alt[0] == 2.83123
    lat, lon, h = GeoOrigin(47.641468, -122.140165, 122.0).to_geodetic(np.array([[-0.0884584, -0.0859381, 2.83123]]))
    assert (t.lat[0], t.lon[0], t.alt[0]) == pytest.approx((lat[0], lon[0], h[0]), abs=1e-12)
    # the last row: 1726962341476 ms, q = (0.0357683, 0, 0, -0.99936): a pure yaw of 2 atan2(z, w)
    assert t.t_video[-1] == pytest.approx((1726962341476 - 1726962106112) / 1000)
    assert t.yaw[-1] == pytest.approx(math.degrees(2 * math.atan2(-0.99936, 0.0357683)), abs=1e-9)
    assert t.pitch[-1] == pytest.approx(0.0, abs=1e-12) and t.roll[-1] == pytest.approx(0.0, abs=1e-12)
    # line 136: the quaternion's sign flips (w = -0.0317709 after 0.268227): the angles are those of the rotation
    ref = _rotation_reference(-0.0317709, 0.0354259, -0.0239642, -0.99858)
    assert (t.yaw[134], t.pitch[134], t.roll[134]) == pytest.approx(ref, abs=1e-9)
    assert ref == pytest.approx(_rotation_reference(0.0317709, -0.0354259, 0.0239642, 0.99858), abs=1e-12)


def test_airsim_origin_places_the_spawn_point(tmp_path: Path) -> None:
    t = read_track(AIRSIM, origin=(40.6, 22.9, 35.0))
    assert t.warnings == ()
    # 100 m north of the spawn point (POS_X = 100) is ~0.0009 degrees of latitude further north
    p = tmp_path / "rec.txt"
    p.write_text(
        "VehicleName\tTimeStamp\tPOS_X\tPOS_Y\tPOS_Z\tQ_W\tQ_X\tQ_Y\tQ_Z\tImageFile\n"
        "Drone1\t1000\t0\t0\t0\t1\t0\t0\t0\ta.png\n"
        "Drone1\t1500\t100\t0\t-50\t0.7071068\t0\t0\t0.7071068\tb.png\n"
        "Drone1\t2000\t0\t100\t-50\t-0.7071068\t0\t0\t-0.7071068\tc.png\n"
    )
    s = read_track(p, origin=(40.6, 22.9, 35.0))
    assert (s.lat[0], s.lon[0], s.alt[0]) == pytest.approx((40.6, 22.9, 35.0), abs=1e-9)
    assert s.lat[1] - 40.6 == pytest.approx(100 / 111_033, rel=2e-3) and s.lon[1] == pytest.approx(22.9, abs=1e-9)
    assert s.lon[2] > 22.9 and s.lat[2] == pytest.approx(40.6, abs=1e-5)  # POS_Y is east
    assert s.alt[1] == pytest.approx(85.0, abs=1e-3) and s.rel_alt[1] == 50.0
    assert s.yaw.tolist() == pytest.approx([0.0, 90.0, 90.0])  # q and -q: the same heading, clockwise from north
    assert s.t_video.tolist() == [0.0, 0.5, 1.0]


def test_airsim_damage(tmp_path: Path) -> None:
    good = AIRSIM.read_text()
    p = tmp_path / "rec.txt"
    p.write_text(good.replace("-0.0884584", "nope", 1))
    with pytest.raises(TelemetryParseError, match=r"rec.txt line 2: POS_Y 'nope' is not a number"):
        read_track(p)
    # the conversion from the local frame overflowed: latitude NaN (no fix) and longitude 57.86, silently
    p.write_text(good.replace("-0.0884584", "1e300", 1))
    with pytest.raises(TelemetryParseError, match=r"rec.txt line 2: POS_Y '1e300' m is more than 1000 km from the"):
        read_track(p)
    p.write_text(good.replace("0.999988\t", "2.5\t", 1))
    with pytest.raises(TelemetryParseError, match=r"rec.txt line 2: quaternion \[2.5, .*\] is not of unit length"):
        read_track(p)
    # line 3's quaternion (0.99992, 0.00708, -0.0102559, 0.00215091), norm 0.99998, scaled off unit length
    row = good.split("\n")[2]
    for scale, ok in ((1.008, True), (0.992, True), (1.012, False)):
        q = "\t".join(repr(float(c) * scale) for c in row.split("\t")[5:9])
        p.write_text(good.replace("0.99992\t0.00708\t-0.0102559\t0.00215091", q, 1))
        if ok:  # within 1 %: read
            assert len(read_track(p)) == 158
        else:
            with pytest.raises(TelemetryParseError, match=r"rec.txt line 3: quaternion .* \(norm 1.0120\)"):
                read_track(p)
    p.write_text(good[: good.rindex("\t")])  # cut inside the last row
    t = read_track(p)
    assert len(t) == 157 and t.warnings[0] == "truncated last row dropped at line 159 (9 of 10 cells)"
    with pytest.raises(TelemetryError, match=r"origin .* must be \(lat, lon, h\)"):
        read_track(AIRSIM, origin=(95.0, 0.0, 0.0))
    with pytest.raises(TelemetryError, match=r"origin applies to AirSim recordings only, this file is dji_srt"):
        read_track(OURS / "edited_timeline.SRT", origin=(40.0, 20.0, 0.0))


def test_quaternion_angles_follow_the_drone_convention() -> None:
    c, s = math.cos(math.radians(5)), math.sin(math.radians(5))
    yaw, pitch, roll = quat_ned_to_ypr([c, c, c, -c], [0, 0, s, 0], [0, s, 0, 0], [s, 0, 0, -s])
    assert yaw.tolist() == pytest.approx([10.0, 0.0, 0.0, 10.0])  # about down: clockwise seen from above
    assert pitch.tolist() == pytest.approx([0.0, 10.0, 0.0, 0.0])  # about right: nose up
    assert roll.tolist() == pytest.approx([0.0, 0.0, 10.0, 0.0])  # about forward: right side down
    nan = quat_ned_to_ypr([0.0], [0.0], [0.0], [0.0])
    assert all(math.isnan(a[0]) for a in nan)


# --- ULog -----------------------------------------------------------------------------------------------------


def _rotation_reference(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """Yaw, pitch, roll from the body-to-NED rotation matrix (a different route than the code's)."""
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    return (
        math.degrees(math.atan2(r[1, 0], r[0, 0])),
        math.degrees(-math.asin(r[2, 0])),
        math.degrees(math.atan2(r[2, 1], r[2, 2])),
    )


def test_ulog_gps_rows_checked_by_hand() -> None:
    from pyulog import ULog

    t = read_track(ULOG)
    assert (t.format, t.clock, t.alt_ref, t.attitude_of, len(t)) == (
        TelemetryFormat.ULOG,
        Clock.UTC,
        HeightRef.ELLIPSOID,
        "body",
        32,
    )
    # vehicle_gps_position[0] (pyulog dump): lat 634170622, lon 104082151 (1e-7 deg), alt_ellipsoid 106766 mm,
    # alt 66814 mm (AMSL), time_utc_usec 1618986658600345, timestamp 20471648 us since boot
    assert (t.lat[0], t.lon[0], t.alt[0]) == pytest.approx((63.4170622, 10.4082151, 106.766), abs=1e-12)
    assert t.stamp_ns[0] == 1618986658600345000 and t.stamp_ns[-1] == 1618986664800341000
    assert np.isnan(t.t_video).all() and np.isnan(t.rel_alt).all() and t.warnings == ()
    # the attitude sample nearest to the GPS sample's boot time
    ulog = ULog(str(ULOG), ["vehicle_attitude", "vehicle_gps_position"])
    att = ulog.get_dataset("vehicle_attitude").data
    j = int(np.argmin(np.abs(att["timestamp"].astype(np.int64) - 20471648)))
    ref = _rotation_reference(*(float(att[f"q[{k}]"][j]) for k in range(4)))
    assert (t.yaw[0], t.pitch[0], t.roll[0]) == pytest.approx(ref, abs=1e-4)


def test_ulog_damage(tmp_path: Path) -> None:
    data = ULOG.read_bytes()
    p = tmp_path / "cut.ulg"
    p.write_bytes(data[:300_000])
    t = read_track(p)
    assert 0 < len(t) < 32 and t.warnings[0].startswith("truncated last message dropped (the last ")
    p.write_bytes(data[:3000])
    with pytest.raises(EmptyFileError, match=r"cut.ulg: no GPS topic \(vehicle_gps_position or sensor_gps\)"):
        read_track(p)
    p.write_bytes(b"ULog\x01\x12\x35\x01")
    with pytest.raises(TelemetryParseError, match=r"cut.ulg: 8 bytes: shorter than the 16-byte ULog header"):
        read_track(p)
    with pytest.raises(TelemetryParseError, match=r"bad.ulg: does not start with the ULog magic"):
        (tmp_path / "bad.ulg").write_bytes(b"NOPE" + data[4:1000])
        read_track(tmp_path / "bad.ulg", format="ulog")


def test_ulog_video_start_gives_video_time() -> None:
    t = read_track(ULOG, video_start_ns=1618986660000000000)
    assert t.t_video[0] == pytest.approx(-1.399655) and t.t_video[-1] == pytest.approx(4.800341)


# --- sync -----------------------------------------------------------------------------------------------------


def test_recording_runs_and_clock_conversions() -> None:
    assert recording_runs([False, True, True, False, True]) == [(1, 3), (4, 5)]
    assert recording_runs([]) == [] and recording_runs([True]) == [(0, 1)]
    np.testing.assert_array_equal(t_video_from_start([2_500_000_000, -1], 1_000_000_000), [1.5, np.nan])
    assert stamp_at(10**18, [0.25]).tolist() == [10**18 + 250_000_000]
    np.testing.assert_array_equal(t_video_at(10**18, [10**18 + 250_000_000, -1]), [0.25, np.nan])
    with pytest.raises(TelemetryError, match="video_start_ns must be ns since the epoch"):
        t_video_from_start([1], -5)


def test_a_flight_log_joins_the_srt_of_the_same_flight() -> None:
    srt = read_track(OURS / "edited_timeline.SRT")
    # video time 754.5 s is 2023-09-14 17:20:05.117 on the aircraft's clock
    # video time 754.533 s is 17:20:05.150, 754.567 s is 17:20:05.184: the median offset is the middle row's
    offset = clock_offset_ns(srt)
    assert offset == _ns(2023, 9, 14, 17, 20, 5, 150_000_000) - 754_533_000_000
    log = with_video_start(read_track(DJI_CSV), 0)  # any t_video: align_to_video replaces it
    joined = align_to_video(log, srt)
    assert joined.t_video[0] == pytest.approx((log.stamp_ns[0] - offset) / 1e9)
    with pytest.raises(TelemetryError, match=r"cannot join .* \(utc clock\) to edited_timeline.SRT \(local clock\)"):
        align_to_video(read_track(DJI_CSV, utc_offset_s=7200), srt)
    with pytest.raises(TelemetryError, match=r"mavic_mini.SRT.first200lines: no sample has both a clock time"):
        clock_offset_ns(read_track(REAL / "dji_srt" / "mavic_mini.SRT.first200lines"))
    with pytest.raises(TelemetryError, match=r"the file has no clock"):
        with_video_start(read_track(REAL / "dji_srt" / "p4p_sample.SRT"), 0)


def test_every_real_file_is_read_or_refused_with_a_reason() -> None:
    files = sorted(f for f in REAL.rglob("*") if f.is_file() and "images" not in f.parts and f.name != "README.md")
    assert len(files) == 17
    refused = {}
    for f in files:
        try:
            t = read_track(f)
        except NoPositionError as err:
            refused[f.name] = str(err)
            continue
        assert len(t) > 0 and t.has_fix.any(), f
    assert refused == {"mavic_air.SRT": "mavic_air.SRT: no sample has a GPS position (2 samples, dji_srt)"}


def test_a_damaged_header_near_the_end_does_not_hang_pyulog(tmp_path: Path) -> None:
    """pyulog 1.3 loops forever on this file (it seeks back by the bogus size); we hand it whole messages only."""
    import struct

    data = ULOG.read_bytes()
    p = tmp_path / "bad.ulg"
    # byte 7556 starts a format message inside the definitions; put a type-0 header claiming 5000 bytes there
    p.write_bytes(data[:7556] + struct.pack("<HB", 5000, 0) + bytes(10))
    with pytest.raises(EmptyFileError) as err:
        read_track(p)
    assert str(err.value) == (
        "bad.ulg: no GPS topic (vehicle_gps_position or sensor_gps) in this ULog (damaged at byte 7556 "
        "(message type 0x00 is not a ULog message): kept the 7556 bytes before it, dropped the 13 after)"
    )
    # the same damage after the GPS data keeps every GPS sample before it
    whole = read_track(ULOG)
    p.write_bytes(data + struct.pack("<HB", 5000, 0) + bytes(10))
    t = read_track(p)
    assert len(t) == len(whole) and t.warnings == (
        f"damaged at byte {len(data)} (message type 0x00 is not a ULog message): kept the {len(data)} bytes "
        "before it, dropped the 13 after",
    )


def test_table_add_sample_reads_fix_then_numbers_scaled_in_order() -> None:
    """The row reader both flight-log parsers share: the fix, then each track column from its CSV
    column and scale; a column the file lacks gives NaN, a bad cell names its own line."""
    from common.telemetry.csv import _Table

    text = "lat,lon,h [ft],pitch\n55.5,10.7,10,-45\n0,0,1,\n55.5,10.7,2,abc\n"
    tab = _Table(text, Path("log.csv"), ("lat", "lon"))
    numbers = {"rel_alt": ("h", 0.3048), "pitch": ("pitch", 1.0), "yaw": ("yaw", 1.0)}
    cols: dict[str, list[float]] = {k: [] for k in ("lat", "lon", *numbers)}
    rows = tab.data()
    tab.add_sample(next(rows), cols, ("lat", "lon"), numbers)
    tab.add_sample(next(rows), cols, ("lat", "lon"), numbers)
    assert cols["lat"][0] == 55.5 and cols["lon"][0] == 10.7
    assert cols["rel_alt"][0] == pytest.approx(3.048) and cols["pitch"][0] == -45.0
    assert math.isnan(cols["yaw"][0])
    assert math.isnan(cols["lat"][1]) and math.isnan(cols["lon"][1]) and math.isnan(cols["pitch"][1])
    with pytest.raises(TelemetryParseError, match=r"log.csv line 4: pitch 'abc' is not a number"):
        tab.add_sample(next(rows), cols, ("lat", "lon"), numbers)
