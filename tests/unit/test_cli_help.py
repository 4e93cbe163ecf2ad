"""What `semmap ... --help` says: every flag described with its default, as a user writes it."""

from __future__ import annotations

import argparse

import pytest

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
