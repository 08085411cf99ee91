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
        st = self.state
        if st is SessionState.CLOSED:
            raise LocalProtocolError(f"{msg.VERB} after the session closed")
        if st is SessionState.CLOSING:
            if self.our_role is Role.GATEWAY or not isinstance(msg, m.Ok | m.Err | m.Closing):
                raise LocalProtocolError(f"{msg.VERB} after BYE")
            return
        if self.our_role is Role.GATEWAY:
            if st is SessionState.IDLE and not isinstance(msg, m.Hello):
                raise LocalProtocolError(f"{msg.VERB} before HELLO")
            if st is SessionState.HELLO_SENT:
                raise LocalProtocolError(f"{msg.VERB} before WELCOME")
        elif st is SessionState.IDLE and not isinstance(msg, m.Err | m.Closing):
            raise LocalProtocolError(f"{msg.VERB} before HELLO")

    def _track(self, msg: Message) -> None:
        """Advance the session state on a message sent or received."""
        if isinstance(msg, m.Hello):
            self.state = SessionState.HELLO_SENT
        elif isinstance(msg, m.Welcome):
            self.state = SessionState.OPEN
        elif isinstance(msg, m.Err) and self.state is SessionState.HELLO_SENT:
            self.state = SessionState.IDLE  # HELLO refused: the gateway may try again
        elif isinstance(msg, m.Bye):
            self.state = SessionState.CLOSING
        elif isinstance(msg, m.Closing):
            self.state = SessionState.CLOSED
