"""Each field check on its own: the token or value that breaks exactly that check, the
reason it gives, and the edge just inside it that passes."""

from __future__ import annotations

import math

import pytest

from protocol.errors import ProtocolError
from protocol.fields import Int, Real, Text, Word, parse_token

INT = Int(-5, 7)
REAL = Real(-2.5, 3.0, 3)


# --- Int ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "token", ["+1", "1e3", "0x1", "1_0", "1.0", "", " 1", "1 ", "--1", "1234567890123"]
)
def test_int_parse_refuses_what_is_not_plain_decimal(token: str) -> None:
    with pytest.raises(ValueError, match="is not a plain decimal integer"):
        Int(-(10**13), 10**13).parse(token)


def test_int_parse_takes_twelve_digits_and_a_sign() -> None:
    wide = Int(-(10**13), 10**13)
    assert wide.parse("-123456789012") == -123456789012
    assert wide.parse("007") == 7


@pytest.mark.parametrize(("token", "value"), [("-5", -5), ("7", 7), ("0", 0)])
def test_int_parse_keeps_both_range_ends(token: str, value: int) -> None:
    assert INT.parse(token) == value


@pytest.mark.parametrize("token", ["-6", "8"])
def test_int_parse_refuses_one_past_either_end(token: str) -> None:
    with pytest.raises(ValueError, match=rf"^{token} is outside -5\.\.7$"):
        INT.parse(token)


@pytest.mark.parametrize("value", [True, False, 1.0, "1", None])
def test_int_check_refuses_what_is_not_an_int(value: object) -> None:
    with pytest.raises(ValueError, match="is not an integer"):
        INT.check(value)


@pytest.mark.parametrize("value", [-6, 8])
def test_int_check_refuses_out_of_range(value: int) -> None:
    with pytest.raises(ValueError, match=rf"^{value} is outside -5\.\.7$"):
        INT.check(value)


def test_int_check_passes_both_ends_and_render_is_plain() -> None:
    INT.check(-5)
    INT.check(7)
    assert INT.render(-5) == "-5"


# --- Real --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "token",
    ["+1", "1e3", "1E3", "nan", "inf", "-inf", "1.2.3", ".", "-", "", "1.0000000001", "1,5", " 1"],
)
def test_real_parse_refuses_what_is_not_plain_decimal(token: str) -> None:
    with pytest.raises(ValueError, match="is not a plain decimal number"):
        REAL.parse(token)


@pytest.mark.parametrize(
    ("token", "value"),
    [
        ("-2.5", -2.5),
        ("3", 3.0),
        (".5", 0.5),
        ("-.5", -0.5),
        ("0.123456789", 0.123456789),
        ("1.", 1.0),
    ],
)
def test_real_parse_takes_plain_decimals_up_to_both_ends(token: str, value: float) -> None:
    assert REAL.parse(token) == value


@pytest.mark.parametrize("token", ["-2.501", "3.001"])
def test_real_parse_refuses_just_past_either_end(token: str) -> None:
    with pytest.raises(ValueError, match=rf"^{token} is outside -2\.5\.\.3$"):
        REAL.parse(token)


@pytest.mark.parametrize(
    ("value", "text"),
    [
        (1.5, "1.5"),
        (2.0, "2"),
        (-0.0, "0"),
        (-0.0001, "0"),
        (0.0, "0"),
        (1.2346, "1.235"),
        (-2.5, "-2.5"),
        (0.001, "0.001"),
        (10.0, "10"),
        (100.25, "100.25"),
    ],
)
def test_real_render_trims_zeros_after_the_point_only(value: float, text: str) -> None:
    assert REAL.render(value) == text


def test_real_render_with_no_decimals_keeps_trailing_zeros_of_the_integer() -> None:
    assert Real(0, 1000, 0).render(150.0) == "150"
    assert Real(0, 1000, 0).render(100.4) == "100"


def test_real_on_grid_rounds_to_the_wire_and_has_no_negative_zero() -> None:
    assert REAL.on_grid(1.23449) == 1.234
    assert REAL.on_grid(1.2346) == 1.235
    zero = REAL.on_grid(-0.0001)
    assert zero == 0.0
    assert math.copysign(1.0, zero) == 1.0
    assert Real(0, 10, 1).on_grid(0.26) == 0.3


@pytest.mark.parametrize("value", [True, "1", None, [1.0]])
def test_real_check_refuses_what_is_not_a_number(value: object) -> None:
    with pytest.raises(ValueError, match="is not a number"):
        REAL.check(value)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_real_check_refuses_what_is_not_finite(value: float) -> None:
    # (inf would also fail the range check: the reason must be the first one met)
    with pytest.raises(ValueError, match="is not finite"):
        Real(-math.inf, math.inf, 3).check(value)


def test_real_check_compares_the_range_on_the_wire_resolution() -> None:
    REAL.check(3.0004)  # sent as 3: in range
    REAL.check(-2.5004)
    REAL.check(2)  # an int is a number
    for value in (3.0006, -2.5006):
        with pytest.raises(ValueError, match=r"is outside -2\.5\.\.3$"):
            REAL.check(value)


# --- Word --------------------------------------------------------------------------------

WORD = Word(max_len=6, choices=())


@pytest.mark.parametrize("value", ["1abc", ".a", "_a", "-a", "a b", "a+b", "", "a\n", "é"])
def test_word_refuses_what_does_not_start_with_a_letter_or_holds_other_characters(
    value: str,
) -> None:
    with pytest.raises(ValueError, match="is not a word"):
        WORD.check(value)


@pytest.mark.parametrize("value", [7, None, b"abc"])
def test_word_refuses_what_is_not_a_string(value: object) -> None:
    with pytest.raises(ValueError, match="is not a word"):
        WORD.check(value)


def test_word_takes_letters_digits_point_underscore_dash_up_to_its_length() -> None:
    WORD.check("a1._-Z")
    assert WORD.parse("Zz9") == "Zz9"
    assert WORD.render("ab") == "ab"
    with pytest.raises(ValueError, match="is longer than 6 characters"):
        WORD.check("abcdefg")


def test_word_with_choices_refuses_others_and_names_them() -> None:
    kind = Word(max_len=8, choices=("LOCKSTEP", "TIMED"))
    kind.check("TIMED")
    with pytest.raises(ValueError, match="is not one of LOCKSTEP, TIMED"):
        kind.check("timed")


# --- Text --------------------------------------------------------------------------------

TEXT = Text(max_len=10)


@pytest.mark.parametrize("value", [5, None, b"x"])
def test_text_refuses_what_is_not_a_string(value: object) -> None:
    with pytest.raises(ValueError, match="is not text"):
        TEXT.check(value)


def test_text_length_cap_is_inclusive() -> None:
    TEXT.check("a" * 10)
    with pytest.raises(ValueError, match=r"^text longer than 10 characters$"):
        TEXT.check("a" * 11)


@pytest.mark.parametrize("char", ["\n", "\r", "\t", "\x00", "\x1f", "\x7f", "é"])
def test_text_refuses_any_character_outside_printable_ascii(char: str) -> None:
    with pytest.raises(ValueError, match=r"^text holds a character outside printable ASCII$"):
        TEXT.check(f"a{char}b")


def test_text_takes_every_printable_character_and_inner_spaces() -> None:
    Text(max_len=200).check("".join(chr(c) for c in range(33, 127)))
    TEXT.check("a  b ~")
    TEXT.check("")
    TEXT.check("Xa b0X")  # only spaces count as padding


@pytest.mark.parametrize("value", [" a", "a ", " "])
def test_text_refuses_a_leading_or_trailing_space(value: str) -> None:
    with pytest.raises(ValueError, match=r"^text starts or ends with a space$"):
        TEXT.check(value)


def test_parse_token_names_the_field_and_keeps_the_line() -> None:
    with pytest.raises(ProtocolError) as info:
        parse_token(INT, "seq", "x1", b"DONE x1")
    assert info.value.reason == "field seq: 'x1' is not a plain decimal integer"
    assert info.value.line == "DONE x1"
    assert parse_token(INT, "seq", "7", b"") == 7
