"""Modbus benchmark: polls per second through fleetmesh against raw pymodbus reads, in the same run.

The simulated AGVs (examples/robots/modbus_agv.py) run in a subprocess on
127.0.0.1: ``--ports`` servers with ``--units`` AGVs each, answering at once
(``--latency 0``: the loopback worst case, where both sides are CPU-bound) and
after 1 ms (a PLC's response time). Phases, each polling every device back to
back for ``--duration`` seconds:

* ``raw``: the AGV-X profile's coalesced blocks read with ``AsyncModbusTcpClient``
  directly (one client per port, one task per device), nothing decoded;
* ``fleetmesh``: the full connector in a running gateway (``period: 0``): the same
  blocks, decoded, mapped to RobotState and Telemetry, published on Zenoh;
* ``per-field``: raw reads again, one request per field, to show what coalescing saves.

    uv run python bench/modbus.py            # ~90 s: 5 alternating rounds of 3 s phases, twice
    uv run python bench/modbus.py --quick    # ~25 s

The machine's load moves the absolute figures a lot; the phases alternate and
the ratio is the median of each round's ratio. Client CPU per poll is the
bench process's CPU time divided by polls (Zenoh's threads included).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from pymodbus.client import AsyncModbusTcpClient

from fleetmesh.connectors.modbus.blocks import Block
from fleetmesh.connectors.modbus.profile import load_profile_file
from fleetmesh.gateway.testing import free_port, running_gateway

REPO = Path(__file__).resolve().parents[1]
SIMULATOR = REPO / "examples" / "robots" / "modbus_agv.py"
PROFILE = REPO / "examples" / "configs" / "profiles" / "agv-x.yaml"
WATCHDOG = 30.0
"""Seconds past a phase's duration before it counts as hung."""
READERS = {
    "coils": "read_coils",
    "discrete_inputs": "read_discrete_inputs",
    "input_registers": "read_input_registers",
    "holding_registers": "read_holding_registers",
}


def free_ports(n: int) -> int:
    """A first port such that n consecutive ports look free."""
    while True:
        first = free_port()
        if first + n < 65535 and all(_free(first + i) for i in range(n)):
            return first


def _free(port: int) -> bool:
    import socket

    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


async def raw_phase(
    ports: list[int], units: int, blocks: list[tuple[str, int, int]], duration: float
) -> tuple[float, float]:
    """Polls per second reading ``blocks`` straight through pymodbus, and client CPU seconds per poll."""
    clients = [AsyncModbusTcpClient("127.0.0.1", port=p, timeout=2, retries=0, reconnect_delay=0) for p in ports]
    for c in clients:
        assert await c.connect(), "cannot connect to the simulator"
    polls = 0
    stop = time.monotonic() + duration

    async def device(client: AsyncModbusTcpClient, unit: int) -> None:
        nonlocal polls
        calls = [(getattr(client, READERS[t]), a, n) for t, a, n in blocks]
        while time.monotonic() < stop:
            for read, address, count in calls:
                rr = await read(address, count=count, device_id=unit)
                assert not rr.isError(), rr
            polls += 1

    start, cpu = time.monotonic(), time.process_time()
    try:
        async with asyncio.timeout(duration + WATCHDOG):
            await asyncio.gather(*(device(c, u) for c in clients for u in range(1, units + 1)))
    finally:
        for c in clients:
            c.close()
    elapsed, cpu = time.monotonic() - start, time.process_time() - cpu
    return polls / elapsed, cpu / max(polls, 1)


async def fleetmesh_phase(ports: list[int], units: int, duration: float) -> tuple[float, float, int]:
    """Polls per second through a running gateway, client CPU seconds per poll, messages published."""
    devices = "\n".join(
        f"      - {{id: agv-{p}-{u}, port: {p}, unit: {u}, profile: agv-x}}" for p in ports for u in range(1, units + 1)
    )
    yaml_text = f"""
gateway: {{id: bench-modbus, log_level: warning}}
connectors:
  - type: modbus
    fleet: bench
    period: 0
    timeout: 2
    profiles: {{agv-x: {PROFILE}}}
    devices:
{devices}
"""
    async with running_gateway(yaml_text) as gw:
        connector: Any = gw.connectors[0]  # a ModbusConnector
        stats = gw.stats
        deadline = time.monotonic() + 10
        while len(connector.devices) < len(ports) * units or not all(d.polls for d in connector.devices.values()):
            if time.monotonic() > deadline:
                raise RuntimeError("the gateway did not start polling")
            await asyncio.sleep(0.05)
        polls0 = sum(d.polls for d in connector.devices.values())
        normalized0 = stats.connector(connector.name).normalized
        start, cpu = time.monotonic(), time.process_time()
        await asyncio.sleep(duration)
        elapsed, cpu = time.monotonic() - start, time.process_time() - cpu
        polls = sum(d.polls for d in connector.devices.values()) - polls0
        published = stats.connector(connector.name).normalized - normalized0
        rejected = sum(stats.connector(connector.name).rejected.values())
        if rejected:
            raise RuntimeError(f"{rejected} rejects during the benchmark: {stats.connector(connector.name).last_error}")
    return polls / elapsed, cpu / max(polls, 1), published


def block_spans(blocks: tuple[Block, ...]) -> list[tuple[str, int, int]]:
    return [(b.table.value, b.address, b.count) for b in blocks]


async def regime(args: argparse.Namespace, latency_ms: float, per_field: bool) -> float:
    """One simulator (answering after ``latency_ms``), alternating rounds; returns the median ratio."""
    profile = load_profile_file(PROFILE)
    blocks = block_spans(profile.blocks)
    fields = [(f.table.value, f.address, f.size) for f in profile.fields.values()]
    first = free_ports(args.ports)
    ports = [first + i for i in range(args.ports)]
    sim = subprocess.Popen(
        [
            sys.executable,
            str(SIMULATOR),
            "--port",
            str(first),
            "--ports",
            str(args.ports),
            "--units",
            str(args.units),
            "--latency",
            str(latency_ms),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert sim.stdout is not None
        line = sim.stdout.readline()
        if "modbus AGV sim" not in line:
            raise RuntimeError(f"simulator did not start: {line!r}")
        print(f"\n== device response time {latency_ms:g} ms ==", flush=True)
        await raw_phase(ports, args.units, blocks, 1.0)  # warm up the simulator
        raw: list[tuple[float, float]] = []
        ours: list[tuple[float, float]] = []
        published = 0
        for r in range(args.rounds):
            raw.append(await raw_phase(ports, args.units, blocks, args.duration))
            async with asyncio.timeout(args.duration + WATCHDOG):
                rate, cpu, pub = await fleetmesh_phase(ports, args.units, args.duration)
            ours.append((rate, cpu))
            published += pub
            print(
                f"round {r + 1}: raw {raw[-1][0]:7.0f} polls/s   fleetmesh {rate:7.0f} polls/s   "
                f"ratio {rate / raw[-1][0]:.2f}",
                flush=True,
            )
        raw_rate = statistics.median(r for r, _ in raw)
        our_rate = statistics.median(r for r, _ in ours)
        ratio = statistics.median(o / r for (o, _), (r, _) in zip(ours, raw, strict=True))
        rows = [
            ("raw pymodbus (blocks)", raw_rate, len(blocks), statistics.median(c for _, c in raw)),
            ("fleetmesh connector", our_rate, len(blocks), statistics.median(c for _, c in ours)),
        ]
        if per_field:
            rate, cpu = await raw_phase(ports, args.units, fields, args.duration)
            rows.append(("raw pymodbus (per field)", rate, len(fields), cpu))
        print(f"{'path':<26}{'polls/s':>9}{'requests/s':>12}{'req/poll':>10}{'client CPU/poll':>17}")
        for name, rate, req, cpu in rows:
            print(f"{name:<26}{rate:>9.0f}{rate * req:>12.0f}{req:>10}{cpu * 1e6:>14.0f} us")
        verdict = "meets" if ratio >= 0.9 else "misses"
        print(
            f"ratio fleetmesh / raw (median of rounds): {ratio:.2f}, {verdict} the 0.9 target; "
            f"{published} messages published"
        )
        if per_field:
            print(f"coalescing: {raw_rate / rows[2][1]:.1f}x the polls/s of one request per field")
        return ratio
    finally:
        sim.terminate()
        sim.wait(10)


async def run(args: argparse.Namespace) -> int:
    profile = load_profile_file(PROFILE)
    blocks = block_spans(profile.blocks)
    print(
        f"devices: {args.ports * args.units} ({args.ports} ports x {args.units} units), {len(profile.fields)} "
        f"fields, {len(blocks)} requests per poll (uncoalesced: {len(profile.fields)})"
    )
    print(f"blocks: {', '.join(f'{t} {a}..{a + c - 1}' for t, a, c in blocks)}")
    ratios = []
    for i, latency in enumerate(args.latency):
        ratios.append(await regime(args, latency, per_field=i == 0))
    print("\nsummary: " + ", ".join(f"{lat:g} ms -> {r:.2f}" for lat, r in zip(args.latency, ratios, strict=True)))
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--ports", type=int, default=2, help="simulator servers (ports)")
    p.add_argument("--units", type=int, default=4, help="AGVs per server (unit ids)")
    p.add_argument("--duration", type=float, default=3.0, help="seconds per phase")
    p.add_argument("--rounds", type=int, default=5, help="alternating raw/fleetmesh rounds (medians reported)")
    p.add_argument(
        "--latency",
        type=float,
        nargs="+",
        default=[0.0, 1.0],
        help="device response times to run, ms (default: 0 and 1)",
    )
    p.add_argument("--quick", action="store_true", help="~25 s: 2 s phases, two rounds")
    args = p.parse_args()
    if args.quick:
        args.duration, args.rounds = 2.0, 2
    logging.basicConfig(level=logging.ERROR)
    return asyncio.run(run(args))


if __name__ == "__main__":
    raise SystemExit(main())
