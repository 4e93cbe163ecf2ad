"""Bad input never takes a service down: the analyzer and the projector on real Zenoh peers get
garbage interleaved with good traffic; every good message is processed, every bad one is counted
by its reason and dropped, and the counters answer on ``@stats``. A bad input of a drone the stage
keeps, whose seq and stamp its first bytes give, is told (a Progress record with its reason), so a
lossless replay finishes it as dropped instead of waiting for it."""

from __future__ import annotations

import asyncio
import contextlib
import subprocess
import sys
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import cv2
import msgpack
import numpy as np
import pytest

from common.bus import Bus, Qos
from common.keys import Keys
from common.messages import CameraInfo, Frame, Gimbal, Gps, Heatmap, Message, Progress, Regions, encode
from common.runtime import Context
from services.analyzer.service import Analyzer
from services.analyzer.settings import AnalyzerSettings
from services.projector.service import Projector
from services.projector.settings import ProjectorSettings
from services.sources.replay import Replay
from services.sources.settings import ReplaySettings

from .conftest import peer_cfg
from .helpers import Collector, running, small_flight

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
                # d2 kept (its camera first), so that its key's mismatched frame is told
                client.put(KEYS.camera_info("d2"), CameraInfo(drone="d2", stamp_ns=0, width=256, height=192,
                                                              focal_mm=4.0, sensor_w_mm=6.4,
                                                              sensor_h_mm=4.8))  # fmt: skip
                for i, g in enumerate(good):
                    client.put(KEYS.frame("d1"), g, Qos.DATA)
                    key, payload = bad[i % len(bad)]
                    client.put_bytes(key, payload)
                for key, payload in bad[len(good) :]:
                    client.put_bytes(key, payload)
                client.put(KEYS.frame("d1"), Frame(drone="d1", seq=8, stamp_ns=9, width=256, height=192,
                                                   encoding="jpeg", data=_jpeg()), Qos.DATA)  # fmt: skip
                await heat.until(lambda hs: {h.seq for h in hs} >= {0, 2, 4, 6, 8}, timeout=60.0)
                got = await progress.until(lambda ps: len(ps) >= 9, timeout=30.0)
                counters = await _stats(client, "analyzer")
            return got, counters
        finally:
            await client.close()

    got, counters = asyncio.run(main())
    status = {(p.drone, p.seq): p.status for p in got}
    assert {k: v for k, v in status.items() if v == "ok"} == {("d1", s): "ok" for s in (0, 2, 4, 6, 8)}
    assert status[("d1", 1)] == "image" and status[("d1", 3)] == "size" and status[("d2", 0)] == "drone_mismatch"
    assert status[("d1", 5)] == "range" and len(got) == 9, got  # (garbage and the unknown version: no seq to tell)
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
                got = await regions.until(lambda rs: {r.seq for r in rs} >= set(range(6)))
                counters = await _stats(client, "projector")
            return prog, got, counters
        finally:
            await client.close()

    prog, got, counters = asyncio.run(main())
    assert all(p.ok for p in prog if p.seq < 6) and sorted(p.seq for p in prog if p.seq < 6) == list(range(6))
    # the bad ones on d1/crowd whose seq their first bytes give are told (before seq 3's: in order);
    # heatmap 10's key names a label the projector keeps nothing of: no record
    assert sorted((p.seq, p.status) for p in prog if p.seq >= 6) == [(9, "not_msgpack"), (11, "size")], prog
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


# -- a bad input a lossless sender waits for is told, where its drone is kept and its seq readable ----
def _broken(msg: Frame | Heatmap, **change: object) -> bytes:
    """``msg``'s wire map with the fields of ``change`` set (``None``: removed), in place: its
    ``seq`` and ``stamp_ns`` still in its first bytes, as the encoder writes them."""
    wire = msgpack.unpackb(encode(msg))
    for name, value in change.items():
        if value is None:
            del wire[name]
        else:
            wire[name] = value
    return bytes(msgpack.packb(wire))


def _frame(drone: str, seq: int) -> Frame:
    return Frame(drone=drone, seq=seq, stamp_ns=T0 + seq * 100_000_000, width=256, height=192, encoding="jpeg",
                 data=_jpeg())  # fmt: skip


def test_a_frame_that_does_not_decode_is_told_dropped_for_a_drone_the_analyzer_keeps(endpoint: str) -> None:
    """Frames of d1 (kept: its frame 0 came first) with a field broken, their seq and stamp first,
    each get d1's Progress record with the reason, seq and stamp (a lossless source counts them as
    dropped); garbage and one whose seq is behind its data (not in its first bytes) are counted
    only; a broken frame of a drone the analyzer keeps nothing of (d9) gets no record and takes no
    place. Until 2026-12-24 none had a record: a lossless replay waited ``idle_timeout_s`` for it."""
    from tests.integration.test_refused import _counted

    behind = msgpack.packb({"v": 7, "kind": "frame", "data": bytes(300), "drone": "d1", "seq": 4,
                            "stamp_ns": T0})  # fmt: skip

    async def main() -> tuple[list[Progress], dict[str, int], bool]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("analyzer"), Progress)
            analyzer = Analyzer(AnalyzerSettings(scale="default", lossless=True, share=False, backend="eager"))
            d9_dropped = _counted(analyzer, "frames.dropped.range", 1)
            async with running(analyzer, peer_cfg(endpoint, first=False, instance="analyzer")):
                assert await client.wait_alive(["analyzer"], timeout=60.0) == set()
                client.put_bytes(KEYS.frame("d9"), _broken(_frame("d9", 0), width=0))
                await asyncio.wait_for(d9_dropped.wait(), 30.0)
                d9_kept = "d9" in analyzer.drones
                client.put(KEYS.frame("d9"), _frame("d9", 1))  # after it: d9's records end with this one's
                client.put(KEYS.frame("d1"), _frame("d1", 0))
                client.put_bytes(KEYS.frame("d1"), _broken(_frame("d1", 1), width="wide"))
                client.put_bytes(KEYS.frame("d1"), _broken(_frame("d1", 2), data=None))
                client.put_bytes(KEYS.frame("d1"), b"\x00garbage")
                client.put_bytes(KEYS.frame("d1"), bytes(behind))
                client.put(KEYS.frame("d1"), _frame("d1", 5))
                # one intake FIFO per drone, one publisher per drone's records: all told before the last
                got = await progress.until(lambda ps: {("d1", 5), ("d9", 1)} <= {(p.drone, p.seq) for p in ps},
                                           timeout=60.0)  # fmt: skip
                return got, analyzer.counters.snapshot(), d9_kept
        finally:
            await client.close()

    got, counters, d9_kept = asyncio.run(main())
    told = sorted((p.drone, p.seq, p.stamp_ns, p.status) for p in got)
    stamp = _frame("d1", 0).stamp_ns
    assert told == [("d1", 0, stamp, "ok"), ("d1", 1, stamp + 100_000_000, "type"),
                    ("d1", 2, stamp + 200_000_000, "missing"), ("d1", 5, stamp + 500_000_000, "ok"),
                    ("d9", 1, stamp + 100_000_000, "ok")], told  # fmt: skip
    assert all(p.stage == "analyzer" and p.labels == () for p in got if not p.ok), got
    assert not d9_kept  # its malformed frame took no place
    for reason in ("range", "type", "missing", "not_msgpack", "version"):
        assert counters.get(f"frames.dropped.{reason}") == 1, (reason, counters)
    assert counters["frames.processed"] == 3


def _sharing_analyzers(
    drone: str,
) -> tuple[dict[str, Analyzer], dict[str, list[tuple[str, int, str]]], str, str]:
    """Two lossless analyzers, ``an0`` and ``an1``, each ``_report`` noting ``(drone, seq, status)``
    of every record it makes; and which of them owns ``drone``, and which does not."""
    from services.analyzer.assign import owner

    names = ["an0", "an1"]
    mine = owner(drone, names)
    assert mine is not None
    analyzers = {n: Analyzer(AnalyzerSettings(scale="default", lossless=True, backend="eager", threads=1))
                 for n in names}  # fmt: skip
    reported: dict[str, list[tuple[str, int, str]]] = {n: [] for n in names}
    for n, an in analyzers.items():
        report = an._report

        def counting(ctx: Context, drone: str, seq: int, stamp_ns: int, status: str, *args: Any,
                     report: Any = report, n: str = n) -> None:  # fmt: skip
            reported[n].append((drone, seq, status))
            report(ctx, drone, seq, stamp_ns, status, *args)

        an._report = counting  # type: ignore[method-assign]
    return analyzers, reported, mine, next(n for n in names if n != mine)


@contextlib.asynccontextmanager
async def _sharing(endpoint: str, analyzers: dict[str, Analyzer]) -> AsyncIterator[tuple[Bus, Collector[Progress]]]:
    """The test's peer (the first) and its collector of the analyzers' Progress, with ``analyzers``
    running beside it, sharing the drones, each one's view naming all of them."""
    from tests.integration.test_drone_restart import _views_settled

    client = await Bus.open(peer_cfg(endpoint, first=True))
    try:
        progress = Collector(client, KEYS.progress_of_stage("analyzer"), Progress)
        async with contextlib.AsyncExitStack() as stack:
            for n, an in analyzers.items():
                await stack.enter_async_context(running(an, peer_cfg(endpoint, first=False, instance=n)))
            assert await client.wait_alive(["analyzer"], timeout=60.0, count=len(analyzers)) == set()
            await _views_settled(client, "analyzer", list(analyzers))
            yield client, progress
    finally:
        await client.close()


def test_a_frame_that_does_not_decode_is_told_once_by_the_analyzer_that_owns_its_drone(endpoint: str) -> None:
    """Two analyzers share the drones: both get every frame of d1 and keep d1, and only its owner
    tells of the broken one; the other parks it with d1's other frames (its owner's record finishes
    it there; at a handover the heir would take it, fail to decode it and tell it). Told by every
    instance, its seq and stamp, which any frame's bytes may claim, moved every instance's newest
    finished input of d1 past the frames its owner had yet to finish, which a handover then lost."""
    from tests.integration.test_refused import _counted

    analyzers, reported, mine, other = _sharing_analyzers("d1")
    parked = _counted(analyzers[other], "frames.not_mine", 2)

    async def main() -> list[Progress]:
        async with _sharing(endpoint, analyzers) as (client, progress):
            client.put(KEYS.frame("d1"), _frame("d1", 0))
            client.put_bytes(KEYS.frame("d1"), _broken(_frame("d1", 1), width="wide"))
            client.put(KEYS.frame("d1"), _frame("d1", 2))
            got = await progress.until(lambda ps: 2 in {p.seq for p in ps}, timeout=60.0)
            await asyncio.wait_for(parked.wait(), 30.0)  # the other's FIFO: the broken one before it
            return got

    got = asyncio.run(main())
    assert sorted((p.seq, p.status, p.instance) for p in got) == [(0, "ok", mine), (1, "type", mine),
                                                                  (2, "ok", mine)], got  # fmt: skip
    seqs = {n: [seq for _, seq, _ in told] for n, told in reported.items()}
    assert seqs == {mine: [0, 1, 2], other: []}, reported
    assert "d1" in analyzers[other].drones  # (it keeps d1: only the share kept it from telling)


def test_a_frame_naming_another_drone_is_told_once_by_the_owner_and_only_for_a_drone_kept(endpoint: str) -> None:
    """Two analyzers share the drones: both keep d1 (its frame 0 came first) and get its frame 1,
    whose payload names d7 (``drone_mismatch``): only d1's owner tells it, as a broken frame of a
    kept drone; the other parks it. One on d9's key (a drone neither keeps anything of) is counted
    only: no record, no place. Until 2026-12-24 the analyzer took its key's drone for it
    (``NameLimit.keeps``: a free place, or an idle drone's) and every sharing instance told it (two
    records of d1's frame 1, one of d9's frame 0 from each)."""
    from tests.integration.test_refused import _counted

    analyzers, reported, mine, other = _sharing_analyzers("d1")
    mismatched = {n: _counted(an, "frames.dropped.drone_mismatch", 2) for n, an in analyzers.items()}

    async def main() -> tuple[list[Progress], dict[str, list[str]]]:
        async with _sharing(endpoint, analyzers) as (client, progress):
            client.put(KEYS.frame("d1"), _frame("d1", 0))
            client.put(KEYS.frame("d9"), _frame("d7", 0))
            client.put(KEYS.frame("d1"), _frame("d7", 1))
            client.put(KEYS.frame("d1"), _frame("d1", 2))
            got = await progress.until(lambda ps: ("d1", 2) in {(p.drone, p.seq) for p in ps}, timeout=60.0)
            for n in analyzers:  # (each analyzer's report of a mismatch, if any, is made as it counts it)
                await asyncio.wait_for(mismatched[n].wait(), 30.0)
            kept = {n: [d for d in ("d1", "d7", "d9") if d in an.drones] for n, an in analyzers.items()}
            return got, kept

    got, kept = asyncio.run(main())
    stamp = _frame("d1", 0).stamp_ns
    assert sorted((p.drone, p.seq, p.stamp_ns, p.status, p.instance) for p in got) == [
        ("d1", 0, stamp, "ok", mine), ("d1", 1, stamp + 100_000_000, "drone_mismatch", mine),
        ("d1", 2, stamp + 200_000_000, "ok", mine)], got  # fmt: skip
    assert reported == {mine: [("d1", 0, "ok"), ("d1", 1, "drone_mismatch"), ("d1", 2, "ok")], other: []}, reported
    assert kept == {mine: ["d1"], other: ["d1"]}, kept  # d9's mismatched frame took no place


def test_a_broken_frame_told_ahead_of_its_batch_does_not_make_the_heir_skip_the_batch(endpoint: str) -> None:
    """Two analyzers share d1 (batches of 4); its owner takes frame 1, tells broken frame 2 dropped
    as it takes it, takes 3, and is killed (cancelled, its session closed: no drain) while the
    batch [1, 3] runs. The broken frame's record is of an input finished out of its stream's order:
    the heir's handover floor is the newest ``ok`` record (0), not 2, so it analyzes 1 and 3 from
    its buffer, and not 2 (its owner's record finished it). Until 2026-12-24 the floor was 2: the
    heir dropped 1 as done elsewhere, it had no record, and a lossless replay waited
    ``idle_timeout_s`` for it and failed."""
    from services.analyzer.assign import owner
    from tests.integration.test_drone_restart import _views_settled
    from tests.integration.test_refused import _counted

    names = ["an0", "an1"]
    victim = owner("d1", names)
    assert victim is not None
    heir = next(n for n in names if n != victim)
    analyzers = {n: Analyzer(AnalyzerSettings(scale="default", lossless=True, backend="eager", threads=1, batch=4))
                 for n in names}  # fmt: skip
    queued = _counted(analyzers[victim], "frames.received", 4)
    parked = _counted(analyzers[heir], "frames.not_mine", 4)
    first, gate = asyncio.Event(), asyncio.Event()
    work, calls = analyzers[victim]._work, []

    async def held(batch: Any) -> Any:
        calls.append([f.seq for f, _ in batch])
        if len(calls) == 1:  # frame 0 alone, until 1-3 are queued behind it
            first.set()
            await gate.wait()
        else:  # the batch [1, 3] never ends: the owner is killed in it
            await asyncio.Event().wait()
        return await work(batch)

    analyzers[victim]._work = held  # type: ignore[method-assign]

    async def main() -> list[Progress]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("analyzer"), Progress)
            async with running(analyzers[heir], peer_cfg(endpoint, first=False, instance=heir)):
                an = analyzers[victim]
                bus = await Bus.open(peer_cfg(endpoint, first=False, instance=victim))
                ctx = Context(bus=bus, service="analyzer", instance=victim, counters=an.counters)
                try:
                    await an.warm_up()
                    task = asyncio.create_task(an.run(ctx))
                    assert await client.wait_alive(["analyzer"], timeout=60.0, count=2) == set()
                    await _views_settled(client, "analyzer", names)
                    client.put(KEYS.frame("d1"), _frame("d1", 0))
                    await asyncio.wait_for(first.wait(), 30.0)
                    client.put(KEYS.frame("d1"), _frame("d1", 1))
                    client.put_bytes(KEYS.frame("d1"), _broken(_frame("d1", 2), width="wide"))
                    client.put(KEYS.frame("d1"), _frame("d1", 3))
                    await asyncio.wait_for(queued.wait(), 30.0)
                    await asyncio.wait_for(parked.wait(), 30.0)
                    gate.set()
                    await progress.until(lambda ps: {p.seq for p in ps} >= {0, 2}, timeout=60.0)
                    assert calls == [[0], [1, 3]], calls
                    task.cancel()  # killed mid-batch
                    with contextlib.suppress(asyncio.CancelledError):
                        await task
                finally:
                    await bus.close()
                return await progress.until(lambda ps: {p.seq for p in ps} >= {0, 1, 2, 3}, timeout=60.0)
        finally:
            await client.close()

    got = asyncio.run(main())
    told = sorted((p.seq, p.status, p.instance) for p in got)
    assert told == [(0, "ok", victim), (1, "ok", heir), (2, "type", victim), (3, "ok", heir)], got


def test_a_heatmap_that_does_not_decode_or_mismatches_its_key_is_told_dropped_where_kept(endpoint: str) -> None:
    """Heatmaps on d1/crowd (both kept: d1's telemetry and heatmap 0 came first) with a field
    broken, or naming another drone or label than their key, their seq and stamp first, each get a
    Progress record of d1 and crowd with the reason, seq and stamp; garbage is counted only; a
    broken heatmap of a label the projector keeps nothing of (d1/other) gets no record and takes no
    place. Until 2026-12-24 none had a record: a lossless replay waited ``idle_timeout_s`` for it."""
    from tests.integration.test_refused import _counted

    async def main() -> tuple[list[Progress], dict[str, int], bool]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("projector"), Progress)
            projector = Projector(ProjectorSettings(lossless=True, share=False, wait_s=5.0))
            other_dropped = _counted(projector, "heatmaps.dropped.range", 1)
            async with running(projector, peer_cfg(endpoint, first=False, instance="projector")):
                assert await client.wait_alive(["projector"], timeout=30.0) == set()
                client.put(KEYS.camera_info("d1"), CAM)
                _telemetry(client)
                key = KEYS.heatmap("d1", "crowd")
                client.put(key, heat(0))
                client.put_bytes(KEYS.heatmap("d1", "other"), _broken(heat(6, label="other"), map_w=0))
                await asyncio.wait_for(other_dropped.wait(), 30.0)
                other_kept = "other" in projector.labels
                client.put_bytes(key, _broken(heat(1), map_w="wide"))
                client.put_bytes(key, _broken(heat(2), data=None))
                client.put(key, heat(3, drone="d7"))  # (valid, on d1's key)
                client.put(key, heat(4, label="people"))
                client.put_bytes(key, b"\x01\x02 garbage")
                client.put(key, heat(5))
                # one intake FIFO per key, one publisher per drone's records: all told before the last
                got = await progress.until(lambda ps: 5 in {p.seq for p in ps}, timeout=60.0)
                return got, projector.counters.snapshot(), other_kept
        finally:
            await client.close()

    got, counters, other_kept = asyncio.run(main())
    told = sorted((p.seq, p.stamp_ns, p.status) for p in got)
    assert told == [(0, heat(0).stamp_ns, "ok"), (1, heat(1).stamp_ns, "type"), (2, heat(2).stamp_ns, "missing"),
                    (3, heat(3).stamp_ns, "drone_mismatch"), (4, heat(4).stamp_ns, "label_mismatch"),
                    (5, heat(5).stamp_ns, "ok")], told  # fmt: skip
    assert all(p.drone == "d1" and p.label == "crowd" and p.stage == "projector" for p in got), got
    assert not other_kept  # its malformed heatmap took no place
    for reason in ("range", "type", "missing", "drone_mismatch", "label_mismatch", "not_msgpack"):
        assert counters.get(f"heatmaps.dropped.{reason}") == 1, (reason, counters)
    assert counters["regions.published"] == 2


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return small_flight(tmp_path_factory.mktemp("malformed"), FRAMES)


FRAMES = 8
BROKEN = 3  # the frame the replay sends broken


def test_a_lossless_replay_one_of_whose_frames_does_not_decode_finishes_it_as_dropped(
    flight: Path, endpoint: str
) -> None:
    """A lossless replay whose frame 3 goes out with its ``width`` a string: the analyzer drops it
    and tells it (``type``), and the replay finishes every frame, that one counted dropped, and
    exits 0. Until 2026-12-24 the frame had no record: the replay waited ``idle_timeout_s`` for
    it and failed (exit 4)."""
    idle_s = 20.0

    async def scenario() -> tuple[bool, int, dict[str, int], dict[str, int]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            analyzer = Analyzer(AnalyzerSettings(scale="default", lossless=True, share=False, backend="eager",
                                                 threads=1))  # fmt: skip
            replay = Replay(ReplaySettings(bundle=str(flight), lossless=True, encoding="jpeg", window=4,
                                           wait_for=("analyzer",), complete_at="analyzer",
                                           idle_timeout_s=idle_s))  # fmt: skip
            publish = replay._publish_frame

            def publish_broken(ctx: Context, enc: Any, qos: Qos) -> None:
                if enc.index != BROKEN:
                    publish(ctx, enc, qos)
                    return
                bus, put = ctx.bus, ctx.bus.put

                def put_broken(key: str, msg: Message, qos: Qos = Qos.DATA, history: int = 0) -> int:
                    if not isinstance(msg, Frame):
                        return put(key, msg, qos, history)
                    payload = _broken(msg, width="wide")
                    bus.put_bytes(key, payload, qos)
                    return len(payload)

                bus.put = put_broken  # type: ignore[method-assign]
                try:
                    publish(ctx, enc, qos)
                finally:
                    del bus.put

            replay._publish_frame = publish_broken  # type: ignore[method-assign]
            async with running(analyzer, peer_cfg(endpoint, first=False, instance="analyzer")) as actx:
                assert await client.wait_alive(["analyzer"], timeout=60.0) == set()
                async with running(replay, peer_cfg(endpoint, first=False, instance="replay")) as rctx:
                    done = await replay.tracker.wait(lambda: len(replay.tracker.done) == FRAMES, idle_s)
                return done, rctx.exit_code, replay.tracker.report(), actx.counters.snapshot()
        finally:
            await client.close()

    done, exit_code, report, analyzer = asyncio.run(scenario())
    assert done and exit_code == 0, (report, analyzer)
    assert report["frames_done"] == FRAMES and report["frames_missing"] == 0, report
    assert report["drops"] == {"analyzer.type": 1}, report
    assert analyzer["frames.dropped.type"] == 1 and analyzer["frames.processed"] == FRAMES - 1, analyzer
