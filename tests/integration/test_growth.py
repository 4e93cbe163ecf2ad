"""What a long run must not accumulate, on real Zenoh peers: the services' queues stay within their
bounds however many messages come (sizes asserted, not times)."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from common.bus import Bus
from common.keys import Keys
from common.messages import CameraInfo, Gimbal, Gps, Heatmap, Progress
from services.projector.service import Projector
from services.projector.settings import ProjectorSettings

from .conftest import peer_cfg
from .helpers import TIMEOUT_S, Collector, running

KEYS = Keys()
T0 = 1_000_000_000
STEP = 100_000_000  # 0.1 s between heatmaps and between telemetry samples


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
