"""Routing benchmark: 1,000 simulated robots at 5 Hz through one gateway to three subscriber processes.

Two phases in one run, each sustained for ``--duration`` seconds after a warm-up:

* gateway: ``python -m fleetmesh.gateway.cli run`` with the built-in sim connector
  (1,000 robots x 5 Hz = 5,000 states/s: mapping, validation, JSON, the advanced
  publisher with its cache, the last-value cache), three subscribers in their
  own processes.
* raw: one process putting the same number of ~same-size JSON documents on
  1,000 keys in the same bursts with plain ``session.put``, to the same three
  subscribers.

Each subscriber times every sample (receive time minus the timestamp in the
payload: the gateway's is set when the state is validated, the raw one just
before the put). Printed: per phase p50/p99/max latency, messages received by
each subscriber against messages published in the window (from the gateway's
stats; the raw publisher counts its own), the gateway's RSS, and the ratios.
Targets: gateway p99 < 50 ms, no loss.

    uv run python bench/routing.py [--quick] [--robots N] [--rate HZ] [--duration S]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import zenoh

from fleetmesh.gateway.testing import free_port

STATES = "fleetmesh/robot/*/*/state"
RAW = "bench/raw/*/*/state"


def _session(endpoint: str) -> zenoh.Session:
    conf = {
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


def sequence(doc: dict[str, Any]) -> int:
    """A state's number in its robot's sequence: the raw side sends it; a sim robot's battery drops by exactly
    0.001 % per state from ``100 - (index % 7) * 5`` (see :class:`fleetmesh.gateway.engine.sim.SimRobot`)."""
    if "seq" in doc["extra"]:
        return int(doc["extra"]["seq"])
    index = int(doc["robot_id"].rsplit("-", 1)[1])
    return round(((1.0 - (index % 7) * 0.05) * 100.0 - doc["battery"]["percent"]) / 0.001)


def subscriber(endpoint: str, keyexpr: str, window: Any, done: Any, ready: Any, result: Any) -> None:
    """Own process: count and time every sample while the window is open."""
    session = _session(endpoint)
    lat: list[float] = []
    count = [0]
    seqs: dict[str, list[int]] = {}
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        now = time.time()
        if not window.is_set():
            return
        doc = json.loads(sample.payload.to_bytes())
        sent = datetime.fromisoformat(doc["timestamp"]).timestamp()
        with lock:
            count[0] += 1
            lat.append((now - sent) * 1000.0)
            seqs.setdefault(doc["robot_id"], []).append(sequence(doc))

    sub = session.declare_subscriber(keyexpr, on_sample)
    ready.set()
    done.wait()
    time.sleep(0.3)
    sub.undeclare()
    session.close()
    gaps = sum(max(v) - min(v) + 1 - len(set(v)) for v in seqs.values())
    result.put({"n": count[0], "latency_ms": lat, "gaps": gaps, "robots": len(seqs)})


def raw_publisher(endpoint: str, robots: int, rate: float, stop: Any, window: Any, result: Any) -> None:
    """Own process: ``robots`` keys at ``rate`` Hz, in one burst per tick like the sim connector."""
    session = zenoh.open(
        zenoh.Config.from_json5(
            json.dumps(
                {
                    "mode": "router",
                    "listen": {"endpoints": [endpoint]},
                    "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                }
            )
        )
    )
    keys = [f"bench/raw/sim/sim-{i}/state" for i in range(robots)]
    base = {
        "schema_version": "1.0",
        "fleet": "sim",
        "pose": {"x": 1.2345, "y": -0.5, "theta": 1.57},
        "velocity": {"linear": 0.5, "lateral": 0.0, "angular": 0.0},
        "battery": {"percent": 87.5, "charging": False},
        "operational_state": "moving",
        "errors": [],
        "task_id": "job-1",
        "extra": {},
    }
    sent = 0
    period = 1.0 / rate
    start = time.monotonic()
    tick = 0
    while not stop.is_set():
        for i, key in enumerate(keys):
            doc = dict(base, robot_id=f"sim-{i}", timestamp=datetime.now(UTC).isoformat(), extra={"seq": tick})
            session.put(key, json.dumps(doc), congestion_control=zenoh.CongestionControl.BLOCK)
            if window.is_set():
                sent += 1
        tick += 1
        time.sleep(max(0.0, start + tick * period - time.monotonic()))
    session.close()
    result.put(sent)


def _wait_port(port: int, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return
        except OSError:
            time.sleep(0.1)
    raise RuntimeError(f"nothing listens on {port} after {timeout} s")


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _published(session: zenoh.Session, gateway_id: str) -> int:
    for reply in session.get(f"fleetmesh/gateway/{gateway_id}/stats", timeout=5):
        if reply.ok is not None:
            return int(json.loads(reply.ok.payload.to_bytes())["connectors"]["sim"]["normalized"])
    raise RuntimeError("the gateway's stats did not answer")


def _pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    values = sorted(values)
    return values[min(len(values) - 1, int(q * len(values)))]


def run_phase(name: str, args: argparse.Namespace) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    window, done, stop = ctx.Event(), ctx.Event(), ctx.Event()
    results: Any = ctx.Queue()
    pub_result: Any = ctx.Queue()
    procs: list[Any] = []
    pub: Any = None
    gateway: subprocess.Popen[bytes] | None = None
    rss = float("nan")
    tmp = tempfile.TemporaryDirectory(prefix="fleetmesh-bench-")
    try:
        if name == "gateway":
            cfg = Path(tmp.name) / "gw.yaml"
            cfg.write_text(
                "gateway: {id: bench, log_level: error}\n"
                f"bus: {{mode: router, listen: [{endpoint}]}}\n"
                f"connectors:\n  - {{type: sim, name: sim, fleet: sim, robots: {args.robots}, rate: {args.rate}}}\n"
            )
            gateway = subprocess.Popen([sys.executable, "-m", "fleetmesh.gateway.cli", "run", str(cfg)])
            keyexpr = STATES
        else:
            pub = ctx.Process(target=raw_publisher, args=(endpoint, args.robots, args.rate, stop, window, pub_result))
            pub.start()
            keyexpr = RAW
        _wait_port(port)
        readies = []
        for _ in range(args.subscribers):
            ready = ctx.Event()
            p = ctx.Process(target=subscriber, args=(endpoint, keyexpr, window, done, ready, results))
            p.start()
            procs.append(p)
            readies.append(ready)
        for r in readies:
            r.wait(30)
        time.sleep(args.warmup)
        probe = _session(endpoint)
        before = _published(probe, "bench") if gateway else 0
        window.set()
        time.sleep(args.duration)
        window.clear()
        after = _published(probe, "bench") if gateway else 0
        if gateway is not None:
            rss = _rss_mb(gateway.pid)
        probe.close()
        stop.set()
        done.set()
        subs = [results.get(timeout=60) for _ in procs]
        published = after - before
        if name == "raw":
            published = pub_result.get(timeout=60)
            pub.join(10)
        for p in procs:
            p.join(10)
    finally:
        if gateway is not None:
            gateway.terminate()
            gateway.wait(20)
        for p in [*procs, pub]:
            if p is not None and p.is_alive():
                p.kill()
        tmp.cleanup()
    lat = [x for s in subs for x in s["latency_ms"]]
    return {
        "name": name,
        "published": published,
        "received": [s["n"] for s in subs],
        "p50": statistics.median(lat) if lat else float("nan"),
        "p99": _pct(lat, 0.99),
        "max": max(lat) if lat else float("nan"),
        "rss_mb": rss,
        "gaps": [s["gaps"] for s in subs],
        "robots": [s["robots"] for s in subs],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", type=int, default=1000)
    parser.add_argument("--rate", type=float, default=5.0, help="states per second per robot")
    parser.add_argument("--subscribers", type=int, default=3)
    parser.add_argument("--duration", type=float, default=25.0, help="seconds measured per phase")
    parser.add_argument("--warmup", type=float, default=3.0)
    parser.add_argument("--quick", action="store_true", help="8 s per phase")
    args = parser.parse_args()
    if args.quick:
        args.duration, args.warmup = 8.0, 2.0
    print(
        f"{args.robots} robots x {args.rate:g} Hz = {args.robots * args.rate:,.0f} msg/s to "
        f"{args.subscribers} subscriber processes, {args.duration:g} s per phase ({os.cpu_count()} cores)"
    )
    rows = [run_phase("gateway", args), run_phase("raw", args)]
    print(
        f"{'path':<9}{'published':>11}  {'received per subscriber':<26}{'p50 ms':>8}{'p99 ms':>9}{'max ms':>9}"
        f"{'RSS MB':>9}"
    )
    for r in rows:
        recv = "/".join(str(n) for n in r["received"])
        print(
            f"{r['name']:<9}{r['published']:>11,}  {recv:<26}{r['p50']:>8.2f}{r['p99']:>9.2f}{r['max']:>9.1f}"
            f"{r['rss_mb']:>9.1f}"
        )
    gw, raw = rows
    max(gw["gaps"])
    print(
        f"gateway p99 {gw['p99']:.2f} ms (target < 50 ms); p99 ratio gateway/raw {gw['p99'] / raw['p99']:.2f}x; "
        f"throughput ratio {min(gw['received']) / max(1, min(raw['received'])):.2f}x; "
        f"gateway RSS {gw['rss_mb']:.0f} MB; lost (sequence gaps per subscriber): gateway {gw['gaps']}, "
        f"raw {raw['gaps']}; robots seen {gw['robots']}"
    )


if __name__ == "__main__":
    main()
