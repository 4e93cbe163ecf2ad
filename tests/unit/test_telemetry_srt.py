"""DJI subtitles: every real sample with values read by hand from the files, the cases met in the wild
(our own files under tests/data/telemetry), and one clear error per kind of damage."""

from __future__ import annotations

import datetime as dt
import math
import time
from pathlib import Path

import numpy as np
import pytest

from common.geodesy import HeightRef
from common.telemetry import (
    Clock,
    EmptyFileError,
    NoPositionError,
    TelemetryEncodingError,
    TelemetryError,
    TelemetryFormat,
    TelemetryParseError,
    read_track,
)
from tests.conftest import SHARED

SRT = SHARED / "realdata" / "dji_srt"
OURS = Path(__file__).resolve().parent.parent / "data" / "telemetry"


def _ns(y: int, mo: int, d: int, h: int, mi: int, s: int, ns: int = 0) -> int:
    """A wall-clock time read as if it were UTC -> ns since the epoch (what Clock.LOCAL stamps hold)."""
    return int(dt.datetime(y, mo, d, h, mi, s, tzinfo=dt.UTC).timestamp()) * 1_000_000_000 + ns


def _row(t, i):  # type: ignore[no-untyped-def]
    return (t.t_video[i], t.lat[i], t.lon[i], t.alt[i], t.rel_alt[i], t.yaw[i], t.pitch[i], t.roll[i], t.focal_mm35[i])


def _same(got: tuple[float, ...], want: tuple[float, ...]) -> None:
    np.testing.assert_allclose(np.array(got, dtype=float), np.array(want, dtype=float), rtol=0, atol=1e-9)


NAN = math.nan


# --- real files, 2021+ generation ---------------------------------------------------------------------------


def test_avata360_gimbal_angles_and_abs_alt_warning() -> None:
    t = read_track(SRT / "Avata360_clip.SRT")
    assert (t.format, t.clock, t.alt_ref, len(t)) == (TelemetryFormat.DJI_SRT, Clock.LOCAL, HeightRef.AMSL, 5)
    # block 1: [focal_len: 28.00] [latitude: 53.365080] [longitude: 6.460739] [rel_alt: 5.400 abs_alt: -124.744]
    #          [gb_yaw: -162.8 gb_pitch: 0.0 gb_roll: 0.0], date 2026-05-27 13:10:00.015
    _same(_row(t, 0), (0.0, 53.365080, 6.460739, -124.744, 5.4, -162.8, 0.0, 0.0, 28.0))
    assert t.stamp_ns[0] == _ns(2026, 5, 27, 13, 10, 0, 15_000_000)
    # block 5: 00:00:00,166, date 13:10:00.181
    assert t.t_video[4] == 0.166 and t.stamp_ns[4] == _ns(2026, 5, 27, 13, 10, 0, 181_000_000)
    # abs_alt - rel_alt = -130.1 m: below any land but two depressions, so it is flagged
    assert len(t.warnings) == 1 and "take-off ground at -130.1 m above sea level" in t.warnings[0]
    assert t.takeoff_height() == pytest.approx(-124.744 - 5.4)


def test_mini5pro_and_air3s_have_no_gimbal() -> None:
    t = read_track(SRT / "Mini5PRO_clip.SRT")
    # block 5: 00:00:00,160, 2026-05-27 13:14:23.071,
    #          [latitude: 53.365109] [longitude: 6.460718] [rel_alt: 6.000 abs_alt: -122.769]
    _same(_row(t, 4), (0.16, 53.365109, 6.460718, -122.769, 6.0, NAN, NAN, NAN, 24.0))
    assert t.stamp_ns[4] == _ns(2026, 5, 27, 13, 14, 23, 71_000_000)
    a = read_track(SRT / "air3S_clip.SRT")
    # block 1: [latitude: 34.270373] [longitude: -84.176160] [rel_alt: 0.000 abs_alt: 302.208], 08:28:30.219
    _same(_row(a, 0), (0.0, 34.270373, -84.176160, 302.208, 0.0, NAN, NAN, NAN, 24.0))
    assert a.stamp_ns[0] == _ns(2026, 5, 17, 8, 28, 30, 219_000_000) and a.warnings == ()
    assert a.t_video.tolist() == [0.0, 0.016, 0.032, 0.049, 0.066]


def test_neo2_without_focal_length() -> None:
    t = read_track(SRT / "neo2_clip.SRT")
    # block 5: 00:00:00,133, [latitude: 45.607181] [longitude: 13.753859] [rel_alt: 0.100 abs_alt: 114.000]
    _same(_row(t, 4), (0.133, 45.607181, 13.753859, 114.0, 0.1, NAN, NAN, NAN, NAN))
    assert t.stamp_ns[4] == _ns(2026, 5, 15, 8, 24, 18, 757_000_000)


def test_neo2_zero_coordinates_mean_no_fix() -> None:
    t = read_track(SRT / "neo2_clip_nogps.SRT")
    assert len(t) == 6
    # blocks 1-3: [latitude: 0.000000] [longitude: 0.000000]; block 4 on: 32.848932, -84.861966
    assert np.isnan(t.lat[:3]).all() and np.isnan(t.lon[:3]).all()
    assert t.has_fix.tolist() == [False, False, False, True, True, True]
    _same(_row(t, 3), (0.099, 32.848932, -84.861966, 269.099, 0.4, NAN, NAN, NAN, NAN))
    assert t.alt[0] == 269.099 and t.rel_alt[0] == 0.4  # the heights stay: only the position is missing


# --- real files, bracketed 2018-2021 generation (legacy scaling, "longtitude", s,mmm,uuu dates) ---------------


def test_air2s_legacy_scaling_and_microsecond_dates() -> None:
    t = read_track(SRT / "air2s.srt")
    assert len(t) == 17 and t.alt_ref is HeightRef.AMSL
    # block 1: 2022-08-07 13:40:40,774,808;
    #          [focal_len : 240] [latitude: 41.424724] [longitude: 2.234156] [altitude: 117.000000]
    _same(_row(t, 0), (0.0, 41.424724, 2.234156, 117.0, NAN, NAN, NAN, NAN, 24.0))
    assert t.stamp_ns[0] == _ns(2022, 8, 7, 13, 40, 40, 774_808_000)
    # block 17: 00:00:00,533, 13:40:41,308,639, [latitude: 41.424730] [longitude: 2.234102] [altitude: 117.100000]
    _same(_row(t, 16), (0.533, 41.424730, 2.234102, 117.1, NAN, NAN, NAN, NAN, 24.0))
    assert t.stamp_ns[16] == _ns(2022, 8, 7, 13, 40, 41, 308_639_000)


def test_mavic_air2() -> None:
    t = read_track(SRT / "mavic_air2.srt")
    # block 2: 00:00:00,016, 15:01:58,548,390, [latitude: 41.420685] [longitude: 2.162162] [altitude: 28.600000]
    _same(_row(t, 1), (0.016, 41.420685, 2.162162, 28.6, NAN, NAN, NAN, NAN, 24.0))
    assert t.stamp_ns[1] == _ns(2022, 5, 1, 15, 1, 58, 548_390_000)
    _same(_row(t, 24), (0.4, 41.420686, 2.162162, 29.2, NAN, NAN, NAN, NAN, 24.0))


def test_mavic2_zoom_longtitude_sic() -> None:
    t = read_track(SRT / "m2zoom.SRT.first1200lines")
    assert len(t) == 200
    # block 1: [latitude : 31.452012] [longtitude : 74.398751] [altitude: 213.983002]
    _same(_row(t, 0), (0.0, 31.452012, 74.398751, 213.983002, NAN, NAN, NAN, NAN, 24.0))
    # block 200: 00:00:03,319, 2020-04-02 15:20:02,040,739, [longtitude : 74.398750] [altitude: 214.037994]
    _same(_row(t, 199), (3.319, 31.452012, 74.398750, 214.037994, NAN, NAN, NAN, NAN, 24.0))
    assert t.stamp_ns[199] == _ns(2020, 4, 2, 15, 20, 2, 40_739_000)


def test_broken_file_keeps_the_complete_blocks_and_says_what_was_cut() -> None:
    t = read_track(SRT / "broken_incomplete2.SRT")
    # 6 blocks: block 3 ends at "[latit" inside the file, block 6 ends at "[lo" (end of file)
    assert len(t) == 5
    assert t.warnings == (
        "block 3 at line 13 is cut short (line 17 ends inside '[latit'): kept its complete fields",
        "truncated last block dropped at line 31 (block 6: line 35 ends inside '[lo')",
    )
    # block 1 (after the UTF-8 BOM):
    #   [focal_len : 280] [latitude : -34.869950] [longtitude : -57.823395] [altitude: 74.725998]
    _same(_row(t, 0), (0.0, -34.869950, -57.823395, 74.725998, NAN, NAN, NAN, NAN, 28.0))
    # block 3: the date and focal length came before the cut, the position did not
    _same(_row(t, 2), (0.08, NAN, NAN, NAN, NAN, NAN, NAN, NAN, 28.0))
    assert t.stamp_ns[2] == _ns(2020, 8, 12, 8, 55, 21, 825_085_000)
    _same(_row(t, 4), (0.16, -34.869945, -57.823383, 74.725998, NAN, NAN, NAN, NAN, 28.0))


def test_mavic_air_has_no_gps_at_all_and_is_refused() -> None:
    with pytest.raises(NoPositionError, match=r"^mavic_air.SRT: no sample has a GPS position \(2 samples, dji_srt\)$"):
        read_track(SRT / "mavic_air.SRT")
    t = read_track(SRT / "mavic_air.SRT", require_fix=False)
    assert len(t) == 2 and t.stamp_ns[1] == _ns(2018, 2, 19, 8, 4, 51, 305_846_000) and t.t_video[1] == 0.039


# --- real files, one-line and 2017 generations ------------------------------------------------------------------


def test_mavic_mini_one_line_format() -> None:
    t = read_track(SRT / "mavic_mini.SRT.first200lines")
    assert len(t) == 50 and t.alt_ref is HeightRef.TAKEOFF and t.clock is Clock.NONE
    assert (t.stamp_ns == -1).all()
    # block 1: GPS (-121.7458, 48.0771, 17), H 200.70m  (lon, lat, satellites)
    _same(_row(t, 0), (0.0, 48.0771, -121.7458, 200.7, 200.7, NAN, NAN, NAN, NAN))
    # block 50: 00:00:49,000, GPS (-121.7456, 48.0775, 16), H 200.80m
    _same(_row(t, 49), (49.0, 48.0775, -121.7456, 200.8, 200.8, NAN, NAN, NAN, NAN))


def test_phantom4pro_one_line_with_double_blank_lines() -> None:
    t = read_track(SRT / "p4p_sample.SRT")
    assert len(t) == 5 and t.t_video.tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]
    # GPS (8.2090, 47.4692, 18), H 45.60m; the file ends without a newline and that is not a truncation
    _same(_row(t, 4), (4.0, 47.4692, 8.2090, 45.6, 45.6, NAN, NAN, NAN, NAN))
    assert t.warnings == ()


def test_mavic_pro_2017_home_gps_barometer() -> None:
    t = read_track(SRT / "mavic_pro.SRT.first600lines")
    assert len(t) == 100 and t.clock is Clock.LOCAL and t.alt_ref is HeightRef.TAKEOFF
    # block 1: 00:00:01,000, HOME(149.0251,-20.2532) 2017.08.05 14:11:51, GPS(149.0251,-20.2533,16) BAROMETER:1.9
    _same(_row(t, 0), (1.0, -20.2533, 149.0251, 1.9, 1.9, NAN, NAN, NAN, NAN))
    assert t.stamp_ns[0] == _ns(2017, 8, 5, 14, 11, 51)
    # block 100: 00:01:40,000, 14:13:30, GPS(149.0240,-20.2524,16) BAROMETER:72.8
    _same(_row(t, 99), (100.0, -20.2524, 149.0240, 72.8, 72.8, NAN, NAN, NAN, NAN))
    assert t.stamp_ns[99] == _ns(2017, 8, 5, 14, 13, 30)


def test_old_format_hb_hs_and_single_digit_dates() -> None:
    t = read_track(SRT / "old_format.SRT.first120lines")
    # block 20: HOME(149.0251,-20.2532) 2017.8.5 14:12:10, GPS(149.0252,-20.2533,16) Hb:12.1 Hs:12.1
    _same(_row(t, 19), (20.0, -20.2533, 149.0252, 12.1, 12.1, NAN, NAN, NAN, NAN))
    assert t.stamp_ns[19] == _ns(2017, 8, 5, 14, 12, 10)


def test_every_real_srt_is_parsed_or_refused_with_a_reason() -> None:
    files = sorted(SRT.iterdir())
    assert len(files) == 14
    for f in files:
        try:
            t = read_track(f)
        except NoPositionError as err:
            assert f.name == "mavic_air.SRT", err
            continue
        assert t.format is TelemetryFormat.DJI_SRT and len(t) > 0 and t.has_fix.any(), f.name


def test_utc_offset_turns_the_local_clock_into_utc() -> None:
    t = read_track(SRT / "air3S_clip.SRT", utc_offset_s=-4 * 3600)  # the US east coast in May: UTC-4
    assert t.clock is Clock.UTC and t.utc_offset_s == -14400.0
    assert t.stamp_ns[0] == _ns(2026, 5, 17, 12, 28, 30, 219_000_000)
    none = read_track(SRT / "p4p_sample.SRT", utc_offset_s=3600)
    assert none.clock is Clock.NONE and (none.stamp_ns == -1).all()
    assert none.warnings == ("utc_offset_s=3600 ignored: dji_srt stamps are on the none clock",)
    with pytest.raises(TelemetryError, match=r"utc_offset_s 90000 must be finite and within \+-14 h"):
        read_track(SRT / "air3S_clip.SRT", utc_offset_s=90000)


# --- our own files for what real files in the wild also carry ---------------------------------------------------


def test_g_pry_gimbal_triples_are_pitch_roll_yaw() -> None:
    t = read_track(OURS / "g_pry_m2ea.SRT")
    # G.PRY (-62.3°, 0.0°, 88.1°): pitch, roll, yaw; F.PRY is the aircraft's and is not used
    _same(_row(t, 0), (0.0, 40.632029, 22.950631, 50.2, 50.2, 88.1, -62.3, 0.0, NAN))
    _same(_row(t, 1), (1.0, 40.632041, 22.950667, 50.4, 50.4, -179.6, -90.0, 0.5, NAN))
    _same(_row(t, 2), (2.0, 40.632055, 22.950702, 50.6, 50.6, 12.0, -45.5, -1.2, NAN))


def test_rtk_position_is_preferred_to_gps() -> None:
    t = read_track(OURS / "rtk_p4rtk.SRT")
    # RTK (120.083799, 30.213635, 28): lon, lat; HOME (...) is not the aircraft
    _same(_row(t, 0), (0.0, 30.213635, 120.083799, 76.19, 76.19, 28.2, -40.0, 0.0, NAN))
    # GPS (120.0838, 30.2137, 17) and RTK (120.083812, 30.213641, 28): RTK wins
    assert (t.lat[1], t.lon[1]) == (30.213641, 120.083812)
    # no RTK in block 3: the GPS fix is used
    assert (t.lat[2], t.lon[2]) == (30.2137, 120.0838)


def test_gps_lat_lon_alt_m_order_and_a_60_second_timecode() -> None:
    t = read_track(OURS / "gps_lat_lon_altM_m300.SRT")
    assert t.clock is Clock.LOCAL and t.alt_ref is HeightRef.TAKEOFF
    # GPS(36.6153,-6.1130,0.0M) BAROMETER:83.3M: the M marks lat, lon order; BAROMETER is above take-off
    _same(_row(t, 0), (58.0, 36.6153, -6.1130, 83.3, 83.3, NAN, NAN, NAN, NAN))
    assert t.stamp_ns[0] == _ns(2022, 6, 21, 16, 7, 15)
    # "00:00:59,000 --> 00:00:60,000" (seconds = 60 in an end time, as the Matrice writes it) parses
    _same(_row(t, 1), (59.0, 36.6153, -6.1131, 83.8, 83.8, NAN, NAN, NAN, NAN))
    _same(_row(t, 2), (60.0, 36.6154, -6.1132, 84.0, 84.0, NAN, NAN, NAN, NAN))


def test_concatenated_clips_keep_one_row_per_block_in_file_order() -> None:
    t = read_track(OURS / "concatenated_clips.SRT")
    assert len(t) == 6 and t.warnings == ()
    # index and FrameCnt restart at the 4th block; the timecodes keep running; the date jumps 5 minutes
    assert t.t_video.tolist() == [0.0, 0.033, 0.066, 0.1, 0.133, 0.166]
    assert t.stamp_ns[2] == _ns(2024, 5, 1, 10, 0, 0, 66_000_000)
    assert t.stamp_ns[3] == _ns(2024, 5, 1, 10, 5, 12, 500_000_000)
    _same(_row(t, 3), (0.1, 40.633110, 22.951800, 95.101, 60.1, 90.0, -90.0, 0.0, 48.0))


def test_naively_joined_clips_whose_timecodes_restart_are_kept_and_warned(tmp_path: Path) -> None:
    text = (OURS / "edited_timeline.SRT").read_text()
    p = tmp_path / "joined.SRT"
    p.write_text(text + text)
    t = read_track(p)
    assert len(t) == 6 and t.t_video[3] == 754.5 and t.lat[3] == -33.856784
    assert t.warnings == ("timecode goes back at line 19 (754.567 s -> 754.500 s): blocks kept in file order",)


def test_edited_timeline_timecodes_do_not_start_at_zero() -> None:
    t = read_track(OURS / "edited_timeline.SRT")
    # 00:12:34,500 --> ...: t_video is the subtitle's own time, not FrameCnt (4501) and not 0
    assert t.t_video.tolist() == [754.5, 754.533, 754.567]
    _same(_row(t, 0), (754.5, -33.856784, 151.215297, 67.8, 45.5, -123.4, -30.0, 1.5, 24.0))
    assert t.stamp_ns[2] == _ns(2023, 9, 14, 17, 20, 5, 184_000_000)


# --- damage: one clear error each, never a traceback --------------------------------------------------------------

GOOD_BLOCK = (OURS / "edited_timeline.SRT").read_text().split("\n\n")[0] + "\n\n"


def _srt(tmp_path: Path, data: str | bytes, name: str = "bad.SRT") -> Path:
    p = tmp_path / name
    p.write_bytes(data.encode() if isinstance(data, str) else data)
    return p


@pytest.mark.parametrize(
    ("text", "error", "message"),
    [
        (
            GOOD_BLOCK.replace("-33.856784", "abc"),
            TelemetryParseError,
            "bad.SRT line 5: latitude 'abc' is not a number",
        ),
        (
            GOOD_BLOCK.replace("151.215297", "191.2"),
            TelemetryParseError,
            "bad.SRT line 5: longitude 191.2 is outside [-180, 180]",
        ),
        (
            GOOD_BLOCK.replace("00:12:34,500 -->", "00:12:3x,500 -->"),
            TelemetryParseError,
            "bad.SRT line 2: timecode '00:12:3x,500 --> 00:12:34,533' is not HH:MM:SS,mmm --> HH:MM:SS,mmm",
        ),
        # hours of 400 digits overflowed a float, of 5,000 digits were Python's ValueError without the file
        (
            GOOD_BLOCK.replace("00:12:34,500 -->", "9" * 400 + ":12:34,500 -->"),
            TelemetryParseError,
            "bad.SRT line 2: timecode '999",
        ),
        (
            GOOD_BLOCK.replace("00:12:34,500 -->", "9" * 5000 + ":12:34,500 -->"),
            TelemetryParseError,
            "bad.SRT line 2: timecode '999",
        ),
        (
            GOOD_BLOCK + "2\n00:12:34,533 --> 00:12:34,567\n#@!%& ~~~~\n",
            TelemetryParseError,
            "bad.SRT line 9: '#@!%& ~~~~' is not a subtitle telemetry line",
        ),
        (
            GOOD_BLOCK.replace("2023-09-14 17:20:05.117", "2023-02-30 17:20:05.117"),
            TelemetryParseError,
            "bad.SRT line 4: date '2023-02-30 17:20:05.117' is not a valid date and time",
        ),
        (
            GOOD_BLOCK.replace("2023-09-14", "5023-09-14"),
            TelemetryParseError,
            "bad.SRT line 4: date '5023-09-14 17:20:05.117' is outside the years 1970-2262",
        ),
        (
            "1\n00:00:00,000 --> 00:00:01,000\nGPS(149.0251) BAROMETER:1.9\n",
            TelemetryParseError,
            "bad.SRT line 3: GPS(149.0251) needs at least longitude and latitude",
        ),
        (
            "1\n00:00:00,000 --> 00:00:01,000\n[latitude: 40.5] [rel_alt: 3.0 abs_alt: 9.0]\n",
            TelemetryParseError,
            "bad.SRT line 3: block 1 has a position without its longitude",
        ),
        ("junk before\n" + GOOD_BLOCK, TelemetryParseError, "bad.SRT line 1: 'junk before' comes before the first"),
        ("", EmptyFileError, "bad.SRT: the file is empty"),
        ("\n\n  \n", EmptyFileError, "bad.SRT: the file is empty"),
    ],
)
def test_damaged_srt_gives_one_precise_error(tmp_path: Path, text: str, error: type[Exception], message: str) -> None:
    with pytest.raises(error) as err:
        read_track(_srt(tmp_path, text), format="dji_srt")
    assert message in str(err.value)


@pytest.mark.parametrize(
    ("name", "line", "old", "new", "message"),
    [
        # a date line whose time is damaged: the block's stamp was silently -1 (or lost its milliseconds)
        ("Avata360_clip.SRT", 10, "13:10:00.056", "13:1O:00.056", "date '2026-05-27 13:1O:00.056' is not a date"),
        ("Avata360_clip.SRT", 10, "13:10:00.056", "13:10:00.O56", "date '2026-05-27 13:10:00.O56' is not a date"),
        ("m2zoom.SRT.first1200lines", 10, "58,737,447", "58,737,4x7", "date '2020-04-02 15:19:58,737,4x7' is not a"),
        ("mavic_pro.SRT.first600lines", 9, "14:11:52", "14:1l:52", "date '2017.08.05 14:1l:52' is not a date"),
        # a damaged height of the one-line format: rel_alt (and so alt) was silently NaN
        ("mavic_mini.SRT.first200lines", 7, "H 200.70m", "H 2O0.70m", "H '2O0.70m' is not a number"),
        ("p4p_sample.SRT", 8, "H 45.60m", "H 45.6O m", "H '45.6O' is not a number"),
        # a decimal comma: the value was silently cut at it (latitude 53, altitude 213)
        ("Avata360_clip.SRT", 11, "latitude: 53.365080", "latitude: 53,365080", "latitude '53,365080' is not a"),
        ("m2zoom.SRT.first1200lines", 11, "altitude: 213.983002", "altitude: 213,983002", "altitude '213,983002' is"),
    ],
)
def test_a_damaged_value_in_a_real_file_names_its_line_field_and_value(
    tmp_path: Path, name: str, line: int, old: str, new: str, message: str
) -> None:
    lines = (SRT / name).read_text().split("\n")
    assert old in lines[line - 1]
    lines[line - 1] = lines[line - 1].replace(old, new, 1)
    with pytest.raises(TelemetryParseError) as err:
        read_track(_srt(tmp_path, "\n".join(lines), name))
    assert str(err.value).startswith(f"{name} line {line}: {message}")


def test_a_long_line_of_letters_is_refused_in_linear_time(tmp_path: Path) -> None:
    # the key: value pattern was tried at every letter: 60,000 letters took half a minute, a megabyte hours
    start = time.perf_counter()
    with pytest.raises(TelemetryParseError, match=r"bad.SRT line 5: 'xxxx.*' is not a subtitle telemetry line"):
        read_track(_srt(tmp_path, GOOD_BLOCK.replace("[iso", "x" * 60_000 + "\n[iso", 1)))
    assert time.perf_counter() - start < 5.0


def test_a_one_line_height_of_n_a_is_absent(tmp_path: Path) -> None:
    text = (SRT / "p4p_sample.SRT").read_text().replace("H 45.60m", "H n/a", 1)
    t = read_track(_srt(tmp_path, text))
    assert math.isnan(t.rel_alt[0]) and t.rel_alt[1] == 45.6


def test_truncated_inside_a_number_drops_the_block_rather_than_keep_a_short_value(tmp_path: Path) -> None:
    text = (OURS / "edited_timeline.SRT").read_text()
    cut = text[: text.rindex("[latitude: -33.856797") + len("[latitude: -33.85")]  # the last block, mid-number
    t = read_track(_srt(tmp_path, cut))
    assert len(t) == 2 and t.warnings[0].startswith("truncated last block dropped at line 13 (block 3")


def test_a_cut_after_the_timecode_is_dropped(tmp_path: Path) -> None:
    t = read_track(_srt(tmp_path, GOOD_BLOCK + "2\n00:12:34,533 --> 00:12:34,567"))
    assert len(t) == 1 and t.warnings == ("truncated last block dropped at line 7 (block 2: no body)",)


def test_wrong_encodings(tmp_path: Path) -> None:
    latin1 = (OURS / "g_pry_m2ea.SRT").read_text().encode("latin-1")  # ° as the single byte 0xb0
    # the first ° follows 32 characters of lines 1-2 and 135 of line 3
    with pytest.raises(TelemetryEncodingError, match=r"bad.SRT line 3: byte 0xb0 at offset 167 is not UTF-8"):
        read_track(_srt(tmp_path, latin1))
    utf16 = (OURS / "g_pry_m2ea.SRT").read_text().encode("utf-16")  # with its BOM: read
    assert len(read_track(_srt(tmp_path, utf16, "u16.SRT"))) == 3
    no_bom = (OURS / "g_pry_m2ea.SRT").read_text().encode("utf-16-le")
    with pytest.raises(
        TelemetryEncodingError, match=r"u16le.SRT line 1: NUL byte in a text format \(UTF-16 without a byte order mark"
    ):
        read_track(_srt(tmp_path, no_bom, "u16le.SRT"))
    # bytes 1..255: 0x0a (a newline) at offset 9, the first non-UTF-8 byte 0x80 at offset 127
    with pytest.raises(TelemetryEncodingError, match=r"random.bin line 2: byte 0x80 at offset 127 is not UTF-8"):
        read_track(_srt(tmp_path, bytes(range(1, 256)) * 4, "random.bin"))
    with pytest.raises(TelemetryEncodingError, match=r"zeros.bin line 1: NUL byte"):
        read_track(_srt(tmp_path, bytes(64) + b"1\n", "zeros.bin"))


def test_the_simulators_srt_reads_back_with_its_clock_zone(tmp_path: Path) -> None:
    from common.sim.bundle import LOCAL_UTC_OFFSET_H, write_srt
    from common.sim.flight import frame_times
    from services.bench.telemetry import synthetic_telemetry

    tel = synthetic_telemetry(4.0)
    p = tmp_path / "video.SRT"
    write_srt(tel, 10.0, 30, 26.4, 2.5, p)
    t = read_track(p, utc_offset_s=LOCAL_UTC_OFFSET_H * 3600)
    ft = frame_times(30, 10.0)
    assert len(t) == 30 and t.clock is Clock.UTC and t.alt_ref is HeightRef.AMSL and t.warnings == ()
    np.testing.assert_allclose(t.t_video, ft, atol=5e-4)
    np.testing.assert_allclose(t.lat, np.interp(ft, tel.t_video, tel.lat), atol=5e-7)
    np.testing.assert_allclose(t.lon, np.interp(ft, tel.t_video, tel.lon), atol=5e-7)
    np.testing.assert_allclose(t.alt, np.interp(ft, tel.t_video, tel.alt) - 2.5, atol=5e-4)  # abs_alt is AMSL
    np.testing.assert_allclose(t.rel_alt, np.interp(ft, tel.t_video, tel.rel_alt), atol=5e-4)
    np.testing.assert_allclose(t.pitch, np.interp(ft, tel.t_video, tel.pitch), atol=0.05)
    stamps = np.interp(ft, tel.t_video, tel.stamp_ns.astype(np.float64))
    np.testing.assert_allclose(t.stamp_ns.astype(np.float64), stamps, atol=1e6)  # the date line has milliseconds
    assert np.all(t.focal_mm35 == 26.4)
