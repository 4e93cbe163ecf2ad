"""The projector service: heatmaps + telemetry -> Regions (geo polygons and the frame's footprint).

Telemetry of every drone is buffered (``sync.py``). Each heatmap waits, at most ``wait_s`` (with
at most :data:`MAX_WAITING` of its drone's), for a telemetry sample after its time (its
``stamp_ns`` on the video clock plus the configured clock offset, which gives the telemetry clock);
then it is placed (``geometry.py``), converted to WGS84 and published as Regions, or dropped with
the reason counted (``before_telemetry``, ``telemetry_gap``, ``no_telemetry_after``,
``no_camera``, ``too_many_waiting``, ...). Every heatmap ends in one Progress
record; one that does not decode, or whose drone or label is not its key's, where its key's drone
and label are ones the projector keeps and its seq and stamp can be read from its first bytes
(``_report_unread``). Heatmaps of one drone are handled in order; the geometry runs off the event loop.

A drone that sent nothing for ``drone_idle_s`` gives its place (one of :data:`MAX_DRONES`) to a new
one when they are all taken: its telemetry, camera, share streams and publishers go, and its
heatmaps still waiting are dropped (``evicted``, each with its Progress record), as are those still
queued in the intake and those parked for a handover that this instance held to place (a drone it
owns, until the others' views name it).
"""

from __future__ import annotations

import asyncio
import collections
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from common.bus import Delivery, Intake, Overflow, Qos
from common.camera import camera_for_frame
from common.config import ConfigError
from common.counters import Counters
from common.keys import KeyExprError, Keys
from common.limits import MAX_DRONES, MAX_LABELS, NameLimit, admit_all
from common.messages import (
    CameraInfo,
    GeoPolygon,
    Gps,
    Heatmap,
    MessageError,
    Progress,
    Regions,
    decode,
    decode_telemetry,
    peek_seq,
)
from common.runtime import Context
from common.voxels import VoxelGrid
from services.clock import ClockOffsets
from services.refused import notify_refused, notify_room, share_record
from services.share import DroneShare

from .geometry import GroundPolygon, Projection, project_heatmap
from .settings import ProjectorSettings
from .sync import WAIT, Pose, TelemetryBuffer
from .world import World, flat_grid, flat_ground_of, load_world

__all__ = ["MAX_WAITING", "Projector", "make"]

log = logging.getLogger(__name__)

# heatmaps of one drone waiting for the telemetry after them: 2 s (the default wait_s) of two labels
# at 30 frames a second. Until 2026-12-24 only wait_s bounded them, times whatever rate they came
# at. Past it a live projector drops the oldest (heatmaps.dropped.too_many_waiting); a lossless one
# takes no more heatmaps of that drone (its streams held in the intake, the others' served) until one
# of them is placed or expires.
MAX_WAITING = 128


@dataclass
class _Pending:
    item: Delivery
    heatmap: Heatmap
    decode_ms: float
    deadline: float  # loop time


class Projector:
    name = "projector"

    def __init__(self, settings: ProjectorSettings, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.s = settings
        self.counters = Counters()
        self.ctx: Context | None = None  # while running
        self.world: World | None = None
        self._flat: VoxelGrid | None = None  # without terrain: the flat ground's grid, made at start
        # per drone (telemetry, camera, heatmaps waiting, the share's streams, publishers): at most
        # MAX_DRONES drones (one idle for drone_idle_s gives its place to a new one: ``clock``, in
        # seconds) and MAX_LABELS labels
        self.drones = NameLimit(self.name, "drone", MAX_DRONES, self.counters, idle_s=settings.drone_idle_s,
                                on_evict=self._evict, clock=clock)  # fmt: skip
        self.labels = NameLimit(self.name, "label", MAX_LABELS, self.counters)
        self.buffers: dict[str, TelemetryBuffer] = collections.defaultdict(lambda: TelemetryBuffer(settings.keep_s))
        self.cameras: dict[str, CameraInfo] = {}
        self.pending: dict[str, collections.deque[_Pending]] = collections.defaultdict(collections.deque)
        self.timers: dict[str, asyncio.TimerHandle] = {}
        self.share = DroneShare(self.name, "", enabled=False, buffer=1, counters=self.counters, name="heatmaps")
        self.clock = ClockOffsets()
        # set when a heatmap leaves ``work`` (the geometry took it)
        self._room = asyncio.Event()
        self.heat: Intake | None = None  # the heatmaps' intake, while running

    async def warm_up(self) -> None:
        self.world = await asyncio.to_thread(load_world, self.s)
        if self.world is None:  # seconds of work on a large extent: before the service is alive
            self._flat = await asyncio.to_thread(flat_grid, self.s)
        self.clock = ClockOffsets.resolve("projector", bundle=self.s.bundle, clock_offset_s=self.s.clock_offset_s,
                                          drone_clock_offsets=self.s.drone_clock_offsets)  # fmt: skip
        grid = self.world.grid if self.world is not None else self._flat
        if grid is not None:  # the first raycast compiles / loads the numba kernels
            from common.voxels import raycast

            raycast(grid, np.zeros((1, 3)), np.array([[0.0, 0.0, -1.0]]), 10.0)
        log.info("projector: %s, clock offset %.3f s", "terrain" if self.world else "flat ground at first fix",
                 self.clock.default_ns / 1e9)  # fmt: skip

    # -- inputs --------------------------------------------------------------------------------
    def _on_telemetry(self, ctx: Context, item: Delivery) -> None:
        try:
            pk = ctx.bus.keys.parse(item.key)
            msg = decode_telemetry(pk.stream, item.payload)
            self._check_drone(pk.drone, msg.drone)
        except (MessageError, KeyExprError) as err:
            self.counters.inc(f"telemetry.dropped.{getattr(err, 'reason', 'key')}")
            log.warning("telemetry on %s dropped: %s", item.key, err)
            return
        # once valid: a malformed message of a new drone takes none of the MAX_DRONES places
        if not self.drones.admit(pk.drone, "telemetry"):
            return
        if isinstance(msg, CameraInfo):
            self.cameras[pk.drone] = msg
            self._kick(ctx, pk.drone)
            return
        if isinstance(msg, Gps) and self.world is None and self._flat is not None:
            try:
                origin, ground = flat_ground_of(msg, self.s)
            except ConfigError as err:
                self.counters.inc("telemetry.dropped.no_ground")
                log.warning("%s", err)
                return
            self.world = World(origin, self._flat, ground)
            log.info("flat ground at %.2f m (ellipsoid) about %.6f, %.6f", origin.h, origin.lat, origin.lon)
        if glitches := self.buffers[pk.drone].add(msg):
            self.counters.inc("telemetry.dropped.jump", glitches)
            log.warning("%s: %d %s sample(s) stamped more than keep_s (%g s) after or before the others dropped: "
                        "a glitch of the clock or an old sample sent again, not followed by others as far",
                        pk.drone, glitches, pk.stream.value, self.s.keep_s)  # fmt: skip
        self.counters.inc(f"telemetry.{pk.stream.value}")
        self._kick(ctx, pk.drone)

    @staticmethod
    def _check_drone(from_key: str, in_msg: str) -> None:
        if from_key != in_msg:
            msg = f"field 'drone': the key says {from_key!r}, the message {in_msg!r}"
            raise MessageError(msg, reason="drone_mismatch", field="drone")

    def _on_heatmap(self, ctx: Context, item: Delivery) -> str | None:
        """Take a heatmap; the drone whose heatmaps it waits with, if it was taken."""
        t0 = time.perf_counter()
        try:
            pk = ctx.bus.keys.parse(item.key)
        except KeyExprError as err:
            self.counters.inc("heatmaps.dropped.key")
            log.warning("heatmap on %s dropped: %s", item.key, err)
            return None
        try:
            hm = decode(item.payload, Heatmap)
            self._check_drone(pk.drone, hm.drone)
            if hm.label != pk.label:
                raise MessageError(f"field 'label': the key says {pk.label!r}, the message {hm.label!r}",
                                   reason="label_mismatch", field="label")  # fmt: skip
        except MessageError as err:
            self.counters.inc(f"heatmaps.dropped.{err.reason}")
            log.warning("heatmap on %s dropped: %s", item.key, err)
            self._report_unread(ctx, pk.drone, pk.label, item, err.reason, (time.perf_counter() - t0) * 1e3)
            return None
        # once valid, the drone and the label or neither: a malformed heatmap, or one of a label
        # refused, takes no drone's place
        if not admit_all("heatmaps", (self.drones, pk.drone), (self.labels, pk.label)):
            return None  # no record either: its key would be one more
        if not self.share.accept(hm.drone, f"{hm.drone}/{hm.label}", hm.seq, hm.stamp_ns, item):
            return None
        self.counters.inc("heatmaps.accepted")
        loop = asyncio.get_running_loop()
        q = self.pending[hm.drone]
        q.append(_Pending(item, hm, (time.perf_counter() - t0) * 1e3, loop.time() + self.s.wait_s))
        self._kick(ctx, hm.drone)
        while len(q) > MAX_WAITING and not self.s.lossless:  # live: the oldest makes room
            self._drop(ctx, q.popleft(), "too_many_waiting")
        return hm.drone

    def _on_progress(self, item: Delivery) -> None:
        p = share_record(item, self.counters)  # (not a room notice: nothing about the heatmap)
        if p is None:
            return
        # a record of this instance, or of a drone evicted, takes no place: the input it answers took
        # one, or the drone went quiet (an evicted drone's dropped heatmaps' records took it back,
        # evicting another idle one, whose records took it back, ...)
        if p.instance == self.share.me or p.status == "evicted":
            kept = p.drone in self.drones and p.label in self.labels
        else:
            kept = admit_all("progress", (self.drones, p.drone), (self.labels, p.label))
        if not kept:
            return
        if p.final:  # (a drop may be out of its stream's order: told as taken, see DroneShare.finished)
            self.share.finished(f"{p.drone}/{p.label}", p.seq, p.stamp_ns, p.instance, in_order=p.ok)
        else:  # an instance's intake refused the heatmap: nobody finished it, and maybe nobody took it
            self.share.refused(f"{p.drone}/{p.label}", p.seq, p.stamp_ns, p.instance)

    def _evict(self, drone: str) -> None:
        """Forget ``drone`` (idle for ``drone_idle_s``: its place goes to a new drone): its heatmaps
        waiting, for telemetry or for the geometry, those still queued, and those this instance holds parked (a drone it
        owns, until the others' views name this one: :meth:`DroneShare.forget`) are dropped and
        reported, then its state goes."""
        timer = self.timers.pop(drone, None)
        if timer is not None:
            timer.cancel()
        waiting = list(self.pending.pop(drone, ()))
        if self.ctx is not None:  # running (run made ``work``): those placed, waiting for the geometry
            for p, pose in [self.work.get_nowait() for _ in range(self.work.qsize())]:
                if p.heatmap.drone == drone:
                    waiting.append(p)
                else:
                    self.work.put_nowait((p, pose))
                self.work.task_done()  # (put_nowait counted one more)
        for p in waiting:
            if self.ctx is not None:
                self._drop(self.ctx, p, "evicted")
            else:
                self.counters.inc("heatmaps.dropped.evicted")
        if waiting:
            self._room.set()
        ctx = self.ctx
        if ctx is None:  # not running: nothing queued or parked
            self._forget(drone)
            return

        def report(stream: str, seq: int, stamp_ns: int, item: Delivery) -> None:
            # held parked (a drone this instance owns, until the others' views name it): nobody else tells it
            self.counters.inc("heatmaps.dropped.evicted")
            self._record(ctx, drone, stream.partition("/")[2], seq, stamp_ns, "evicted", item.arrive_ns, 0.0)

        if self.heat is not None:  # its heatmaps still queued (lossless, held at MAX_WAITING: all the rest)
            self._drain_evicted(ctx, self.heat, drone, report)
        self._forget(drone, report)

    def _drain_evicted(self, ctx: Context, heat: Intake, drone: str,
                       report: Callable[[str, int, int, Delivery], None]) -> None:  # fmt: skip
        """Drop the heatmaps of ``drone`` (being evicted) still queued in the intake, each told
        ``evicted`` where this instance is the one to place it (the share decides, as when taken;
        another's are parked, for :meth:`DroneShare.forget`), and end its hold. Until 2026-12-24 the
        hold was released and they were taken: refused ``too_many_drones`` without a record (a
        lossless replay waited for them and failed), or, with a drone idle, they took the evicted
        drone's place back."""
        for key in [g for g in heat.pending() if ctx.bus.keys.drone_of(g) == drone]:
            stream = f"{drone}/{ctx.bus.keys.parse(key).label}"
            if unread := self.share.take_evicted(drone, stream, heat.drain_group(key), report):
                self.counters.inc("heatmaps.dropped.evicted", unread)  # (not even seq and stamp decode)
        heat.release(drone)

    def _forget(self, drone: str, report: Callable[[str, int, int, Delivery], None] | None = None) -> None:
        """Drop what the projector holds of ``drone``, a drone it keeps no state for; ``report``: as
        :meth:`DroneShare.forget`'s."""
        self.buffers.pop(drone, None)
        self.cameras.pop(drone, None)
        self.share.forget(drone, report)
        if self.ctx is not None:
            self.ctx.bus.forget_drone(drone)

    # -- placing heatmaps in time ----------------------------------------------------------------
    def _kick(self, ctx: Context, drone: str) -> None:
        """Hand the drone's heatmaps that can be placed now to the worker, in order."""
        q = self.pending[drone]
        loop = asyncio.get_running_loop()
        while q:
            head = q[0]
            pose = self.buffers[drone].pose_at(self.clock.telemetry_ns(drone, head.heatmap.stamp_ns), self.s.max_gap_s)
            if drone not in self.cameras and not isinstance(pose, str):
                pose = WAIT  # the camera's description may still be on its way
            if pose == WAIT:
                if loop.time() < head.deadline:
                    if drone not in self.timers:
                        self.timers[drone] = loop.call_at(head.deadline, self._expire, ctx, drone)
                    return
                pose = "no_telemetry_after" if drone in self.cameras else "no_camera"
            q.popleft()
            if self.heat is not None and len(q) < MAX_WAITING:  # lossless: room for one more of this drone
                self.heat.release(drone)
            if isinstance(pose, str):
                self._drop(ctx, head, pose)
            else:
                self.work.put_nowait((head, pose))
        timer = self.timers.pop(drone, None)
        if timer is not None:
            timer.cancel()

    def _expire(self, ctx: Context, drone: str) -> None:
        self.timers.pop(drone, None)
        self._kick(ctx, drone)

    def _drop(self, ctx: Context, p: _Pending, reason: str) -> None:
        self.counters.inc(f"heatmaps.dropped.{reason}")
        log.debug("%s heatmap %d dropped: %s", p.heatmap.drone, p.heatmap.seq, reason)
        self._report(ctx, p, reason, 0.0, 0.0)

    def _report(self, ctx: Context, p: _Pending, status: str, work_ms: float, encode_ms: float) -> None:
        hm = p.heatmap
        self._record(ctx, hm.drone, hm.label, hm.seq, hm.stamp_ns, status, p.item.arrive_ns, p.decode_ms,
                     work_ms, encode_ms)  # fmt: skip

    def _record(self, ctx: Context, drone: str, label: str, seq: int, stamp_ns: int, status: str, arrive_ns: int,
                decode_ms: float, work_ms: float = 0.0, encode_ms: float = 0.0) -> None:  # fmt: skip
        """Publish the Progress record of heatmap ``seq`` (stamped ``stamp_ns``) of ``drone`` and ``label``."""
        rec = Progress(
            drone=drone, seq=seq, stamp_ns=stamp_ns, stage="projector", label=label, status=status,
            instance=ctx.instance, arrive_ns=arrive_ns, done_ns=time.time_ns(), decode_ms=decode_ms,
            work_ms=work_ms, encode_ms=encode_ms,
        )  # fmt: skip
        ctx.bus.put(ctx.bus.keys.progress(drone, "projector"), rec, Qos.CONTROL)
        self.share.finished(f"{drone}/{label}", seq, stamp_ns, ctx.instance, in_order=rec.ok)

    def _report_unread(self, ctx: Context, drone: str, label: str, item: Delivery, reason: str,
                       decode_ms: float) -> None:  # fmt: skip
        """The record of a heatmap on ``drone``'s and ``label``'s key that does not decode, or whose
        drone or label is not its key's (dropped, counted, for ``reason``), so that a lossless source
        waiting for it counts it as dropped: where its seq and stamp are in its first bytes
        (:func:`~common.messages.peek_seq`), the projector keeps state for both the drone and the
        label already (the record's key takes no place: a malformed heatmap takes none, and makes its
        drone no less idle) and this instance is the one to place the stream's heatmaps now (the
        share's; otherwise it is parked as any other heatmap, and its owner reports it). Otherwise it
        is counted only. (Until 2026-12-24 no such heatmap had a record: a lossless replay waited
        ``idle_timeout_s`` for it and failed.)"""
        head = peek_seq(item.payload)
        if head is None or drone not in self.drones or label not in self.labels:
            return
        seq, stamp_ns = head
        if self.share.accept(drone, f"{drone}/{label}", seq, stamp_ns, item):
            self._record(ctx, drone, label, seq, stamp_ns, reason, item.arrive_ns, decode_ms)

    def _leave(self, ctx: Context, drone: str, others: bool) -> None:
        """At a stop, what becomes of the heatmaps of ``drone`` still waiting for telemetry (none
        comes any more). Alone (``others`` false), each is dropped with its record ``stopping``.
        With other instances live, where this one owns the drone, none is reported: its heir's
        floor is the newest one finished, below them, and it places them from its buffer; a record
        would tell it they were done. Where another instance owns the drone (it won it in a join
        after this one had taken them: its floor is the newest heatmap this one took, above them),
        nobody else places them. Lossless, each gets a record ``refused`` (the owner takes it as
        unclaimed, however far below its floor: :meth:`DroneShare.refused`) and the drone one
        ``room``, on which the lossless replay sends their frames again at once (it sends a refused
        frame again at that instance's next record of the drone, and this one makes no more); live,
        nothing sends them again: each is dropped with its record ``stopping``. Until 2026-12-24
        those were dropped without a record too (``heatmaps.dropped.stopping``): nobody placed
        them, and the lossless replay waited ``idle_timeout_s`` for them and failed."""
        q = self.pending[drone]
        mine = self.share.assignment.mine(drone)
        last: Delivery | None = None
        while q:
            p = q.popleft()
            if not others or (not mine and not self.s.lossless):
                self._drop(ctx, p, "stopping")
            elif not mine and notify_refused(ctx, "projector", self.drones, p.item):
                self.counters.inc("heatmaps.refused.stopping")  # its owner takes the copy sent again
                last = p.item
            else:  # not reported: its record would tell the heir it is done
                # the heir takes it from its buffer: above its floor (a drone this instance owns), or
                # below it (the winner of a join, told nothing: it keeps it ``owed`` and takes it as
                # this instance's token goes, services.share)
                self.counters.inc("heatmaps.dropped.stopping")
        if last is not None:
            notify_room(ctx, "projector", self.drones, last)

    # -- the geometry ---------------------------------------------------------------------------
    def _project(self, p: _Pending, pose: Pose, world: World, cam: CameraInfo) -> Projection:
        hm = p.heatmap
        camera = camera_for_frame(cam, hm.frame_w, hm.frame_h)
        return project_heatmap(
            hm.prob, (hm.stride_x, hm.stride_y), (hm.offset_x, hm.offset_y), camera,
            world.camera_in_world(pose), pose.cam2world, world.grid, threshold=self.s.threshold,
            max_range=self.s.max_range_m, simplify_px=self.s.simplify_px, densify_px=self.s.densify_px,
        )  # fmt: skip

    @staticmethod
    def _geo(world: World, polys: list[GroundPolygon]) -> tuple[GeoPolygon, ...]:
        return tuple(
            GeoPolygon(world.to_geodetic(g.exterior), tuple(world.to_geodetic(h) for h in g.holes)) for g in polys
        )

    async def _worker(self, ctx: Context) -> None:
        while True:
            p, pose = await self.work.get()
            self._room.set()
            try:
                await self._handle(ctx, p, pose)
            except Exception as err:  # an input nobody foresaw (Regions over a message's limits), or a bug
                # this heatmap only: an exception ended this task unseen, and the heat loop then
                # waited for room for good (nothing more placed, no stop)
                hm = p.heatmap
                log.exception("%s heatmap %d (%s) dropped: %s", hm.drone, hm.seq, hm.label, err)
                self._drop(ctx, p, "error")
            finally:
                self.work.task_done()
                if p.heatmap.drone not in self.drones:  # evicted while its geometry ran: what it
                    self._forget(p.heatmap.drone)  # published made its state again

    async def _handle(self, ctx: Context, p: _Pending, pose: Pose) -> None:
        hm = p.heatmap
        cam = self.cameras.get(hm.drone)
        world = self.world
        if cam is None or world is None:
            self._drop(ctx, p, "no_camera" if cam is None else "no_ground")
            return
        t0 = time.perf_counter()
        try:
            proj = await asyncio.to_thread(self._project, p, pose, world, cam)
        except ValueError as err:  # a camera the heatmap does not fit, a bad pose
            log.warning("%s heatmap %d: %s", hm.drone, hm.seq, err)
            self._drop(ctx, p, "geometry")
            return
        polygons, footprint = self._geo(world, proj.regions), self._geo(world, proj.footprint)
        work_ms = (time.perf_counter() - t0) * 1e3  # the projection, WGS84 included
        t1 = time.perf_counter()
        msg = Regions(drone=hm.drone, seq=hm.seq, stamp_ns=hm.stamp_ns, label=hm.label, polygons=polygons,
                      footprint=footprint, confidence=proj.confidence)  # fmt: skip
        ctx.bus.put(ctx.bus.keys.regions(hm.drone, hm.label), msg, Qos.DATA, history=self.s.regions_history)
        encode_ms = (time.perf_counter() - t1) * 1e3
        self.counters.inc("regions.published")
        ctx.latencies.add("project", work_ms)
        self._report(ctx, p, "ok", work_ms, encode_ms)

    # -- the service loop --------------------------------------------------------------------------
    def heat_intake(self, keys: Keys | None = None, on_refused: Callable[[Delivery], bool] | None = None,
                    on_room: Callable[[Delivery], bool] | None = None) -> Intake:  # fmt: skip
        """The heatmaps' intake: a FIFO per stream (drone/label key), bounded by queue_size, and items
        of as many streams as the projector keeps state for (MAX_DRONES drones, MAX_LABELS labels)
        at once. With the intake's default of 256 groups, more than 256 streams with heatmaps waiting
        (the heat loop waiting for the geometry: 130 drones of two labels) lost some, for good in
        lossless mode. Its holds name drones (of the keys under ``keys``' root): a lossless drone
        with MAX_WAITING heatmaps waiting for telemetry has every stream of it held. Lossless,
        ``on_refused`` is told of each heatmap it refuses, and ``on_room`` when there is room again
        for a stream it refused while it held none of its heatmaps."""
        keys = keys or Keys()

        def drone_of(stream: str) -> str:
            return keys.drone_of(stream) or stream  # no drone's (a drone's name has no '/'): never held

        overflow = Overflow.REJECT_NEW if self.s.lossless else Overflow.DROP_OLDEST
        return Intake("heatmaps", self.s.queue_size, overflow, self.counters, group=lambda d: d.key,
                      max_groups=MAX_DRONES * MAX_LABELS, hold_by=drone_of,
                      on_refused=on_refused if self.s.lossless else None,
                      on_room=on_room if self.s.lossless and on_refused is not None else None)  # fmt: skip

    async def run(self, ctx: Context) -> None:
        bus, keys = ctx.bus, ctx.bus.keys
        self.ctx = ctx
        self.share = DroneShare(self.name, ctx.instance, enabled=self.s.share, buffer=self.s.handover_buffer,
                                counters=self.counters, name="heatmaps", alive_delay_s=self.s.alive_delay_s,
                                max_bytes=self.s.handover_bytes)  # fmt: skip
        ctx.extra_stats["share"] = self.share.stats
        # placed heatmaps waiting for the geometry: the heatmap loop takes no more from its intake
        # while queue_size of them wait, so a projector slower than its input leaves the overflow to
        # the intake's policy (counted), where this queue took every heatmap and grew without bound
        self.work: asyncio.Queue[tuple[_Pending, Pose]] = asyncio.Queue()
        # lossless, a heatmap the full intake refuses gets a record "refused": the lossless replay
        # sends its frame again (the heatmaps come from the analyzer, which computes them again); a
        # stream refused while none of its heatmaps was queued gets a record "room" once there is room
        heat = self.heat = self.heat_intake(
            keys,
            lambda notice: notify_refused(ctx, "projector", self.drones, notice),
            lambda notice: notify_room(ctx, "projector", self.drones, notice),
        )
        side = Intake("telemetry", 10_000, Overflow.REJECT_NEW if self.s.lossless else Overflow.DROP_OLDEST,
                      self.counters)  # fmt: skip
        bus.subscribe(keys.all_telemetry, side)
        # Progress applied on arrival, in order with the liveliness changes a handover reacts to
        bus.listen(keys.progress_of_stage("projector"), self._on_progress)
        # subscribed before the live-set query, so its round trip carries the subscription to the
        # publishers before the token tells the others to hand over (what is queued meanwhile is
        # decided once the live set is known)
        bus.subscribe(keys.all_heatmaps, heat)
        await self.share.attach(bus, heat.put)

        async def side_loop() -> None:
            async for item in side:
                self._on_telemetry(ctx, item)

        async def heat_loop() -> None:
            async for item in heat:
                drone = self._on_heatmap(ctx, item)
                # lossless, a drone's MAX_WAITING heatmaps waiting for telemetry are not dropped: none
                # more of that drone is taken (held in the intake, which refuses past its bounds,
                # counted) until one is placed or expires (wait_s; ``_kick`` releases it); the other
                # drones' are taken meanwhile (until 2026-12-24 none was: one drone's telemetry
                # stalled them all)
                if self.s.lossless and drone is not None and len(self.pending.get(drone, ())) >= MAX_WAITING:
                    heat.hold(drone)
                while self.work.qsize() >= self.s.queue_size:
                    self._room.clear()
                    await self._room.wait()

        tasks = [asyncio.create_task(side_loop()), asyncio.create_task(heat_loop()),
                 asyncio.create_task(self._worker(ctx))]  # fmt: skip
        ctx.ready()
        # until stopped; a loop of this service that ended (an exception nobody caught) ends it, with
        # that error, rather than leaving a projector that is alive and places nothing
        stopping = asyncio.create_task(ctx.stopping.wait())
        done, _ = await asyncio.wait([stopping, *tasks], return_when=asyncio.FIRST_COMPLETED)
        if stopping not in done:
            stopping.cancel()
            for t in tasks:
                t.cancel()
            ended = next(t for t in tasks if t in done)
            err = ended.exception() if not ended.cancelled() else None
            msg = f"projector: a loop of the service ended: {err!r}"
            raise RuntimeError(msg) from err
        # drain: what has arrived is placed now; no telemetry comes any more, so what would wait is
        # dropped (closed, the intake serves the held drones' heatmaps too: into ``pending``, dropped below)
        heat.close()
        side.close()
        await asyncio.gather(tasks[0], tasks[1])
        others = self.share.others_live()
        for drone in list(self.pending):
            self._kick(ctx, drone)
            self._leave(ctx, drone, others)
        for timer in self.timers.values():
            timer.cancel()
        await self.work.join()
        tasks[2].cancel()


def make(settings: ProjectorSettings) -> Projector:
    return Projector(settings)
