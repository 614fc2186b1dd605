"""Robot maps from the bus, decoded off the event loop, newest first.

A map of 100 M cells (the schema's limit) takes over a second to decode, and a bus
service's subscriber callbacks run on the gateway's event loop: decoded there, one
robot's maps stalled every command and every reading the gateway carries.
:class:`MapInbox` decodes in a worker thread instead, and keeps per key only the
newest message not yet decoded, so a robot that publishes faster than its maps
decode has the maps in between skipped, never queued.
"""

from __future__ import annotations

import asyncio
import hashlib
from collections.abc import Callable
from typing import Generic, TypeVar

from fleetmesh.gateway.sdk import Message

__all__ = ["MapInbox"]

T = TypeVar("T")


class MapInbox(Generic[T]):
    """Decode map messages in a worker thread and hand the results back on the loop.

    Args:
        decode: message -> value, run in a worker thread; raising refuses the message.
        accept: called on the loop with the key, the value and the message, in arrival order per key.
        refuse: called on the loop with the key and the exception ``decode`` raised.
        gone: called on the loop with the key of a deleted sample (None: deletes are ignored).
        superseded: called on the loop with the key of a sample a newer one replaced before it was decoded.

    A message whose payload is the same as the key's previous one is skipped.
    """

    def __init__(
        self,
        decode: Callable[[Message], T],
        accept: Callable[[str, T, Message], None],
        refuse: Callable[[str, Exception], None],
        gone: Callable[[str], None] | None = None,
        superseded: Callable[[str], None] | None = None,
    ) -> None:
        self._decode = decode
        self._accept = accept
        self._refuse = refuse
        self._gone = gone
        self._superseded = superseded
        self._offered: dict[str, str] = {}
        self._latest: dict[str, Message] = {}
        self._tasks: dict[str, asyncio.Task[None]] = {}

    def offer(self, msg: Message) -> None:
        """Take one sample (on the loop): it replaces any of its key still waiting to be decoded."""
        if msg.deleted:
            if self._gone is None:
                return
            self._offered.pop(msg.key, None)
        else:
            digest = hashlib.sha1(msg.payload).hexdigest()
            if self._offered.get(msg.key) == digest:
                return
            self._offered[msg.key] = digest
        if self._latest.get(msg.key) is not None and self._superseded is not None:
            self._superseded(msg.key)
        self._latest[msg.key] = msg
        if msg.key not in self._tasks:
            self._tasks[msg.key] = asyncio.get_running_loop().create_task(self._drain(msg.key))

    @property
    def pending(self) -> int:
        """Keys with a sample being decoded or waiting to be."""
        return len(self._tasks)

    async def _drain(self, key: str) -> None:
        try:
            while (msg := self._latest.pop(key, None)) is not None:
                if msg.deleted:
                    assert self._gone is not None  # offer() drops deletes otherwise
                    self._gone(key)
                    continue
                try:
                    value = await asyncio.to_thread(self._decode, msg)
                except Exception as exc:
                    self._refuse(key, exc)
                    continue
                self._accept(key, value, msg)
        finally:
            del self._tasks[key]

    def close(self) -> None:
        """Cancel the decoding still in progress (its worker threads finish on their own)."""
        for task in list(self._tasks.values()):
            task.cancel()
        self._latest.clear()
