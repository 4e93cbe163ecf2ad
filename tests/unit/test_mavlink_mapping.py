"""The MAVLink gimbal quaternion (FRD -> NED) as our gimbal angles: the camera our angles make looks
where the gimbal's forward axis points, with its right side where the gimbal's right axis points;
and pymavlink-encoded byte streams through the input: gimbal frames, clocks, unknown ids."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from pymavlink.quaternion import QuaternionBase

from common.camera import gimbal_to_cam2world
from common.counters import Counters
from common.messages import CameraInfo, Gimbal, Gps, Message
from services.sources.mavlink import MavlinkInput, MavlinkMapper, quaternion_to_gimbal

NED2ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


@given(
    yaw=st.floats(-180.0, 180.0),
    pitch=st.one_of(st.floats(-89.5, 89.5), st.sampled_from([-90.0, 90.0])),
    roll=st.floats(-60.0, 60.0),
)
def test_our_angles_point_the_camera_where_the_gimbal_points(yaw: float, pitch: float, roll: float) -> None:
    q = QuaternionBase([math.radians(roll), math.radians(pitch), math.radians(yaw)])
    body2ned = np.asarray(q.dcm, dtype=np.float64)
    ours = quaternion_to_gimbal(*(float(v) for v in q.q))
    cam2world = gimbal_to_cam2world(*ours)  # OpenCV camera (x right, y down, z forward) -> ENU
    forward, right = NED2ENU @ body2ned[:, 0], NED2ENU @ body2ned[:, 1]
    assert np.allclose(cam2world[:, 2], forward, atol=1e-6)
    assert np.allclose(cam2world[:, 0], right, atol=1e-6)
    if abs(pitch) < 89.0:
        assert math.isclose(ours[1], pitch, abs_tol=1e-6)
        assert math.isclose((ours[0] - yaw + 180.0) % 360.0 - 180.0, 0.0, abs_tol=1e-6)


def _wire(*msgs: Any, src: tuple[int, int] = (1, 1)) -> bytes:
    """pymavlink's MAVLink 2 bytes of ``msgs`` from system/component ``src`` (trailing zeros cut)."""
    mav = mavlink2.MAVLink(None, *src)
    return b"".join(bytes(m.pack(mav)) for m in msgs)


def _through(data: bytes, mapper: MavlinkMapper | None = None) -> tuple[list[Message], Counters]:
    """``data`` as one byte stream through pymavlink's parser and our input (as the serial/TCP thread)."""
    counters, got = Counters(), []
    inp = MavlinkInput(mapper or MavlinkMapper("d1"), counters, lambda m: got.append(m) is None)
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    for m in parser.parse_buffer(data) or []:
        inp.message(m, 123)
    return got, counters


def _gimbal_status(boot_ms: int, flags: int, yaw: float, delta_yaw: float = 0.0) -> Any:
    return mavlink2.MAVLink_gimbal_device_attitude_status_message(
        0, 0, boot_ms, flags, _q(yaw, -30.0, 2.0), 0, 0, 0, 0, delta_yaw, 0.0, 0
    )


def _q(yaw: float, pitch: float, roll: float) -> list[float]:
    return [float(v) for v in QuaternionBase([math.radians(roll), math.radians(pitch), math.radians(yaw)]).q]


def test_a_legacy_gimbal_in_the_vehicle_frame_gets_the_attitude_heading_not_its_absent_delta_yaw() -> None:
    """Neither frame flag: MAVLink says delta_yaw is to be ignored. A gimbal older than the field sends
    40 payload bytes, which the parser fills with zeros (delta_yaw 0.0): yaw 20 off the nose with the
    nose at 100 is 120, not 20."""
    att = mavlink2.MAVLink_attitude_message(1000, 0.0, 0.0, math.radians(100.0), 0.0, 0.0, 0.0)
    legacy = _wire(att, _gimbal_status(1100, 0, 20.0))
    assert len(legacy) < 12 + 49  # the extensions are not on the wire
    got, _ = _through(legacy)
    gimbal = got[-1]
    assert isinstance(gimbal, Gimbal)
    assert (gimbal.yaw, gimbal.pitch, gimbal.roll) == pytest.approx((120.0, -30.0, 2.0))
    # with the vehicle-frame flag the message's own delta_yaw (here 0: the vehicle points north) holds
    got, _ = _through(_wire(att, _gimbal_status(1100, 32, 20.0, 0.0)))
    assert got[-1].yaw == pytest.approx(20.0)  # type: ignore[attr-defined]


def test_another_components_boot_clock_neither_moves_nor_resets_the_vehicles_utc_clock() -> None:
    """time_boot_ms is each component's own boot time and SYSTEM_TIME the sender's clock: a camera
    booted 12 s ago and a ground station's SYSTEM_TIME leave the autopilot's stamps as they are."""
    st = mavlink2.MAVLink_system_time_message(1_781_000_000_000_000, 600_000)
    gps = mavlink2.MAVLink_global_position_int_message(600_500, 473977418, 85455938, 488200, 41500, 0, 0, 0, 0)
    cam = mavlink2.MAVLink_camera_information_message(
        12_000, b"acme".ljust(32, b"\0"), b"cam".ljust(32, b"\0"), 0, 4.5, 6.17, 4.55, 4000, 3000, 0, 0, 0, b""
    )
    gcs_time = mavlink2.MAVLink_system_time_message(1_781_000_000_000_000, 0)
    data = _wire(st, gps) + _wire(cam, src=(1, 100)) + _wire(gps) + _wire(gcs_time, src=(255, 190)) + _wire(gps)
    got, _ = _through(data)
    stamps = [m.stamp_ns for m in got if isinstance(m, Gps)]
    assert stamps == [1_781_000_000_500_000_000] * 3
    camera = next(m for m in got if isinstance(m, CameraInfo))
    assert camera.stamp_ns == 123  # no SYSTEM_TIME of the camera's own clock: the arrival time


def test_only_one_vehicles_state_is_the_drones() -> None:
    """A link that relays a second vehicle (mavlink-router, a shared radio) must not mix its position
    into this drone's: the first system to send its state is the drone (or the one set), the others'
    state is dropped and counted; their SYSTEM_TIME keeps to its own sender's clock."""

    def gps(lat: int) -> Any:
        return mavlink2.MAVLink_global_position_int_message(1000, lat, 85455938, 488200, 41500, 0, 0, 0, 0)

    data = _wire(gps(473977418)) + _wire(gps(400000000), src=(2, 1)) + _wire(gps(473977419))
    got, counters = _through(data)
    assert [m.lat for m in got if isinstance(m, Gps)] == [47.3977418, 47.3977419]
    assert counters.get("mavlink.dropped.other_system") == 1
    got, counters = _through(data, MavlinkMapper("d1", system=2))
    assert [m.lat for m in got if isinstance(m, Gps)] == [40.0]
    assert counters.get("mavlink.dropped.other_system") == 2


def test_unknown_message_ids_are_counted_under_one_name() -> None:
    """A frame with an id outside the dialect (no CRC_EXTRA, so no CRC check) is one counter, not one
    per id: noise on a serial line would otherwise add counter names without bound."""
    frames = bytearray()
    for msgid in (54321, 54322, 99999):
        frame = bytearray(_wire(mavlink2.MAVLink_system_time_message(1, 1)))
        frame[7:10] = msgid.to_bytes(3, "little")
        frames += frame
    got, counters = _through(bytes(frames))
    assert got == []
    assert counters.snapshot() == {"mavlink.ignored.unknown_id": 3}


def test_a_lost_tcp_link_is_opened_again_and_both_links_messages_arrive() -> None:
    """A real TCP peer (the flight controller's MAVLink router) sends, closes, and listens again:
    the input counts the loss, connects again and maps what the second connection sends."""
    import asyncio
    import socket
    import threading

    from services.sources.mavlink import start_mavlink_thread

    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]
    boot = [mavlink2.MAVLink_system_time_message(1_781_000_000_000_000, 1000)]

    def gps(ms: int) -> Any:
        return mavlink2.MAVLink_global_position_int_message(ms, 473977418, 85455938, 488200, 41500, 0, 0, 0, 0)

    def peer() -> None:
        for batch in ([*boot, gps(1500)], [*boot, gps(2500)]):
            conn, _ = server.accept()
            conn.sendall(_wire(*batch))
            conn.close()  # the link goes away after each batch
        server.close()  # and then for good: a third connection is refused

    serving = threading.Thread(target=peer, daemon=True)
    serving.start()

    async def main() -> tuple[list[Message], Counters]:
        loop = asyncio.get_running_loop()
        counters, got = Counters(), []
        both = asyncio.Event()

        def publish(m: Message) -> bool:
            got.append(m)
            if len(got) == 2:
                both.set()
            return True

        stop = threading.Event()
        th = start_mavlink_thread("tcp", "127.0.0.1", port, MavlinkInput(MavlinkMapper("d1"), counters, publish),
                                  loop, stop)  # fmt: skip
        try:
            await asyncio.wait_for(both.wait(), 20.0)
        finally:
            stop.set()
            await asyncio.to_thread(th.join, 5.0)
        return got, counters

    try:
        got, counters = asyncio.run(main())
    finally:
        server.close()
    assert [m.stamp_ns for m in got if isinstance(m, Gps)] == [1_781_000_000_500_000_000, 1_781_000_001_500_000_000]
    assert counters.get("mavlink.reconnects") == 1 and counters.get("mavlink.dropped.link_lost") >= 1
