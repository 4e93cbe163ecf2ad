"""A drone that went quiet gives its place back: with the drone limit full, a new drone takes the
place of one that has sent nothing for ``drone_idle_s`` (a clock the test moves, never a sleep),
on real Zenoh peers; the evicted drone leaves no state behind and starts afresh if it comes back.
Until 2026-12-24 the first 256 drone ids kept their places until the service stopped: a ground
station running for months refused the 257th drone for good."""

from __future__ import annotations

import asyncio
import dataclasses
import threading
from typing import Any

import cv2
import msgpack
import numpy as np
import pytest

from common.bus import Bus, Delivery, Qos
from common.keys import Keys
from common.messages import CameraInfo, Frame, Gimbal, Gps, Heatmap, Progress, ShareView, encode
from services.analyzer import service as analyzer_service
from services.analyzer.assign import owner
from services.analyzer.service import Analyzer
from services.analyzer.settings import AnalyzerSettings
from services.projector import service as projector_service
from services.projector.service import Projector
from services.projector.settings import ProjectorSettings
from services.sources import ingest as ingest_service
from services.sources.ingest import Ingest
from services.sources.settings import IngestSettings

from .conftest import free_port, peer_cfg
from .helpers import Collector, running
from .test_refused import _counted

KEYS = Keys()
T0 = 1_000_000_000
STEP = 100_000_000  # 0.1 s
IDLE_S = 60.0


class _Clock:
    """The monotonic clock of the drone limit, moved by the test (seconds)."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _camera(drone: str) -> Delivery:
    cam = CameraInfo(drone=drone, stamp_ns=0, width=640, height=480, focal_mm=4.0, sensor_w_mm=6.4, sensor_h_mm=4.8)
    return Delivery(KEYS.camera_info(drone), encode(cam), 0)


def _gps(drone: str, t: int) -> Delivery:
    g = Gps(drone=drone, stamp_ns=t, lat=40.0, lon=22.0, alt=150.0, alt_ref="ellipsoid", rel_alt=100.0)
    return Delivery(KEYS.gps(drone), encode(g), 0)


def _gimbal(drone: str, t: int) -> Delivery:
    return Delivery(KEYS.gimbal(drone), encode(Gimbal(drone=drone, stamp_ns=t, yaw=0.0, pitch=-90.0, roll=0.0)), 0)


def _heat(drone: str, seq: int) -> Delivery:
    prob = np.zeros((6, 8), np.uint8)
    prob[2:4, 3:5] = 255
    hm = Heatmap(drone=drone, seq=seq, stamp_ns=T0 + seq * STEP, label="crowd", frame_w=640, frame_h=480, map_w=8,
                 map_h=6, data=prob.tobytes(), stride_x=80.0, stride_y=80.0, offset_x=39.5, offset_y=39.5)  # fmt: skip
    return Delivery(KEYS.heatmap(drone, "crowd"), encode(hm), 0)


def _kept(service: Projector | Analyzer | Ingest, drones: tuple[str, ...] = ("d0", "d1", "d2")) -> list[str]:
    """Which of ``drones`` ``service`` keeps state for."""
    return [d for d in drones if d in service.drones]


def _hold(service: Any, method: str) -> tuple[threading.Event, threading.Event]:
    """``service.method`` (its work on a thread of its own) made to wait, once called, until the
    test sets ``go``: ``(entered, go)``."""
    entered, go = threading.Event(), threading.Event()
    work = getattr(service, method)

    def held(*args: Any) -> Any:
        entered.set()
        go.wait(30.0)
        return work(*args)

    setattr(service, method, held)
    return entered, go


def _drones_published(bus: Bus) -> set[str]:
    """The drones the bus holds publishers for."""
    return {KEYS.parse(k).drone for k in bus._publishers} - {""}


def test_a_projector_gives_the_place_of_a_drone_idle_for_drone_idle_s_to_a_new_one(
    endpoint: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Room for 2 drones. d0 (telemetry, a heatmap placed, one waiting for the telemetry after it)
    and d1 take both; at 30 s d1 sends again; at 59 s d2 is refused; at 60 s d0 has been quiet for
    60 s and d2 takes its place: d0's waiting heatmap is dropped with its record (``evicted``), its
    telemetry, camera, share streams and publishers go, and its record coming back at 95 s takes no
    place (not d1's, quiet by then for 65 s); d2's heatmap is placed. d0 back at 200 s starts with
    nothing of before."""
    monkeypatch.setattr(projector_service, "MAX_DRONES", 2)
    clock = _Clock()

    async def main() -> tuple[Projector, dict[str, object], list[Progress]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("projector"), Progress)
            projector = Projector(ProjectorSettings(share=False, wait_s=30.0, drone_idle_s=IDLE_S), clock=clock)
            async with running(projector, peer_cfg(endpoint, first=False, instance="projector")) as ctx:
                assert await client.wait_alive(["projector"], timeout=30.0) == set()
                for d in ("d0", "d1"):
                    projector._on_telemetry(ctx, _camera(d))
                    for t in (T0, T0 + STEP):
                        projector._on_telemetry(ctx, _gps(d, t))
                        projector._on_telemetry(ctx, _gimbal(d, t))
                projector._on_heatmap(ctx, _heat("d0", 0))  # placed: d0 gets a Progress publisher
                projector._on_heatmap(ctx, _heat("d0", 5))  # waits for telemetry after it (30 s)
                await progress.until(lambda ps: any(p.drone == "d0" and p.seq == 0 for p in ps))
                before = {"d0_published": "d0" in _drones_published(ctx.bus), "pending": len(projector.pending["d0"])}
                clock.now = 30.0
                projector._on_telemetry(ctx, _gps("d1", T0 + 2 * STEP))
                clock.now = 59.0
                projector._on_telemetry(ctx, _camera("d2"))
                refused = "d2" not in projector.drones
                clock.now = 60.0
                projector._on_telemetry(ctx, _camera("d2"))  # d0 quiet for 60 s: its place goes to d2
                gone = {"drones": _kept(projector), "buffers": "d0" in projector.buffers,
                        "cameras": "d0" in projector.cameras, "pending": "d0" in projector.pending,
                        "timers": "d0" in projector.timers, "published": "d0" in _drones_published(ctx.bus),
                        "streams": [s for s in (*projector.share.drone_of_stream, *projector.share.recent,
                                                *projector.share.done, *projector.share.mine_done)
                                    if s.startswith("d0/")]}  # fmt: skip
                ps = await progress.until(lambda ps: any(p.drone == "d0" and p.seq == 5 for p in ps))
                clock.now = 95.0  # d1 quiet for 65 s: a record taking d0's place back would take d1's
                echo = next(p for p in ps if p.drone == "d0" and p.seq == 5)
                projector._on_progress(Delivery(KEYS.progress("d0", "projector"), encode(echo), 0))
                echoed = "d0" in projector.drones
                for t in (T0, T0 + 3 * STEP):  # d2 is served
                    projector._on_telemetry(ctx, _gps("d2", t))
                    projector._on_telemetry(ctx, _gimbal("d2", t))
                projector._on_heatmap(ctx, _heat("d2", 1))
                ps = await progress.until(lambda ps: any(p.drone == "d2" for p in ps))
                clock.now = 200.0
                projector._on_telemetry(ctx, _gps("d0", T0 + 4 * STEP))  # d0 back: d1 (quiet 170 s) goes
                back = {"drones": _kept(projector), "camera": "d0" in projector.cameras,
                        "samples": len(projector.buffers["d0"].gps.t)}  # fmt: skip
                facts = {"before": before, "refused": refused, "gone": gone, "echoed": echoed, "back": back}
            return projector, facts, ps
        finally:
            await client.close()

    projector, facts, ps = asyncio.run(main())
    assert facts["before"] == {"d0_published": True, "pending": 1}, facts
    assert facts["refused"], facts
    assert facts["gone"] == {"drones": ["d1", "d2"], "buffers": False, "cameras": False, "pending": False,
                             "timers": False, "published": False, "streams": []}, facts  # fmt: skip
    assert not facts["echoed"], facts  # its own record of the dropped heatmap took no place back
    assert facts["back"] == {"drones": ["d0", "d2"], "camera": False, "samples": 1}, facts
    status = {(p.drone, p.seq): p.status for p in ps}
    assert status == {("d0", 0): "ok", ("d0", 5): "evicted", ("d2", 1): "ok"}, status
    c = projector.counters
    assert c.get("drones.evicted") == 2 and c.get("heatmaps.dropped.evicted") == 1
    assert c.get("telemetry.dropped.too_many_drones") == 1


def _frame(drone: str, seq: int) -> Frame:
    ok, buf = cv2.imencode(".jpg", np.random.default_rng(seq).integers(0, 255, (192, 256, 3), dtype=np.uint8))
    assert ok
    return Frame(drone=drone, seq=seq, stamp_ns=T0 + seq * STEP, width=256, height=192, encoding="jpeg",
                 data=buf.tobytes())  # fmt: skip


def test_an_analyzer_gives_the_place_of_a_drone_idle_for_drone_idle_s_to_a_new_one(
    endpoint: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Room for 2 drones. d0 (a camera, a frame) and d1 (a frame) take both; at 30 s d1 sends
    again; at 59 s d2's frame is refused; at 60 s d0 has been quiet for 60 s and d2's frame takes its
    place and is processed: d0's view, share streams and publishers are gone, and a late record of
    its own at 95 s takes no place back (not d1's, quiet by then for 65 s). d0 back at 200 s is
    processed, with no camera of before."""
    monkeypatch.setattr(analyzer_service, "MAX_DRONES", 2)
    clock = _Clock()

    async def main() -> tuple[Analyzer, dict[str, object], list[Progress]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("analyzer"), Progress)
            settings = AnalyzerSettings(scale="default", share=False, backend="eager", threads=1, drone_idle_s=IDLE_S)
            analyzer = Analyzer(settings, clock=clock)
            async with running(analyzer, peer_cfg(endpoint, first=False, instance="analyzer")) as ctx:
                assert await client.wait_alive(["analyzer"], timeout=60.0) == set()

                async def served(drone: str, seq: int) -> list[Progress]:
                    client.put(KEYS.frame(drone), _frame(drone, seq), Qos.DATA)
                    return await progress.until(lambda ps: any((p.drone, p.seq) == (drone, seq) for p in ps), 60.0)

                analyzer._on_telemetry(ctx, _camera("d0"))
                await served("d0", 0)
                await served("d1", 1)
                before = {"view": analyzer.views["d0"].camera is not None,
                          "published": "d0" in _drones_published(ctx.bus)}  # fmt: skip
                clock.now = 30.0
                await served("d1", 2)
                clock.now = 59.0
                refused = analyzer._accept(ctx, Delivery(KEYS.frame("d2"), encode(_frame("d2", 3)), 0)) is None
                clock.now = 60.0
                ps = await served("d2", 4)  # d0 quiet for 60 s: its place goes to d2
                gone = {"drones": _kept(analyzer), "view": "d0" in analyzer.views,
                        "published": "d0" in _drones_published(ctx.bus),
                        "streams": [s for s in (*analyzer.share.drone_of_stream, *analyzer.share.recent,
                                                *analyzer.share.done, *analyzer.share.mine_done)
                                    if s == "d0"]}  # fmt: skip
                clock.now = 95.0  # d1 quiet for 65 s: a record taking d0's place back would take d1's
                echo = next(p for p in ps if p.drone == "d0")
                analyzer._on_progress(Delivery(KEYS.progress("d0", "analyzer"), encode(echo), 0))
                echoed = "d0" in analyzer.drones
                clock.now = 200.0
                ps = await served("d0", 5)  # d0 back: d1 (quiet 170 s) goes
                back = {"drones": _kept(analyzer), "camera": analyzer.views["d0"].camera is not None}
                facts = {"before": before, "refused": refused, "gone": gone, "echoed": echoed, "back": back}
            return analyzer, facts, ps
        finally:
            await client.close()

    analyzer, facts, ps = asyncio.run(main())
    assert facts["before"] == {"view": True, "published": True}, facts
    assert facts["refused"], facts
    assert facts["gone"] == {"drones": ["d1", "d2"], "view": False, "published": False, "streams": []}, facts
    assert not facts["echoed"], facts  # a late record of its own took no place back
    assert facts["back"] == {"drones": ["d0", "d2"], "camera": False}, facts
    assert {(p.drone, p.seq): p.status for p in ps} == {("d0", 0): "ok", ("d1", 1): "ok", ("d1", 2): "ok",
                                                        ("d2", 4): "ok", ("d0", 5): "ok"}  # fmt: skip
    c = analyzer.counters
    assert c.get("drones.evicted") == 2 and c.get("frames.dropped.too_many_drones") == 1


def test_an_ingest_gives_the_place_of_a_drone_idle_for_drone_idle_s_to_a_new_one(
    endpoint: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Room for 2 drones, ``--drone`` d1 one of them (never given back). x0's camera is published at
    0 s and repeated (every camera_every_s) at 50 s; at 60 s x0 has sent nothing for 60 s, the
    repeats of its camera not counting, and x1 takes its place: x0's camera is repeated no more and
    its publishers go."""
    monkeypatch.setattr(ingest_service, "MAX_DRONES", 2)
    clock = _Clock()
    cam = CameraInfo(drone="x0", stamp_ns=1, width=640, height=480, focal_mm=4.0, sensor_w_mm=6.4, sensor_h_mm=4.8)
    gps = Gps(drone="x1", stamp_ns=2, lat=40.0, lon=22.0, alt=150.0, alt_ref="ellipsoid")

    async def main() -> tuple[Ingest, dict[str, object]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            cameras = Collector(client, KEYS.camera_info("x0"), CameraInfo)
            settings = IngestSettings(drone="d1", json_udp=f"127.0.0.1:{free_port()}", camera_every_s=0.05,
                                      drone_idle_s=IDLE_S)  # fmt: skip
            ingest = Ingest(settings, clock=clock)
            async with running(ingest, peer_cfg(endpoint, first=False, instance="ingest")) as ctx:
                assert await client.wait_alive(["ingest"], timeout=30.0) == set()
                assert await ctx.bus.wait_matching(KEYS.camera_info("x0"), timeout=30.0)
                assert ingest._safe("json_udp")(cam)
                await cameras.until(lambda cs: len(cs) >= 1)
                clock.now = 50.0
                await cameras.until(lambda cs: len(cs) >= 2)  # repeated at 50 s
                clock.now = 59.0
                refused = not ingest._safe("json_udp")(gps)
                clock.now = 60.0
                taken = ingest._safe("json_udp")(gps)
                facts = {"refused": refused, "taken": taken, "kept": _kept(ingest, ("d1", "x0", "x1")),
                         "cameras": sorted(ingest.cameras),
                         "published": sorted(_drones_published(ctx.bus))}  # fmt: skip
            return ingest, facts
        finally:
            await client.close()

    ingest, facts = asyncio.run(main())
    assert facts == {"refused": True, "taken": True, "kept": ["d1", "x1"], "cameras": [],
                     "published": ["x1"]}, facts  # fmt: skip
    assert ingest.counters.get("drones.evicted") == 1
    assert ingest.counters.get("json_udp.dropped.too_many_drones") == 1


def test_a_projector_evicting_a_drone_whose_geometry_runs_leaves_nothing_of_it_once_that_ends(
    endpoint: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Room for 2 drones. d0's heatmap 0 is in the geometry (held there by the test) and its heatmap
    1 placed, waiting for the geometry, when d2 takes d0's place at 60 s: heatmap 1 is dropped
    ``evicted`` at once (not left to the worker, which found no camera: ``no_camera``), and once
    heatmap 0's geometry ends its Regions and record go out but the publishers and share stream
    they made again for d0 go too (they stayed until the projector stopped)."""
    monkeypatch.setattr(projector_service, "MAX_DRONES", 2)
    clock = _Clock()

    async def main() -> tuple[Projector, dict[str, object], list[Progress]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("projector"), Progress)
            projector = Projector(ProjectorSettings(share=False, wait_s=30.0, drone_idle_s=IDLE_S), clock=clock)
            entered, go = _hold(projector, "_project")  # on the geometry's thread
            async with running(projector, peer_cfg(endpoint, first=False, instance="projector")) as ctx:
                try:
                    assert await client.wait_alive(["projector"], timeout=30.0) == set()
                    for d in ("d0", "d1"):
                        projector._on_telemetry(ctx, _camera(d))
                        for t in (T0, T0 + STEP, T0 + 2 * STEP):
                            projector._on_telemetry(ctx, _gps(d, t))
                            projector._on_telemetry(ctx, _gimbal(d, t))
                    projector._on_heatmap(ctx, _heat("d0", 0))
                    assert await asyncio.to_thread(entered.wait, 10.0)  # the worker has it
                    projector._on_heatmap(ctx, _heat("d0", 1))  # placed: waits for the geometry
                    before = projector.work.qsize()
                    clock.now = 30.0
                    projector._on_telemetry(ctx, _gps("d1", T0 + 3 * STEP))
                    clock.now = 60.0
                    projector._on_telemetry(ctx, _camera("d2"))  # d0 quiet for 60 s: its place goes to d2
                    evicted = {"drones": _kept(projector), "work": projector.work.qsize()}
                finally:
                    go.set()
                ps = await progress.until(lambda ps: {p.seq for p in ps if p.drone == "d0"} >= {0, 1})
                # (heatmap 0's record went out in the same loop step as what follows it in the worker)
                after = {"published": "d0" in _drones_published(ctx.bus), "buffers": "d0" in projector.buffers,
                         "cameras": "d0" in projector.cameras,
                         "streams": [s for s in (*projector.share.drone_of_stream, *projector.share.recent,
                                                 *projector.share.done, *projector.share.mine_done)
                                     if s.startswith("d0/")]}  # fmt: skip
                facts = {"before": before, "evicted": evicted, "after": after}
            return projector, facts, ps
        finally:
            await client.close()

    projector, facts, ps = asyncio.run(main())
    after = {"published": False, "buffers": False, "cameras": False, "streams": []}
    assert facts == {"before": 1, "evicted": {"drones": ["d1", "d2"], "work": 0}, "after": after}, facts
    assert {(p.drone, p.seq): p.status for p in ps} == {("d0", 0): "ok", ("d0", 1): "evicted"}
    assert projector.counters.get("heatmaps.dropped.evicted") == 1
    assert projector.counters.get("regions.published") == 1


def test_an_analyzer_evicting_a_drone_whose_batch_runs_leaves_nothing_of_it_once_that_ends(
    endpoint: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Room for 2 drones. d0's frame is in the model (held there by the test) when d1 (at 30 s) and
    d2 (at 60 s) come: d0, quiet for 60 s, gives its place to d2. Once the batch ends, d0's heatmap
    and record go out, but the publishers and share stream they made again for d0 go too (they
    stayed until the analyzer stopped)."""
    monkeypatch.setattr(analyzer_service, "MAX_DRONES", 2)
    clock = _Clock()

    async def main() -> tuple[Analyzer, dict[str, object], list[Progress]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("analyzer"), Progress)
            settings = AnalyzerSettings(scale="default", share=False, backend="eager", threads=1, drone_idle_s=IDLE_S)
            analyzer = Analyzer(settings, clock=clock)
            entered, go = _hold(analyzer, "_infer")  # on the model's thread
            async with running(analyzer, peer_cfg(endpoint, first=False, instance="analyzer")) as ctx:
                try:
                    assert await client.wait_alive(["analyzer"], timeout=60.0) == set()
                    analyzer._on_telemetry(ctx, _camera("d0"))
                    client.put(KEYS.frame("d0"), _frame("d0", 0), Qos.DATA)
                    assert await asyncio.to_thread(entered.wait, 30.0)  # d0's batch is in the model
                    clock.now = 30.0
                    analyzer._on_telemetry(ctx, _camera("d1"))
                    clock.now = 60.0
                    analyzer._on_telemetry(ctx, _camera("d2"))  # d0 quiet for 60 s: its place goes to d2
                    evicted = {"drones": _kept(analyzer), "view": "d0" in analyzer.views}
                finally:
                    go.set()
                ps = await progress.until(lambda ps: any(p.drone == "d0" for p in ps), 60.0)
                # (its record went out in the same loop step as what follows it in the batch)
                after = {"published": "d0" in _drones_published(ctx.bus), "view": "d0" in analyzer.views,
                         "streams": [s for s in (*analyzer.share.drone_of_stream, *analyzer.share.recent,
                                                 *analyzer.share.done, *analyzer.share.mine_done)
                                     if s == "d0"]}  # fmt: skip
                facts = {"evicted": evicted, "after": after}
            return analyzer, facts, ps
        finally:
            await client.close()

    analyzer, facts, ps = asyncio.run(main())
    assert facts == {"evicted": {"drones": ["d1", "d2"], "view": False},
                     "after": {"published": False, "view": False, "streams": []}}, facts  # fmt: skip
    assert [(p.drone, p.seq, p.status) for p in ps] == [("d0", 0, "ok")]
    assert analyzer.counters.get("drones.evicted") == 1 and analyzer.counters.get("frames.processed") == 1


def test_an_analyzer_evicting_a_drone_drops_its_frames_still_queued_each_with_its_record(
    endpoint: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Room for 2 drones. d0's frame 0 is in the model (held there by the test) and its frames 1
    and 2 wait in the intake when d1 (at 30 s) and d2 (at 60 s) come: d0, nothing of it taken for
    60 s, gives its place to d2, and its frames still queued are dropped ``evicted``, each with its
    record, taking no place back when the model is free again at 95 s. Until 2026-12-24 they stayed
    queued and were taken then: they took d0's place back from d1, quiet by then for 65 s (the
    eviction undone by its own backlog, analyzed with none of d0's camera, heights and pitches),
    and where no drone was idle they were refused ``too_many_drones``, with no record."""
    monkeypatch.setattr(analyzer_service, "MAX_DRONES", 2)
    clock = _Clock()

    async def main() -> tuple[Analyzer, dict[str, object], list[Progress]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("analyzer"), Progress)
            settings = AnalyzerSettings(scale="default", share=False, backend="eager", threads=1, drone_idle_s=IDLE_S)
            analyzer = Analyzer(settings, clock=clock)
            entered, go = _hold(analyzer, "_infer")  # on the model's thread
            queued = _counted(analyzer, "frames.received", 3)
            async with running(analyzer, peer_cfg(endpoint, first=False, instance="analyzer")) as ctx:
                try:
                    assert await client.wait_alive(["analyzer"], timeout=60.0) == set()
                    analyzer._on_telemetry(ctx, _camera("d0"))
                    client.put(KEYS.frame("d0"), _frame("d0", 0), Qos.DATA)
                    assert await asyncio.to_thread(entered.wait, 30.0)  # d0's frame 0 is in the model
                    for seq in (1, 2):
                        client.put(KEYS.frame("d0"), _frame("d0", seq), Qos.DATA)
                    await asyncio.wait_for(queued.wait(), 30.0)  # frames 1 and 2 wait in the intake
                    clock.now = 30.0
                    analyzer._on_telemetry(ctx, _camera("d1"))
                    clock.now = 60.0
                    analyzer._on_telemetry(ctx, _camera("d2"))  # d0 quiet for 60 s: its place goes to d2
                    clock.now = 95.0  # d1 quiet for 65 s: d0's backlog taking its place back would take d1's
                finally:
                    go.set()
                ps = await progress.until(lambda ps: {p.seq for p in ps if p.drone == "d0"} >= {0, 1, 2}, 60.0)
                facts = {"drones": _kept(analyzer), "view": "d0" in analyzer.views,
                         "published": "d0" in _drones_published(ctx.bus)}  # fmt: skip
            return analyzer, facts, ps
        finally:
            await client.close()

    analyzer, facts, ps = asyncio.run(main())
    assert sorted((p.drone, p.seq, p.stamp_ns, p.status) for p in ps) == [
        ("d0", 0, T0, "ok"), ("d0", 1, T0 + STEP, "evicted"), ("d0", 2, T0 + 2 * STEP, "evicted")]  # fmt: skip
    assert facts == {"drones": ["d1", "d2"], "view": False, "published": False}, facts
    c = analyzer.counters
    assert c.get("frames.dropped.evicted") == 2 and c.get("frames.processed") == 1
    assert c.get("drones.evicted") == 1 and c.get("frames.dropped.too_many_drones") == 0


# -- a drone held (the instance owns it, and waits for a view naming it) and evicted: what it held
# of it is told ``evicted``, as nobody else tells it
ME, GHOST = "me", "ghost"  # GHOST: a live instance's token, and no view (``share = false``, another release)
HELD = next(f"h{i}" for i in range(100) if owner(f"h{i}", [ME, GHOST]) == ME)


async def _holding(client: Bus, service: str, cleared: bool = False) -> None:
    """Until ``service``'s instance ME says (``@stats``) it sees GHOST live, and is ``cleared`` or not."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + 30.0
    share: dict[str, Any] = {}
    while share.get("live_instances") != sorted([ME, GHOST]) or share.get("cleared") != cleared:
        assert loop.time() < deadline, share
        replies = await client.get(KEYS.stats(service, ME), timeout=5.0)
        share = next((msgpack.unpackb(p)["share"] for _, p in replies), {})


def _streams_of(service: Analyzer | Projector, drone: str) -> list[str]:
    share = service.share
    streams = (*share.drone_of_stream, *share.recent, *share.done, *share.mine_done, *share.parked, *share.taken)
    return [s for s in streams if s.partition("/")[0] == drone]


def test_an_analyzer_tells_the_frames_it_held_of_a_drone_it_evicts(
    endpoint: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Room for 2 drones. The analyzer ME shares the drones with GHOST, live and publishing no view,
    so it holds the frames of HELD, a drone it owns, parked until a view names it. HELD (a camera,
    frames 0 and 1 held) and x1 (at 30 s) take both places; at 60 s x2 takes HELD's place: each
    frame held gets its record ``evicted`` (nobody else tells them; a lossless replay waits for
    them), and such a record of another instance takes no place (at 95 s: not x1's, quiet for 65 s).
    Until 2026-12-24 they went with a counter only (``frames.parked_dropped.evicted``)."""
    monkeypatch.setattr(analyzer_service, "MAX_DRONES", 2)
    clock = _Clock()

    async def main() -> tuple[Analyzer, dict[str, object], list[Progress]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            client.declare_token(KEYS.alive("analyzer", GHOST))
            progress = Collector(client, KEYS.progress_of_stage("analyzer"), Progress)
            settings = AnalyzerSettings(scale="default", backend="eager", threads=1, drone_idle_s=IDLE_S)
            analyzer = Analyzer(settings, clock=clock)
            held = _counted(analyzer, "frames.held", 2)
            async with running(analyzer, peer_cfg(endpoint, first=False, instance=ME)) as ctx:
                assert await client.wait_alive(["analyzer"], timeout=60.0, count=2) == set()
                await _holding(client, "analyzer")
                analyzer._on_telemetry(ctx, _camera(HELD))
                for seq in (0, 1):
                    client.put(KEYS.frame(HELD), _frame(HELD, seq), Qos.DATA)
                await asyncio.wait_for(held.wait(), 60.0)
                clock.now = 30.0
                analyzer._on_telemetry(ctx, _camera("x1"))
                clock.now = 60.0
                analyzer._on_telemetry(ctx, _camera("x2"))  # HELD quiet for 60 s: its place goes to x2
                ps = await progress.until(lambda ps: {p.seq for p in ps if p.drone == HELD} >= {0, 1})
                gone = {"drones": _kept(analyzer, (HELD, "x1", "x2")), "streams": _streams_of(analyzer, HELD),
                        "parked": analyzer.share.parked_bytes,
                        "published": HELD in _drones_published(ctx.bus)}  # fmt: skip
                clock.now = 95.0  # x1 quiet for 65 s: a record taking HELD's place back would take x1's
                echo = dataclasses.replace(ps[0], instance=GHOST)
                analyzer._on_progress(Delivery(KEYS.progress(HELD, "analyzer"), encode(echo), 0))
                facts = {"gone": gone, "echoed": _kept(analyzer, (HELD, "x1", "x2"))}
            return analyzer, facts, ps
        finally:
            await client.close()

    analyzer, facts, ps = asyncio.run(main())
    assert sorted((p.drone, p.seq, p.stamp_ns, p.status, p.instance) for p in ps) == [
        (HELD, 0, T0, "evicted", ME), (HELD, 1, T0 + STEP, "evicted", ME)]  # fmt: skip
    assert facts == {"gone": {"drones": ["x1", "x2"], "streams": [], "parked": 0, "published": False},
                     "echoed": ["x1", "x2"]}, facts  # fmt: skip
    c = analyzer.counters
    assert c.get("frames.dropped.evicted") == 2 and c.get("frames.parked_dropped.evicted") == 0
    assert c.get("frames.processed") == 0 and c.get("drones.evicted") == 1


def test_a_projector_tells_the_heatmaps_it_held_of_a_drone_it_evicts(
    endpoint: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Room for 2 drones. The projector ME shares the drones with GHOST, live and publishing no view,
    so it holds the heatmaps of HELD, a drone it owns, parked until a view names it. HELD
    (telemetry, heatmaps 0 and 1 held) and x1 (at 30 s) take both places; at 60 s x2 takes HELD's
    place: each heatmap held gets its record ``evicted``, of its label, as those waiting for
    telemetry do. Until 2026-12-24 they went with a counter only (``heatmaps.parked_dropped.evicted``)."""
    monkeypatch.setattr(projector_service, "MAX_DRONES", 2)
    clock = _Clock()

    async def main() -> tuple[Projector, dict[str, object], list[Progress]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            client.declare_token(KEYS.alive("projector", GHOST))
            progress = Collector(client, KEYS.progress_of_stage("projector"), Progress)
            projector = Projector(ProjectorSettings(wait_s=30.0, drone_idle_s=IDLE_S), clock=clock)
            async with running(projector, peer_cfg(endpoint, first=False, instance=ME)) as ctx:
                assert await client.wait_alive(["projector"], timeout=30.0, count=2) == set()
                await _holding(client, "projector")
                projector._on_telemetry(ctx, _camera(HELD))
                for t in (T0, T0 + STEP, T0 + 2 * STEP):
                    projector._on_telemetry(ctx, _gps(HELD, t))
                    projector._on_telemetry(ctx, _gimbal(HELD, t))
                held = [projector._on_heatmap(ctx, _heat(HELD, seq)) for seq in (0, 1)]
                clock.now = 30.0
                projector._on_telemetry(ctx, _camera("x1"))
                clock.now = 60.0
                projector._on_telemetry(ctx, _camera("x2"))  # HELD quiet for 60 s: its place goes to x2
                ps = await progress.until(lambda ps: {p.seq for p in ps if p.drone == HELD} >= {0, 1})
                facts = {"held": held, "drones": _kept(projector, (HELD, "x1", "x2")),
                         "streams": _streams_of(projector, HELD), "parked": projector.share.parked_bytes}  # fmt: skip
            return projector, facts, ps
        finally:
            await client.close()

    projector, facts, ps = asyncio.run(main())
    assert sorted((p.drone, p.label, p.seq, p.stamp_ns, p.status, p.instance) for p in ps) == [
        (HELD, "crowd", 0, T0, "evicted", ME), (HELD, "crowd", 1, T0 + STEP, "evicted", ME)]  # fmt: skip
    assert facts == {"held": [None, None], "drones": ["x1", "x2"], "streams": [], "parked": 0}, facts
    c = projector.counters
    assert c.get("heatmaps.held") == 2 and c.get("heatmaps.dropped.evicted") == 2
    assert c.get("heatmaps.parked_dropped.evicted") == 0 and c.get("regions.published") == 0


def test_a_sharing_analyzer_evicting_drones_tells_the_queued_frames_it_takes_not_anothers(
    endpoint: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Room for 2 drones. The analyzer ME shares the drones with GHOST (a token, and a view naming
    ME: ME takes HELD, GHOST takes OTHER). HELD's frame 0 is in the model (held by the test) while
    HELD's frames 1 and 2 and OTHER's 0 and 1 wait in the intake; at 60 s x1 and x2 take both
    places: HELD's queued frames get their records ``evicted`` from ME, OTHER's none (GHOST's to
    tell: parked, counted). Until 2026-12-24 the queued frames were taken after the eviction and
    refused (no drone idle), with no record."""
    monkeypatch.setattr(analyzer_service, "MAX_DRONES", 2)
    clock = _Clock()
    other = next(f"o{i}" for i in range(100) if owner(f"o{i}", [ME, GHOST]) == GHOST)

    async def main() -> tuple[Analyzer, dict[str, object], list[Progress]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            client.declare_token(KEYS.alive("analyzer", GHOST))
            view = ShareView(stamp_ns=1, instance=GHOST, live=(GHOST, ME))
            client.put(KEYS.share("analyzer", GHOST), view, Qos.CONTROL, history=1)
            progress = Collector(client, KEYS.progress_of_stage("analyzer"), Progress)
            settings = AnalyzerSettings(scale="default", backend="eager", threads=1, drone_idle_s=IDLE_S)
            analyzer = Analyzer(settings, clock=clock)
            entered, go = _hold(analyzer, "_infer")  # on the model's thread
            queued = _counted(analyzer, "frames.received", 5)
            async with running(analyzer, peer_cfg(endpoint, first=False, instance=ME)) as ctx:
                try:
                    assert await client.wait_alive(["analyzer"], timeout=60.0, count=2) == set()
                    await _holding(client, "analyzer", cleared=True)
                    for d in (other, HELD):
                        analyzer._on_telemetry(ctx, _camera(d))
                    client.put(KEYS.frame(HELD), _frame(HELD, 0), Qos.DATA)
                    assert await asyncio.to_thread(entered.wait, 30.0)  # HELD's frame 0 is in the model
                    for seq in (1, 2):
                        client.put(KEYS.frame(HELD), _frame(HELD, seq), Qos.DATA)
                        client.put(KEYS.frame(other), _frame(other, seq - 1), Qos.DATA)
                    await asyncio.wait_for(queued.wait(), 30.0)  # four frames wait in the intake
                    clock.now = 60.0
                    for d in ("x1", "x2"):  # OTHER (admitted at 0 s) goes, then HELD (its frame 0 taken at 0 s)
                        analyzer._on_telemetry(ctx, _camera(d))
                    evicted = _kept(analyzer, (HELD, other, "x1", "x2"))
                finally:
                    go.set()
                ps = await progress.until(lambda ps: {p.seq for p in ps if p.drone == HELD} >= {0, 1, 2}, 60.0)
                facts = {"evicted": evicted, "streams": _streams_of(analyzer, HELD) + _streams_of(analyzer, other),
                         "parked": analyzer.share.parked_bytes}  # fmt: skip
            return analyzer, facts, ps
        finally:
            await client.close()

    analyzer, facts, ps = asyncio.run(main())
    assert sorted((p.drone, p.seq, p.status, p.instance) for p in ps) == [
        (HELD, 0, "ok", ME), (HELD, 1, "evicted", ME), (HELD, 2, "evicted", ME)]  # fmt: skip
    assert facts == {"evicted": ["x1", "x2"], "streams": [], "parked": 0}, facts
    c = analyzer.counters
    assert c.get("frames.dropped.evicted") == 2 and c.get("frames.parked_dropped.evicted") == 2
    assert c.get("frames.processed") == 1 and c.get("drones.evicted") == 2
    assert c.get("frames.dropped.too_many_drones") == 0
