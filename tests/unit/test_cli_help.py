"""What `semmap ... --help` says: every flag described with its default, as a user writes it."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import pytest

from common.sim.scene import SCENES
from services.cli import build_parser
from services.runner import SERVICES


def _sub(p: argparse.ArgumentParser, *names: str) -> argparse.ArgumentParser:
    for name in names:
        action = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
        p = action.choices[name]
    return p


def test_list_defaults_of_run_are_written_as_the_environment_takes_them() -> None:
    """replay's --wait-for said "(default ('analyzer', 'projector', 'mapper'))", a Python tuple."""
    p = build_parser()
    for name in SERVICES:
        text = _sub(p, "run", name).format_help()
        assert "('" not in text and "',)" not in text, name
    replay = " ".join(_sub(p, "run", "replay").format_help().split())
    assert "(repeat the flag for each; default analyzer,projector,mapper)" in replay
    analyzer = " ".join(_sub(p, "run", "analyzer").format_help().split())
    assert "(repeat the flag for each; default crowd=)" in analyzer


@pytest.mark.parametrize("name", ["--out", "--seed", "--width", "--height", "--fps", "--drone", "--yaw", "--scene"])
def test_every_flag_of_simulate_is_described_with_its_default(name: str) -> None:
    sim = _sub(build_parser(), "simulate")
    action = next(a for a in sim._actions if name in a.option_strings)
    assert action.help, name
    if action.default is not None:
        assert action.help.endswith(" (default %(default)s)"), name
    text = " ".join(sim.format_help().split())
    assert "--seed SEED seed of the scene's people and of the telemetry's noise (default 0)" in text
    assert "--fps FPS video frames per second (default 10.0)" in text


def _leaves(p: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
    return [p] if not subs else [leaf for a in subs for child in a.choices.values() for leaf in _leaves(child)]


def test_readme_lists_every_command() -> None:
    """README's Commands list missed `bench overload`, `model sheet`, `model export`, `demo --scene`
    and `ingest` among `semmap run`'s services."""
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    lines = [line for line in readme.splitlines() if line.startswith("semmap ")]
    run_line = next(line for line in lines if line.startswith("semmap run analyzer|"))
    bench = " ".join(line for line in lines if line.startswith("semmap bench "))
    p = build_parser()
    for leaf in _leaves(p):
        prog = leaf.prog
        if prog.startswith("semmap run "):
            assert prog.removeprefix("semmap run ") in run_line.split()[2].split("|"), prog
        elif prog == "semmap bench":
            what = next(a for a in leaf._actions if a.dest == "what")
            for choice in what.choices or ():
                assert f" {choice}" in bench or f"|{choice}" in bench, choice
        else:
            assert any(line.startswith(f"{prog} ") for line in lines), prog
    demo = next(line for line in lines if line.startswith("semmap demo "))
    for flag in ("--out", "--drones", "--scene", "--fusion"):
        assert flag in demo, flag


@pytest.mark.parametrize("service", sorted(SERVICES))
def test_every_flag_of_run_has_a_help_text(service: str) -> None:
    """`semmap run <service> --help` listed --mode with no text; a settings field without ``help``
    metadata would show only its default."""
    p = _sub(build_parser(), "run", service)
    bare = [a.option_strings[0] for a in p._actions if a.option_strings and not (a.help or "").strip()]
    assert not bare, f"{service}: flags without a help text: {bare}"
    for f in dataclasses.fields(SERVICES[service].settings_class()):
        assert str(f.metadata.get("help", "")).strip(), f"{service}: settings field {f.name} has no help metadata"


def test_demo_refuses_an_unknown_scene_at_parse_time_and_lists_the_scenes(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """`semmap demo --scene X` took any name and failed only later, in build_scene (after the
    parse, when the flight was simulated); its help said the names in words of its own."""
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["demo", "--scene", "forest"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "argument --scene: invalid choice: 'forest'" in err, err
    for scene in SCENES:
        assert repr(scene) in err, (scene, err)
    demo = " ".join(_sub(build_parser(), "demo").format_help().split())
    assert f"the preset scene flown over: {', '.join(SCENES)} (default square)" in demo, demo
