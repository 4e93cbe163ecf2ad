"""The ground station: follows the maps and keeps local files up to date.

At start it asks the mapper for the current maps (``<root>/map/*?format=msgpack``), so it can join
late; then every MapState put on ``<root>/map/<label>`` updates ``<label>.kml``,
``<label>.geojson`` and ``preview.png`` (every label, with the bundle's truth when a bundle is
given, over its overview, or without one beside the flight track of its telemetry). MapState
carries the map's polygons only, not its coverage (the footprints' union, which the mapper writes
to ``<label>.coverage.geojson``), so this preview cannot show where the drone has looked. Files are
written atomically; an older state than the one shown is ignored.

``live.kml`` is what a user opens in Google Earth, written at start, before any map: one
NetworkLink to ``live-maps.kml``, which holds a NetworkLink per label's file; Google Earth reloads
both every ``refresh_s`` seconds. Google Earth reads the file it was given once, so a label that
appears after it was opened shows only through that second file (a ``live.kml`` of the labels'
links itself, as before, showed none before the first map and never a later label). The labels of
``labels`` get an empty map file at start when they have none yet, so their links resolve.
"""

from __future__ import annotations

import asyncio
import logging
import time
from pathlib import Path

import cv2
import simplekml
from shapely.geometry import LineString, Polygon

from common import files
from common.bus import Delivery, Intake, Overflow
from common.counters import Counters
from common.limits import MAX_LABELS, NameLimit
from common.mapfiles import areas_m2, geo_to_lonlat, geojson_text, kml_document, kml_text, write_atomic
from common.messages import MapState, MessageError, decode
from common.runtime import Context

from .preview import MAP_COLOURS, TRACK, TRUTH, Background, Layer, bundle_track, draw_preview
from .settings import LIVE, LIVE_MAPS, RESERVED_LABELS, GroundStationSettings

__all__ = ["GroundStation", "live_kml", "live_maps_kml", "make"]

log = logging.getLogger(__name__)


def _network_links(name: str, targets: list[tuple[str, str]], refresh_s: float) -> str:
    kml = simplekml.Kml(name=name)
    for title, href in targets:
        link = kml.newnetworklink(name=title)
        link.link.href = href
        link.link.refreshmode = simplekml.RefreshMode.oninterval
        link.link.refreshinterval = refresh_s
    return kml_document(kml)


def live_kml(refresh_s: float) -> str:
    """``live.kml``: one NetworkLink to ``live-maps.kml``, reloaded every ``refresh_s`` seconds."""
    return _network_links("semmap live", [("semmap maps", LIVE_MAPS)], refresh_s)


def live_maps_kml(labels: list[str], refresh_s: float) -> str:
    """``live-maps.kml``: a NetworkLink per label's file, each reloaded every ``refresh_s`` seconds."""
    return _network_links("semmap maps", [(f"semmap {label}", f"{label}.kml") for label in labels], refresh_s)


class GroundStation:
    name = "groundstation"

    def __init__(self, settings: GroundStationSettings) -> None:
        self.s = settings
        self.counters = Counters()
        self.out = Path(settings.out)
        # files and a preview layer per label: of at most MAX_LABELS labels (and every one asked for)
        self.labels = NameLimit(self.name, "label", MAX_LABELS, self.counters)
        for label in settings.labels:
            self.labels.add(label)
        self.states: dict[str, MapState] = {}
        self.background: Background | None = None
        self.truth: list[Polygon] = []
        self.track: LineString | None = None  # the bundle's flight, drawn where it has no overview
        self._links: list[str] = []
        self._preview_failing = False  # the last preview's PNG encoding failed

    async def warm_up(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        files.remove_stale_temporaries(self.out)  # of a ground station killed mid-write
        # what a user opens, there before the first map (the labels' links come in live-maps.kml)
        write_atomic(self.out / LIVE, live_kml(self.s.refresh_s))
        for label in self.s.labels:  # the links of the labels asked for resolve before their maps come
            if not (self.out / f"{label}.kml").exists():
                write_atomic(self.out / f"{label}.kml", kml_text(label, [], [], (), 0, "(no map yet)"))
        self._write_links(sorted(self.s.labels))
        if not self.s.bundle:
            return
        from common.bundle import load_bundle
        from common.sim.score import read_regions

        b = load_bundle(self.s.bundle)
        if b.overview is not None and b.overview_extent is not None:
            self.background = Background.from_file(b.overview, b.origin, b.overview_extent)
        if self.background is None:
            self.track = bundle_track(b)
        if b.truth is not None:
            self.truth = read_regions(b.truth)

    def _wanted(self, label: str) -> bool:
        return not self.s.labels or label in self.s.labels

    def _on_state(self, payload: bytes) -> None:
        try:
            st = decode(payload, MapState)
        except MessageError as err:
            self.counters.inc(f"maps.dropped.{err.reason}")
            log.warning("map state dropped: %s", err)
            return
        if not self._wanted(st.label):
            return
        if st.label in RESERVED_LABELS:  # its files would overwrite the ground station's own
            self.counters.inc("maps.dropped.reserved_label")
            log.warning("map state of label %r dropped: the name is the ground station's own file", st.label)
            return
        if not self.labels.admit(st.label, "maps"):
            return
        old = self.states.get(st.label)
        # the mapper stamps every state with its wall clock: a newer stamp is a newer state, also
        # from a mapper restarted without its journal (whose versions start again)
        if old is not None and st.stamp_ns <= old.stamp_ns:
            self.counters.inc("maps.stale")
            return
        self.states[st.label] = st
        self.counters.inc("maps.accepted")
        self._write(st)

    def _write(self, st: MapState) -> None:
        polys = geo_to_lonlat(st.polygons)
        areas = areas_m2(polys)
        try:
            write_atomic(self.out / f"{st.label}.geojson", geojson_text(st.label, polys, areas, st.sources,
                                                                        st.version, st.fusion))  # fmt: skip
            write_atomic(self.out / f"{st.label}.kml", kml_text(st.label, polys, areas, st.sources, st.version,
                                                                st.fusion))  # fmt: skip
            self._write_links(sorted({*self._links, *self.states}))
            if self.s.preview:
                self._preview()
        except OSError as err:
            self.counters.inc("files.failed")
            log.error("could not write the ground station's files (kept the last good ones): %s", err)

    def _write_links(self, labels: list[str]) -> None:
        if labels != self._links or not (self.out / LIVE_MAPS).exists():
            write_atomic(self.out / LIVE_MAPS, live_maps_kml(labels, self.s.refresh_s))
            self._links = labels

    def _preview(self) -> None:
        layers = []
        if self.track is not None:
            layers.append(Layer([self.track], TRACK, "flight"))
        if self.truth:
            layers.append(Layer(self.truth, TRUTH, "truth"))
        for i, (label, st) in enumerate(sorted(self.states.items())):
            layers.append(Layer(geo_to_lonlat(st.polygons), MAP_COLOURS[i % len(MAP_COLOURS)], f"semmap {label}"))
        img = draw_preview(layers, background=self.background, size=self.s.preview_size,
                           title=time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()))  # fmt: skip
        ok, buf = cv2.imencode(".png", img)
        if not ok:  # the last good picture stays; one warning until a picture is written again
            self.counters.inc("preview.failed")
            if not self._preview_failing:
                h, w = img.shape[:2]
                log.warning("could not encode the preview as PNG (%dx%d): kept the last one", w, h)
            self._preview_failing = True
            return
        self._preview_failing = False
        # a picture to look at, rewritten at every refresh: not fsynced
        files.write_atomic(self.out / "preview.png", buf.tobytes(), fsync=False)

    async def run(self, ctx: Context) -> None:
        bus, keys = ctx.bus, ctx.bus.keys
        intake = Intake("maps", 64, Overflow.DROP_OLDEST, self.counters, group=lambda d: d.key)
        bus.subscribe(keys.all_maps, intake)
        # a mapper declares its queryable before its liveliness token: once the token is seen here,
        # the query reaches it (a query sent as the session connects could miss it)
        if await bus.wait_alive(["mapper"], timeout=self.s.query_timeout_s):
            log.info("no mapper alive after %.0f s: joining without the current maps", self.s.query_timeout_s)
        try:
            replies = await bus.get(keys.all_maps + "?format=msgpack", timeout=self.s.query_timeout_s)
        except RuntimeError as err:
            log.warning("start-up query of the maps failed: %s", err)
            replies = []
        for _, payload in replies:
            self._on_state(payload)
        log.info("ground station joined with %d maps", len(self.states))
        ctx.ready()
        stop = asyncio.create_task(ctx.stopping.wait())
        try:
            while True:
                get = asyncio.create_task(intake.get())
                done, _ = await asyncio.wait({get, stop}, return_when=asyncio.FIRST_COMPLETED)
                if get not in done:
                    get.cancel()
                    break
                item: Delivery | None = get.result()
                if item is None:
                    break
                await asyncio.to_thread(self._on_state, item.payload)
            while (item := intake.get_nowait()) is not None:
                self._on_state(item.payload)
        finally:
            stop.cancel()


def make(settings: GroundStationSettings) -> GroundStation:
    return GroundStation(settings)
