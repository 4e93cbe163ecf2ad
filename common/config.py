"""Settings in layers: defaults < TOML file < ``SEMMAP_*`` environment < command line.

Settings are frozen dataclasses, one per section: ``bus`` (:class:`BusConfig`, every service) and
one per service (declared by the service). A TOML file holds tables named after the sections::

    [bus]
    connect = ["tcp/192.168.1.10:7447"]
    [projector]
    clock_offset_s = 0.12

The environment names ``SEMMAP_<SECTION>_<FIELD>`` (``SEMMAP_PROJECTOR_CLOCK_OFFSET_S=0.12``);
bus fields may drop the section (``SEMMAP_CONNECT``, ``SEMMAP_ROOT``, ``SEMMAP_MODE``). Lists are
comma-separated there. The command line passes only the flags a user gave. Every value is checked
against its field's type (numbers finite, integers whole); an unknown field or a bad value is a
:class:`ConfigError` naming both and where the value came from: the environment variable
(``SEMMAP_PROJECTOR_CLOCK_OFFSET_S``), the file and its ``[section] key``, or the command-line flag.
A check of the settings class itself (``__post_init__``, :func:`check_bounds`) names its fields as
``<section>.<field>``; the origin of each field its message names is added the same way.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import tomllib
import types
import typing
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from .documents import toml_loads
from .keys import KeyExprError, Keys

__all__ = ["DEFAULT_ENDPOINT", "BusConfig", "ConfigError", "build", "check_bounds", "load_settings"]

#: Where peers meet on one machine without a router: the first service binds it, the others connect.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
MODES = ("peer", "client", "router")
T = TypeVar("T")


class ConfigError(ValueError):
    """A setting that is unknown or has a bad value (names the section, the field and the value)."""


@dataclass(frozen=True, kw_only=True)
class BusConfig:
    """How a service joins the Zenoh network.

    ``mode``: empty (default) means the Zenoh file's mode, or ``peer`` without a file; ``peer`` (on
    one machine, peers meet at :data:`DEFAULT_ENDPOINT`: each listens there if it is free and on a
    free port otherwise, and connects there), ``client``
    (towards routers, for multi-machine deployments) or ``router``. ``connect`` / ``listen``:
    Zenoh endpoints (empty = the defaults above). ``zenoh_config``: a Zenoh JSON5 file applied
    first; ``cfg``: ``KEY:VALUE`` insertions applied last (``Config.insert_json5``), e.g.
    ``transport/link/tx/queue/size/data:4``. Multicast scouting stays off unless ``multicast``.
    """

    root: str = "semmap"
    mode: str = ""
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    zenoh_config: str = ""
    cfg: tuple[str, ...] = ()
    multicast: bool = False
    instance: str = ""

    def __post_init__(self) -> None:
        if self.mode and self.mode not in MODES:
            msg = f"bus.mode must be one of {', '.join(MODES)}, got {self.mode!r}"
            raise ConfigError(msg)
        try:
            Keys(self.root)
        except KeyExprError as err:
            raise ConfigError(f"bus.root: {err}") from None
        for item in self.cfg:
            if ":" not in item:
                msg = f"bus.cfg entries must be KEY:VALUE, got {item!r}"
                raise ConfigError(msg)


def check_bounds(
    section: str,
    settings: object,
    *,
    at_least: Mapping[str, float] | None = None,
    above: Mapping[str, float] | None = None,
) -> None:
    """:class:`ConfigError` naming the first field of ``settings`` below its bound: ``at_least``
    (``field >= bound``: counts, sizes, tolerances that may be 0) or ``above`` (``field > bound``)."""
    for name, low in (at_least or {}).items():
        v = getattr(settings, name)
        if not v >= low:
            raise ConfigError(f"{section}.{name} must be >= {low:g}, got {v!r}")
    for name, low in (above or {}).items():
        v = getattr(settings, name)
        if not v > low:
            raise ConfigError(f"{section}.{name} must be > {low:g}, got {v!r}")


def _coerce(where: str, tp: Any, value: Any) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        empty = value is None or (isinstance(value, str) and value.strip().lower() in ("", "none", "null"))
        if empty and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(where, inner[0], value)
    if origin is tuple:
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, list | tuple):
            msg = f"{where} must be a list, got {value!r}"
            raise ConfigError(msg)
        return tuple(_coerce(where, args[0], v) for v in value)
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.strip().lower() in ("1", "true", "yes", "on", "0", "false", "no", "off"):
            return value.strip().lower() in ("1", "true", "yes", "on")
        msg = f"{where} must be true or false, got {value!r}"
        raise ConfigError(msg)
    if tp is int:
        return _integer(where, value)
    if tp is float:
        return _finite(where, value)
    if tp is str:
        if not isinstance(value, str | int | float) or isinstance(value, bool):
            msg = f"{where} must be a string, got {value!r}"
            raise ConfigError(msg)
        return str(value)
    if tp is Path:
        return Path(str(value))
    msg = f"{where}: unsupported setting type {tp!r}"
    raise ConfigError(msg)


def _integer(where: str, value: Any) -> int:
    """``value`` as a whole number: a float must be one exactly (TOML's ``3.7`` is not ``3``)."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(value, int | str) and not isinstance(value, bool):
        try:
            return int(value)
        except ValueError:
            pass
    msg = f"{where} must be an integer, got {value!r}"
    raise ConfigError(msg)


def _finite(where: str, value: Any) -> float:
    """``value`` as a finite float: NaN passes every ``x < 0`` range check, so none is let in."""
    if isinstance(value, int | float | str) and not isinstance(value, bool):
        try:
            number = float(value)
        except OverflowError:  # an integer past a double's range
            msg = f"{where} must be a finite number, got an integer of {len(str(value).lstrip('-'))} digits"
            raise ConfigError(msg) from None
        except ValueError:
            pass
        else:
            if math.isfinite(number):
                return number
            msg = f"{where} must be a finite number, got {value!r}"
            raise ConfigError(msg)
    msg = f"{where} must be a number, got {value!r}"
    raise ConfigError(msg)


def _with_origins(text: str, section: str, origins: Mapping[str, str]) -> str:
    """``text``, an error of ``section``'s settings, with where each ``<section>.<field>`` it names
    before its ``got ...`` came from (fields left at their defaults have no origin)."""
    named = text.split(" got ", 1)[0]
    fields_ = dict.fromkeys(m.group(1) for m in re.finditer(rf"\b{re.escape(section)}\.(\w+)", named))
    known = [(name, origins[name]) for name in fields_ if name in origins]
    if not known:
        return text
    if len(fields_) == 1:
        return f"{text} (from {known[0][1]})"
    return f"{text} ({'; '.join(f'{section}.{name} from {origin}' for name, origin in known)})"


def build(cls: type[T], section: str, values: Mapping[str, Any], origins: Mapping[str, str] | None = None) -> T:
    """An instance of the settings dataclass ``cls`` from ``values`` (the rest are defaults).
    ``origins`` says where each value came from (``the environment variable SEMMAP_X``, ...): a
    :class:`ConfigError` about a value names it."""
    origins = origins or {}
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    kwargs = {}
    for key, value in values.items():
        origin = origins.get(key)
        if key not in names:
            came = f"from {origin}; " if origin else ""
            msg = f"unknown setting {section}.{key} ({came}known: {', '.join(sorted(names))})"
            raise ConfigError(msg)
        try:
            kwargs[key] = _coerce(f"{section}.{key}", hints[key], value)
        except ConfigError as err:
            if origin is None:
                raise
            msg = f"{err} (from {origin})"
            raise ConfigError(msg) from err
    try:
        return cls(**kwargs)
    except ConfigError as err:
        msg = _with_origins(str(err), section, origins)
        if msg == str(err):
            raise
        raise ConfigError(msg) from err
    except (TypeError, ValueError) as err:
        msg = f"{section}: {err}"
        raise ConfigError(msg) from err


def _env_layer(sections: Mapping[str, type], env: Mapping[str, str]) -> dict[str, dict[str, tuple[str, str]]]:
    """``{section: {field: (variable, value)}}`` of the ``SEMMAP_*`` variables of ``sections``: a
    ``SEMMAP_<SECTION>_<FIELD>`` of a section loaded (any field: an unknown one is refused by name
    later) and a ``SEMMAP_<FIELD>`` of a bus field. Any other variable (``SEMMAP_CACHE_DIR``, another
    service's section) is not a setting of these sections and is left alone. Two names of one bus
    field (``SEMMAP_CONNECT``, ``SEMMAP_BUS_CONNECT``) with different values are refused: which one
    won would depend on the order of the environment."""
    out: dict[str, dict[str, tuple[str, str]]] = {s: {} for s in sections}
    for key, value in env.items():
        if not key.startswith("SEMMAP_"):
            continue
        rest = key[len("SEMMAP_") :].lower()
        head, _, tail = rest.partition("_")
        if head in sections and tail:
            field, named = tail, key
        elif "bus" in sections and rest in {f.name for f in dataclasses.fields(BusConfig)}:
            head, field, named = "bus", rest, key
        else:
            continue
        other = out[head].get(field)
        if other is not None and other[1] != value:  # SEMMAP_CONNECT and SEMMAP_BUS_CONNECT disagree
            first, second = sorted((other[0], named))
            msg = (f"the environment variables {first} and {second} both set {head}.{field}, to "
                   f"{env[first]!r} and {env[second]!r}: set one")  # fmt: skip
            raise ConfigError(msg)
        out[head][field] = (named, value)
    return out


def load_settings(
    sections: Mapping[str, type],
    *,
    file: str | Path | None = None,
    env: Mapping[str, str] | None = None,
    cli: Mapping[str, Mapping[str, Any]] | None = None,
    cli_flags: Mapping[str, Mapping[str, str]] | None = None,
    other_sections: Collection[str] = (),
) -> dict[str, Any]:
    """Each section's settings, built from the layers (later layers win, field by field).

    ``cli_flags`` names the flag of a ``cli`` value (``{"projector": {"wait_s": "--wait-s"}}``) for
    the errors (else they say "the command line"). A file's table of one of ``other_sections`` (the
    services', for a command that reads only the bus from a service's file) is skipped unread; a
    table of no section at all is still an error."""
    merged: dict[str, dict[str, Any]] = {s: {} for s in sections}
    origins: dict[str, dict[str, str]] = {s: {} for s in sections}
    if file:
        path = Path(file)
        try:
            doc = toml_loads(path.read_text())
        except tomllib.TOMLDecodeError as err:
            msg = f"configuration file {path}: {err}"
            raise ConfigError(msg) from err
        except (OSError, ValueError) as err:  # ValueError: UTF-8's, toml_loads' (too many digits, too deep)
            msg = f"could not read the configuration file {path}: {err}"
            raise ConfigError(msg) from err
        for name, table in doc.items():
            if name not in sections and name in other_sections:
                continue
            if name not in sections:
                known = ", ".join([*sections, *(s for s in other_sections if s not in sections)])
                msg = f"configuration file {path}: unknown section [{name}] (known: {known})"
                raise ConfigError(msg)
            if not isinstance(table, dict):
                msg = f"configuration file {path}: {name} must be a table"
                raise ConfigError(msg)
            merged[name].update(table)
            origins[name].update({key: f"{path} [{name}] {key}" for key in table})
    for name, env_values in _env_layer(sections, os.environ if env is None else env).items():
        merged[name].update({key: value for key, (_, value) in env_values.items()})
        origins[name].update({key: f"the environment variable {var}" for key, (var, _) in env_values.items()})
    for name, cli_values in (cli or {}).items():
        given = {k: v for k, v in cli_values.items() if v is not None}
        merged.setdefault(name, {}).update(given)
        flags = (cli_flags or {}).get(name, {})
        origins.setdefault(name, {}).update(
            {k: f"the command-line flag {flags[k]}" if k in flags else "the command line" for k in given}
        )
    return {name: build(cls, name, merged[name], origins[name]) for name, cls in sections.items()}
