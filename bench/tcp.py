"""TCP line throughput: ARCL-style lines -> fleetmesh tcp connector -> Zenoh bus, against a raw asyncio reader.

A separate process serves the same stream to every connection: ``--lines``
ARCL status lines (``Status:``, ``StateOfCharge:``, ``Location:``,
``LocalizationScore:``) written as fast as the socket takes them. In the same
run, three readers consume it, each timed from the connection to its last line
(they take turns, round after round, so that on a shared machine each sees the
same spells of load; the best round of each is kept):

* raw: ``asyncio.open_connection`` + ``reader.readline()``, counting lines;
* framer: the connector's bounded LineReader alone (``max_length`` 4096);
* connector: the gateway's tcp connector with examples/configs/arcl.yaml's
  patterns: every line matched, mapped (mm -> m, deg -> rad, percent),
  merged into the robot's state, validated and published on the Zenoh bus
  (timed until the connector has handled every line), once with one state
  per line (``coalesce: false``) and once with the default, one state per
  read (the lines that arrived together). Target: the default at >= 0.5x raw.

The four lines repeat, as a status stream's do, so the connector maps each
distinct line once and then looks it up (its LineMapper); a last row serves a
stream whose every ``Location:`` and ``StateOfCharge:`` line is new (half the
lines mapped afresh), the default connector against raw readline on it.

    uv run python bench/tcp.py            # about a minute
    uv run python bench/tcp.py --quick    # about 20 s
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parents[1]
LINES = [
    b"Status: Going to goal_3\r\n",
    b"StateOfCharge: 87.5\r\n",
    b"Location: 1200 -3400 92\r\n",
    b"LocalizationScore: 0.953\r\n",
]


# --------------------------------------------------------------------------- the line source (child process)


def distinct_line(i: int) -> bytes:
    """Line ``i`` of the stream whose every Location and StateOfCharge line is new."""
    kind = i % len(LINES)
    if kind == 1:
        return f"StateOfCharge: {i % 100000 / 1000:.3f}\r\n".encode()
    if kind == 2:
        return f"Location: {i} {-i // 2} {i % 360}\r\n".encode()
    return LINES[kind]


async def _serve(count: int, distinct: bool) -> None:
    payload = b"".join(distinct_line(i) if distinct else LINES[i % len(LINES)] for i in range(count))

    async def flood(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(payload)
        await writer.drain()
        await reader.read()  # until the reader hangs up
        writer.close()

    server = await asyncio.start_server(flood, "127.0.0.1", 0)
    print(json.dumps({"port": server.sockets[0].getsockname()[1]}), flush=True)
    await server.serve_forever()


# --------------------------------------------------------------------------- readers


async def raw_reader(port: int, count: int) -> float:
    """Lines per second through asyncio's own readline."""
    start = time.perf_counter()
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    for _ in range(count):
        if not await reader.readline():
            raise RuntimeError("stream ended early")
    elapsed = time.perf_counter() - start
    writer.close()
    return count / elapsed


async def framer_reader(port: int, count: int) -> float:
    """Lines per second through the connector's LineReader alone."""
    from fleetmesh.connectors.tcp.config import LineFraming
    from fleetmesh.connectors.tcp.framing import LineReader

    start = time.perf_counter()
    stream, writer = await asyncio.open_connection("127.0.0.1", port)
    reader = LineReader(stream, LineFraming(max_length=4096), lambda category, detail: None)
    for _ in range(count):
        await reader.read()
    elapsed = time.perf_counter() - start
    writer.close()
    return count / elapsed


def connector_block(port: int) -> dict[str, Any]:
    block = yaml.safe_load((REPO / "examples" / "configs" / "arcl.yaml").read_text())["connectors"][0]
    block.update(
        name="bench",
        fleet="bench",
        robots=[{"id": "r1", "host": "127.0.0.1", "port": port}],
        poll=[],
        session={"keepalive": {"tcp": True}},
    )
    return block


async def connector_reader(port: int, count: int, coalesce: bool) -> tuple[float, float, int]:
    """Lines and states per second through the gateway's tcp connector, until every line is handled."""
    from fleetmesh.gateway.testing import running_gateway

    block = {**connector_block(port), "coalesce": coalesce}
    text = yaml.safe_dump({"gateway": {"id": "bench-tcp"}, "connectors": [block]})
    async with running_gateway(text) as gw:
        connector = gw.connectors[0]
        counters = gw.stats.connector("bench")
        start = time.perf_counter()
        deadline = start + 300
        while (session := connector.sessions.get("r1")) is None or session.frames < count:  # type: ignore[attr-defined]
            if time.perf_counter() > deadline:
                raise RuntimeError(f"only {session.frames if session else 0} of {count} lines handled")
            await asyncio.sleep(0.001)
        elapsed = time.perf_counter() - start
        rejected = sum(counters.rejected.values())
        published = counters.normalized
    return count / elapsed, published / elapsed, rejected


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer lines and rounds (about 20 s)")
    p.add_argument("--lines", type=int, default=None, help="lines per run (default 200000, quick 50000)")
    p.add_argument("--rounds", type=int, default=None, help="rounds per reader; the best is kept (default 3)")
    p.add_argument("--serve", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--distinct", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.serve is not None:
        asyncio.run(_serve(args.serve, args.distinct))
        return 0
    count = args.lines or (50_000 if args.quick else 200_000)
    rounds = args.rounds or (2 if args.quick else 3)
    sources = [
        subprocess.Popen([sys.executable, __file__, "--serve", str(count), *flag], stdout=subprocess.PIPE, text=True)
        for flag in ([], ["--distinct"])
    ]
    try:
        port, distinct = (json.loads(s.stdout.readline())["port"] for s in sources if s.stdout is not None)
        return asyncio.run(_run(port, distinct, count, rounds))
    finally:
        for source in sources:
            source.terminate()
            source.wait(10)


async def _run(port: int, distinct: int, count: int, rounds: int) -> int:
    import logging

    logging.basicConfig(level=logging.WARNING)
    # the readers take turns, round after round: on a shared machine each sees the same spells of load
    readers: dict[str, Callable[[], Awaitable[tuple[float, ...]]]] = {
        "raw": lambda: _rate(raw_reader(port, count)),
        "framer": lambda: _rate(framer_reader(port, count)),
        "per line": lambda: connector_reader(port, count, False),
        "per read": lambda: connector_reader(port, count, True),
        "raw, new lines": lambda: _rate(raw_reader(distinct, count)),
        "per read, new lines": lambda: connector_reader(distinct, count, True),
    }
    results: dict[str, list[tuple[float, ...]]] = {name: [] for name in readers}
    for _ in range(rounds):
        for name, reader in readers.items():
            results[name].append(await reader())
    best = {name: max(runs) for name, runs in results.items()}
    rejected = {name: sum(int(r[2]) for r in runs if len(r) > 2) for name, runs in results.items()}
    raw = best["raw"][0]
    print(f"tcp lines, {count} ARCL status lines per run, best of {rounds} (loopback, the readers taking turns)")
    print(f"  {'raw asyncio readline':<46}{raw:10,.0f} lines/s")
    print(
        f"  {'fleetmesh LineReader alone':<46}{best['framer'][0]:10,.0f} lines/s   {best['framer'][0] / raw:5.2f}x raw"
    )
    for name, label in (("per line", "one state per line"), ("per read", "one state per read (default)")):
        lines, states, _ = best[name]
        print(
            f"  {'tcp connector, ' + label:<46}{lines:10,.0f} lines/s   {lines / raw:5.2f}x raw   "
            f"({states:,.0f} states/s on Zenoh, {rejected[name]} rejected)"
        )
    raw, lines = best["raw, new lines"][0], best["per read, new lines"][0]
    print(
        f"  every Location and StateOfCharge line new: raw {raw:,.0f} lines/s, default connector "
        f"{lines:,.0f} lines/s   {lines / raw:5.2f}x raw   ({rejected['per read, new lines']} rejected)"
    )
    return 0


async def _rate(reader: Awaitable[float]) -> tuple[float]:
    return (await reader,)


if __name__ == "__main__":
    raise SystemExit(main())
