"""`semmap health`: against real liveliness tokens and a real `semmap run router` on 127.0.0.1."""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from common.config import BusConfig, ConfigError
from common.keys import Keys
from services.cli import main
from services.health import check, probe_config

from .conftest import free_port


@pytest.fixture
def router() -> Iterator[str]:
    """A Zenoh router session on a free loopback port; its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = zenoh.Config()
    for key, value in (("mode", '"router"'), ("listen/endpoints", json.dumps([endpoint])),
                       ("scouting/multicast/enabled", "false")):  # fmt: skip
        conf.insert_json5(key, value)
    session = zenoh.open(conf)
    try:
        yield endpoint
    finally:
        session.close()  # type: ignore[no-untyped-call]


@pytest.fixture
def token(router: str) -> Iterator[zenoh.LivelinessToken]:
    """``semmap/@alive/mapper/m1``, declared by a client of the router, as a warm mapper would."""
    conf = zenoh.Config()
    for key, value in (("mode", '"client"'), ("connect/endpoints", json.dumps([router])),
                       ("scouting/multicast/enabled", "false")):  # fmt: skip
        conf.insert_json5(key, value)
    session = zenoh.open(conf)
    tok = session.liveliness().declare_token(Keys().alive("mapper", "m1"))
    try:
        yield tok
    finally:
        tok.undeclare()
        session.close()  # type: ignore[no-untyped-call]


def _check(endpoint: str, service: str, instance: str = "", timeout: float = 10.0) -> str | None:
    return asyncio.run(check(probe_config(BusConfig(connect=(endpoint,)), timeout), service, instance, timeout))


def test_a_token_of_the_service_or_of_the_instance_is_health(router: str, token: object) -> None:
    assert _check(router, "mapper") is None
    assert _check(router, "mapper", "m1") is None


def test_no_token_of_that_service_or_instance_is_not(router: str, token: object) -> None:
    why = _check(router, "analyzer", timeout=1.0)
    assert why is not None and "semmap/@alive/analyzer/*" in why
    why = _check(router, "mapper", "m2", timeout=1.0)
    assert why is not None and "semmap/@alive/mapper/m2" in why
    assert _check(router, "mapper", "m1", timeout=1.0) is None


def test_no_router_is_not_health_and_the_probe_is_bounded_by_its_timeout() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # a file may say connect/timeout_ms: -1 (wait forever); the probe's own bound comes last
    cfg = probe_config(BusConfig(connect=(endpoint,), cfg=("connect/timeout_ms:-1",)), 1.0)
    assert cfg.mode == "client" and cfg.cfg[-2] == "connect/timeout_ms:1000"
    why = asyncio.run(asyncio.wait_for(check(cfg, "mapper", "", 1.0), 15.0))
    assert why is not None and "could not open a Zenoh session" in why


def test_the_command_exits_0_1_or_2(router: str, token: object, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["health", "mapper", "--connect", router, "--instance", "m1"]) == 0
    assert "mapper/m1: alive" in capsys.readouterr().out
    assert main(["health", "projector", "--connect", router, "--timeout", "1"]) == 1
    assert "projector is not alive" in capsys.readouterr().err
    assert main(["health", "mapper", "--connect", router, "--cfg", "transport/bogus:1"]) == 2
    with pytest.raises(ConfigError):
        probe_config(BusConfig(), 0.0)


def test_host_in_the_instance_is_read_as_the_service_reads_it(
    router: str, token: object, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(socket, "gethostname", lambda: "1")  # the service would be --instance m{host}
    assert main(["health", "mapper", "--connect", router, "--instance", "m{host}"]) == 0
    assert "mapper/m1: alive" in capsys.readouterr().out


def test_against_a_real_semmap_router_process() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("SEMMAP_")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "run", "router", "--listen", endpoint, "--instance", "r1"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        # the router declares its token once it is up: the probe waits for it (no sleeps)
        assert _check(endpoint, "router", "r1", timeout=120.0) is None
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err.decode(errors="replace")[-2000:]
    assert _check(endpoint, "router", timeout=1.0) is not None


def test_an_unbounded_timeout_is_a_configuration_error(capsys: pytest.CaptureFixture[str]) -> None:
    # inf has no connect/timeout_ms to give Zenoh: an OverflowError traceback (status 1) before
    with pytest.raises(ConfigError, match="--timeout must be a positive number of seconds, got inf"):
        probe_config(BusConfig(), float("inf"))
    assert main(["health", "mapper", "--connect", "tcp/127.0.0.1:1", "--timeout", "inf"]) == 2
    assert "got inf" in capsys.readouterr().err


def test_the_service_s_own_file_gives_the_bus_and_its_other_tables_are_skipped(
    router: str, token: object, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`semmap health --config` refused the file of the service it checks ('unknown section
    [mapper] (known: bus)'): a healthcheck could not share the service's settings file."""
    f = tmp_path / "mapper.toml"
    # the services' tables are not health's to check: not even a bad value in one is read
    f.write_text(f'[bus]\nconnect = ["{router}"]\n[mapper]\nfusion = "evidence"\n[projector]\nthreshold = 7\n')
    assert main(["health", "mapper", "--config", str(f), "--instance", "m1", "--timeout", "10"]) == 0
    assert "mapper/m1: alive" in capsys.readouterr().out
    f.write_text(f'[bus]\nconnect = ["{router}"]\n[mapper]\n[nonsense]\n')  # a table of no service at all
    assert main(["health", "mapper", "--config", str(f), "--timeout", "1"]) == 2
    assert "unknown section [nonsense] (known: bus, analyzer, projector" in capsys.readouterr().err
    f.write_text('[bus]\nroot = "a/*"\n[mapper]\n')  # the bus table is checked, and named
    assert main(["health", "mapper", "--config", str(f), "--timeout", "1"]) == 2
    assert f"got 'a/*' (from {f} [bus] root)" in capsys.readouterr().err
