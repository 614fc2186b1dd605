"""The egress disk buffer on a real full filesystem: every lost row counted, what is held still delivered,
recovery by itself when space returns, one log line per change of state."""

from __future__ import annotations

import logging
import os
import subprocess
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import Any

import pytest

from fleetmesh.gateway import keys
from fleetmesh.gateway.infra.buffer import DiskBuffer
from fleetmesh.gateway.testing import WebhookPlatform, running_gateway, wait_until


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A real 1 MiB filesystem (tmpfs), mounted for the test and unmounted after (needs root, as in CI)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount)], check=True)
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=True)


def fill(disk: Path, leave: int = 0) -> Path:
    """Fill ``disk`` with a file until no space is left (or ``leave`` bytes); returns the file."""
    filler = disk / "filler"
    with filler.open("wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * 4096)
        except OSError:
            pass
    if leave:
        os.truncate(filler, max(0, filler.stat().st_size - leave))
    return filler


def state_changes(records: list[logging.LogRecord]) -> list[str]:
    return [r.getMessage() for r in records if "be written" in r.getMessage()]


def test_full_disk_counts_every_loss_delivers_what_it_holds_and_recovers(
    small_disk: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO)
    buf = DiskBuffer(small_disk / "b.sqlite", max_rows=100_000, max_bytes=64 << 20).open()
    filler = fill(small_disk, leave=400_000)
    for i in range(1320):
        assert buf.append([(f"t{i}", os.urandom(1000))]) in (0, 1)  # never raises
    assert buf.stats.lost > 0 and not buf.writable
    assert buf.stats.appended + buf.stats.lost == 1320
    on_file = buf.db.execute("SELECT COUNT(*) FROM outbox").fetchone()[0]
    assert len(buf) == buf.stats.appended == on_file
    held = buf.stats.appended
    # Still full: what is held is delivered, in order, once (deleting it from the file fails for now).
    first = buf.peek(held // 2)
    buf.ack(first)
    assert [t for _, t, _ in first] == [f"t{i}" for i in range(held // 2)] and buf.stats.delivered == held // 2
    assert buf.append([("while-full", b"x" * 1000)]) == 0 and buf.stats.lost == 1320 - held + 1
    filler.unlink()
    assert buf.append([(f"after{i}", b"y" * 100) for i in range(10)]) == 10 and buf.writable
    rest = [f"t{i}" for i in range(held // 2, held)] + [f"after{i}" for i in range(10)]
    assert [t for _, t, _ in buf.peek(10_000)] == rest and len(buf) == len(rest)
    buf.close()
    again = DiskBuffer(small_disk / "b.sqlite", max_rows=100_000, max_bytes=64 << 20).open()
    assert [t for _, t, _ in again.peek(10_000)] == rest  # the delivered ones are gone from the file
    again.close()
    changes = state_changes(caplog.records)
    assert len(changes) == 2 and "cannot be written" in changes[0] and "can be written again" in changes[1]
    assert not [r for r in caplog.records if r.exc_info]


def test_a_disk_filled_by_the_buffer_itself_frees_itself_once_all_is_delivered(small_disk: Path) -> None:
    buf = DiskBuffer(small_disk / "b.sqlite", max_rows=100_000, max_bytes=64 << 20).open()
    i = 0
    while buf.writable:
        buf.append([(f"t{i}", os.urandom(1000))])
        i += 1
    held = len(buf)
    assert held > 50 and buf.stats.lost == 1
    while rows := buf.peek(100):
        buf.ack(rows)
    assert buf.stats.delivered == held
    assert buf.append([("next", b"z" * 1000)]) == 1 and buf.writable
    assert [t for _, t, _ in buf.peek(10)] == ["next"]
    buf.close()


def test_refuse_newest_on_a_full_disk_counts_lost_apart_from_refused(small_disk: Path) -> None:
    buf = DiskBuffer(small_disk / "b.sqlite", max_rows=5, max_bytes=1 << 20, overflow="refuse_newest").open()
    assert buf.append([(f"t{i}", b"x") for i in range(3)]) == 3
    filler = fill(small_disk)
    assert buf.append([(f"u{i}", b"y" * 4096) for i in range(4)]) == 0
    assert buf.stats.refused == 2 and buf.stats.lost == 2 and len(buf) == 3
    filler.unlink()
    assert buf.append([("v", b"z")]) == 1 and len(buf) == 4
    buf.close()


async def test_egress_on_a_full_disk_keeps_delivering_and_recovers_by_itself(
    small_disk: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO)
    hook = WebhookPlatform(status=503)  # away
    config = f"""
        connectors:
          - {{type: sim, fleet: a, robots: 5, rate: 50}}
        platforms:
          - id: dash
            egress:
              type: webhook
              url: {hook.url}
              backoff: {{initial: 0.05, maximum: 0.1}}
              buffer: {{path: {small_disk}/dash.sqlite, flush_interval: 0.02}}
    """
    encoded = 0

    def count(key: str, model: Any, data: bytes) -> None:
        nonlocal encoded
        encoded += key.endswith(("/state", "/presence"))

    try:
        async with running_gateway(config) as gw:
            egress = gw.extensions[0]
            buf = egress.buffer
            gw.contexts["sim"].on_publish.append(count)  # no await since the baseline: it is exact
            baseline = buf.stats.appended + buf.stats.lost + len(egress._pending)
            await wait_until(lambda: len(buf) > 50, message="rows held while the platform is away")
            filler = fill(small_disk, leave=150_000)
            await wait_until(lambda: buf.stats.lost > 200, message="writes fail and are counted")
            held = len(buf)
            hook.status = 204  # the platform returns while the disk is still full
            await wait_until(lambda: buf.stats.delivered >= held and len(buf) == 0, message="held rows delivered")
            filler.unlink()
            await wait_until(lambda: buf.writable and buf.stats.appended > held + 100, message="writes again")
            appended = buf.stats.appended
            await wait_until(lambda: buf.stats.delivered >= appended, message="new rows delivered")
        stats = buf.stats
        assert baseline + encoded == stats.appended + stats.lost  # every message is written or counted lost
        assert stats.dropped == 0 and stats.refused == 0
        assert len(hook.messages) >= stats.delivered  # what was delivered reached the platform
        for robot in range(5):
            # as times: a stamp on a whole second is written without its fraction ("...:54Z") and sorts wrong as text
            stamps = [
                datetime.fromisoformat(m["data"]["timestamp"])
                for m in hook.messages
                if m["key"] == keys.state("a", f"sim-{robot}")
            ]
            assert stamps == sorted(stamps) and len(stamps) > 20  # in order
        changes = state_changes(caplog.records)
        assert len(changes) == 2, changes  # one line per change of state, not one per flush
        assert not [r for r in caplog.records if r.exc_info and r.name.startswith("fleetmesh")]
    finally:
        hook.close()
