"""Each check of the codec on its own: the line or message that fails exactly that check,
the reason it gives and the bytes it keeps, and the edge just inside it."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from protocol import codec
from protocol import messages as m
from protocol.errors import ProtocolError
from protocol.fields import Int, Text, Word
from protocol.messages import MAX_LINE, ArmConfig, JogFrame, Role, Trigger

GW, CTL = Role.GATEWAY, Role.CONTROLLER


def refused(line: bytes, sender: Role = CTL) -> ProtocolError:
    with pytest.raises(ProtocolError) as info:
        codec.decode(line, sender)
    return info.value


# --- the line ----------------------------------------------------------------------------


def test_a_line_of_exactly_the_cap_is_read() -> None:
    line = b"OK 7".ljust(MAX_LINE)  # V+ $ENCODE pads with spaces
    assert codec.decode(line, CTL) == m.Ok(seq=7)


def test_a_line_one_byte_over_the_cap_is_refused_and_only_its_start_kept() -> None:
    line = b"OK 7".ljust(MAX_LINE + 1)
    err = refused(line)
    assert err.reason == f"line longer than {MAX_LINE} bytes"
    assert err.line == line[:64].decode()


def test_a_line_that_is_not_ascii_is_refused_as_such() -> None:
    err = refused(b"PONG 1 \xe9")
    assert err.reason == "line is not ASCII"
    assert err.line is not None


@pytest.mark.parametrize("char", [b"\x7f", b"\t", b"\x00", b"\r", b"\x1b"])
def test_a_line_with_a_control_character_is_refused_as_such(char: bytes) -> None:
    err = refused(b"PONG 1 " + char + b"5")
    assert err.reason == "line holds a control character"


@pytest.mark.parametrize("line", [b"", b" ", b"    "])
def test_an_empty_line_is_refused_as_such(line: bytes) -> None:
    assert refused(line).reason == "empty line"


def test_spaces_around_and_between_fields_are_padding() -> None:
    msg = codec.decode(b"  OK   7  ", CTL)
    assert msg == m.Ok(seq=7)


def test_an_unknown_verb_names_the_verb_and_the_sender() -> None:
    assert refused(b"HELLO 1 1 500").reason == "unknown verb 'HELLO' from the controller"
    assert refused(b"OK 1", GW).reason == "unknown verb 'OK' from the gateway"


@pytest.mark.parametrize(
    ("line", "reason"),
    [
        (b"OK", "OK takes 1 fields, got 0"),
        (b"OK 1 2", "OK takes 1 fields, got 2"),
        (b"ERR 1", "ERR takes 3 fields, got 1"),
    ],
)
def test_a_wrong_field_count_is_refused_with_both_counts(line: bytes, reason: str) -> None:
    assert refused(line).reason == reason


def test_free_text_keeps_its_inner_spaces_and_may_be_empty() -> None:
    msg = codec.decode(b"ERR 3 10 two  words  here ", CTL)
    assert isinstance(msg, m.Err) and msg.text == "two  words  here"
    empty = codec.decode(b"ERR 3 10", CTL)
    assert isinstance(empty, m.Err) and empty.text == ""
    closing = codec.decode(b"CLOSING 4 going down", CTL)
    assert isinstance(closing, m.Closing) and closing.text == "going down"


def test_a_bad_field_names_itself_and_keeps_the_whole_line() -> None:
    err = refused(b"OK x7")
    assert err.reason == "field seq: 'x7' is not a plain decimal integer"
    assert err.line == "OK x7"


def test_a_check_between_fields_keeps_the_line() -> None:
    # DONE whose end is before its start: fields fine, the message's own check fails
    line = b"DONE 5 2 9.5 9.0 0 0 0 0"
    err = refused(line)
    assert err.reason == "DONE segment 2: ended before it started"
    assert err.line == line.decode()


# --- enums -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "msg",
    [
        m.Arm(seq=1, run=2, trigger=Trigger.NET, tolerance=0.1, block=1),
        m.RunOpen(seq=1, run=2, count=3, config=ArmConfig.RIGHTY),
        m.JogVelocity(seq=1, frame=JogFrame.WORLD, v1=1.0, v2=0.0, v3=0.0, v4=0.0, ttl_ms=500),
    ],
    ids=lambda msg: msg.VERB,
)
def test_enum_fields_go_out_as_their_value_and_come_back_as_the_enum(msg: m.Message) -> None:
    line = codec.encode(msg)
    enums = [v for v in vars_of(msg).values() if isinstance(v, Trigger | ArmConfig | JogFrame)]
    assert enums and all(e.value.encode() in line.split() for e in enums)
    back = codec.decode(line[:-1], msg.SENDER)
    assert back == msg
    for name, value in vars_of(msg).items():
        assert type(getattr(back, name)) is type(value)


def vars_of(msg: m.Message) -> dict[str, object]:
    return {name: getattr(msg, name) for name in codec.field_kinds(type(msg))}


# --- encoding ----------------------------------------------------------------------------


def test_encode_refuses_a_line_over_the_cap_and_names_the_verb(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Every message fits MAX_LINE at its widest (test_codec), so this guard is reached
    only if a field's range is ever widened: shown with a smaller cap."""
    monkeypatch.setattr(codec, "MAX_LINE", 9)
    assert codec.encode(m.Ping(seq=1234)) == b"PING 1234\n"  # 9 bytes: fits
    with pytest.raises(ProtocolError) as info:
        codec.encode(m.Ping(seq=12345))
    assert info.value.reason == "PING would be 10 bytes, over 9"
    assert info.value.line == "PING 12345"


# --- the message table -------------------------------------------------------------------


def test_the_table_knows_each_message_fields_kinds_enums_and_free_text() -> None:
    arm = codec._spec(m.Arm)
    assert arm.cls is m.Arm
    assert arm.names == ("seq", "run", "trigger", "tolerance", "block")
    assert arm.enums == (None, None, Trigger, None, None)
    assert not arm.has_text
    assert isinstance(arm.kinds[2], Word)
    err = codec._spec(m.Err)
    assert err.has_text and isinstance(err.kinds[-1], Text) and err.enums == (None,) * 3
    assert codec._spec(m.JogVelocity).enums[1] is JogFrame
    assert codec.field_kinds(m.Ping) == {"seq": codec._spec(m.Ping).kinds[0]}


@dataclass(frozen=True, slots=True)
class _TextFirst(m.Message):
    VERB = "TEXTFIRST"
    SENDER = Role.CONTROLLER
    note: str = m._f(Text(20))
    seq: int = m._f(Int(0, 9))


@dataclass(frozen=True, slots=True)
class _TextLast(m.Message):
    VERB = "TEXTLAST"
    SENDER = Role.CONTROLLER
    seq: int = m._f(Int(0, 9))
    a: int = m._f(Int(0, 9))
    note: str = m._f(Text(20))


@dataclass(frozen=True, slots=True)
class _TextMiddle(m.Message):
    VERB = "TEXTMIDDLE"
    SENDER = Role.CONTROLLER
    seq: int = m._f(Int(0, 9))
    note: str = m._f(Text(20))
    a: int = m._f(Int(0, 9))


def test_free_text_anywhere_but_last_is_a_definition_error() -> None:
    with pytest.raises(TypeError, match=r"^_TextFirst: only the last field may be free text$"):
        codec._spec(_TextFirst)
    with pytest.raises(TypeError, match=r"^_TextMiddle: only the last field may be free text$"):
        codec._spec(_TextMiddle)
    spec = codec._spec(_TextLast)
    assert spec.has_text and spec.names == ("seq", "a", "note")


# --- free text ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "line",
    [
        b"ERR 5 10 line too long",
        b"ERR 5 10   line too long",
        b"ERR 5 10 line too long   ",
        b"  ERR  5  10   line too long  ",
    ],
    ids=["plain", "padded-before", "padded-after", "padded-everywhere"],
)
def test_free_text_padded_with_spaces_is_read_without_them(line: bytes) -> None:
    """Extra spaces before or after free text (V+ pads what it writes) are not part of it;
    the spaces inside it are."""
    assert codec.decode(line, CTL) == m.Err(seq=5, code=10, text="line too long")
    spaced = codec.decode(b"ERR 5 10 two  spaces  inside ", CTL)
    assert isinstance(spaced, m.Err) and spaced.text == "two  spaces  inside"


def test_an_err_with_empty_text_is_exactly_its_verb_seq_and_code() -> None:
    """No trailing space for the empty text: the line is the fields and LF, nothing else,
    and it reads back as the same message."""
    msg = m.Err(seq=3, code=10, text="")
    assert codec.encode(msg) == b"ERR 3 10\n"
    assert codec.decode(b"ERR 3 10", CTL) == msg
    assert codec.decode(b"ERR 3 10   ", CTL) == msg
