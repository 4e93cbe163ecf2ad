"""common.documents: JSON and TOML text, with a ValueError for everything the parsers refuse."""

from __future__ import annotations

import json
import tomllib

import pytest

from common.documents import json_loads, toml_loads


def test_json_and_toml_read_as_the_standard_parsers_do() -> None:
    assert json_loads('{"a": [1, 2.5, null]}') == {"a": [1, 2.5, None]}
    assert json_loads(b'{"a": 1}') == {"a": 1}
    assert toml_loads("[bus]\nroot = 'x'\n") == {"bus": {"root": "x"}}


def test_every_document_they_refuse_is_a_value_error() -> None:
    """Nested past Python's recursion limit, json and tomllib raised a RecursionError, which is no
    ValueError: the readers that name their file for a ValueError let it through as a traceback."""
    with pytest.raises(json.JSONDecodeError):  # the parser's own error as it is
        json_loads("{not json")
    with pytest.raises(tomllib.TOMLDecodeError):
        toml_loads("[bus\n")
    with pytest.raises(ValueError, match="Exceeds the limit"):  # a number of over 4,300 digits
        json_loads("1" + "0" * 5000)
    with pytest.raises(ValueError, match="^nested too deep$"):
        json_loads("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ValueError, match="^values nested too deep$"):
        toml_loads("a = " + "[" * 100_000 + "]" * 100_000 + "\n")
