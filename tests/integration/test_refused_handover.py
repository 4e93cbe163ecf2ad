"""A frame a lossless analyzer refused, and that went again after its drone changed hands, is
analyzed by its new owner. Real Zenoh peers on 127.0.0.1, two lossless analyzers sharing the
drones in this process, the real lossless replay.

The old owner ``an0`` refuses frame 1 for its bytes (``queue_bytes``: frames 0 and 1 are noise, big
JPEGs, frame 2 a flat grey one, small) and queues frames 0 and 2, its loop held until all three
came. It analyzes 0 (the replay sends 1 again, now that it has taken one), then 2, and stops there
(a hook on its report of 2), before it takes the copy sent again; once ``an1`` has seen its record of
2, its token goes. ``an1``, the heir, has frame 1 parked, below the newest frame any instance
finished (2), the floor a handover starts after. Until 2026-12-24 it dropped it there, no record of
it came, and the replay waited ``idle_timeout_s`` for it and failed (exit 4): a refusal means nobody
took the frame, so ``an0``'s record ``refused`` now exempts it from the floor."""

from __future__ import annotations

import asyncio
import contextlib
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from common.bundle import load_bundle, read_frames
from common.bus import Bus, Delivery, Intake
from common.keys import Keys
from common.messages import REFUSED, Progress, decode
from services.analyzer.assign import owner
from services.analyzer.service import Analyzer
from services.analyzer.settings import AnalyzerSettings
from services.share import DroneShare
from services.sources.replay import Replay
from services.sources.settings import ReplaySettings
from tests.integration.conftest import peer_cfg
from tests.integration.helpers import TIMEOUT_S, Collector, running, small_flight
from tests.integration.test_refused import _counted

KEYS = Keys()
OLD, HEIR = "an0", "an1"
DRONE = next(f"d{i}" for i in range(100) if owner(f"d{i}", [OLD, HEIR]) == OLD)
FRAMES = 3  # 0 and 1 big, 2 small: all in the replay's window at once
IDLE_S = 20.0
JPEG_QUALITY = 90  # the replay's default


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A three-frame flight, its frames 0 and 1 noise and frame 2 flat grey."""
    out = small_flight(tmp_path_factory.mktemp("refused_handover"), FRAMES, frames_dir=True)
    files = sorted((out / "frames").iterdir())
    assert len(files) == FRAMES, files
    rng = np.random.default_rng(0)
    for f in files[:2]:
        cv2.imwrite(str(f), rng.integers(0, 255, (180, 320, 3), dtype=np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 100])
    cv2.imwrite(str(files[2]), np.full((180, 320, 3), 128, dtype=np.uint8))
    return out


def _queue_bytes(bundle: Path) -> int:
    """An intake bound that refuses frame 1 after frame 0 and takes frame 2 after frame 0, staged in
    the bridge or queued in any split (1 and 2 together fit too); half the gap to spare each way."""
    sizes = []
    for _, img in read_frames(load_bundle(bundle)):
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        assert ok
        sizes.append(len(buf))
    big, small = sizes[:2], sizes[2]
    assert min(big) > 10 * small, sizes  # (a payload's other fields are about 100 bytes)
    return max(big) + small + (min(big) - small) // 2


def _held_intake(analyzer: Analyzer) -> asyncio.Event:
    """Nothing is taken from ``analyzer``'s frames intake until the event returned is set."""
    gate = asyncio.Event()
    make = analyzer.frames_intake

    def held(*args: Any) -> Intake:
        intake = make(*args)
        get = intake.get

        async def waiting() -> Delivery | None:
            await gate.wait()
            return await get()

        intake.get = waiting  # type: ignore[method-assign]
        return intake

    analyzer.frames_intake = held  # type: ignore[method-assign]
    return gate


def _stops_after(analyzer: Analyzer, seq: int) -> asyncio.Event:
    """``analyzer`` stops (its loop takes nothing more) once it has reported frame ``seq``."""
    stopped = asyncio.Event()
    report = analyzer._report

    def reporting(ctx: Any, drone: str, s: int, *args: Any) -> None:
        report(ctx, drone, s, *args)
        if s == seq:
            ctx.stopping.set()
            stopped.set()

    analyzer._report = reporting  # type: ignore[method-assign]
    return stopped


def _sees_record(analyzer: Analyzer, instance: str, seq: int) -> asyncio.Event:
    """Set once ``analyzer`` has applied ``instance``'s final record of frame ``seq``."""
    seen = asyncio.Event()
    on_progress = analyzer._on_progress

    def applying(item: Delivery) -> None:
        on_progress(item)
        p = decode(item.payload, Progress)
        if p.final and p.instance == instance and p.seq == seq:
            seen.set()

    analyzer._on_progress = applying  # type: ignore[method-assign]
    return seen


async def _until_cleared(share: DroneShare) -> None:
    """Until ``share`` sees another instance and every other one's view names it."""
    if share.others_live() and share.cleared():
        return
    cleared = asyncio.Event()
    changing = share._changing

    def watching(change: Any) -> bool:
        changed = changing(change)
        if share.others_live() and share.cleared():
            cleared.set()
        return changed

    share._changing = watching  # type: ignore[method-assign]
    await asyncio.wait_for(cleared.wait(), TIMEOUT_S)


def test_a_frame_the_old_owner_refused_and_that_went_again_is_analyzed_by_the_heir_once(
    flight: Path, endpoint: str
) -> None:
    queue_bytes = _queue_bytes(flight)

    async def scenario() -> tuple[bool, int, dict[str, int], dict[str, int], dict[str, int], list[Progress]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            records = Collector(client, KEYS.progress_of(DRONE), Progress)
            old = Analyzer(AnalyzerSettings(scale="default", lossless=True, backend="eager", threads=1,
                                            queue_bytes=queue_bytes))  # fmt: skip
            heir = Analyzer(AnalyzerSettings(scale="default", lossless=True, backend="eager", threads=1))
            gate = _held_intake(old)
            arrived = _counted(old, "frames.received", FRAMES)  # each queued or refused
            stopped = _stops_after(old, FRAMES - 1)
            seen = _sees_record(heir, OLD, FRAMES - 1)
            replay = Replay(ReplaySettings(bundle=str(flight), drone=DRONE, lossless=True, encoding="jpeg",
                                           jpeg_quality=JPEG_QUALITY, window=FRAMES, wait_for=("analyzer",),
                                           complete_at="analyzer", idle_timeout_s=IDLE_S))  # fmt: skip
            async with contextlib.AsyncExitStack() as stack:
                hctx = await stack.enter_async_context(running(heir, peer_cfg(endpoint, first=False, instance=HEIR)))
                old_stack = contextlib.AsyncExitStack()
                octx = await old_stack.enter_async_context(running(old, peer_cfg(endpoint, first=False,
                                                                                 instance=OLD)))  # fmt: skip
                try:
                    assert await client.wait_alive(["analyzer"], timeout=60.0, count=2) == set()
                    await _until_cleared(old.share)
                    await _until_cleared(heir.share)
                    rctx = await stack.enter_async_context(running(replay, peer_cfg(endpoint, first=False,
                                                                                    instance="replay")))  # fmt: skip
                    await asyncio.wait_for(arrived.wait(), TIMEOUT_S)
                    await records.until(lambda got: any(p.status == REFUSED for p in got))
                    gate.set()
                    await asyncio.wait_for(stopped.wait(), 60.0)
                    await asyncio.wait_for(seen.wait(), TIMEOUT_S)
                finally:
                    gate.set()
                    await old_stack.aclose()  # its token goes: the heir takes the drone over
                done = await replay.tracker.wait(lambda: len(replay.tracker.done) == FRAMES, IDLE_S)
                if done:  # the last record may still be on its way to the test
                    await records.until(lambda got: len({p.seq for p in got if p.final}) >= FRAMES)
                result = replay.counters.snapshot(), octx.counters.snapshot(), hctx.counters.snapshot()
            return done, rctx.exit_code, *result, records.messages
        finally:
            await client.close()

    done, exit_code, replayed, old, heir, records = asyncio.run(scenario())
    refused = [(p.seq, p.instance) for p in records if p.status == REFUSED]
    assert refused[:1] == [(1, OLD)] and old["frames.dropped.lost"] == len(refused), (refused, old)
    assert done and exit_code == 0, (replayed, old, heir, records)
    # each frame analyzed once: 0 and 2 by the old owner, the refused 1 by the heir
    finals = sorted((p.seq, p.instance) for p in records if p.final)
    assert finals == [(0, OLD), (1, HEIR), (2, OLD)], records
    assert all(p.ok for p in records if p.final), records
    # one copy handed over (the one sent again, parked too, is not handed over again)
    assert heir["frames.processed"] == heir["frames.handed_over"] == 1 and "frames.duplicates" not in heir, heir
