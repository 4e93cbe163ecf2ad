"""A projector killed (SIGKILL: no stop, no records) after giving its drone up in a join: the
winner, whose handover floor covers the heatmaps the killed one took and had not placed, takes
them once its token goes. A real ``semmap run projector`` process killed, a projector in this
test's event loop, real Zenoh peers on 127.0.0.1."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
from pathlib import Path

import msgpack

from common.bus import Bus
from common.messages import CameraInfo, Progress
from services.analyzer.assign import owner
from services.projector.service import Projector
from services.projector.settings import ProjectorSettings

from .conftest import peer_cfg
from .helpers import Collector, running
from .test_projector_handover import (
    KEYS,
    _first_three_placed,
    _joined_with_3_to_5_parked,
    _telemetry_after_2,
    _views_settled,
)
from .test_refused import _counted


async def _live_is(client: Bus, name: str, live: list[str]) -> None:
    """Until ``name``'s ``@stats`` says the live projectors are ``live``."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + 30.0
    while True:
        assert loop.time() < deadline, f"{name} did not see {live} live"
        replies = await client.get(KEYS.stats("projector", name), timeout=5.0)
        share = next((msgpack.unpackb(p)["share"] for _, p in replies), {})
        if share.get("live_instances") == sorted(live):
            return


def test_a_projector_killed_after_giving_a_drone_up_in_a_join_leaves_its_waiting_heatmaps_to_the_winner(
    endpoint: str, tmp_path: Path
) -> None:
    """``pb`` (a process) holds d1, places heatmaps 0-2; 3-5 wait for telemetry there. ``pa`` joins
    and wins d1 (held until ``pb``'s view names it, 3-5 parked there as a lossless replay sends them
    again when its token comes up); its floor is 5, what ``pb`` took. ``pb`` is killed: no record of
    3-5 will come. ``pa`` takes 3-5 from what it parked once ``pb``'s token goes, and places them
    when the telemetry comes, each once. Until 2026-12-24 the handover dropped them (below its
    floor), nobody placed them, and the replay waited ``idle_timeout_s`` for them and failed."""
    old, joiner = "pb", "pa"
    assert owner("d1", [old, joiner]) == joiner
    cam = CameraInfo(drone="d1", stamp_ns=0, width=640, height=480, focal_mm=4.0, sensor_w_mm=6.4, sensor_h_mm=4.8)
    log = (tmp_path / f"{old}.log").open("wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "run", "projector", "--connect", endpoint, "--listen",
         "tcp/127.0.0.1:0", "--instance", old, "--lossless", "--wait-s", "60", "--alive-delay-s", "5"],
        stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    second = Projector(ProjectorSettings(lossless=True, wait_s=60.0))

    async def main() -> list[Progress]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of_stage("projector"), Progress)
            assert await client.wait_alive(["projector"], timeout=120.0, count=1) == set(), f"{old} did not come up"
            await _views_settled(client, [old])
            await _first_three_placed(client, cam, progress)
            held = _counted(second, "heatmaps.held", 3)
            async with running(second, peer_cfg(endpoint, first=False, instance=joiner)):
                assert await client.wait_alive(["projector"], timeout=30.0, count=2) == set()
                await _joined_with_3_to_5_parked(client, cam, second, held, [old, joiner])
                proc.kill()
                proc.wait(timeout=30)
                await _live_is(client, joiner, [joiner])
                _telemetry_after_2(client)
                return await progress.until(lambda ps: {p.seq for p in ps if p.ok} >= set(range(6)), timeout=30.0)
        finally:
            await client.close()

    try:
        got = asyncio.run(main())
    finally:
        proc.kill()
        proc.wait(timeout=30)
        log.close()
    oks = sorted((p.seq, p.instance) for p in got if p.ok)
    assert oks == [(0, old), (1, old), (2, old), (3, joiner), (4, joiner), (5, joiner)], oks  # each once
    assert second.counters.get("heatmaps.taken_owed") == 3
    assert second.counters.get("heatmaps.duplicates") == 0
