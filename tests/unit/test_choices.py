"""common.choices.parse_member: a string-valued enum member from its value, or the caller's error."""

from __future__ import annotations

import enum

import pytest

from common.choices import parse_member


class Colour(enum.Enum):
    RED = "red"
    DARK_BLUE = "dark_blue"


class PaintError(ValueError):
    pass


def test_member_and_value_give_the_member() -> None:
    assert parse_member(Colour, Colour.RED, "colour", PaintError) is Colour.RED
    assert parse_member(Colour, "dark_blue", "colour", PaintError) is Colour.DARK_BLUE


def test_value_is_stripped_and_lower_cased() -> None:
    assert parse_member(Colour, "  Dark_Blue\n", "colour", PaintError) is Colour.DARK_BLUE


def test_unknown_value_names_field_choices_and_value_in_the_callers_error() -> None:
    with pytest.raises(PaintError) as info:
        parse_member(Colour, "green", "colour", PaintError)
    assert str(info.value) == "colour must be one of red, dark_blue, got 'green'"
    assert info.value.__cause__ is None and info.value.__suppress_context__
