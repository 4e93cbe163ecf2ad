"""The map manager service: Regions of every drone -> one fused map per label.

For each Regions message: check it, acknowledge it without fusing it again if its seq and stamp
were applied before (``applied.py``), write it to the journal (on disk before anything else), fuse
it (``fusion.py``) in the local metric frame (the configured origin, or by default the first
region's first vertex, so a mapper needs no setup for any drone), and report Progress. On change,
at most every ``publish_interval_s``, the map is put on ``<root>/map/<label>`` as MapState; at most
every ``write_interval_s`` ``<label>.kml``, ``<label>.geojson`` and ``<label>.coverage.geojson``
are rewritten atomically. Queries on ``<root>/map/<label>?format=msgpack|geojson|kml`` answer the
last published state. On shutdown the queue is drained and the final state published and written.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
from numpy.typing import NDArray
from shapely.geometry import Polygon

from common.bus import Delivery, Intake, Overflow, Qos
from common.counters import Counters
from common.documents import json_loads
from common.files import remove_stale_temporaries
from common.geodesy import GeoOrigin
from common.geopolygons import enu_to_lonlat
from common.keys import KeyExprError, Keys, check_name, intersects
from common.limits import MAX_DRONES, MAX_LABELS, NameLimit, admit_all
from common.mapfiles import areas_m2, geojson_text, kml_text, write_atomic
from common.messages import GeoPolygon, MapState, MessageError, Progress, Regions, Source, decode, encode
from common.runtime import Context
from services.refused import notify_refused, notify_room

from .applied import Applied
from .fusion import Fusion, make_fusion
from .journal import Journal, SnapshotError
from .settings import MapperSettings

__all__ = ["Mapper", "make"]

log = logging.getLogger(__name__)
RETRY_S = 1.0  # how often updates that could not be journaled (a full disk) are tried again


@dataclass
class LabelMap:
    label: str
    fusion: Fusion
    version: int = 0
    sources: dict[str, list[int]] = field(default_factory=dict)  # drone -> [frames, last stamp]
    changed: bool = False
    files_due: bool = False
    published: MapState | None = None
    geo: list[Polygon] = field(default_factory=list)  # (lon, lat) of the last publication
    areas: list[float] = field(default_factory=list)

    def source_list(self) -> tuple[Source, ...]:
        return tuple(Source(drone=d, frames=v[0], last_stamp_ns=v[1]) for d, v in sorted(self.sources.items()))


def _peek(payload: bytes) -> tuple[str, int, str, int] | None:
    """drone, seq, label and stamp of a message that failed validation, where they can be read."""
    try:
        w = msgpack.unpackb(payload, raw=False, max_bin_len=1 << 26, max_array_len=1 << 20)
        drone, seq, label, stamp = w["drone"], w["seq"], w.get("label", ""), w.get("stamp_ns", 0)
        check_name("drone", drone)
        if isinstance(seq, int) and isinstance(stamp, int) and seq >= 0 and stamp >= 0 and isinstance(label, str):
            return drone, seq, label, stamp
    except (ValueError, TypeError, KeyError, AttributeError, msgpack.ExtraData, msgpack.FormatError,
            msgpack.StackError):  # fmt: skip
        return None
    return None


class Mapper:
    name = "mapper"

    def __init__(self, settings: MapperSettings) -> None:
        self.s = settings
        self.counters = Counters()
        self.out = Path(settings.out)
        self.maps: dict[str, LabelMap] = {}
        self.origin: GeoOrigin | None = None
        if settings.origin:
            lat, lon, h = settings.origin_tuple()
            self.origin = GeoOrigin(lat, lon, h)
        self.journal = Journal(self.out / "state", fsync=settings.fsync)
        self._backlog: collections.deque[Delivery] = collections.deque()  # waiting for the journal
        self.seen: dict[tuple[str, str], Applied] = {}  # frames (seq, stamp) applied, per drone and label
        # a map per label, the frames applied and the sources per drone and label: of at most
        # MAX_DRONES drones and MAX_LABELS labels (and of every one the recovered state holds)
        self.drones = NameLimit(self.name, "drone", MAX_DRONES, self.counters)
        self.labels = NameLimit(self.name, "label", MAX_LABELS, self.counters)
        self.extent: NDArray[np.float64] | None = None  # minx, miny, maxx, maxy of all accepted (ENU m)
        self.keys = Keys()
        self._last_publish = 0.0
        self._last_write = 0.0

    # -- state ---------------------------------------------------------------------------------
    def _fusion(self) -> Fusion:
        s = self.s
        return make_fusion(s.fusion, cell_m=s.cell_m, p_hit=s.p_hit, p_miss=s.p_miss, clamp=s.clamp,
                           simplify_m=s.simplify_m, min_area_m2=s.min_area_m2)  # fmt: skip

    def _map(self, label: str) -> LabelMap:
        m = self.maps.get(label)
        if m is None:
            m = self.maps[label] = LabelMap(label, self._fusion())
        return m

    def _enu(self, polys: tuple[GeoPolygon, ...]) -> list[Polygon]:
        if not polys:
            return []
        assert self.origin is not None
        out = []
        for g in polys:
            ext = self.origin.to_enu(g.exterior[:, 0], g.exterior[:, 1], g.exterior[:, 2])[:, :2]
            holes = [self.origin.to_enu(h[:, 0], h[:, 1], h[:, 2])[:, :2] for h in g.holes]
            p = Polygon(ext, holes)
            if not p.is_valid:
                p = p.buffer(0)
            out += [q for q in getattr(p, "geoms", [p]) if isinstance(q, Polygon) and not q.is_empty]
        return out

    def _origin_for(self, r: Regions) -> GeoOrigin | None:
        if self.origin is not None or not (r.footprint or r.polygons):
            return self.origin
        first = (r.footprint or r.polygons)[0].exterior[0]
        return GeoOrigin(float(first[0]), float(first[1]), float(first[2]))

    def _fits(self, r: Regions) -> bool:
        """Whether the map with ``r`` stays within ``max_extent_m`` on each side (a GPS glitch or a
        far-away site must not make the evidence raster huge)."""
        origin = self._origin_for(r)
        rings = [g.exterior for g in (*r.polygons, *r.footprint)]
        if origin is None or not rings:
            return True
        pts = np.concatenate([origin.to_enu(g[:, 0], g[:, 1], g[:, 2])[:, :2] for g in rings])
        lo = np.minimum(pts.min(axis=0), self.extent[:2]) if self.extent is not None else pts.min(axis=0)
        hi = np.maximum(pts.max(axis=0), self.extent[2:]) if self.extent is not None else pts.max(axis=0)
        return bool(np.all(hi - lo <= self.s.max_extent_m))

    def _apply(self, r: Regions) -> None:
        if self.origin is None and (r.footprint or r.polygons):
            self.origin = self._origin_for(r)
            log.info("map origin at the first region: %.7f, %.7f, %.1f m", *(r.footprint or r.polygons)[0].exterior[0])
        self.seen.setdefault((r.drone, r.label), Applied()).add(r.seq, r.stamp_ns)
        rings = [g.exterior for g in (*r.polygons, *r.footprint)]
        if rings and self.origin is not None:
            pts = np.concatenate([self.origin.to_enu(g[:, 0], g[:, 1], g[:, 2])[:, :2] for g in rings])
            box = np.concatenate([pts.min(axis=0), pts.max(axis=0)])
            self.extent = box if self.extent is None else np.concatenate(
                [np.minimum(self.extent[:2], box[:2]), np.maximum(self.extent[2:], box[2:])])  # fmt: skip
        m = self._map(r.label)
        changed = m.fusion.add(self._enu(r.polygons), self._enu(r.footprint))
        src = m.sources.setdefault(r.drone, [0, -1])
        src[0] += 1
        src[1] = max(src[1], r.stamp_ns)
        if changed:
            m.version += 1
        m.changed = True  # sources change with every frame
        m.files_due = True

    def _snapshot_state(self) -> dict[str, Any]:
        meta: dict[str, Any] = {"origin": None if self.origin is None else [self.origin.lat, self.origin.lon,
                                                                              self.origin.h], "labels": {}}  # fmt: skip
        arrays: dict[str, Any] = {}
        for label, m in self.maps.items():
            st = m.fusion.state()
            meta["labels"][label] = {"version": m.version, "sources": m.sources, "rule": st.pop("rule")}
            for k, v in st.items():
                arrays[f"{label}.{k}"] = np.frombuffer(v, np.uint8) if isinstance(v, bytes) else np.asarray(v)
        for (drone, label), applied in self.seen.items():
            arrays[f"frames/{drone}/{label}"] = applied.frames()  # (N, 2): seq, stamp_ns
            if len(old := applied.any_stamp()):
                arrays[f"seen/{drone}/{label}"] = old  # seqs of an old snapshot, matching any stamp
        if self.extent is not None:
            arrays["extent"] = self.extent
        arrays["meta"] = np.array(json.dumps(meta))
        return arrays

    def _load_snapshot(self, arrays: dict[str, Any]) -> None:
        """Take a snapshot's state, all of it or nothing (the journal's ``load``): SnapshotError,
        naming the member, for one that is not a mapper's state (an array missing or of the wrong
        shape or dtype), and the journal tries an older one; ValueError for another mapper's (another
        fusion rule or cell size), which stops the mapper."""
        try:
            meta = json_loads(str(arrays["meta"]))  # a ValueError for all it refuses, nesting too deep too
            origin = None if meta["origin"] is None else GeoOrigin(*(float(v) for v in meta["origin"]))
            labels = {str(label): (str(lm["rule"]), int(lm["version"]),
                                   {str(d): [int(v[0]), int(v[1])] for d, v in lm["sources"].items()})
                      for label, lm in meta["labels"].items()}  # fmt: skip
        # GeoError is a ValueError; OverflowError: int() of an infinity (a number past a double's range)
        except (KeyError, IndexError, TypeError, ValueError, AttributeError, OverflowError) as err:
            msg = f"meta must be the mapper's JSON (origin, labels: rule, version, sources): {err!r}"
            raise SnapshotError(msg) from err
        extent = arrays.get("extent")
        if extent is not None and (extent.dtype.kind != "f" or extent.shape != (4,)):
            msg = f"extent must be 4 floats (minx, miny, maxx, maxy, ENU m), got {extent.dtype} {extent.shape}"
            raise SnapshotError(msg)
        seen = self._load_seen(arrays)
        maps = {}
        for label, (rule, version, sources) in labels.items():
            if rule != self.s.fusion:
                msg = f"the snapshot in {self.journal.folder} holds a {rule} map; this mapper fuses by {self.s.fusion}"
                raise ValueError(msg)
            m = maps[label] = LabelMap(label, self._fusion(), version=version, sources=sources)
            prefix = f"{label}."
            st = {k[len(prefix) :]: v for k, v in arrays.items() if k.startswith(prefix)}
            try:
                for k in ("coverage", "union"):  # WKB, as uint8
                    if k not in st:
                        continue
                    if st[k].dtype != np.uint8 or st[k].ndim != 1:
                        msg = f"{k} must be WKB as (N,) uint8, got {st[k].dtype} {st[k].shape}"
                        raise SnapshotError(msg)
                    st[k] = st[k].tobytes()
                m.fusion.load(st)
            except SnapshotError as err:
                msg = f"{label}.{err}"
                raise SnapshotError(msg) from err
            m.changed = m.files_due = True
        self.origin = self.origin if origin is None else origin
        self.seen, self.maps = seen, maps
        self.extent = None if extent is None else np.asarray(extent, np.float64)

    def _load_seen(self, arrays: dict[str, Any]) -> dict[tuple[str, str], Applied]:
        """The frames applied: ``frames/<drone>/<label>``, (N, 2) int64 rows of (seq, stamp_ns), and
        ``seen/<drone>/<label>``, int64 seqs without stamps (what snapshots held until 2026-12-24),
        which match a frame of that seq whatever its stamp, as they did then."""
        frames: dict[tuple[str, str], Any] = {}
        old: dict[tuple[str, str], Any] = {}
        for k, v in arrays.items():
            kind, _, stream = k.partition("/")
            if kind not in ("frames", "seen"):
                continue
            drone, _, label = stream.partition("/")
            if v.dtype.kind not in "iu" or (v.ndim != 2 or v.shape[1] != 2 if kind == "frames" else v.ndim != 1):
                shape = "(N, 2) integers (seq, stamp_ns)" if kind == "frames" else "(N,) integers (seqs)"
                msg = f"{k} must be {shape}, got {v.dtype} {v.shape}"
                raise SnapshotError(msg)
            (frames if kind == "frames" else old)[(drone, label)] = v
        return {s: Applied(frames.get(s), old.get(s)) for s in frames.keys() | old.keys()}

    async def warm_up(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(self.out)  # of a mapper killed mid-write (the journal cleans its own)
        if not self.s.journal:
            return

        def recover() -> int:
            _, records, notes = self.journal.recover(self._load_snapshot)
            for note in notes:  # counted too: @stats shows a recovery that lost or passed over something
                log.warning("journal: %s", note)
                self.counters.inc("journal.repairs")
            for _ in self.journal.passed_over:  # each passed over, set aside as <name>.unusable
                self.counters.inc("journal.snapshots_unusable")
            for i, payload in enumerate(records, start=1):
                try:
                    regions = decode(payload, Regions)
                except MessageError as err:  # whole (its CRC holds) but not a Regions: a bug's or another schema's
                    log.warning("journal: record %d after the snapshot is not a Regions message (%s): skipped", i, err)
                    self.counters.inc("journal.repairs")
                    continue
                self._apply(regions)
            return len(records)

        n = await asyncio.to_thread(recover)
        for drone, label in self.seen:  # what the state holds is kept, whatever the limits
            self.drones.add(drone)
            self.labels.add(label)
        for label in self.maps:
            self.labels.add(label)
        if n or self.maps:
            log.info("recovered %d labels (%d journal records after the snapshot)", len(self.maps), n)

    # -- publication ---------------------------------------------------------------------------
    def _state_of(self, m: LabelMap) -> MapState:
        assert self.origin is not None
        polys = m.fusion.polygons()
        geo = [enu_to_lonlat(p, self.origin) for p in polys]
        # each region measured as every file writer measures it (common.mapfiles.areas_m2, on the WGS84
        # polygon that the MapState carries), so the ground station writes the same numbers
        m.geo, m.areas = geo, areas_m2(geo)
        h = self.origin.h
        gp = tuple(
            GeoPolygon(
                np.array([[lat, lon, h] for lon, lat in list(g.exterior.coords)[:-1]]),
                tuple(np.array([[lat, lon, h] for lon, lat in list(r.coords)[:-1]]) for r in g.interiors),
            )
            for g in geo
        )
        return MapState(label=m.label, version=m.version, stamp_ns=time.time_ns(), polygons=gp,
                        area_m2=float(sum(m.areas)), sources=m.source_list(), fusion=self.s.fusion)  # fmt: skip

    def _flush(self, ctx: Context | None, *, force: bool = False) -> None:
        now = time.monotonic()
        publish = force or now - self._last_publish >= self.s.publish_interval_s
        write = force or now - self._last_write >= self.s.write_interval_s
        for m in self.maps.values():
            if publish and m.changed and self.origin is not None:
                m.published = self._state_of(m)
                m.changed = False
                m.files_due = True  # the files hold an older publication, if any
                if ctx is not None:
                    ctx.bus.put(ctx.bus.keys.map(m.label), m.published, Qos.CONTROL)
                self.counters.inc("maps.published")
            if write and m.files_due and m.published is not None:
                self._write_files(m)
        if publish:
            self._last_publish = now
        if write:
            self._last_write = now

    def _write_files(self, m: LabelMap) -> None:
        assert m.published is not None
        args = (m.label, m.geo, m.areas, m.published.sources, m.published.version, self.s.fusion)
        try:
            write_atomic(self.out / f"{m.label}.geojson", geojson_text(*args))
            write_atomic(self.out / f"{m.label}.kml", kml_text(*args))
            cover = _polygons(m.fusion.coverage)
            cov = [enu_to_lonlat(p, self.origin) for p in cover] if self.origin else []
            text = geojson_text(m.label, cov, [p.area for p in cover], (), 0, "coverage")
            write_atomic(self.out / f"{m.label}.coverage.geojson", text)
            m.files_due = False
            self.counters.inc("files.written")
        except OSError as err:  # a full disk: the last good files stay; retried at the next write
            self.counters.inc("files.failed")
            log.error("could not write the %s map files (kept the last good ones, will retry): %s", m.label, err)

    async def _answer(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
        fmt = params.get("format", "msgpack")
        if fmt not in ("msgpack", "geojson", "kml"):
            msg = f"format must be msgpack, geojson or kml, got {fmt!r}"
            raise ValueError(msg)
        out = []
        for m in self.maps.values():
            k = self.keys.map(m.label)
            if m.published is None or not intersects(key, k):
                continue
            if fmt == "msgpack":
                out.append((k, encode(m.published)))
            else:
                text = (geojson_text if fmt == "geojson" else kml_text)(
                    m.label, m.geo, m.areas, m.published.sources, m.published.version, self.s.fusion
                )
                out.append((k, text.encode()))
        return out

    # -- the loop ------------------------------------------------------------------------------
    def _feed(self, ctx: Context, item: Delivery) -> None:
        """Handle ``item``, or queue it behind the updates waiting for the journal (a full disk)."""
        if self._backlog:
            if len(self._backlog) >= self.s.queue:
                self._refuse_unjournaled(ctx, item)
            else:
                self._backlog.append(item)
            self._retry(ctx)
        elif not self._handle(ctx, item):
            self._backlog.append(item)

    def _retry(self, ctx: Context) -> None:
        """Apply the updates that wait for the journal, in order, as far as the disk takes them."""
        if not self._backlog:
            return
        while self._backlog:
            if not self._handle(ctx, self._backlog[0]):
                return
            self._backlog.popleft()
        log.info("the journal takes updates again")

    def _refuse_unjournaled(self, ctx: Context, item: Delivery) -> None:
        """The journal's backlog is full: ``item`` is refused, counted and reported (never silent)."""
        self.counters.inc("regions.dropped.journal_full")
        peek = _peek(item.payload)
        if peek is not None and self.drones.keeps(peek[0]):  # (the drone the payload names: one it keeps)
            self._report(ctx, *peek, "journal_full", item.arrive_ns, 0.0)

    def _handle(self, ctx: Context, item: Delivery) -> bool:
        """Apply one Regions message (or drop it, counted and reported); False when it could not be
        journaled (a full disk): nothing of it was applied, and it is to be handed in again."""
        t0 = time.perf_counter()
        try:
            pk = ctx.bus.keys.parse(item.key)
            r = decode(item.payload, Regions)
            if (r.drone, r.label) != (pk.drone, pk.label):
                raise MessageError(f"fields 'drone', 'label': the key says {pk.drone}/{pk.label}, the message "
                                   f"{r.drone}/{r.label}", reason="key_mismatch", field="drone")  # fmt: skip
        except (MessageError, KeyExprError) as err:
            reason = getattr(err, "reason", "key")
            self.counters.inc(f"regions.dropped.{reason}")
            log.warning("regions on %s dropped: %s", item.key, err)
            peek = _peek(item.payload)
            if peek is not None and self.drones.keeps(peek[0]):  # the payload's drone, which the key may not be
                self._report(ctx, *peek, reason, item.arrive_ns, (time.perf_counter() - t0) * 1e3)
            return True
        # a valid message takes its drone's and its label's places, both or neither: a message of a
        # label refused leaves the drone's place to one whose frames are kept, and a malformed one
        # takes none (only the drone its payload names, above, to be answered)
        if not admit_all("regions", (self.drones, r.drone), (self.labels, r.label)):
            return True  # dropped, with no record: its key would be one more
        decode_ms = (time.perf_counter() - t0) * 1e3
        if (applied := self.seen.get((r.drone, r.label))) is not None and (r.seq, r.stamp_ns) in applied:
            # the same frame again (replayed or recovered after a restart or a cut link): applied once;
            # the same seq with another stamp is another flight's frame under this drone id: applied
            self.counters.inc("regions.duplicates")
            self._report(ctx, r.drone, r.seq, r.label, r.stamp_ns, "ok", item.arrive_ns, decode_ms)
            return True
        if not self._fits(r):
            self.counters.inc("regions.dropped.extent")
            log.warning("%s frame %d dropped: it would stretch the map beyond %.0f m", r.drone, r.seq,
                        self.s.max_extent_m)  # fmt: skip
            self._report(ctx, r.drone, r.seq, r.label, r.stamp_ns, "extent", item.arrive_ns, decode_ms)
            return True
        if self.s.journal:
            try:
                self.journal.append(item.payload)
            except OSError as err:  # a full disk: not applied, not acknowledged; retried
                self.counters.inc("journal.failed")
                if not self._backlog:
                    log.error("could not journal an update (%s): updates wait, unacknowledged, and are "
                              "retried every %.1f s", err, RETRY_S)  # fmt: skip
                return False
        if applied is not None and applied.has_seq(r.seq):  # another flight under this drone id: shown
            self.counters.inc("regions.seq_reused")
        self._apply(r)
        if self.s.journal and self.journal.records >= self.s.snapshot_every:
            try:
                self.journal.snapshot(self._snapshot_state())
            except OSError as err:  # the journal goes on; the next update tries the snapshot again
                self.counters.inc("snapshot.failed")
                log.error("could not write a snapshot (%s): the journal goes on", err)
        self.counters.inc("regions.accepted")
        self._report(ctx, r.drone, r.seq, r.label, r.stamp_ns, "ok", item.arrive_ns, decode_ms)
        return True

    def _report(self, ctx: Context, drone: str, seq: int, label: str, stamp: int, status: str, arrive_ns: int,
                decode_ms: float) -> None:  # fmt: skip
        p = Progress(
            drone=drone, seq=seq, stamp_ns=stamp, stage="mapper", label=label, status=status, instance=ctx.instance,
            arrive_ns=arrive_ns, done_ns=time.time_ns(), decode_ms=decode_ms,
        )  # fmt: skip
        try:
            ctx.bus.put(ctx.bus.keys.progress(drone, "mapper"), p, Qos.CONTROL)
        except MessageError as err:  # values a Progress cannot carry (a stamp beyond int64, a label over 64 chars)
            self.counters.inc("progress.unreportable")
            log.warning("no progress record for %s frame %d: %s", drone, seq, err)

    def _drone_of(self, d: Delivery) -> str:
        """The drone of a region's key (the unit of its intake's room notices); the key itself where
        it names none."""
        return self.keys.drone_of(d.key) or d.key

    async def run(self, ctx: Context) -> None:
        bus, keys = ctx.bus, ctx.bus.keys
        self.keys = keys
        # a region the full intake refuses gets a record "refused": a lossless replay sends its frame
        # again. The intake is one FIFO for every drone; its room notices go by drone (room_by): a
        # drone none of whose regions is queued when one is refused gets a record "room" when the
        # mapper next takes a region (docs/design.md, "Refusal notices")
        regions = Intake("regions", self.s.queue, Overflow.REJECT_NEW, self.counters,
                         on_refused=lambda notice: notify_refused(ctx, "mapper", self.drones, notice),
                         on_room=lambda notice: notify_room(ctx, "mapper", self.drones, notice),
                         room_by=self._drone_of)  # fmt: skip
        bus.queryable(keys.all_maps, self._answer)
        bus.subscribe(keys.all_regions, regions, history=self.s.history)
        for m in self.maps.values():  # a recovered map is out at once
            m.changed = True
        self._flush(ctx, force=True)
        ctx.ready()
        stop = asyncio.create_task(ctx.stopping.wait())
        try:
            while True:
                due = self.s.publish_interval_s if any(m.changed or m.files_due for m in self.maps.values()) else None
                if self._backlog:
                    due = min(due or RETRY_S, RETRY_S)
                get = asyncio.create_task(regions.get())
                done, _ = await asyncio.wait({get, stop}, timeout=due, return_when=asyncio.FIRST_COMPLETED)
                if get in done:
                    item = get.result()
                    if item is not None:
                        self._feed(ctx, item)
                else:
                    get.cancel()
                    self._retry(ctx)
                if stop in done:
                    break
                self._flush(ctx)
            regions.close()
            while (item := regions.get_nowait()) is not None:
                self._feed(ctx, item)
            self._retry(ctx)
            if self._backlog:  # not acknowledged: a lossless source sends them again to the next mapper
                log.error("stopping with %d updates not journaled (the disk is full)", len(self._backlog))
                self.counters.inc("regions.unjournaled_at_exit", len(self._backlog))
            self._flush(ctx, force=True)
        finally:
            stop.cancel()
            self.journal.close()


def _polygons(geom: Any) -> list[Polygon]:
    if geom.is_empty:
        return []
    return [g for g in getattr(geom, "geoms", [geom]) if isinstance(g, Polygon)]


def make(settings: MapperSettings) -> Mapper:
    return Mapper(settings)
