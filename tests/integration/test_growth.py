"""What a long run must not accumulate, on real Zenoh peers: the services' queues stay within their
bounds however many messages come (sizes asserted, not times)."""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import AsyncIterator, Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import msgpack
import numpy as np

from common.bus import Bus, Delivery
from common.keys import Keys
from common.limits import MAX_DRONES, MAX_LABELS, NameLimit
from common.messages import CameraInfo, Frame, GeoPolygon, Gimbal, Gps, Heatmap, Progress, Regions, encode
from common.runtime import Context
from services.analyzer.service import Analyzer
from services.analyzer.settings import AnalyzerSettings
from services.mapper.journal import Journal
from services.mapper.service import Mapper
from services.mapper.settings import MapperSettings
from services.projector.service import MAX_WAITING, Projector
from services.projector.settings import ProjectorSettings

from .conftest import peer_cfg
from .helpers import TIMEOUT_S, Collector, running

KEYS = Keys()
T0 = 1_000_000_000
STEP = 100_000_000  # 0.1 s between heatmaps and between telemetry samples
DRONES = 1000  # drone ids a publisher invents: more than the 256 a service keeps state for


def _camera(drone: str) -> CameraInfo:
    return CameraInfo(drone=drone, stamp_ns=0, width=640, height=480, focal_mm=4.0, sensor_w_mm=6.4, sensor_h_mm=4.8)


def _gps(drone: str, t: int) -> Gps:
    return Gps(drone=drone, stamp_ns=t, lat=40.0, lon=22.0, alt=150.0, alt_ref="ellipsoid", rel_alt=100.0)


def _gimbal(drone: str, t: int) -> Gimbal:
    return Gimbal(drone=drone, stamp_ns=t, yaw=0.0, pitch=-90.0, roll=0.0)


def _progress(drone: str, stage: str, label: str = "") -> Progress:
    return Progress(drone=drone, seq=0, stamp_ns=T0, stage=stage, label=label, status="ok", instance="other",
                    arrive_ns=1, done_ns=2)  # fmt: skip


async def _until(check: Callable[[], bool], what: str) -> None:
    """Wait until ``check()`` holds (it is looked at every 10 ms; nothing here depends on how long)."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + TIMEOUT_S
    while not check():
        if loop.time() > deadline:
            raise AssertionError(f"gave up waiting for {what}")
        await asyncio.sleep(0.01)


def test_a_projector_behind_its_heatmaps_queues_a_bounded_number_for_the_geometry(endpoint: str) -> None:
    """The geometry (a thread) is held while 200 heatmaps arrive, every one placeable at once: at
    most ``queue_size`` wait for it; the rest are the intake's to drop, counted. Until 2026-12-24 the
    intake handed every heatmap on at once to an unbounded queue: under a sustained overload it grew
    by a heatmap per message."""
    n = 200
    cam = CameraInfo(drone="d1", stamp_ns=0, width=640, height=480, focal_mm=4.0, sensor_w_mm=6.4, sensor_h_mm=4.8)
    prob = np.zeros((6, 8), np.uint8)
    prob[2:4, 3:5] = 255
    settings = ProjectorSettings(share=False, wait_s=5.0)

    def heat(seq: int) -> Heatmap:
        return Heatmap(drone="d1", seq=seq, stamp_ns=T0 + seq * STEP, label="crowd", frame_w=640, frame_h=480,
                       map_w=8, map_h=6, data=prob.tobytes(), stride_x=80.0, stride_y=80.0, offset_x=39.5,
                       offset_y=39.5)  # fmt: skip

    async def main() -> tuple[int, dict[str, int], list[Progress]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("projector"), Progress)
            projector = Projector(settings)
            async with running(projector, peer_cfg(endpoint, first=False, instance="projector")):
                assert await client.wait_alive(["projector"], timeout=30.0) == set()
                client.put(KEYS.camera_info("d1"), cam)
                samples = range(T0 - STEP, T0 + (n + 2) * STEP, STEP)
                for t in samples:
                    client.put(KEYS.gps("d1"), Gps(drone="d1", stamp_ns=t, lat=40.0, lon=22.0, alt=150.0,
                                                   alt_ref="ellipsoid", rel_alt=100.0))  # fmt: skip
                    client.put(KEYS.gimbal("d1"), Gimbal(drone="d1", stamp_ns=t, yaw=0.0, pitch=-90.0, roll=0.0))
                c = projector.counters
                await _until(lambda: c.get("telemetry.gimbal") == len(samples), "the telemetry")
                # the geometry's thread is held: nothing placed leaves the queue meanwhile
                gate = threading.Event()
                loop = asyncio.get_running_loop()
                loop.set_default_executor(ThreadPoolExecutor(1))
                held = loop.run_in_executor(None, gate.wait)
                for s in range(n):
                    client.put(KEYS.heatmap("d1", "crowd"), heat(s))
                    # one at a time into the projector's intake (this loop is the projector's too)
                    await _until(lambda s=s: c.get("heatmaps.received") == s + 1, f"heatmap {s}")
                waiting = projector.work.qsize()
                gate.set()
                await held
                await _until(lambda: c.get("heatmaps.accepted") + c.get("heatmaps.dropped.overflow") == n,
                             "the intake to empty")  # fmt: skip
                await progress.until(lambda ps: len(ps) >= c.get("heatmaps.accepted"))
                counters = {k: c.get(k) for k in ("heatmaps.accepted", "heatmaps.dropped.overflow")}
            return waiting, counters, progress.messages
        finally:
            await client.close()

    waiting, counters, prog = asyncio.run(main())
    assert waiting <= settings.queue_size, waiting
    assert counters["heatmaps.dropped.overflow"] >= n - 3 * settings.queue_size, counters
    # every heatmap taken was placed and reported; the others were the intake's to drop
    assert len(prog) == counters["heatmaps.accepted"] and all(p.ok for p in prog), prog


def _waiting_heatmap(seq: int) -> Heatmap:
    prob = np.zeros((6, 8), np.uint8)
    prob[2:4, 3:5] = 255
    return Heatmap(drone="d1", seq=seq, stamp_ns=T0 + seq * STEP, label="crowd", frame_w=640, frame_h=480, map_w=8,
                   map_h=6, data=prob.tobytes(), stride_x=80.0, stride_y=80.0, offset_x=39.5,
                   offset_y=39.5)  # fmt: skip


def test_a_live_projector_keeps_at_most_max_waiting_heatmaps_of_a_drone_waiting_for_telemetry(endpoint: str) -> None:
    """MAX_WAITING + 5 heatmaps of a drone whose telemetry lags behind them: the oldest 5 are dropped
    (counted heatmaps.dropped.too_many_waiting, each with its Progress record), the newest wait. Until
    2026-12-24 only wait_s bounded them, times the rate they came at."""
    n = MAX_WAITING + 5

    async def main() -> tuple[list[int], int, list[Progress]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("projector"), Progress)
            projector = Projector(ProjectorSettings(share=False, wait_s=30.0))
            async with running(projector, peer_cfg(endpoint, first=False, instance="projector")) as ctx:
                assert await client.wait_alive(["projector"], timeout=30.0) == set()
                assert await ctx.bus.wait_matching(KEYS.progress("d1", "projector"), timeout=10.0)
                projector._on_telemetry(ctx, Delivery(KEYS.camera_info("d1"), encode(_camera("d1")), 0))
                projector._on_telemetry(ctx, Delivery(KEYS.gps("d1"), encode(_gps("d1", T0 - STEP)), 0))
                projector._on_telemetry(ctx, Delivery(KEYS.gimbal("d1"), encode(_gimbal("d1", T0 - STEP)), 0))
                for s in range(n):
                    projector._on_heatmap(ctx, Delivery(KEYS.heatmap("d1", "crowd"), encode(_waiting_heatmap(s)), 0))
                waiting = [p.heatmap.seq for p in projector.pending["d1"]]
                dropped = projector.counters.get("heatmaps.dropped.too_many_waiting")
                got = await progress.until(lambda ps: len(ps) >= dropped)  # the dropped ones' records
            return waiting, dropped, got
        finally:
            await client.close()

    waiting, dropped, got = asyncio.run(main())
    assert waiting == list(range(5, n)) and dropped == 5
    assert [(p.seq, p.status) for p in got[:5]] == [(s, "too_many_waiting") for s in range(5)]


def test_a_lossless_projector_takes_no_more_heatmaps_of_a_drone_than_max_waiting_and_drops_none(
    endpoint: str,
) -> None:
    """Lossless, MAX_WAITING + 20 heatmaps of a drone whose telemetry lags: the heat loop takes
    MAX_WAITING (the others wait in its intake) and drops none; once the telemetry comes every one
    is placed."""
    n = MAX_WAITING + 20

    async def main() -> tuple[int, dict[str, int], list[Progress]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("projector"), Progress)
            projector = Projector(ProjectorSettings(share=False, wait_s=30.0, lossless=True))
            async with running(projector, peer_cfg(endpoint, first=False, instance="projector")):
                assert await client.wait_alive(["projector"], timeout=30.0) == set()
                client.put(KEYS.camera_info("d1"), _camera("d1"))
                client.put(KEYS.gps("d1"), _gps("d1", T0 - STEP))
                client.put(KEYS.gimbal("d1"), _gimbal("d1", T0 - STEP))
                c = projector.counters
                await _until(lambda: c.get("telemetry.gimbal") == 1, "the telemetry")
                for s in range(n):
                    client.put(KEYS.heatmap("d1", "crowd"), _waiting_heatmap(s))
                    await _until(lambda s=s: c.get("heatmaps.received") == s + 1, f"heatmap {s}")
                await _until(lambda: c.get("heatmaps.accepted") == MAX_WAITING, "the heat loop")
                waiting = len(projector.pending["d1"])
                for t in range(T0, T0 + (n + 2) * STEP, STEP):
                    client.put(KEYS.gps("d1"), _gps("d1", t))
                    client.put(KEYS.gimbal("d1"), _gimbal("d1", t))
                got = await progress.until(lambda ps: len(ps) >= n)
                counters = {k: c.get(k) for k in ("heatmaps.accepted", "heatmaps.dropped.too_many_waiting",
                                                  "heatmaps.dropped.overflow")}  # fmt: skip
            return waiting, counters, got
        finally:
            await client.close()

    waiting, counters, got = asyncio.run(main())
    assert waiting == MAX_WAITING, waiting
    assert counters == {"heatmaps.accepted": n, "heatmaps.dropped.too_many_waiting": 0,
                        "heatmaps.dropped.overflow": 0}, counters  # fmt: skip
    assert sorted(p.seq for p in got) == list(range(n)) and all(p.ok for p in got), got


def _heat(drone: str, label: str, *, named: str = "") -> Delivery:
    """A blank heatmap of ``drone`` (its payload naming ``named`` if given) as the bus hands it."""
    hm = Heatmap(drone=named or drone, seq=0, stamp_ns=T0 + 50 * STEP, label=label, frame_w=640, frame_h=480,
                 map_w=8, map_h=6, data=bytes(48), stride_x=80.0, stride_y=80.0, offset_x=39.5,
                 offset_y=39.5)  # fmt: skip
    return Delivery(KEYS.heatmap(drone, label), encode(hm), 0)


def test_an_analyzer_keeps_state_for_at_most_256_drones(endpoint: str) -> None:
    """Telemetry, a frame and a Progress record of each of 1,000 drone ids, handed in as the bus
    hands them: the analyzer keeps views and share streams for the first 256, and drops the inputs
    of the others, counted. Until 2026-12-24 every id got its state, for good."""

    async def main() -> tuple[Analyzer, int]:
        bus = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            an = Analyzer(AnalyzerSettings(backend="eager", share=False))
            ctx = Context(bus=bus, service=an.name, instance="analyzer", counters=an.counters)
            taken = 0
            for i in range(DRONES):
                d = f"d{i}"
                an._on_telemetry(ctx, Delivery(KEYS.camera_info(d), encode(_camera(d)), 0))
                an._on_telemetry(ctx, Delivery(KEYS.gps(d), encode(_gps(d, T0)), 0))
                an._on_telemetry(ctx, Delivery(KEYS.gimbal(d), encode(_gimbal(d, T0)), 0))
                frame = Frame(drone=d, seq=0, stamp_ns=T0, width=2, height=2, encoding="bgr8", data=bytes(12))
                taken += an._accept(ctx, Delivery(KEYS.frame(d), encode(frame), 0)) is not None
                an._on_progress(Delivery(KEYS.progress(d, "analyzer"), encode(_progress(d, "analyzer")), 0))
            an.pool.shutdown()
            return an, taken
        finally:
            await bus.close()

    an, taken = asyncio.run(main())
    assert len(an.views) == 256 and taken == 256
    assert len(an.share.drone_of_stream) == 256 and len(an.share.recent) == 256 and len(an.share.done) == 256
    c = an.counters
    assert c.get("telemetry.dropped.too_many_drones") == 3 * (DRONES - 256)
    assert c.get("frames.dropped.too_many_drones") == DRONES - 256
    assert c.get("progress.dropped.too_many_drones") == DRONES - 256
    assert an.views["d0"].camera is not None and an.views["d0"].heights  # the first ones are kept, in full


def test_malformed_inputs_of_new_drones_take_no_place_in_the_analyzer(endpoint: str) -> None:
    """Malformed telemetry and frames of 1,000 new drone ids, then valid inputs of 256 others: the
    malformed ones are dropped as malformed and take none of the 256 places, so every valid drone is
    kept. Until 2026-12-24 a drone was admitted before its message was decoded."""

    async def main() -> tuple[Analyzer, int]:
        bus = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            an = Analyzer(AnalyzerSettings(backend="eager", share=False))
            ctx = Context(bus=bus, service=an.name, instance="analyzer", counters=an.counters)
            for i in range(DRONES):
                d = f"bad{i}"
                an._on_telemetry(ctx, Delivery(KEYS.gps(d), b"\xc1", 0))
                an._on_telemetry(ctx, Delivery(KEYS.camera_info(d), encode(_gps(d, T0)), 0))  # the wrong kind
                frame = Frame(drone=d, seq=0, stamp_ns=T0, width=2, height=2, encoding="bgr8", data=bytes(12))
                wire = msgpack.unpackb(encode(frame))
                bad = msgpack.packb({**wire, "data": bytes(11)})  # a byte short of its size
                assert an._accept(ctx, Delivery(KEYS.frame(d), bad, 0)) is None
            taken = 0
            for i in range(256):
                d = f"d{i}"
                an._on_telemetry(ctx, Delivery(KEYS.gps(d), encode(_gps(d, T0)), 0))
                frame = Frame(drone=d, seq=0, stamp_ns=T0, width=2, height=2, encoding="bgr8", data=bytes(12))
                taken += an._accept(ctx, Delivery(KEYS.frame(d), encode(frame), 0)) is not None
            an.pool.shutdown()
            return an, taken
        finally:
            await bus.close()

    an, taken = asyncio.run(main())
    assert taken == 256 and len(an.drones) == 256 and not any(d.startswith("bad") for d in an.views)
    c = an.counters
    assert c.total("telemetry.dropped") == 2 * DRONES and c.total("frames.dropped") == DRONES, c.snapshot()
    assert c.get("telemetry.dropped.too_many_drones") == 0 and c.get("frames.dropped.too_many_drones") == 0


def test_a_projector_keeps_state_for_at_most_256_drones_and_16_labels(endpoint: str) -> None:
    """Telemetry, a heatmap and a Progress record of each of 1,000 drone ids, and heatmaps of 100
    labels of one of them, handed to a running projector as its loops hand them on: it keeps
    telemetry, cameras, waiting heatmaps and share streams for the first 256 drones and 16 labels
    only, and drops the inputs of the others, counted."""

    async def main() -> tuple[Projector, dict[str, int]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            projector = Projector(ProjectorSettings(share=False, wait_s=30.0))
            async with running(projector, peer_cfg(endpoint, first=False, instance="projector")) as ctx:
                assert await client.wait_alive(["projector"], timeout=30.0) == set()
                for i in range(DRONES):
                    d = f"d{i}"
                    projector._on_telemetry(ctx, Delivery(KEYS.camera_info(d), encode(_camera(d)), 0))
                    projector._on_telemetry(ctx, Delivery(KEYS.gps(d), encode(_gps(d, T0)), 0))
                    projector._on_telemetry(ctx, Delivery(KEYS.gimbal(d), encode(_gimbal(d, T0)), 0))
                    projector._on_heatmap(ctx, _heat(d, "crowd"))  # waits for the telemetry after it
                    projector._on_progress(Delivery(KEYS.progress(d, "projector"),
                                                    encode(_progress(d, "projector", "crowd")), 0))  # fmt: skip
                for k in range(100):
                    projector._on_heatmap(ctx, _heat("d0", f"l{k}"))
                sizes = {"buffers": len(projector.buffers), "cameras": len(projector.cameras),
                         "pending": len(projector.pending), "timers": len(projector.timers),
                         "streams": len(projector.share.drone_of_stream), "recent": len(projector.share.recent),
                         "publishers": len(ctx.bus._publishers)}  # fmt: skip
            return projector, sizes
        finally:
            await client.close()

    projector, sizes = asyncio.run(main())
    assert sizes["buffers"] == sizes["cameras"] == sizes["pending"] == sizes["timers"] == 256, sizes
    assert sizes["streams"] == 256 + 15 and sizes["recent"] == 256, sizes  # d0 with crowd and 15 more labels
    assert sizes["publishers"] <= 256 + 16, sizes
    c = projector.counters
    assert c.get("telemetry.dropped.too_many_drones") == 3 * (DRONES - 256)
    assert c.get("heatmaps.dropped.too_many_drones") == DRONES - 256
    assert c.get("heatmaps.dropped.too_many_labels") == 100 - 15
    assert c.get("progress.dropped.too_many_drones") == DRONES - 256


def test_a_projector_gives_no_drone_place_to_a_malformed_message_or_a_refused_label(endpoint: str) -> None:
    """With room for 2 drones and 1 label: malformed telemetry, heatmaps and a heatmap of a refused
    label, of new drones, are dropped and take no place, and two drones sending valid messages
    afterwards are both kept. Until 2026-12-24 a drone was admitted before its message was decoded,
    and a heatmap's drone before its label: the bad ones took both places, the good drones none."""

    async def main() -> tuple[Projector, dict[str, int]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            projector = Projector(ProjectorSettings(share=False, wait_s=30.0))
            projector.drones = NameLimit(projector.name, "drone", 2, projector.counters)
            projector.labels = NameLimit(projector.name, "label", 1, projector.counters)
            async with running(projector, peer_cfg(endpoint, first=False, instance="projector")) as ctx:
                assert await client.wait_alive(["projector"], timeout=30.0) == set()
                projector._on_heatmap(ctx, _heat("d0", "crowd"))  # d0 and crowd take their places
                for i, key in enumerate((KEYS.gps, KEYS.gimbal, KEYS.camera_info)):
                    projector._on_telemetry(ctx, Delivery(key(f"bad{i}"), b"\x01\x02 not msgpack", 0))
                projector._on_telemetry(ctx, Delivery(KEYS.gps("bad3"), encode(_gps("other", T0)), 0))
                projector._on_heatmap(ctx, Delivery(KEYS.heatmap("bad4", "crowd"), b"\x01\x02", 0))
                projector._on_heatmap(ctx, _heat("bad5", "crowd", named="other"))
                projector._on_heatmap(ctx, _heat("bad6", "vehicle"))  # a label refused
                projector._on_progress(Delivery(KEYS.progress("bad7", "projector"),
                                                encode(_progress("bad7", "projector", "vehicle")), 0))  # fmt: skip
                refused = len(projector.drones)
                projector._on_telemetry(ctx, Delivery(KEYS.gps("d1"), encode(_gps("d1", T0)), 0))
                projector._on_heatmap(ctx, _heat("d1", "crowd"))
            return projector, {"refused": refused, "kept": len(projector.drones)}
        finally:
            await client.close()

    projector, places = asyncio.run(main())
    assert places == {"refused": 1, "kept": 2}, places
    assert "d1" in projector.drones and not any(f"bad{i}" in projector.drones for i in range(8))
    c = projector.counters
    assert c.get("telemetry.dropped.not_msgpack") == 3 and c.get("telemetry.dropped.drone_mismatch") == 1
    assert c.get("heatmaps.dropped.not_msgpack") == 1 and c.get("heatmaps.dropped.drone_mismatch") == 1
    assert c.get("heatmaps.dropped.too_many_labels") == 1 and c.get("progress.dropped.too_many_labels") == 1
    assert c.get("heatmaps.dropped.too_many_drones") == c.get("telemetry.dropped.too_many_drones") == 0
    assert c.get("heatmaps.accepted") == 2


SQUARE = np.array([[40.0, 22.0, 0.0], [40.0, 22.0001, 0.0], [40.0001, 22.0001, 0.0], [40.0001, 22.0, 0.0]])


def _regions(drone: str, label: str, seq: int = 0) -> Delivery:
    r = Regions(drone=drone, seq=seq, stamp_ns=T0 + seq, label=label, polygons=(), footprint=(GeoPolygon(SQUARE, ()),),
                confidence=0.9)  # fmt: skip
    return Delivery(KEYS.regions(drone, label), encode(r), 0)


@contextlib.asynccontextmanager
async def _mapper_running(endpoint: str, settings: MapperSettings) -> AsyncIterator[tuple[Mapper, Context]]:
    """A mapper running on a Zenoh peer, seen alive by a client peer (which goes when it stops)."""
    client = await Bus.open(peer_cfg(endpoint, first=True))
    try:
        mapper = Mapper(settings)
        async with running(mapper, peer_cfg(endpoint, first=False, instance="mapper")) as ctx:
            assert await client.wait_alive(["mapper"], timeout=30.0) == set()
            yield mapper, ctx
    finally:
        await client.close()


def test_a_mapper_keeps_maps_and_frames_for_at_most_256_drones_and_16_labels(endpoint: str, tmp_path: Path) -> None:
    """Regions of each of 1,000 drone ids, and of 100 labels of one of them, handed to a running
    mapper as its loop hands them on: it fuses those of the first 256 drones and 16 labels, keeps
    frames, sources and maps of those only, and drops the others, counted, with no record."""
    regions = _regions

    async def main() -> tuple[Mapper, dict[str, int]]:
        async with _mapper_running(endpoint, MapperSettings(out=str(tmp_path), journal=False)) as (mapper, ctx):
            for i in range(DRONES):
                assert mapper._handle(ctx, regions(f"d{i}", "crowd"))
            for k in range(100):
                assert mapper._handle(ctx, regions("d0", f"l{k}"))
            crowd = mapper.maps["crowd"]
            sizes = {"seen": len(mapper.seen), "maps": len(mapper.maps), "sources": len(crowd.sources),
                     "publishers": len(ctx.bus._publishers)}  # fmt: skip
        return mapper, sizes

    mapper, sizes = asyncio.run(main())
    assert sizes["seen"] == 256 + 15 and sizes["maps"] == 16 and sizes["sources"] == 256, sizes
    assert sizes["publishers"] <= 256 + 16, sizes  # a Progress key per drone, a map key per label
    c = mapper.counters
    assert c.get("regions.accepted") == 256 + 15
    assert c.get("regions.dropped.too_many_drones") == DRONES - 256
    assert c.get("regions.dropped.too_many_labels") == 100 - 15


def test_a_mapper_goes_on_with_every_drone_and_label_its_journal_holds_beyond_the_limits(
    endpoint: str, tmp_path: Path
) -> None:
    """State written before the limits (20 labels of 300 drones in the journal) is recovered and
    goes on taking frames of each of them; a new name is refused."""
    journal = Journal(tmp_path / "state", fsync=False)
    journal.recover()  # (an empty folder: opens the first journal)
    for i in range(300):
        journal.append(_regions(f"d{i}", f"l{i % 20}").payload)
    journal.close()

    async def main() -> Mapper:
        async with _mapper_running(endpoint, MapperSettings(out=str(tmp_path), fsync=False)) as (mapper, ctx):
            for i in range(300):
                assert mapper._handle(ctx, _regions(f"d{i}", f"l{i % 20}", seq=1))
            assert mapper._handle(ctx, _regions("new", "l0", seq=1))
        return mapper

    mapper = asyncio.run(main())
    assert len(mapper.maps) == 20 and len(mapper.seen) == 300
    assert mapper.counters.get("regions.accepted") == 300
    assert mapper.counters.get("regions.dropped.too_many_drones") == 1


def test_a_bad_message_is_answered_for_a_drone_the_mapper_has_room_for_and_only_then(
    endpoint: str, tmp_path: Path
) -> None:
    """The mapper answers a message it drops with why, on the key of the drone its payload names
    (the key may not say: here its label is too long): a drone's first message, bad, is answered as
    before the limits; once 256 drones are kept, a bad message naming another one is counted by its
    reason and not answered (its key would be one more)."""

    def bad(drone: str) -> Delivery:
        return Delivery(f"{KEYS.root}/{drone}/semantic/{'x' * 65}/regions", _regions(drone, "crowd").payload, 0)

    async def main() -> tuple[Mapper, set[str]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("mapper"), Progress)
            mapper = Mapper(MapperSettings(out=str(tmp_path), journal=False))
            async with running(mapper, peer_cfg(endpoint, first=False, instance="mapper")) as ctx:
                assert await client.wait_alive(["mapper"], timeout=30.0) == set()
                assert await ctx.bus.wait_matching(KEYS.progress("fresh", "mapper"), timeout=10.0)
                assert mapper._handle(ctx, bad("fresh"))  # its first message
                for i in range(255):
                    assert mapper._handle(ctx, _regions(f"d{i}", "crowd"))
                assert mapper._handle(ctx, bad("fresh2"))  # a 257th drone
                assert mapper._handle(ctx, _regions("d0", "crowd", seq=1))  # a sentinel: its record comes last
                got = await progress.until(lambda ps: any(p.drone == "d0" and p.seq == 1 for p in ps))
            return mapper, {p.drone for p in got if not p.ok}
        finally:
            await client.close()

    mapper, answered = asyncio.run(main())
    c = mapper.counters
    assert answered == {"fresh"}
    assert c.get("regions.dropped.key") == 2 and c.get("regions.dropped.too_many_drones") == 0


def test_a_malformed_region_message_takes_no_drone_or_label_place(endpoint: str, tmp_path: Path) -> None:
    """256 unreadable payloads on the keys of 256 new drones and 32 new labels, and 16 messages of
    d0 on new labels with a field of the wrong type: none takes a label's place, and only d0, whom
    the typed ones are answered for, a drone's; 256 drones' valid frames are then fused. Until
    2026-12-24 a message took its key's drone and label before it was decoded: these filled every
    place and the valid frames were refused."""

    def bad_label(k: int) -> Delivery:
        wire = msgpack.unpackb(_regions("d0", f"bad{k}").payload)
        return Delivery(KEYS.regions("d0", f"bad{k}"), bytes(msgpack.packb({**wire, "confidence": "high"})), 0)

    async def main() -> Mapper:
        async with _mapper_running(endpoint, MapperSettings(out=str(tmp_path), journal=False)) as (mapper, ctx):
            for i in range(MAX_DRONES):
                assert mapper._handle(ctx, Delivery(KEYS.regions(f"bad{i}", f"l{i % 32}"), b"\xc1 not msgpack", 0))
            for k in range(MAX_LABELS):
                assert mapper._handle(ctx, bad_label(k))  # answered: d0 (its payload's drone) is kept
            assert len(mapper.labels) == 0 and len(mapper.drones) == 1 and "d0" in mapper.drones
            for i in range(MAX_DRONES):
                assert mapper._handle(ctx, _regions(f"d{i}", "crowd"))
        return mapper

    mapper = asyncio.run(main())
    c = mapper.counters
    assert c.get("regions.dropped.not_msgpack") == MAX_DRONES and c.get("regions.dropped.type") == MAX_LABELS
    assert c.get("regions.accepted") == MAX_DRONES and c.total("regions.dropped") == MAX_DRONES + MAX_LABELS
    assert len(mapper.maps["crowd"].sources) == MAX_DRONES and list(mapper.maps) == ["crowd"]


def test_a_region_message_of_a_refused_label_takes_no_drone_place(endpoint: str, tmp_path: Path) -> None:
    """With 16 labels kept (all of d0's), 255 new drones' frames of a 17th label are refused, counted
    too_many_labels, and take no place: 255 more drones' frames of a kept label are fused. Until
    2026-12-24 the drone was taken before its label was refused, and those 255 were refused too."""

    async def main() -> Mapper:
        async with _mapper_running(endpoint, MapperSettings(out=str(tmp_path), journal=False)) as (mapper, ctx):
            for k in range(MAX_LABELS):
                assert mapper._handle(ctx, _regions("d0", f"l{k}"))
            for i in range(1, MAX_DRONES):
                assert mapper._handle(ctx, _regions(f"x{i}", "one_too_many"))
            for i in range(1, MAX_DRONES):
                assert mapper._handle(ctx, _regions(f"d{i}", "l0"))
        return mapper

    mapper = asyncio.run(main())
    c = mapper.counters
    assert c.get("regions.dropped.too_many_labels") == MAX_DRONES - 1 and c.get("regions.dropped.too_many_drones") == 0
    assert c.get("regions.accepted") == MAX_LABELS + MAX_DRONES - 1
    assert len(mapper.drones) == MAX_DRONES and "x1" not in mapper.drones
    assert len(mapper.maps["l0"].sources) == MAX_DRONES
