"""A bundle made by `semmap bundle make` from the simulator's DJI-style SRT + video maps the flight as the
simulator's own bundle (generic CSV telemetry) does: both through `semmap process`, IoU >= 0.99.

The SRT holds what a DJI SRT holds: positions to 6 decimals (up to 5.5 cm off), where the CSV has 8.
Under the evidence fusion's 1 m cells that alone moves the map by 1.3 % (IoU 0.987, measured: the
CSV bundle against itself with rounded positions; 0.993 with the union fusion). So the CSV bundle
gets the SRT's precision, and then the maps agree (1.0 measured): a wrong clock (0.12 s = 1.2 m
here), height (geoid N, abs_alt), origin or camera in the bundle would show.

The analyzer's inference scale is given (the one its telemetry gives here: 100 m up, pitch -75,
fx 896 px): with ``scale = telemetry`` a frame the analyzer takes before its first telemetry has
arrived runs at the default scale, a race between two Zenoh subscriptions that made frame 0's
footprint differ between two runs of the same bundle (7558 vs 9639 m2, IoU 0.95). Both runs use one
backend for the same reason."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

from common.sim.bundle import simulate
from common.sim.flight import FlightPlan
from common.sim.score import score_files
from services.process import ProcessOptions, process
from tests.e2e.cover import FP32, TRUE_SCALE


def _round_positions(path: Path, decimals: int) -> None:
    rows = list(csv.DictReader(path.open()))
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows({**r, "lat": f"{float(r['lat']):.{decimals}f}", "lon": f"{float(r['lon']):.{decimals}f}"}
                    for r in rows)  # fmt: skip


def test_the_map_made_through_the_srt_bundle_equals_the_one_made_through_the_csv(
    tmp_path: Path, heatmap_memo: str
) -> None:
    # semmap simulate --pattern cover --speed 10 --fps 0.5 --frames 10 --gps-noise 0 --angle-noise 0: the
    # first 10 frames of test_process's cover flight already see the crowds (the comparison needs a map,
    # not all of it: about 1,100 m2 of it)
    plan = FlightPlan(pattern="cover", speed=10.0, fps=0.5, gps_sigma_h=0.0, gps_sigma_v=0.0, angle_sigma=0.0)
    sim = tmp_path / "sim"
    simulate(sim, plan=plan, frames=10, progress=False)
    meta = json.loads((sim / "bundle.json").read_text())
    o = meta["origin"]
    # the simulator's terrain is in ENU about its origin; its SRT's abs_alt is the ellipsoidal height - N,
    # its clock UTC+3; its camera is default_camera's
    make = [sys.executable, "-m", "services.cli", "bundle", "make", "--video", str(sim / "video.mp4"),
            "--telemetry", str(sim / "video.SRT"), "--terrain", str(sim / "terrain.npz"),
            "--origin", f"{o['lat']},{o['lon']},{o['h']}", "--geoid-n", str(o["geoid_undulation"]),
            "--utc-offset", str(meta["clock"]["utc_offset_s"]), "--sensor", "9.6", "5.4", "--focal", "6.72",
            "--drone", "sim1", "--out", str(tmp_path / "srt")]  # fmt: skip
    subprocess.run(make, check=True, capture_output=True, text=True)
    check = subprocess.run([sys.executable, "-m", "services.cli", "bundle", "check", str(tmp_path / "srt"), "--json"],
                           capture_output=True, text=True)  # fmt: skip
    assert check.returncode == 0, check.stdout
    assert json.loads(check.stdout)["timing"]["frames_placed"] == meta["frames"]
    _round_positions(sim / "telemetry.csv", 6)
    # one backend and arithmetic for both runs, test_process's; the heatmap cache (the session's,
    # tests/e2e/conftest.py) is keyed by the network's input, so a run reuses a heatmap only where its
    # frame's pixels are one analysed before (here: the SRT run's, and test_process's first 10 frames)
    opts = ProcessOptions(analyzer_args=("--scale", f"{TRUE_SCALE}", *FP32), groundstation=False,
                          heatmap_cache=heatmap_memo)  # fmt: skip
    csv_report = process([sim], tmp_path / "csv_map", opts)
    srt_report = process([tmp_path / "srt"], tmp_path / "srt_map", opts)
    assert srt_report["frames_done"] == csv_report["frames_done"] == meta["frames"]
    score = score_files(tmp_path / "csv_map" / "crowd.geojson", tmp_path / "srt_map" / "crowd.geojson")
    assert score.truth_area_m2 > 500.0, "the CSV flight mapped no crowd: nothing to compare"
    assert score.iou >= 0.99, score
