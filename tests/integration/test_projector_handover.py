"""Two projectors share a drone; the one that holds it stops while heatmaps wait for telemetry;
the other places them once the telemetry comes; also when a malformed heatmap after them was told
dropped by the holder before it stopped. Real Zenoh peers on 127.0.0.1, both services in this
test's event loop."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses

import msgpack

from common.bus import Bus
from common.keys import Keys
from common.messages import CameraInfo, Gimbal, Gps, Heatmap, Progress, decode
from services.analyzer.assign import owner
from services.projector.service import Projector
from services.projector.settings import ProjectorSettings
from services.share import DroneShare
from services.sources.tracker import FrameTracker

from .conftest import peer_cfg
from .helpers import Collector, running
from .test_refused import _counted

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


async def _first_three_placed(client: Bus, cam: CameraInfo, progress: Collector[Progress]) -> None:
    """d1's camera, telemetry up to 0.25 s and heatmaps 0-5 put; until 0-2 are placed (3-5 wait)."""
    client.put(KEYS.camera_info("d1"), cam)
    for t in range(T0, T0 + 3 * STEP, STEP // 2):  # samples up to 0.25 s: heatmaps 0-2 placed
        client.put(KEYS.gps("d1"), _gps(t))
        client.put(KEYS.gimbal("d1"), _gimbal(t))
    for s in range(6):
        client.put(KEYS.heatmap("d1", "crowd"), _heat(s))
    await progress.until(lambda ps: {p.seq for p in ps} >= {0, 1, 2}, timeout=30.0)


async def _joined_with_3_to_5_parked(
    client: Bus, cam: CameraInfo, joiner: Projector, held: asyncio.Event, names: list[str]
) -> None:
    """``names`` (the old owner of d1, then ``joiner``, which wins it) are live; heatmaps 3-5 come
    again, as the lossless replay sends them when a token comes up, and ``joiner`` parks them while
    the old owner's view does not name it yet (``held``); until both views settle, with the
    joiner's floor at 5, what the old owner took."""
    client.put(KEYS.camera_info("d1"), cam)
    for s in range(3, 6):
        client.put(KEYS.heatmap("d1", "crowd"), _heat(s))
    await asyncio.wait_for(held.wait(), 5.0)
    await _views_settled(client, names)
    assert joiner.share.floor.get("d1/crowd", (0, 0))[1] == 5


def _telemetry_after_2(client: Bus) -> None:
    """d1's samples from 0.3 s to 0.75 s: heatmaps 3-5 can be placed."""
    for t in range(T0 + 3 * STEP, T0 + 8 * STEP, STEP // 2):
        client.put(KEYS.gps("d1"), _gps(t))
        client.put(KEYS.gimbal("d1"), _gimbal(t))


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
                    await _first_three_placed(client, cam, progress)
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


def _sees_refusals(share: DroneShare, instance: str, seqs: set[int]) -> asyncio.Event:
    """Set once ``share`` has been told that ``instance`` refused each of ``seqs``."""
    seen: set[int] = set()
    told = asyncio.Event()
    real = share.refused

    def refused(stream: str, seq: int, stamp_ns: int, by: str) -> None:
        real(stream, seq, stamp_ns, by)
        if by == instance:
            seen.add(seq)
            if seen >= seqs:
                told.set()

    share.refused = refused  # type: ignore[method-assign]
    return told


def _join_then_stop(endpoint: str, *, lossless: bool) -> tuple[Projector, Projector, list[Progress]]:
    """``pb`` holds d1 and takes heatmaps 0-5; 0-2 are placed, 3-5 wait for telemetry. ``pa`` joins
    and wins d1 (held until ``pb``'s view names it, 3-5 parked there as the replay sends them again
    when its token comes up); ``pb`` keeps what it took, so ``pa``'s floor is 5. ``pb`` stops before
    the telemetry comes, which comes then; a tracker stands for the replay (what it sends again, the
    analyzer would compute again). ``pb``, ``pa`` and every record until 0-5 are placed (lossless)
    or each has a final record (live)."""
    old, joiner = "pb", "pa"
    assert owner("d1", [old, joiner]) == joiner
    cam = CameraInfo(drone="d1", stamp_ns=0, width=640, height=480, focal_mm=4.0, sensor_w_mm=6.4, sensor_h_mm=4.8)
    settings = ProjectorSettings(lossless=lossless, wait_s=60.0)
    first, second = Projector(dataclasses.replace(settings, alive_delay_s=5.0)), Projector(settings)

    async def main() -> list[Progress]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("projector"), Progress)
            told: asyncio.Event | None = None
            resends: list[asyncio.Task[None]] = []

            async def send_again(seqs: list[int]) -> None:
                assert told is not None
                # the real path is longer (the replay sends the frames, the analyzer computes them
                # again): the heatmaps come after the owner saw the refusals
                await asyncio.wait_for(told.wait(), 10.0)
                for s in seqs:
                    client.put(KEYS.heatmap("d1", "crowd"), _heat(s))

            def on_resend(drone: str, seqs: list[int]) -> None:
                resends.append(asyncio.create_task(send_again(seqs)))

            tracker = FrameTracker(complete_at="projector", on_resend=on_resend)
            client.listen(
                KEYS.progress_of_stage("projector"), lambda item: tracker.on_progress(decode(item.payload, Progress))
            )
            for s in range(6):
                tracker.published("d1", s, 0, stamp_ns=_heat(s).stamp_ns)
            async with contextlib.AsyncExitStack() as joined:
                async with running(first, peer_cfg(endpoint, first=False, instance=old)):
                    assert await client.wait_alive(["projector"], timeout=30.0, count=1) == set()
                    await _views_settled(client, [old])
                    await _first_three_placed(client, cam, progress)
                    held = _counted(second, "heatmaps.held", 3)
                    await joined.enter_async_context(running(second, peer_cfg(endpoint, first=False, instance=joiner)))
                    assert await client.wait_alive(["projector"], timeout=30.0, count=2) == set()
                    told = _sees_refusals(second.share, old, {3, 4, 5})  # (its share is made as it starts)
                    await _joined_with_3_to_5_parked(client, cam, second, held, [old, joiner])
                # pb stopped with 3-5 waiting for the samples after them
                _telemetry_after_2(client)
                await progress.until(
                    lambda ps: {p.seq for p in ps if (p.ok if lossless else p.final)} >= set(range(6)), timeout=30.0
                )
                await asyncio.gather(*resends)
                # and pb's record of each it left (it has stopped: the counter is final)
                told_as = "refused" if lossless else "stopping"
                left = first.counters.get("heatmaps.refused.stopping" if lossless else "heatmaps.dropped.stopping")
                return await progress.until(lambda ps: sum(p.status == told_as for p in ps) >= left, timeout=30.0)
        finally:
            await client.close()

    return first, second, asyncio.run(main())


def test_a_projector_that_gave_a_drone_up_in_a_join_and_stops_leaves_its_waiting_heatmaps_to_the_winner(
    endpoint: str,
) -> None:
    """Lossless: as ``pb`` stops it tells 3-5 ``refused`` (and d1 ``room``), the lossless replay
    sends them again at once, and ``pa``, which takes them as unclaimed however far below its floor,
    places them, each once. Until 2026-12-24 ``pb`` dropped them without a record
    (``heatmaps.dropped.stopping``), ``pa``'s floor covered them, nobody placed them, and the replay
    waited ``idle_timeout_s`` for them and failed (only 0-2 had records)."""
    old, joiner = "pb", "pa"
    first, second, got = _join_then_stop(endpoint, lossless=True)
    oks = sorted((p.seq, p.instance) for p in got if p.ok)
    assert oks == [(0, old), (1, old), (2, old), (3, joiner), (4, joiner), (5, joiner)], oks  # each once
    refused = [p.seq for p in got if p.status == "refused"]
    # each once: pb dropped the copies sent again as pa's token came up (it held 3-5, waiting);
    # until 2026-12-24 it took them too, each waited twice there and was told refused twice
    assert sorted(refused) == [3, 4, 5], got
    assert first.counters.get("heatmaps.copies") == 3
    assert [p.instance for p in got if p.status == "room"] == [old], got
    assert first.counters.get("heatmaps.refused.stopping") == len(refused)
    assert first.counters.get("heatmaps.dropped.stopping") == 0
    assert second.counters.get("heatmaps.duplicates") == 0


def test_a_live_projector_that_gave_a_drone_up_in_a_join_and_stops_tells_its_waiting_heatmaps_dropped(
    endpoint: str,
) -> None:
    """Live: nothing sends 3-5 again, and ``pa``'s floor covers them: ``pb`` tells them dropped
    (``stopping``), rather than leaving them without a record as it does those of a drone it still
    owns (its heir places them from its buffer). Until 2026-12-24 they had no record."""
    first, second, got = _join_then_stop(endpoint, lossless=False)
    oks = sorted((p.seq, p.instance) for p in got if p.ok)
    assert oks == [(0, "pb"), (1, "pb"), (2, "pb")], oks
    assert {(p.seq, p.instance) for p in got if p.status == "stopping"} == {(3, "pb"), (4, "pb"), (5, "pb")}, got
    assert not [p for p in got if not p.final], got  # no refusal: nothing would send them again
    assert first.counters.get("heatmaps.dropped.stopping") == len([p for p in got if p.status == "stopping"])
    assert second.counters.get("regions.published") == 0  # its floor covers them: not placed twice
