"""The map manager as a service on real Zenoh peers on loopback.

The scene, in metres ENU about ORIGIN: drone d1 looks at (-50..50)^2 and sees a 30 m square crowd
with a 10 m square hole at (0..30)^2; drone d2 looks at (50..150) x (-50..50) and sees a 20 m
square at (60..80) x (-20..0). Neither sees the other's crowd, so the evidence map is both:
800 + 400 = 1200 m2.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import re
import signal
import xml.etree.ElementTree as ET
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from shapely import union_all
from shapely.geometry import Polygon, box, shape

from common.bus import Bus, Qos
from common.geodesy import GeoOrigin
from common.keys import Keys
from common.messages import GeoPolygon, MapState, Progress, Regions, decode, encode
from common.runtime import serve
from services.mapper.fusion import EvidenceFusion
from services.mapper.journal import Journal
from services.mapper.service import Mapper
from services.mapper.settings import MapperSettings

from .conftest import peer_cfg
from .helpers import Collector, running

ORIGIN = GeoOrigin(40.63, 22.95, 35.0)
KEYS = Keys()
KML = "{http://www.opengis.net/kml/2.2}"
T0 = 1_700_000_000_000_000_000
CROWD_D1 = box(0, 0, 30, 30).difference(box(10, 10, 20, 20))
CROWD_D2 = box(60, -20, 80, 0)
VIEW_D1 = box(-50, -50, 50, 50)
VIEW_D2 = box(50, -50, 150, 50)
AREA = 800.0 + 400.0


def _ring(coords: object) -> np.ndarray:
    xy = np.asarray(coords, dtype=np.float64)[:-1, :2]
    lat, lon, h = ORIGIN.to_geodetic(np.column_stack([xy, np.zeros(len(xy))]))
    return np.column_stack([lat, lon, h])


def _geo(p: Polygon) -> GeoPolygon:
    return GeoPolygon(_ring(p.exterior.coords), tuple(_ring(h.coords) for h in p.interiors))


def _regions(drone: str, seq: int, crowd: list[Polygon], view: Polygon) -> Regions:
    return Regions(drone=drone, seq=seq, stamp_ns=T0 + seq * 100_000_000, label="crowd",
                   polygons=tuple(_geo(p) for p in crowd), footprint=(_geo(view),), confidence=0.9)  # fmt: skip


def _frames() -> list[Regions]:
    """Three frames of each drone, interleaved."""
    out = []
    for seq in range(3):
        out += [_regions("d1", seq, [CROWD_D1], VIEW_D1), _regions("d2", seq, [CROWD_D2], VIEW_D2)]
    return out


def _enu(lonlat: list[list[float]]) -> np.ndarray:
    a = np.asarray(lonlat, dtype=np.float64)
    return ORIGIN.to_enu(a[:, 1], a[:, 0], np.full(len(a), ORIGIN.h))[:, :2]


def _signed_area(lonlat: list[list[float]]) -> float:
    a = np.asarray(lonlat, dtype=np.float64)[:, :2]
    x, y = a[:, 0], a[:, 1]
    return float(np.sum(x[:-1] * y[1:] - x[1:] * y[:-1]) / 2)


def _settings(out: Path, **kw: object) -> MapperSettings:
    base: dict[str, object] = {"out": str(out), "publish_interval_s": 0.05, "write_interval_s": 0.05, "fsync": False}
    return MapperSettings(**{**base, **kw})  # type: ignore[arg-type]


async def _publish(bus: Bus, msgs: list[Regions]) -> None:
    for r in msgs:
        key = KEYS.regions(r.drone, r.label)
        assert await bus.wait_matching(key, timeout=10.0)
        bus.put(key, r)


def _all_done(msgs: list[Regions]) -> object:
    want = {(r.drone, r.seq) for r in msgs}
    return lambda got: want <= {(p.drone, p.seq) for p in got if p.ok}


def _complete(state: MapState, frames: dict[str, int]) -> bool:
    return {s.drone: s.frames for s in state.sources} == frames


# -- the map's files ----------------------------------------------------------------------------
def check_kml(text: str, area: float, drones: list[str]) -> list[Polygon]:
    """KML 2.2 as FORMATS.md says: the namespace, lon,lat tuples, closed rings of at least 4
    tuples, outer rings counter-clockwise, holes, clampToGround + tessellate, a style with aabbggrr
    colours and a description with the area and the sources. The regions as ENU polygons."""
    root = ET.fromstring(text)
    assert root.tag == f"{KML}kml"
    styles = {s.get("id"): s for s in root.iter(f"{KML}Style")}
    marks = [m for m in root.iter(f"{KML}Placemark") if m.find(f"{KML}Polygon") is not None]
    assert marks
    out = []
    for m in marks:
        poly = m.find(f"{KML}Polygon")
        assert poly is not None
        assert poly.findtext(f"{KML}altitudeMode") == "clampToGround"
        assert poly.findtext(f"{KML}tessellate") == "1"
        rings = []
        for where in ("outerBoundaryIs", "innerBoundaryIs"):
            for b in poly.findall(f"{KML}{where}"):
                coords = b.findtext(f"{KML}LinearRing/{KML}coordinates")
                assert coords is not None
                tuples = [[float(v) for v in t.split(",")] for t in coords.split()]
                assert len(tuples) >= 4 and tuples[0] == tuples[-1]
                assert all(22.9 < t[0] < 23.0 and 40.6 < t[1] < 40.7 for t in tuples)  # lon first
                assert (_signed_area(tuples) > 0) == (where == "outerBoundaryIs")
                rings.append(_enu(tuples))
        out.append(Polygon(rings[0], rings[1:]))
        style = styles[(m.findtext(f"{KML}styleUrl") or "").lstrip("#")]
        for colour in (style.findtext(f"{KML}PolyStyle/{KML}color"), style.findtext(f"{KML}LineStyle/{KML}color")):
            assert colour is not None and len(colour) == 8
            int(colour, 16)
        desc = m.findtext(f"{KML}description") or ""
        assert "m2" in desc and all(d in desc for d in drones)
    doc = root.findtext(f"{KML}Document/{KML}description") or ""
    assert f"{area:.0f} m2" in doc and all(d in doc for d in drones)
    return out


def check_geojson(text: str, label: str, drones: list[str]) -> tuple[list[Polygon], dict[str, object]]:
    """RFC 7946: lon, lat order; exteriors counter-clockwise, holes clockwise; rings closed."""
    doc = json.loads(text)
    assert doc["type"] == "FeatureCollection"
    out = []
    for f in doc["features"]:
        assert f["type"] == "Feature" and f["geometry"]["type"] == "Polygon"
        assert f["properties"]["label"] == label
        rings = f["geometry"]["coordinates"]
        for k, ring in enumerate(rings):
            assert ring[0] == ring[-1] and len(ring) >= 4
            assert all(22.9 < x < 23.0 and 40.6 < y < 40.7 for x, y, *_ in ring)
            assert (_signed_area(ring) > 0) == (k == 0)
        g = shape(f["geometry"])
        out.append(Polygon(_enu(list(g.exterior.coords)), [_enu(list(h.coords)) for h in g.interiors]))
    props = doc["properties"]
    assert [s["drone"] for s in props["sources"]] == drones
    return out, props


def _same_map(polys: list[Polygon], want: list[Polygon], tol: float = 1.0) -> None:
    got, exp = union_all(polys), union_all(want)
    assert got.symmetric_difference(exp).area < tol, (got.wkt, exp.wkt)


# -- the tests ------------------------------------------------------------------------------------
def test_regions_of_two_drones_become_one_map_in_files_puts_and_queries(endpoint: str, tmp_path: Path) -> None:
    msgs = _frames()

    async def main() -> None:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of(), Progress)
            maps = Collector(client, KEYS.map("crowd"), MapState)
            mapper = Mapper(_settings(tmp_path))
            async with running(mapper, peer_cfg(endpoint, first=False, instance="m1")):
                assert await client.wait_alive(["mapper"], timeout=10.0) == set()
                await _publish(client, msgs)
                got = await progress.until(_all_done(msgs))
                assert all(p.stage == "mapper" and p.label == "crowd" and p.instance == "m1" for p in got)
                final = (await maps.until(lambda s: _complete(s[-1], {"d1": 3, "d2": 3}) if s else False))[-1]
                replies = await client.get(KEYS.map("crowd") + "?format=msgpack", timeout=10.0)
                assert [k for k, _ in replies] == [KEYS.map("crowd")]
                queried = decode(replies[0][1], MapState)
                assert mapper.counters.get("regions.accepted") == 6
            stopped = mapper.maps["crowd"].published
            assert stopped is not None
        finally:
            await client.close()
        # what was put and what the query answered
        for st in (final, queried):
            assert st.label == "crowd" and st.fusion == "evidence"
            assert st.area_m2 == pytest.approx(AREA, abs=1.0)
            assert [(s.drone, s.frames, s.last_stamp_ns) for s in st.sources] == [
                ("d1", 3, T0 + 200_000_000),
                ("d2", 3, T0 + 200_000_000),
            ]
            enu = [Polygon(_enu(g.exterior[:, 1::-1]), [_enu(h[:, 1::-1]) for h in g.holes]) for g in st.polygons]
            assert sorted(len(g.holes) for g in st.polygons) == [0, 1]
            _same_map(enu, [CROWD_D1, CROWD_D2])
        assert queried.version == final.version >= 1
        # the files, written on the way out, hold the final state
        assert (stopped.version, stopped.area_m2) == (final.version, final.area_m2)
        regions = check_kml((tmp_path / "crowd.kml").read_text(), AREA, ["d1", "d2"])
        assert len(regions) == 2 and sorted(len(p.interiors) for p in regions) == [0, 1]
        _same_map(regions, [CROWD_D1, CROWD_D2])
        polys, props = check_geojson((tmp_path / "crowd.geojson").read_text(), "crowd", ["d1", "d2"])
        _same_map(polys, [CROWD_D1, CROWD_D2])
        assert props["version"] == final.version and props["area_m2"] == pytest.approx(AREA, abs=1.0)
        cover, _ = check_geojson((tmp_path / "crowd.coverage.geojson").read_text(), "crowd", [])
        _same_map(cover, [VIEW_D1, VIEW_D2])

    asyncio.run(main())


def test_the_final_files_hold_the_final_map_whatever_the_intervals(endpoint: str, tmp_path: Path) -> None:
    # files may be rewritten at every frame, the map is put only at start and on the way out: the
    # second run starts with d1's recovered map out at once, then adds d2's frames
    msgs = _frames()
    d1 = [r for r in msgs if r.drone == "d1"]
    d2 = [r for r in msgs if r.drone == "d2"]

    async def run_once(feed: list[Regions]) -> None:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of(), Progress)
            mapper = Mapper(_settings(tmp_path, publish_interval_s=3600.0, write_interval_s=1e-6))
            async with running(mapper, peer_cfg(endpoint, first=False)):
                assert await client.wait_alive(["mapper"], timeout=10.0) == set()
                for k in range(len(feed)):
                    await _publish(client, feed[k : k + 1])
                    await progress.until(_all_done(feed[: k + 1]))
        finally:
            await client.close()

    async def main() -> None:
        await run_once(d1)
        polys, props = check_geojson((tmp_path / "crowd.geojson").read_text(), "crowd", ["d1"])
        _same_map(polys, [CROWD_D1])
        await run_once(d2)
        polys, props = check_geojson((tmp_path / "crowd.geojson").read_text(), "crowd", ["d1", "d2"])
        assert props["sources"] == [
            {"drone": "d1", "frames": 3, "last_stamp_ns": T0 + 200_000_000},
            {"drone": "d2", "frames": 3, "last_stamp_ns": T0 + 200_000_000},
        ]
        _same_map(polys, [CROWD_D1, CROWD_D2])
        check_kml((tmp_path / "crowd.kml").read_text(), AREA, ["d1", "d2"])

    asyncio.run(main())


def _bad_messages() -> list[tuple[str, bytes, str]]:
    """(key, payload, the reason the mapper counts) of messages it must drop."""
    good = msgpack.unpackb(encode(_regions("d1", 50, [CROWD_D1], VIEW_D1)))
    key = KEYS.regions("d1", "crowd")

    def wire(**change: object) -> bytes:
        return bytes(msgpack.packb({**good, **change}))

    lat91 = [[91.0, 22.95, 35.0], [40.63, 22.951, 35.0], [40.631, 22.95, 35.0]]
    nan = [[math.nan, 22.95, 35.0], [40.63, 22.951, 35.0], [40.631, 22.95, 35.0]]
    return [
        (key, wire(seq=51, confidence="high"), "type"),
        (key, wire(seq=52, polygons=[{"exterior": lat91, "holes": []}]), "range"),
        (key, wire(seq=53, footprint=[{"exterior": nan, "holes": []}]), "range"),
        (key, wire(seq=54, v=2), "version"),
        (KEYS.regions("d2", "crowd"), wire(seq=55), "key_mismatch"),
        (KEYS.regions("d1", "people"), wire(seq=56), "key_mismatch"),
        (key, wire(seq=57, polygons="everywhere"), "type"),
        (key, b"\xc1\x00 this is not msgpack", "not_msgpack"),
        (key, bytes(msgpack.packb([1, 2, 3])), "type"),
        ("semmap/map/semantic/crowd/regions", wire(seq=58, drone="map"), "key"),
        (key, wire(seq=59, stamp_ns=2**64 - 1), "range"),  # a stamp no Progress record can carry
        (key, wire(seq=2**64 - 1), "range"),
        (f"{KEYS.root}/d1/semantic/{'x' * 65}/regions", wire(seq=60, label="x" * 66), "key"),  # names are <= 64
    ]


def test_bad_messages_are_counted_and_dropped_and_good_ones_between_them_get_through(
    endpoint: str, tmp_path: Path
) -> None:
    msgs = _frames()
    bad = _bad_messages()

    async def main() -> None:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of(), Progress)
            maps = Collector(client, KEYS.map("crowd"), MapState)
            mapper = Mapper(_settings(tmp_path))
            async with running(mapper, peer_cfg(endpoint, first=False)):
                assert await client.wait_alive(["mapper"], timeout=10.0) == set()
                for k, r in enumerate(msgs):  # a bad one after every good one, the rest at the end
                    await _publish(client, [r])
                    for key, payload, _ in bad[k :: len(msgs)]:
                        assert await client.wait_matching(key, timeout=10.0)
                        client.put_bytes(key, payload, Qos.DATA)
                sentinel = _regions("d2", 99, [], VIEW_D2)
                await _publish(client, [sentinel])  # the intake is FIFO: once it is done, all are
                await progress.until(_all_done([*msgs, sentinel]))
                final = (await maps.until(lambda s: _complete(s[-1], {"d1": 3, "d2": 4}) if s else False))[-1]
        finally:
            await client.close()
        reasons: dict[str, int] = {}
        for _, _, reason in bad:
            reasons[reason] = reasons.get(reason, 0) + 1
        assert {r: mapper.counters.get(f"regions.dropped.{r}") for r in reasons} == reasons
        assert mapper.counters.total("regions.dropped") == len(bad)
        assert mapper.counters.get("regions.accepted") == len(msgs) + 1
        assert mapper.counters.get("progress.unreportable") == 3  # the stamp, seq and label no Progress can carry
        # a message that names its drone and frame is answered with why it was dropped
        dropped = {(p.drone, p.seq): p.status for p in progress.messages if not p.ok}
        assert dropped == {("d1", 51): "type", ("d1", 52): "range", ("d1", 53): "range", ("d1", 54): "version",
                           ("d1", 55): "key_mismatch", ("d1", 56): "key_mismatch", ("d1", 57): "type"}  # fmt: skip
        assert final.area_m2 == pytest.approx(AREA, abs=1.0)  # d2's last frame saw no crowd
        assert len(list(mapper.journal)) == len(msgs) + 1  # only the good ones are journaled

    asyncio.run(main())


def test_a_restarted_mapper_recovers_its_map_from_snapshot_and_journal(endpoint: str, tmp_path: Path) -> None:
    # the 7th frame looks somewhere new and adds 200 m2; with a snapshot every 3 records the
    # state is 2 snapshots and a journal of 1 record when the mapper stops
    msgs = _frames() + [_regions("d1", 3, [box(-100, 0, -80, 10)], box(-150, -50, -50, 50))]

    async def run_once(instance: str, feed: list[Regions]) -> tuple[MapState | None, Mapper]:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of(), Progress)
            mapper = Mapper(_settings(tmp_path, snapshot_every=3))
            task = asyncio.create_task(serve(mapper, peer_cfg(endpoint, first=False, instance=instance)))
            assert await client.wait_alive(["mapper"], timeout=10.0) == set()
            replies = await client.get(KEYS.map("crowd") + "?format=msgpack", timeout=10.0)
            recovered = decode(replies[0][1], MapState) if replies else None
            await _publish(client, feed)
            await progress.until(_all_done(feed))
            os.kill(os.getpid(), signal.SIGTERM)  # serve's handler: drain, final files, exit 0
            assert await asyncio.wait_for(task, 20.0) == 0
        finally:
            await client.close()
        return recovered, mapper

    async def main() -> None:
        nothing, first = await run_once("m1", msgs)
        assert nothing is None  # a fresh folder: no map to answer with yet
        assert sorted(p.name for p in (tmp_path / "state").iterdir()) == [
            "journal-000001.log", "journal-000002.log", "snapshot-000001.npz", "snapshot-000002.npz"
        ]  # fmt: skip
        before = first.maps["crowd"].published
        assert before is not None and before.area_m2 == pytest.approx(AREA + 200.0, abs=1.0)
        recovered, second = await run_once("m2", [])
        assert recovered is not None
        assert (recovered.version, recovered.sources, recovered.fusion) == (before.version, before.sources, "evidence")
        assert recovered.area_m2 == pytest.approx(before.area_m2, abs=1e-6)
        for a, b in zip(recovered.polygons, before.polygons, strict=True):
            np.testing.assert_allclose(a.exterior, b.exterior, atol=1e-9)
        assert second.counters.get("regions.accepted") == 0
        # the saved state is refused, never misread, by a mapper fusing another way
        for other, refusal in (({"fusion": "union"}, "evidence map; this mapper fuses by union"),
                               ({"cell_m": 2.0}, "cell_m 1.0; this mapper has cell_m 2.0")):  # fmt: skip
            refused = Mapper(_settings(tmp_path, **other))
            with pytest.raises(ValueError, match=refusal):
                await refused.warm_up()
            refused.journal.close()
        # and it goes on from there: one more frame is added to the recovered map
        more = [_regions("d2", 3, [CROWD_D2], VIEW_D2)]
        _, third = await run_once("m3", more)
        after = third.maps["crowd"].published
        assert after is not None
        assert {s.drone: s.frames for s in after.sources} == {"d1": 4, "d2": 4}

    asyncio.run(main())


async def _map_and_stop(endpoint: str, out: Path, instance: str, feed: list[Regions], snapshot_every: int) -> Mapper:
    """A mapper on ``out`` (its journal kept there) fed ``feed`` until it reported every frame, stopped."""
    client = await Bus.open(peer_cfg(endpoint, first=True))
    try:
        progress = Collector(client, KEYS.progress_of(), Progress)
        mapper = Mapper(_settings(out, snapshot_every=snapshot_every))
        async with running(mapper, peer_cfg(endpoint, first=False, instance=instance)):
            assert await client.wait_alive(["mapper"], timeout=10.0) == set()
            await _publish(client, feed)
            await progress.until(lambda got: len(got) == len(feed))
        return mapper
    finally:
        await client.close()


def _with_version(meta: Any, version: str) -> Any:
    """The snapshot's meta with each label's version written as ``version``."""
    text, n = re.subn(r'"version": \d+', f'"version": {version}', str(meta))
    assert n == 1, str(meta)
    return np.array(text)


@pytest.mark.parametrize(
    ("member", "damage"),
    [("crowd.logodds", lambda a: a.ravel()),  # the evidence raster, flattened
     ("crowd.coverage", lambda a: a.astype(np.float64)),  # WKB of another dtype
     ("extent", lambda a: a[:3]),
     ("frames/d1/crowd", lambda a: a[:, :1]),
     # the meta's JSON nested past the parser's depth (a RecursionError), and a version of 1e999 (int(inf):
     # an OverflowError): until 2026-12-24 neither was a SnapshotError, and the mapper stopped at warm-up
     ("meta", lambda a: np.array("[" * 100_000 + "]" * 100_000)),
     ("meta", lambda a: _with_version(a, "1e999"))],
)  # fmt: skip
def test_a_snapshot_whose_arrays_pass_their_crc_but_have_the_wrong_shape_is_passed_over_for_an_older_one(
    endpoint: str, tmp_path: Path, caplog: pytest.LogCaptureFixture, member: str, damage: Callable[[Any], Any]
) -> None:
    """A snapshot whose members pass their CRCs but hold an array of the wrong shape or dtype (a
    writer's bug) is reported and an older one taken, as one failing its
    CRC is: here the mapper wrote snapshot 2 (snapshot 1 and its journal stay beside it) and took
    one more frame (in journal 2); the map recovered from snapshot 1 and both journals is the map
    it had. Until 2026-12-24 such a snapshot
    stopped the mapper at warm-up (frames, coverage), or was taken and broke it later (the raster)
    or held a wrong extent."""
    msgs = _frames()
    state = tmp_path / "state"

    def run_once(instance: str, feed: list[Regions]) -> Mapper:
        return asyncio.run(_map_and_stop(endpoint, tmp_path, instance, feed, snapshot_every=3))

    run_once("m1", msgs[:3])  # snapshot 1, and its journal, empty
    more = _regions("d1", 3, [box(-100, 0, -80, 10)], box(-150, -50, -50, 50))  # 200 m2 more
    first = run_once("m2", [*msgs[3:], more])  # 3 records in journal 1, snapshot 2, 1 record
    assert sorted(p.name for p in state.iterdir()) == [
        "journal-000001.log", "journal-000002.log", "snapshot-000001.npz", "snapshot-000002.npz"
    ]  # fmt: skip
    path = state / "snapshot-000002.npz"
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays[member] = damage(arrays[member])
    np.savez(path, **arrays)  # with the CRCs of what it holds now
    with caplog.at_level(logging.WARNING, logger="services.mapper.service"):
        second = run_once("m3", [])
    assert f"snapshot 2 unusable ({member} must be " in caplog.text
    assert second.counters.get("journal.repairs") == 1 and first.counters.get("journal.repairs") == 0
    assert second.counters.get("journal.snapshots_unusable") == 1  # until 2026-12-24 logged, not counted apart
    assert first.counters.get("journal.snapshots_unusable") == 0
    before, after = first.maps["crowd"], second.maps["crowd"]
    assert before.published is not None and after.published is not None
    assert (after.version, after.sources) == (before.version, before.sources) and after.version >= 1
    assert after.published.area_m2 == pytest.approx(AREA + 200.0, abs=1.0)
    assert after.published.area_m2 == pytest.approx(before.published.area_m2, abs=1e-6)
    assert isinstance(after.fusion, EvidenceFusion) and isinstance(before.fusion, EvidenceFusion)
    np.testing.assert_array_equal(after.fusion.logodds, before.fusion.logodds)
    assert second.extent is not None and first.extent is not None
    np.testing.assert_array_equal(second.extent, first.extent)
    assert {k: a.frames().tolist() for k, a in second.seen.items()} == {
        k: a.frames().tolist() for k, a in first.seen.items()
    }


def test_every_accepted_frame_counts_in_the_sources_even_one_that_saw_no_ground(endpoint: str, tmp_path: Path) -> None:
    blind = Regions(drone="d0", seq=0, stamp_ns=T0, label="crowd", polygons=(), footprint=(), confidence=0.0)
    msgs = [blind, *_frames()]

    async def main() -> MapState:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of(), Progress)
            maps = Collector(client, KEYS.map("crowd"), MapState)
            async with running(Mapper(_settings(tmp_path)), peer_cfg(endpoint, first=False)):
                assert await client.wait_alive(["mapper"], timeout=10.0) == set()
                await _publish(client, msgs)
                await progress.until(_all_done(msgs))
                return (await maps.until(lambda s: bool(s) and _complete(s[-1], {"d0": 1, "d1": 3, "d2": 3})))[-1]
        finally:
            await client.close()

    final = asyncio.run(main())
    assert final.area_m2 == pytest.approx(AREA, abs=1.0)


def test_a_whole_journal_record_that_is_not_regions_is_skipped_and_the_rest_recovered(
    endpoint: str, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A record that passes its CRC but does not decode as Regions (a bug's, or another schema's) is
    skipped, logged and counted, and the records after it are applied, as for a record failing its
    CRC inside the journal. Until 2026-12-24 it stopped the mapper at warm-up."""
    msgs = _frames()

    def run_once(instance: str, feed: list[Regions]) -> Mapper:  # no snapshot: every record in the journal
        return asyncio.run(_map_and_stop(endpoint, tmp_path, instance, feed, snapshot_every=1000))

    run_once("m1", msgs[:3])
    journal = Journal(tmp_path / "state", fsync=False)
    assert len(journal.recover()[1]) == 3
    journal.append(msgpack.packb({"kind": "regions", "drone": "d1"}))  # whole, with its CRC; not a Regions
    journal.close()
    with caplog.at_level(logging.WARNING, logger="services.mapper.service"):
        second = run_once("m2", msgs[3:])
    assert "journal: record 4 after the snapshot is not a Regions message (" in caplog.text
    assert second.counters.get("journal.repairs") == 1
    m = second.maps["crowd"]
    assert m.published is not None and m.published.area_m2 == pytest.approx(AREA, abs=1.0)
    assert {s.drone: s.frames for s in m.published.sources} == {"d1": 3, "d2": 3}
