"""The analyzer service: every drone's frames -> one heatmap per model label.

One wildcard subscription takes every drone's frames into a bounded queue per drone (drop-oldest
live, refuse-and-count lossless). Decoding and inference run off the event loop. Each frame ends in
one Heatmap per label (its ``seq`` and capture ``stamp_ns``) and one Progress record (``ok`` or why
it was dropped), which is what lossless replay and ``semmap process`` count; a frame that does not
decode, or names another drone than its key, has its record too where its key's drone is one the
analyzer keeps and its seq and stamp can be read (``_report_dropped``; sharing, from the drone's
owner only).

Several analyzers share the drones: each takes the drones that rendezvous hashing over the live
instances (liveliness tokens) gives it. The frames of other drones are kept in a short buffer; when
an instance leaves, its drones move and the new owner processes the buffered frames that no
analyzer has reported (Progress), so a handover loses nothing the buffer holds.

A drone that sent nothing for ``drone_idle_s`` gives its place (one of :data:`MAX_DRONES`) to a new
one when they are all taken: its view, share streams, overlay picture and publishers go; its frames
still queued, and those parked for a handover that this instance held to process (a drone it owns,
until the others' views name it), are dropped ``evicted``, each with its Progress record (the
others parked: counted).
"""

from __future__ import annotations

import asyncio
import bisect
import collections
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from common.bus import Delivery, Intake, Overflow, Qos
from common.camera import camera_for_frame
from common.counters import Counters
from common.keys import KeyExprError
from common.limits import MAX_DRONES, NameLimit
from common.messages import (
    CameraInfo,
    Frame,
    Gps,
    Heatmap,
    MessageError,
    Progress,
    decode,
    decode_telemetry,
    peek_seq,
)
from common.model.errors import FrameTooSmallError
from common.runtime import Context
from services.clock import ClockOffsets
from services.refused import notify_refused, notify_room, share_record
from services.share import DroneShare

from .settings import AnalyzerSettings

__all__ = ["Analyzer", "make"]

log = logging.getLogger(__name__)
U8 = NDArray[np.uint8]
VIEW_SAMPLES = 256  # telemetry samples kept per drone and series for the inference scale (~25 s at 10 Hz)


@dataclass
class DroneView:
    """What the analyzer knows of a drone's camera, height and gimbal pitch, for the inference scale:
    the camera as last announced; heights and pitches as short series by ``stamp_ns``, so that a frame
    is scaled by the samples of its own time, not by whatever arrived last (lossless replay sends
    telemetry ahead of the frames, by a margin that depends on timing)."""

    camera: CameraInfo | None = None
    heights: list[tuple[int, float]] = field(default_factory=list)
    pitches: list[tuple[int, float]] = field(default_factory=list)

    @staticmethod
    def add(series: list[tuple[int, float]], stamp_ns: int, value: float) -> None:
        """Insert a sample in stamp order, keeping the newest ``VIEW_SAMPLES``."""
        bisect.insort(series, (stamp_ns, value))
        if len(series) > VIEW_SAMPLES:
            del series[0]

    @staticmethod
    def at(series: list[tuple[int, float]], stamp_ns: int) -> float | None:
        """The newest value stamped at or before ``stamp_ns`` (the oldest if all are later), or None."""
        if not series:
            return None
        i = bisect.bisect_right(series, (stamp_ns, math.inf))
        return series[i - 1][1] if i > 0 else series[0][1]


def decode_image(frame: Frame) -> U8:
    """The frame as BGR uint8 (height, width, 3); ``MessageError`` if it does not decode."""
    if frame.encoding == "bgr8":
        return np.frombuffer(frame.data, dtype=np.uint8).reshape(frame.height, frame.width, 3)
    img = cv2.imdecode(np.frombuffer(frame.data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise MessageError(f"field 'data': not a decodable {frame.encoding} image", reason="image", field="data")
    if img.shape[:2] != (frame.height, frame.width):
        msg = f"field 'data': image is {img.shape[1]}x{img.shape[0]}, the message says {frame.width}x{frame.height}"
        raise MessageError(msg, reason="size", field="data")
    return np.asarray(img, dtype=np.uint8)


def lower_priority(nice: int) -> None:
    """Raise the calling thread's niceness by ``nice`` (Linux: per thread, and inherited by the
    threads it starts, so the detector's OpenMP team started from here yields too). Lowering it
    again would need privileges, hence a thread of its own."""
    if nice > 0 and hasattr(os, "setpriority"):
        try:
            tid = threading.get_native_id()
            os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + nice)
        except OSError as err:  # a platform without per-thread priorities: run as the others
            log.warning("inference priority not lowered: %s", err)


class Analyzer:
    name = "analyzer"

    def __init__(self, settings: AnalyzerSettings, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.s = settings
        self.counters = Counters()
        self.ctx: Context | None = None  # while running
        self.models: list[tuple[str, Any]] = []
        # per drone (views, the share's streams, the overlay, publishers): at most MAX_DRONES of them;
        # one idle for drone_idle_s (``clock``, seconds) gives its place to a new one
        self.drones = NameLimit(self.name, "drone", MAX_DRONES, self.counters, idle_s=settings.drone_idle_s,
                                on_evict=self._evict, clock=clock)  # fmt: skip
        self.views: dict[str, DroneView] = collections.defaultdict(DroneView)
        self.overlay: Any = None
        self.clock = ClockOffsets.resolve("analyzer", bundle=settings.bundle, clock_offset_s=settings.clock_offset_s,
                                          drone_clock_offsets=settings.drone_clock_offsets)  # fmt: skip
        self.share = DroneShare(self.name, "", enabled=False, buffer=1, counters=self.counters, name="frames")
        self.frames: Intake | None = None  # the frames' intake, while running
        # the detector's own thread, niced: inference takes the cores that transport, decoding and
        # the other stages leave, instead of making them wait (2 cores: every stage's time doubled)
        self.pool = ThreadPoolExecutor(1, "infer", initializer=lower_priority, initargs=(settings.nice,))

    async def warm_up(self) -> None:
        from common.model import load_detector

        bf16 = {"auto": None, "on": True, "off": False}[self.s.bf16]

        def load() -> list[tuple[str, Any]]:
            models = []
            for label, weights in self.s.model_list():
                det = load_detector(weights or None, backend=self.s.backend, max_side=self.s.max_side, bf16=bf16,
                                    threads=self.s.threads, memo_dir=self.s.heatmap_cache or None,
                                    views=self.s.views)  # fmt: skip
                # the backend chosen (measured correct here) and its first frame paid before going live
                log.info("%s: %s backend, %s", label, det.warm_up(1280, 720), det.dtype)
                models.append((label, det))
            return models

        self.models = await asyncio.get_running_loop().run_in_executor(self.pool, load)
        if self.s.overlay_port or self.s.overlay_dir:
            from .overlay import Overlay

            self.overlay = Overlay(port=self.s.overlay_port, directory=self.s.overlay_dir)
            self.overlay.start()

    # -- telemetry and progress ----------------------------------------------------------------
    def _on_telemetry(self, ctx: Context, item: Delivery) -> None:
        try:  # the message is decoded before its drone takes a place: a malformed one takes none
            pk = ctx.bus.keys.parse(item.key)
            msg = decode_telemetry(pk.stream, item.payload)
        except (MessageError, KeyExprError) as err:
            self.counters.inc(f"telemetry.dropped.{getattr(err, 'reason', 'key')}")
            log.debug("telemetry %s dropped: %s", item.key, err)
            return
        if not self.drones.admit(pk.drone, "telemetry"):
            return
        view = self.views[pk.drone]
        if isinstance(msg, CameraInfo):
            view.camera = msg
        elif isinstance(msg, Gps):
            if msg.rel_alt is not None:
                view.add(view.heights, msg.stamp_ns, msg.rel_alt)
        else:
            view.add(view.pitches, msg.stamp_ns, msg.pitch)

    def _on_progress(self, item: Delivery) -> None:
        p = share_record(item, self.counters)  # (not a room notice: nothing about the frame)
        if p is None:
            return
        # a record of this instance, or of a drone evicted, takes no place: the input it answers took
        # one, or the drone went quiet (an evicted drone's late record, or the records of the frames
        # another instance held of it, took its place back, evicting the next idle drone)
        if p.instance == self.share.me or p.status == "evicted":
            kept = p.drone in self.drones
        else:
            kept = self.drones.admit(p.drone, "progress")
        if not kept:
            return
        if p.final:  # (a drop may be out of its stream's order: told as taken, see DroneShare.finished)
            self.share.finished(p.drone, p.seq, p.stamp_ns, p.instance, in_order=p.ok)
        else:  # an instance's intake refused the frame: nobody finished it, and maybe nobody took it
            self.share.refused(p.drone, p.seq, p.stamp_ns, p.instance)

    def _evict(self, drone: str) -> None:
        """Forget ``drone`` (idle for ``drone_idle_s``: nothing of it taken for that long; its place
        goes to a new drone): its frames still queued in the intake, and those this instance holds
        parked (a drone it owns, until the others' views name this one: :meth:`DroneShare.forget`),
        are dropped and reported (``evicted``), then its state goes. Taken after the eviction, the
        queued ones took the drone's place back (or, with none idle, were refused with no record),
        and were analyzed with none of the camera, heights and pitches the eviction dropped (until
        2026-12-24). Frames of it that reach the intake later are the drone come back, afresh."""
        ctx = self.ctx
        if ctx is None:  # not running: nothing queued or parked
            self._forget(drone)
            return

        def report(stream: str, seq: int, stamp_ns: int, item: Delivery) -> None:
            self.counters.inc("frames.dropped.evicted")
            self._report(ctx, stream, seq, stamp_ns, "evicted", [], item.arrive_ns)

        queued = self.frames.drain_group(drone) if self.frames is not None else []  # its frames still queued
        if unread := self.share.take_evicted(drone, drone, queued, report):
            self.counters.inc("frames.dropped.evicted", unread)  # (not even seq and stamp decode)
        self._forget(drone, report)

    def _forget(self, drone: str, report: Callable[[str, int, int, Delivery], None] | None = None) -> None:
        """Drop what the analyzer holds of ``drone``, a drone it keeps no state for (idle for
        ``drone_idle_s``: its place went to a new drone); ``report``: as :meth:`DroneShare.forget`'s."""
        self.views.pop(drone, None)
        self.share.forget(drone, report)
        if self.overlay is not None:
            self.overlay.forget(drone)
        if self.ctx is not None:
            self.ctx.bus.forget_drone(drone)

    def scale_for(self, drone: str, width: int, height: int, stamp_ns: int) -> float | None:
        """The inference scale of a ``drone``'s frame stamped ``stamp_ns`` (video clock): from telemetry
        when its camera, height above the take-off point and gimbal pitch are known (and ``scale =
        telemetry``), else the default. The samples are those at or before the frame's time on the
        telemetry clock (its stamp plus the drone's clock offset, as the projector places it)."""
        if self.s.scale == "default":
            return None
        if self.s.scale != "telemetry":
            return float(self.s.scale)
        v = self.views.get(drone)
        if v is None or v.camera is None:
            return None
        t = self.clock.telemetry_ns(drone, stamp_ns)
        rel_alt, pitch = v.at(v.heights, t), v.at(v.pitches, t)
        if rel_alt is None or pitch is None:
            return None
        det = self.models[0][1]
        try:
            fx = camera_for_frame(v.camera, width, height).fx
            gsd = det.frame_gsd(rel_alt, pitch, fx)
            return float(det.scale_from_gsd(gsd, self.s.target_gsd))
        except ValueError as err:  # camera pointing at the horizon, below ground, ...
            log.debug("%s: default scale (%s)", drone, err)
            return None

    # -- frames --------------------------------------------------------------------------------
    @staticmethod
    def _decode(batch: list[tuple[Frame, float | None]]) -> list[tuple[U8 | MessageError, float]]:
        """Each frame's image or its decoding error, and the decode milliseconds."""
        out: list[tuple[U8 | MessageError, float]] = []
        for frame, _ in batch:
            t0 = time.perf_counter()
            try:
                img: U8 | MessageError = decode_image(frame)
            except MessageError as err:
                img = err
            out.append((img, (time.perf_counter() - t0) * 1e3))
        return out

    def _infer(
        self, batch: list[tuple[Frame, float | None]], images: list[U8 | MessageError]
    ) -> list[tuple[list[tuple[str, Any]] | MessageError, float]]:
        """Every model on the decoded frames; frames of the same size and scale go through each model
        in one pass. Per frame: (label, heatmap) pairs and the inference milliseconds (the batch's
        shared out); nothing for a frame that did not decode; a ``too_small`` error for frames smaller
        than the network's input at their scale (a 128 px input: a small frame, or a scale from
        telemetry near the ground, clipped at 0.05), which are dropped like undecodable ones."""
        out: list[tuple[list[tuple[str, Any]] | MessageError, float]] = [([], 0.0) for _ in batch]
        groups: dict[tuple[int, int, float | None], list[int]] = collections.defaultdict(list)
        for i, ((frame, scale), img) in enumerate(zip(batch, images, strict=True)):
            if not isinstance(img, MessageError):
                groups[(frame.width, frame.height, scale)].append(i)
        reused = self._reused()
        for (_, _, scale), idx in groups.items():
            t1 = time.perf_counter()
            try:
                per_model = [(label, det.infer_batch([images[i] for i in idx], scale)) for label, det in self.models]
            except FrameTooSmallError as err:
                for i in idx:
                    out[i] = (MessageError(str(err), reason="too_small", field="data"), 0.0)
                continue
            share = (time.perf_counter() - t1) * 1e3 / len(idx)
            for k, i in enumerate(idx):
                hms = [(label, hms_[k]) for label, hms_ in per_model]
                out[i] = (hms, share)
                if self.overlay is not None:
                    self.overlay.update(batch[i][0].drone, images[i], hms[0][1])
        if self.s.heatmap_cache:
            self.counters.inc("heatmaps.reused", self._reused() - reused)
        return out

    async def _work(
        self, batch: list[tuple[Frame, float | None]]
    ) -> list[tuple[list[tuple[str, Any]] | MessageError, float, float]]:
        """Decode (a thread at the services' priority) and run every model (the detector's niced
        thread) on a batch of frames. Per frame: (label, heatmap) pairs or the decoding error, and the
        decode and inference milliseconds."""
        decoded = await asyncio.to_thread(self._decode, batch)
        images = [img for img, _ in decoded]
        inferred = await asyncio.get_running_loop().run_in_executor(self.pool, self._infer, batch, images)
        return [(img if isinstance(img, MessageError) else hms, dms, ims)
                for (img, dms), (hms, ims) in zip(decoded, inferred, strict=True)]  # fmt: skip

    def _reused(self) -> int:
        """Heatmaps taken from the heatmap cache so far, all models together."""
        return sum(det.memo.hits for _, det in self.models if det.memo is not None)

    async def _process(self, ctx: Context, items: list[tuple[Delivery, Frame]]) -> None:
        bus, keys = ctx.bus, ctx.bus.keys
        batch = [(f, self.scale_for(f.drone, f.width, f.height, f.stamp_ns)) for _, f in items]
        results = await self._work(batch)
        for (item, frame), (res, decode_ms, work_ms) in zip(items, results, strict=True):
            labels: list[str] = []
            encode_ms = 0.0
            if isinstance(res, MessageError):
                status = res.reason
                self.counters.inc(f"frames.dropped.{res.reason}")
                log.warning("%s frame %d dropped: %s", frame.drone, frame.seq, res)
            else:
                status = "ok"
                t0 = time.perf_counter()
                for label, hm in res:
                    h, w = hm.prob.shape
                    msg = Heatmap(
                        drone=frame.drone, seq=frame.seq, stamp_ns=frame.stamp_ns, label=label,
                        frame_w=hm.frame_w, frame_h=hm.frame_h, map_w=w, map_h=h, data=hm.to_uint8().tobytes(),
                        stride_x=hm.stride[0], stride_y=hm.stride[1], offset_x=hm.offset[0], offset_y=hm.offset[1],
                    )  # fmt: skip
                    bus.put(keys.heatmap(frame.drone, label), msg, Qos.DATA)
                    labels.append(label)
                encode_ms = (time.perf_counter() - t0) * 1e3
                self.counters.inc("frames.processed")
                ctx.latencies.add("decode", decode_ms)
                ctx.latencies.add("infer", work_ms)
            self._report(ctx, frame.drone, frame.seq, frame.stamp_ns, status, labels, item.arrive_ns,
                         decode_ms, work_ms, encode_ms)  # fmt: skip
            if frame.drone not in self.drones:  # evicted while its batch ran: what it published made
                self._forget(frame.drone)  # its state again

    def _report(
        self, ctx: Context, drone: str, seq: int, stamp_ns: int, status: str, labels: list[str], arrive_ns: int,
        decode_ms: float = 0.0, work_ms: float = 0.0, encode_ms: float = 0.0,
    ) -> None:  # fmt: skip
        p = Progress(
            drone=drone, seq=seq, stamp_ns=stamp_ns, stage="analyzer", label="", labels=tuple(labels),
            status=status, instance=ctx.instance, arrive_ns=arrive_ns, done_ns=time.time_ns(),
            decode_ms=decode_ms, work_ms=work_ms, encode_ms=encode_ms,
        )  # fmt: skip
        ctx.bus.put(ctx.bus.keys.progress(drone, "analyzer"), p, Qos.CONTROL)
        self.share.finished(drone, seq, stamp_ns, ctx.instance, in_order=p.ok)

    def _report_unread(self, ctx: Context, drone: str, item: Delivery, reason: str) -> None:
        """The record of a frame on ``drone``'s key that does not decode (dropped, counted, for
        ``reason``), so that a lossless source waiting for it counts it as dropped: where its seq and
        stamp are in its first bytes (:func:`~common.messages.peek_seq`), as :meth:`_report_dropped`
        tells (a drone kept, this instance its owner). Otherwise it is counted only. (Until
        2026-12-24 no such frame had a record: a lossless replay waited ``idle_timeout_s`` for it
        and failed.)"""
        head = peek_seq(item.payload)
        if head is not None:
            self._report_dropped(ctx, drone, head[0], head[1], item, reason)

    def _report_dropped(self, ctx: Context, drone: str, seq: int, stamp_ns: int, item: Delivery, reason: str) -> None:
        """The record of frame ``seq`` (stamped ``stamp_ns``) on ``drone``'s key, dropped before any
        work for ``reason`` (it does not decode, or names another drone than its key), where the
        analyzer keeps state for ``drone`` already (the record's key takes no place: a bad frame
        takes none, and makes its drone no less idle) and this instance is the one to process the
        drone's frames now (the share's; otherwise it is parked as any other frame, and its owner
        reports it, or an heir at a handover). Until 2026-12-24 a frame naming another drone took
        its key's drone a place (``NameLimit.keeps``: a free one, or an idle drone's) and every
        sharing instance told it."""
        if drone in self.drones and self.share.accept(drone, drone, seq, stamp_ns, item):
            self._report(ctx, drone, seq, stamp_ns, reason, [], item.arrive_ns)

    def frames_intake(self, on_refused: Callable[[Delivery], bool] | None = None,
                      on_room: Callable[[Delivery], bool] | None = None) -> Intake:  # fmt: skip
        """The frames' intake: a FIFO per drone of ``queue_size`` frames, ``queue_bytes`` of payload
        over all of them (bounded in items only, 32 lossless raw 1080p frames of each of 256 drones
        were 50 GB); lossless, ``on_refused`` is told of each frame it refuses, and ``on_room`` when
        there is room again for a drone it refused while it held none of its frames."""
        overflow = Overflow.REJECT_NEW if self.s.lossless else Overflow.DROP_OLDEST

        def drone_of(d: Delivery) -> str:
            return d.key.rsplit("/", 3)[-3]

        return Intake("frames", self.s.queue_size, overflow, self.counters, group=drone_of,
                      max_bytes=self.s.queue_bytes, on_refused=on_refused if self.s.lossless else None,
                      on_room=on_room if self.s.lossless and on_refused is not None else None)  # fmt: skip

    def _accept(self, ctx: Context, item: Delivery) -> Frame | None:
        """The frame of ``item`` if this instance should process it now; parks or drops it otherwise."""
        try:
            pk = ctx.bus.keys.parse(item.key)
        except KeyExprError as err:
            self.counters.inc("frames.dropped.key")
            log.warning("frame on %s dropped: %s", item.key, err)
            return None
        try:  # decoded before its drone takes a place: a malformed frame takes none
            frame = decode(item.payload, Frame)
        except MessageError as err:
            self.counters.inc(f"frames.dropped.{err.reason}")
            log.warning("frame on %s dropped: %s", item.key, err)
            self._report_unread(ctx, pk.drone, item, err.reason)
            return None
        if frame.drone != pk.drone:
            self.counters.inc("frames.dropped.drone_mismatch")
            log.warning("frame on %s says drone %r: dropped", item.key, frame.drone)
            # its record (a lossless source waits for it) is the key's drone's, told as a broken frame's
            self._report_dropped(ctx, pk.drone, frame.seq, frame.stamp_ns, item, "drone_mismatch")
            return None
        if not self.drones.admit(pk.drone, "frames"):  # no record either: its key would be one more
            return None
        if not self.share.accept(frame.drone, frame.drone, frame.seq, frame.stamp_ns, item):
            return None
        return frame

    async def run(self, ctx: Context) -> None:
        bus, keys = ctx.bus, ctx.bus.keys
        self.ctx = ctx
        self.share = DroneShare(self.name, ctx.instance, enabled=self.s.share, buffer=self.s.handover_buffer,
                                counters=self.counters, name="frames", alive_delay_s=self.s.alive_delay_s,
                                max_bytes=self.s.handover_bytes)  # fmt: skip
        ctx.extra_stats["share"] = self.share.stats
        # lossless, a frame the full intake refuses gets a record "refused": its sender sends it again;
        # a drone refused while none of its frames was queued gets a record "room" once there is room
        frames = self.frames = self.frames_intake(
            lambda notice: notify_refused(ctx, "analyzer", self.drones, notice),
            lambda notice: notify_room(ctx, "analyzer", self.drones, notice),
        )
        # telemetry (small) applied on arrival: a frame is taken from its queue only after every
        # camera, GPS and gimbal sample that came before it, so its scale does not depend on timing
        bus.listen(keys.all_telemetry, lambda item: self._on_telemetry(ctx, item))
        # Progress applied on arrival, in order with the liveliness changes a handover reacts to
        bus.listen(keys.progress_of_stage("analyzer"), self._on_progress)
        # subscribed before the live-set query, so its round trip carries the subscription to the
        # publishers before the token tells the others to hand over (what is queued meanwhile is
        # decided once the live set is known)
        bus.subscribe(keys.all_frames, frames)
        await self.share.attach(bus, frames.put)

        stop_task = asyncio.create_task(ctx.stopping.wait())
        ctx.ready()
        try:
            leftover: list[Delivery] = []
            while not ctx.stopping.is_set():
                get_task = asyncio.create_task(frames.get())
                done, _ = await asyncio.wait({get_task, stop_task}, return_when=asyncio.FIRST_COMPLETED)
                if get_task not in done:
                    get_task.cancel()
                    break
                item = get_task.result()
                if item is None:
                    break
                if stop_task in done:
                    leftover.append(item)
                    break
                batch: list[tuple[Delivery, Frame]] = []
                while item is not None:
                    frame = self._accept(ctx, item)
                    if frame is not None:
                        batch.append((item, frame))
                    item = frames.get_nowait() if len(batch) < self.s.batch else None
                if batch:
                    await self._process(ctx, batch)
            # stopping: alone, finish what is queued; with others live, they take our drones over
            frames.close()
            others = self.share.others_live()
            while (nxt := frames.get_nowait()) is not None:
                leftover.append(nxt)
            for item in leftover:
                if others:
                    self.counters.inc("frames.dropped.stopping")
                    continue
                frame = self._accept(ctx, item)
                if frame is not None:
                    await self._process(ctx, [(item, frame)])
        finally:
            frames.close()
            stop_task.cancel()
            if self.overlay is not None:
                self.overlay.stop()
            self.pool.shutdown(wait=True)


def make(settings: AnalyzerSettings) -> Analyzer:
    return Analyzer(settings)
