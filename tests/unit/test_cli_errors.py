"""An error a command raises is said under that command's own name, as argparse's own errors are
(`semmap bundle make: error: ...`, not `semmap bundle: error: ...`)."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.cli import build_parser, main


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
