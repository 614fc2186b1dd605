"""MQTT throughput: broker -> fleetmesh mqtt connector -> Zenoh bus, against raw paho -> broker -> paho.

Both paths run in the same run, on the same broker, with the same publisher
(a separate process publishing air-sensor JSON as fast as it can) and the
same measurement (messages per second between the first and the last message
at the final consumer, itself a separate process):

* raw: publisher -> broker -> a paho subscriber that counts the messages;
* fleetmesh: publisher -> broker -> the gateway's mqtt connector (decode, map
  to Telemetry with 6 readings, validate, publish on the bus) -> a Zenoh
  subscriber that counts them.

QoS 0 gives the rates and their ratio (target: fleetmesh >= 0.8x raw); QoS 1
counts what arrives on the bus (target: nothing lost). Loopback only.

    uv run python bench/mqtt.py            # about a minute
    uv run python bench/mqtt.py --quick    # about 20 s
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from typing import Any

DEVICES = 20


# --------------------------------------------------------------------------- child roles


def role_publish(url: str, count: int, qos: int) -> None:
    """Publish ``count`` messages as fast as paho allows, round-robin over DEVICES topics."""
    import paho.mqtt.client as paho
    from paho.mqtt.enums import CallbackAPIVersion

    host, port = url.rsplit("/", 1)[-1].split(":")
    client = paho.Client(CallbackAPIVersion.VERSION2)
    client.max_inflight_messages_set(100)
    client.connect(host, int(port))
    client.loop_start()
    payloads = [
        json.dumps(
            {
                "device": {"id": f"air-{d}"},
                "pm": {"pm2_5": 8.2, "pm10": 14.9},
                "co2_ppm": 612,
                "temp_c": 21.4,
                "rh_pct": 44.0,
                "voc_ppb": 120,
                "n": 0,
            }
        )
        for d in range(DEVICES)
    ]
    print(json.dumps({"start": time.monotonic()}), flush=True)
    info = None
    for i in range(count):
        d = i % DEVICES
        body = payloads[d].replace('"n": 0', f'"n": {i}')
        info = client.publish(f"bench/air-{d}/reading", body, qos)
    if info is not None:
        info.wait_for_publish(120)
    time.sleep(0.2)
    client.disconnect()
    client.loop_stop()


class _Count:
    def __init__(self, expect: int):
        self.expect = expect
        self.n = 0
        self.first = 0.0
        self.last = 0.0
        self.cpu_first = self.cpu_last = 0.0
        self.done = threading.Event()
        self.lock = threading.Lock()

    def hit(self) -> None:
        now = time.monotonic()
        with self.lock:
            if self.n == 0:
                self.first = now
                self.cpu_first = time.process_time()
            self.n += 1
            self.last = now
            self.cpu_last = time.process_time()
            if self.n >= self.expect:
                self.done.set()

    def wait(self, idle: float) -> dict[str, Any]:
        while not self.done.wait(0.2):
            if self.n and time.monotonic() - self.last > idle:
                break
        return {"count": self.n, "first": self.first, "last": self.last, "cpu": self.cpu_last - self.cpu_first}


def role_raw_sub(url: str, expect: int, qos: int, idle: float) -> None:
    """Count messages with a plain paho subscriber."""
    import paho.mqtt.client as paho
    from paho.mqtt.enums import CallbackAPIVersion

    host, port = url.rsplit("/", 1)[-1].split(":")
    counter = _Count(expect)
    ready = threading.Event()
    client = paho.Client(CallbackAPIVersion.VERSION2)
    client.on_message = lambda c, u, m: counter.hit()
    client.on_subscribe = lambda *a: ready.set()
    client.connect(host, int(port))
    client.loop_start()
    client.subscribe("bench/+/reading", qos)
    ready.wait(10)
    print(json.dumps({"ready": True}), flush=True)
    print(json.dumps(counter.wait(idle)), flush=True)
    client.loop_stop()


def role_bus_sub(endpoint: str, expect: int, idle: float) -> None:
    """Count Telemetry messages on the bus with a plain Zenoh subscriber."""
    import zenoh

    conf = zenoh.Config.from_json5(
        json.dumps(
            {
                "mode": "client",
                "connect": {"endpoints": [endpoint]},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        )
    )
    counter = _Count(expect)
    with zenoh.open(conf) as session:
        sub = session.declare_subscriber("fleetmesh/robot/bench/*/telemetry/air", lambda s: counter.hit())
        time.sleep(0.3)
        print(json.dumps({"ready": True}), flush=True)
        print(json.dumps(counter.wait(idle)), flush=True)
        sub.undeclare()


# --------------------------------------------------------------------------- orchestration

GATEWAY = """
gateway: {{id: bench, log_level: error}}
connectors:
  - type: mqtt
    name: bench
    fleet: bench
    broker: {url}
    subscriptions:
      - topic: bench/+/reading
        robot_id: {{topic_level: 1}}
        qos: {qos}
        telemetry:
          air:
            pm2_5: {{path: pm.pm2_5, symbol: ug/m3}}
            pm10: {{path: pm.pm10, symbol: ug/m3}}
            co2: {{path: co2_ppm, symbol: ppm}}
            temperature: {{path: temp_c, symbol: degC}}
            humidity: {{path: rh_pct, symbol: "%"}}
            voc: {{path: voc_ppb, symbol: ppb}}
"""


class Child:
    """A role of this script in a subprocess, speaking JSON lines on stdout."""

    def __init__(self, *args: str):
        self.proc = subprocess.Popen([sys.executable, __file__, *args], stdout=subprocess.PIPE, text=True)

    def line(self) -> dict[str, Any]:
        assert self.proc.stdout is not None
        text = self.proc.stdout.readline()
        if not text:
            raise RuntimeError(f"{self.proc.args!r} exited with {self.proc.wait()}")
        return json.loads(text)

    async def aline(self) -> dict[str, Any]:
        return await asyncio.get_running_loop().run_in_executor(None, self.line)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
        self.proc.wait(10)


async def one_run(path: str, url: str, count: int, qos: int, idle: float) -> dict[str, Any]:
    """Publish ``count`` messages through ``path`` (raw or fleetmesh); the consumer's figures."""
    if path == "raw":
        consumer = Child(
            "--role", "raw-sub", "--url", url, "--count", str(count), "--qos", str(qos), "--idle", str(idle)
        )
        try:
            await consumer.aline()
            publisher = Child("--role", "publish", "--url", url, "--count", str(count), "--qos", str(qos))
            result = await consumer.aline()
            publisher.close()
        finally:
            consumer.close()
        return result

    from fleetmesh.gateway.testing import running_gateway

    async with running_gateway(GATEWAY.format(url=url, qos=qos)) as gw:
        client = gw.connectors[0].client  # type: ignore[attr-defined]
        while client is None or not client.connected:
            await asyncio.sleep(0.05)
            client = gw.connectors[0].client  # type: ignore[attr-defined]
        consumer = Child(
            "--role",
            "bus-sub",
            "--url",
            gw.endpoint,  # type: ignore[attr-defined]
            "--count",
            str(count),
            "--idle",
            str(idle),
        )
        try:
            await consumer.aline()
            cpu0 = time.process_time()
            publisher = Child("--role", "publish", "--url", url, "--count", str(count), "--qos", str(qos))
            result = await consumer.aline()
            result["cpu"] = time.process_time() - cpu0  # the gateway's, every thread, while it carried them
            publisher.close()
        finally:
            consumer.close()
        result["normalized"] = gw.stats.connector("bench").normalized
        result["rejected"] = sum(gw.stats.connector("bench").rejected.values())
    return result


def rate(r: dict[str, Any]) -> float:
    span = r["last"] - r["first"]
    return (r["count"] - 1) / span if span > 0 else 0.0


async def bench(args: argparse.Namespace) -> int:
    import logging

    from fleetmesh.connectors.mqtt.broker import start_broker

    logging.basicConfig(level=logging.ERROR)

    n0, n1, rounds = (5_000, 5_000, 2) if args.quick else (args.count, args.count_qos1, args.rounds)
    with start_broker(prefer=args.broker) as broker:
        print(
            f"broker: {broker.kind} at {broker.url}; {os.cpu_count()} CPUs; payload: air-sensor JSON "
            f"-> Telemetry (6 readings)"
        )
        raw_rates: list[float] = []
        our_rates: list[float] = []
        raw_cpu: list[float] = []
        our_cpu: list[float] = []
        await one_run("raw", broker.url, 2_000, 0, args.idle)  # warm-up of both paths, not counted
        await one_run("fleetmesh", broker.url, 2_000, 0, args.idle)
        for i in range(rounds):
            raw = await one_run("raw", broker.url, n0, 0, args.idle)
            ours = await one_run("fleetmesh", broker.url, n0, 0, args.idle)
            raw_rates.append(rate(raw))
            our_rates.append(rate(ours))
            raw_cpu.append(raw["cpu"] / n0 * 1e6)
            our_cpu.append(ours["cpu"] / n0 * 1e6)
            print(
                f"  QoS 0 round {i + 1}: raw paho {rate(raw):7.0f} msg/s ({raw['count']}/{n0}, "
                f"{raw_cpu[-1]:.0f} us CPU/msg); fleetmesh {rate(ours):7.0f} msg/s "
                f"({ours['count']}/{n0} on the bus, {our_cpu[-1]:.0f} us CPU/msg)",
                flush=True,
            )
        raw_q1 = await one_run("raw", broker.url, n1, 1, args.idle)
        ours_q1 = await one_run("fleetmesh", broker.url, n1, 1, args.idle)
    raw_rate, our_rate = statistics.median(raw_rates), statistics.median(our_rates)
    ratio = our_rate / raw_rate if raw_rate else 0.0
    loss = n1 - ours_q1["count"]
    print()
    print(f"QoS 0, {n0} messages x {rounds} rounds (median):")
    print(f"  raw paho -> broker -> paho:              {raw_rate:9.0f} msg/s")
    print(f"  broker -> fleetmesh connector -> bus:    {our_rate:9.0f} msg/s")
    print(f"  ratio fleetmesh / raw:                   {ratio:9.2f}x   (target >= 0.80)")
    print(
        f"  CPU per message: raw subscriber {statistics.median(raw_cpu):.0f} us, "
        f"gateway (paho + mapping + bus) {statistics.median(our_cpu):.0f} us"
    )
    print(f"QoS 1, {n1} messages:")
    print(f"  raw paho:                                {rate(raw_q1):9.0f} msg/s, {raw_q1['count']} received")
    print(
        f"  fleetmesh:                               {rate(ours_q1):9.0f} msg/s, {ours_q1['count']} on the bus "
        f"({ours_q1['normalized']} normalized, {ours_q1['rejected']} rejected)"
    )
    print(f"  QoS 1 loss:                              {loss:9d}      (target 0)")
    return 0 if loss == 0 else 1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small counts, about 20 s")
    parser.add_argument("--count", type=int, default=20_000, help="QoS 0 messages per run")
    parser.add_argument("--count-qos1", type=int, default=20_000, help="QoS 1 messages")
    parser.add_argument("--rounds", type=int, default=3, help="QoS 0 rounds per path (median reported)")
    parser.add_argument("--broker", choices=["mosquitto", "amqtt"], default=None, help="default: mosquitto")
    parser.add_argument("--idle", type=float, default=5.0, help="consumer gives up after this many idle s")
    parser.add_argument("--role", choices=["publish", "raw-sub", "bus-sub"], help=argparse.SUPPRESS)
    parser.add_argument("--url", help=argparse.SUPPRESS)
    parser.add_argument("--qos", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role == "publish":
        role_publish(args.url, args.count, args.qos)
        return 0
    if args.role == "raw-sub":
        role_raw_sub(args.url, args.count, args.qos, args.idle)
        return 0
    if args.role == "bus-sub":
        role_bus_sub(args.url, args.count, args.idle)
        return 0
    return asyncio.run(bench(args))


if __name__ == "__main__":
    sys.exit(main())
