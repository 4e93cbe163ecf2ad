"""`semmap run replay --bundle DIR`: a recorded flight onto the bus, as a drone would send it.

Publishes the bundle's CameraInfo (at the start and every 100 frames, for late joiners), its
telemetry as Gps and Gimbal with the recorded ``stamp_ns`` (the telemetry's own clock), and its
frames (JPEG by default) with ``stamp_ns = video_start_ns + i / fps`` (the video's clock) and
``seq = i``. A telemetry sample is due when the frame captured at the same moment is: at its
``stamp_ns`` minus the bundle's ``clock.offset_s`` (telemetry clock minus video clock) on the
video's clock, which is the clock both modes pace and look ahead by.

- Real time (default): every message at its recorded time, scaled by ``--rate``. Frames are
  published with drop-on-congestion (a live link).
- ``--lossless``: first waits for the liveliness tokens of the services in ``wait_for``, then
  publishes as fast as the pipeline finishes frames: at most ``window`` frames are unfinished at
  any time (the stages' Progress records say which are finished; see ``tracker.py``), telemetry runs
  ``lookahead_s`` ahead of the frames so the projector always has the sample after a frame. A frame
  a stage's full intake refused (its record ``refused``) goes again once that stage reports another
  input of the drone finished (``tracker.py``), and every unfinished frame when a service restarts.
  It ends when every frame is finished, or fails if nothing progresses for ``idle_timeout_s``.

The telemetry is read through :func:`common.telemetry.read_track`, so every supported format works.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from common.bundle import Bundle, load_bundle, read_frames
from common.bus import Bus, Delivery, Intake, Overflow, Qos
from common.counters import Counters
from common.files import write_atomic
from common.keys import check_name
from common.messages import CameraInfo, Frame, Gimbal, Gps, Message, MessageError, Progress, decode
from common.runtime import Context
from common.telemetry import Clock, Track, apply_utc_offset, read_track

from .settings import ReplaySettings
from .tracker import KEEP, FrameTracker

__all__ = ["Replay", "make", "telemetry_messages"]

log = logging.getLogger(__name__)
# why frames of a lossless replay most often never finish: a stage that keeps only the newest
LOSSLESS_HINT = (
    "are the analyzer and the projector running with --lossless? without it they drop frames; with it, a "
    "*.refusals.unnoticed count in their @stats is a frame their full intake refused (queue, queue_bytes) "
    "without telling (the others are sent again), sent again only when a service restarts"
)


def telemetry_messages(track: Track, drone: str, video_start_ns: int) -> list[tuple[int, str, Message]]:
    """(stamp_ns, stream, message) for every sample of ``track``, in time order. A sample without an
    absolute time is placed on the video clock by its ``t_video``; one with neither is skipped."""
    out: list[tuple[int, str, Message]] = []
    ref = track.alt_ref.value
    for k in range(len(track)):
        stamp = int(track.stamp_ns[k])
        if stamp < 0:
            if not np.isfinite(track.t_video[k]):
                continue
            stamp = video_start_ns + round(float(track.t_video[k]) * 1e9)
        if np.isfinite(track.lat[k]) and np.isfinite(track.lon[k]) and np.isfinite(track.alt[k]):
            rel = float(track.rel_alt[k]) if np.isfinite(track.rel_alt[k]) else None
            fix = Gps(drone=drone, stamp_ns=stamp, lat=float(track.lat[k]), lon=float(track.lon[k]),
                      alt=float(track.alt[k]), alt_ref=ref, rel_alt=rel)  # fmt: skip
            out.append((stamp, "gps", fix))
        if np.isfinite(track.yaw[k]) and np.isfinite(track.pitch[k]):
            roll = float(track.roll[k]) if np.isfinite(track.roll[k]) else 0.0
            out.append((stamp, "gimbal", Gimbal(drone=drone, stamp_ns=stamp, yaw=float(track.yaw[k]),
                                                pitch=float(track.pitch[k]), roll=roll)))  # fmt: skip
    out.sort(key=lambda e: e[0])
    return out


def camera_message(bundle: Bundle, drone: str, stamp_ns: int) -> CameraInfo:
    c = bundle.camera
    return CameraInfo(drone=drone, stamp_ns=stamp_ns, width=c.width, height=c.height, focal_mm=c.focal_mm,
                      sensor_w_mm=c.sensor_w_mm, sensor_h_mm=c.sensor_h_mm, fx=c.fx, fy=c.fy, cx=c.cx, cy=c.cy,
                      dist=c.dist)  # fmt: skip


@dataclass
class _Encoded:
    index: int
    data: bytes | memoryview
    width: int
    height: int
    encode_ms: float


class Replay:
    name = "replay"

    def __init__(self, settings: ReplaySettings) -> None:
        self.s = settings
        self.counters = Counters()
        self.bundle: Bundle | None = None
        # a finished frame leaves ``_unfinished`` at once: kept until a resend, every frame of the
        # flight stayed there with its pixels
        self.tracker = FrameTracker(settings.complete_at, self.counters, on_done=self._finished,
                                    keep=max(KEEP, settings.window), on_resend=self._resend_refused)  # fmt: skip
        self._bus: Bus | None = None
        self._next_index = 0.0
        self._tel_i = 0
        self._tel: list[tuple[int, str, Message]] = []  # (due on the video clock, stream, message)
        self._shift_ns = 0
        self._seq0 = 0
        self._unfinished: dict[int, Frame] = {}  # lossless: published and not finished, by seq (<= window)
        self._resend = asyncio.Event()
        self._seen_tokens: set[str] = set()
        self._seen_tokens_ready = False

    async def warm_up(self) -> None:
        def load() -> tuple[Bundle, Track]:
            b = load_bundle(self.s.bundle)
            track = read_track(b.telemetry)
            if track.clock is Clock.LOCAL and b.utc_offset_s is not None:
                track = apply_utc_offset(track, b.utc_offset_s)
            return b, track

        b, self.track = await asyncio.to_thread(load)
        self.bundle = b
        self.drone = check_name("drone", self.s.drone or b.drone)
        # each message keyed by when it is due on the video clock (its stamp minus the bundle's clock
        # offset): a sample goes out with the frame captured at the same moment, whatever the clocks say
        off = round(b.clock_offset_s * 1e9)
        msgs = telemetry_messages(self.track, self.drone, b.video_start_ns)
        self.telemetry = [(s - off, kind, m) for s, kind, m in msgs]
        for w in self.track.warnings:
            log.warning("%s: %s", b.telemetry.name, w)
        log.info("bundle %s: %d frames at %.1f fps, %d telemetry messages", b.path, b.frames, b.fps,
                 len(self.telemetry))  # fmt: skip

    def _encode(self, frames: Iterator[tuple[int, NDArray[np.uint8]]]) -> _Encoded | None:
        """The next frame to publish (honouring ``fps``), encoded; ``None`` at the end."""
        assert self.bundle is not None
        step = self.bundle.fps / self.s.fps if self.s.fps else 1.0
        for i, img in frames:
            if self.s.fps and i < self._next_index:
                continue
            self._next_index = i + step
            t0 = time.perf_counter()
            if self.s.encoding == "bgr8":
                data: bytes | memoryview = np.ascontiguousarray(img).reshape(-1).data  # a view: no copy
            else:
                ext, params = (".jpg", [cv2.IMWRITE_JPEG_QUALITY, self.s.jpeg_quality]) if self.s.encoding == "jpeg" \
                    else (".png", [cv2.IMWRITE_PNG_COMPRESSION, 1])  # fmt: skip
                ok, buf = cv2.imencode(ext, img, params)
                if not ok:
                    self.counters.inc("frames.encode_failed")
                    continue
                data = buf.reshape(-1).data
            return _Encoded(i, data, img.shape[1], img.shape[0], (time.perf_counter() - t0) * 1e3)
        return None

    def _publish_frame(self, ctx: Context, enc: _Encoded, qos: Qos) -> None:
        assert self.bundle is not None
        seq = enc.index + self._seq0
        msg = Frame(drone=self.drone, seq=seq, stamp_ns=self.bundle.frame_stamp_ns(enc.index) + self._shift_ns,
                    width=enc.width, height=enc.height, encoding=self.s.encoding, data=enc.data)  # fmt: skip
        if self.counters.get("frames.published") % 100 == 0:  # before the first frame, then every 100th
            ctx.bus.put(ctx.bus.keys.camera_info(self.drone), camera_message(self.bundle, self.drone, msg.stamp_ns),
                        Qos.DATA)  # fmt: skip
        self.tracker.published(self.drone, seq, time.time_ns(), enc.encode_ms, stamp_ns=msg.stamp_ns)
        ctx.bus.put(ctx.bus.keys.frame(self.drone), msg, qos)
        if self.s.lossless:
            self._unfinished[seq] = msg
        self.counters.inc("frames.published")

    def _publish_telemetry(self, ctx: Context, upto_ns: int) -> None:
        keys = ctx.bus.keys
        while self._tel_i < len(self._tel) and self._tel[self._tel_i][0] <= upto_ns:
            _, stream, msg = self._tel[self._tel_i]
            key = keys.gps(self.drone) if stream == "gps" else keys.gimbal(self.drone)
            ctx.bus.put(key, msg, Qos.DATA)
            self.counters.inc(f"telemetry.{stream}.published")
            self._tel_i += 1

    def _finished(self, drone: str, seq: int) -> None:
        """The tracker finished frame ``seq``: it is not sent again, nor kept."""
        self._unfinished.pop(seq, None)

    def _resend_refused(self, drone: str, seqs: list[int]) -> None:
        """Lossless: frames a stage refused (its intake full), due again now that it has taken an
        input of the drone since (the tracker says when); not finished, so still kept."""
        frames = [self._unfinished[s] for s in seqs if s in self._unfinished]
        if self._bus is None or not frames:
            return
        for f in frames:
            self._bus.put(self._bus.keys.frame(self.drone), f, Qos.DATA)
        self.counters.inc("frames.resent", len(frames))
        self.counters.inc("frames.resent_refused", len(frames))  # (of frames.resent)
        log.debug("sent %d refused frames again (seq %s)", len(frames), [f.seq for f in frames])

    def _on_progress(self, item: Delivery) -> None:
        try:
            self.tracker.on_progress(decode(item.payload, Progress))
        except MessageError as err:
            self.counters.inc(f"progress.dropped.{err.reason}")

    async def run(self, ctx: Context) -> None:
        assert self.bundle is not None
        bus = ctx.bus
        self._bus = bus
        self._tel_i = 0
        self._next_index = 0.0
        progress = Intake("progress", 100_000, Overflow.REJECT_NEW, self.counters)
        bus.subscribe(bus.keys.progress_of(self.drone), progress)

        async def progress_loop() -> None:
            async for item in progress:
                self._on_progress(item)

        ptask = asyncio.create_task(progress_loop())
        resend = asyncio.create_task(self._resender(ctx)) if self.s.lossless else None
        ctx.ready()
        t_start = time.perf_counter()
        try:
            if self.s.lossless:
                missing = await bus.wait_alive(self.s.wait_for, timeout=self.s.idle_timeout_s)
                await self._watch_services(bus)
                if missing:
                    log.error("lossless replay: no %s came up in %.0f s", ", ".join(sorted(missing)),
                              self.s.idle_timeout_s)  # fmt: skip
                    ctx.exit_code = 3
                    return
            await self._replay(ctx)
        finally:
            seconds = time.perf_counter() - t_start
            if resend is not None:
                resend.cancel()
            progress.close()
            await ptask
            self._write_report(ctx, seconds)

    async def _replay(self, ctx: Context) -> None:
        """The whole flight, ``loops`` times (each pass later on the clocks by the flight's length,
        its frames numbered on), then in lossless mode the wait for the last frames."""
        assert self.bundle is not None
        b = self.bundle
        t0 = min(self.telemetry[0][0] if self.telemetry else b.video_start_ns, b.video_start_ns)
        t_end = max(self.telemetry[-1][0] if self.telemetry else 0, b.frame_stamp_ns(b.frames))
        period = t_end - t0 + round(1e9 / b.fps)
        wall0 = time.monotonic()
        for k in range(self.s.loops):
            self._shift_ns, self._seq0 = k * period, k * b.frames
            self._tel = [(s + self._shift_ns, kind, replace(m, stamp_ns=m.stamp_ns + self._shift_ns))
                         for s, kind, m in self.telemetry] if k else self.telemetry  # fmt: skip
            self._tel_i = 0
            self._next_index = 0.0
            if not await self._pass(ctx, t0, wall0) or ctx.stopping.is_set():
                break
        if self.s.lossless and not ctx.stopping.is_set() and ctx.exit_code == 0:
            ok = await self.tracker.wait(lambda: self.tracker.in_flight == 0, self.s.idle_timeout_s)
            if not ok:
                log.error("lossless replay: %d frames never finished: %s (%s)", self.tracker.in_flight,
                          self.tracker.missing()[:20], LOSSLESS_HINT)  # fmt: skip
                ctx.exit_code = 4

    async def _pass(self, ctx: Context, t0: int, wall0: float) -> bool:
        """One pass over the bundle's frames and telemetry; False where the replay must end."""
        assert self.bundle is not None
        bus, b = ctx.bus, self.bundle
        bus.put(bus.keys.camera_info(self.drone), camera_message(b, self.drone, b.video_start_ns + self._shift_ns),
                Qos.DATA)  # fmt: skip
        frames = read_frames(b)
        while not ctx.stopping.is_set():
            if self._done_frames():
                break
            enc = await asyncio.to_thread(self._encode, frames)
            if enc is None:
                break
            stamp = b.frame_stamp_ns(enc.index) + self._shift_ns
            if self.s.lossless:
                self._publish_telemetry(ctx, stamp + round(self.s.lookahead_s * 1e9))
                ok = await self.tracker.wait(lambda: self.tracker.in_flight < self.s.window, self.s.idle_timeout_s)
                if not ok:
                    log.error("lossless replay: no frame finished for %.0f s (%d in flight; %s)",
                              self.s.idle_timeout_s, self.tracker.in_flight, LOSSLESS_HINT)  # fmt: skip
                    ctx.exit_code = 4
                    return False
                self._publish_frame(ctx, enc, Qos.DATA)
            else:
                await self._pace_telemetry(ctx, t0, wall0, stamp)
                await self._sleep_until(wall0 + (stamp - t0) / 1e9 / self.s.rate, ctx)
                self._publish_frame(ctx, enc, Qos.LIVE)
        if self._done_frames():
            return False
        if self.s.lossless:
            self._publish_telemetry(ctx, self._tel[-1][0] if self._tel else 0)
        else:
            await self._pace_telemetry(ctx, t0, wall0, self._tel[-1][0] if self._tel else 0)
        return True

    def _on_alive(self, key: str, alive: bool) -> None:
        """A pipeline service came (back) up: what it may have missed is sent again."""
        if not alive:
            self.counters.inc("services.lost")
            self._seen_tokens.discard(key)  # the same instance name may come back
            return
        if key in self._seen_tokens:
            return
        if self._seen_tokens_ready:
            log.info("%s came up: sending the unfinished frames again", key)
            self._resend.set()
        self._seen_tokens.add(key)

    async def _watch_services(self, bus: Bus) -> None:
        """Follow the pipeline's tokens: one that comes up after the tokens live now makes the
        unfinished frames go again. The tokens live now are asked for (a liveliness query) once the
        subscriber is declared: its own report of them comes on another thread, at any time, and one
        that came after the first frames were published sent them again for nothing (seen with the
        machine loaded: 34 frame arrivals for 32 frames)."""
        for service in self.s.wait_for:
            bus.watch_alive(bus.keys.alive_of(service), self._on_alive)
        for service in self.s.wait_for:
            self._seen_tokens.update(await bus.alive_now(bus.keys.alive_of(service)))
        self._seen_tokens_ready = True

    async def _resender(self, ctx: Context) -> None:
        """Lossless: frames that never finished, with their telemetry, to a service that (re)started
        (their first copies may have died with its predecessor, or never reached it)."""
        while True:
            await self._resend.wait()
            self._resend.clear()
            assert self.bundle is not None
            frames = list(self._unfinished.values())
            if not frames:
                continue
            bus = ctx.bus
            bus.put(bus.keys.camera_info(self.drone), camera_message(self.bundle, self.drone, frames[0].stamp_ns),
                    Qos.DATA)  # fmt: skip
            # all the telemetry published since 2 s before the first of them: the main loop publishes
            # the next frame's telemetry before it waits for room, so a service that died meanwhile
            # missed some ahead of the last frame sent, and the next frame would fall in the hole
            lo = min(f.stamp_ns for f in frames) - round(2e9)
            for due, stream, msg in self._tel[: self._tel_i]:
                if lo <= due:
                    bus.put(bus.keys.gps(self.drone) if stream == "gps" else bus.keys.gimbal(self.drone), msg, Qos.DATA)
            for f in frames:
                bus.put(bus.keys.frame(self.drone), f, Qos.DATA)
                self.tracker.sent_again(self.drone, f.seq)  # (a refusal of it is answered too)
            self.counters.inc("frames.resent", len(frames))
            log.info("sent %d unfinished frames again (from seq %d)", len(frames), frames[0].seq)

    def _done_frames(self) -> bool:
        return bool(self.s.max_frames) and self.counters.get("frames.published") >= self.s.max_frames

    async def _pace_telemetry(self, ctx: Context, t0: int, wall0: float, upto_ns: int) -> None:
        """Real time: publish the telemetry due before ``upto_ns``, each at its own time."""
        while self._tel_i < len(self._tel) and self._tel[self._tel_i][0] <= upto_ns:
            stamp = self._tel[self._tel_i][0]
            await self._sleep_until(wall0 + (stamp - t0) / 1e9 / self.s.rate, ctx)
            self._publish_telemetry(ctx, stamp)

    @staticmethod
    async def _sleep_until(deadline: float, ctx: Context) -> None:
        """Pacing to the recorded clock (not synchronisation: nothing waits for a peer here)."""
        delay = deadline - time.monotonic()
        if delay > 0:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(ctx.stopping.wait(), delay)

    def _write_report(self, ctx: Context, seconds: float) -> None:
        rep: dict[str, Any] = {
            "drone": self.drone,
            "bundle": str(self.s.bundle),
            "lossless": self.s.lossless,
            "seconds": seconds,
            "fps": self.tracker.report()["frames_done"] / seconds if seconds > 0 else 0.0,
            "counters": self.counters.snapshot(),
            **self.tracker.report(),
        }
        ctx.extra_stats["report"] = rep
        if self.s.report:
            path = Path(self.s.report)
            path.parent.mkdir(parents=True, exist_ok=True)
            write_atomic(path, json.dumps(rep, indent=1))
        log.info("replay of %s: %d/%d frames finished in %.1f s", self.drone, rep["frames_done"],
                 rep["frames_published"], seconds)  # fmt: skip


def make(settings: ReplaySettings) -> Replay:
    return Replay(settings)
