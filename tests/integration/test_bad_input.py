"""Bad input never takes a service down: the analyzer and the projector on real Zenoh peers get
garbage interleaved with good traffic; every good message is processed, every bad one is counted
by its reason and dropped, and the counters answer on ``@stats``."""

from __future__ import annotations

import asyncio
import subprocess
import sys

import cv2
import msgpack
import numpy as np
import pytest

from common.bus import Bus, Qos
from common.keys import Keys
from common.messages import CameraInfo, Frame, Gimbal, Gps, Heatmap, Progress, Regions, encode
from common.runtime import Context
from services.analyzer.service import Analyzer
from services.analyzer.settings import AnalyzerSettings
from services.projector.service import Projector
from services.projector.settings import ProjectorSettings

from .conftest import peer_cfg
from .helpers import Collector, running

KEYS = Keys()


def _jpeg(w: int = 256, h: int = 192) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.random.default_rng(1).integers(0, 255, (h, w, 3), dtype=np.uint8))
    assert ok
    return buf.tobytes()


async def _stats(bus: Bus, service: str) -> dict[str, int]:
    replies = await bus.get(KEYS.stats(service, service), timeout=10.0)
    assert len(replies) == 1
    counters: dict[str, int] = msgpack.unpackb(replies[0][1], raw=False)["counters"]
    return counters


def test_the_analyzer_drops_bad_frames_by_reason_and_processes_every_good_one(endpoint: str) -> None:
    good = [Frame(drone="d1", seq=s, stamp_ns=1000 + s, width=256, height=192, encoding="jpeg", data=_jpeg())
            for s in (0, 2, 4, 6)]  # fmt: skip
    raw = msgpack.packb
    not_jpeg = Frame(drone="d1", seq=1, stamp_ns=1, width=256, height=192, encoding="jpeg", data=b"\xff\xd8 no")
    wrong_size = Frame(drone="d1", seq=3, stamp_ns=1, width=100, height=192, encoding="jpeg", data=_jpeg())
    huge = {"v": 1, "kind": "frame", "drone": "d1", "seq": 5, "stamp_ns": 1, "width": 1 << 20, "height": 2,
            "encoding": "jpeg", "data": b"x"}  # fmt: skip
    bad: list[tuple[str, bytes]] = [
        (KEYS.frame("d1"), b"\x00garbage"),  # not msgpack
        (KEYS.frame("d1"), encode(not_jpeg)),  # does not decode
        (KEYS.frame("d1"), encode(wrong_size)),  # the size does not match the image
        (KEYS.frame("d2"), encode(good[0])),  # the key says d2, the frame d1
        (KEYS.frame("d1"), raw({"v": 7, "kind": "frame"})),  # unknown version
        (KEYS.frame("d1"), raw(huge)),  # a width beyond the limit
    ]

    async def main() -> tuple[list[Progress], dict[str, int]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("analyzer"), Progress)
            heat = Collector(client, KEYS.all_heatmaps, Heatmap)
            analyzer = Analyzer(AnalyzerSettings(scale="default", lossless=True, share=False, backend="eager"))
            async with running(analyzer, peer_cfg(endpoint, first=False, instance="analyzer")) as ctx:
                assert isinstance(ctx, Context)
                assert await client.wait_alive(["analyzer"], timeout=60.0) == set()
                for i, g in enumerate(good):
                    client.put(KEYS.frame("d1"), g, Qos.DATA)
                    key, payload = bad[i % len(bad)]
                    client.put_bytes(key, payload)
                for key, payload in bad[len(good) :]:
                    client.put_bytes(key, payload)
                client.put(KEYS.frame("d1"), Frame(drone="d1", seq=8, stamp_ns=9, width=256, height=192,
                                                   encoding="jpeg", data=_jpeg()), Qos.DATA)  # fmt: skip
                await heat.until(lambda hs: {h.seq for h in hs} >= {0, 2, 4, 6, 8}, timeout=60.0)
                got = await progress.until(lambda ps: len(ps) >= 8, timeout=30.0)
                counters = await _stats(client, "analyzer")
            return got, counters
        finally:
            await client.close()

    got, counters = asyncio.run(main())
    status = {(p.drone, p.seq): p.status for p in got}
    assert {k: v for k, v in status.items() if v == "ok"} == {("d1", s): "ok" for s in (0, 2, 4, 6, 8)}
    assert status[("d1", 1)] == "image" and status[("d1", 3)] == "size" and status[("d2", 0)] == "drone_mismatch"
    for reason in ("not_msgpack", "image", "size", "drone_mismatch", "version", "range"):
        assert counters.get(f"frames.dropped.{reason}", 0) >= 1, (reason, counters)
    assert counters["frames.processed"] == 5


# a flight for the projector: flat ground (no terrain: the first fix's height minus its rel_alt),
# a nadir camera 100 m up, heatmaps with one block of crowd
CAM = CameraInfo(drone="d1", stamp_ns=0, width=640, height=480, focal_mm=4.0, sensor_w_mm=6.4, sensor_h_mm=4.8)
T0 = 1_000_000_000


def gps(t: int) -> Gps:
    return Gps(drone="d1", stamp_ns=t, lat=40.0, lon=22.0, alt=150.0, alt_ref="ellipsoid", rel_alt=100.0)


def gimbal(t: int) -> Gimbal:
    return Gimbal(drone="d1", stamp_ns=t, yaw=0.0, pitch=-90.0, roll=0.0)


def heat(seq: int, **kw: object) -> Heatmap:
    prob = np.zeros((6, 8), np.uint8)
    prob[2:4, 3:5] = 255
    base: dict[str, object] = dict(drone="d1", seq=seq, stamp_ns=T0 + seq * 100_000_000, label="crowd",
                                   frame_w=640, frame_h=480, map_w=8, map_h=6, data=prob.tobytes(), stride_x=80.0,
                                   stride_y=80.0, offset_x=39.5, offset_y=39.5)  # fmt: skip
    base.update(kw)
    return Heatmap(**base)  # type: ignore[arg-type]


def _telemetry(client: Bus) -> None:
    for t in range(0, 1_500_000_000, 100_000_000):
        client.put(KEYS.gps("d1"), gps(T0 + t))
        client.put(KEYS.gimbal("d1"), gimbal(T0 + t))


def test_the_projector_drops_bad_heatmaps_and_telemetry_and_places_every_good_one(endpoint: str) -> None:
    cam, t0 = CAM, T0

    async def main() -> tuple[list[Progress], list[Regions], dict[str, int]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("projector"), Progress)
            regions = Collector(client, KEYS.all_regions, Regions)
            projector = Projector(ProjectorSettings(lossless=True, share=False, wait_s=5.0))
            async with running(projector, peer_cfg(endpoint, first=False, instance="projector")):
                assert await client.wait_alive(["projector"], timeout=30.0) == set()
                client.put(KEYS.camera_info("d1"), cam)
                client.put_bytes(KEYS.gps("d1"), b"\x93garbage")
                north = {"v": 1, "kind": "gps", "drone": "d1", "stamp_ns": 5, "lat": 95.0, "lon": 0.0, "alt": 0.0,
                         "alt_ref": "amsl"}  # fmt: skip
                client.put_bytes(KEYS.gps("d1"), msgpack.packb(north))
                client.put(KEYS.gimbal("d2"), gimbal(t0))  # key and message disagree
                _telemetry(client)
                for s in range(6):
                    client.put(KEYS.heatmap("d1", "crowd"), heat(s))
                    if s == 2:
                        client.put_bytes(KEYS.heatmap("d1", "crowd"), encode(heat(9))[:-7])  # truncated
                        client.put(KEYS.heatmap("d1", "other"), heat(10))  # the key says another label
                        client.put_bytes(
                            KEYS.heatmap("d1", "crowd"),
                            msgpack.packb({**msgpack.unpackb(encode(heat(11))), "map_w": 9}),
                        )  # fmt: skip  size mismatch
                prog = await progress.until(lambda ps: {p.seq for p in ps} >= set(range(6)), timeout=60.0)
                assert all(p.ok for p in prog), [(p.seq, p.status) for p in prog]
                got = await regions.until(lambda rs: {r.seq for r in rs} >= set(range(6)))
                counters = await _stats(client, "projector")
            return prog, got, counters
        finally:
            await client.close()

    prog, got, counters = asyncio.run(main())
    assert all(p.ok for p in prog) and sorted(p.seq for p in prog) == list(range(6))
    assert all(len(r.polygons) == 1 for r in got)
    for reason in (
        "heatmaps.dropped.not_msgpack",
        "heatmaps.dropped.label_mismatch",
        "heatmaps.dropped.size",
        "telemetry.dropped.not_msgpack",
        "telemetry.dropped.range",
        "telemetry.dropped.drone_mismatch",
    ):
        assert counters.get(reason, 0) == 1, (reason, counters)  # fmt: skip


def test_a_flat_ground_the_settings_cannot_make_stops_the_projector_at_start(endpoint: str) -> None:
    """Without terrain the flat ground's grid is made at start, before the projector is alive: settings
    that cannot make it (here 2e8 x 2e8 columns) end the start with both settings named, instead of
    a projector that looks alive and drops every heatmap as ``no_ground``."""
    out = subprocess.run([sys.executable, "-m", "services.cli", "run", "projector", "--listen", endpoint,
                          "--flat-extent-m", "1e6", "--flat-resolution-m", "0.01"],
                         capture_output=True, text=True, timeout=60, check=False)  # fmt: skip
    assert out.returncode == 2, out.stderr
    assert "projector.flat_extent_m 1000000.0 with projector.flat_resolution_m 0.01" in out.stderr, out.stderr
    assert "warm in" not in out.stderr  # it never declared itself warm


def test_a_heatmap_the_projector_cannot_publish_is_dropped_and_the_next_ones_are_placed(
    endpoint: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Regions over the message's vertex limit (here a limit of 4, so every block's polygon is over
    it) raised out of the geometry worker: the task ended unseen, the heat loop then waited for room
    for good and the projector placed nothing more, nor stopped. Now each such heatmap is dropped,
    counted and reported, and the service goes on."""
    monkeypatch.setattr("common.messages.MAX_VERTICES", 4)

    async def main() -> tuple[list[Progress], dict[str, int]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("projector"), Progress)
            projector = Projector(ProjectorSettings(lossless=True, share=False, wait_s=5.0))
            async with running(projector, peer_cfg(endpoint, first=False, instance="projector")):
                assert await client.wait_alive(["projector"], timeout=30.0) == set()
                client.put(KEYS.camera_info("d1"), CAM)
                _telemetry(client)
                for s in range(6):
                    client.put(KEYS.heatmap("d1", "crowd"), heat(s))
                prog = await progress.until(lambda ps: {p.seq for p in ps} >= set(range(6)), timeout=20.0)
                counters = await _stats(client, "projector")
            return prog, counters
        finally:
            await client.close()

    prog, counters = asyncio.run(main())
    assert sorted(p.seq for p in prog) == list(range(6)) and {p.status for p in prog} == {"error"}
    assert counters["heatmaps.dropped.error"] == 6


def test_a_loop_of_the_projector_that_ends_ends_the_service_with_its_error(
    endpoint: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An exception nobody caught in one of the projector's loops (here the telemetry's: a stand-in
    for a bug) ended that task unseen: the projector stayed alive, ready, and placed nothing. Now
    the service ends with the error, so its exit status and a supervisor see it."""

    async def main() -> None:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        projector = Projector(ProjectorSettings(share=False))
        bus = await Bus.open(peer_cfg(endpoint, first=False, instance="projector"))
        try:
            ctx = Context(bus=bus, service="projector", instance="projector", counters=projector.counters)
            await projector.warm_up()

            def boom(ctx: Context, item: object) -> None:
                raise RuntimeError("a bug in the telemetry's path")

            monkeypatch.setattr(projector, "_on_telemetry", boom)
            task = asyncio.create_task(projector.run(ctx))
            assert await client.wait_alive(["projector"], timeout=30.0) == set()
            client.put(KEYS.gps("d1"), gps(T0))
            with pytest.raises(RuntimeError, match="a loop of the service ended") as err:
                await asyncio.wait_for(task, 20.0)
            assert "a bug in the telemetry's path" in str(err.value)
        finally:
            await bus.close()
            await client.close()

    asyncio.run(main())
