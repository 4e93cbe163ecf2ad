"""The analyzer's overlay (HTTP and PNG) and the replay's telemetry messages."""

from __future__ import annotations

import urllib.request
from pathlib import Path

import cv2
import numpy as np

from common.model import Heatmap
from common.sim.bundle import write_telemetry_csv
from common.sim.flight import Telemetry
from common.telemetry import read_track
from services.analyzer.overlay import Overlay, compose
from services.sources.replay import telemetry_messages
from tests.ports import free_port


def _heatmap() -> Heatmap:
    prob = np.zeros((4, 6), np.float32)
    prob[1:3, 2:4] = 0.9
    return Heatmap(prob=prob, frame_w=96, frame_h=64, stride=(16.0, 16.0), offset=(8.0, 8.0), scale=(1.0, 1.0))


def test_the_overlay_colours_exactly_the_cells_called_crowd() -> None:
    img = np.full((64, 96, 3), 128, np.uint8)
    out = compose(img, _heatmap())
    changed = np.any(out != img, axis=2)
    # cells (1..2, 2..3) span pixels x 32..63, y 16..47 around their centres (8 + 16 j, 8 + 16 i)
    assert changed[24:40, 40:56].all()
    assert not changed[:8].any() and not changed[:, :24].any() and not changed[:, 72:].any()


def test_the_overlay_serves_the_newest_frame_over_http_and_writes_pngs(tmp_path: Path) -> None:
    port = free_port()
    ov = Overlay(port=port, directory=str(tmp_path))
    ov.start()
    try:
        ov.update("d1", np.zeros((64, 96, 3), np.uint8), _heatmap())
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/frame.jpg", timeout=10) as r:
            assert r.headers["Content-Type"] == "image/jpeg"
            pic = cv2.imdecode(np.frombuffer(r.read(), np.uint8), cv2.IMREAD_COLOR)
        assert pic.shape == (64, 96, 3)
        assert cv2.imread(str(tmp_path / "d1.png")).shape == (64, 96, 3)
    finally:
        ov.stop()


def test_replay_turns_every_sample_into_gps_and_gimbal_on_the_telemetry_clock(tmp_path: Path) -> None:
    n = 5
    t = np.arange(n) * 0.1
    tel = Telemetry(
        stamp_ns=(1_000_000_000 + t * 1e9).astype(np.int64), t_video=t, lat=40.0 + t * 1e-4, lon=np.full(n, 22.0),
        alt=np.full(n, 135.0), rel_alt=np.full(n, 100.0), yaw=np.array([179.0, -179.0, 0.0, 10.0, 20.0]),
        pitch=np.full(n, -75.0), roll=np.zeros(n),
    )  # fmt: skip
    path = tmp_path / "telemetry.csv"
    write_telemetry_csv(tel, 24.0, path)
    msgs = telemetry_messages(read_track(path), "d9", video_start_ns=0)
    gps = [m for _, k, m in msgs if k == "gps"]
    gim = [m for _, k, m in msgs if k == "gimbal"]
    assert len(gps) == len(gim) == n
    assert [m.stamp_ns for m in gps] == list(tel.stamp_ns)
    assert gps[2].lat == 40.00002 and gps[2].rel_alt == 100.0 and gps[2].alt_ref == "ellipsoid"
    assert [g.yaw for g in gim[:2]] == [179.0, -179.0] and gim[0].drone == "d9"


def test_samples_without_a_clock_are_placed_on_the_video_clock_and_keep_their_angles(tmp_path: Path) -> None:
    # a file with video times only (an SRT without date lines, a generic CSV without stamp_ns): the
    # sample at t_video s is sent at video_start_ns + t_video; each angle in its own field, a missing
    # roll as 0 (level), heights with their reference
    path = tmp_path / "telemetry.csv"
    path.write_text(
        "t_video,lat,lon,alt,alt_ref,rel_alt,gimbal_yaw,gimbal_pitch,gimbal_roll\n"
        "0.0,40.0,22.0,150.0,amsl,100.0,30.0,-60.0,2.0\n"
        "0.5,40.0001,22.0,151.0,amsl,101.0,31.0,-61.0,\n"
    )
    start = 1_700_000_000_000_000_000
    msgs = telemetry_messages(read_track(path), "d1", video_start_ns=start)
    assert [(s, k) for s, k, _ in msgs] == [(start, "gps"), (start, "gimbal"), (start + 500_000_000, "gps"),
                                            (start + 500_000_000, "gimbal")]  # fmt: skip
    gps = [m for _, k, m in msgs if k == "gps"]
    gim = [m for _, k, m in msgs if k == "gimbal"]
    assert [(g.lat, g.alt, g.alt_ref, g.rel_alt) for g in gps] == [(40.0, 150.0, "amsl", 100.0),
                                                                   (40.0001, 151.0, "amsl", 101.0)]  # fmt: skip
    assert [(g.yaw, g.pitch, g.roll) for g in gim] == [(30.0, -60.0, 2.0), (31.0, -61.0, 0.0)]
    assert all(m.stamp_ns == s for s, _, m in msgs)


def test_the_overlay_forgets_a_drone_and_removes_its_picture(tmp_path: Path) -> None:
    """A drone the analyzer evicted (idle for drone_idle_s): its PNG goes with it, the others stay,
    and it is written afresh if it comes back (not held back by the half-second pace)."""
    ov = Overlay(directory=str(tmp_path))
    img = np.zeros((64, 96, 3), np.uint8)
    ov.update("d1", img, _heatmap())
    ov.update("d2", img, _heatmap())
    ov.forget("d1")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d2.png"]
    ov.update("d1", img, _heatmap())
    assert (tmp_path / "d1.png").exists()
