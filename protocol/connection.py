"""A sans-I/O session endpoint, in the manner of h11: bytes in, messages out.

    conn = Connection(Role.GATEWAY)
    sock.send(conn.send(Hello(seq=1, version=1, timeout_ms=1000)))
    conn.receive_data(sock.recv(4096))
    event = conn.next_event()   # a Message, NEED_DATA or CLOSED

No sockets, no asyncio, no clocks: the same object serves the asyncio link, the
simulator and tests that wire two connections back to back.

Session rules (the table below enforces them on what *we* send; what the peer sends is
reported as events, and deciding how to answer a peer's breach is the endpoint's job):

- The gateway's first message is HELLO and it sends nothing else until the controller
  has answered with WELCOME (or ERR, which leaves the session unopened).
- A controller sends only ERR before it has received a HELLO.
- After BYE the gateway sends nothing more; the controller may still answer it (OK or
  ERR) and send CLOSING. After CLOSING the controller sends nothing more.
- A malformed line is reported once, as ProtocolError from next_event(); the line is
  consumed, and the next call carries on with the next line.
"""

from __future__ import annotations

from collections.abc import Iterator
from enum import Enum
from typing import Literal

from protocol import codec
from protocol import messages as m
from protocol.buffer import LineBuffer
from protocol.errors import ProtocolError
from protocol.messages import MAX_LINE, Message, Role


class SessionState(Enum):
    """Where a session stands, the same on both ends once each has seen the same lines."""

    IDLE = "idle"  # no HELLO yet: the gateway may send only HELLO
    HELLO_SENT = "hello_sent"  # HELLO sent/received, WELCOME not yet: nothing else may go
    OPEN = "open"  # WELCOME seen: every message is allowed
    CLOSING = "closing"  # BYE seen: only the controller's reply to it and CLOSING may follow
    CLOSED = "closed"  # CLOSING seen or end of stream: nothing more is sent


S = SessionState
# What each end may send in each state (None: every message of its role): the session
# rules above, as a table (h11's _state.py keeps its rules so). A message left out is
# refused, saying why (REFUSED).
ALLOWED: dict[tuple[Role, SessionState], tuple[type[Message], ...] | None] = {
    (Role.GATEWAY, S.IDLE): (m.Hello,),
    (Role.GATEWAY, S.HELLO_SENT): (),
    (Role.GATEWAY, S.OPEN): None,
    (Role.GATEWAY, S.CLOSING): (),
    (Role.GATEWAY, S.CLOSED): (),
    (Role.CONTROLLER, S.IDLE): (m.Err, m.Closing),
    (Role.CONTROLLER, S.HELLO_SENT): None,
    (Role.CONTROLLER, S.OPEN): None,
    (Role.CONTROLLER, S.CLOSING): (m.Ok, m.Err, m.Closing),
    (Role.CONTROLLER, S.CLOSED): (),
}
REFUSED = {
    S.IDLE: "before HELLO",
    S.HELLO_SENT: "before WELCOME",
    S.OPEN: "",  # (nothing is refused when open)
    S.CLOSING: "after BYE",
    S.CLOSED: "after the session closed",
}
# The state a message leads to, sent or received: (state, kind), or (None, kind) from any
# state; a message in neither leaves the state as it is.
TRANSITIONS: dict[tuple[SessionState | None, type[Message]], SessionState] = {
    (None, m.Hello): S.HELLO_SENT,
    (None, m.Welcome): S.OPEN,
    (S.HELLO_SENT, m.Err): S.IDLE,  # HELLO refused: the gateway may try again
    (None, m.Bye): S.CLOSING,
    (None, m.Closing): S.CLOSED,
}


class _Sentinel(Enum):
    NEED_DATA = "need_data"  # no complete line is buffered
    CLOSED = "closed"  # the peer ended the stream and every line has been read


NEED_DATA = _Sentinel.NEED_DATA
CLOSED = _Sentinel.CLOSED
Event = Message | _Sentinel


class LocalProtocolError(ProtocolError):
    """We tried to send something the session rules do not allow now."""


class Connection:
    def __init__(self, our_role: Role, max_line: int = MAX_LINE) -> None:
        self.our_role = our_role
        self.their_role = Role.CONTROLLER if our_role is Role.GATEWAY else Role.GATEWAY
        self.state = SessionState.IDLE
        self._buffer = LineBuffer(max_line)
        self._eof = False
        self.last_line = b""  # the raw bytes of the line behind the last event

    # -- receiving

    def receive_data(self, data: bytes) -> None:
        """Feed bytes from the peer; ``b""`` means the peer closed the stream."""
        if data:
            if self._eof:
                raise ProtocolError("data after end of stream")
            self._buffer.feed(data)
        else:
            self._eof = True

    def next_event(self) -> Event:
        line = self._buffer.next_line()
        if line is None:
            if self._eof:
                self.state = SessionState.CLOSED
                return CLOSED
            return NEED_DATA
        self.last_line = line
        msg = codec.decode(line, self.their_role)
        self._track(msg)
        return msg

    def events(self) -> Iterator[Message | ProtocolError | Literal[_Sentinel.CLOSED]]:
        """Every event buffered now, in order: each message, a ProtocolError for each line
        that broke the protocol (that line is consumed and reading goes on), and CLOSED
        last once the peer has ended the stream. Stops where more data is needed. The one
        read loop of both ends (the gateway's link and the simulated controller)."""
        while True:
            try:
                event = self.next_event()
            except ProtocolError as exc:
                yield exc
                continue
            if isinstance(event, Message):
                yield event
                continue
            if event is CLOSED:
                yield _Sentinel.CLOSED
            return  # CLOSED was the last event, or NEED_DATA

    # -- sending

    def send(self, msg: Message) -> bytes:
        if msg.SENDER is not self.our_role:
            raise LocalProtocolError(f"{msg.VERB} is not sent by the {self.our_role.value}")
        self._check_allowed(msg)
        data = codec.encode(msg)
        self._track(msg)
        return data

    def _check_allowed(self, msg: Message) -> None:
        allowed = ALLOWED[self.our_role, self.state]
        if allowed is not None and type(msg) not in allowed:
            raise LocalProtocolError(f"{msg.VERB} {REFUSED[self.state]}")

    def _track(self, msg: Message) -> None:
        """Advance the session state on a message sent or received."""
        kind = type(msg)
        nxt = TRANSITIONS.get((self.state, kind), TRANSITIONS.get((None, kind)))
        if nxt is not None:
            self.state = nxt
