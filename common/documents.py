"""JSON and TOML text parsed with one error for everything the parser refuses.

Python's ``json.loads`` and ``tomllib.loads`` raise a ``ValueError`` for most bad text: a
``JSONDecodeError`` / ``TOMLDecodeError``, a ``UnicodeDecodeError`` of bytes, and the plain
``ValueError`` of a number of over 4,300 digits (Python's int limit). Arrays or objects nested
past Python's recursion limit (5,000 deep) raise a ``RecursionError``, which is no ``ValueError``:
:func:`json_loads` and :func:`toml_loads` raise it as a ``ValueError`` too, so a reader that names
its file for a ``ValueError`` names it for every document it cannot read.
"""

from __future__ import annotations

import json
import tomllib
from typing import Any

__all__ = ["json_loads", "toml_loads"]


def json_loads(text: str | bytes) -> Any:
    """``json.loads(text)``; ``ValueError`` for any text it refuses (``JSONDecodeError`` as it is)."""
    try:
        return json.loads(text)
    except RecursionError:
        msg = "nested too deep"
        raise ValueError(msg) from None


def toml_loads(text: str) -> dict[str, Any]:
    """``tomllib.loads(text)``; ``ValueError`` for any text it refuses (``TOMLDecodeError`` as it is)."""
    try:
        return tomllib.loads(text)
    except RecursionError:
        msg = "values nested too deep"
        raise ValueError(msg) from None
