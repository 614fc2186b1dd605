"""Whose reply is an error line: the outstanding command's, or one of the session's own requests'?

A line protocol carries no request ids, yet a session asks more than its
command: keepalive lines and polls. A robot answers in the order it was
asked, and its error line often names what it refuses (ARCL:
``CommandError: ping``). So a line matching ``command_errors`` belongs to

1. the request whose line it names (the longest such line: the command's or
   one of the session's own);
2. else the earliest request still waiting for its answer: the command until
   one of its patterns matched, a keepalive line until a line came after it,
   a poll until its reply ended (each for at most ``lifetime`` seconds);
3. else the command.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

__all__ = ["Asked", "Requests"]


@dataclass(eq=False)
class Asked:
    """One line the session sent on its own (not a command's)."""

    line: str
    at: float
    poll: bool


class Requests:
    """The session's own requests still waiting for their answer, to tell whose an error line is."""

    def __init__(self, lines: Iterable[str], lifetime: float):
        self.lines = {line for line in lines if line}
        """Every line the session sends on its own (keepalive, polls)."""
        self.lifetime = lifetime
        self._open: deque[Asked] = deque()

    def asked(self, line: str, *, poll: bool = False) -> Asked:
        """The session sends ``line`` now."""
        entry = Asked(line, time.monotonic(), poll)
        self._open.append(entry)
        return entry

    def answered(self, entry: Asked) -> None:
        """``entry`` got its answer (a poll's reply ended)."""
        if entry in self._open:
            self._open.remove(entry)

    def received(self, lines: int = 1) -> None:
        """Lines that are no error came: each answers the oldest keepalive line still open."""
        self._expire()
        if not self._open:
            return
        answered = [entry for entry in self._open if not entry.poll][:lines]
        for entry in answered:
            self._open.remove(entry)

    def commands_error(self, error: str, command_line: str, command_at: float, command_answered: bool) -> bool:
        """Whether ``error`` is the outstanding command's; if not, the request it answers is closed."""
        self._expire()
        named = [(len(line), line) for line in self.lines if line in error]
        if command_line and command_line in error:
            named.append((len(command_line), ""))
        if named:
            _, line = max(named)
            if not line:
                return True
            self._close(next((e for e in self._open if e.line == line), None))
            return False
        earliest = self._open[0] if self._open else None
        if earliest is None or (not command_answered and command_at <= earliest.at):
            return True
        self._close(earliest)
        return False

    def _close(self, entry: Asked | None) -> None:
        if entry is not None:
            self._open.remove(entry)

    def _expire(self) -> None:
        cutoff = time.monotonic() - self.lifetime
        while self._open and self._open[0].at < cutoff:
            self._open.popleft()
