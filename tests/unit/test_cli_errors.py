"""An error a command raises is said under that command's own name, as argparse's own errors are
(`semmap bundle make: error: ...`, not `semmap bundle: error: ...`)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.cli import build_parser, main
from services.process import ProcessError, Topology


@pytest.mark.parametrize(
    ("argv", "prog"),
    [
        (["bundle", "make", "--video", "{tmp}/no.mp4", "--telemetry", "{tmp}/no.srt", "--out", "{tmp}/b"],
         "semmap bundle make"),
        (["model", "export", "--weights", "{tmp}/no.pt", "--onnx", "{tmp}/x.onnx"], "semmap model export"),
        (["run", "mapper", "--config", "{tmp}/no.toml"], "semmap run mapper"),
        (["score", "--truth", "{tmp}/no.geojson", "--pred", "{tmp}/no.kml"], "semmap score"),
        (["process", "{tmp}/no_bundle", "--out", "{tmp}/o"], "semmap process"),
    ],
)  # fmt: skip
def test_errors_name_the_command_run(
    argv: list[str], prog: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([a.format(tmp=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"{prog}: "), err


def test_every_command_knows_its_name() -> None:
    p = build_parser()
    names = {"bundle check x": "semmap bundle check", "model average a b --out c": "semmap model average",
             "run router": "semmap run router", "bench model": "semmap bench", "health mapper": "semmap health",
             "demo": "semmap demo"}  # fmt: skip
    for argv, prog in names.items():
        assert p.parse_args(argv.split()).command_prog == prog


def _bundle_with_truth(root: Path, truth: str) -> Path:
    """A bundle folder load_bundle takes (its video and telemetry never read here) with ``truth``."""
    root.mkdir()
    (root / "video.mp4").write_bytes(b"")
    (root / "telemetry.SRT").write_text("")
    (root / "truth.geojson").write_text(truth)
    meta = {"format": "semmap-bundle", "drone": "d1", "origin": {"lat": 40.6, "lon": 22.9},
            "camera": {"width": 160, "height": 90, "focal_mm": 4.5, "sensor_w_mm": 6.4, "sensor_h_mm": 3.6},
            "telemetry": {"srt": "telemetry.SRT"}, "video": "video.mp4", "fps": 2.0, "frames": 4,
            "video_start_ns": 0, "truth": "truth.geojson"}  # fmt: skip
    (root / "bundle.json").write_text(json.dumps(meta))
    return root


def test_process_refuses_a_bad_truth_before_any_service_starts(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A truth that is not GeoJSON/KML of regions failed `semmap process` only after the whole run,
    when it was scored (minutes on a real flight). The services are a stand-in that counts starts."""
    started: list[str] = []

    async def start(self: Topology, name: str, service: str, *args: str) -> None:
        started.append(name)
        msg = "stand-in: no services here"
        raise ProcessError(msg)

    monkeypatch.setattr(Topology, "start", start)
    bundle = _bundle_with_truth(tmp_path / "b", "[1, 2]")
    assert main(["process", str(bundle), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("semmap process: error: ") and "truth.geojson: not a GeoJSON FeatureCollection" in err, err
    assert started == []
    assert not (tmp_path / "out").exists()
