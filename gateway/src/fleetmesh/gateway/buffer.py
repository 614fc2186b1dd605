"""The egress disk buffer: what a platform has not acknowledged yet, in order, bounded, on disk.

One SQLite file per platform, in WAL mode (``synchronous=NORMAL``: a commit is
durable against a process crash, and against a power loss up to the last
checkpoint). Rows are ``(id, topic, payload)``; ``id`` is the order of
arrival and of delivery. The buffer is bounded by ``max_rows`` and
``max_bytes`` (payload bytes); past either bound the ``overflow`` policy
applies:

* ``drop_oldest`` (the default): the oldest rows make room. A platform that
  comes back after a long outage gets the most recent ``max_rows`` messages,
  which for robot state is what matters.
* ``refuse_newest``: new rows are refused while the buffer is full, so what is
  kept is the start of the outage.

Either way every lost row is counted (``dropped`` / ``refused`` in the
gateway's stats, per platform) and logged, rate-limited: never silently.
"""

from __future__ import annotations

import logging
import sqlite3
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from fleetmesh.gateway.ratelimit import RateLimitedLog

__all__ = ["BufferStats", "DiskBuffer", "Overflow", "Row"]

Overflow = Literal["drop_oldest", "refuse_newest"]

Row = tuple[int, str, bytes]
"""``(id, topic, payload)``."""


@dataclass
class BufferStats:
    """What went through one buffer since the gateway started."""

    appended: int = 0
    delivered: int = 0
    dropped: int = 0
    refused: int = 0


class DiskBuffer:
    """A bounded FIFO of ``(topic, payload)`` rows in one SQLite file.

    Used from one thread (the gateway's event loop); every call is one short
    transaction.
    """

    def __init__(self, path: str | Path, *, max_rows: int, max_bytes: int, overflow: Overflow = "drop_oldest",
                 log: logging.Logger | None = None, log_interval: float = 10.0):
        self.path = Path(path)
        self.max_rows = max_rows
        self.max_bytes = max_bytes
        self.overflow: Overflow = overflow
        self.log = log or logging.getLogger(__name__)
        self.ratelog = RateLimitedLog(self.log, log_interval)
        self.stats = BufferStats()
        self.rows = 0
        self.bytes = 0
        self._db: sqlite3.Connection | None = None

    def open(self) -> DiskBuffer:
        """Open (or create) the file; rows left by a previous run are kept and delivered first."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA synchronous=NORMAL")
        db.execute("CREATE TABLE IF NOT EXISTS outbox (id INTEGER PRIMARY KEY AUTOINCREMENT, "
                   "topic TEXT NOT NULL, payload BLOB NOT NULL, size INTEGER NOT NULL)")
        self.rows, self.bytes = db.execute("SELECT COUNT(*), COALESCE(SUM(size), 0) FROM outbox").fetchone()
        self._db = db
        if self.rows:
            self.log.info("buffer %s: %d messages (%d bytes) left from a previous run", self.path, self.rows,
                          self.bytes)
        return self

    @property
    def db(self) -> sqlite3.Connection:
        if self._db is None:
            raise RuntimeError("the buffer is not open")
        return self._db

    def close(self) -> None:
        """Close the file (its rows stay for the next run)."""
        if self._db is not None:
            self._db.close()
            self._db = None

    def __len__(self) -> int:
        return self.rows

    def append(self, items: Sequence[tuple[str, bytes]]) -> int:
        """Append rows in order, applying the overflow policy; returns how many were stored."""
        if not items:
            return 0
        items = list(items)
        if self.overflow == "refuse_newest":
            room_rows = self.max_rows - self.rows
            keep, room_bytes = 0, self.max_bytes - self.bytes
            for _, payload in items:
                if keep >= room_rows or len(payload) > room_bytes:
                    break
                room_bytes -= len(payload)
                keep += 1
            refused = len(items) - keep
            if refused:
                self.stats.refused += refused
                self.ratelog.warning(f"{self.path}:refused", "buffer %s full (%d rows, %d bytes): refused %d "
                                     "newest messages (%d in all)", self.path.name, self.rows, self.bytes,
                                     refused, self.stats.refused)
            items = items[:keep]
        elif len(items) > self.max_rows:
            self._count_dropped(len(items) - self.max_rows)
            items = items[-self.max_rows:]
        if not items:
            return 0
        db = self.db
        db.execute("BEGIN")
        try:
            db.executemany("INSERT INTO outbox (topic, payload, size) VALUES (?, ?, ?)",
                           [(t, p, len(p)) for t, p in items])
            self.rows += len(items)
            self.bytes += sum(len(p) for _, p in items)
            if self.rows > self.max_rows or self.bytes > self.max_bytes:
                self._drop_oldest()
            db.execute("COMMIT")
        except BaseException:
            db.execute("ROLLBACK")
            self.rows, self.bytes = db.execute("SELECT COUNT(*), COALESCE(SUM(size), 0) FROM outbox").fetchone()
            raise
        self.stats.appended += len(items)
        return len(items)

    def _drop_oldest(self) -> None:
        db = self.db
        n = 0
        freed = 0
        excess_rows = self.rows - self.max_rows
        if excess_rows > 0:
            cut = db.execute("SELECT id FROM outbox ORDER BY id LIMIT 1 OFFSET ?", (excess_rows - 1,)).fetchone()[0]
            n, freed = db.execute("SELECT COUNT(*), COALESCE(SUM(size), 0) FROM outbox WHERE id <= ?",
                                  (cut,)).fetchone()
            db.execute("DELETE FROM outbox WHERE id <= ?", (cut,))
        while self.bytes - freed > self.max_bytes:
            rows = db.execute("SELECT id, size FROM outbox ORDER BY id LIMIT 256").fetchall()
            if not rows:
                break
            for rid, size in rows:
                if self.bytes - freed <= self.max_bytes:
                    break
                db.execute("DELETE FROM outbox WHERE id = ?", (rid,))
                freed += size
                n += 1
        self.rows -= n
        self.bytes -= freed
        self._count_dropped(n)

    def _count_dropped(self, n: int) -> None:
        if n <= 0:
            return
        self.stats.dropped += n
        self.ratelog.warning(f"{self.path}:dropped", "buffer %s full: dropped the %d oldest messages (%d in all; "
                             "bounds %d rows, %d bytes)", self.path.name, n, self.stats.dropped, self.max_rows,
                             self.max_bytes)

    def peek(self, limit: int) -> list[Row]:
        """The oldest ``limit`` rows, in order, still kept until :meth:`ack`."""
        if not self.rows:
            return []
        return self.db.execute("SELECT id, topic, payload FROM outbox ORDER BY id LIMIT ?", (limit,)).fetchall()

    def ack(self, rows: Sequence[Row]) -> None:
        """Forget rows that were delivered (the oldest ones, as returned by :meth:`peek`)."""
        if not rows:
            return
        last = rows[-1][0]
        n, size = self.db.execute("SELECT COUNT(*), COALESCE(SUM(size), 0) FROM outbox WHERE id <= ?",
                                  (last,)).fetchone()
        self.db.execute("DELETE FROM outbox WHERE id <= ?", (last,))
        self.rows -= n
        self.bytes -= size
        self.stats.delivered += n

    def as_dict(self) -> dict[str, int | str]:
        """JSON-ready counters and fill level."""
        return {"path": str(self.path), "rows": self.rows, "bytes": self.bytes, "max_rows": self.max_rows,
                "max_bytes": self.max_bytes, "overflow": self.overflow, "appended": self.stats.appended,
                "delivered": self.stats.delivered, "dropped": self.stats.dropped, "refused": self.stats.refused}
