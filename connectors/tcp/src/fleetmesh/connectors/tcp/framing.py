"""Framing: from a byte stream to lines or decoded binary frames, in bounded memory.

:class:`LineReader` keeps at most ``max_length`` bytes of an unfinished line
(plus one read chunk): a longer line is dropped, counted once as
``line_too_long``, and skipped up to its terminator. It also shows the
unterminated tail (:meth:`LineReader.partial`) so that a login can answer a
prompt like ``Enter password:`` that ends without a newline.

:class:`FrameReader` reads length-prefixed or fixed-size packed frames and
decodes them with :mod:`struct` into a dict of named values; a length beyond
``max_length`` cannot be resynchronised and raises :class:`FramingError`.
"""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

from fleetmesh.connectors.tcp.config import BinaryFraming, LineFraming
from fleetmesh.connectors.tcp.errors import ConnectionClosed, FramingError

__all__ = ["FrameReader", "LineReader", "Reader", "Rejecter", "make_reader"]

Rejecter = Callable[[str, str], None]
"""``(category, detail)``: count and log one piece of input that could not be used."""

CHUNK = 65536


class Reader(Protocol):
    """What a session reads from: one frame at a time (a line, or a dict of fields)."""

    on_reject: Rejecter
    high_water: int

    async def read(self) -> Any:
        """The next frame; raises ConnectionClosed at the end of the stream."""
        ...


class LineReader:
    """Lines from a StreamReader, split on ``terminator``, each at most ``max_length`` bytes."""

    def __init__(
        self, stream: asyncio.StreamReader, framing: LineFraming, on_reject: Rejecter, chunk_size: int = CHUNK
    ):
        term = framing.terminator.encode(framing.encoding)
        # \r\n and \n each accept either: split on \n and drop a trailing \r
        self._strip_cr = term in (b"\r\n", b"\n")
        self._sep = b"\n" if self._strip_cr else term
        self._stream = stream
        self._encoding = framing.encoding
        self._max = framing.max_length
        self._chunk = chunk_size
        self._buf = bytearray()
        self._lines: deque[bytes | bytearray] = deque()
        self._discarding = False
        self.on_reject = on_reject
        self.high_water = 0
        """The most bytes the unfinished-line buffer ever held (bounded by max_length + one chunk)."""

    async def read(self) -> str:
        """The next complete line (without its terminator)."""
        while True:
            line = self._pop()
            if line is not None:
                return line
            await self._fill()

    async def next_event(self) -> str | None:
        """The next complete line, or None when data arrived without completing one (see :meth:`partial`)."""
        line = self._pop()
        if line is not None:
            return line
        await self._fill()
        return self._pop()

    async def read_lines(self) -> list[str]:
        """Every complete line received so far (at least one: waits for it), decoded in one go."""
        while not self._lines:
            await self._fill()
        raw = list(self._lines)
        self._lines.clear()
        try:
            return [line.decode(self._encoding) for line in raw]
        except UnicodeDecodeError:  # one of them is not: each on its own, that one counted
            self._lines.extend(raw)
            out = []
            while (line := self._pop()) is not None:
                out.append(line)
            return out

    def buffered(self) -> str | None:
        """The next complete line already received, or None (never waits)."""
        return self._pop()

    def partial(self) -> str:
        """The unterminated tail received so far (a prompt, say)."""
        return self._buf.decode(self._encoding, errors="replace").rstrip("\r")

    def consume_partial(self) -> None:
        """Forget the unterminated tail (a prompt that was answered)."""
        self._buf.clear()

    def _pop(self) -> str | None:
        lines = self._lines
        while lines:
            raw = lines.popleft()
            try:
                return raw.decode(self._encoding)
            except UnicodeDecodeError as exc:
                self.on_reject("encoding", f"a line that is not {self._encoding} ({exc.reason} at byte {exc.start})")
        return None

    async def _fill(self) -> None:
        data = await self._stream.read(self._chunk)
        if not data:
            raise ConnectionClosed("the robot closed the connection")
        self._feed(data)

    def _feed(self, data: bytes) -> None:
        buf = self._buf
        sep = self._sep
        search_from = max(0, len(buf) - len(sep) + 1)
        buf += data
        if len(buf) > self.high_water:
            self.high_water = len(buf)
        if buf.find(sep, search_from) < 0:
            if len(buf) > self._max:
                self._overflow()
            return
        parts = buf.split(sep)
        rest = parts.pop()
        start = 0
        if self._discarding:
            start = 1  # the end of the line that was too long
            self._discarding = False
        limit, strip, out = self._max, self._strip_cr, self._lines
        for i in range(start, len(parts)):
            part = parts[i]
            if strip and part[-1:] == b"\r":
                part = part[:-1]
            if len(part) > limit:
                self.on_reject("line_too_long", f"a line of {len(part)} bytes (max_length {limit})")
                continue
            out.append(part)
        self._buf = rest
        if len(rest) > limit:
            self._overflow()

    def _overflow(self) -> None:
        if not self._discarding:
            self.on_reject("line_too_long", f"a line longer than {self._max} bytes (max_length); skipping to its end")
            self._discarding = True
        keep = len(self._sep) - 1  # a multi-byte terminator may straddle two chunks
        self._buf = self._buf[-keep:] if keep else bytearray()


class FrameReader:
    """Packed frames from a StreamReader, decoded into ``{name: value}`` (text fields as str)."""

    def __init__(self, stream: asyncio.StreamReader, framing: BinaryFraming, on_reject: Rejecter):
        self._stream = stream
        self._framing = framing
        self._body = framing._body
        self._names = framing._names
        self._header = framing._header
        self._header_names = framing._header_names
        self._length_index = framing._length_index
        self._max = framing.max_length
        self.on_reject = on_reject
        self.high_water = 0

    async def read(self) -> dict[str, Any]:
        """The next frame that decodes; frames of the wrong size are counted and skipped."""
        while True:
            try:
                header_values: tuple[Any, ...] = ()
                if self._header is None:
                    size = self._body.size
                else:
                    head = await self._stream.readexactly(self._header.size)
                    header_values = self._header.unpack(head)
                    size = int(header_values[self._length_index])
                    if self._framing.length_includes_header:
                        size -= self._header.size
                    if not 0 <= size <= self._max:
                        raise FramingError(
                            f"frame length {size} is outside 0..{self._max} (max_length); "
                            "the stream cannot be resynchronised"
                        )
                body = await self._stream.readexactly(size)
            except asyncio.IncompleteReadError:
                raise ConnectionClosed("the robot closed the connection") from None
            self.high_water = max(self.high_water, size)
            if size != self._body.size:
                self.on_reject("frame_size", f"a {size}-byte frame body (expected {self._body.size})")
                continue
            doc: dict[str, Any] = dict(zip(self._header_names, header_values, strict=True))
            for name, value in zip(self._names, self._body.unpack(body), strict=True):
                if name is not None:
                    doc[name] = value.rstrip(b"\x00").decode("latin-1") if isinstance(value, bytes) else value
            return doc


def make_reader(
    stream: asyncio.StreamReader, framing: LineFraming | BinaryFraming, on_reject: Rejecter
) -> LineReader | FrameReader:
    """The reader for a framing config."""
    if isinstance(framing, BinaryFraming):
        return FrameReader(stream, framing, on_reject)
    return LineReader(stream, framing, on_reject)
