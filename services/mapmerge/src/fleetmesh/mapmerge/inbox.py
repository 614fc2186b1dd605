"""Robot maps from the bus, decoded off the event loop, newest first.

A map of 100 M cells (the schema's limit) takes over a second to decode, and a bus
service's subscriber callbacks run on the gateway's event loop: decoded there, one
robot's maps stalled every command and every reading the gateway carries.
:class:`MapInbox` decodes in a worker thread instead, the newest map of each key
first (:class:`~fleetmesh.gateway.sdk.NewestPerKey`): a robot that publishes faster
than its maps decode has the maps in between skipped, never queued.

A sample whose key has a wildcard (a Zenoh put may name ``fleetmesh/robot/*/*/map``, and
reaches every subscriber it intersects) names no robot, nor does one with a segment the gateway
would never name a robot with (a newline, a space, an escape sequence: Zenoh takes them all):
it is refused undecoded. With
``max_keys``, at most that many keys are held (accepted and not deleted since): once they
are, a sample of one more key is refused undecoded, and one decoded meanwhile is refused
instead of accepted. A key that fails to decode holds nothing (not even its digest), so bad
maps under made-up robot ids take no place from the robots that send good ones.
"""

from __future__ import annotations

import hashlib
from collections import Counter
from collections.abc import Callable
from typing import Generic, TypeVar, cast

from fleetmesh.gateway.sdk import Message, NewestPerKey, keys

__all__ = ["BadKeyError", "InboxFullError", "MapInbox"]

T = TypeVar("T")


class BadKeyError(ValueError):
    """A sample's key has a wildcard, or a segment that is no key segment (:func:`fleetmesh.gateway.keys.is_segment`)."""


class InboxFullError(ValueError):
    """A sample of a new key arrived while ``max_keys`` keys were held."""


class MapInbox(Generic[T]):
    """Decode map messages in a worker thread and hand the results back on the loop.

    Args:
        decode: message -> value, run in a worker thread; raising refuses the message.
        accept: called on the loop with the key, the value and the message, in arrival order per key.
        refuse: called on the loop with the key and the exception ``decode`` raised, or a
            :class:`BadKeyError` or :class:`InboxFullError` for a sample refused undecoded.
        gone: called on the loop with the key of a deleted sample (None: deletes are ignored).
        superseded: called on the loop with the key of a sample a newer one replaced before it was decoded.
        max_keys: most keys held at once (None: no bound).

    A message whose payload is the same as the key's previous one is skipped.
    """

    def __init__(
        self,
        decode: Callable[[Message], T],
        accept: Callable[[str, T, Message], None],
        refuse: Callable[[str, Exception], None],
        gone: Callable[[str], None] | None = None,
        superseded: Callable[[str], None] | None = None,
        max_keys: int | None = None,
    ) -> None:
        self._decode = decode
        self._accept = accept
        self._refuse = refuse
        self._gone = gone
        self._superseded = superseded
        self.max_keys = max_keys
        self._offered: dict[str, str] = {}
        self._held: set[str] = set()
        """Keys whose latest decoded sample was accepted (and not deleted since)."""
        self._pending: Counter[str] = Counter()
        """Samples per key submitted and not yet decoded, refused or superseded."""
        # deletes go through the same queue as maps, so each key's samples keep their order
        self._work: NewestPerKey[str, Message, T | None] = NewestPerKey(
            self._decoded,
            self._decoded_done,
            failed=self._failed,
            superseded=self._replaced,
        )

    @property
    def held(self) -> int:
        """Keys held: accepted and not deleted since."""
        return len(self._held)

    def offer(self, msg: Message) -> None:
        """Take one sample (on the loop): it replaces any of its key still waiting to be decoded."""
        if not all(keys.is_segment(part) for part in msg.key.split("/")):
            why = "its key has a wildcard, or a character outside letters, digits, '_', '.', '-': it names no robot"
            self._refuse(msg.key, BadKeyError(why))
            return
        if msg.deleted:
            if self._gone is None:
                return
            self._offered.pop(msg.key, None)
        else:
            digest = hashlib.sha1(msg.payload).hexdigest()
            if self._offered.get(msg.key) == digest:
                return
            if self._full(msg.key, waiting=True):
                self._refuse(msg.key, self._full_error())
                return
            self._offered[msg.key] = digest
        self._pending[msg.key] += 1
        self._work.submit(msg.key, msg)

    def _full(self, key: str, waiting: bool = False) -> bool:
        """Whether a sample of ``key`` would be one key too many (one with a sample waiting already is not)."""
        if self.max_keys is None or key in self._held or (waiting and key in self._pending):
            return False
        return len(self._held) >= self.max_keys

    def _full_error(self) -> InboxFullError:
        return InboxFullError(f"{self.max_keys} maps are held already (max_maps)")

    def _settled(self, key: str) -> None:
        self._pending[key] -= 1
        if self._pending[key] <= 0:
            del self._pending[key]

    def _decoded(self, _key: str, msg: Message) -> T | None:
        return None if msg.deleted else self._decode(msg)

    def _decoded_done(self, key: str, msg: Message, value: T | None) -> None:
        self._settled(key)
        if msg.deleted:
            assert self._gone is not None  # offer() drops deletes otherwise
            self._held.discard(key)
            self._gone(key)
        elif self._full(key):  # others were taken while it decoded
            self._failed(key, msg, self._full_error(), settled=True)
        else:
            self._held.add(key)
            self._accept(key, cast(T, value), msg)  # decode() gave it

    def _failed(self, key: str, _msg: Message, exc: Exception, settled: bool = False) -> None:
        if not settled:
            self._settled(key)
        if key not in self._held and key not in self._pending:
            self._offered.pop(key, None)  # a key that holds nothing keeps no digest: 10^5 bad keys leave none
        self._refuse(key, exc)

    def _replaced(self, key: str, _msg: Message) -> None:
        self._settled(key)
        if self._superseded is not None:
            self._superseded(key)

    def close(self) -> None:
        """Drop the samples waiting; those being decoded finish unread."""
        self._work.close()
