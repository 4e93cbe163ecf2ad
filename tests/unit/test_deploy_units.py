"""deploy/edge/ (the drone's companion computer) and deploy/ground/: systemd units and their profiles.

Every unit's ``ExecStart`` is read as systemd runs it (``${VAR}`` from the unit's environment file)
and parsed by semmap's own parser; its settings and Zenoh configuration are built the way
``semmap run`` builds them in that environment; every ``SEMMAP_*`` variable of a profile must be a
real setting (the loader ignores unknown names silently); ``systemd-analyze verify`` reads the units.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from services.runner import SERVICES
from tests.deploy_checks import (
    ROOT,
    CommandError,
    build_command,
    env_problems,
    exec_argv,
    read_env_file,
    read_unit,
    used_variables,
)

SIDES = {"edge": ROOT / "deploy" / "edge", "ground": ROOT / "deploy" / "ground"}
SEMMAP = "/opt/semmap/bin/semmap"
UNITS = sorted(p for d in SIDES.values() for p in d.glob("*.service"))


def profile(side: str) -> dict[str, str]:
    return read_env_file(SIDES[side] / f"{side}.env")


def unit_argv(path: Path) -> list[str]:
    unit = read_unit(path)
    (exec_start,) = unit["Service"]["ExecStart"]
    argv = exec_argv(exec_start, profile(path.parent.name))
    assert argv[0] == SEMMAP, path.name
    return argv[1:]


def test_the_sides_run_the_services_the_issue_names() -> None:
    services = {side: {unit_argv(p)[1] for p in UNITS if p.parent.name == side} for side in SIDES}
    # the drone: its router (towards the ground), the analyzer, the projector and a source: the
    # live inputs (ingest) or the replay of a recorded bundle
    assert services["edge"] == {"router", "analyzer", "projector", "ingest", "replay"}
    assert "ingest" in SERVICES
    assert services["ground"] == {"router", "mapper", "groundstation"}
    assert {p.name for p in UNITS} == {f"semmap-{s}.service" for side in services.values() for s in side}


@pytest.mark.parametrize("path", UNITS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_unit_runs_a_semmap_command_as_semmap_with_its_profile(path: Path) -> None:
    unit = read_unit(path)
    service = unit["Service"]
    assert unit["Unit"]["Description"][0].startswith("semmap: ")
    assert service["User"] == ["semmap"] and service["Group"] == ["semmap"]
    assert service["Restart"] == ["on-failure"]
    assert service["EnvironmentFile"] == [f"/etc/semmap/{path.parent.name}.env"]
    # numba's cache in the unit's cache directory (/var/cache/semmap), which systemd makes for User=
    assert "NUMBA_CACHE_DIR=/var/cache/semmap/numba" in service["Environment"]
    assert service["CacheDirectory"] == ["semmap"]
    argv = unit_argv(path)
    assert argv[:2] == ["run", path.stem.removeprefix("semmap-")]
    if argv[1] in ("projector", "replay", "mapper", "groundstation"):
        assert service["StateDirectory"] == ["semmap"]  # /var/lib/semmap: the bundle, the outputs
    # a source ends with its flight: started by hand, not at boot
    assert ("Install" in unit) == (path.stem != "semmap-replay")


@pytest.mark.parametrize("side", sorted(SIDES))
def test_the_profiles_hold_only_real_settings_and_variables_the_units_use(side: str) -> None:
    env = profile(side)
    assert env_problems(env) == []
    units = SIDES[side].glob("*.service")
    used = set().union(*(used_variables(read_unit(p)["Service"]["ExecStart"][0]) for p in units))
    assert {k for k in env if not k.startswith("SEMMAP_")} == used
    assert env["SEMMAP_MODE"] == "client"


@pytest.mark.parametrize("path", UNITS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_unit_builds_its_settings_and_zenoh_session(path: Path) -> None:
    side = path.parent.name
    env = profile(side)
    built = build_command(unit_argv(path), env)
    name = built.args.service
    if name == "router":
        assert built.bus.mode == "router"
        if side == "edge":  # the drone's router: local listener, the ground over the radio
            assert built.bus.listen == ("tcp/127.0.0.1:7447",)
            assert built.bus.connect == (env["GROUND_ROUTER"],)
        else:
            assert built.bus.listen == ("tcp/0.0.0.0:7447",) and built.bus.connect == ()
    else:  # every other service is a client of its side's router
        assert built.bus.mode == "client" and built.bus.connect == ("tcp/127.0.0.1:7447",)
        assert "connect/timeout_ms:-1" in built.bus.cfg
    if name == "analyzer":
        assert built.settings.bf16 == "off" and built.settings.threads > 0 and not built.settings.lossless
    if name in ("projector", "replay"):
        assert built.settings.bundle == "/var/lib/semmap/bundle"
    if name in ("mapper", "groundstation"):
        assert built.settings.out.startswith("/var/lib/semmap/")


def test_the_checks_catch_a_broken_unit_and_a_broken_profile(tmp_path: Path) -> None:
    good = (SIDES["edge"] / "semmap-analyzer.service").read_text()
    with pytest.raises(CommandError, match="--treads"):
        build_command(["run", "analyzer", "--treads", "4"], profile("edge"))
    with pytest.raises(ValueError, match="GROUND"):
        exec_argv(f"{SEMMAP} run router --connect ${{GROUND}}", profile("edge"))
    broken = tmp_path / "semmap-analyzer.service"
    broken.write_text(good.replace("run analyzer", "run analyser"))
    with pytest.raises(CommandError, match="analyser"):
        build_command(exec_argv(read_unit(broken)["Service"]["ExecStart"][0], profile("edge"))[1:], profile("edge"))
    assert env_problems({**profile("edge"), "SEMMAP_ANALYZER_BF16": "maybe"})
    assert env_problems({**profile("edge"), "SEMMAP_PROJECTOR_BUNLDE": "/var/lib/semmap/bundle"})
    assert env_problems({**profile("edge"), "SEMMAP_CONECT": "tcp/127.0.0.1:7447"})


def _verify(units: list[Path]) -> list[str]:
    """What ``systemd-analyze verify`` says of ``units``, less that semmap is not installed in
    /opt/semmap where the tests run."""
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed")
    res = subprocess.run([analyze, "verify", *map(str, units)], capture_output=True, text=True, timeout=120)
    expected = f"Command {SEMMAP} is not executable: No such file or directory"
    return [ln for ln in (res.stdout + res.stderr).splitlines() if ln.strip() and not ln.endswith(expected)]


def test_systemd_analyze_verify_reads_the_units(tmp_path: Path) -> None:
    assert _verify(UNITS) == []
    broken = tmp_path / "semmap-mapper.service"
    text = (SIDES["ground"] / "semmap-mapper.service").read_text()
    broken.write_text(text.replace("Restart=on-failure", "Restart=on-failure\nRestartSecs=2"))
    assert any("RestartSecs" in ln for ln in _verify([broken]))


@pytest.mark.parametrize("path", UNITS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_the_detector_cache_is_in_the_units_cache_directory(path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # cache_root()'s default is beside the installed package (/opt/semmap/lib/.../site-packages),
    # which belongs to root: the analyzer's ONNX export and torch.compile's kernels would fail there
    from common.model.cache import cache_root

    service = read_unit(path)["Service"]
    monkeypatch.delenv("SEMMAP_CACHE_DIR", raising=False)
    for line in service["Environment"]:
        key, _, value = line.partition("=")
        monkeypatch.setenv(key, value)
    (cache_dir,) = service["CacheDirectory"]
    assert cache_root().is_relative_to(Path("/var/cache") / cache_dir)
