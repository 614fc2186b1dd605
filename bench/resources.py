"""What a gateway costs: its memory (RSS) and CPU per 100 robots of each protocol, at their typical rates.

    uv run python bench/resources.py            # 100 and 300 robots of each protocol, ~4 min
    uv run python bench/resources.py --quick    # 100 robots of each, ~1.5 min

For each protocol, the robots are the example simulators of examples/robots/
(all of one protocol in one process of their own), and the gateway is a
``fleetmesh run`` process of its own with the connector of the matching
examples/configs/ file, its robots multiplied; nothing else runs in the gateway
process, so its RSS and CPU (from /proc) are the gateway's alone:

========  =========================================  ====================
protocol  robots                                     rate per robot
========  =========================================  ====================
sim       the built-in sim connector                 2 states/s
rest      rest_robot.py, one port, basic auth        2 polls/s (mir.yaml)
mqtt      vda5050_agv.py on Mosquitto                1 state/s (VDA 5050)
tcp       arcl_robot.py robots, one port each        1 status poll/s (arcl.yaml: 5 lines)
modbus    modbus_agv.py, 10 AGVs per port            5 polls/s (modbus_agv.yaml)
========  =========================================  ====================

After a warm-up, CPU is measured over a window and RSS at its end; the
gateway's own /metrics (``fleetmesh_connector_*``) confirm that every robot was
online and how many messages it took. "idle" is a gateway with no connector;
"per 100" is (RSS - idle RSS) and CPU, divided by the robots, times 100. The
machine's load moves the CPU figures; RSS is steadier.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import copy
import json
import os
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from prometheus_client.parser import text_string_to_metric_families

from fleetmesh.gateway.testing import free_port, import_script

REPO = Path(__file__).resolve().parents[1]
ROBOTS = REPO / "examples" / "robots"
CONFIGS = REPO / "examples" / "configs"
PASSWORD = "bench-password"
TICK = os.sysconf("SC_CLK_TCK")


@dataclass
class Sample:
    protocol: str
    robots: int
    rate: float
    online: int
    messages: float
    rss: float
    cpu: float

    def row(self, idle: Sample | None) -> str:
        per = ""
        if idle is not None and self.robots:
            per = f"{(self.rss - idle.rss) / self.robots * 100:>10.1f} {self.cpu / self.robots * 100:>10.1f}"
        return (
            f"{self.protocol:<8} {self.robots:>6} {self.rate:>8g} {self.online:>6} {self.robots * self.rate:>8.0f} "
            f"{self.messages:>9.0f} "
            f"{self.rss:>8.1f} {self.cpu:>7.1f} {per}"
        )


HEADER = (
    f"{'protocol':<8} {'robots':>6} {'Hz/robot':>8} {'online':>6} {'asked/s':>8} {'msgs in/s':>9} {'RSS MiB':>8} "
    f"{'CPU %':>7} {'MiB/100':>10} {'CPU%/100':>10}"
)


# --------------------------------------------------------------------------- the gateway process


def proc_rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def proc_cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK  # utime, stime


def scrape(port: int) -> dict[str, float]:
    """``name{labels}`` -> value, of the fleetmesh_connector_* samples summed over connectors."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as resp:
        text = resp.read().decode()
    out: dict[str, float] = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            if s.name.startswith("fleetmesh_connector_"):
                out[s.name] = out.get(s.name, 0.0) + s.value
    return out


@contextlib.contextmanager
def gateway(connectors: list[dict[str, Any]], workdir: Path, env: dict[str, str]) -> Iterator[tuple[int, int]]:
    """A ``fleetmesh run`` process; yields its pid and metrics port once it is ready."""
    port = free_port()
    config = {
        "gateway": {"id": "bench-resources", "log_level": "warning"},
        "bus": {"listen": [f"tcp/127.0.0.1:{free_port()}"]},
        "metrics": {"listen": f"127.0.0.1:{port}"},
        "connectors": connectors,
    }
    path = workdir / "gateway.yaml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    logfile = workdir / "gateway.log"  # a file, not a pipe nobody reads while it runs
    with logfile.open("w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "fleetmesh.gateway.cli", "run", str(path)],
            env={**os.environ, **env},
            stderr=log,
            text=True,
        )
    with running(proc):
        deadline = time.monotonic() + 60
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"the gateway exited: {logfile.read_text()[-2000:]}")
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=2) as resp:
                    if resp.status == 200:
                        break
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("the gateway did not get ready")
            time.sleep(0.2)
        yield proc.pid, port


def measure(
    protocol: str,
    robots: int,
    rate: float,
    connectors: list[dict[str, Any]],
    env: dict[str, str],
    warmup: float,
    window: float,
) -> Sample:
    with tempfile.TemporaryDirectory() as tmp, gateway(connectors, Path(tmp), env) as (pid, port):
        deadline = time.monotonic() + 60
        while robots and scrape(port).get("fleetmesh_connector_robots_online", 0) < robots:
            if time.monotonic() > deadline:
                break  # reported as fewer online
            time.sleep(0.5)
        time.sleep(warmup)
        m0, c0, t0 = scrape(port), proc_cpu_seconds(pid), time.monotonic()
        time.sleep(window)
        m1, c1, t1 = scrape(port), proc_cpu_seconds(pid), time.monotonic()
        rss = proc_rss_mib(pid)
    key = "fleetmesh_connector_messages_received_total"
    return Sample(
        protocol,
        robots,
        rate,
        int(m1.get("fleetmesh_connector_robots_online", 0)),
        (m1.get(key, 0) - m0.get(key, 0)) / (t1 - t0),
        rss,
        (c1 - c0) / (t1 - t0) * 100,
    )


# --------------------------------------------------------------------------- the robots of each protocol


def _spawn(args: list[str], ready: str, env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, *args], stdout=subprocess.PIPE, text=True, env={**os.environ, **(env or {})}
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if ready not in line:
        proc.kill()
        raise RuntimeError(f"{args[0]} did not start: {line!r}")
    return proc


@contextlib.contextmanager
def running(proc: subprocess.Popen[str]) -> Iterator[subprocess.Popen[str]]:
    try:
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()


def example_connector(name: str) -> dict[str, Any]:
    return copy.deepcopy(yaml.safe_load((CONFIGS / name).read_text())["connectors"][0])


def bench_sim(n: int, measure_: Callable[..., Sample]) -> Sample:
    block = {"type": "sim", "fleet": "sim", "robots": n, "rate": 2.0}
    return measure_("sim", n, 2.0, [block], {})


def bench_rest(n: int, measure_: Callable[..., Sample]) -> Sample:
    port = free_port()
    sim = _spawn(
        [str(ROBOTS / "rest_robot.py"), "--port", str(port), "--robots", str(n), "--password", PASSWORD], "rest_robot:"
    )
    block = example_connector("mir.yaml")
    block["base_url"] = f"http://127.0.0.1:{port}/robots/${{n}}"
    block["robots"] = {"count": n, "id": "mir-${n}"}
    with running(sim):
        return measure_("rest", n, 1.0 / block["endpoints"][0]["period"], [block], {"MIR_PASSWORD": PASSWORD})


def bench_mqtt(n: int, measure_: Callable[..., Sample]) -> Sample:
    from fleetmesh.connectors.mqtt.broker import start_broker

    with start_broker() as broker:
        sim = _spawn(
            [str(ROBOTS / "vda5050_agv.py"), "--broker", broker.url, "--count", str(n), "--rate", "1"], "AGVs up"
        )
        block = example_connector("vda5050.yaml")
        block["broker"] = broker.url
        with running(sim):
            return measure_("mqtt", n, 1.0, [block], {})


def bench_tcp(n: int, measure_: Callable[..., Sample]) -> Sample:
    sim = _spawn([__file__, "--serve-arcl", str(n)], "ports")
    assert sim.stdout is not None
    ports = json.loads(sim.stdout.readline())
    block = example_connector("arcl.yaml")
    block["robots"] = [{"id": f"ld-{i}", "host": "127.0.0.1", "port": p} for i, p in enumerate(ports, 1)]
    with running(sim):
        return measure_("tcp", n, 1.0 / block["poll"][0]["period"], [block], {"ARCL_PASSWORD": PASSWORD})


def bench_modbus(n: int, measure_: Callable[..., Sample]) -> Sample:
    units = 10
    ports = -(-n // units)
    first = import_script(REPO / "bench" / "modbus.py", "bench_modbus").free_ports(ports)  # consecutive ports
    sim = _spawn(
        [str(ROBOTS / "modbus_agv.py"), "--port", str(first), "--ports", str(ports), "--units", str(units)],
        "modbus AGV sim",
    )
    block = example_connector("modbus_agv.yaml")
    block["profiles"] = {"agv-x": str(CONFIGS / "profiles" / "agv-x.yaml")}
    block["devices"] = [
        {"id": f"agv-{i}", "host": "127.0.0.1", "port": first + i // units, "unit": 1 + i % units, "profile": "agv-x"}
        for i in range(n)
    ]
    with running(sim):
        return measure_("modbus", n, 1.0 / block["period"], [block], {})


async def serve_arcl(n: int) -> None:
    """The --serve-arcl child: ``n`` simulated ARCL robots, one port each, in this one process."""
    arcl = import_script(ROBOTS / "arcl_robot.py", "arcl_robot")
    servers = []
    for i in range(n):
        robot = arcl.ArclRobot(PASSWORD, f"ld-{i + 1}")
        servers.append(await robot.serve("127.0.0.1", 0))
    print("ports", flush=True)
    print(json.dumps([s.sockets[0].getsockname()[1] for s in servers]), flush=True)
    await asyncio.Event().wait()


PROTOCOLS: dict[str, Callable[[int, Callable[..., Sample]], Sample]] = {
    "sim": bench_sim,
    "rest": bench_rest,
    "mqtt": bench_mqtt,
    "tcp": bench_tcp,
    "modbus": bench_modbus,
}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="100 robots of each protocol, short windows")
    p.add_argument("--robots", type=int, nargs="*", help="robot counts (default 100 300; --quick: 100)")
    p.add_argument("--protocols", nargs="*", choices=sorted(PROTOCOLS), default=list(PROTOCOLS))
    p.add_argument("--window", type=float, default=None, help="seconds of CPU measured per run")
    p.add_argument("--serve-arcl", type=int, default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.serve_arcl is not None:
        with contextlib.suppress(KeyboardInterrupt):
            asyncio.run(serve_arcl(args.serve_arcl))
        return 0
    counts = args.robots or ([100] if args.quick else [100, 300])
    window = args.window or (5.0 if args.quick else 10.0)
    warmup = 3.0 if args.quick else 5.0

    def measure_(
        protocol: str, robots: int, rate: float, connectors: list[dict[str, Any]], env: dict[str, str]
    ) -> Sample:
        return measure(protocol, robots, rate, connectors, env, warmup, window)

    print(
        f"gateway resources: {os.cpu_count()} cores, Python {sys.version.split()[0]}, "
        f"{window:g} s CPU windows after {warmup:g} s warm-up; each gateway and each robot fleet in its own process"
    )
    print(HEADER)
    idle = measure_("idle", 0, 0, [], {})
    print(idle.row(None), flush=True)
    for protocol in args.protocols:
        for n in counts:
            print(PROTOCOLS[protocol](n, measure_).row(idle), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
