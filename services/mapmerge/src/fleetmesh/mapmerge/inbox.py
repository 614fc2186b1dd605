"""Robot maps from the bus, decoded off the event loop, newest first.

A map of 100 M cells (the schema's limit) takes over a second to decode, and a bus
service's subscriber callbacks run on the gateway's event loop: decoded there, one
robot's maps stalled every command and every reading the gateway carries.
:class:`MapInbox` decodes in a worker thread instead, the newest map of each key
first (:class:`~fleetmesh.gateway.sdk.NewestPerKey`): a robot that publishes faster
than its maps decode has the maps in between skipped, never queued.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from typing import Generic, TypeVar, cast

from fleetmesh.gateway.sdk import Message, NewestPerKey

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
        self._gone = gone
        self._offered: dict[str, str] = {}
        # deletes go through the same queue as maps, so each key's samples keep their order
        self._work: NewestPerKey[str, Message, T | None] = NewestPerKey(
            self._decoded,
            self._decoded_done,
            failed=lambda key, _msg, exc: refuse(key, exc),
            superseded=(lambda key, _msg: superseded(key)) if superseded is not None else None,
        )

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
        self._work.submit(msg.key, msg)

    def _decoded(self, _key: str, msg: Message) -> T | None:
        return None if msg.deleted else self._decode(msg)

    def _decoded_done(self, key: str, msg: Message, value: T | None) -> None:
        if msg.deleted:
            assert self._gone is not None  # offer() drops deletes otherwise
            self._gone(key)
        else:
            self._accept(key, cast(T, value), msg)  # decode() gave it

    def close(self) -> None:
        """Drop the samples waiting; those being decoded finish unread."""
        self._work.close()
