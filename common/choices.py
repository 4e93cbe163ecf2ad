"""Parsing a closed set of names (an :class:`enum.Enum` whose values are strings) at an edge.

A setting, a file or a caller names a member by its value (``"ellipsoid"``, ``"dji_srt"``); the
enum's ``parse`` turns that into the member through :func:`parse_member`, which names the field,
the choices and the bad value when it matches none, as an error of the caller's subpackage.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from typing import TypeVar

__all__ = ["parse_member"]

E = TypeVar("E", bound=enum.Enum)


def parse_member(cls: type[E], value: str | E, field: str, error: Callable[[str], Exception]) -> E:
    """The member of ``cls`` that is ``value`` or whose value ``value`` is (stripped, lower case).

    Otherwise raises ``error("<field> must be one of <values>, got <value!r>")``.
    """
    if isinstance(value, cls):
        return value
    try:
        return cls(str(value).strip().lower())
    except ValueError:
        allowed = ", ".join(m.value for m in cls)
        msg = f"{field} must be one of {allowed}, got {value!r}"
        raise error(msg) from None
