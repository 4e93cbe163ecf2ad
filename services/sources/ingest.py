"""`semmap run ingest`: live inputs of drones that do not speak Zenoh, onto the bus.

Telemetry as JSON lines over UDP (``--json-udp HOST:PORT``), TCP (``--json-tcp``) and HTTP POST
(``--http``) (``jsonlines.py``); MAVLink over UDP, serial or TCP (``--mavlink``, ``mavlink.py``);
video from a camera device, a file or a stream URL (``--video``, ``capture.py``). Every input is an
asyncio protocol or server on the event loop, or a thread that hands its results to the loop with
``call_soon_threadsafe`` (MAVLink on serial/TCP, the video capture); the loop publishes Gps and
Gimbal (``Qos.DATA``), CameraInfo (``DATA``, and the latest of each drone again every
``camera_every_s`` for late joiners) and Frames (JPEG, ``Qos.LIVE``: dropped on congestion, as any
live video) on the DESIGN.md keys. Bad input is counted per input and reason
(``<input>.dropped.<reason>``) and dropped; the service keeps going. The liveliness token is
declared once every input is listening.

A drone (but ``--drone``) that sent nothing for ``drone_idle_s`` gives its place (one of
:data:`MAX_DRONES`) to a new one when they are all taken: its camera (no longer repeated) and its
publishers go.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import threading
import time
from collections.abc import Callable

from common.bus import Qos
from common.config import ConfigError
from common.counters import Counters
from common.limits import MAX_DRONES, NameLimit
from common.messages import CameraInfo, Frame, Gimbal, Gps, Message, MessageError, encode
from common.runtime import Context

from .capture import Capture, CapturedFrame
from .jsonlines import serve_http, serve_tcp, serve_udp
from .mavlink import MavlinkInput, MavlinkMapper, serve_mavlink_udp, start_mavlink_thread
from .settings import IngestSettings

__all__ = ["Ingest", "make"]

log = logging.getLogger(__name__)


class Ingest:
    name = "ingest"

    def __init__(self, settings: IngestSettings, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.s = settings
        self.counters = Counters()
        self.capture: Capture | None = None
        self.static_camera: tuple[float, float, float] | None = None  # focal, sensor w, h (mm)
        # a JSON line may name its drone: a camera to repeat and publishers per drone, of at most
        # MAX_DRONES drones (``--drone`` among them, always); one idle for drone_idle_s (``clock``,
        # seconds) gives its place to a new one
        self.drones = NameLimit(self.name, "drone", MAX_DRONES, self.counters, idle_s=settings.drone_idle_s,
                                on_evict=self._forget, clock=clock)  # fmt: skip
        self.drones.add(settings.drone)
        self.cameras: dict[str, CameraInfo] = {}
        self.ctx: Context | None = None

    async def warm_up(self) -> None:
        self.static_camera = self._static_camera()
        if self.s.mavlink:
            import pymavlink.dialects.v20.ardupilotmega  # noqa: F401  (the import takes a second: before ready)
        if self.s.video:
            self.capture = await asyncio.to_thread(
                Capture,
                self.s.video,
                realtime=self.s.video_realtime,
                max_fps=self.s.video_max_fps,
                jpeg_quality=self.s.jpeg_quality,
            )

    def _static_camera(self) -> tuple[float, float, float] | None:
        """The configured camera of the video: (focal mm, sensor w mm, sensor h mm)."""
        s = self.s
        sensor = s.sensor_mm()
        if s.camera:
            from common.cameras import CameraTableError, find_camera

            try:
                cam = find_camera(s.camera)
            except CameraTableError as err:
                raise ConfigError(f"ingest.camera: {err}") from None
            sensor = (cam.sensor_w_mm, cam.sensor_h_mm)
        if sensor is None:
            if s.camera_focal_mm is not None or s.camera_focal35_mm is not None:
                raise ConfigError("ingest: a camera focal length needs ingest.camera or ingest.camera_sensor")
            return None
        if s.camera_focal_mm is not None:
            focal = s.camera_focal_mm
        elif s.camera_focal35_mm is not None:
            from common.camera import FULL_FRAME_DIAGONAL_MM

            focal = s.camera_focal35_mm * (sensor[0] ** 2 + sensor[1] ** 2) ** 0.5 / FULL_FRAME_DIAGONAL_MM
        else:
            raise ConfigError("ingest: the camera needs camera_focal_mm or camera_focal35_mm")
        return focal, sensor[0], sensor[1]

    def _forget(self, drone: str) -> None:
        """Drop what the ingest holds of ``drone``, a drone it keeps no state for."""
        self.cameras.pop(drone, None)
        if self.ctx is not None:
            self.ctx.bus.forget_drone(drone)

    # -- publishing (on the event loop) --------------------------------------------------------
    def publish(self, msg: Message) -> None:
        """Put ``msg`` on its key; MessageError (a value out of range) goes back to the input."""
        assert self.ctx is not None
        keys, bus = self.ctx.bus.keys, self.ctx.bus
        payload = encode(msg)  # validates
        if isinstance(msg, Gps):
            bus.put_bytes(keys.gps(msg.drone), payload, Qos.DATA)
        elif isinstance(msg, Gimbal):
            bus.put_bytes(keys.gimbal(msg.drone), payload, Qos.DATA)
        elif isinstance(msg, CameraInfo):
            self.cameras[msg.drone] = msg
            bus.put_bytes(keys.camera_info(msg.drone), payload, Qos.DATA)
        elif isinstance(msg, Frame):
            bus.put_bytes(keys.frame(msg.drone), payload, Qos.LIVE)
        else:  # pragma: no cover - inputs make only the four kinds
            raise MessageError(f"ingest does not publish {msg.KIND} messages", reason="kind")

    def _safe(self, prefix: str, *, admit: bool = True) -> Callable[[Message], bool]:
        """``publish`` for one input: a message refused by the validation is counted as
        ``<prefix>.dropped.<reason>``; True when it was published. Without ``admit``, for a drone
        already kept, whose message it is not (a camera repeated): it keeps the drone no longer."""

        def put(msg: Message) -> bool:
            drone: str = getattr(msg, "drone", self.s.drone)  # (every kind ingest makes names one)
            if not (self.drones.admit(drone, prefix) if admit else drone in self.drones):
                return False
            try:
                self.publish(msg)
            except MessageError as err:
                self.counters.inc(f"{prefix}.dropped.{err.reason}")
                log.warning("%s: %s dropped: %s", prefix, msg.KIND, err)
                return False
            return True

        return put

    def _on_frame(self, f: CapturedFrame) -> None:
        drone = self.s.drone
        if self.static_camera is not None and drone not in self.cameras:
            self._camera_for(f.width, f.height, f.stamp_ns)
        msg = Frame(
            drone=drone, seq=f.seq, stamp_ns=f.stamp_ns, width=f.width, height=f.height, encoding="jpeg", data=f.jpeg
        )
        try:
            self.publish(msg)
        except MessageError as err:
            self.counters.inc(f"video.dropped.{err.reason}")
            return
        self.counters.inc("video.published.frame")

    def _camera_for(self, width: int, height: int, stamp_ns: int) -> None:
        assert self.static_camera is not None
        focal, sw, sh = self.static_camera
        self._safe("video")(
            CameraInfo(
                drone=self.s.drone,
                stamp_ns=stamp_ns,
                width=width,
                height=height,
                focal_mm=focal,
                sensor_w_mm=sw,
                sensor_h_mm=sh,
            )
        )

    def _on_video_end(self, reason: str) -> None:
        self.counters.inc("video.ended")
        log.info("video input %s ended: %s", self.s.video, reason)

    def _on_video_error(self, reason: str) -> None:
        self.counters.inc(f"video.dropped.{reason}")

    def _on_video_reopened(self, tries: int) -> None:
        self.counters.inc("video.reopened")
        log.info("video input %s open again (after %d tries)", self.s.video, tries)

    async def _republish_cameras(self, ctx: Context) -> None:
        """The latest CameraInfo of every drone again every ``camera_every_s`` (for late joiners)."""
        while not ctx.stopping.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(ctx.stopping.wait(), self.s.camera_every_s)
            for cam in list(self.cameras.values()):  # (of drones kept: an evicted one's goes)
                self._safe("camera", admit=False)(dataclasses.replace(cam, stamp_ns=time.time_ns()))

    # -- the service ---------------------------------------------------------------------------
    async def _until_frames_wanted(self, ctx: Context) -> None:
        """Wait until a subscriber matches this drone's frames, or the service stops."""
        wanted = asyncio.create_task(ctx.bus.wait_matching(ctx.bus.keys.frame(self.s.drone), Qos.LIVE))
        stop = asyncio.create_task(ctx.stopping.wait())
        try:
            await asyncio.wait({wanted, stop}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in (wanted, stop):
                t.cancel()

    async def run(self, ctx: Context) -> None:
        self.ctx = ctx
        s, loop = self.s, asyncio.get_running_loop()
        transports: list[asyncio.BaseTransport] = []
        servers: list[asyncio.Server] = []
        stop_threads = threading.Event()
        threads: list[threading.Thread] = []
        try:
            if s.json_udp:
                transports.append(
                    await serve_udp(*s.address("json_udp"), s.drone, self.counters, self._safe("json_udp"))
                )
            if s.json_tcp:
                servers.append(
                    await serve_tcp(
                        *s.address("json_tcp"),
                        s.drone,
                        self.counters,
                        self._safe("json_tcp"),
                        s.max_line_bytes,
                        s.max_connections,
                        s.idle_s,
                    )
                )
            if s.http:
                servers.append(
                    await serve_http(
                        *s.address("http"),
                        s.drone,
                        self.counters,
                        self._safe("http"),
                        s.max_body_bytes,
                        s.max_connections,
                        s.idle_s,
                        s.request_s,
                    )
                )
            ep = s.mavlink_endpoint()
            if ep is not None:
                inp = MavlinkInput(
                    MavlinkMapper(s.drone, s.mavlink_time, s.mount_yaw, s.mavlink_system),
                    self.counters,
                    self._safe("mavlink"),
                )
                if ep[0] == "udpin":
                    transports.append(await serve_mavlink_udp(ep[1], ep[2], inp))
                else:
                    threads.append(await asyncio.to_thread(start_mavlink_thread, *ep, inp, loop, stop_threads))
        except OSError as err:
            raise ConfigError(f"ingest: cannot listen: {err}") from err
        ctx.extra_stats["inputs"] = {
            k: getattr(s, k) for k in ("json_udp", "json_tcp", "http", "mavlink", "video") if getattr(s, k)
        }
        bound = [str(t.get_extra_info("sockname")) for t in transports]
        bound += [str(sock.getsockname()) for srv in servers for sock in srv.sockets]
        log.info("ingest: listening on %s; inputs %s", ", ".join(bound) or "nothing", ctx.extra_stats["inputs"])
        republish = asyncio.create_task(self._republish_cameras(ctx))
        ctx.ready()
        try:
            if self.capture is not None:
                if self.capture.is_file:
                    # a recorded video plays once someone takes its frames (a live camera runs on;
                    # frames nobody takes are gone in any case)
                    await self._until_frames_wanted(ctx)
                if not ctx.stopping.is_set():
                    self.capture.start(loop, self._on_frame, self._on_video_end, self._on_video_error,
                                       self._on_video_reopened)  # fmt: skip
            await ctx.stopping.wait()
        finally:
            republish.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await republish
            for t in transports:
                t.close()
            for srv in servers:
                srv.close()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(srv.wait_closed(), 2.0)
            stop_threads.set()
            if self.capture is not None:
                await asyncio.to_thread(self.capture.close)
            for th in threads:
                await asyncio.to_thread(th.join, 5.0)


def make(settings: IngestSettings) -> Ingest:
    return Ingest(settings)
