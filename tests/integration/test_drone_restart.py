"""A drone whose source restarts mid-flight (`semmap run ingest` or its video source rebooted)
numbers its frames from 0 again, its stamps going on; every frame of both numberings reaches the
map, once, across a handover between two sharing instances after the restart. Real Zenoh peers on
127.0.0.1, every service in this test's event loop. Until 2026-12-24 the share compared seqs alone:
the heir took the new numbering's frames up to the first numbering's last seq for done elsewhere
(or left them parked) and they never reached the mapper."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from contextlib import AsyncExitStack
from pathlib import Path

import cv2
import msgpack
import numpy as np

from common.bus import Bus, Qos
from common.keys import Keys
from common.messages import CameraInfo, Frame, Gimbal, Gps, Heatmap, Progress
from services.analyzer.assign import owner
from services.analyzer.service import Analyzer
from services.analyzer.settings import AnalyzerSettings
from services.mapper.service import Mapper
from services.mapper.settings import MapperSettings
from services.projector.service import Projector
from services.projector.settings import ProjectorSettings

from .conftest import peer_cfg
from .helpers import Collector, running

KEYS = Keys()
T0 = 1_000_000_000
STEP = 100_000_000  # frames and telemetry every 0.1 s
RESTART = 20  # the second numbering starts 2 s after the first one's seq 0
CAM = CameraInfo(drone="d1", stamp_ns=0, width=640, height=480, focal_mm=4.0, sensor_w_mm=6.4, sensor_h_mm=4.8)


def _stamp(seq: int, numbering: int) -> int:
    return T0 + (seq + numbering * RESTART) * STEP


def _telemetry(client: Bus, start: int, end: int) -> None:
    """A nadir camera 100 m up over flat ground, samples every half step from ``start`` to before ``end``."""
    for t in range(start, end, STEP // 2):
        client.put(KEYS.gps("d1"), Gps(drone="d1", stamp_ns=t, lat=40.0, lon=22.0, alt=150.0, alt_ref="ellipsoid",
                                       rel_alt=100.0))  # fmt: skip
        client.put(KEYS.gimbal("d1"), Gimbal(drone="d1", stamp_ns=t, yaw=0.0, pitch=-90.0, roll=0.0))


def _mapped(want: set[tuple[int, int]]) -> Callable[[list[Progress]], bool]:
    """Until the mapper has acknowledged every (seq, stamp) of ``want``."""
    return lambda got: want <= {(p.seq, p.stamp_ns) for p in got if p.ok}


def _every(frames: list[tuple[int, int]]) -> Callable[[list[Progress]], bool]:
    """Until a record of each (seq, stamp) of ``frames`` has come."""
    return lambda got: set(frames) <= {(p.seq, p.stamp_ns) for p in got}


async def _views_settled(client: Bus, service: str, names: list[str]) -> None:
    """Until each instance's ``@stats`` says it sees all of ``names`` and may work."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + 30.0
    for name in names:
        while True:
            assert loop.time() < deadline, f"{name} did not settle"
            replies = await client.get(KEYS.stats(service, name), timeout=5.0)
            share = next((msgpack.unpackb(p)["share"] for _, p in replies), {})
            if share.get("live_instances") == sorted(names) and share.get("cleared"):
                break


def _mapper(out: Path) -> Mapper:
    return Mapper(MapperSettings(out=str(out), publish_interval_s=0.05, write_interval_s=0.05, fsync=False))


def test_a_restarted_drones_frames_reach_the_map_across_an_analyzer_handover(endpoint: str, tmp_path: Path) -> None:
    names = ["an0", "an1"]
    victim = owner("d1", names)
    heir = next(n for n in names if n != victim)
    ok, buf = cv2.imencode(".jpg", np.random.default_rng(0).integers(0, 255, (192, 256, 3), dtype=np.uint8))
    assert ok
    jpeg = buf.tobytes()
    first = [(s, _stamp(s, 0)) for s in range(4)]
    second = [(s, _stamp(s, 1)) for s in range(6)]  # seq 0.. again after the restart

    def analyzer() -> Analyzer:
        return Analyzer(AnalyzerSettings(scale="default", lossless=True, backend="eager", threads=1))

    def send(client: Bus, frames: list[tuple[int, int]]) -> None:
        for seq, stamp in frames:
            f = Frame(drone="d1", seq=seq, stamp_ns=stamp, width=256, height=192, encoding="jpeg", data=jpeg)
            client.put(KEYS.frame("d1"), f, Qos.DATA)

    async def main() -> tuple[list[Progress], list[Progress]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            mapped = Collector(client, KEYS.progress_of_stage("mapper"), Progress)
            analyzed = Collector(client, KEYS.progress_of_stage("analyzer"), Progress)
            async with AsyncExitStack() as stack:
                await stack.enter_async_context(running(_mapper(tmp_path), peer_cfg(endpoint, first=False)))
                await stack.enter_async_context(running(Projector(ProjectorSettings(lossless=True, wait_s=30.0)),
                                                        peer_cfg(endpoint, first=False)))  # fmt: skip
                await stack.enter_async_context(running(analyzer(), peer_cfg(endpoint, first=False, instance=heir)))
                async with running(analyzer(), peer_cfg(endpoint, first=False, instance=victim)):
                    assert await client.wait_alive(["analyzer"], timeout=60.0, count=2) == set()
                    assert await client.wait_alive(["projector", "mapper"], timeout=60.0) == set()
                    await _views_settled(client, "analyzer", names)
                    client.put(KEYS.camera_info("d1"), CAM)
                    _telemetry(client, T0 - STEP, _stamp(8, 1))
                    send(client, first)
                    await mapped.until(_mapped(set(first)), timeout=60.0)
                    send(client, second[:2])  # the drone restarted: the victim maps its new seqs 0 and 1
                    await mapped.until(_mapped(set(first + second[:2])), timeout=60.0)
                send(client, second[2:])  # the victim has gone: its heir takes the new numbering on
                got = await mapped.until(_mapped(set(first + second)), timeout=30.0)
                return got, await analyzed.until(_every(first + second))
        finally:
            await client.close()

    got, analyzed = asyncio.run(main())
    by = {(p.seq, p.stamp_ns): p.instance for p in analyzed}
    assert len(analyzed) == len(by) == 10, analyzed  # each frame analyzed once
    assert [by[f] for f in first + second] == [victim] * 6 + [heir] * 4, by
    assert len([p for p in got if p.ok]) == 10, got  # and mapped once


def test_a_restarted_drones_heatmaps_left_waiting_by_a_stopping_projector_reach_the_map(
    endpoint: str, tmp_path: Path
) -> None:
    names = ["pa", "pb"]
    victim = owner("d1", names)
    heir = next(n for n in names if n != victim)
    data = bytes(20) + b"\xff" * 4 + bytes(24)  # a small crowd in the middle of an 8 x 6 map
    first = [(s, _stamp(s, 0)) for s in range(6)]
    second = [(s, _stamp(s, 1)) for s in range(6)]

    def heat(seq: int, stamp: int) -> Heatmap:
        return Heatmap(drone="d1", seq=seq, stamp_ns=stamp, label="crowd", frame_w=640, frame_h=480, map_w=8, map_h=6,
                       data=data, stride_x=80.0, stride_y=80.0, offset_x=39.5, offset_y=39.5)  # fmt: skip

    def projector() -> Projector:
        return Projector(ProjectorSettings(lossless=True, wait_s=60.0))

    async def main() -> tuple[list[Progress], list[Progress]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            mapped = Collector(client, KEYS.progress_of_stage("mapper"), Progress)
            placed = Collector(client, KEYS.progress_of_stage("projector"), Progress)
            async with AsyncExitStack() as stack:
                await stack.enter_async_context(running(_mapper(tmp_path), peer_cfg(endpoint, first=False)))
                await stack.enter_async_context(running(projector(), peer_cfg(endpoint, first=False, instance=heir)))
                async with running(projector(), peer_cfg(endpoint, first=False, instance=victim)):
                    assert await client.wait_alive(["projector"], timeout=30.0, count=2) == set()
                    assert await client.wait_alive(["mapper"], timeout=30.0) == set()
                    await _views_settled(client, "projector", names)
                    client.put(KEYS.camera_info("d1"), CAM)
                    # telemetry up to after the new seq 2: its seqs 3-5 wait at the victim for theirs
                    _telemetry(client, T0, _stamp(3, 1))
                    for seq, stamp in first + second:
                        client.put(KEYS.heatmap("d1", "crowd"), heat(seq, stamp))
                    await mapped.until(_mapped(set(first + second[:3])), timeout=30.0)
                _telemetry(client, _stamp(3, 1), _stamp(8, 1))  # the victim has gone
                got = await mapped.until(_mapped(set(first + second)), timeout=30.0)
                return got, await placed.until(_every(first + second))
        finally:
            await client.close()

    got, placed = asyncio.run(main())
    by = {(p.seq, p.stamp_ns): (p.instance, p.status) for p in placed}
    assert len(placed) == len(by) == 12, placed  # each heatmap placed once: the victim reported nothing it left
    assert [by[f] for f in first + second] == [(victim, "ok")] * 9 + [(heir, "ok")] * 3, by
    assert len([p for p in got if p.ok]) == 12, got
