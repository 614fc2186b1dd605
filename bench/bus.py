"""Bus benchmark: raw Zenoh against the gateway's whole path, in one run.

* raw: a ~200-byte JSON document put on Zenoh; a subscriber in another process
  parses it with ``json.loads`` (and validates nothing).
* raw+model: the same, the subscriber validating the document into a pydantic
  model of it (finite numbers, no unknown fields): what a consumer that gets a
  checked, typed message needs on raw Zenoh.
* gateway: the same vendor document through the gateway's path: mapping,
  validation into RobotState, encoding, put (with the last-value cache and
  counters), and a subscriber in another process validating RobotState.

It prints throughput of each (messages received per second at the subscriber,
the best of ``--rounds`` alternating rounds), the ratios, and p50/p99 latency
at a paced 1,000 msg/s. The target ratio compares like with like: the gateway
against raw+model, both subscribers ending with a validated model (the ratio
against bare ``json.loads`` is printed too).
Targets: ratio >= 0.8, gateway p99 < 5 ms at 1,000 msg/s.

    uv run python bench/bus.py [--quick] [--count N]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import statistics
import time
from typing import Any

import zenoh
from pydantic import BaseModel, ConfigDict

from fleetmesh.gateway.configmodels import BusConfig, GatewaySection
from fleetmesh.gateway.contracts.connector import ConnectorContext
from fleetmesh.gateway.engine.sim import SIM_MAPPING, SimConfig, SimConnector
from fleetmesh.gateway.infra.bus import Bus
from fleetmesh.gateway.infra.counters import GatewayStats
from fleetmesh.gateway.infra.lvc import LastValueCache
from fleetmesh.gateway.testing import free_port
from fleetmesh.schemas import RobotState

RAW_KEY = "bench/raw"
MODES = ("raw", "raw+model", "gateway")


class _Raw(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class RawPos(_Raw):
    """The vendor document's position."""

    x_mm: float
    y_mm: float
    heading_deg: float


class RawDoc(_Raw):
    """The vendor document, as a raw Zenoh consumer would check it."""

    pos: RawPos
    speed_mm_s: float
    batt: float
    status: str
    job: str
    sent: int


def vendor_doc(i: int) -> dict[str, Any]:
    return {
        "pos": {"x_mm": 1234.5 + i % 100, "y_mm": -987.25, "heading_deg": 45.0 + i % 90},
        "speed_mm_s": 512.0,
        "batt": 0.875,
        "status": "RUNNING",
        "job": f"job-{i % 1000}",
        "sent": time.time_ns(),
    }


def subscriber(endpoint: str, keyexpr: str, mode: str, expected: int, ready: Any, result: Any) -> None:
    """Runs in its own process: count, decode and time every sample."""
    conf = {
        "mode": "peer",
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "listen": {"endpoints": [endpoint]},
    }
    session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    lat: list[float] = []
    state = {"n": 0, "first": 0.0, "last": 0.0}
    import threading

    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        now = time.time_ns()
        payload = sample.payload.to_bytes()
        if mode == "raw":
            sent = json.loads(payload)["sent"]
        elif mode == "raw+model":
            sent = RawDoc.model_validate_json(payload).sent
        else:
            sent = RobotState.model_validate_json(payload).extra["sent"]
        if state["n"] == 0:
            state["first"] = time.perf_counter()
        state["n"] += 1
        state["last"] = time.perf_counter()
        lat.append((now - sent) / 1e6)
        if state["n"] >= expected:
            done.set()

    sub = session.declare_subscriber(keyexpr, on_sample)
    ready.set()
    done.wait(timeout=120)
    sub.undeclare()
    session.close()
    result.put({"n": state["n"], "seconds": state["last"] - state["first"], "latency_ms": lat})


def run_side(mode: str, endpoint: str, count: int, rate: float | None) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    ready, result = ctx.Event(), ctx.Queue()
    keyexpr = "fleetmesh/robot/bench/*/state" if mode == "gateway" else RAW_KEY
    proc = ctx.Process(target=subscriber, args=(endpoint, keyexpr, mode, count, ready, result))
    proc.start()
    ready.wait(30)
    time.sleep(0.5)  # let the subscription propagate
    asyncio.run(publish(mode, endpoint, count, rate))
    out = result.get(timeout=150)
    proc.join(10)
    return out


async def publish(mode: str, endpoint: str, count: int, rate: float | None) -> None:
    async with Bus(BusConfig(listen=[], connect=[endpoint])) as bus:
        await asyncio.sleep(0.5)
        if mode != "gateway":

            def send(i: int) -> None:
                bus.put(RAW_KEY, json.dumps(vendor_doc(i)))
        else:
            mapping = {**SIM_MAPPING, "extra.sent": {"path": "sent"}}
            connector = SimConnector(SimConfig(type="sim", name="bench", fleet="bench", state=mapping))
            context = ConnectorContext(connector, bus, GatewayStats("bench"), GatewaySection(), LastValueCache(bus))
            robot = context.robot("r0")
            normalizer = connector.normalizer

            def send(i: int) -> None:
                robot.ingest(vendor_doc(i), state=normalizer)

        start = time.perf_counter()
        for i in range(count):
            send(i)
            if rate:
                delay = start + (i + 1) / rate - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)  # a tight pace: asyncio.sleep's granularity is too coarse at 1 kHz
        await asyncio.sleep(1.0)


def pct(values: list[float], q: int) -> float:
    return statistics.quantiles(values, n=100, method="inclusive")[q - 1] if len(values) > 1 else values[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--count", type=int, default=50_000, help="messages per throughput run")
    parser.add_argument("--paced", type=int, default=5_000, help="messages per latency run at 1,000 msg/s")
    parser.add_argument(
        "--rounds", type=int, default=3, help="throughput rounds per path, alternating; the best is kept"
    )
    parser.add_argument("--quick", action="store_true", help="short runs")
    args = parser.parse_args()
    if args.quick:
        args.count, args.paced = 10_000, 2_000
    # raw and gateway alternate, so that a burst of load elsewhere on the machine does not favour one of them
    best: dict[str, dict[str, Any]] = {}
    for _ in range(args.rounds):
        for mode in MODES:
            run = run_side(mode, f"tcp/127.0.0.1:{free_port()}", args.count, None)
            rate = run["n"] / run["seconds"] if run["seconds"] > 0 else 0.0
            if mode not in best or rate > best[mode]["rate"]:
                best[mode] = {**run, "rate": rate}
    rows = {}
    for mode in MODES:
        thr = best[mode]
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        lat = run_side(mode, endpoint, args.paced, 1000.0)
        rows[mode] = {
            "received": thr["n"],
            "sent": args.count,
            "msgs_per_s": thr["rate"] or float("nan"),
            "p50_ms": pct(lat["latency_ms"], 50),
            "p99_ms": pct(lat["latency_ms"], 99),
            "paced_received": lat["n"],
        }
    raw, model, gw = rows["raw"], rows["raw+model"], rows["gateway"]
    print(f"{'path':<11}{'msg/s':>11}{'recv/sent':>14}{'p50 ms':>10}{'p99 ms':>10}   (latency at 1,000 msg/s)")
    for name, r in rows.items():
        print(
            f"{name:<11}{r['msgs_per_s']:>11,.0f}{r['received']:>8}/{r['sent']:<6}{r['p50_ms']:>9.3f}"
            f"{r['p99_ms']:>10.3f}"
        )
    ratio = gw["msgs_per_s"] / model["msgs_per_s"]
    print(
        f"ratio gateway/raw throughput, both subscribers validating a model: {ratio:.2f}x (target >= 0.8x); "
        f"gateway p99 {gw['p99_ms']:.2f} ms (target < 5 ms)"
    )
    print(
        f"ratio gateway/raw json.loads (the raw subscriber validates nothing): "
        f"{gw['msgs_per_s'] / raw['msgs_per_s']:.2f}x"
    )


if __name__ == "__main__":
    main()
