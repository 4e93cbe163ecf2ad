"""The projector's time sync: the pose at a heatmap's time from the telemetry around it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from numpy.typing import NDArray

from common.camera import gimbal_to_cam2world
from common.messages import Gimbal, Gps
from services.projector.sync import CONFIRM, WAIT, Pose, TelemetryBuffer, slerp_rotation

S = 1_000_000_000  # ns per second
T0 = 1_700_000_000 * S


def _gps(t: float, lat: float, lon: float, alt: float, rel_alt: float | None = None) -> Gps:
    return Gps(drone="d1", stamp_ns=T0 + round(t * S), lat=lat, lon=lon, alt=alt, rel_alt=rel_alt)


def _gimbal(t: float, yaw: float, pitch: float = -60.0, roll: float = 0.0) -> Gimbal:
    return Gimbal(drone="d1", stamp_ns=T0 + round(t * S), yaw=yaw, pitch=pitch, roll=roll)


def _angle_deg(a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
    """The angle (degrees) of the rotation from ``a`` to ``b``."""
    return math.degrees(math.acos(float(np.clip((np.trace(a.T @ b) - 1.0) / 2.0, -1.0, 1.0))))


def _pose(buf: TelemetryBuffer, t: float, max_gap_s: float = 1.0) -> Pose:
    p = buf.pose_at(T0 + round(t * S), max_gap_s)
    assert isinstance(p, Pose), p
    return p


def test_position_and_angles_are_interpolated_between_the_samples_around_the_time() -> None:
    buf = TelemetryBuffer()
    buf.add(_gps(0.0, 40.0, 22.0, 100.0, rel_alt=50.0))
    buf.add(_gps(1.0, 40.001, 22.002, 110.0, rel_alt=60.0))
    buf.add(_gimbal(0.0, 10.0, -80.0, 2.0))
    buf.add(_gimbal(0.5, 20.0, -60.0, -2.0))
    p = _pose(buf, 0.25)
    assert (p.lat, p.lon, p.alt, p.rel_alt) == pytest.approx((40.00025, 22.0005, 102.5, 52.5), abs=1e-9)
    assert (p.yaw, p.pitch, p.roll) == pytest.approx((15.0, -70.0, 0.0))
    assert p.alt_ref == "ellipsoid" and p.stamp_ns == T0 + S // 4
    # the orientation: halfway along the shortest arc between the two gimbal samples' rotations
    r0, r1 = gimbal_to_cam2world(10.0, -80.0, 2.0), gimbal_to_cam2world(20.0, -60.0, -2.0)
    assert _angle_deg(r0, p.cam2world) == pytest.approx(_angle_deg(r0, r1) / 2, abs=1e-6)
    assert _angle_deg(p.cam2world, r1) == pytest.approx(_angle_deg(r0, r1) / 2, abs=1e-6)
    assert _angle_deg(p.cam2world, gimbal_to_cam2world(15.0, -70.0, 0.0)) < 1.0
    # at a sample's own time: that sample, exactly
    q = _pose(buf, 0.5)
    assert (q.yaw, q.pitch, q.roll) == (20.0, -60.0, -2.0)
    np.testing.assert_allclose(q.cam2world, gimbal_to_cam2world(20.0, -60.0, -2.0), atol=1e-12)
    assert q.lat == pytest.approx(40.0005)


def test_samples_arriving_out_of_order_are_placed_by_their_stamps() -> None:
    buf = TelemetryBuffer()
    for msg in (_gps(1.0, 41.0, 23.0, 200.0), _gimbal(1.0, 30.0), _gps(0.0, 40.0, 22.0, 100.0), _gimbal(0.0, 10.0)):
        buf.add(msg)
    p = _pose(buf, 0.5)
    assert (p.lat, p.lon, p.alt, p.yaw) == pytest.approx((40.5, 22.5, 150.0, 20.0))
    assert p.rel_alt is None  # not known at both ends


@pytest.mark.parametrize(
    ("yaw0", "yaw1", "f", "want"),
    [(179.0, -179.0, 0.5, 180.0), (179.0, -179.0, 0.25, 179.5), (179.0, -179.0, 0.75, -179.5),
     (-170.0, 170.0, 0.5, 180.0), (350.0, 10.0, 0.5, 0.0), (-90.0, 90.0 - 1e-9, 0.5, 0.0)],
)  # fmt: skip
def test_yaw_goes_the_short_way_round_the_circle(yaw0: float, yaw1: float, f: float, want: float) -> None:
    buf = TelemetryBuffer()
    buf.add(_gps(0.0, 40.0, 22.0, 100.0))
    buf.add(_gps(1.0, 40.0, 22.0, 100.0))
    buf.add(_gimbal(0.0, yaw0))
    buf.add(_gimbal(1.0, yaw1))
    p = _pose(buf, f)
    # the same direction (179 -> -179 passes 180, not 0); -180 and 180 are one yaw
    assert math.cos(math.radians(p.yaw - want)) == pytest.approx(1.0, abs=1e-9)
    assert -180.0 <= p.yaw <= 180.0
    assert _angle_deg(p.cam2world, gimbal_to_cam2world(want, -60.0, 0.0)) < 0.05


def test_times_outside_the_telemetry_wait_or_are_refused_with_their_reason() -> None:
    buf = TelemetryBuffer()
    assert buf.pose_at(T0) == WAIT  # nothing yet: wait for it
    buf.add(_gps(0.0, 40.0, 22.0, 100.0))
    buf.add(_gimbal(0.0, 0.0))
    buf.add(_gps(0.2, 40.0, 22.0, 100.0))
    assert buf.pose_at(T0 + S // 10) == WAIT  # the gimbal has nothing after it yet
    buf.add(_gimbal(0.2, 0.0))
    assert isinstance(buf.pose_at(T0 + S // 10), Pose)
    assert buf.pose_at(T0 + S // 5 + 1) == WAIT  # after the newest sample
    assert buf.pose_at(T0 - 1) == "before_telemetry"
    buf.add(_gps(3.2, 40.0, 22.0, 100.0))
    buf.add(_gimbal(3.2, 0.0))
    assert buf.pose_at(T0 + 2 * S, max_gap_s=1.0) == "telemetry_gap"  # between samples 3 s apart
    assert isinstance(buf.pose_at(T0 + 2 * S, max_gap_s=5.0), Pose)
    assert isinstance(buf.pose_at(T0 + 3 * S + S // 5), Pose)  # at the sample after the gap
    assert buf.newest_ns == T0 + 3 * S + S // 5


def test_old_samples_are_forgotten_after_keep_s() -> None:
    buf = TelemetryBuffer(keep_s=2.0)
    for t in np.arange(0.0, 10.01, 0.5):
        buf.add(_gps(float(t), 40.0, 22.0, 100.0))
        buf.add(_gimbal(float(t), 0.0))
    assert buf.pose_at(T0 + 7 * S) == "before_telemetry"
    assert isinstance(buf.pose_at(T0 + 8 * S + S // 4), Pose)


def _fly(buf: TelemetryBuffer, times: list[float]) -> int:
    """Samples of both series at ``times`` (seconds after T0), north 1e-5 degrees a second; the
    number the buffer dropped as glitches."""
    dropped = 0
    for t in times:
        dropped += buf.add(_gps(t, 40.0 + 1e-5 * t, 22.0, 100.0))
        dropped += buf.add(_gimbal(t, 10.0))
    return dropped


def test_one_sample_stamped_an_hour_ahead_is_a_glitch_and_the_flight_goes_on_being_placed() -> None:
    """One far-future stamp (a GPS time glitch) became the newest sample: every real one was older
    than its window and cut, and the drone's heatmaps were dropped 'before_telemetry' for good."""
    buf = TelemetryBuffer(keep_s=60.0)
    assert _fly(buf, [0.1 * i for i in range(100)]) == 0
    assert _fly(buf, [3600.0]) == 0  # held, not taken
    assert _fly(buf, [10.0 + 0.1 * i for i in range(100)]) == 2  # the next gps and gimbal samples drop it
    assert _pose(buf, 15.05).lat == pytest.approx(40.0 + 1e-5 * 15.05)
    assert buf.pose_at(T0 + 3600 * S) == WAIT  # nothing is known there


def test_a_clock_that_moved_on_for_good_is_followed_after_a_few_samples_and_none_of_them_is_lost() -> None:
    """A source that booted on its own clock and then got GPS time (or restarted on another one): its
    samples are held until CONFIRM of them in a row lie that far ahead, then the series goes on
    from them, the held ones included."""
    buf = TelemetryBuffer(keep_s=60.0)
    _fly(buf, [0.1 * i for i in range(100)])
    late = [7200.0 + 0.1 * i for i in range(CONFIRM - 1)]
    assert _fly(buf, late) == 0
    assert buf.pose_at(T0 + 7200 * S) == WAIT  # held: not yet the drone's clock
    assert _fly(buf, [7200.0 + 0.1 * i for i in range(CONFIRM - 1, 20)]) == 0
    assert _pose(buf, 7200.05).lat == pytest.approx(40.0 + 1e-5 * 7200.05)  # the first held ones are there
    assert buf.pose_at(T0 + 5 * S) == "before_telemetry"  # the old clock's samples went


def test_a_clock_that_went_back_is_followed_after_a_few_samples_and_none_of_them_is_lost() -> None:
    """A replay restarted an hour back (or a source rebooted onto 1970): its samples lie more than
    keep_s before the newest. Until 2026-12-24 each was cut as too old, and the drone's heatmaps were
    dropped 'before_telemetry' until the projector restarted; now they are held until CONFIRM of them
    in a row lie that far back, then the series goes on from them, as for a clock that moved on."""
    buf = TelemetryBuffer(keep_s=60.0)
    _fly(buf, [0.1 * i for i in range(100)])
    back = [-3600.0 + 0.1 * i for i in range(CONFIRM - 1)]
    assert _fly(buf, back) == 0
    assert buf.pose_at(T0 - 3600 * S) == "before_telemetry"  # held: not yet the drone's clock
    assert _pose(buf, 5.05).lat == pytest.approx(40.0 + 1e-5 * 5.05)
    assert _fly(buf, [-3600.0 + 0.1 * i for i in range(CONFIRM - 1, 20)]) == 0
    assert _pose(buf, -3599.95).lat == pytest.approx(40.0 + 1e-5 * -3599.95)  # the first held ones are there
    assert _pose(buf, -3598.15).lat == pytest.approx(40.0 + 1e-5 * -3598.15)
    assert buf.pose_at(T0 + 5 * S) == WAIT  # the old clock's samples went: it is the future now


def test_old_samples_between_current_ones_are_glitches_not_a_clock_that_went_back() -> None:
    """A lone sample far back, and old samples sent again (a resend, a history) between the current
    ones, fewer than CONFIRM in a row: each current sample drops the old ones held before it, and
    the flight goes on being placed."""
    buf = TelemetryBuffer(keep_s=60.0)
    _fly(buf, [0.5 * i for i in range(400)])  # 0 .. 199.5 s: the window is 139.5 .. 199.5
    assert _fly(buf, [-1_700_000_000.0]) == 0  # a lone stamp of 1970: held
    assert _fly(buf, [200.0]) == 2  # gps and gimbal: dropped by the next current sample
    dropped, n = 0, CONFIRM - 1
    for i in range(50):  # the flight's first samples sent again, CONFIRM - 1 at a time between current ones
        dropped += _fly(buf, [0.5 * (n * i + k) for k in range(n)] + [200.5 + 0.5 * i])
    assert dropped == 2 * 50 * n
    assert _pose(buf, 210.25).lat == pytest.approx(40.0 + 1e-5 * 210.25)
    assert _pose(buf, 170.25).lat == pytest.approx(40.0 + 1e-5 * 170.25)  # the window is whole
    assert buf.pose_at(T0 + 10 * S) == "before_telemetry"  # the old ones were not taken


# -- slerp -----------------------------------------------------------------------------------------
angles = st.tuples(st.floats(-180.0, 180.0), st.floats(-90.0, 30.0), st.floats(-45.0, 45.0))
steps = st.tuples(*[st.floats(-1.0, 1.0)] * 3)


@given(angles, angles, st.floats(0.0, 1.0))
def test_slerp_is_a_rotation_along_the_shortest_arc(a: tuple[float, ...], b: tuple[float, ...], f: float) -> None:
    r0, r1 = gimbal_to_cam2world(*a), gimbal_to_cam2world(*b)
    r = slerp_rotation(r0, r1, f)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(slerp_rotation(r0, r1, 0.0), r0, atol=1e-9)
    np.testing.assert_allclose(slerp_rotation(r0, r1, 1.0), r1, atol=1e-9)
    # on the geodesic: a fraction f of the whole angle from r0, the rest to r1
    whole = _angle_deg(r0, r1)
    assert _angle_deg(r0, r) == pytest.approx(f * whole, abs=1e-4)
    assert _angle_deg(r, r1) == pytest.approx((1.0 - f) * whole, abs=1e-4)
    assert whole <= 180.0


@given(angles, steps, st.floats(0.0, 1.0))
def test_slerp_agrees_with_the_gimbal_rotation_of_interpolated_angles_for_small_steps(
    a: tuple[float, ...], d: tuple[float, ...], f: float
) -> None:
    r0 = gimbal_to_cam2world(*a)
    r1 = gimbal_to_cam2world(*(x + dx for x, dx in zip(a, d, strict=True)))
    lerped = gimbal_to_cam2world(*(x + f * dx for x, dx in zip(a, d, strict=True)))
    assert _angle_deg(slerp_rotation(r0, r1, f), lerped) < 0.02


def test_slerp_takes_the_short_way_across_yaw_180() -> None:
    r0, r1 = gimbal_to_cam2world(179.0, -90.0, 0.0), gimbal_to_cam2world(-179.0, -90.0, 0.0)
    assert _angle_deg(r0, r1) == pytest.approx(2.0)
    mid = slerp_rotation(r0, r1, 0.5)
    assert _angle_deg(mid, gimbal_to_cam2world(180.0, -90.0, 0.0)) < 1e-6


@pytest.mark.parametrize(("lon0", "lon1"), [(179.9999, -179.9999), (-179.9999, 179.9999)])
def test_longitude_goes_the_short_way_across_the_antimeridian(lon0: float, lon1: float) -> None:
    buf = TelemetryBuffer()
    buf.add(_gps(0.0, 10.0, lon0, 100.0))
    buf.add(_gps(1.0, 10.0, lon1, 100.0))
    buf.add(_gimbal(0.0, 0.0))
    buf.add(_gimbal(1.0, 0.0))
    # 0.0002 degrees (22 m) apart across 180: halfway is on the antimeridian, not at lon 0
    assert abs(_pose(buf, 0.5).lon) == pytest.approx(180.0, abs=1e-9)
    assert _pose(buf, 0.25).lon == pytest.approx(lon0 + math.copysign(0.00005, lon0), abs=1e-9)


def test_a_series_keeps_at_most_8192_samples_when_the_stamps_barely_move() -> None:
    """Samples 1 us apart (a source stamping in microseconds for nanoseconds): keep_s expires none
    of them; the buffer keeps the newest 8,192 of each series, and still places a time among them."""
    buf = TelemetryBuffer(keep_s=60.0)
    n = 30_000
    for k in range(n):
        t = T0 + k * 1000
        buf.add(Gps(drone="d1", stamp_ns=t, lat=40.0, lon=22.0, alt=100.0, alt_ref="ellipsoid", rel_alt=50.0))
        buf.add(Gimbal(drone="d1", stamp_ns=t, yaw=0.0, pitch=-75.0, roll=0.0))
    assert len(buf.gps.t) == len(buf.gimbal.t) == 8192
    assert buf.gps.t[0] == T0 + (n - 8192) * 1000 and buf.newest_ns == T0 + (n - 1) * 1000
    assert isinstance(buf.pose_at(T0 + (n - 100) * 1000 + 500), Pose)
    assert buf.pose_at(T0) == "before_telemetry"


def test_wild_stamps_far_from_each_other_are_glitches_not_a_clock_that_moved_on() -> None:
    """Three wild stamps in a row, an hour, a day and a week ahead, are not one new clock: each
    drops the one held before it, and the flight goes on being placed."""
    buf = TelemetryBuffer(keep_s=60.0)
    _fly(buf, [0.1 * i for i in range(100)])
    assert _fly(buf, [3600.0, 86400.0, 7 * 86400.0]) == 4  # gps and gimbal: two wild ones dropped each
    assert _fly(buf, [10.0 + 0.1 * i for i in range(10)]) == 2  # the third, by the old clock going on
    assert _pose(buf, 10.45).lat == pytest.approx(40.0 + 1e-5 * 10.45)
