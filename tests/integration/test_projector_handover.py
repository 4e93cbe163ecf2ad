"""Two projectors share a drone; the one that holds it stops while heatmaps wait for telemetry;
the other places them once the telemetry comes; also when a malformed heatmap after them was told
dropped by the holder before it stopped. Real Zenoh peers on 127.0.0.1, both services in this
test's event loop."""

from __future__ import annotations

import asyncio
import dataclasses

import msgpack

from common.bus import Bus
from common.keys import Keys
from common.messages import CameraInfo, Gimbal, Gps, Heatmap, Progress
from services.analyzer.assign import owner
from services.projector.service import Projector
from services.projector.settings import ProjectorSettings

from .conftest import peer_cfg
from .helpers import Collector, running

KEYS = Keys()
T0 = 1_000_000_000
STEP = 100_000_000  # heatmaps and telemetry every 0.1 s


def _gps(t: int) -> Gps:
    return Gps(drone="d1", stamp_ns=t, lat=40.0, lon=22.0, alt=150.0, alt_ref="ellipsoid", rel_alt=100.0)


def _gimbal(t: int) -> Gimbal:
    return Gimbal(drone="d1", stamp_ns=t, yaw=0.0, pitch=-90.0, roll=0.0)


def _heat(seq: int) -> Heatmap:
    data = bytes(20) + b"\xff" * 4 + bytes(24)  # a small crowd in the middle of an 8 x 6 map
    return Heatmap(drone="d1", seq=seq, stamp_ns=T0 + seq * STEP, label="crowd", frame_w=640, frame_h=480, map_w=8,
                   map_h=6, data=data, stride_x=80.0, stride_y=80.0, offset_x=39.5, offset_y=39.5)  # fmt: skip


async def _views_settled(client: Bus, names: list[str]) -> None:
    """Until each projector's ``@stats`` says it sees both and may work."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + 30.0
    for name in names:
        while True:
            assert loop.time() < deadline, f"{name} did not settle"
            replies = await client.get(KEYS.stats("projector", name), timeout=5.0)
            share = next((msgpack.unpackb(p)["share"] for _, p in replies), {})
            if share.get("live_instances") == sorted(names) and share.get("cleared"):
                break


def _handover(endpoint: str, malformed: Heatmap | None = None) -> tuple[str, str, list[Progress]]:
    """Two lossless projectors share d1; its owner places heatmaps 0-2, then stops with 3-5 waiting
    for the sample after them (and, given ``malformed``, once it told that heatmap after them
    dropped); then the telemetry comes. The owner's name, the heir's, and every record until 0-5
    are placed."""
    names = ["pa", "pb"]
    victim = owner("d1", names)
    assert victim is not None
    heir = next(n for n in names if n != victim)
    cam = CameraInfo(drone="d1", stamp_ns=0, width=640, height=480, focal_mm=4.0, sensor_w_mm=6.4, sensor_h_mm=4.8)

    def settings() -> ProjectorSettings:
        return ProjectorSettings(lossless=True, wait_s=60.0)

    async def main() -> list[Progress]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("projector"), Progress)
            async with running(Projector(settings()), peer_cfg(endpoint, first=False, instance=heir)):
                async with running(Projector(settings()), peer_cfg(endpoint, first=False, instance=victim)):
                    assert await client.wait_alive(["projector"], timeout=30.0, count=2) == set()
                    await _views_settled(client, names)
                    client.put(KEYS.camera_info("d1"), cam)
                    for t in range(T0, T0 + 3 * STEP, STEP // 2):  # samples up to 0.25 s: heatmaps 0-2 placed
                        client.put(KEYS.gps("d1"), _gps(t))
                        client.put(KEYS.gimbal("d1"), _gimbal(t))
                    for s in range(6):
                        client.put(KEYS.heatmap("d1", "crowd"), _heat(s))
                    await progress.until(lambda ps: {p.seq for p in ps} >= {0, 1, 2}, timeout=30.0)
                    if malformed is not None:  # told by the holder as it takes it, 3-5 still waiting
                        client.put(KEYS.heatmap("d1", "crowd"), malformed)
                        await progress.until(lambda ps: any(p.seq == malformed.seq for p in ps), timeout=30.0)
                # the holder stopped with heatmaps 3-5 waiting for the sample after them
                for t in range(T0 + 3 * STEP, T0 + 8 * STEP, STEP // 2):
                    client.put(KEYS.gps("d1"), _gps(t))
                    client.put(KEYS.gimbal("d1"), _gimbal(t))
                return await progress.until(lambda ps: {p.seq for p in ps if p.ok} >= set(range(6)), timeout=30.0)
        finally:
            await client.close()

    return victim, heir, asyncio.run(main())


def test_a_stopping_projector_leaves_the_heatmaps_it_could_not_place_to_the_other(endpoint: str) -> None:
    victim, heir, got = _handover(endpoint)
    by = {(p.seq, p.instance): p.status for p in got}
    assert all(by.get((s, victim)) == "ok" for s in (0, 1, 2)), by
    assert all(by.get((s, heir)) == "ok" for s in (3, 4, 5)), by
    assert len(got) == 6, by  # each once: the holder reported nothing for what it left


def test_a_malformed_heatmap_told_before_the_ones_waiting_ahead_of_it_does_not_make_the_heir_skip_them(
    endpoint: str,
) -> None:
    """Heatmap 6 names another drone than its key: its holder tells it dropped the moment it takes
    it, while 3-5 wait for telemetry. That record is of an input finished out of its stream's order:
    the heir's handover floor is the newest ``ok`` record (2), not 6, so it places 3-5 from its
    buffer. Until 2026-12-24 the floor was 6: the heir dropped 3-5 as done elsewhere, none had a
    record, and a lossless replay waited ``idle_timeout_s`` for them and failed."""
    bad = dataclasses.replace(_heat(6), drone="d2")
    victim, heir, got = _handover(endpoint, bad)
    by = {(p.seq, p.instance): p.status for p in got}
    assert all(by.get((s, victim)) == "ok" for s in (0, 1, 2)), by
    assert by.get((6, victim)) == "drone_mismatch", by
    assert all(by.get((s, heir)) == "ok" for s in (3, 4, 5)), by
    assert len(got) == 7, by  # each once: the heir took 6 from its buffer as finished, told by nobody else
