"""A stage takes no second copy of an input it holds: the lossless replay sends an input again
when a service's token comes up (every unfinished frame), so a copy can reach an instance that
still holds the first one (a projector's heatmap waiting for telemetry, an analyzer's frame in its
batch with the copy queued behind it). The copy is dropped, counted ``<name>.copies``; the first
copy's record answers the replay. Until 2026-12-24 the copy was taken too: placed or analyzed
twice, two final records of one input (the replay's ``duplicates``). Real Zenoh peers on
127.0.0.1, one lossless service in this test's event loop."""

from __future__ import annotations

import asyncio
import collections

from common.bus import Bus
from common.keys import Keys
from common.messages import CameraInfo, Frame, Progress
from services.analyzer.service import Analyzer
from services.analyzer.settings import AnalyzerSettings
from services.projector.service import Projector
from services.projector.settings import ProjectorSettings

from .conftest import peer_cfg
from .helpers import Collector, held_in_first_batch, running
from .test_bad_input import _jpeg
from .test_projector_handover import STEP, T0, _gimbal, _gps, _heat
from .test_refused import _counted

KEYS = Keys()


def test_a_projector_takes_no_copy_of_a_heatmap_waiting_for_telemetry(endpoint: str) -> None:
    """Heatmaps 0-2 wait for telemetry; their copies come (as the replay sends them again when a
    token comes up), then heatmap 3, then the telemetry: 0-3 are placed once each."""
    cam = CameraInfo(drone="d1", stamp_ns=0, width=640, height=480, focal_mm=4.0, sensor_w_mm=6.4, sensor_h_mm=4.8)
    projector = Projector(ProjectorSettings(lossless=True, wait_s=60.0))

    async def main() -> list[Progress]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("projector"), Progress)
            async with running(projector, peer_cfg(endpoint, first=False, instance="pa")):
                assert await client.wait_alive(["projector"], timeout=30.0, count=1) == set()
                client.put(KEYS.camera_info("d1"), cam)
                client.put(KEYS.gps("d1"), _gps(T0 - STEP))  # telemetry before them only: they wait
                client.put(KEYS.gimbal("d1"), _gimbal(T0 - STEP))
                taken = _counted(projector, "heatmaps.accepted", 3)
                for s in range(3):
                    client.put(KEYS.heatmap("d1", "crowd"), _heat(s))
                await asyncio.wait_for(taken.wait(), 10.0)
                # the copies, then 3: once 3 is taken (one stream, in order), so were the copies
                fourth = _counted(projector, "heatmaps.accepted", 4)
                for s in (0, 1, 2, 3):
                    client.put(KEYS.heatmap("d1", "crowd"), _heat(s))
                await asyncio.wait_for(fourth.wait(), 10.0)
                for t in range(T0, T0 + 6 * STEP, STEP // 2):
                    client.put(KEYS.gps("d1"), _gps(t))
                    client.put(KEYS.gimbal("d1"), _gimbal(t))
                # one worker, in order: a second record of 0-2 comes before 3's
                return await progress.until(lambda ps: any(p.seq == 3 and p.final for p in ps), timeout=30.0)
        finally:
            await client.close()

    got = asyncio.run(main())
    assert collections.Counter(p.seq for p in got if p.final) == {0: 1, 1: 1, 2: 1, 3: 1}, got
    assert all(p.ok for p in got), got
    assert projector.counters.get("regions.published") == 4
    assert projector.counters.get("heatmaps.copies") == 3


def _frame(seq: int) -> Frame:
    return Frame(drone="d1", seq=seq, stamp_ns=T0 + seq * STEP, width=256, height=192, encoding="jpeg",
                 data=_jpeg())  # fmt: skip


def test_an_analyzer_takes_no_copy_of_a_frame_it_holds_in_a_batch(endpoint: str) -> None:
    """Frame 0 is in the analyzer's batch (held there by a hook) when its copy comes, then frame 1:
    once the batch goes on, 0 is analyzed once and 1 once."""
    analyzer = Analyzer(AnalyzerSettings(scale="default", lossless=True, backend="eager", threads=1))
    begun, go = held_in_first_batch(analyzer)

    async def main() -> list[Progress]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("analyzer"), Progress)
            async with running(analyzer, peer_cfg(endpoint, first=False, instance="an0")):
                assert await client.wait_alive(["analyzer"], timeout=60.0, count=1) == set()
                client.put(KEYS.frame("d1"), _frame(0))
                await asyncio.wait_for(begun.wait(), 30.0)
                queued = _counted(analyzer, "frames.received", 3)
                client.put(KEYS.frame("d1"), _frame(0))  # the copy, queued behind the batch
                client.put(KEYS.frame("d1"), _frame(1))
                await asyncio.wait_for(queued.wait(), 10.0)
                go.set()
                # in order: a second record of 0 comes before 1's
                return await progress.until(lambda ps: any(p.seq == 1 for p in ps), timeout=60.0)
        finally:
            await client.close()

    got = asyncio.run(main())
    assert collections.Counter(p.seq for p in got) == {0: 1, 1: 1}, got
    assert all(p.ok for p in got), got
    assert analyzer.counters.get("frames.processed") == 2
    assert analyzer.counters.get("frames.copies") == 1
