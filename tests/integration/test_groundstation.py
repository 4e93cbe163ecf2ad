"""The ground station on real Zenoh peers: it joins a running mapper late, follows its MapState
updates, ignores stale and bad ones, and keeps its files (``<label>.kml``, ``<label>.geojson``,
``live.kml``, ``preview.png``) up to date."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import xml.etree.ElementTree as ET
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
from shapely.geometry import Polygon, box

from common.bus import Bus, Qos
from common.messages import MapState, Progress, Regions, encode
from services.groundstation.preview import MAP_COLOURS
from services.groundstation.service import GroundStation
from services.groundstation.settings import GroundStationSettings
from services.mapper.service import Mapper
from services.mapper.settings import MapperSettings

from .conftest import peer_cfg
from .helpers import TIMEOUT_S, Collector, running
from .test_mapper import KEYS, KML, T0, _geo  # the same map frame and polygons as the mapper's tests


def _regions(drone: str, seq: int, crowd: Polygon, view: Polygon) -> Regions:
    return Regions(drone=drone, seq=seq, stamp_ns=T0 + seq, label="crowd", polygons=(_geo(crowd),),
                   footprint=(_geo(view),), confidence=0.9)  # fmt: skip


D1 = [_regions("d1", k, box(0, 0, 30, 20), box(-50, -50, 50, 50)) for k in range(2)]  # 600 m2
D2 = [_regions("d2", k, box(100, 0, 110, 40), box(60, -50, 160, 50)) for k in range(2)]  # 400 m2


def _geojson(path: Path) -> dict[str, object]:
    doc = json.loads(path.read_text())
    assert doc["type"] == "FeatureCollection"
    return doc["properties"]  # type: ignore[no-any-return]


def _links(path: Path) -> list[tuple[str, str, str, float]]:
    root = ET.fromstring(path.read_text())
    assert root.tag == f"{KML}kml"
    out = []
    for nl in root.iter(f"{KML}NetworkLink"):
        link = nl.find(f"{KML}Link")
        assert link is not None
        interval = float(link.findtext(f"{KML}refreshInterval") or "nan")
        out.append((nl.findtext(f"{KML}name") or "", link.findtext(f"{KML}href") or "",
                    link.findtext(f"{KML}refreshMode") or "", interval))  # fmt: skip
    return out


def _has_colour(img: np.ndarray, bgr: tuple[int, int, int]) -> bool:
    return bool(np.any(np.all(np.abs(img.astype(int) - bgr) <= 30, axis=-1)))


def _stamp(st: MapState) -> tuple[str, int, int]:
    return st.label, st.version, st.stamp_ns


class Watch:
    """Tells when the ground station has handled another map state (start-up or subscription), and
    which states its files showed once it had."""

    def __init__(self, gs: GroundStation) -> None:
        self.handled = 0
        self.shown: dict[str, tuple[str, int, int]] = {}
        self.event = asyncio.Event()
        loop = asyncio.get_running_loop()
        handle = gs._on_state

        def on_state(payload: bytes) -> None:  # called on a worker thread
            handle(payload)
            shown = {label: _stamp(st) for label, st in gs.states.items()}
            loop.call_soon_threadsafe(self._bump, shown)

        gs._on_state = on_state  # type: ignore[method-assign]

    def _bump(self, shown: dict[str, tuple[str, int, int]]) -> None:
        self.handled += 1
        self.shown = shown
        self.event.set()

    async def until(self, done: Callable[[], bool]) -> None:
        async with asyncio.timeout(TIMEOUT_S):
            while not done():
                self.event.clear()
                await self.event.wait()


async def _feed(client: Bus, progress: Collector[Progress], msgs: list[Regions]) -> None:
    for r in msgs:
        key = KEYS.regions(r.drone, r.label)
        assert await client.wait_matching(key, timeout=TIMEOUT_S)
        client.put(key, r)
    want = {(r.drone, r.seq) for r in msgs}
    await progress.until(lambda got: want <= {(p.drone, p.seq) for p in got if p.ok})


def test_the_ground_station_joins_late_follows_the_map_and_ignores_stale_states(endpoint: str, tmp_path: Path) -> None:
    gs_out = tmp_path / "gs"

    async def main() -> None:
        client = await Bus.open(peer_cfg(endpoint, first=True))
        try:
            progress = Collector(client, KEYS.progress_of(), Progress)
            maps = Collector(client, KEYS.map("crowd"), MapState)
            mapper = Mapper(MapperSettings(out=str(tmp_path / "mapper"), fsync=False, publish_interval_s=0.05))
            async with running(mapper, peer_cfg(endpoint, first=False, instance="m1")):
                await _feed(client, progress, D1)
                first = (await maps.until(lambda s: bool(s) and s[-1].sources[0].frames == 2))[-1]
                assert first.area_m2 == pytest.approx(600.0, abs=1.0)

                # the ground station comes up after the map is made: its start-up query gets it
                gs = GroundStation(GroundStationSettings(out=str(gs_out), refresh_s=7.5, preview_size=300))
                watch = Watch(gs)
                async with running(gs, peer_cfg(endpoint, first=False, instance="gs1")):
                    assert await client.wait_alive(["groundstation"], timeout=TIMEOUT_S) == set()
                    assert gs.states["crowd"].version == first.version  # handled before it was ready
                    props = _geojson(gs_out / "crowd.geojson")
                    assert (props["version"], props["area_m2"]) == (first.version, pytest.approx(600.0, abs=1.0))
                    assert _links(gs_out / "live.kml") == [("semmap maps", "live-maps.kml", "onInterval", 7.5)]
                    assert _links(gs_out / "live-maps.kml") == [("semmap crowd", "crowd.kml", "onInterval", 7.5)]
                    img = cv2.imread(str(gs_out / "preview.png"))
                    assert img is not None and img.shape == (300, 300, 3)
                    assert _has_colour(img, MAP_COLOURS[0])  # the crowd map's outline

                    # it follows the map as the mapper updates it
                    await _feed(client, progress, D2)
                    final = (await maps.until(lambda s: len(s[-1].sources) == 2 and s[-1].sources[1].frames == 2))[-1]
                    await watch.until(lambda: watch.shown.get("crowd") == _stamp(final))
                    kml = (gs_out / "crowd.kml").read_text()
                    props = _geojson(gs_out / "crowd.geojson")
                    assert props["version"] == final.version
                    assert props["area_m2"] == pytest.approx(1000.0, abs=1.0)
                    assert [s["drone"] for s in props["sources"]] == ["d1", "d2"]  # type: ignore[attr-defined]
                    root = ET.fromstring(kml)
                    assert len([m for m in root.iter(f"{KML}Placemark")]) == 2

                    # an older state (put late, or by a second mapper that is behind), a same-version
                    # state with an older stamp and garbage change nothing
                    n = watch.handled
                    replay = dataclasses.replace(final, stamp_ns=final.stamp_ns - 1)
                    for payload in (encode(first), encode(replay), b"\x00garbage"):
                        client.put_bytes(KEYS.map("crowd"), payload, Qos.CONTROL)
                    # a state of a new label
                    other = MapState(label="smoke", version=1, stamp_ns=final.stamp_ns, area_m2=0.0,
                                     polygons=(_geo(box(-20, -20, -10, -10)),), sources=first.sources)  # fmt: skip
                    assert await client.wait_matching(KEYS.map("smoke"), Qos.CONTROL, timeout=TIMEOUT_S)
                    client.put(KEYS.map("smoke"), other, Qos.CONTROL)
                    # and one from a publisher that does not clean its polygons: two overlapping bow ties
                    ties = tuple(_geo(Polygon([(x, 0), (x + 10, 10), (x + 10, 0), (x, 10), (x, 0)])) for x in (0, 5))
                    glitch = MapState(label="glitch", version=1, stamp_ns=final.stamp_ns, area_m2=0.0, polygons=ties,
                                      sources=())  # fmt: skip
                    assert await client.wait_matching(KEYS.map("glitch"), Qos.CONTROL, timeout=TIMEOUT_S)
                    client.put(KEYS.map("glitch"), glitch, Qos.CONTROL)
                    await watch.until(lambda: watch.handled == n + 5)
                    assert (gs_out / "glitch.kml").is_file() and (gs_out / "glitch.geojson").is_file()
                    assert gs.counters.get("maps.stale") == 2
                    assert gs.counters.get("maps.dropped.not_msgpack") == 1
                    # every state is counted once: taken, stale or dropped; the subscription's are
                    # "received" (all but the one the start-up query got)
                    c = gs.counters
                    assert c.get("maps.accepted") + c.get("maps.stale") + c.total("maps.dropped") == watch.handled
                    assert c.get("maps.received") == watch.handled - 1
                    assert _stamp(gs.states["crowd"]) == _stamp(final)
                    assert (gs_out / "crowd.kml").read_text() == kml
                    assert _geojson(gs_out / "smoke.geojson")["area_m2"] == pytest.approx(100.0, abs=0.5)
                    # the labels that came after live.kml was opened show through live-maps.kml
                    assert _links(gs_out / "live.kml") == [("semmap maps", "live-maps.kml", "onInterval", 7.5)]
                    assert _links(gs_out / "live-maps.kml") == [
                        ("semmap crowd", "crowd.kml", "onInterval", 7.5),
                        ("semmap glitch", "glitch.kml", "onInterval", 7.5),
                        ("semmap smoke", "smoke.kml", "onInterval", 7.5),
                    ]
                    img = cv2.imread(str(gs_out / "preview.png"))
                    assert img is not None and _has_colour(img, MAP_COLOURS[0]) and _has_colour(img, MAP_COLOURS[1])
        finally:
            await client.close()

    asyncio.run(main())


def test_the_ground_station_writes_the_mapper_s_files_to_the_byte(tmp_path: Path) -> None:
    """The same map, two writers: the mapper measured a region's area on its metric polygon, the
    ground station on the WGS84 one it was sent, so their GeoJSON said 589.0 and 588.99 m2 (found in
    a new user's demo run). Both now measure the polygon the MapState carries."""
    mapper = Mapper(MapperSettings(out=str(tmp_path / "mapper"), fsync=False, journal=False))
    tilted = Polygon([(3.3, 1.7), (41.9, 12.2), (30.1, 48.6), (-7.4, 33.3)])  # a region that is no box
    for k, r in enumerate([_regions("d1", 0, tilted, box(-60, -60, 60, 60)), *D2]):
        mapper._apply(dataclasses.replace(r, seq=k))
    mapper._flush(None, force=True)
    state = mapper.maps["crowd"].published
    assert state is not None
    gs = GroundStation(GroundStationSettings(out=str(tmp_path / "gs"), preview=False))
    (tmp_path / "gs").mkdir()
    gs._on_state(encode(state))
    for name in ("crowd.geojson", "crowd.kml"):
        assert (tmp_path / "gs" / name).read_text() == (tmp_path / "mapper" / name).read_text(), name
    assert state.area_m2 == pytest.approx(_geojson(tmp_path / "gs" / "crowd.geojson")["area_m2"], abs=0.005)


def test_a_preview_that_does_not_encode_keeps_the_last_one_and_is_counted_and_logged_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """The PNG encoder failing (cv2.imencode says False) left the last preview without a word or a
    count; the maps' own files are written all the same."""
    mapper = Mapper(MapperSettings(out=str(tmp_path / "mapper"), fsync=False, journal=False))
    states = []
    for k, r in enumerate([*D1, *D2]):
        mapper._apply(dataclasses.replace(r, seq=k))
        mapper._flush(None, force=True)
        states.append(mapper.maps["crowd"].published)
    out = tmp_path / "gs"
    out.mkdir()
    gs = GroundStation(GroundStationSettings(out=str(out), preview_size=200))
    gs._on_state(encode(states[0]))
    first = (out / "preview.png").read_bytes()
    encode_png = cv2.imencode
    monkeypatch.setattr(cv2, "imencode", lambda ext, img, *a: (False, None))
    for st in states[1:3]:
        gs._on_state(encode(st))
    assert gs.counters.get("preview.failed") == 2 and (out / "preview.png").read_bytes() == first
    assert _geojson(out / "crowd.geojson")["version"] == states[2].version  # the map went on
    assert [r.message for r in caplog.records].count(
        "could not encode the preview as PNG (200x200): kept the last one"
    ) == 1, caplog.text
    monkeypatch.setattr(cv2, "imencode", encode_png)
    gs._on_state(encode(states[3]))
    assert (out / "preview.png").read_bytes() != first and gs.counters.get("preview.failed") == 2
