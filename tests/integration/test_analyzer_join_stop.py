"""An analyzer that loses a drone in a join while it analyzes a frame of it, with the rest of the
flight queued, then stops: the newcomer analyzes every other frame, each once. Real Zenoh peers on
127.0.0.1, two lossless analyzers in this process, the real lossless replay.

``an0`` takes frame 0 and is held in its analysis (a hook); ``an1`` joins and wins the drone. The
replay sends the unfinished frames again as ``an1``'s token comes up, and ``an0``'s view naming
``an1`` (saying it took frame 0) goes out as it sees that token: small, it reaches ``an1`` first,
before any frame of the drone, so ``an1`` knows no stream of it when it starts. ``an0`` finishes 0
and stops, its other frames still queued (dropped: ``frames.dropped.stopping``, they were never
taken). Until 2026-12-24 a stream not seen yet got no floor: ``an1`` analyzed frame 0 again
(``frames.duplicates``). Nothing is lost at the stop: what an analyzer takes it finishes (its batch)."""

from __future__ import annotations

import asyncio
import contextlib
from pathlib import Path

import pytest

from common.bus import Bus
from common.keys import Keys
from common.messages import Progress
from services.analyzer.assign import owner
from services.analyzer.service import Analyzer
from services.analyzer.settings import AnalyzerSettings
from services.sources.replay import Replay
from services.sources.settings import ReplaySettings
from tests.integration.conftest import peer_cfg
from tests.integration.helpers import Collector, held_in_first_batch, running, small_flight
from tests.integration.test_refused_handover import _until_cleared

KEYS = Keys()
OLD, JOINER = "an0", "an1"
DRONE = next(f"d{i}" for i in range(100) if owner(f"d{i}", [OLD, JOINER]) == JOINER)
FRAMES = 6
IDLE_S = 20.0


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return small_flight(tmp_path_factory.mktemp("join_stop"), FRAMES)


def test_an_analyzer_that_loses_a_drone_in_a_join_mid_batch_and_stops_loses_and_repeats_no_frame(
    flight: Path, endpoint: str
) -> None:
    async def scenario() -> tuple[bool, int, list[Progress], dict[str, int], dict[str, int]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            records = Collector(client, KEYS.progress_of_stage("analyzer"), Progress)
            settings = AnalyzerSettings(scale="default", lossless=True, backend="eager", threads=1)
            old, joiner = Analyzer(settings), Analyzer(settings)
            begun, go = held_in_first_batch(old)
            replay = Replay(ReplaySettings(bundle=str(flight), drone=DRONE, lossless=True, window=FRAMES,
                                           wait_for=("analyzer",), complete_at="analyzer",
                                           idle_timeout_s=IDLE_S))  # fmt: skip
            async with contextlib.AsyncExitStack() as stack:
                old_stack = contextlib.AsyncExitStack()
                octx = await old_stack.enter_async_context(running(old, peer_cfg(endpoint, first=False, instance=OLD)))
                try:
                    assert await client.wait_alive(["analyzer"], timeout=60.0, count=1) == set()
                    rctx = await stack.enter_async_context(
                        running(replay, peer_cfg(endpoint, first=False, instance="replay"))
                    )
                    await asyncio.wait_for(begun.wait(), 60.0)  # an0 took frame 0, the rest queued
                    jctx = await stack.enter_async_context(
                        running(joiner, peer_cfg(endpoint, first=False, instance=JOINER))
                    )
                    assert await client.wait_alive(["analyzer"], timeout=60.0, count=2) == set()
                    await _until_cleared(joiner.share)
                finally:
                    go.set()
                    await old_stack.aclose()  # an0 finishes frame 0 and stops
                done = await replay.tracker.wait(lambda: len(replay.tracker.done) == FRAMES, IDLE_S)
                if done:  # the last record may still be on its way to the test
                    await records.until(lambda got: len({p.seq for p in got if p.final}) >= FRAMES)
                return done, rctx.exit_code, records.messages, octx.counters.snapshot(), jctx.counters.snapshot()
        finally:
            await client.close()

    done, exit_code, records, old, joiner = asyncio.run(scenario())
    assert done and exit_code == 0, (old, joiner, records)
    finals = sorted((p.seq, p.instance) for p in records if p.final)
    assert finals == [(0, OLD), *((s, JOINER) for s in range(1, FRAMES))], finals  # each once
    assert all(p.ok for p in records if p.final), records
    assert "frames.duplicates" not in joiner and joiner["frames.done_elsewhere"] >= 1, joiner
    assert old["frames.processed"] == 1, old
