"""The session script: the login handshake (expect/send) and the handshake line of a robot dialing in.

``expect`` waits for a line matching its regex, skipping the lines before it,
and also tries the unterminated tail so a prompt without a newline
(``Enter password:``) is answered. A ``fail`` pattern matching on the way means
the robot refused the login. What is sent is a secret: it never appears in a
log or an error, even when the robot echoes it back.
"""

from __future__ import annotations

import asyncio
import logging
import re
from collections.abc import Awaitable, Callable, Sequence

from fleetmesh.connectors.tcp.config import ScriptStep, SessionConfig
from fleetmesh.connectors.tcp.errors import (
    ConnectionClosed,
    HandshakeError,
    IdentifyError,
    LoginRefused,
)
from fleetmesh.connectors.tcp.framing import LineReader

__all__ = ["expect", "redact", "run_login"]

log = logging.getLogger(__name__)

Sender = Callable[[str], Awaitable[None]]


def redact(text: str, secrets: Sequence[str]) -> str:
    """``text`` with every secret replaced by ``***``."""
    for s in secrets:
        if s:
            text = text.replace(s, "***")
    return text


async def expect(
    reader: LineReader,
    regex: re.Pattern[str],
    timeout: float,
    *,
    fail: Sequence[re.Pattern[str]] = (),
    secrets: Sequence[str] = (),
    error: type[HandshakeError] | type[IdentifyError] = HandshakeError,
) -> re.Match[str]:
    """Wait for a line (or an unterminated prompt) matching ``regex``; the match.

    Raises ``error`` on timeout or when the connection closes, LoginRefused when a ``fail`` pattern matches.
    """
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    last: str | None = None

    def problem(what: str) -> str:
        seen = f"; last line: {redact(last[:200], secrets)!r}" if last is not None else "; nothing received"
        return f"{what} while waiting for {regex.pattern!r}{seen}"

    check_tail = True  # what was read before this step may already hold the prompt
    while True:
        line = reader.buffered()
        if line is None and not check_tail:
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise error(problem(f"no match within {timeout:g} s"))
            try:
                async with asyncio.timeout(remaining):
                    line = await reader.next_event()
            except TimeoutError:
                raise error(problem(f"no match within {timeout:g} s")) from None
            except ConnectionClosed:
                raise error(problem("the robot closed the connection")) from None
        check_tail = line is not None  # after a line, the tail behind it may be the prompt
        text = line if line is not None else reader.partial()
        if not text:
            continue
        for f in fail:
            if f.search(text):
                raise LoginRefused(f"the robot refused the login: {redact(text[:200], secrets)!r}")
        m = regex.search(text)
        if m is not None:
            if line is None:
                reader.consume_partial()
            return m
        if line is not None:
            last = line


async def run_login(
    reader: LineReader | None, send: Sender, session: SessionConfig, steps: Sequence[ScriptStep] | None = None
) -> None:
    """Run the login steps of ``session`` (``reader`` may be None when every step sends)."""
    steps = session.login if steps is None else steps
    secrets = [s.send.get_secret_value() for s in steps if s.send is not None]
    for i, step in enumerate(steps):
        if step.send is not None:
            await send(step.send.get_secret_value())
            log.debug("login step %d: sent a line (hidden)", i + 1)
            continue
        assert step.expect is not None and reader is not None
        await expect(
            reader, re.compile(step.expect), step.timeout or session.timeout, fail=session._fail, secrets=secrets
        )
        log.debug("login step %d: matched %r", i + 1, step.expect)
