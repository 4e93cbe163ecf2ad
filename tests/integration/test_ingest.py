"""`semmap run ingest` on real sockets and real Zenoh peers: MAVLink (pymavlink over loopback UDP and a
pseudo-terminal serial port), JSON lines over UDP, TCP and HTTP, and video from a file, checked
value by value at a subscriber. Nothing sleeps: the test waits for the service's liveliness token
and for messages."""

from __future__ import annotations

import asyncio
import http.client
import itertools
import json
import math
import os
import socket
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import cv2
import msgpack
import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from pymavlink.quaternion import QuaternionBase

from common.bus import Bus, Intake, Overflow, Qos
from common.counters import Counters
from common.messages import CameraInfo, Frame, Gimbal, Gps, Message, decode
from common.runtime import serve
from services.sources.ingest import Ingest
from services.sources.settings import IngestSettings

from .conftest import free_port, peer_cfg

KINDS: dict[str, type[Message]] = {"gps": Gps, "gimbal": Gimbal, "camera": CameraInfo, "frame": Frame}


class Harness:
    def __init__(self, bus: Bus, intake: Intake, ingest: Ingest) -> None:
        self.bus, self.intake, self.ingest = bus, intake, ingest
        self.got: list[Message] = []

    async def until(self, done: Callable[[list[Message]], bool], timeout: float = 20.0) -> list[Message]:
        """Messages received until ``done(all so far)`` holds."""
        while not done(self.got):
            item = await asyncio.wait_for(self.intake.get(), timeout)
            assert item is not None
            kind = item.key.rsplit("/", 1)[-1]
            self.got.append(decode(item.payload, KINDS[kind]))
        return self.got

    def of(self, cls: type[Message]) -> list[Any]:
        return [m for m in self.got if isinstance(m, cls)]

    async def counters(self) -> dict[str, int]:
        replies = await self.bus.get(self.bus.keys.stats("ingest", "ingest-test"), timeout=10.0)
        out: dict[str, int] = msgpack.unpackb(replies[0][1])["counters"]
        return out


@asynccontextmanager
async def running(endpoint: str, **settings: Any) -> AsyncIterator[Harness]:
    """An ingest service in this process (its own Zenoh peer) and a subscriber peer."""
    ingest = Ingest(IngestSettings(drone="d1", **settings))
    task = asyncio.create_task(serve(ingest, peer_cfg(endpoint, first=True, instance="ingest-test")))
    bus = await Bus.open(peer_cfg(endpoint, first=False))
    try:
        intake = Intake("sub", 10_000, Overflow.REJECT_NEW, Counters())
        bus.subscribe(bus.keys.all_telemetry, intake)
        bus.subscribe(bus.keys.all_frames, intake)
        assert not await bus.wait_alive(["ingest"], timeout=30.0), "ingest never became ready"
        # the token says the service is up, not that our subscription has reached its peer: a put before
        # that is dropped (seen once in a loaded CI run), so wait for its telemetry publisher to match
        assert ingest.ctx is not None
        own = ingest.ctx.bus
        assert await own.wait_matching(own.keys.gps("d1"), Qos.DATA, timeout=30.0), "nobody subscribes to gps"
        yield Harness(bus, intake, ingest)
    finally:
        if ingest.ctx is not None:
            ingest.ctx.stopping.set()
        code = await asyncio.wait_for(task, 30.0)
        await bus.close()
        assert code == 0


class _UdpOut:
    """What pymavlink's ``MAVLink(file)`` writes to: one datagram per packet, as MAVLink UDP links send."""

    def __init__(self, sock: socket.socket, port: int) -> None:
        self.sock, self.port = sock, port

    def write(self, data: bytes) -> None:
        self.sock.sendto(data, ("127.0.0.1", self.port))


def _gimbal_q(yaw: float, pitch: float, roll: float) -> list[float]:
    return [float(v) for v in QuaternionBase([math.radians(roll), math.radians(pitch), math.radians(yaw)]).q]


def test_mavlink_over_udp_reaches_the_bus_in_our_units_and_bad_datagrams_are_counted(endpoint: str) -> None:
    port = free_port(socket.SOCK_DGRAM)

    async def main() -> None:
        async with running(endpoint, mavlink=f"udpin:127.0.0.1:{port}") as h:
            raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            mav = mavlink2.MAVLink(_UdpOut(raw, port), 1, 1)  # pymavlink's encoder onto a real UDP socket
            good = mavlink2.MAVLink_global_position_int_message(1500, 473977418, 85455938, 488200, 41500, 0, 0, 0, 9000)
            damaged = bytearray(good.pack(mavlink2.MAVLink(None, 1, 1)))
            damaged[12] ^= 0x5A  # a payload byte: the CRC no longer matches
            mav.system_time_send(1_781_000_000_000_000, 1000)  # UTC microseconds at boot time 1000 ms
            raw.sendto(b"\x00 definitely not mavlink", ("127.0.0.1", port))
            mav.global_position_int_send(1500, 473977418, 85455938, 488200, 41500, 0, 0, 0, 9000)
            raw.sendto(bytes(damaged), ("127.0.0.1", port))
            raw.sendto(bytes(damaged[:20]), ("127.0.0.1", port))  # a packet cut short
            mav.attitude_send(1600, 0.1, -0.05, math.pi / 2, 0.0, 0.0, 0.0)  # body: no gimbal seen yet
            mav.global_position_int_send(1700, 0, 0, 0, 0, 0, 0, 0, 0)  # no fix
            mav.global_position_int_send(1750, 950000000, 0, 0, 0, 0, 0, 0, 0)  # 95 degrees north
            # vehicle-frame gimbal yaw 30 deg + vehicle yaw 90 deg; then earth frame as it is
            mav.gimbal_device_attitude_status_send(
                0,
                0,
                1800,
                mavlink2.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME,
                _gimbal_q(30.0, -60.0, 5.0),
                0,
                0,
                0,
                0,
                float("nan"),
            )
            mav.gimbal_device_attitude_status_send(
                0,
                0,
                1900,
                mavlink2.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME,
                _gimbal_q(-170.0, -90.0, 0.0),
                0,
                0,
                0,
                0,
                float("nan"),
            )
            mav.attitude_send(2000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # a gimbal was seen: heading only
            mav.mount_status_send(0, 0, -4500, 150, 1000, 0)  # centidegrees, yaw relative to the vehicle (now 0)
            mav.camera_information_send(
                2100, b"acme".ljust(32, b"\0"), b"cam".ljust(32, b"\0"), 0, 6.72, 9.6, 5.4, 1920, 1080, 0, 0, 0, b""
            )
            mav.camera_information_send(
                2200, b"acme".ljust(32, b"\0"), b"cam".ljust(32, b"\0"), 0, float("nan"), 0, 0, 0, 0, 0, 0, 0, b""
            )
            mav.global_position_int_send(2300, -338567000, 1512150000, -1000, 2000, 0, 0, 0, 0)
            got = await h.until(
                lambda g: (
                    sum(isinstance(m, Gps) for m in g) == 2
                    and any(isinstance(m, CameraInfo) for m in g)
                    and sum(isinstance(m, Gimbal) for m in g) == 4
                )
            )
            counters = await h.counters()
            raw.close()
        gps, gim, cams = h.of(Gps), h.of(Gimbal), h.of(CameraInfo)
        assert len(got) == 7
        g = gps[0]
        assert (g.drone, g.lat, g.lon, g.alt, g.alt_ref, g.rel_alt) == (
            "d1",
            47.3977418,
            8.5455938,
            488.2,
            "amsl",
            41.5,
        )
        assert g.stamp_ns == 1_781_000_000_500_000_000  # boot 1500 ms on the SYSTEM_TIME clock
        assert (gps[1].lat, gps[1].lon, gps[1].alt, gps[1].rel_alt) == (-33.8567, 151.215, -1.0, 2.0)
        body, vehicle_frame, earth_frame, mount = gim
        assert body.yaw == pytest.approx(90.0) and body.pitch == pytest.approx(math.degrees(-0.05))
        assert body.roll == pytest.approx(math.degrees(0.1)) and body.stamp_ns == 1_781_000_000_600_000_000
        assert (vehicle_frame.yaw, vehicle_frame.pitch, vehicle_frame.roll) == pytest.approx((120.0, -60.0, 5.0))
        assert (earth_frame.yaw, earth_frame.pitch, earth_frame.roll) == pytest.approx((-170.0, -90.0, 0.0), abs=1e-6)
        assert (mount.yaw, mount.pitch, mount.roll) == pytest.approx((10.0, -45.0, 1.5))
        c = cams[0]
        assert (c.width, c.height, c.focal_mm, c.sensor_w_mm, c.sensor_h_mm) == (
            1920,
            1080,
            pytest.approx(6.72),
            pytest.approx(9.6),
            pytest.approx(5.4),
        )
        assert counters["mavlink.dropped.bad_prefix"] == 1
        assert counters["mavlink.dropped.bad_crc"] == 1
        assert counters["mavlink.dropped.truncated"] == 1
        assert counters["mavlink.dropped.no_fix"] == 1
        assert counters["mavlink.dropped.range"] == 1
        assert counters["mavlink.dropped.camera_unknown"] == 1
        assert counters["mavlink.published.gps"] == 2 and counters["mavlink.published.gimbal"] == 4

    asyncio.run(main())


def test_mavlink_over_a_serial_port_reaches_the_bus(endpoint: str) -> None:
    master, slave = os.openpty()
    device = os.ttyname(slave)

    async def main() -> None:
        async with running(endpoint, mavlink=f"serial:{device}:57600", mavlink_time="arrival") as h:
            mav = mavlink2.MAVLink(None, 1, 1)
            t0 = time.time_ns()
            os.write(
                master,
                b"\x55\xaa noise on the line "
                + mavlink2.MAVLink_global_position_int_message(
                    10, 406328000, 229517000, 35000, 100000, 0, 0, 0, 0
                ).pack(mav),
            )
            await h.until(lambda g: len(g) == 1)
            counters = await h.counters()
        g = h.of(Gps)[0]
        assert (g.lat, g.lon, g.alt, g.rel_alt) == (40.6328, 22.9517, 35.0, 100.0)
        assert t0 <= g.stamp_ns <= time.time_ns()  # arrival time
        assert counters["mavlink.dropped.bad_prefix"] >= 1

    try:
        asyncio.run(main())
    finally:
        os.close(master)
        os.close(slave)


def _post(port: int, body: bytes) -> tuple[int, dict[str, Any]]:
    """POST ``body`` (JSON lines) to the HTTP input on ``port``: the status and the JSON answer."""
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        c.request("POST", "/telemetry", body=body, headers={"Content-Type": "application/x-ndjson"})
        r = c.getresponse()
        return r.status, json.loads(r.read())
    finally:
        c.close()


def test_json_lines_over_udp_tcp_and_http_reach_the_bus_and_bad_lines_are_counted(endpoint: str) -> None:
    udp, tcp, web = free_port(socket.SOCK_DGRAM), free_port(), free_port()
    gps = {
        "type": "gps",
        "stamp_ns": 1_781_000_000_000_000_000,
        "lat": 40.6,
        "lon": 22.9,
        "alt": 135.5,
        "alt_ref": "amsl",
        "rel_alt": 100.5,
    }

    def line(**kw: Any) -> bytes:
        return json.dumps({**gps, **kw}).encode() + b"\n"

    async def main() -> None:
        t0 = time.time_ns()
        async with running(
            endpoint,
            json_udp=f"127.0.0.1:{udp}",
            json_tcp=f"127.0.0.1:{tcp}",
            http=f"127.0.0.1:{web}",
            max_line_bytes=200,
        ) as h:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.sendto(b"{not json\n" + line(lat=40.1) + b"[1, 2]\n", ("127.0.0.1", udp))
            s.sendto(line(lat=95.0) + b'{"type": "wind", "speed": 3}\n' + b"\xff\xfe\n", ("127.0.0.1", udp))
            s.sendto(
                json.dumps({"type": "gimbal", "yaw": 91.5, "pitch": -75.0, "roll": 0.5, "drone": "d2"}).encode(),
                ("127.0.0.1", udp),
            )
            s.close()
            await h.until(lambda g: len(g) == 2)
            _, writer = await asyncio.open_connection("127.0.0.1", tcp)
            writer.write(line(lat=40.2) + b'{"type": "gps", "lat": ' + b"1" * 300 + b"}\n" + line(lat=40.3)[:30])
            await writer.drain()
            writer.write(line(lat=40.3)[30:] + b'{"type": "gps", "lat": 40.4}\n')  # a line cut across writes; no lon
            await writer.drain()
            writer.close()
            await h.until(lambda g: len(g) == 4)
            camera = {
                "type": "camera",
                "width": 640,
                "height": 480,
                "focal_mm": 4.5,
                "sensor_w_mm": 6.17,
                "sensor_h_mm": 4.55,
            }
            body = line(lat=40.5) + b"nonsense\n" + json.dumps(camera).encode()
            status, answer = await asyncio.to_thread(_post, web, body)
            await h.until(lambda g: len(g) == 6)
            counters = await h.counters()
        assert status == 200 and answer == {"accepted": 2, "dropped": 1}
        gps_msgs = h.of(Gps)
        assert [g.lat for g in gps_msgs] == [40.1, 40.2, 40.3, 40.5]
        assert all(
            (g.drone, g.stamp_ns, g.alt, g.alt_ref, g.rel_alt) == ("d1", gps["stamp_ns"], 135.5, "amsl", 100.5)
            for g in gps_msgs
        )
        gim = h.of(Gimbal)[0]
        assert (gim.drone, gim.yaw, gim.pitch, gim.roll) == ("d2", 91.5, -75.0, 0.5)
        assert t0 <= gim.stamp_ns <= time.time_ns()  # no stamp_ns: the arrival time
        cam = h.of(CameraInfo)[0]
        assert (cam.width, cam.height, cam.focal_mm, cam.sensor_w_mm, cam.sensor_h_mm) == (640, 480, 4.5, 6.17, 4.55)
        drops = {k: v for k, v in counters.items() if ".dropped." in k}
        assert drops == {
            "json_udp.dropped.not_json": 1,
            "json_udp.dropped.not_object": 1,
            "json_udp.dropped.range": 1,
            "json_udp.dropped.unknown_type": 1,
            "json_udp.dropped.not_utf8": 1,
            "json_tcp.dropped.too_long": 1,
            "json_tcp.dropped.missing": 1,
            "http.dropped.not_json": 1,
        }

    asyncio.run(main())


@pytest.mark.parametrize(
    "huge",
    [
        b'{"type": "gps", "lat": 1' + b"0" * 5000 + b', "lon": 22.9, "alt": 135.5}\n',
        # arrays nested 5,000 deep: Python's json raises RecursionError, no ValueError at all
        b'{"type": "gps", "lat": ' + b"[" * 5000 + b"]" * 5000 + b', "lon": 22.9, "alt": 135.5}\n',
    ],
    ids=["digits", "depth"],
)
def test_a_line_with_a_number_python_will_not_read_is_dropped_and_each_input_goes_on(
    endpoint: str, huge: bytes
) -> None:
    """A number of over 4,300 digits (or arrays nested past Python's recursion limit) is JSON, but
    Python's json refuses it with a ValueError that is no JSONDecodeError (a RecursionError): it went
    through the drop's handling, and the UDP input closed (asyncio closes a datagram transport whose
    protocol raises), the TCP connection and the HTTP request ended unanswered."""
    udp, tcp, web = free_port(socket.SOCK_DGRAM), free_port(), free_port()

    def line(lat: float) -> bytes:
        gps = {
            "type": "gps",
            "stamp_ns": 1_781_000_000_000_000_000,
            "lat": lat,
            "lon": 22.9,
            "alt": 135.5,
            "alt_ref": "amsl",
        }
        return json.dumps(gps).encode() + b"\n"

    async def main() -> None:
        async with running(endpoint, json_udp=f"127.0.0.1:{udp}", json_tcp=f"127.0.0.1:{tcp}",
                           http=f"127.0.0.1:{web}") as h:  # fmt: skip
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.sendto(huge + line(40.1), ("127.0.0.1", udp))
            await h.until(lambda g: len(g) == 1)
            s.sendto(line(40.2), ("127.0.0.1", udp))  # the input still open
            s.close()
            await h.until(lambda g: len(g) == 2)
            _, writer = await asyncio.open_connection("127.0.0.1", tcp)
            writer.write(huge + line(40.3))
            await writer.drain()
            writer.write(line(40.4))
            await writer.drain()
            writer.close()
            await h.until(lambda g: len(g) == 4)
            status, answer = await asyncio.to_thread(_post, web, huge + line(40.5))
            await h.until(lambda g: len(g) == 5)
            counters = await h.counters()
        assert (status, answer) == (200, {"accepted": 1, "dropped": 1})
        assert [g.lat for g in h.of(Gps)] == [40.1, 40.2, 40.3, 40.4, 40.5]
        drops = {k: v for k, v in counters.items() if ".dropped." in k}
        assert drops == {"json_udp.dropped.not_json": 1, "json_tcp.dropped.not_json": 1, "http.dropped.not_json": 1}

    asyncio.run(main())


def test_video_from_a_file_arrives_as_jpeg_frames_with_capture_times(endpoint: str, tmp_path: Path) -> None:
    path = tmp_path / "clip.mp4"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), 10.0, (96, 64))
    for i in range(6):
        img = np.zeros((64, 96, 3), np.uint8)
        img[:, i * 16 : (i + 1) * 16] = 255  # a bright band that moves: frame i has it at column 16 i
        w.write(img)
    w.release()

    async def main() -> None:
        t0 = time.time_ns()
        async with running(
            endpoint, video=str(path), video_realtime=False, camera_sensor="9.6,5.4", camera_focal_mm=6.72
        ) as h:
            await h.until(lambda g: len(h.of(Frame)) == 6 and len(h.of(CameraInfo)) == 1)
            counters = await h.counters()
        frames = h.of(Frame)
        assert [f.seq for f in frames] == list(range(6))
        stamps = [f.stamp_ns for f in frames]
        assert stamps == sorted(stamps) and t0 <= stamps[0] and stamps[-1] <= time.time_ns()
        for i, f in enumerate(frames):
            assert (f.drone, f.width, f.height, f.encoding) == ("d1", 96, 64, "jpeg")
            img = cv2.imdecode(np.frombuffer(f.data, np.uint8), cv2.IMREAD_GRAYSCALE)
            assert int(np.argmax(img.mean(axis=0)) // 16) == i
        cam = h.of(CameraInfo)[0]
        assert (cam.width, cam.height, cam.focal_mm, cam.sensor_w_mm) == (96, 64, 6.72, 9.6)
        assert counters["video.published.frame"] == 6 and counters["video.ended"] == 1

    asyncio.run(main())


def test_a_live_stream_that_drops_is_opened_again_and_seq_counts_on(endpoint: str, tmp_path: Path) -> None:
    """A stream URL (here FFmpeg's ``file://``, a live source to the capture: not paced, not waiting
    for a taker) that stops giving frames is opened again: it plays once more, its frames' ``seq``
    going on from where the first opening stopped, and the loss and the reopening are counted."""
    path = tmp_path / "clip.mp4"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), 10.0, (96, 64))
    for i in range(6):
        img = np.zeros((64, 96, 3), np.uint8)
        img[:, i * 16 : (i + 1) * 16] = 255
        w.write(img)
    w.release()

    def band(f: Frame) -> int:
        img = cv2.imdecode(np.frombuffer(f.data, np.uint8), cv2.IMREAD_GRAYSCALE)
        return int(np.argmax(img.mean(axis=0)) // 16)

    def played_again(got: list[Message]) -> bool:
        frames = [m for m in got if isinstance(m, Frame)]
        return any(band(a) == 5 and band(b) == 0 for a, b in itertools.pairwise(frames))

    async def main() -> None:
        async with running(endpoint, video=path.as_uri(), camera_sensor="9.6,5.4", camera_focal_mm=6.72) as h:
            await h.until(played_again, timeout=30.0)
            counters = await h.counters()
        frames = h.of(Frame)
        seqs = [f.seq for f in frames]
        assert seqs == sorted(set(seqs)), seqs  # on from the first opening, never from 0 again
        again = next(i for i in range(1, len(frames)) if band(frames[i - 1]) == 5 and band(frames[i]) == 0)
        assert frames[again].seq == frames[again - 1].seq + 1
        assert counters["video.dropped.link_lost"] >= 1 and counters["video.reopened"] >= 1
        assert "video.ended" not in counters

    asyncio.run(main())


def test_an_ingest_started_again_numbers_its_frames_from_0_with_later_stamps(endpoint: str, tmp_path: Path) -> None:
    """What a drone's restart mid-flight (the edge unit rebooted, the service crashed and restarted)
    gives the services: no seq is kept across processes, the stamps are the clock's. Every stage
    takes a frame for its seq and stamp (tests/integration/test_drone_restart.py)."""
    path = tmp_path / "clip.mp4"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), 10.0, (96, 64))
    for _ in range(3):
        w.write(np.zeros((64, 96, 3), np.uint8))
    w.release()

    async def main() -> list[list[Frame]]:
        runs = []
        for ep in (endpoint, f"tcp/127.0.0.1:{free_port()}"):
            async with running(ep, video=str(path), video_realtime=False) as h:
                await h.until(lambda g: len(h.of(Frame)) == 3)
            runs.append(h.of(Frame))
        return runs

    first, second = asyncio.run(main())
    assert [f.seq for f in first] == [f.seq for f in second] == [0, 1, 2]
    assert first[-1].stamp_ns < second[0].stamp_ns


def test_json_lines_naming_1000_drones_are_published_for_the_first_256_and_counted_beyond(endpoint: str) -> None:
    """A JSON line may name its drone: each one got a camera repeated every camera_every_s and three
    publishers, for good, however many a sender invented. The first 256 (--drone among them) are
    published; the lines of the others are dropped, counted."""
    tcp = free_port()
    camera = {"type": "camera", "width": 640, "height": 480, "focal_mm": 4.5, "sensor_w_mm": 6.17, "sensor_h_mm": 4.55}
    gps = {"type": "gps", "lat": 40.6, "lon": 22.9, "alt": 135.5, "alt_ref": "amsl"}
    n = 1000

    async def main() -> tuple[Ingest, int, int]:
        async with running(endpoint, json_tcp=f"127.0.0.1:{tcp}") as h:
            _, writer = await asyncio.open_connection("127.0.0.1", tcp)
            for i in range(n):
                writer.write(json.dumps({**camera, "drone": f"x{i}"}).encode() + b"\n")
                writer.write(json.dumps({**gps, "drone": f"x{i}"}).encode() + b"\n")
            await writer.drain()
            writer.close()
            loop = asyncio.get_running_loop()
            deadline = loop.time() + 30.0
            while h.ingest.counters.get("json_tcp.lines") < 2 * n and loop.time() < deadline:
                await asyncio.sleep(0.01)  # (the lines are read as they come; only the count is waited for)
            got = await h.until(lambda g: len(g) >= 2 * 255)
            assert h.ingest.ctx is not None
            return h.ingest, len(got), len(h.ingest.ctx.bus._publishers)

    ingest, got, publishers = asyncio.run(main())
    c = ingest.counters
    assert c.get("json_tcp.lines") == 2 * n
    assert len(ingest.cameras) == 255 and got >= 2 * 255  # d1 (--drone) is the 256th
    assert c.get("json_tcp.dropped.too_many_drones") == 2 * (n - 255)
    assert publishers <= 3 * 256, publishers
