"""A capped line buffer: bytes in, complete lines out.

Like h11's receive buffer, it remembers how far it has already searched for a line end,
so a flood of bytes without LF costs O(n) in total, not O(n^2). A line longer than the cap
is an error; the buffer then discards input up to the next LF so that the stream
resynchronises on the next line (the protocol is line-oriented, so one bad line never
poisons the session).
"""

from __future__ import annotations

from protocol.errors import ProtocolError

LF = 0x0A


class LineBuffer:
    """Accumulates received bytes and yields lines without their terminator.

    A trailing CR before the LF is removed (CR LF is accepted). ``max_line`` counts the
    bytes of the line without its terminator.
    """

    def __init__(self, max_line: int) -> None:
        if max_line < 1:
            raise ValueError("max_line must be at least 1")
        self._max = max_line
        self._data = bytearray()
        self._searched = 0  # bytes of _data already known to hold no LF
        self._discarding = False  # inside an over-long line: drop until the next LF

    def feed(self, data: bytes) -> None:
        self._data += data

    def __len__(self) -> int:
        return len(self._data)

    def next_line(self) -> bytes | None:
        """Return the next complete line, None when more data is needed.

        Raises ProtocolError once for each over-long line (then skips the rest of it).
        """
        while True:
            idx = self._data.find(LF, self._searched)
            if idx < 0:
                self._searched = len(self._data)
                if self._discarding:
                    self._data.clear()
                    self._searched = 0
                    return None
                if len(self._data) > self._max + 1:  # +1: a CR may still precede the LF
                    head = bytes(self._data[:64])
                    self._data.clear()
                    self._searched = 0
                    self._discarding = True
                    raise ProtocolError(f"line longer than {self._max} bytes", head + b"...")
                return None
            line = bytes(self._data[:idx])
            del self._data[: idx + 1]
            self._searched = 0
            if self._discarding:
                self._discarding = False
                continue
            if line.endswith(b"\r"):
                line = line[:-1]
            if len(line) > self._max:
                raise ProtocolError(f"line longer than {self._max} bytes", line[:64] + b"...")
            return line
