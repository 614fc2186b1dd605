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

A full disk (or any other write error) does not stop the buffer: rows that
cannot be written are counted as ``lost``; rows already held are still
delivered (a delivered row is remembered in memory and deleted from the file
once the file can be written again); a write that succeeds with room on the
disk again ends the episode. Each change of state is logged once. When nothing is held while
the file cannot be written, the file is recreated (everything in it was
delivered), so a disk filled by the buffer itself frees itself.
"""

from __future__ import annotations

import contextlib
import logging
import os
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

_WAL_PAGES = 100
"""Checkpoint the WAL every this many pages (SQLite's default, 1000, lets it reach 4 MB)."""
_ROOM = 1 << 20


@dataclass
class BufferStats:
    """What went through one buffer since the gateway started."""

    appended: int = 0
    delivered: int = 0
    dropped: int = 0
    refused: int = 0
    lost: int = 0
    """Rows that could not be written (disk full, I/O error)."""


class DiskBuffer:
    """A bounded FIFO of ``(topic, payload)`` rows in one SQLite file.

    Used from one thread (the gateway's event loop); every call is one short
    transaction. No call raises for a write error of the file: see the module
    docstring.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        max_rows: int,
        max_bytes: int,
        overflow: Overflow = "drop_oldest",
        log: logging.Logger | None = None,
        log_interval: float = 10.0,
    ):
        self.path = Path(path)
        self.max_rows = max_rows
        self.max_bytes = max_bytes
        self.overflow: Overflow = overflow
        self.log = log or logging.getLogger(__name__)
        self.ratelog = RateLimitedLog(self.log, log_interval)
        self.stats = BufferStats()
        self.rows = 0
        """Rows held: written and not delivered yet."""
        self.bytes = 0
        self.writable = True
        """False from a failed write until one succeeds with room on the disk again."""
        self._write_failed = False  # the last write failed
        self._delivered_upto = 0  # ids up to this one were delivered; deleted from the file when it can be
        self._lost_at_failure = 0
        self._db: sqlite3.Connection | None = None

    def open(self) -> DiskBuffer:
        """Open (or create) the file; rows left by a previous run are kept and delivered first."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._connect()
        if self.rows:
            self.log.info(
                "buffer %s: %d messages (%d bytes) left from a previous run", self.path, self.rows, self.bytes
            )
        return self

    def _connect(self) -> None:
        db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        try:
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=NORMAL")
            db.execute(f"PRAGMA wal_autocheckpoint={_WAL_PAGES}")
            db.execute(
                "CREATE TABLE IF NOT EXISTS outbox (id INTEGER PRIMARY KEY AUTOINCREMENT, "
                "topic TEXT NOT NULL, payload BLOB NOT NULL, size INTEGER NOT NULL)"
            )
        except BaseException:
            db.close()
            raise
        self._db = db
        self._delivered_upto = 0
        self._recount()

    @property
    def db(self) -> sqlite3.Connection:
        if self._db is None:
            raise RuntimeError("the buffer is not open")
        return self._db

    def close(self) -> None:
        """Close the file (its rows stay for the next run)."""
        if self._db is not None:
            with contextlib.suppress(sqlite3.Error):
                self._purge()
            self._db.close()
            self._db = None

    def __len__(self) -> int:
        return self.rows

    def append(self, items: Sequence[tuple[str, bytes]]) -> int:
        """Append rows in order, applying the overflow policy; returns how many were stored.

        Rows that cannot be written are counted in ``stats.lost`` (and 0 is returned).
        """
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
                self.ratelog.warning(
                    f"{self.path}:refused",
                    "buffer %s full (%d rows, %d bytes): refused %d newest messages (%d in all)",
                    self.path.name,
                    self.rows,
                    self.bytes,
                    refused,
                    self.stats.refused,
                )
            items = items[:keep]
        elif len(items) > self.max_rows:
            self._count_dropped(len(items) - self.max_rows)
            items = items[-self.max_rows :]
        if not items:
            return 0
        try:
            if self._write_failed and not self.rows:
                self._reset()
            db = self.db
            db.execute("BEGIN")
            self._purge()
            db.executemany(
                "INSERT INTO outbox (topic, payload, size) VALUES (?, ?, ?)", [(t, p, len(p)) for t, p in items]
            )
            rows = self.rows + len(items)
            size = self.bytes + sum(len(p) for _, p in items)
            dropped, freed = self._drop_oldest(rows, size) if rows > self.max_rows or size > self.max_bytes else (0, 0)
            db.execute("COMMIT")
        except sqlite3.DatabaseError as exc:
            self._rollback()
            self.stats.lost += len(items)
            self._failed(exc)
            return 0
        self.rows, self.bytes = rows - dropped, size - freed
        self.stats.appended += len(items)
        self._count_dropped(dropped)
        self._succeeded()
        return len(items)

    def _drop_oldest(self, rows: int, size: int) -> tuple[int, int]:
        """Delete the oldest held rows past the bounds (in the open transaction); returns (rows, bytes) freed."""
        db = self.db
        n = 0
        freed = 0
        excess_rows = rows - self.max_rows
        if excess_rows > 0:
            cut = db.execute(
                "SELECT id FROM outbox WHERE id > ? ORDER BY id LIMIT 1 OFFSET ?",
                (self._delivered_upto, excess_rows - 1),
            ).fetchone()[0]
            n, freed = db.execute(
                "SELECT COUNT(*), COALESCE(SUM(size), 0) FROM outbox WHERE id > ? AND id <= ?",
                (self._delivered_upto, cut),
            ).fetchone()
            db.execute("DELETE FROM outbox WHERE id <= ?", (cut,))
        while size - freed > self.max_bytes:
            found = db.execute(
                "SELECT id, size FROM outbox WHERE id > ? ORDER BY id LIMIT 256", (self._delivered_upto,)
            ).fetchall()
            if not found:
                break
            for rid, row_size in found:
                if size - freed <= self.max_bytes:
                    break
                db.execute("DELETE FROM outbox WHERE id = ?", (rid,))
                freed += row_size
                n += 1
        return n, freed

    def _count_dropped(self, n: int) -> None:
        if n <= 0:
            return
        self.stats.dropped += n
        self.ratelog.warning(
            f"{self.path}:dropped",
            "buffer %s full: dropped the %d oldest messages (%d in all; bounds %d rows, %d bytes)",
            self.path.name,
            n,
            self.stats.dropped,
            self.max_rows,
            self.max_bytes,
        )

    def peek(self, limit: int) -> list[Row]:
        """The oldest ``limit`` rows not delivered yet, in order (delivered ones are marked by :meth:`ack`)."""
        if not self.rows:
            return []
        return self.db.execute(
            "SELECT id, topic, payload FROM outbox WHERE id > ? ORDER BY id LIMIT ?", (self._delivered_upto, limit)
        ).fetchall()

    def ack(self, rows: Sequence[Row]) -> None:
        """Forget rows that were delivered (the oldest ones, as returned by :meth:`peek`).

        They are deleted from the file now, or with the next write that succeeds.
        """
        if not rows:
            return
        last = rows[-1][0]
        n, size = self.db.execute(
            "SELECT COUNT(*), COALESCE(SUM(size), 0) FROM outbox WHERE id > ? AND id <= ?", (self._delivered_upto, last)
        ).fetchone()
        self._delivered_upto = max(self._delivered_upto, last)
        self.rows -= n
        self.bytes -= size
        self.stats.delivered += n
        try:
            self._purge()
        except sqlite3.DatabaseError as exc:
            self._failed(exc)
        else:
            self._succeeded()

    def _purge(self) -> None:
        """Delete the delivered rows from the file (in the open transaction, if any)."""
        if self._delivered_upto:
            self.db.execute("DELETE FROM outbox WHERE id <= ?", (self._delivered_upto,))

    def _rollback(self) -> None:
        # SQLite may have rolled the transaction back itself (SQLITE_FULL does): then ROLLBACK is an error.
        with contextlib.suppress(sqlite3.Error):
            if self._db is not None and self._db.in_transaction:
                self._db.execute("ROLLBACK")

    def _recount(self) -> None:
        self.rows, self.bytes = self.db.execute(
            "SELECT COUNT(*), COALESCE(SUM(size), 0) FROM outbox WHERE id > ?", (self._delivered_upto,)
        ).fetchone()

    def _reset(self) -> None:
        """Recreate the file: called only when nothing in it is held (all was delivered)."""
        if self._db is not None:
            self._db.close()
            self._db = None
        for suffix in ("", "-wal", "-shm"):
            with contextlib.suppress(FileNotFoundError):
                Path(f"{self.path}{suffix}").unlink()
        self._connect()  # on a failure the next append tries again

    def _failed(self, exc: sqlite3.DatabaseError) -> None:
        self._write_failed = True
        if self.writable:
            self.writable = False
            self._lost_at_failure = self.stats.lost
            self.log.warning(
                "buffer %s cannot be written (%s): messages that cannot be written are counted as "
                "lost until there is room again; the %d held are still delivered",
                self.path,
                exc,
                self.rows,
            )

    def _succeeded(self) -> None:
        self._write_failed = False
        if not self.writable and self._has_room():
            self.writable = True
            self.log.info(
                "buffer %s can be written again, with room (%d messages lost meanwhile)",
                self.path,
                self.stats.lost - self._lost_at_failure,
            )

    def _has_room(self) -> bool:
        """Whether the disk has room again: 1 MiB (a few times what the WAL reaches between checkpoints), or a
        quarter of a smaller disk. Without this margin a nearly full disk would flip the state at every write."""
        try:
            fs = os.statvfs(self.path.parent)
        except OSError:
            return True
        return fs.f_bavail * fs.f_frsize >= min(_ROOM, fs.f_blocks * fs.f_frsize // 4)

    def as_dict(self) -> dict[str, int | str | bool]:
        """JSON-ready counters and fill level."""
        return {
            "path": str(self.path),
            "rows": self.rows,
            "bytes": self.bytes,
            "max_rows": self.max_rows,
            "max_bytes": self.max_bytes,
            "overflow": self.overflow,
            "writable": self.writable,
            "appended": self.stats.appended,
            "delivered": self.stats.delivered,
            "dropped": self.stats.dropped,
            "refused": self.stats.refused,
            "lost": self.stats.lost,
        }
