"""A lossless stage whose full intake refuses an input tells its sender: a Progress record
``refused`` (seq, stamp, label) on its normal progress key, published from its event loop. And the
lossless replay sends a frame the analyzer refused again once the analyzer has taken one since: the
flight ends with every frame finished. Real Zenoh peers on 127.0.0.1, the real services with a queue
of one input, their work held back (a hook waiting for an event the test sets) until their intake
has refused some. Until 2026-12-24 nobody told the replay: it waited ``idle_timeout_s`` for the
refused frames' records and failed, its hint naming ``*.dropped.lost``."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from common.bus import Bus, Delivery, Intake, Qos
from common.keys import Keys
from common.messages import REFUSED, ROOM, CameraInfo, Frame, Gimbal, Gps, Heatmap, Progress
from services.analyzer.service import Analyzer
from services.analyzer.settings import AnalyzerSettings
from services.mapper import service as mapper_service
from services.mapper.service import Mapper
from services.projector.service import Projector
from services.projector.settings import ProjectorSettings
from services.sources.replay import Replay
from services.sources.settings import ReplaySettings
from tests.integration.conftest import peer_cfg
from tests.integration.helpers import TIMEOUT_S, Collector, running, small_flight
from tests.integration.test_mapper import CROWD_D1, VIEW_D1
from tests.integration.test_mapper import T0 as T0_REGIONS
from tests.integration.test_mapper import _publish as publish_regions
from tests.integration.test_mapper import _regions as regions
from tests.integration.test_mapper import _settings as mapper_settings

KEYS = Keys()
T0 = 1_000_000_000
STEP = 100_000_000  # inputs and telemetry every 0.1 s
SENT = 5  # inputs sent at once to a stage: one in its work, one waiting for it, one queued (or fewer)
WINDOW = 6
FRAMES = 10
IDLE_S = 20.0  # what the replay waits for a record before it fails (without the notices: the refused frames)


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return small_flight(tmp_path_factory.mktemp("refused"), FRAMES)


def _counted(service: Any, name: str, count: int) -> asyncio.Event:
    """Set once ``service``'s counter ``name`` reaches ``count`` (the intakes count on the event loop)."""
    counted = asyncio.Event()
    inc, counters = service.counters.inc, service.counters

    def counting(counter: str, n: int = 1) -> None:
        inc(counter, n)
        if counter == name and counters.get(name) >= count:
            counted.set()

    counters.inc = counting
    return counted


class _HeldBack:
    """``service``'s ``method`` waits for :attr:`gate`, which the test opens; :attr:`counted` is set
    once its counter ``name`` reaches ``count``."""

    def __init__(self, service: Any, method: str, name: str, count: int) -> None:
        self.gate = asyncio.Event()
        self.counted = _counted(service, name, count)
        real = getattr(service, method)

        async def held(*args: Any) -> Any:
            await self.gate.wait()
            return await real(*args)

        setattr(service, method, held)

    async def until_counted(self) -> None:
        await asyncio.wait_for(self.counted.wait(), TIMEOUT_S)


def _told(lost: int, inputs: int) -> Callable[[list[Progress]], bool]:
    """Until ``lost`` refusal notices and a final record of each other input have come."""
    return lambda got: sum(not p.final for p in got) == lost and sum(p.final for p in got) == inputs - lost


def _check_told(records: list[Progress], sent: list[tuple[int, int]], counters: dict[str, int], stream: str,
                label: str) -> None:  # fmt: skip
    """Every refused input told once, with its seq, stamp and label, and only those; the others done."""
    refused = [p for p in records if p.status == REFUSED]
    done = [p for p in records if p.final]
    lost = counters[f"{stream}.dropped.lost"]
    assert lost >= 1 and len(refused) == lost == counters[f"{stream}.refusals.noticed"], (counters, records)
    assert f"{stream}.refusals.unnoticed" not in counters, counters
    assert sorted((p.seq, p.stamp_ns) for p in refused + done) == sent, records
    assert all(p.ok for p in done) and {p.label for p in records} == {label}, records
    assert all(p.drone == "d1" and p.done_ns >= p.arrive_ns > 0 for p in refused), refused


def test_a_full_lossless_analyzer_tells_of_each_frame_it_refuses(endpoint: str) -> None:
    ok, buf = cv2.imencode(".jpg", np.random.default_rng(0).integers(0, 255, (192, 256, 3), dtype=np.uint8))
    assert ok
    sent = [(s, T0 + s * STEP) for s in range(SENT)]

    async def main() -> tuple[list[Progress], dict[str, int]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            records = Collector(client, KEYS.progress_of_stage("analyzer"), Progress)
            analyzer = Analyzer(AnalyzerSettings(scale="default", lossless=True, share=False, backend="eager",
                                                 threads=1, queue=1))  # fmt: skip
            held = _HeldBack(analyzer, "_work", "frames.received", SENT)
            async with running(analyzer, peer_cfg(endpoint, first=False)):
                assert await client.wait_alive(["analyzer"], timeout=60.0) == set()
                for seq, stamp in sent:
                    frame = Frame(drone="d1", seq=seq, stamp_ns=stamp, width=256, height=192, encoding="jpeg",
                                  data=buf.tobytes())  # fmt: skip
                    client.put(KEYS.frame("d1"), frame, Qos.DATA)
                await held.until_counted()  # every frame in: taken, queued or refused
                held.gate.set()
                lost = analyzer.counters.get("frames.dropped.lost")
                await records.until(_told(lost, SENT))
                return records.messages, analyzer.counters.snapshot()
        finally:
            await client.close()

    records, counters = asyncio.run(main())
    _check_told(records, sent, counters, "frames", "")


def test_a_full_lossless_projector_tells_of_each_heatmap_it_refuses(endpoint: str) -> None:
    """The heatmaps come from the analyzer: the record is for the lossless replay, which sends the
    frame again (the analyzer computes its heatmaps again)."""
    cam = CameraInfo(drone="d1", stamp_ns=0, width=640, height=480, focal_mm=4.0, sensor_w_mm=6.4, sensor_h_mm=4.8)
    data = bytes(20) + b"\xff" * 4 + bytes(24)  # a small crowd in the middle of an 8 x 6 map
    sent = [(s, T0 + s * STEP) for s in range(SENT)]
    telemetry = range(T0 - STEP, T0 + (SENT + 1) * STEP, STEP // 2)

    async def main() -> tuple[list[Progress], dict[str, int]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            records = Collector(client, KEYS.progress_of_stage("projector"), Progress)
            projector = Projector(ProjectorSettings(lossless=True, wait_s=60.0, queue=1))
            # its camera and every sample applied before the first heatmap comes: each is placed at once
            placed = _HeldBack(projector, "_handle", "heatmaps.received", SENT)
            applied = asyncio.Event()
            on_telemetry, seen = projector._on_telemetry, []

            def apply(*args: Any) -> None:
                on_telemetry(*args)
                seen.append(1)
                if len(seen) == 1 + 2 * len(telemetry):
                    applied.set()

            projector._on_telemetry = apply  # type: ignore[method-assign]
            async with running(projector, peer_cfg(endpoint, first=False)):
                assert await client.wait_alive(["projector"], timeout=60.0) == set()
                client.put(KEYS.camera_info("d1"), cam)
                for t in telemetry:
                    client.put(KEYS.gps("d1"), Gps(drone="d1", stamp_ns=t, lat=40.0, lon=22.0, alt=150.0,
                                                   alt_ref="ellipsoid", rel_alt=100.0))  # fmt: skip
                    client.put(KEYS.gimbal("d1"), Gimbal(drone="d1", stamp_ns=t, yaw=0.0, pitch=-90.0, roll=0.0))
                await asyncio.wait_for(applied.wait(), TIMEOUT_S)
                for seq, stamp in sent:
                    hm = Heatmap(drone="d1", seq=seq, stamp_ns=stamp, label="crowd", frame_w=640, frame_h=480,
                                 map_w=8, map_h=6, data=data, stride_x=80.0, stride_y=80.0, offset_x=39.5,
                                 offset_y=39.5)  # fmt: skip
                    client.put(KEYS.heatmap("d1", "crowd"), hm)
                await placed.until_counted()  # every heatmap in: placed, queued or refused
                placed.gate.set()
                lost = projector.counters.get("heatmaps.dropped.lost")
                await records.until(_told(lost, SENT))
                return records.messages, projector.counters.snapshot()
        finally:
            await client.close()

    records, counters = asyncio.run(main())
    _check_told(records, sent, counters, "heatmaps", "crowd")


def _held_mapper(
    endpoint: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, sent: list[Any],
    until: Callable[[Mapper], Callable[[list[Progress]], bool]],
) -> tuple[list[Progress], dict[str, int]]:  # fmt: skip
    """A mapper with a queue of one whose intake gives nothing until every region of ``sent`` is in
    (queued or refused), then opens: its Progress records once ``until(mapper)`` holds of them, and
    its counters."""
    gate = asyncio.Event()

    class Held(Intake):
        """The mapper's intake, from which nothing is taken until the test opens the gate."""

        async def get(self) -> Delivery | None:
            await gate.wait()
            return await super().get()

    monkeypatch.setattr(mapper_service, "Intake", Held)

    async def main() -> tuple[list[Progress], dict[str, int]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            records = Collector(client, KEYS.progress_of_stage("mapper"), Progress)
            mapper = Mapper(mapper_settings(tmp_path, queue=1))
            counted = _counted(mapper, "regions.received", len(sent))
            async with running(mapper, peer_cfg(endpoint, first=False)):
                assert await client.wait_alive(["mapper"], timeout=60.0) == set()
                await publish_regions(client, sent)
                await asyncio.wait_for(counted.wait(), TIMEOUT_S)  # every region in: queued or refused
                gate.set()
                await records.until(until(mapper))
                return records.messages, mapper.counters.snapshot()
        finally:
            await client.close()

    return asyncio.run(main())


def test_a_mapper_tells_of_each_region_its_full_intake_refuses(
    endpoint: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The regions come from the projector: the record is for the lossless replay, which sends the
    frame again (the mapper acknowledges the regions of its other labels as duplicates)."""
    sent = [(s, T0_REGIONS + s * STEP) for s in range(SENT)]
    published = [regions("d1", seq, [CROWD_D1], VIEW_D1) for seq, _ in sent]

    def until(mapper: Mapper) -> Callable[[list[Progress]], bool]:
        return _told(mapper.counters.get("regions.dropped.lost"), SENT)

    records, counters = _held_mapper(endpoint, tmp_path, monkeypatch, published, until)
    _check_told(records, sent, counters, "regions", "crowd")


def test_a_drone_a_full_mapper_refused_while_it_held_none_of_its_regions_is_given_room(
    endpoint: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The mapper's intake is one FIFO for every drone: with ``queue`` 1 and nothing taken, d0's
    first region fills it, d0's second and d1's region are refused. None of d1's queued, no record
    of d1 is to come: once the mapper takes d0's region it gives d1 room, a record ``room`` on d1's
    progress key with the refused region's seq and stamp. Until 2026-12-24 the refusal found d0's
    region queued in the one FIFO ("its" group) and the mapper gave no room notice: after its
    ``refused`` d1 got no record (three records came, none ``room``)."""
    sent = [regions("d0", 0, [CROWD_D1], VIEW_D1), regions("d0", 1, [CROWD_D1], VIEW_D1),
            regions("d1", 7, [CROWD_D1], VIEW_D1)]  # fmt: skip
    # d0's first done, d0's second and d1's refused, and d1 given room
    records, counters = _held_mapper(endpoint, tmp_path, monkeypatch, sent, lambda _: lambda got: len(got) == 4)
    told = sorted((p.drone, p.seq, p.status) for p in records)
    assert told == [("d0", 0, "ok"), ("d0", 1, REFUSED), ("d1", 7, REFUSED), ("d1", 7, ROOM)], records
    room = next(p for p in records if p.status == ROOM)
    assert room.stamp_ns == sent[2].stamp_ns and room.label == "crowd" and room.stage == "mapper", room
    assert counters["regions.dropped.lost"] == 2 and counters["regions.refusals.room"] == 1, counters


def test_frames_a_full_lossless_analyzer_refused_are_sent_again_until_every_frame_is_done(
    flight: Path, endpoint: str
) -> None:
    async def scenario() -> tuple[bool, int, dict[str, int], dict[str, int], list[Progress]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            records = Collector(client, KEYS.progress_of_stage("analyzer"), Progress)
            analyzer = Analyzer(AnalyzerSettings(scale="default", lossless=True, share=False, backend="eager",
                                                 threads=1, queue=1))  # fmt: skip
            # one frame in the work, one queued (or none): of the window's six, four or five are refused
            held = _HeldBack(analyzer, "_work", "frames.dropped.lost", WINDOW - 2)
            replay = Replay(ReplaySettings(bundle=str(flight), lossless=True, encoding="jpeg", window=WINDOW,
                                           wait_for=("analyzer",), complete_at="analyzer",
                                           idle_timeout_s=IDLE_S))  # fmt: skip
            async with running(analyzer, peer_cfg(endpoint, first=False, instance="analyzer")) as actx:
                assert await client.wait_alive(["analyzer"], timeout=60.0) == set()
                async with running(replay, peer_cfg(endpoint, first=False, instance="replay")) as rctx:
                    await held.until_counted()
                    held.gate.set()
                    done = await replay.tracker.wait(lambda: len(replay.tracker.done) == FRAMES, IDLE_S)
                    if done:  # the records of the last frames may still be on their way to the test
                        await records.until(lambda got: sum(p.final for p in got) >= FRAMES)
                return (done, rctx.exit_code, replay.counters.snapshot(), actx.counters.snapshot(),
                        records.messages)  # fmt: skip
        finally:
            await client.close()

    done, exit_code, counters, analyzer, records = asyncio.run(scenario())
    assert done and exit_code == 0, (counters, analyzer)
    refused = [p for p in records if p.status == REFUSED]
    assert counters["frames.published"] == FRAMES
    assert analyzer["frames.dropped.lost"] >= WINDOW - 2, analyzer
    # every refusal told and its frame sent again once: on the analyzer's next record, not on a timer
    assert len(refused) == analyzer["frames.dropped.lost"] == analyzer["frames.refusals.noticed"], analyzer
    assert counters["frames.resent"] == counters["frames.resent_refused"] == len(refused), (counters, refused)
    assert counters["progress.refused"] == len(refused), counters
    # each frame analyzed once: a refused copy was nowhere in the analyzer
    assert sorted(p.seq for p in records if p.final) == list(range(FRAMES)), records
    assert all(p.ok for p in records if p.final), records


def test_frames_whose_heatmaps_a_full_lossless_projector_refused_are_sent_again_and_analyzed_again(
    flight: Path, endpoint: str
) -> None:
    """The projector refuses heatmaps, not frames: the replay sends the frame again and the analyzer
    computes its heatmap again; every frame finishes at the projector."""

    async def scenario() -> tuple[bool, int, dict[str, int], dict[str, int], list[Progress]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            records = Collector(client, KEYS.progress_of_stage("projector"), Progress)
            analyzer = Analyzer(AnalyzerSettings(scale="default", lossless=True, share=False, backend="eager",
                                                 threads=1))  # fmt: skip
            projector = Projector(ProjectorSettings(lossless=True, share=False, wait_s=30.0, queue=1))
            # one heatmap in the geometry, one waiting for it, one queued: of the window's six, three refused
            held = _HeldBack(projector, "_handle", "heatmaps.dropped.lost", WINDOW - 3)
            replay = Replay(ReplaySettings(bundle=str(flight), lossless=True, encoding="jpeg", window=WINDOW,
                                           wait_for=("analyzer", "projector"), complete_at="projector",
                                           idle_timeout_s=IDLE_S))  # fmt: skip
            async with (
                running(analyzer, peer_cfg(endpoint, first=False, instance="analyzer")),
                running(projector, peer_cfg(endpoint, first=False, instance="projector")) as pctx,
            ):
                assert await client.wait_alive(["analyzer", "projector"], timeout=60.0) == set()
                async with running(replay, peer_cfg(endpoint, first=False, instance="replay")) as rctx:
                    await held.until_counted()
                    held.gate.set()
                    done = await replay.tracker.wait(lambda: len(replay.tracker.done) == FRAMES, IDLE_S)
                    if done:
                        await records.until(lambda got: sum(p.final for p in got) >= FRAMES)
                return (done, rctx.exit_code, replay.counters.snapshot(), pctx.counters.snapshot(),
                        records.messages)  # fmt: skip
        finally:
            await client.close()

    done, exit_code, counters, projector, records = asyncio.run(scenario())
    assert done and exit_code == 0, (counters, projector)
    refused = [p for p in records if p.status == REFUSED]
    assert len(refused) == projector["heatmaps.dropped.lost"] >= WINDOW - 3, projector
    assert counters["frames.resent"] == counters["frames.resent_refused"] == len(refused), (counters, refused)
    assert sorted(p.seq for p in records if p.final) == list(range(FRAMES)), records
    # each refused heatmap placed once its frame came again (the others as they came, or dropped)
    assert {p.seq for p in refused} <= {p.seq for p in records if p.ok}, records


def test_frames_another_analyzer_refused_while_their_owner_took_them_are_not_sent_again(
    flight: Path, endpoint: str
) -> None:
    """Two lossless analyzers share the drones: every instance gets every frame, and an1, its loop
    held on a frame of its own drone d0 (queue_bytes 1), refuses the frames of an0's drone d1 that
    an0 takes and analyzes. an1's notices are answered by an1's records (it has room again) or by a
    record of a later frame of d1 (the stage went on without it), not by an0's record of an earlier
    one: until 2026-12-24 each went again at an0's next record, and an0 analyzed it twice."""
    ok, buf = cv2.imencode(".jpg", np.random.default_rng(0).integers(0, 255, (192, 256, 3), dtype=np.uint8))
    assert ok

    async def scenario() -> tuple[bool, int, dict[str, int], dict[str, int], list[Progress]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            records = Collector(client, KEYS.progress_of("d1"), Progress)
            an0 = Analyzer(AnalyzerSettings(scale="default", lossless=True, backend="eager", threads=1))
            an1 = Analyzer(AnalyzerSettings(scale="default", lossless=True, backend="eager", threads=1,
                                            queue_bytes=1))  # fmt: skip
            entered, gate = asyncio.Event(), asyncio.Event()
            work = an1._work

            async def held(*args: Any) -> Any:
                entered.set()
                await gate.wait()
                return await work(*args)

            an1._work = held  # type: ignore[method-assign]
            replay = Replay(ReplaySettings(bundle=str(flight), drone="d1", lossless=True, encoding="jpeg",
                                           window=WINDOW, wait_for=("analyzer",), complete_at="analyzer",
                                           idle_timeout_s=IDLE_S))  # fmt: skip
            async with (
                running(an0, peer_cfg(endpoint, first=False, instance="an0")),
                running(an1, peer_cfg(endpoint, first=False, instance="an1")) as ctx1,
            ):
                assert await client.wait_alive(["analyzer"], timeout=60.0, count=2) == set()
                frame = Frame(drone="d0", seq=0, stamp_ns=T0, width=256, height=192, encoding="jpeg",
                              data=buf.tobytes())  # fmt: skip
                client.put(KEYS.frame("d0"), frame, Qos.DATA)  # an1's drone (rendezvous of an0, an1)
                await asyncio.wait_for(entered.wait(), TIMEOUT_S)
                try:
                    async with running(replay, peer_cfg(endpoint, first=False, instance="replay")) as rctx:
                        done = await replay.tracker.wait(lambda: len(replay.tracker.done) == FRAMES, IDLE_S)
                        if done:
                            await records.until(lambda got: len({p.seq for p in got if p.final}) >= FRAMES)
                finally:
                    gate.set()
                return (done, rctx.exit_code, replay.counters.snapshot(), ctx1.counters.snapshot(),
                        records.messages)  # fmt: skip
        finally:
            await client.close()

    done, exit_code, counters, an1, records = asyncio.run(scenario())
    assert done and exit_code == 0, (counters, an1)
    assert an1["frames.dropped.lost"] >= WINDOW - 1 and an1["frames.refusals.noticed"] >= WINDOW - 1, an1
    finals = [(p.seq, p.instance) for p in records if p.final]
    assert sorted(finals) == [(s, "an0") for s in range(FRAMES)], records  # each analyzed once, by an0
    assert "frames.resent" not in counters, counters


def test_a_drone_a_full_analyzer_refused_while_it_held_none_of_its_frames_is_given_room_and_finishes(
    flight: Path, endpoint: str
) -> None:
    """A stage refuses for its bytes too (``queue_bytes``, shared by every drone): an analyzer with
    ``queue_bytes`` 1, its work held on d0's first frame and d0's second queued (sent by the test one
    at a time, so that neither is refused), refuses d1's first frames (d1's lossless replay, window
    2), none of d1's queued, so no record of d1 is to come. Once it takes d0's second it gives d1
    room: a record ``room`` on d1's progress key, and d1's replay sends them again. Until 2026-12-24
    d1's replay waited ``idle_timeout_s`` and failed (exit 4), nothing resent. (Both drones replayed
    at once, the test's frames came in any order: the bridge could refuse d0's second, staged with
    its first, and then no drone was refused with none of its frames queued.)"""
    ok, buf = cv2.imencode(".jpg", np.random.default_rng(0).integers(0, 255, (192, 256, 3), dtype=np.uint8))
    assert ok

    async def scenario() -> tuple[bool, int, dict[str, int], dict[str, int], list[Progress]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            records = Collector(client, KEYS.progress_of_stage("analyzer"), Progress)
            analyzer = Analyzer(AnalyzerSettings(scale="default", lossless=True, share=False, backend="eager",
                                                 threads=1, queue_bytes=1))  # fmt: skip
            entered, gate = asyncio.Event(), asyncio.Event()
            received = _counted(analyzer, "frames.received", 2)
            refused = _counted(analyzer, "frames.dropped.lost", 2)
            work = analyzer._work

            async def held(*args: Any) -> Any:
                entered.set()
                await gate.wait()
                return await work(*args)

            analyzer._work = held  # type: ignore[method-assign]
            replay = Replay(ReplaySettings(bundle=str(flight), drone="d1", lossless=True, encoding="jpeg", window=2,
                                           wait_for=("analyzer",), complete_at="analyzer",
                                           idle_timeout_s=IDLE_S))  # fmt: skip
            done, exit_code = False, -1
            async with running(analyzer, peer_cfg(endpoint, first=False, instance="analyzer")) as actx:
                assert await client.wait_alive(["analyzer"], timeout=60.0) == set()
                try:
                    for seq, wait in ((0, entered), (1, received)):  # d0's first in the work, its second queued
                        frame = Frame(drone="d0", seq=seq, stamp_ns=T0 + seq * STEP, width=256, height=192,
                                      encoding="jpeg", data=buf.tobytes())  # fmt: skip
                        client.put(KEYS.frame("d0"), frame, Qos.DATA)
                        await asyncio.wait_for(wait.wait(), TIMEOUT_S)
                    assert analyzer.counters.get("frames.dropped.lost") == 0  # (d0's both taken)
                    async with running(replay, peer_cfg(endpoint, first=False, instance="r1")) as rctx:
                        await asyncio.wait_for(refused.wait(), TIMEOUT_S)  # d1's first two
                        gate.set()
                        done = await replay.tracker.wait(lambda: len(replay.tracker.done) == FRAMES, IDLE_S)
                        if done:
                            await records.until(lambda got: sum(p.final for p in got) >= 2 + FRAMES)
                    exit_code = rctx.exit_code
                finally:
                    gate.set()
                return done, exit_code, replay.counters.snapshot(), actx.counters.snapshot(), records.messages
        finally:
            await client.close()

    done, exit_code, replayed, analyzer, records = asyncio.run(scenario())
    assert done and exit_code == 0, (replayed, analyzer)
    refused = [p for p in records if p.status == REFUSED]
    rooms = [p for p in records if p.status == ROOM]
    assert {p.drone for p in refused} == {"d1"} and analyzer["frames.dropped.lost"] >= 2, records
    # d1 was given room (a record of its own, its first refused frame's seq and stamp) and sent again
    assert rooms and rooms[0].drone == "d1" and rooms[0].seq == 0, records
    assert len(rooms) == analyzer["frames.refusals.room"] == replayed["progress.room"], rooms
    assert replayed["frames.resent_refused"] == len(refused) >= 2 and replayed["progress.refused"] >= 2, replayed
    # each frame analyzed once: a refused copy was nowhere in the analyzer
    finals = sorted((p.drone, p.seq) for p in records if p.final)
    assert finals == [("d0", 0), ("d0", 1)] + [("d1", s) for s in range(FRAMES)], records
