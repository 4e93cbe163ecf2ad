"""`semmap process BUNDLE [BUNDLE ...] --out DIR`: recorded flights through the services.

Every map semmap makes comes out of the services; this command only starts them, feeds them and
collects what they made. On loopback, on a free port:

1. a Zenoh router (``semmap run router``), then the mapper, the projector, the analyzer(s) and the
   ground station as separate processes, each connecting to the router (peer mode);
2. it waits for their liveliness tokens (each declares its token once warm and listening);
3. one lossless replay per bundle (``semmap run replay --lossless``): each ends when the pipeline
   has finished every one of its frames (the stages' Progress records);
4. it asks every service for its counters (``@stats``), stops the services with SIGTERM (they drain
   and the mapper publishes its final map and writes its final files), takes each service's final
   counters from the file it writes at exit (``--stats-file``; the query's stand in for a service
   that wrote none, killed after not stopping), and writes into ``DIR``: ``crowd.kml``,
   ``crowd.geojson`` (the mapper's), ``preview.png``, ``report.json`` (frames, drops per reason,
   the refusals whose senders were told and sent the input again, per-stage latency p50/p95 and,
   with truth: ``iou``, ``precision``, ``recall`` and ``iou_observed``, the IoU within the union of
   the camera footprints) and the truth's copy.

With several bundles (drones over one scene), the truth is the union of every bundle's truth
(bundles that hold the same truth count it once). Every truth is read before anything starts: one
that is not GeoJSON or KML of regions is refused then, naming its bundle, not after the run.
Service logs go to ``DIR/logs/``. A service that dies, or a replay that fails, ends the run with its
log's last lines in the error.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import shutil
import signal
import socket
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import msgpack

from common.bundle import Bundle, load_bundle
from common.bus import Bus
from common.config import BusConfig
from common.files import output_folder_problem, write_atomic

__all__ = [
    "ProcessError",
    "ProcessOptions",
    "Topology",
    "check_truth",
    "drop_counts",
    "process",
    "refusal_counts",
    "service_stats",
    "watch",
]

if TYPE_CHECKING:
    from shapely.geometry import Polygon

log = logging.getLogger(__name__)
LABEL = "crowd"


class ProcessError(RuntimeError):
    """A service or replay that failed (with the tail of its log)."""


@dataclass(frozen=True)
class ProcessOptions:
    fusion: str = "evidence"
    analyzers: int = 1
    analyzer_args: tuple[str, ...] = ()
    projector_args: tuple[str, ...] = ()
    mapper_args: tuple[str, ...] = ()
    replay_args: tuple[str, ...] = ()
    # every service on this machine: raw pixels, no second lossy codec after the video's own
    # (JPEG q90 cost 0.05-0.06 IoU on hills and festival, and twice the transport time)
    frame_encoding: str = "bgr8"
    clock_offset_s: float | None = None
    heatmap_cache: str = ""  # the analyzers keep and reuse heatmaps there (a flight mapped again)
    warm_timeout_s: float = 300.0
    replay_timeout_s: float = 3600.0
    groundstation: bool = True
    env: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        """Refused here, before any service starts: ``--analyzers 0`` left the replays waiting for an
        analyzer that never came, ``--clock-offset nan`` and a ``--heatmap-cache`` a file is in the way
        of were refused by the analyzer only once up (in ``semmap demo``, after the simulation)."""
        if isinstance(self.analyzers, bool) or not isinstance(self.analyzers, int) or self.analyzers < 1:
            msg = f"analyzers (--analyzers) must be a whole number >= 1, got {self.analyzers!r}"
            raise ValueError(msg)
        if self.clock_offset_s is not None and not math.isfinite(self.clock_offset_s):
            msg = f"clock_offset_s (--clock-offset) must be a finite number of seconds, got {self.clock_offset_s!r}"
            raise ValueError(msg)
        if self.heatmap_cache and (why := output_folder_problem(self.heatmap_cache)):  # the analyzer's refusal
            msg = f"heatmap_cache (--heatmap-cache) {self.heatmap_cache!r}: {why}"
            raise ValueError(msg)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Proc:
    def __init__(self, name: str, proc: asyncio.subprocess.Process, log_path: Path) -> None:
        self.name, self.proc, self.log_path = name, proc, log_path

    def tail(self, n: int = 15) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return "(no log)"
        return "\n".join(lines[-n:])


class Topology:
    """Service processes of one run, each ``semmap run <service>`` connected to the router of
    ``endpoint`` (a free loopback port), logging into ``<out>/logs/<name>.log``."""

    def __init__(self, out: Path, opts: ProcessOptions) -> None:
        self.out = out
        self.opts = opts
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.procs: list[_Proc] = []
        (out / "logs").mkdir(parents=True, exist_ok=True)

    def stats_file(self, name: str) -> Path:
        """Where process ``name`` writes its stats at exit (``--stats-file``)."""
        return self.out / "logs" / f"{name}.stats.json"

    async def start(self, name: str, service: str, *args: str) -> _Proc:
        bus = ["--listen", self.endpoint] if service == "router" else \
            ["--connect", self.endpoint, "--listen", "tcp/127.0.0.1:0"]  # fmt: skip
        stats = self.stats_file(name)
        stats.unlink(missing_ok=True)  # an earlier run's, in the same folder, is not this one's
        cmd = [sys.executable, "-m", "services.cli", "run", service, *bus, "--instance", name,
               "--stats-file", str(stats), *args]  # fmt: skip
        log_path = self.out / "logs" / f"{name}.log"
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **self.opts.env}
        with log_path.open("wb") as f:
            proc = await asyncio.create_subprocess_exec(*cmd, stdout=f, stderr=asyncio.subprocess.STDOUT, env=env)
        p = _Proc(name, proc, log_path)
        self.procs.append(p)
        log.debug("started %s: %s", name, " ".join(cmd))
        return p

    def final_stats(self, procs: Sequence[_Proc], queried: dict[str, Any]) -> dict[str, Any]:
        """``queried`` (``service/instance`` -> its ``@stats`` answer) with the stats each of ``procs``
        (stopped) wrote at exit in place of its answer: those hold what the drain did too."""
        out = dict(queried)
        for p in procs:
            try:
                st = json.loads(self.stats_file(p.name).read_text())
            except (OSError, ValueError) as err:
                log.warning("%s wrote no stats at exit (%s): its counters are from before its stop", p.name, err)
                continue
            out[f"{st['service']}/{st['instance']}"] = st
        return out

    def dead(self) -> list[_Proc]:
        return [p for p in self.procs if p.proc.returncode is not None]

    async def stop(self, procs: Sequence[_Proc], timeout: float = 60.0) -> None:
        for p in procs:
            if p.proc.returncode is None:
                p.proc.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                await asyncio.wait_for(p.proc.wait(), timeout)
            except TimeoutError:
                log.warning("%s did not stop in %.0f s: killed", p.name, timeout)
                p.proc.kill()
                await p.proc.wait()


async def watch(top: Topology, waiter: asyncio.Future[Any] | asyncio.Task[Any], what: str) -> Any:
    """Await ``waiter``, failing at once if a service process dies meanwhile."""
    deaths = [asyncio.create_task(p.proc.wait()) for p in top.procs]
    try:
        done, _ = await asyncio.wait({waiter, *deaths}, return_when=asyncio.FIRST_COMPLETED)
        if waiter in done:
            return waiter.result()
        dead = top.dead()
        waiter.cancel()
        # its clean-up runs now, while the bus it waits on is open: cancelled after the bus closed,
        # a liveliness wait undeclared its subscriber twice ("Task exception was never retrieved")
        await asyncio.wait({waiter})
        if not waiter.cancelled():
            waiter.exception()  # read: the dead service is the news, not how the wait ended
        names = ", ".join(f"{p.name} (exit {p.proc.returncode})" for p in dead)
        tails = "\n".join(f"--- {p.name}:\n{p.tail()}" for p in dead)
        msg = f"{names} stopped while {what}:\n{tails}"
        raise ProcessError(msg)
    finally:
        for d in deaths:
            d.cancel()


async def service_stats(bus: Bus) -> dict[str, Any]:
    out: dict[str, Any] = {}
    with contextlib.suppress(RuntimeError):
        for key, payload in await bus.get(bus.keys.all_stats, timeout=10.0):
            pk = bus.keys.parse(key)
            out[f"{pk.service}/{pk.instance}"] = msgpack.unpackb(payload, raw=False)
    return out


def _merge_latency(reports: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per stage, the p50/p95 over drones (count-weighted mean of the per-drone figures)."""
    out: dict[str, dict[str, float]] = {}
    for stage in sorted({k for r in reports for k in r.get("latency", {})}):
        rows = [r["latency"][stage] for r in reports if stage in r.get("latency", {})]
        n = sum(x["count"] for x in rows)
        out[stage] = {
            "count": n,
            "mean_ms": sum(x["mean_ms"] * x["count"] for x in rows) / n,
            "p50_ms": sum(x["p50_ms"] * x["count"] for x in rows) / n,
            "p95_ms": sum(x["p95_ms"] * x["count"] for x in rows) / n,
            "max_ms": max(x["max_ms"] for x in rows),
        }
    return out


def drop_counts(stats: dict[str, Any], reports: list[dict[str, Any]]) -> dict[str, int]:
    """Every service's ``*.dropped.*`` counters, summed over its instances (``<service>.<counter>``),
    and every replay's drops (``pipeline.<stage>.<reason>``: the frames really lost). A lossless
    intake's refusals that it told the sender of (``<stream>.refusals.noticed``, which a lossless
    replay sends again) are not drops: they come out of that stream's ``dropped.lost`` (then its
    ``dropped.groups``, the two reasons a lossless intake refuses for) and are counted by
    :func:`refusal_counts` instead."""
    drops: dict[str, int] = {}
    for name, st in stats.items():
        service = name.split("/", 1)[0]
        counters = st.get("counters", {})
        told = _told_refusals(counters)
        for k, v in counters.items():
            if ".dropped." not in k or not v:
                continue
            stream, _, reason = k.partition(".dropped.")
            n = int(v)
            if reason in _REFUSED_REASONS and told.get(stream, 0) > 0:
                taken = min(n, told[stream])
                told[stream] -= taken
                n -= taken
            if n:
                key = f"{service}.{k}"
                drops[key] = drops.get(key, 0) + n
    for r in reports:
        for k, v in r.get("drops", {}).items():
            drops.setdefault(f"pipeline.{k}", 0)
            drops[f"pipeline.{k}"] += int(v)
    return drops


# what a lossless intake counts the items it refuses as (common.bus.Intake), in the order a
# refusal told of is taken out of them
_REFUSED_REASONS = ("lost", "groups")


def _told_refusals(counters: dict[str, Any]) -> dict[str, int]:
    """Per stream, the refusals its intake told the sender of (``<stream>.refusals.noticed``)."""
    suffix = ".refusals.noticed"
    return {k[: -len(suffix)]: int(v) for k, v in counters.items() if k.endswith(suffix) and v}


def refusal_counts(stats: dict[str, Any]) -> dict[str, int]:
    """Per service and stream, summed over its instances, the inputs a lossless intake refused and
    told the sender of (``<service>.<stream>.refused``): a lossless replay sent them again, so none is
    lost (the replay's ``pipeline.*`` drops are what was)."""
    out: dict[str, int] = {}
    for name, st in stats.items():
        service = name.split("/", 1)[0]
        for stream, n in _told_refusals(st.get("counters", {})).items():
            key = f"{service}.{stream}.refused"
            out[key] = out.get(key, 0) + n
    return out


def _preview(bundle: Bundle, truth: list[Polygon] | None, geojson: Path, out: Path) -> None:
    """``preview.png``: the map ``geojson`` (green) and the truth (red) over the bundle's overview
    (which shows the flight and the footprints); without one, over the coverage (cyan: the
    footprints' union, which the mapper writes beside the map as ``<label>.coverage.geojson``) and
    the flight track of the bundle's telemetry (yellow)."""
    from common.sim.score import read_regions
    from services.groundstation.preview import (
        COVERAGE,
        MAP_COLOURS,
        TRACK,
        TRUTH,
        Background,
        Layer,
        bundle_track,
        draw_preview,
    )

    bg = None
    if bundle.overview is not None and bundle.overview_extent is not None:
        bg = Background.from_file(bundle.overview, bundle.origin, bundle.overview_extent)
    layers = []
    if bg is None:
        coverage = geojson.with_name(geojson.name.removesuffix(".geojson") + ".coverage.geojson")
        layers.append(Layer(read_regions(coverage) if coverage.exists() else [], COVERAGE, "coverage", fill=0.15))
        if (track := bundle_track(bundle)) is not None:
            layers.append(Layer([track], TRACK, "flight"))
    if truth is not None:
        layers.append(Layer(truth, TRUTH, "truth"))
    layers.append(Layer(read_regions(geojson) if geojson.exists() else [], MAP_COLOURS[0], "semmap"))
    ok, buf = cv2.imencode(".png", draw_preview(layers, background=bg, title=f"semmap process {bundle.path.name}"))
    if not ok:
        msg = f"could not encode {out} as PNG"
        raise ProcessError(msg)
    write_atomic(out, buf.tobytes(), fsync=False)  # a picture to look at, cheap to lose: not fsynced


def _score(truth: list[Polygon] | None, out: Path) -> dict[str, Any]:
    from common.sim.score import read_regions, score_regions

    if truth is None:
        return {}
    pred_path = out / f"{LABEL}.geojson"
    pred = read_regions(pred_path) if pred_path.exists() else []
    s = score_regions(truth, pred).as_dict()
    cov_path = out / f"{LABEL}.coverage.geojson"
    cov = read_regions(cov_path) if cov_path.exists() else []
    obs = score_regions(truth, pred, within=cov) if cov else None
    res = {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in s.items()}
    res["iou_observed"] = None if obs is None else obs.iou
    res["truth_observed_fraction"] = None if obs is None or s["truth_area_m2"] == 0 else \
        obs.truth_area_m2 / s["truth_area_m2"]  # fmt: skip
    return res


async def _process(bundles: list[Bundle], out: Path, opts: ProcessOptions) -> dict[str, Any]:
    t0 = time.perf_counter()
    shutil.rmtree(out / "state", ignore_errors=True)  # a new run is a new map
    for stale in (f"{LABEL}.kml", f"{LABEL}.geojson", f"{LABEL}.coverage.geojson", "report.json"):
        (out / stale).unlink(missing_ok=True)
    top = Topology(out, opts)
    first = bundles[0]
    offsets = [
        f"--drone-clock-offsets={b.drone}={b.clock_offset_s if opts.clock_offset_s is None else opts.clock_offset_s}"
        for b in bundles
    ]
    replays: list[tuple[Path, _Proc]] = []  # out of top.procs (their end is expected), stopped with them
    try:
        await top.start("router", "router")
        bus = await Bus.open(BusConfig(connect=(top.endpoint,), listen=("tcp/127.0.0.1:0",)))
        try:
            mapper = await top.start("mapper", "mapper", "--out", str(out), "--fusion", opts.fusion, *opts.mapper_args)
            projector = await top.start("projector", "projector", "--bundle", str(first.path), "--lossless", *offsets,
                                        *opts.projector_args)  # fmt: skip
            memo = (f"--heatmap-cache={opts.heatmap_cache}",) if opts.heatmap_cache else ()
            analyzers = [await top.start(f"analyzer{i + 1}", "analyzer", "--lossless", *offsets, *memo,
                                         *opts.analyzer_args) for i in range(opts.analyzers)]  # fmt: skip
            gs = []
            if opts.groundstation:
                gs = [await top.start("groundstation", "groundstation", "--out", str(out / "groundstation"),
                                      "--bundle", str(first.path))]  # fmt: skip
            wanted = {"mapper": 1, "projector": 1, "analyzer": opts.analyzers, "groundstation": len(gs)}
            for service, count in wanted.items():
                if count == 0:
                    continue
                waiter = asyncio.ensure_future(bus.wait_alive([service], opts.warm_timeout_s, count=count))
                missing = await watch(top, waiter, f"waiting for {service} to come up")
                if missing:
                    msg = f"{service} did not come up in {opts.warm_timeout_s:.0f} s"
                    raise ProcessError(msg)
            t_warm = time.perf_counter() - t0
            for b in bundles:
                rep = out / "logs" / f"replay-{b.drone}.json"
                args = ("--bundle", str(b.path), "--lossless", "--report", str(rep),
                        f"--encoding={opts.frame_encoding}", *opts.replay_args)  # fmt: skip
                replays.append((rep, await top.start(f"replay-{b.drone}", "replay", *args)))
            t_replay = time.perf_counter()
            for _, rp in replays:
                top.procs.remove(rp)  # a replay ending is expected
            gathered = asyncio.gather(*(rp.proc.wait() for _, rp in replays))
            # cancelled with its waiter when a service dies: its outcome is read, so asyncio does not
            # print "_GatheringFuture exception was never retrieved" over the run's own error
            gathered.add_done_callback(lambda f: f.cancelled() or f.exception())
            codes = await watch(top, asyncio.ensure_future(asyncio.wait_for(gathered, opts.replay_timeout_s)),
                                 "the flights were replayed")  # fmt: skip
            replay_s = time.perf_counter() - t_replay
            failed = [(rp, c) for (_, rp), c in zip(replays, codes, strict=True) if c != 0]
            if failed:
                tails = "\n".join(f"--- {rp.name} (exit {c}):\n{rp.tail()}" for rp, c in failed)
                msg = f"replay failed:\n{tails}"
                raise ProcessError(msg)
            stats = await service_stats(bus)
        finally:
            await bus.close()
        # stop the producers first, the mapper (final files) next, the ground station and router last
        await top.stop([*analyzers, projector])
        await top.stop([mapper])
        await top.stop(gs)
        await top.stop(top.procs)
        stats = top.final_stats(top.procs, stats)  # after the drains: the mapper's last map and files
        if mapper.proc.returncode != 0:
            msg = f"the mapper ended with exit {mapper.proc.returncode}:\n{mapper.tail()}"
            raise ProcessError(msg)
    finally:
        # also the replays: a run that failed (a service died, Ctrl-C) leaves none waiting for the pipeline
        await top.stop([*(rp for _, rp in replays), *top.procs], timeout=10.0)
    reports = [json.loads(rep.read_text()) for rep, _ in replays]
    frames = sum(r["frames_published"] for r in reports)
    report: dict[str, Any] = {
        "bundles": [str(b.path) for b in bundles],
        "drones": [b.drone for b in bundles],
        "fusion": opts.fusion,
        "frame_encoding": opts.frame_encoding,
        "frames": frames,
        "frames_done": sum(r["frames_done"] for r in reports),
        "seconds": time.perf_counter() - t0,
        "warm_up_s": t_warm,
        "replay_s": replay_s,
        "fps": sum(r["frames_done"] for r in reports) / replay_s if replay_s > 0 else 0.0,
        "drops": drop_counts(stats, reports),
        "refused": refusal_counts(stats),
        "latency": _merge_latency(reports),
        "per_drone": {
            r["drone"]: {k: r[k] for k in ("frames_published", "frames_done", "drops", "seconds")} for r in reports
        },
        "services": {k: v.get("counters", {}) for k, v in stats.items()},
    }
    truths = read_truths(bundles)
    truth = [p for _, polys in truths for p in polys] if truths else None
    report.update(_score(truth, out))
    _write_results(out, report, first, truths)
    return report


def _write_results(out: Path, report: dict[str, Any], first: Bundle,
                  truths: list[tuple[Bundle, list[Polygon]]]) -> None:  # fmt: skip
    """The truth's copy, ``preview.png`` (over ``first``'s overview) and ``report.json`` into ``out``,
    each whole or not at all (:mod:`common.files`): a run cut short leaves the last run's file or none."""
    truth = [p for _, polys in truths for p in polys] if truths else None
    if len(truths) == 1 and (only := truths[0][0].truth) is not None:
        write_atomic(out / "truth.geojson", Path(only).read_bytes())
    elif truths:
        write_atomic(out / "truth.geojson", _truths_geojson(truths))
    _preview(first, truth, out / f"{LABEL}.geojson", out / "preview.png")
    write_atomic(out / "report.json", json.dumps(report, indent=1))


def read_truths(bundles: Sequence[Bundle]) -> list[tuple[Bundle, list[Polygon]]]:
    """The truth of every bundle that has one, each distinct file's content once (two drones'
    bundles of one scene hold the same truth), with its regions (lon, lat).
    :class:`~common.sim.score.ScoreError`, naming the bundle and the file, for one that is not
    GeoJSON or KML of regions."""
    from common.sim.score import ScoreError, read_regions

    seen: set[bytes] = set()
    out = []
    for b in bundles:
        if b.truth is None:
            continue
        try:
            content = Path(b.truth).read_bytes()
            if content in seen:
                continue
            seen.add(content)
            out.append((b, read_regions(b.truth)))
        except (OSError, ScoreError) as err:
            msg = f"bundle {b.path}: {err}"
            raise ScoreError(msg) from err
    return out


def check_truth(bundles: Sequence[Bundle]) -> None:
    """:class:`~common.sim.score.ScoreError` (naming the bundle, the file and what is wrong) if a
    bundle has a truth file that is not GeoJSON or KML of regions: the run scores against them and
    draws them only at its end, after every frame went through the services."""
    read_truths(bundles)


def _truths_geojson(truths: list[tuple[Bundle, list[Polygon]]]) -> str:
    """The truths of several bundles as one GeoJSON FeatureCollection, each region with its bundle."""
    from shapely.geometry import mapping

    features = [{"type": "Feature", "properties": {"bundle": b.path.name}, "geometry": mapping(p)}
                for b, polys in truths for p in polys]  # fmt: skip
    return json.dumps({"type": "FeatureCollection", "features": features})


def process(bundles: Sequence[str | Path], out: str | Path, opts: ProcessOptions | None = None) -> dict[str, Any]:
    """Run the services over ``bundles`` (replayed together) into ``out``; the report."""
    if why := output_folder_problem(out):  # mkdir said "[Errno 17] File exists"
        msg = f"--out {str(out)!r}: {why}"
        raise ValueError(msg)
    loaded = [load_bundle(b) for b in bundles]
    drones = [b.drone for b in loaded]
    if len(set(drones)) != len(drones):
        msg = f"every bundle needs its own drone id, got {drones}"
        raise ValueError(msg)
    check_truth(loaded)  # the truth scored and drawn: every bundle's
    out_path = Path(out)
    out_path.mkdir(parents=True, exist_ok=True)
    return asyncio.run(_process(loaded, out_path, opts or ProcessOptions()))
