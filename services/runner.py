"""`semmap run <service>`: one sub-command per service, its flags made from its settings dataclass.

Every service takes the bus flags (``--config F``, ``--connect EP``, ``--listen EP``, ``--mode``,
``--root KEY``, ``--cfg KEY:VALUE``, ``--zenoh-config F``, ``--instance ID``), ``--stats-file F``
(its stats at exit, as JSON: what ``semmap process`` reports) and one flag per field of its own
settings (``overlay_port`` -> ``--overlay-port``; booleans as ``--x/--no-x``; lists repeat the flag).
Flags not given leave the lower layers (TOML file, ``SEMMAP_*``) in force. Settings modules are
light (no torch, no numba) so that building the parser is quick; the service itself is imported
only when it runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import logging
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.config import BusConfig, ConfigError, load_settings
from common.files import output_file_problem

__all__ = ["SERVICES", "ServiceSpec", "add_run_command", "flag_of", "router_bus", "settings_from_args"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ServiceSpec:
    """A service: its settings class (``module:Class``) and its factory (``module:function``,
    called with the settings, returning a runtime Service)."""

    name: str
    help: str
    settings: str
    factory: str

    def settings_class(self) -> type:
        return _load(self.settings)  # type: ignore[no-any-return]

    def make(self, settings: Any) -> Any:
        return _load(self.factory)(settings)


def _load(path: str) -> Any:
    module, _, attr = path.partition(":")
    return getattr(importlib.import_module(module), attr)


SERVICES: dict[str, ServiceSpec] = {
    s.name: s
    for s in (
        ServiceSpec(
            "analyzer",
            "Visual Semantics Analyzer: frames -> heatmaps",
            "services.analyzer.settings:AnalyzerSettings",
            "services.analyzer.service:make",
        ),
        ServiceSpec(
            "projector",
            "Semantic Region Projector: heatmaps + telemetry -> geo polygons",
            "services.projector.settings:ProjectorSettings",
            "services.projector.service:make",
        ),
        ServiceSpec(
            "mapper",
            "Semantic Map Manager: polygons -> fused map, KML/GeoJSON, queryable",
            "services.mapper.settings:MapperSettings",
            "services.mapper.service:make",
        ),
        ServiceSpec(
            "replay",
            "replay a flight bundle onto the bus (frames and telemetry)",
            "services.sources.settings:ReplaySettings",
            "services.sources.replay:make",
        ),
        ServiceSpec(
            "ingest",
            "live inputs onto the bus: JSON lines (UDP/TCP/HTTP), MAVLink, video (camera, file, URL)",
            "services.sources.settings:IngestSettings",
            "services.sources.ingest:make",
        ),
        ServiceSpec(
            "groundstation",
            "keep local KML/GeoJSON/preview of the map up to date",
            "services.groundstation.settings:GroundStationSettings",
            "services.groundstation.service:make",
        ),
        ServiceSpec(
            "router",
            "a Zenoh router (session in router mode) for multi-machine deployments",
            "services.router:RouterSettings",
            "services.router:make",
        ),
    )
}


def flag_of(name: str) -> str:
    """The command-line flag of a settings field (``overlay_port`` -> ``--overlay-port``)."""
    return "--" + name.replace("_", "-")


def _add_field(p: argparse.ArgumentParser, f: dataclasses.Field[Any], tp: Any) -> None:
    help_text = f.metadata.get("help", "")
    default = f.default if f.default is not dataclasses.MISSING else None
    origin = typing.get_origin(tp)
    if origin is tuple:  # a list is the flag repeated; its default as SEMMAP_* and the docs write it
        shown = "repeat the flag for each" + (f"; default {','.join(str(v) for v in default)}" if default else "")
        help_text = f"{help_text} ({shown})" if help_text else shown
    elif default not in (None, ""):
        help_text = f"{help_text} (default {default})" if help_text else f"default {default}"
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if tp is bool:
        p.add_argument(
            flag_of(f.name), dest=f.name, action=argparse.BooleanOptionalAction, default=None, help=help_text
        )
    elif origin is tuple:
        p.add_argument(flag_of(f.name), dest=f.name, action="append", default=None, metavar="VALUE", help=help_text)
    elif tp in (int, float) or (args and args[0] in (int, float)):
        conv = tp if tp in (int, float) else args[0]
        p.add_argument(flag_of(f.name), dest=f.name, type=conv, default=None, help=help_text)
    else:
        choices = f.metadata.get("choices")
        p.add_argument(flag_of(f.name), dest=f.name, default=None, choices=choices, help=help_text)


def add_bus_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("bus")
    g.add_argument("--config", default=None,
                   help="TOML settings file: [bus] and [<service>] tables; the other services' tables are skipped, "
                        "so every service can share one file")  # fmt: skip
    g.add_argument("--connect", action="append", default=None, metavar="EP", help="Zenoh endpoint to connect to")
    g.add_argument("--listen", action="append", default=None, metavar="EP", help="Zenoh endpoint to listen on")
    g.add_argument(
        "--mode",
        choices=["peer", "client", "router"],
        default=None,
        help="Zenoh session mode (default: the Zenoh file's, else peer; router for `run router`)",
    )
    g.add_argument("--root", default=None, help="key root (default semmap)")
    g.add_argument("--cfg", action="append", default=None, metavar="KEY:VALUE", help="a Zenoh setting (JSON5 value)")
    g.add_argument("--zenoh-config", dest="zenoh_config", default=None, help="a Zenoh JSON5 configuration file")
    g.add_argument("--instance", default=None, help="instance id, {host}: the host name (default <host>-<pid>)")
    g.add_argument("--multicast", action=argparse.BooleanOptionalAction, default=None, help="multicast scouting")


_BUS_FLAGS = ("connect", "listen", "mode", "root", "cfg", "zenoh_config", "instance", "multicast")


def settings_from_args(spec: ServiceSpec, args: argparse.Namespace) -> tuple[BusConfig, Any]:
    cls = spec.settings_class()
    own = {f.name: getattr(args, f.name, None) for f in dataclasses.fields(cls)}
    bus = {k: getattr(args, k, None) for k in _BUS_FLAGS}
    layers = load_settings(
        {"bus": BusConfig, spec.name: cls},
        file=Path(args.config) if args.config else None,
        cli={"bus": bus, spec.name: own},
        cli_flags={"bus": {k: flag_of(k) for k in bus}, spec.name: {k: flag_of(k) for k in own}},
        other_sections=SERVICES,  # one file for every service of a host: each reads its own table
    )
    return layers["bus"], layers[spec.name]


def router_bus(bus: BusConfig) -> BusConfig:
    """The bus of ``semmap run router`` without ``--mode``: router mode, listening where ``--listen``
    says, else where its Zenoh file says (a TLS-only router keeps its TLS listener), else on
    ``tcp/0.0.0.0:7447``."""
    default = () if bus.zenoh_config else ("tcp/0.0.0.0:7447",)
    return dataclasses.replace(bus, mode="router", listen=bus.listen or default)


def _cmd_run(args: argparse.Namespace) -> int:
    from common.runtime import run_service

    spec = SERVICES[args.service]
    if args.stats_file and (why := output_file_problem(args.stats_file)):  # said now, not at the exit
        msg = f"--stats-file {args.stats_file!r}: {why}"
        raise ConfigError(msg)
    bus, settings = settings_from_args(spec, args)
    if spec.name == "router" and args.mode is None:
        bus = router_bus(bus)
    log.info("%s settings: %s", spec.name, settings)
    return run_service(spec.make(settings), bus, args.stats_file)


def add_run_command(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    r = sub.add_parser("run", help="run one service")
    rs = r.add_subparsers(dest="service", required=True)
    for spec in SERVICES.values():
        p = rs.add_parser(spec.name, help=spec.help)
        add_bus_arguments(p)
        p.add_argument("--stats-file", default=None, metavar="F",
                       help="at exit, write the service's stats (what @stats answers, after the drain) "
                            "to F as JSON")  # fmt: skip
        cls = spec.settings_class()
        hints = typing.get_type_hints(cls)
        g = p.add_argument_group(spec.name)
        for f in dataclasses.fields(cls):
            _add_field(g, f, hints[f.name])  # type: ignore[arg-type]
        p.set_defaults(func=_cmd_run)
