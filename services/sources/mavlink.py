"""MAVLink telemetry (pymavlink) -> Gps, Gimbal and CameraInfo in DESIGN.md's units and conventions.

Mapping (``docs/formats.md``, *MAVLink*):

- ``GLOBAL_POSITION_INT``: ``lat``, ``lon`` (int, 1e-7 degrees) -> degrees; ``alt`` (mm above sea
  level) -> metres, ``alt_ref`` ``amsl``; ``relative_alt`` (mm above home) -> ``rel_alt`` metres.
  ``lat = lon = 0`` is no fix (dropped as ``no_fix``).
- ``ATTITUDE``: ``roll``, ``pitch``, ``yaw`` (radians, vehicle body) -> degrees. Its yaw is kept as
  the vehicle's heading; it is published as the camera's Gimbal only while no gimbal message
  (below) has been seen: a camera fixed to the body.
- ``GIMBAL_DEVICE_ATTITUDE_STATUS``: quaternion ``q`` (w, x, y, z), gimbal frame to the reference
  frame (FRD to NED), -> yaw, pitch, roll (Z-Y-X Euler angles; at +-90 degrees of pitch, where
  yaw and roll are one rotation, all of it is yaw). ``flags`` say the reference: earth
  (``GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME``, or the legacy ``YAW_LOCK`` without either frame
  flag): yaw is from north as is; vehicle (``YAW_IN_VEHICLE_FRAME``, or neither flag): yaw is from
  the vehicle's nose, so the heading is added: with ``YAW_IN_VEHICLE_FRAME``, ``delta_yaw`` when
  the message has it (not NaN), else (and always without a frame flag, where MAVLink says
  ``delta_yaw`` is to be ignored: older senders lack it and it reads 0) the last ``ATTITUDE`` yaw
  (without one the sample is dropped: ``no_vehicle_yaw``).
- ``MOUNT_STATUS`` (ArduPilot): ``pointing_a`` pitch, ``pointing_b`` roll, ``pointing_c`` yaw in
  centidegrees; the yaw is relative to the vehicle (ArduPilot reports body-frame angles), so the
  ``ATTITUDE`` heading is added (``mount_yaw = "earth"`` takes it as it is).
- ``CAMERA_INFORMATION``: ``focal_length``, ``sensor_size_h``, ``sensor_size_v`` (mm),
  ``resolution_h``, ``resolution_v`` (px) -> CameraInfo; 0 or NaN (unknown) is ``camera_unknown``.
- ``SYSTEM_TIME``: ``time_unix_usec`` and ``time_boot_ms`` map the vehicle's boot clock to UTC.

Time: ``stamp_ns`` = the message's ``time_boot_ms`` on the UTC clock of the latest ``SYSTEM_TIME``
of the same sender (system and component id: each component counts its own boot time; with a
non-zero ``time_unix_usec``: the vehicle knows the time, usually from GPS); before one, or when
``time_boot_ms`` jumps back by more than 5 s (a reboot) until the next one, or with
``time = "arrival"``, the arrival time on this machine (the clock the video frames use).
Values out of range (the message validation) are dropped with its reason; other message types are
counted as ``mavlink.ignored.<TYPE>``, ids outside the dialect as ``mavlink.ignored.unknown_id``.
"""

from __future__ import annotations

import asyncio
import logging
import math
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from common.config import ConfigError
from common.counters import Counters
from common.messages import CameraInfo, Gimbal, Gps, Message

from .reopen import reopen

__all__ = [
    "MavlinkDropError",
    "MavlinkInput",
    "MavlinkMapper",
    "quaternion_to_gimbal",
    "serve_mavlink_udp",
    "start_mavlink_thread",
]

log = logging.getLogger(__name__)

YAW_LOCK = 16
YAW_IN_VEHICLE_FRAME = 32
YAW_IN_EARTH_FRAME = 64
_REBOOT_MS = 5000

Publish = Callable[[Message], bool]  # True when published
Source = tuple[int, int]  # (system id, component id) of a message's sender


class MavlinkDropError(ValueError):
    def __init__(self, msg: str, reason: str) -> None:
        super().__init__(msg)
        self.reason = reason


def _wrap(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


def quaternion_to_gimbal(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in degrees of a unit quaternion (body FRD -> NED), Z-Y-X order."""
    sinp = 2.0 * (w * y - z * x)
    if abs(sinp) >= 1.0 - 1e-9:  # camera straight down or up: the roll is folded into the yaw
        pitch = math.copysign(90.0, sinp)
        yaw = math.degrees(math.atan2(2.0 * (w * z - x * y), 1.0 - 2.0 * (x * x + z * z)))
        return _wrap(yaw), pitch, 0.0
    roll = math.degrees(math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)))
    pitch = math.degrees(math.asin(sinp))
    yaw = math.degrees(math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))
    return _wrap(yaw), pitch, roll


@dataclass
class BootClock:
    """One sender's boot clock on UTC, from its latest ``SYSTEM_TIME``."""

    boot_to_utc_ns: int
    system_boot_ms: int


def _source(m: Any) -> Source:
    return int(m.get_srcSystem()), int(m.get_srcComponent())


@dataclass
class MavlinkMapper:
    """MAVLink messages of one vehicle -> our messages. ``handle`` returns what to publish or
    raises :class:`MavlinkDropError`."""

    drone: str
    time_mode: str = "auto"  # auto | arrival
    mount_yaw: str = "vehicle"  # vehicle | earth
    system: int = 0  # the vehicle's MAVLink system id; 0: the first system that sends its state
    clocks: dict[Source, BootClock] = field(default_factory=dict)  # each sender's own boot clock
    vehicle_yaw: float | None = None
    gimbal_seen: bool = False

    def stamp(self, m: Any, arrive_ns: int) -> int:
        """``m.time_boot_ms`` on the UTC clock of its sender's latest ``SYSTEM_TIME`` (each
        component has its own boot time), else the arrival time."""
        src = _source(m)
        clock = self.clocks.get(src)
        if self.time_mode == "arrival" or clock is None:
            return arrive_ns
        boot_ms = int(m.time_boot_ms)
        if boot_ms + _REBOOT_MS < clock.system_boot_ms:  # rebooted: wait for a new SYSTEM_TIME
            del self.clocks[src]
            return arrive_ns
        return boot_ms * 1_000_000 + clock.boot_to_utc_ns

    def handle(self, m: Any, arrive_ns: int) -> list[Message]:
        kind = m.get_type()
        handler = getattr(self, "_" + kind.lower(), None)
        if handler is None:
            return []
        if kind != "SYSTEM_TIME":  # the vehicle's state: one system's (a clock is per sender anyway)
            sysid = int(m.get_srcSystem())
            if not self.system:
                self.system = sysid
                log.info("mavlink: %s is system %d (set ingest.mavlink_system to choose)", self.drone, sysid)
            elif sysid != self.system:
                raise MavlinkDropError(f"{kind} of system {sysid}, not {self.drone}'s {self.system}", "other_system")
        out: list[Message] = handler(m, arrive_ns)
        return out

    def handles(self, kind: str) -> bool:
        return hasattr(self, "_" + kind.lower())

    @staticmethod
    def _finite(*values: float) -> None:
        if not all(math.isfinite(v) for v in values):
            raise MavlinkDropError(f"non-finite value in {values}", "bad_value")

    def _system_time(self, m: Any, arrive_ns: int) -> list[Message]:
        if int(m.time_unix_usec) > 0:
            boot_ms = int(m.time_boot_ms)
            self.clocks[_source(m)] = BootClock(int(m.time_unix_usec) * 1000 - boot_ms * 1_000_000, boot_ms)
        return []

    def _global_position_int(self, m: Any, arrive_ns: int) -> list[Message]:
        if m.lat == 0 and m.lon == 0:
            raise MavlinkDropError("lat = lon = 0: no fix", "no_fix")
        return [
            Gps(
                drone=self.drone,
                stamp_ns=self.stamp(m, arrive_ns),
                lat=m.lat / 1e7,
                lon=m.lon / 1e7,
                alt=m.alt / 1000.0,
                alt_ref="amsl",
                rel_alt=m.relative_alt / 1000.0,
            )
        ]

    def _attitude(self, m: Any, arrive_ns: int) -> list[Message]:
        self._finite(m.roll, m.pitch, m.yaw)
        self.vehicle_yaw = _wrap(math.degrees(m.yaw))
        if self.gimbal_seen:
            return []
        return [
            Gimbal(
                drone=self.drone,
                stamp_ns=self.stamp(m, arrive_ns),
                yaw=self.vehicle_yaw,
                pitch=math.degrees(m.pitch),
                roll=math.degrees(m.roll),
            )
        ]

    def _heading(self, delta_yaw: float | None) -> float:
        if delta_yaw is not None and math.isfinite(delta_yaw):
            return math.degrees(delta_yaw)
        if self.vehicle_yaw is None:
            raise MavlinkDropError("a vehicle-frame gimbal yaw and no vehicle heading yet (ATTITUDE)", "no_vehicle_yaw")
        return self.vehicle_yaw

    def _gimbal_device_attitude_status(self, m: Any, arrive_ns: int) -> list[Message]:
        w, x, y, z = (float(v) for v in m.q)
        self._finite(w, x, y, z)
        norm = math.sqrt(w * w + x * x + y * y + z * z)
        if abs(norm - 1.0) > 0.01:
            raise MavlinkDropError(f"quaternion of norm {norm:.4f}", "bad_quaternion")
        yaw, pitch, roll = quaternion_to_gimbal(w / norm, x / norm, y / norm, z / norm)
        flags = int(m.flags)
        delta_yaw: float | None = None  # MAVLink: without a frame flag delta_yaw is to be ignored
        if flags & YAW_IN_EARTH_FRAME:
            earth = True
        elif flags & YAW_IN_VEHICLE_FRAME:
            earth, delta_yaw = False, getattr(m, "delta_yaw", None)
        else:  # legacy: senders older than delta_yaw, whose missing bytes the parser reads as 0.0
            earth = bool(flags & YAW_LOCK)
        if not earth:
            yaw = _wrap(yaw + self._heading(delta_yaw))
        self.gimbal_seen = True
        return [Gimbal(drone=self.drone, stamp_ns=self.stamp(m, arrive_ns), yaw=yaw, pitch=pitch, roll=roll)]

    def _mount_status(self, m: Any, arrive_ns: int) -> list[Message]:
        pitch, roll, yaw = m.pointing_a / 100.0, m.pointing_b / 100.0, m.pointing_c / 100.0
        if self.mount_yaw == "vehicle":
            yaw = yaw + self._heading(None)
        self.gimbal_seen = True
        # MOUNT_STATUS has no time_boot_ms: the arrival time
        return [Gimbal(drone=self.drone, stamp_ns=arrive_ns, yaw=_wrap(yaw), pitch=pitch, roll=roll)]

    def _camera_information(self, m: Any, arrive_ns: int) -> list[Message]:
        vals = (float(m.focal_length), float(m.sensor_size_h), float(m.sensor_size_v))
        if not all(math.isfinite(v) and v > 0 for v in vals) or m.resolution_h <= 0 or m.resolution_v <= 0:
            raise MavlinkDropError(
                f"focal length / sensor size / resolution unknown: {vals}, {m.resolution_h}x{m.resolution_v}",
                "camera_unknown",
            )
        return [
            CameraInfo(
                drone=self.drone,
                stamp_ns=self.stamp(m, arrive_ns),
                width=int(m.resolution_h),
                height=int(m.resolution_v),
                focal_mm=vals[0],
                sensor_w_mm=vals[1],
                sensor_h_mm=vals[2],
            )
        ]


def _bad_reason(text: str) -> str:
    t = text.lower()
    if "crc" in t:
        return "bad_crc"
    if "prefix" in t:
        return "bad_prefix"
    if "unknown mavlink message id" in t:
        return "unknown_id"
    return "bad_data"


class MavlinkInput:
    """Counts and maps the messages of one MAVLink input, on the event loop."""

    def __init__(self, mapper: MavlinkMapper, counters: Counters, publish: Publish) -> None:
        self.mapper, self.counters, self.publish = mapper, counters, publish
        self._warned: set[str] = set()

    def drop(self, reason: str, text: str) -> None:
        self.counters.inc(f"mavlink.dropped.{reason}")
        if reason not in self._warned:
            self._warned.add(reason)
            log.warning("mavlink: dropped (%s): %s", reason, text)

    def reconnected(self, name: str, tries: int) -> None:
        self.counters.inc("mavlink.reconnects")
        log.info("mavlink: %s open again (after %d tries)", name, tries)

    def message(self, m: Any, arrive_ns: int) -> None:
        kind = m.get_type()
        if kind == "BAD_DATA":
            reason = _bad_reason(str(getattr(m, "reason", "")))
            if reason == "unknown_id":
                self.counters.inc("mavlink.ignored.unknown_id")
            else:
                self.drop(reason, str(getattr(m, "reason", "")))
            return
        if kind.startswith("UNKNOWN_"):  # an id outside the dialect: no CRC_EXTRA, so nothing checked
            self.counters.inc("mavlink.ignored.unknown_id")
            return
        self.counters.inc("mavlink.messages")
        if not self.mapper.handles(kind):
            self.counters.inc(f"mavlink.ignored.{kind}")
            return
        try:
            out = self.mapper.handle(m, arrive_ns)
        except MavlinkDropError as err:
            self.drop(err.reason, f"{kind}: {err}")
            return
        for msg in out:
            if self.publish(msg):
                self.counters.inc(f"mavlink.published.{msg.KIND}")


class _MavlinkUdp(asyncio.DatagramProtocol):
    """One datagram = whole MAVLink packets (how every MAVLink UDP link sends them). A datagram
    with a damaged or cut packet counts once as ``mavlink.dropped.<reason>``; its intact packets
    are used."""

    def __init__(self, inp: MavlinkInput) -> None:
        from pymavlink.dialects.v20 import ardupilotmega

        self.inp = inp
        self.dialect = ardupilotmega

    def datagram_received(self, data: bytes, addr: tuple[str | object, ...]) -> None:
        arrive = time.time_ns()
        c = self.inp.counters
        c.inc("mavlink.datagrams")
        parser = self.dialect.MAVLink(None)  # a fresh parser: nothing carries over between datagrams
        parser.robust_parsing = True
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception as err:  # pymavlink raises assorted errors on hostile bytes
            self.inp.drop("bad_data", f"datagram of {len(data)} bytes: {err}")
            return
        damage = [m for m in msgs if m.get_type() == "BAD_DATA" and _bad_reason(str(m.reason)) != "unknown_id"]
        if damage:
            self.inp.drop(_bad_reason(str(damage[0].reason)), f"datagram of {len(data)} bytes: {damage[0].reason}")
        elif parser.buf_len() > 0:
            self.inp.drop("truncated", f"datagram of {len(data)} bytes ends inside a packet")
        for m in msgs:
            if m.get_type() != "BAD_DATA" or _bad_reason(str(m.reason)) == "unknown_id":
                self.inp.message(m, arrive)


async def serve_mavlink_udp(host: str, port: int, inp: MavlinkInput) -> asyncio.DatagramTransport:
    loop = asyncio.get_running_loop()
    transport, _ = await loop.create_datagram_endpoint(lambda: _MavlinkUdp(inp), local_addr=(host, port))
    return transport


def _open_stream(kind: str, address: str, port: int) -> tuple[Callable[[], bytes], Callable[[], None]]:
    """(read some bytes or b"" on timeout, close) of a serial port (pyserial) or a TCP connection."""
    if kind == "serial":
        import serial

        try:
            port_ = serial.Serial(address, baudrate=port, timeout=0.2)
        except (serial.SerialException, ValueError) as err:
            msg = f"ingest.mavlink: cannot open {address}: {err}"
            raise ConfigError(msg) from err
        return (lambda: bytes(port_.read(4096))), port_.close
    try:
        sock = socket.create_connection((address, port), timeout=10.0)
    except OSError as err:
        msg = f"ingest.mavlink: cannot connect to tcp:{address}:{port}: {err}"
        raise ConfigError(msg) from err
    sock.settimeout(0.2)

    def read() -> bytes:
        try:
            data = sock.recv(4096)
        except TimeoutError:
            return b""
        if not data:
            raise ConnectionError("the MAVLink TCP peer closed the connection")
        return data

    return read, sock.close


def start_mavlink_thread(
    kind: str, address: str, port: int, inp: MavlinkInput, loop: asyncio.AbstractEventLoop, stop: threading.Event
) -> threading.Thread:
    """Read a MAVLink byte stream (``kind`` ``serial``: device and baud; ``tcp``: host and port) on
    a thread with pymavlink's parser (MAVLink 1 and 2); each message, and each damaged stretch of
    bytes, goes to the loop with ``call_soon_threadsafe``. The first open is checked here (a
    :class:`ConfigError` if it fails); a link lost later (a port unplugged, the peer closing) is
    counted ``mavlink.dropped.link_lost`` and opened again on :mod:`.reopen`'s schedule, each success
    counted ``mavlink.reconnects``, until ``stop``."""
    name = f"{kind}:{address}"
    stream = _open_stream(kind, address, port)

    def run() -> None:
        link = stream
        while True:
            _read_until_lost(link, inp, loop, stop, name)
            again = None if stop.is_set() else reopen(lambda: _open_stream(kind, address, port), stop)
            if again is None:
                return
            link, tries = again
            loop.call_soon_threadsafe(inp.reconnected, name, tries)

    t = threading.Thread(target=run, name=f"mavlink-{kind}", daemon=True)
    t.start()
    return t


def _read_until_lost(
    stream: tuple[Callable[[], bytes], Callable[[], None]],
    inp: MavlinkInput,
    loop: asyncio.AbstractEventLoop,
    stop: threading.Event,
    name: str,
) -> None:
    """Parse one open link until ``stop`` or until it fails (counted as lost); closes it. A new
    parser each time: bytes of a packet cut by the loss do not join the next link's."""
    from pymavlink.dialects.v20 import ardupilotmega

    read, close = stream
    parser = ardupilotmega.MAVLink(None)
    parser.robust_parsing = True
    try:
        while not stop.is_set():
            data = read()
            if not data:
                continue
            arrive = time.time_ns()
            for m in parser.parse_buffer(data) or []:
                loop.call_soon_threadsafe(inp.message, m, arrive)
    except Exception as err:  # a port that goes away: counted, and opened again
        if not stop.is_set():
            loop.call_soon_threadsafe(inp.drop, "link_lost", f"{name}: {err}")
    finally:
        close()
