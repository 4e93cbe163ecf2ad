"""`semmap health SERVICE`: is a service up? The healthcheck of a container or a unit.

A service declares its liveliness token ``<root>/@alive/<service>/<instance>`` once it is warm and
listening (``common/runtime.py``). This command opens a client session (it never listens), waits at
most ``--timeout`` seconds for a token of ``SERVICE`` (any instance, or the one ``--instance``
names) and exits 0 when there is one, 1 when there is none or no router answers, 2 on a
configuration error (like every ``semmap`` command). It waits on liveliness itself, never polls.

The bus settings come in the same layers as ``semmap run``'s (defaults < ``--config`` <
``SEMMAP_*`` < flags), so inside a service's container or unit it reaches the router the service
uses; ``--config`` may be the service's own file (its ``[bus]`` is read, the services' tables are
skipped unread, any other table is an error). Two settings are its own: the mode is always
``client`` and the connection attempt is bounded by ``--timeout`` (a file may say
``connect/timeout_ms: -1``, wait forever, for the services).
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from common.config import BusConfig, ConfigError, load_settings
from common.keys import check_name

if TYPE_CHECKING:
    from common.bus import Bus

__all__ = ["add_health_command", "check", "probe_config", "probe_settings"]

#: Retry the router quickly: a probe has seconds, not minutes (Zenoh's default starts at 1 s).
_RETRY = "connect/retry:{period_init_ms: 100, period_max_ms: 1000, period_increase_factor: 2}"


def probe_config(bus: BusConfig, timeout: float) -> BusConfig:
    """``bus`` as a probe uses it: client mode, no listener, the connection bounded by ``timeout`` s."""
    if not (math.isfinite(timeout) and timeout > 0):  # inf: no bound to give Zenoh's connect/timeout_ms
        msg = f"health: --timeout must be a positive number of seconds, got {timeout!r}"
        raise ConfigError(msg)
    bounded = (f"connect/timeout_ms:{max(1, round(timeout * 1000))}", _RETRY)
    return dataclasses.replace(bus, mode="client", listen=(), cfg=(*bus.cfg, *bounded))


async def _wait_instance(bus: Bus, service: str, instance: str, timeout: float) -> bool:
    key = bus.keys.alive(service, instance)
    up = asyncio.Event()

    def on_change(changed: str, alive: bool) -> None:
        if alive and changed == key:
            up.set()

    bus.watch_alive(key, on_change)  # undeclared when the bus closes
    try:
        await asyncio.wait_for(up.wait(), timeout)
    except TimeoutError:
        return False
    return True


async def check(cfg: BusConfig, service: str, instance: str = "", timeout: float = 5.0) -> str | None:
    """``None`` when ``service`` (or its ``instance``) holds its liveliness token within ``timeout``
    seconds, else why not. ``cfg`` is used as given (see :func:`probe_config`)."""
    from common.bus import Bus  # zenoh and numpy only when a probe runs, not to build the parser

    check_name("service", service)
    if instance:
        check_name("instance", instance)
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    try:
        bus = await Bus.open(cfg)
    except ConfigError as err:  # the router did not answer in time (the configuration was checked before)
        return str(err)
    try:
        left = max(0.0, deadline - loop.time())
        if instance:
            alive = await _wait_instance(bus, service, instance, left)
        else:
            alive = not await bus.wait_alive([service], timeout=left)
    finally:
        await bus.close()
    if alive:
        return None
    token = bus.keys.alive(service, instance) if instance else bus.keys.alive_of(service)
    where = ", ".join(cfg.connect) or "the endpoints of the configuration"
    return f"no liveliness token {token} within {timeout:g} s (via {where})"


def probe_settings(args: argparse.Namespace) -> BusConfig:
    """The bus settings of a ``semmap health`` command line: the layers, then :func:`probe_config`."""
    from services.runner import SERVICES, flag_of  # light: the settings modules, not the services

    given = {"connect": args.connect, "root": args.root, "cfg": args.cfg, "zenoh_config": args.zenoh_config}
    flags = {"bus": {k: flag_of(k) for k in given}}
    file = Path(args.config) if args.config else None
    layers = load_settings({"bus": BusConfig}, file=file, cli={"bus": given}, cli_flags=flags, other_sections=SERVICES)
    return probe_config(layers["bus"], args.timeout)


def _cmd_health(args: argparse.Namespace) -> int:
    from common.bus import zenoh_config

    cfg = probe_settings(args)
    zenoh_config(cfg)  # a bad setting is a configuration error (status 2), not an unhealthy service
    from common.runtime import instance_name

    instance = instance_name(args.instance) if args.instance else ""  # {host} as the service reads it
    what = f"{args.service}/{instance}" if instance else args.service
    why = asyncio.run(check(cfg, args.service, instance, args.timeout))
    if why is None:
        print(f"{what}: alive", flush=True)
        return 0
    print(f"semmap health: {what} is not alive: {why}", file=sys.stderr)
    return 1


def add_health_command(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from services.runner import SERVICES

    h = sub.add_parser(
        "health",
        help="exit 0 if a service's liveliness token is up, 1 if not (a healthcheck)",
        description="Wait for the liveliness token <root>/@alive/SERVICE/<instance> and exit 0 if it came, "
        "1 if not; the bus settings layer like `semmap run`'s, in client mode.",
    )
    h.add_argument("service", choices=sorted(SERVICES), help="the service to look for")
    h.add_argument("--instance", default="", help="this instance only, {host} as in `semmap run` (default: any)")
    h.add_argument("--timeout", type=float, default=5.0, help="seconds to wait, connecting included (default 5)")
    h.add_argument("--config", default=None, help="TOML settings file (its [bus]; the services' tables are skipped)")
    h.add_argument("--connect", action="append", default=None, metavar="EP", help="Zenoh endpoint to connect to")
    h.add_argument("--root", default=None, help="key root (default semmap)")
    h.add_argument("--cfg", action="append", default=None, metavar="KEY:VALUE", help="a Zenoh setting (JSON5 value)")
    h.add_argument("--zenoh-config", dest="zenoh_config", default=None, help="a Zenoh JSON5 configuration file")
    h.set_defaults(func=_cmd_health)
