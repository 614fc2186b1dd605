"""How many robots one gateway polls at 2 Hz, against raw ``requests`` polling the same simulator.

    uv run python bench/rest.py            # ladder of robot counts, ~90 s
    uv run python bench/rest.py --quick    # 200 robots only, ~20 s

The simulator (examples/robots/rest_robot.py) runs as a separate process on the
same 2 cores, serving every robot on one port with basic auth. For each robot
count, two pollers run in turn for the same window:

* raw: ``requests.Session`` per robot, threads each polling their share of the
  robots on a 2 Hz schedule, ``.json()`` on each answer: a hand-written poller;
* fleetmesh: a gateway with the rest connector (the examples/configs/mir.yaml
  mapping: JSON, mapping, validation, publish on the Zenoh bus).

It prints the poll rate asked and achieved, the CPU each poller spends per poll,
the fleetmesh/raw ratio, and the most robots the gateway held at >= 95 % of the
asked rate. Loopback only; bounded in time.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import copy
import logging
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import requests
import yaml

from fleetmesh.gateway.testing import free_port, running_gateway

REPO = Path(__file__).resolve().parents[1]
SIMULATOR = REPO / "examples" / "robots" / "rest_robot.py"
EXAMPLE = REPO / "examples" / "configs" / "mir.yaml"
PASSWORD = "bench-password"
RATE = 2.0
HELD = 0.95


@dataclass
class Result:
    robots: int
    asked: float
    achieved: float
    cpu_us: float
    failed: int

    @property
    def held(self) -> bool:
        return self.achieved >= HELD * self.asked


def cpu() -> float:
    t = os.times()
    return t.user + t.system


def start_simulator(robots: int) -> tuple[subprocess.Popen[str], int]:
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, str(SIMULATOR), "--port", str(port), "--robots", str(robots), "--password", PASSWORD],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if "rest_robot:" not in line:
        raise RuntimeError(f"simulator did not start: {line!r}")
    return proc, port


def raw_poll(port: int, robots: int, workers: int, warmup: float, window: float) -> Result:
    """Hand-written requests poller: ``workers`` threads, each with its share of the robots."""
    auth = "Basic " + base64.b64encode(f"admin:{PASSWORD}".encode()).decode()
    stop = threading.Event()
    counts = [0] * workers
    failures = [0] * workers
    period = 1.0 / RATE

    def worker(w: int) -> None:
        mine = list(range(1 + w, robots + 1, workers))
        sessions = {n: requests.Session() for n in mine}
        for s in sessions.values():
            s.headers["Authorization"] = auth
        start = time.monotonic() + period * w / workers
        tick = 0
        while not stop.is_set():
            for n in mine:
                try:
                    r = sessions[n].get(f"http://127.0.0.1:{port}/robots/{n}/api/v2.0.0/status", timeout=(2, 5))
                    r.raise_for_status()
                    r.json()
                    counts[w] += 1
                except (requests.RequestException, ValueError):
                    failures[w] += 1
                if stop.is_set():
                    break
            tick += 1
            delay = start + tick * period - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            else:
                tick += int(-delay / period)
        for s in sessions.values():
            s.close()

    threads = [threading.Thread(target=worker, args=(w,), daemon=True) for w in range(workers)]
    for t in threads:
        t.start()
    time.sleep(warmup)
    c0, n0, f0, t0 = cpu(), sum(counts), sum(failures), time.monotonic()
    time.sleep(window)
    c1, n1, f1, t1 = cpu(), sum(counts), sum(failures), time.monotonic()
    stop.set()
    for t in threads:
        t.join(10)
    polls = n1 - n0
    return Result(robots, robots * RATE, polls / (t1 - t0), (c1 - c0) / max(polls, 1) * 1e6, f1 - f0)


def gateway_yaml(port: int, robots: int, workers: int | None) -> str:
    block = copy.deepcopy(yaml.safe_load(EXAMPLE.read_text())["connectors"][0])
    block["base_url"] = f"http://127.0.0.1:{port}/robots/${{n}}"
    block["robots"] = {"count": robots, "id": "mir-${n}"}
    block["endpoints"][0]["period"] = 1.0 / RATE
    if workers:
        block["workers"] = workers
    return yaml.safe_dump({"gateway": {"id": "bench", "log_level": "warning"}, "connectors": [block]}, sort_keys=False)


async def gateway_poll(port: int, robots: int, workers: int | None, warmup: float, window: float) -> Result:
    os.environ["MIR_PASSWORD"] = PASSWORD
    async with running_gateway(gateway_yaml(port, robots, workers)) as gw:
        connector = gw.connectors[0]
        await asyncio.sleep(warmup)
        stats = connector.stats  # type: ignore[attr-defined]
        c0, n0, f0, t0 = cpu(), stats.ok, stats.failed, time.monotonic()
        await asyncio.sleep(window)
        c1, n1, f1, t1 = cpu(), stats.ok, stats.failed, time.monotonic()
        published = gw.stats.connectors[connector.name].normalized
        assert published >= n1 or n1 == 0, "polls were not published"
    polls = n1 - n0
    return Result(robots, robots * RATE, polls / (t1 - t0), (c1 - c0) / max(polls, 1) * 1e6, f1 - f0)


def row(label: str, r: Result) -> str:
    return (
        f"{label:<10} {r.robots:>6} {r.asked:>8.0f} {r.achieved:>9.1f} {100 * r.achieved / r.asked:>6.1f}% "
        f"{r.cpu_us:>9.0f} {r.failed:>6}"
    )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="200 robots only (~20 s)")
    p.add_argument("--robots", type=int, nargs="*", help="robot counts to try (default 100 200 400 600)")
    p.add_argument("--window", type=float, default=None, help="seconds measured per run")
    p.add_argument("--workers", type=int, default=None, help="HTTP threads for both pollers (default: the connector's)")
    args = p.parse_args()
    logging.basicConfig(level=logging.ERROR)
    counts = args.robots or ([200] if args.quick else [100, 200, 400, 600])
    window = args.window or (5.0 if args.quick else 7.0)
    warmup = 1.5 if args.quick else 2.0
    from fleetmesh.connectors.rest.connector import default_workers

    print(
        f"rest poll benchmark: {os.cpu_count()} cores, {RATE:g} Hz per robot, simulator in its own process, "
        f"{window:g} s windows"
    )
    print(f"{'poller':<10} {'robots':>6} {'asked/s':>8} {'achieved':>9} {'rate':>7} {'cpu us/poll':>9} {'failed':>6}")
    best = 0
    ratios = []
    for n in counts:
        workers = args.workers or default_workers(n)
        proc, port = start_simulator(n)
        try:
            raw = raw_poll(port, n, workers, warmup, window)
            ours = asyncio.run(gateway_poll(port, n, args.workers, warmup, window))
        finally:
            proc.terminate()
            proc.wait(10)
        print(row("raw", raw))
        print(row("fleetmesh", ours))
        ratio = ours.achieved / raw.achieved if raw.achieved else float("nan")
        cpu_ratio = ours.cpu_us / raw.cpu_us if raw.cpu_us else float("nan")
        ratios.append(ratio)
        print(f"{'':<10} fleetmesh/raw: rate x{ratio:.2f}, cpu per poll x{cpu_ratio:.2f}")
        if ours.held:
            best = max(best, n)
    print(
        f"\nmost robots held at >= {HELD:.0%} of {RATE:g} Hz by one gateway: {best or 'none of those tried'}"
        f" (target 200: {'met' if best >= 200 else 'NOT met'})"
    )
    print(f"fleetmesh/raw achieved-rate ratio: {', '.join(f'{r:.2f}' for r in ratios)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
