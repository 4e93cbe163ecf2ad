"""The mapper applies each frame once (a frame sent again after a restart or a cut link is
acknowledged, not fused twice), remembers which across a restart, and refuses a region that
would stretch the map beyond its maximum extent. A frame is its seq and its stamp: another
flight under the same drone id, numbered from 0 again, is not taken for the first one's frames."""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Polygon, box

from common.bus import Bus
from common.messages import MapState, Progress, Regions
from services.mapper.service import Mapper

from .conftest import peer_cfg
from .helpers import Collector, running
from .test_mapper import (
    AREA,
    CROWD_D1,
    CROWD_D2,
    KEYS,
    T0,
    VIEW_D1,
    VIEW_D2,
    _all_done,
    _complete,
    _frames,
    _map_and_stop,
    _publish,
    _regions,
    _settings,
)

HOUR_NS = 3600 * 10**9


def _flight(start_ns: int, crowd: Polygon, view: Polygon) -> list[Regions]:
    """Three frames of drone d1, numbered from 0, stamped from ``start_ns``."""
    return [dataclasses.replace(_regions("d1", seq, [crowd], view), stamp_ns=start_ns + seq * 100_000_000)
            for seq in range(3)]  # fmt: skip


def test_a_frame_sent_twice_is_fused_once_also_after_a_restart(endpoint: str, tmp_path: Path) -> None:
    msgs = _frames()

    async def main() -> tuple[Mapper, Mapper, int]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of(), Progress)
            first = Mapper(_settings(tmp_path, snapshot_every=4))
            async with running(first, peer_cfg(endpoint, first=False, instance="m1")):
                assert await client.wait_alive(["mapper"], timeout=10.0) == set()
                await _publish(client, msgs + msgs)
                await progress.until(lambda got: len(got) == 2 * len(msgs))
            version = first.maps["crowd"].version
            second = Mapper(_settings(tmp_path, snapshot_every=4))
            async with running(second, peer_cfg(endpoint, first=False, instance="m2")):
                assert await client.wait_alive(["mapper"], timeout=10.0) == set()
                await _publish(client, msgs)
                await progress.until(lambda got: len(got) == 3 * len(msgs))
            assert _all_done(msgs)(progress.messages)
            return first, second, version
        finally:
            await client.close()

    first, second, version = asyncio.run(main())
    assert first.counters.get("regions.accepted") == 6 and first.counters.get("regions.duplicates") == 6
    assert second.counters.get("regions.accepted") == 0 and second.counters.get("regions.duplicates") == 6
    assert {d: v[0] for d, v in second.maps["crowd"].sources.items()} == {"d1": 3, "d2": 3}
    assert second.maps["crowd"].version == version


def test_a_region_that_would_stretch_the_map_too_far_is_refused(endpoint: str, tmp_path: Path) -> None:
    near = _regions("d1", 0, [box(0, 0, 30, 30)], box(-50, -50, 50, 50))
    far = _regions("d1", 1, [box(9000, 0, 9030, 30)], box(8950, -50, 9050, 50))  # a GPS glitch 9 km away
    wide = _regions("d2", 0, [], box(-3000, -50, 3000, 50))  # one footprint 6 km long

    async def main() -> tuple[Mapper, list[Progress]]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of(), Progress)
            mapper = Mapper(_settings(tmp_path, max_extent_m=4000.0))
            async with running(mapper, peer_cfg(endpoint, first=False)):
                assert await client.wait_alive(["mapper"], timeout=10.0) == set()
                await _publish(client, [near, far, wide])
                got = await progress.until(lambda g: len(g) == 3)
            return mapper, got
        finally:
            await client.close()

    mapper, got = asyncio.run(main())
    assert {(p.drone, p.seq): p.status for p in got} == {("d1", 0): "ok", ("d1", 1): "extent", ("d2", 0): "extent"}
    assert mapper.counters.get("regions.dropped.extent") == 2
    assert mapper.maps["crowd"].fusion.logodds.shape[1] < 1000  # the raster never grew towards them


def test_another_flight_under_the_same_drone_id_numbered_from_0_again_is_fused(endpoint: str, tmp_path: Path) -> None:
    # a second replay of another video, or an edge drone whose video source numbered again after a
    # reboot: the same drone id and seqs, other stamps, another place. Until 2026-12-24 the mapper
    # took its frames for duplicates of the first flight's and they never reached the map.
    first = _flight(T0, CROWD_D1, VIEW_D1)
    second = _flight(T0 + HOUR_NS, CROWD_D2, VIEW_D2)

    async def main() -> tuple[Mapper, list[Progress], MapState]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of(), Progress)
            maps = Collector(client, KEYS.map("crowd"), MapState)
            mapper = Mapper(_settings(tmp_path))
            async with running(mapper, peer_cfg(endpoint, first=False)):
                assert await client.wait_alive(["mapper"], timeout=10.0) == set()
                await _publish(client, first + second + first)  # the first flight's frames also come again
                got = await progress.until(lambda got: len(got) == 9)
                final = (await maps.until(lambda s: bool(s) and _complete(s[-1], {"d1": 6})))[-1]
            return mapper, got, final
        finally:
            await client.close()

    mapper, got, final = asyncio.run(main())
    assert sorted((p.seq, p.stamp_ns) for p in got if p.ok) == sorted((r.seq, r.stamp_ns) for r in first * 2 + second)
    assert mapper.counters.get("regions.accepted") == 6 and mapper.counters.get("regions.duplicates") == 3
    assert mapper.counters.get("regions.seq_reused") == 3
    assert final.area_m2 == pytest.approx(AREA, abs=1.0)  # both flights' crowds
    assert final.sources[0].last_stamp_ns == second[-1].stamp_ns


def test_which_frames_were_applied_survives_a_snapshot_and_journal_recovery(endpoint: str, tmp_path: Path) -> None:
    flights = [_flight(T0 + k * HOUR_NS, crowd, view) for k, (crowd, view) in
               enumerate([(CROWD_D1, VIEW_D1), (CROWD_D2, VIEW_D2), (CROWD_D1, VIEW_D1)])]  # fmt: skip

    first = asyncio.run(_map_and_stop(endpoint, tmp_path, "m1", flights[0] + flights[1], 4))
    assert first.counters.get("regions.accepted") == 6
    # 4 frames in the snapshot, 2 in the journal after it
    assert sorted(p.name for p in (tmp_path / "state").iterdir()) == [
        "journal-000000.log", "journal-000001.log", "snapshot-000001.npz"
    ]  # fmt: skip
    assert len(list(first.journal)) == 2
    # both flights again, then a third one of the same seqs: only the third is new
    second = asyncio.run(_map_and_stop(endpoint, tmp_path, "m2", flights[0] + flights[1] + flights[2], 4))
    assert second.counters.get("regions.duplicates") == 6 and second.counters.get("regions.accepted") == 3
    assert {d: v[0] for d, v in second.maps["crowd"].sources.items()} == {"d1": 9}


def test_a_snapshot_of_seqs_without_stamps_still_dedups_as_it_did(endpoint: str, tmp_path: Path) -> None:
    # until 2026-12-24 a snapshot held the applied seqs only (``seen/<drone>/<label>``, int64): such
    # a seq matches a frame of that seq whatever its stamp, as it did then, and stays so
    first, second = _flight(T0, CROWD_D1, VIEW_D1), _flight(T0 + HOUR_NS, CROWD_D2, VIEW_D2)
    later = dataclasses.replace(_regions("d1", 3, [CROWD_D2], VIEW_D2), stamp_ns=T0 + HOUR_NS + 300_000_000)

    asyncio.run(_map_and_stop(endpoint, tmp_path, "m1", first, 3))  # 3 frames: one snapshot, an empty journal after it
    path = tmp_path / "state" / "snapshot-000001.npz"
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    frames = arrays.pop("frames/d1/crowd")
    arrays["seen/d1/crowd"] = np.fromiter(sorted(int(q) for q in frames[:, 0]), np.int64)  # the old layout
    np.savez(path, **arrays)

    mapper = asyncio.run(_map_and_stop(endpoint, tmp_path, "m2", first + second + [later], 1))
    assert mapper.counters.get("regions.duplicates") == 6 and mapper.counters.get("regions.accepted") == 1
    assert {d: v[0] for d, v in mapper.maps["crowd"].sources.items()} == {"d1": 4}
    with np.load(tmp_path / "state" / "snapshot-000002.npz", allow_pickle=False) as z:
        assert z["seen/d1/crowd"].tolist() == [0, 1, 2]  # the old seqs are kept as they were
        assert z["frames/d1/crowd"].tolist() == [[3, later.stamp_ns]]
