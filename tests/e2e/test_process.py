"""`semmap process` end to end: a simulated flight through every service (separate processes over Zenoh
on loopback), checked against the truth; and the same check failing when the geometry is broken.

The flight: the `square` scene, a `cover` flight (two passes over both crowds, 100 m up, gimbal -75,
10 m/s), one frame every 2 s (29 frames, 20 m apart under a footprint over 100 m long), exact
telemetry, and a clock offset of 0.5 s between the telemetry clock and the video clock (recorded in
the bundle, so the projector applies it).

The check (:func:`map_problems`), per true crowd: the IoU with the map within 10 m of the truth
(so that a far false positive does not decide it) and the distance between the map's and the truth's
centroids there. Measured with the shipped weights (`s5e2c`) on the 2-core VM (deterministic:
lossless replay, same frames, same model), IoU near the truth and the two crowds' centroid offsets:
the right geometry 0.864, 0.44 and 0.62 m; 5 degrees of yaw 0.793, 1.34 and 0.85 m; 1.5 degrees of
pitch (analysed at the true telemetry's scale) 0.739, 1.19 and 2.77 m; a 0.3 s clock error 0.721,
0.67 and 3.04 m. The bounds sit between, so each error fails both. (One frame a second, 58 frames,
gave 0.863 / 0.31 / 0.77, 0.790 / 1.46 / 1.00, 0.755 / 1.99 / 2.61, 0.736 / 2.28 / 2.96: the same
separation at twice the analysis.)

The runs after the first take its heatmaps from a cache (the same frames at the same scale), so
they cost a mapping, not an analysis: about 5 s each where the analysis takes half a minute.
"""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import cv2
import pytest
import shapely
from shapely.geometry import Polygon, shape

from common.geodesy import GeoOrigin
from common.geopolygons import lonlat_to_enu
from common.sim.score import read_regions
from services.process import ProcessOptions, process
from tests.e2e.cover import FP32, TRUE_SCALE

IOU_NEAR_MIN = 0.82
CENTROID_MAX_M = 0.8
OFFSET_S = 0.5
CUT_AFTER = 8  # the radio link is cut once the mapper has fused this many frames


def map_problems(truth_file: Path, map_file: Path) -> list[str]:
    """What is wrong with a map against the truth (empty: nothing)."""
    truth = read_regions(truth_file)
    minx, miny, maxx, maxy = shapely.union_all(truth).bounds
    origin = GeoOrigin((miny + maxy) / 2, (minx + maxx) / 2, 0.0)
    t_all = shapely.union_all([lonlat_to_enu(p, origin) for p in truth])
    pred = [lonlat_to_enu(p, origin).buffer(0) for p in read_regions(map_file)]
    p_all = shapely.union_all(pred) if pred else Polygon()
    problems = []
    near = p_all.intersection(t_all.buffer(10.0))
    iou = t_all.intersection(near).area / t_all.union(near).area
    if iou < IOU_NEAR_MIN:
        problems.append(f"IoU near the truth {iou:.3f} < {IOU_NEAR_MIN}")
    for i, t in enumerate(getattr(t_all, "geoms", [t_all])):
        mine = p_all.intersection(t.buffer(10.0))
        if mine.is_empty:
            problems.append(f"crowd {i}: not on the map")
            continue
        d = mine.centroid.distance(t.centroid)
        if d > CENTROID_MAX_M:
            problems.append(f"crowd {i}: map centroid {d:.2f} m from the truth's")
    return problems


def _sim(out: Path, *extra: str) -> Path:
    subprocess.run([sys.executable, "-m", "services.cli", "simulate", "--out", str(out), "--scene", "square",
                    "--pattern", "cover", "--speed", "10", "--fps", "0.5", "--frames", "0", "--gps-noise", "0",
                    "--angle-noise", "0", "--clock-offset", str(OFFSET_S), *extra],
                   check=True, capture_output=True)  # fmt: skip
    return out


@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _sim(tmp_path_factory.mktemp("flight") / "bundle")


@pytest.fixture(scope="module")
def memo(heatmap_memo: str) -> str:
    """The heatmap cache of this module's runs (the session's, tests/e2e/conftest.py): the flight's
    frames are analysed once (by `run`), and the runs that map them again with other telemetry take
    the heatmaps from it (the analyzer counts ``heatmaps.reused``)."""
    return heatmap_memo


@pytest.fixture(scope="module")
def run(bundle: Path, memo: str, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("processed")
    # one backend for every run of this module: "auto" picks the fastest correct one by timing, so two
    # runs may pick different ones (bf16 and fp32 heatmaps differ a little) and their maps differ by
    # a few cells; the crash and link-cut tests compare their maps with this one (the automatic choice
    # is tested in tests/unit/test_backends.py and by the demo)
    return out, process([bundle], out, ProcessOptions(analyzer_args=FP32, heatmap_cache=memo))


def test_the_map_matches_the_truth_and_the_report_says_so(bundle: Path, run: tuple[Path, dict[str, Any]]) -> None:
    out, report = run
    assert map_problems(out / "truth.geojson", out / "crowd.geojson") == []
    assert report["frames"] == report["frames_done"] == json.loads((bundle / "bundle.json").read_text())["frames"]
    assert not any(v for k, v in report["drops"].items() if "projector" in k or "mapper" in k), report["drops"]
    for stage in ("analyzer", "projector", "mapper", "end_to_end", "transport.frame"):
        lat = report["latency"][stage]
        assert 0 <= lat["p50_ms"] <= lat["p95_ms"], (stage, lat)
    # the report's IoU is what `semmap score` computes from the files written
    score = subprocess.run([sys.executable, "-m", "services.cli", "score", "--truth", str(out / "truth.geojson"),
                            "--pred", str(out / "crowd.geojson"), "--json"], capture_output=True, text=True,
                           check=True)  # fmt: skip
    assert json.loads(score.stdout)["iou"] == pytest.approx(report["iou"], abs=1e-12)
    assert 0.0 < report["iou_observed"] <= 1.0
    assert cv2.imread(str(out / "preview.png")).shape == (1000, 1000, 3)


def _exit_counters(log: Path) -> dict[str, int]:
    """The counters a service logged at exit (common/runtime.py: ``<service>/<instance> counters: k=v, ...``)."""
    line = next(x for x in reversed(log.read_text().splitlines()) if " counters: " in x)
    text = line.split(" counters: ", 1)[1]
    return {} if text == "nothing counted" else {k: int(v) for k, v in (kv.rsplit("=", 1) for kv in text.split(", "))}


def test_the_report_holds_the_counters_the_services_had_at_exit(run: tuple[Path, dict[str, Any]]) -> None:
    """The report's counters were read before the stops: the mapper's last MapState and file write,
    made while it drains, were missing (maps.published 286 where its exit log said 287)."""
    out, report = run
    services = report["services"]
    assert {"mapper/mapper", "groundstation/groundstation", "projector/projector", "analyzer/analyzer1"} <= set(
        services
    )
    for key, counters in services.items():
        assert counters == _exit_counters(out / "logs" / f"{key.split('/')[1]}.log"), key
    assert services["mapper/mapper"]["maps.published"] >= 1


def test_the_map_files_are_what_google_earth_and_gis_tools_expect(run: tuple[Path, dict[str, Any]]) -> None:
    out, _ = run
    gj = json.loads((out / "crowd.geojson").read_text())
    geoms = [shape(f["geometry"]) for f in gj["features"]]
    assert geoms and all(g.is_valid and g.exterior.is_ccw for g in geoms)
    assert all(not h.is_ccw for g in geoms for h in g.interiors)
    lon, lat = geoms[0].exterior.coords[0][:2]
    assert 22.9 < lon < 23.0 and 40.6 < lat < 40.7  # longitude first
    ns = {"k": "http://www.opengis.net/kml/2.2"}
    root = ET.parse(out / "crowd.kml").getroot()
    polys = root.findall(".//k:Placemark/k:Polygon", ns)
    assert len(polys) == len(geoms)
    for p in polys:
        assert p.findtext("k:altitudeMode", namespaces=ns) == "clampToGround"
        ring = p.findtext("k:outerBoundaryIs/k:LinearRing/k:coordinates", namespaces=ns).split()
        assert ring[0] == ring[-1] and len(ring) >= 4
        xy = [tuple(map(float, c.split(",")[:2])) for c in ring]
        assert Polygon(xy).exterior.is_ccw
    assert all(pm.findtext("k:description", namespaces=ns) for pm in root.findall(".//k:Placemark", ns))


def _perturb(src: Path, dst: Path, column: str, delta: float) -> Path:
    shutil.copytree(src, dst)
    rows = list(csv.DictReader((src / "telemetry.csv").open()))
    with (dst / "telemetry.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            r[column] = f"{float(r[column]) + delta:.4f}"
            w.writerow(r)
    return dst


@pytest.mark.parametrize(
    "error",
    # "clock offset ignored" (0.5 s off) runs with `pytest -m slow`: "clock +0.3 s" takes the same path
    ["yaw +5 deg", "pitch +1.5 deg", "clock +0.3 s", pytest.param("clock offset ignored", marks=pytest.mark.slow)],
)
def test_the_check_fails_when_the_geometry_is_wrong(
    bundle: Path, memo: str, run: tuple[Path, dict[str, Any]], tmp_path: Path, error: str
) -> None:
    offset = None
    analyzer: tuple[str, ...] = FP32
    if error.startswith("yaw"):
        flight = _perturb(bundle, tmp_path / "b", "gimbal_yaw", 5.0)
    elif error.startswith("pitch"):
        flight = _perturb(bundle, tmp_path / "b", "gimbal_pitch", 1.5)
        # the scale that the true telemetry gives (`run`'s), so that the wrong pitch moves only the
        # projection: the frames are mapped again, not analysed again at a scale 1 % off
        analyzer = (*FP32, f"--scale={TRUE_SCALE}")
    else:
        flight = bundle
        offset = OFFSET_S + 0.3 if "0.3" in error else 0.0
    opts = ProcessOptions(clock_offset_s=offset, groundstation=False, analyzer_args=analyzer, heatmap_cache=memo)
    out = tmp_path / "out"
    report = process([flight], out, opts)
    problems = map_problems(out / "truth.geojson", out / "crowd.geojson")
    assert problems, f"{error}: the end-to-end check did not notice"
    # the same frames at the same scale: mapped again, not analysed again
    assert report["services"]["analyzer/analyzer1"].get("heatmaps.reused") == report["frames"], report["services"]


async def _run_with_a_crash(bundle: Path, out: Path, victim: str, memo: str) -> dict[str, Any]:
    """The services as `semmap process` runs them; once the mapper has fused 15 frames, ``victim``
    is killed with SIGKILL and started again (same name, same folder), and the replay goes on. The
    kill waits for the mapper's progress, not for time, so heatmaps from the cache test the same."""
    import asyncio
    import signal

    from common.bus import Bus, Intake, Overflow
    from common.config import BusConfig
    from common.counters import Counters
    from services.process import Topology, watch

    top = Topology(out, ProcessOptions())
    args = {
        "mapper": ("mapper", "--out", str(out)),
        "projector": ("projector", "--bundle", str(bundle), "--lossless"),
        "analyzer": ("analyzer", "--lossless", *FP32, f"--heatmap-cache={memo}"),
    }
    try:
        await top.start("router", "router")
        bus = await Bus.open(BusConfig(connect=(top.endpoint,), listen=("tcp/127.0.0.1:0",)))
        try:
            progress = Intake("progress", 100_000, Overflow.REJECT_NEW, Counters())
            bus.subscribe(bus.keys.progress_of_stage("mapper"), progress)
            procs = {name: await top.start(name, *a) for name, a in args.items()}
            for name in args:
                assert not await watch(top, asyncio.ensure_future(bus.wait_alive([name], 300.0)), name)
            report = out / "replay.json"
            # the frames as `semmap process` sends them, so the map can be compared with its run
            replay = await top.start("replay", "replay", "--bundle", str(bundle), "--lossless", "--report",
                                     str(report), "--idle-timeout-s", "60",
                                     f"--encoding={ProcessOptions().frame_encoding}")  # fmt: skip
            top.procs.remove(replay)
            for _ in range(15):
                assert await asyncio.wait_for(progress.get(), 120.0) is not None
            procs[victim].proc.send_signal(signal.SIGKILL)
            await procs[victim].proc.wait()
            top.procs.remove(procs[victim])
            procs[victim] = await top.start(victim, *args[victim])
            assert await asyncio.wait_for(replay.proc.wait(), 300.0) == 0, replay.tail()
            rep: dict[str, Any] = json.loads(report.read_text())
        finally:
            await bus.close()
        await top.stop([procs["analyzer"], procs["projector"]])
        await top.stop([procs["mapper"]])
    finally:
        await top.stop(top.procs, timeout=10.0)
    return rep


@pytest.mark.parametrize(
    "victim",
    # the mapper's case runs every time and takes the replay's resending path the other two take
    # too; the analyzer's and projector's (about 50 s each) run with `pytest -m slow`
    ["mapper", pytest.param("analyzer", marks=pytest.mark.slow), pytest.param("projector", marks=pytest.mark.slow)],
)
def test_a_service_killed_mid_flight_and_restarted_loses_nothing(
    bundle: Path, memo: str, run: tuple[Path, dict[str, Any]], tmp_path: Path, victim: str
) -> None:
    import asyncio

    from common.sim.score import score_files

    out = tmp_path / "out"
    rep = asyncio.run(_run_with_a_crash(bundle, out, victim, memo))
    assert rep["frames_done"] == rep["frames_published"], rep  # every frame finished, none given up
    same = score_files(run[0] / "crowd.geojson", out / "crowd.geojson")
    assert same.iou >= 0.99, same


# -- a cut radio link ------------------------------------------------------------------------------
def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


@pytest.fixture
def two_hosts() -> Any:
    """A drone host and a ground host: two network namespaces joined by a veth pair (10.77.0.2 and
    10.77.0.1). Skipped, saying why, where namespaces cannot be made."""
    import os

    tag = f"{os.getpid() % 10000}"
    drone, ground = f"smd{tag}", f"smg{tag}"
    try:
        _ip("netns", "add", drone)
    except (subprocess.CalledProcessError, FileNotFoundError) as err:
        pytest.skip(f"cannot create network namespaces here (needs root and iproute2): {err}")
    try:
        _ip("netns", "add", ground)
        _ip("link", "add", f"vd{tag}", "type", "veth", "peer", "name", f"vg{tag}")
        _ip("link", "set", f"vd{tag}", "netns", drone)
        _ip("link", "set", f"vg{tag}", "netns", ground)
        for ns, dev, addr in ((drone, f"vd{tag}", "10.77.0.2/24"), (ground, f"vg{tag}", "10.77.0.1/24")):
            _ip("-n", ns, "addr", "add", addr, "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        yield drone, ground, f"vd{tag}"
    finally:
        for ns in (drone, ground):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, check=False)


def test_a_radio_link_cut_for_30_s_loses_nothing_and_the_map_catches_up(
    bundle: Path, memo: str, run: tuple[Path, dict[str, Any]], tmp_path: Path, two_hosts: tuple[str, str, str]
) -> None:
    """Drone side (replay, analyzer, projector) and ground side (router, mapper) on two hosts; the
    flight is replayed losslessly; once the mapper has fused CUT_AFTER frames, the link goes down for
    30 s. Regions made meanwhile wait in the projector's cache, the replay waits for the mapper's word;
    after the link is back the mapper fetches what it missed, the replay sends the unfinished frames
    again, and the map is the uninterrupted run's. The analyzer takes `run`'s heatmaps from the cache
    (the same frames at the same scale): the cut waits for the mapper's progress, not for time, so it
    falls mid-flight however fast the frames go (at most the replay's window of 6 more are in flight)."""
    import signal
    import sys as _sys
    import time

    from common.sim.score import score_files

    drone, ground, dev = two_hosts
    out = tmp_path / "ground"
    ep = "tcp/10.77.0.1:7447"
    frames = json.loads((bundle / "bundle.json").read_text())["frames"]
    py = [_sys.executable, "-m", "services.cli"]
    procs: list[subprocess.Popen[bytes]] = []
    logs = tmp_path / "logs"
    logs.mkdir()

    def start(ns: str, name: str, *cmd: str) -> subprocess.Popen[bytes]:
        f = (logs / f"{name}.log").open("wb")
        p = subprocess.Popen(["ip", "netns", "exec", ns, *py, *cmd], stdout=f, stderr=subprocess.STDOUT)
        procs.append(p)
        return p

    try:
        start(ground, "router", "run", "router", "--listen", ep)
        probe = subprocess.Popen(["ip", "netns", "exec", ground, _sys.executable, "-m", "tests.e2e.progress_probe", ep,
                                  "mapper", str(CUT_AFTER), "240"], stdout=subprocess.PIPE)  # fmt: skip
        procs.append(probe)
        assert probe.stdout is not None and probe.stdout.readline() == b"subscribed\n"
        start(ground, "mapper", "run", "mapper", "--connect", ep, "--out", str(out), "--instance", "m1")
        peer = ("--connect", ep, "--listen", "tcp/10.77.0.2:0")
        start(drone, "projector", "run", "projector", *peer, "--bundle", str(bundle), "--lossless")
        start(drone, "analyzer", "run", "analyzer", *peer, "--bundle", str(bundle), "--lossless", *FP32,
              f"--heatmap-cache={memo}")  # fmt: skip
        replay = start(drone, "replay", "run", "replay", *peer, "--bundle", str(bundle), "--lossless",
                       "--idle-timeout-s", "180", "--report", str(tmp_path / "replay.json"),
                       f"--encoding={ProcessOptions().frame_encoding}")  # fmt: skip
        # the replay waits for every service's token itself; the test waits for the mapper's progress
        assert probe.wait(timeout=300) == 0, "the mapper fused no frames: " + (logs / "mapper.log").read_text()[-2000:]
        _ip("-n", drone, "link", "set", dev, "down")
        time.sleep(30.0)  # the scenario: the link is down for 30 s
        _ip("-n", drone, "link", "set", dev, "up")
        assert replay.wait(timeout=300) == 0, (logs / "replay.log").read_text()[-3000:]
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            p.wait(timeout=60)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    rep = json.loads((tmp_path / "replay.json").read_text())
    assert rep["frames_done"] == rep["frames_published"] == frames, rep
    assert rep["counters"].get("frames.resent", 0) > 0, rep["counters"]  # the cut fell mid-flight
    mapper_log = (logs / "mapper.log").read_text()
    assert f"regions.accepted={frames}" in mapper_log, mapper_log[-2000:]
    same = score_files(run[0] / "crowd.geojson", out / "crowd.geojson")
    assert same.iou >= 0.99, same
