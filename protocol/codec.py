"""Messages to lines and lines to messages: the only place that knows the line syntax.

A line is ``VERB field field ...``: ASCII, fields separated by one or more spaces (V+
``$ENCODE`` pads numbers with spaces), leading and trailing spaces ignored. The last field
of ERR, FAULT and CLOSING is free text to the end of the line.
"""

from __future__ import annotations

import dataclasses
import typing
from enum import Enum
from typing import Any

from protocol import messages as m
from protocol.errors import ProtocolError
from protocol.fields import FieldKind, Text, parse_token
from protocol.messages import MAX_LINE, Message, Role


@dataclasses.dataclass(frozen=True)
class _Spec:
    cls: type[Message]
    names: tuple[str, ...]
    kinds: tuple[FieldKind, ...]
    enums: tuple[type[Enum] | None, ...]  # the Enum a word field decodes to, if any
    has_text: bool


def _spec(cls: type[Message]) -> _Spec:
    hints = typing.get_type_hints(cls)
    fields = dataclasses.fields(cls)  # type: ignore[arg-type]
    kinds = tuple(f.metadata["kind"] for f in fields)
    for kind in kinds[:-1]:
        if isinstance(kind, Text):
            raise TypeError(f"{cls.__name__}: only the last field may be free text")
    enums = tuple(
        hints[f.name]
        if isinstance(hints[f.name], type) and issubclass(hints[f.name], Enum)
        else None
        for f in fields
    )
    return _Spec(
        cls=cls,
        names=tuple(f.name for f in fields),
        kinds=kinds,
        enums=enums,
        has_text=bool(kinds) and isinstance(kinds[-1], Text),
    )


_BY_SENDER: dict[Role, dict[str, _Spec]] = {role: {} for role in Role}
_BY_CLASS: dict[type[Message], _Spec] = {}
for _cls in m.ALL_MESSAGES:
    _s = _spec(_cls)
    _BY_SENDER[_cls.SENDER][_cls.VERB] = _s
    _BY_CLASS[_cls] = _s


def encode(msg: Message) -> bytes:
    """One message as one line, LF-terminated. Raises ProtocolError if it would not fit."""
    spec = _BY_CLASS[type(msg)]
    parts = [msg.VERB]
    for name, kind in zip(spec.names, spec.kinds, strict=True):
        value = getattr(msg, name)
        if isinstance(value, Enum):
            value = value.value
        text = kind.render(value)
        if text:
            parts.append(text)
    line = " ".join(parts)
    if len(line) > MAX_LINE:
        raise ProtocolError(f"{msg.VERB} would be {len(line)} bytes, over {MAX_LINE}", line)
    return line.encode("ascii") + b"\n"


def decode(line: bytes, sender: Role) -> Message:
    """Parse one line (without its terminator) sent by ``sender``."""
    if len(line) > MAX_LINE:
        raise ProtocolError(f"line longer than {MAX_LINE} bytes", line[:64])
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError:
        raise ProtocolError("line is not ASCII", line) from None
    if any(not 32 <= ord(c) <= 126 for c in text):
        raise ProtocolError("line holds a control character", line)
    stripped = text.strip(" ")
    if not stripped:
        raise ProtocolError("empty line", line)
    verb, _, rest = stripped.partition(" ")
    spec = _BY_SENDER[sender].get(verb)
    if spec is None:
        raise ProtocolError(f"unknown verb {verb!r} from the {sender.value}", line)
    n = len(spec.names)
    if spec.has_text:
        tokens = rest.split(None, n - 1)  # the last token keeps its inner spaces
        if len(tokens) == n - 1:
            tokens.append("")  # empty free text
    else:
        tokens = rest.split()
    if len(tokens) != n:
        raise ProtocolError(f"{verb} takes {n} fields, got {len(tokens)}", line)
    values: dict[str, Any] = {}
    for name, kind, enum, token in zip(spec.names, spec.kinds, spec.enums, tokens, strict=True):
        value = parse_token(kind, name, token.strip(" "), line)
        values[name] = enum(value) if enum is not None else value
    try:
        return spec.cls(**values)
    except ProtocolError as exc:
        raise ProtocolError(exc.reason, line) from None


def field_kinds(cls: type[Message]) -> dict[str, FieldKind]:
    """The wire kind of each field of a message class (for generators and docs)."""
    spec = _BY_CLASS[cls]
    return dict(zip(spec.names, spec.kinds, strict=True))
