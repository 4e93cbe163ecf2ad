"""A lossless projector holds back only the drone whose heatmaps wait for its telemetry (at
MAX_WAITING of them): the other drones' heatmaps are placed meanwhile, on real Zenoh peers. Until
2026-12-24 the heat loop took nothing more until one of that drone's left (``wait_s``): one drone's
telemetry stalled every drone."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from common.bus import Bus, Delivery
from common.keys import Keys
from common.messages import CameraInfo, Gimbal, Gps, Heatmap, Progress, encode
from common.runtime import Context
from services.projector import service
from services.projector.service import Projector
from services.projector.settings import ProjectorSettings

from .conftest import peer_cfg
from .helpers import Collector, running

KEYS = Keys()
T0 = 1_000_000_000
STEP = 100_000_000
WAITING = 4  # MAX_WAITING here
HELD = WAITING + 6  # heatmaps of the drone whose telemetry lags: WAITING taken, the others held
OTHER = 5  # heatmaps of the drone whose telemetry is there


def _heatmap(drone: str, seq: int) -> Heatmap:
    prob = np.zeros((6, 8), np.uint8)
    prob[2:4, 3:5] = 255
    return Heatmap(drone=drone, seq=seq, stamp_ns=T0 + seq * STEP, label="crowd", frame_w=640, frame_h=480, map_w=8,
                   map_h=6, data=prob.tobytes(), stride_x=80.0, stride_y=80.0, offset_x=39.5,
                   offset_y=39.5)  # fmt: skip


def _telemetry(client: Bus, drone: str, stamps: range) -> None:
    for t in stamps:
        client.put(KEYS.gps(drone), Gps(drone=drone, stamp_ns=t, lat=40.0, lon=22.0, alt=150.0, alt_ref="ellipsoid",
                                        rel_alt=100.0))  # fmt: skip
        client.put(KEYS.gimbal(drone), Gimbal(drone=drone, stamp_ns=t, yaw=0.0, pitch=-90.0, roll=0.0))


async def _hold_a_then_place_b(client: Bus, projector: Projector, progress: Collector[Progress]) -> dict[str, object]:
    """Drone a's telemetry stops before its HELD heatmaps, b's covers its OTHER ones, sent once a
    has WAITING waiting: b's are placed while a's wait. What the projector holds then."""
    a_full = asyncio.Event()
    take = projector._on_heatmap

    def taking(ctx: Context, item: Delivery) -> str | None:
        drone = take(ctx, item)
        if len(projector.pending["a"]) >= WAITING:
            a_full.set()
        return drone

    projector._on_heatmap = taking  # type: ignore[method-assign]
    for d in ("a", "b"):
        client.put(KEYS.camera_info(d), CameraInfo(drone=d, stamp_ns=0, width=640, height=480, focal_mm=4.0,
                                                   sensor_w_mm=6.4, sensor_h_mm=4.8))  # fmt: skip
    _telemetry(client, "a", range(T0 - STEP, T0, STEP))  # before a's heatmaps only: they wait
    for s in range(HELD):
        client.put(KEYS.heatmap("a", "crowd"), _heatmap("a", s))
    await asyncio.wait_for(a_full.wait(), 10.0)
    _telemetry(client, "b", range(T0 - STEP, T0 + (OTHER + 1) * STEP, STEP))
    for s in range(OTHER):
        client.put(KEYS.heatmap("b", "crowd"), _heatmap("b", s))
    got = await progress.until(lambda ps: len([p for p in ps if p.drone == "b"]) >= OTHER)
    return {"b": sorted((p.seq, p.status) for p in got if p.drone == "b"),
            "a_reported": [p for p in got if p.drone == "a"], "a_waiting": len(projector.pending["a"]),
            "a_held": projector.heat is not None and projector.heat.holding("a")}  # fmt: skip


def _settings() -> ProjectorSettings:
    return ProjectorSettings(share=False, wait_s=30.0, lossless=True)  # longer than any wait here


def test_a_drone_waiting_for_telemetry_holds_back_only_its_own_heatmaps(
    endpoint: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """b's heatmaps are placed while a's WAITING wait and the rest of a's stay in the intake; once
    a's telemetry comes every one of a's is placed, none lost."""
    monkeypatch.setattr(service, "MAX_WAITING", WAITING)

    async def main() -> tuple[dict[str, object], list[Progress], dict[str, int]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("projector"), Progress)
            projector = Projector(_settings())
            async with running(projector, peer_cfg(endpoint, first=False, instance="projector")):
                assert await client.wait_alive(["projector"], timeout=30.0) == set()
                seen = await _hold_a_then_place_b(client, projector, progress)
                _telemetry(client, "a", range(T0, T0 + (HELD + 1) * STEP, STEP))
                got = await progress.until(lambda ps: len([p for p in ps if p.drone == "a"]) >= HELD)
                c = projector.counters
                counters = {k: c.get(k) for k in ("heatmaps.accepted", "heatmaps.dropped.lost")}
            return seen, [p for p in got if p.drone == "a"], counters
        finally:
            await client.close()

    seen, a_progress, counters = asyncio.run(main())
    assert seen == {"b": [(s, "ok") for s in range(OTHER)], "a_reported": [], "a_waiting": WAITING, "a_held": True}
    assert [(p.seq, p.status) for p in a_progress] == [(s, "ok") for s in range(HELD)]  # in order
    assert counters == {"heatmaps.accepted": HELD + OTHER, "heatmaps.dropped.lost": 0}, counters


def test_a_projector_stopping_drops_and_reports_the_held_drones_heatmaps(
    endpoint: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Stopped while a is held, the projector drops every heatmap of a, those waiting and those held in
    the intake, each counted ``stopping`` with its Progress record (no telemetry comes any more), at
    once rather than after wait_s."""
    monkeypatch.setattr(service, "MAX_WAITING", WAITING)

    async def main() -> tuple[dict[str, object], list[Progress], int]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("projector"), Progress)
            projector = Projector(_settings())
            async with running(projector, peer_cfg(endpoint, first=False, instance="projector")):
                assert await client.wait_alive(["projector"], timeout=30.0) == set()
                seen = await _hold_a_then_place_b(client, projector, progress)
            got = await progress.until(lambda ps: len([p for p in ps if p.drone == "a"]) >= HELD)
            return seen, [p for p in got if p.drone == "a"], projector.counters.get("heatmaps.dropped.stopping")
        finally:
            await client.close()

    seen, a_progress, stopping = asyncio.run(main())
    assert seen["a_waiting"] == WAITING and seen["a_held"] is True
    assert [(p.seq, p.status) for p in a_progress] == [(s, "stopping") for s in range(HELD)]
    assert stopping == HELD


def test_a_held_drone_evicted_for_idleness_leaves_no_heatmap_held_in_the_intake(
    endpoint: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Room for 2 drones. a is held (WAITING waiting, the rest in the intake), b is served; b sends
    again at 50 s; at 70 s c comes and a, quiet for 70 s, gives its place (drone_idle_s 60): its
    waiting heatmaps and those still queued are dropped ``evicted``, each with its record, and the
    hold goes with it. Before, the queued ones stayed held until the projector stopped; then (the
    same day) the hold was released and the intake handed them over, each refused
    ``too_many_drones`` (the limit was b's and c's) without a record a lossless replay waits for."""
    monkeypatch.setattr(service, "MAX_WAITING", WAITING)
    monkeypatch.setattr(service, "MAX_DRONES", 2)
    now = [0.0]

    async def main() -> tuple[dict[str, object], list[Progress], dict[str, object]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("projector"), Progress)
            settings = ProjectorSettings(share=False, wait_s=30.0, lossless=True, drone_idle_s=60.0)
            projector = Projector(settings, clock=lambda: now[0])
            async with running(projector, peer_cfg(endpoint, first=False, instance="projector")) as ctx:
                assert await client.wait_alive(["projector"], timeout=30.0) == set()
                seen = await _hold_a_then_place_b(client, projector, progress)
                now[0] = 50.0
                projector._on_telemetry(ctx, Delivery(KEYS.gps("b"), encode(Gps(
                    drone="b", stamp_ns=T0 + (OTHER + 2) * STEP, lat=40.0, lon=22.0, alt=150.0, alt_ref="ellipsoid",
                    rel_alt=100.0)), 0))  # fmt: skip
                now[0] = 70.0
                projector._on_telemetry(ctx, Delivery(KEYS.camera_info("c"), encode(CameraInfo(
                    drone="c", stamp_ns=0, width=640, height=480, focal_mm=4.0, sensor_w_mm=6.4,
                    sensor_h_mm=4.8)), 0))  # fmt: skip
                evicted = await progress.until(lambda ps: len([p for p in ps if p.drone == "a"]) >= HELD)
                c = projector.counters
                after = {"kept": sorted(d for d in ("a", "b", "c") if d in projector.drones),
                         "held": projector.heat is not None and projector.heat.holding("a"),
                         "queued": len(projector.heat) if projector.heat is not None else -1,
                         "too_many": c.get("heatmaps.dropped.too_many_drones"),
                         "evicted": c.get("heatmaps.dropped.evicted")}  # fmt: skip
            return seen, [p for p in evicted if p.drone == "a"], after
        finally:
            await client.close()

    seen, a_progress, after = asyncio.run(main())
    assert seen["a_waiting"] == WAITING and seen["a_held"] is True
    assert sorted((p.seq, p.status) for p in a_progress) == [(s, "evicted") for s in range(HELD)]
    assert after == {"kept": ["b", "c"], "held": False, "queued": 0, "too_many": 0, "evicted": HELD}, after
