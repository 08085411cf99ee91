"""The cellsync wire protocol between the cell PC and each robot controller.

Sans-I/O: this package never touches a socket or an event loop. See PROTOCOL.md.
"""

from protocol.codec import decode, encode
from protocol.connection import CLOSED, NEED_DATA, Connection, LocalProtocolError, SessionState
from protocol.errors import CellsyncError, ProtocolError
from protocol.messages import MAX_LINE, PROTOCOL_VERSION, ErrorCode, Role, StateFlag, Trigger

__all__ = [
    "CLOSED",
    "MAX_LINE",
    "NEED_DATA",
    "PROTOCOL_VERSION",
    "CellsyncError",
    "Connection",
    "ErrorCode",
    "LocalProtocolError",
    "ProtocolError",
    "Role",
    "SessionState",
    "StateFlag",
    "Trigger",
    "decode",
    "encode",
]
