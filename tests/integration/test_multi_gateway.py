"""Scale-out end to end: two gateway processes (sim robots; udpjson robots) as Zenoh clients of a router,
three platforms (a fleet manager and a dashboard on the bus, a WMS through the MQTT egress on a real
Mosquitto/amqtt broker), permissions, presence, and one gateway SIGKILLed and restarted while the
other's robots lose nothing."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import paho.mqtt.client as paho
import pytest
import zenoh
from paho.mqtt.enums import CallbackAPIVersion

from fleetmesh.gateway import keys
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.configmodels import BusConfig
from fleetmesh.gateway.infra.bus import Bus, Message
from fleetmesh.gateway.testing import free_port, wait_until
from fleetmesh.schemas import CommandStatus, Pause

broker_mod = pytest.importorskip("fleetmesh.connectors.mqtt.broker")

PLATFORMS = """
platforms:
  - {id: fm, token_env: FM_TOKEN, command: ["**"]}
  - {id: dash, read: ["**"]}
  - id: wms
    insecure: true               # commands only through its MQTT egress, on a loopback test broker
    read: ["sima/*"]
    command: ["sima/*"]
"""


def _gateway_yaml(gid: str, router: str, connectors: str, egress: str = "") -> str:
    return (
        f"gateway: {{id: {gid}, log_level: warning}}\n"
        f"bus: {{mode: client, listen: [], connect: [{router}], history: 64}}\n"
        f"connectors:\n{connectors}\n{PLATFORMS}{egress}"
    )


class GatewayProcess:
    """``python -m fleetmesh.gateway.cli run cfg.yaml`` in its own process."""

    def __init__(self, path: Path, env: dict[str, str]):
        self.path = path
        self.env = env
        self.proc: subprocess.Popen[bytes] | None = None
        self.log = path.with_suffix(".log")

    def start(self) -> None:
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "fleetmesh.gateway.cli", "run", str(self.path)],
                stdout=log,
                stderr=subprocess.STDOUT,
                env=self.env,
            )

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.kill()


class UdpRobot(threading.Thread):
    """A robot sending numbered JSON datagrams at 50 Hz."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.port = port
        self.seq = 0
        self.stopped = threading.Event()

    def run(self) -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            while not self.stopped.is_set():
                s.sendto(json.dumps({"id": "u-1", "seq": self.seq, "x": self.seq}).encode(), ("127.0.0.1", self.port))
                self.seq += 1
                time.sleep(0.02)


@pytest.fixture
def router() -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = {
        "mode": "router",
        "listen": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    try:
        yield endpoint
    finally:
        session.close()


async def test_two_gateways_three_platforms_kill_and_restart(router: str, tmp_path: Path) -> None:
    env = {**os.environ, "FM_TOKEN": "fm-secret"}
    udp_port = free_port()
    broker = broker_mod.start_broker()
    wms_buffer = tmp_path / "wms.sqlite"
    cfg_a = tmp_path / "a.yaml"
    cfg_a.write_text(
        _gateway_yaml(
            "site-a",
            router,
            "  - {type: sim, name: sima, fleet: sima, robots: 2, rate: 10}",
            f"    egress: {{type: mqtt, url: '{broker.url}', backoff: {{initial: 0.2, maximum: 1}}, "
            f"buffer: {{path: '{wms_buffer}'}}}}\n",
        )
    )
    cfg_b = tmp_path / "b.yaml"
    cfg_b.write_text(
        _gateway_yaml(
            "site-b",
            router,
            f"  - type: udpjson\n    fleet: udp\n    port: {udp_port}\n    silence: 5\n"
            "    robot_id: {path: id}\n    state: {pose.x: {path: x, unit: mm}, extra.seq: {path: seq}}",
        )
    )
    gw_a, gw_b = GatewayProcess(cfg_a, env), GatewayProcess(cfg_b, env)
    robot = UdpRobot(udp_port)
    wms_msgs: list[tuple[str, Any]] = []
    wms = paho.Client(CallbackAPIVersion.VERSION2, client_id="wms-platform")
    wms.on_message = lambda c, u, m: wms_msgs.append((m.topic, json.loads(m.payload)))
    wms.on_connect = lambda c, u, f, rc, p: c.subscribe("fleetmesh/wms/#", 1)
    bus_conf = BusConfig(mode="client", listen=[], connect=[router])
    try:
        gw_a.start()
        gw_b.start()
        robot.start()
        wms.connect("127.0.0.1", broker.port)
        wms.loop_start()
        async with Bus(bus_conf) as fm_bus, Bus(bus_conf) as dash_bus:
            alive: set[str] = set()
            gone_at: dict[str, float] = {}
            seqs: list[int] = []
            dash_seen: set[str] = set()

            def on_token(key: str, up: bool) -> None:
                (alive.add if up else alive.discard)(key)
                if not up:
                    gone_at[key] = time.monotonic()

            def on_fm_state(msg: Message) -> None:
                doc = msg.json()
                if doc["fleet"] == "udp" and "seq" in doc.get("extra", {}):
                    seqs.append(doc["extra"]["seq"])

            fm_bus.watch_liveliness(keys.ALL_ROBOTS, on_token)
            fm_bus.subscribe(keys.ALL_STATES, on_fm_state)
            dash_bus.subscribe(keys.ALL_STATES, lambda m: dash_seen.add(m.json()["fleet"]))
            everyone = {keys.robot("sima", "sim-0"), keys.robot("sima", "sim-1"), keys.robot("udp", "u-1")}
            await wait_until(lambda: everyone <= alive, message="every robot present")
            await wait_until(lambda: dash_seen >= {"sima", "udp"}, message="the dashboard sees the union")

            # permissions: the fleet manager commands across gateways, the dashboard may not
            fm = FleetClient(fm_bus, "fm", "fm-secret")
            assert (await fm.send("sima", "sim-1", Pause(), timeout=10)).status == CommandStatus.SUCCEEDED
            refused = await FleetClient(dash_bus, "dash").send("sima", "sim-0", Pause(), timeout=10)
            assert refused.status == CommandStatus.REJECTED and "not permitted" in refused.message
            refused = await FleetClient(dash_bus, "dash").send("udp", "u-1", Pause(), timeout=10)
            assert refused.status == CommandStatus.REJECTED and "not permitted" in refused.message

            # the WMS, through the MQTT egress: sima only, its commands with its own permissions
            await wait_until(
                lambda: any(t == "fleetmesh/wms/sima/sim-0/state" for t, _ in wms_msgs),
                message="WMS gets states over MQTT",
            )
            assert not any("/udp/" in t for t, _ in wms_msgs)
            for cid, robot_id, fleet in (("w1", "sim-0", "sima"), ("w2", "u-1", "udp")):
                wms.publish(
                    "fleetmesh/wms/cmd",
                    json.dumps({"id": cid, "fleet": fleet, "robot_id": robot_id, "action": {"type": "pause"}}),
                    qos=1,
                )
            replies = await wait_until(
                lambda: (
                    {d["id"]: d for t, d in wms_msgs if t == "fleetmesh/wms/reply"}.keys() >= {"w1", "w2"}
                    and {d["id"]: d for t, d in wms_msgs if t == "fleetmesh/wms/reply"}
                ),
                message="WMS replies",
            )
            assert replies["w1"]["status"] == "succeeded"
            assert replies["w2"]["status"] == "rejected" and "not permitted" in replies["w2"]["message"]

            # site A dies: its robots vanish at once, site B's stream goes on
            seqs_before_kill = len(seqs)
            killed_at = time.monotonic()
            gw_a.kill()
            sima = {keys.robot("sima", "sim-0"), keys.robot("sima", "sim-1")}
            await wait_until(lambda: not (sima & alive), message="site A's robots gone")
            vanish = max(gone_at[k] for k in sima) - killed_at
            assert vanish < 2.0, f"tokens took {vanish:.2f} s to vanish"
            assert keys.robot("udp", "u-1") in alive
            await asyncio.sleep(0.5)
            gw_a.start()
            await wait_until(lambda: sima <= alive, message="site A's robots back")
            await wait_until(lambda: len(seqs) > seqs_before_kill + 50, message="site B still streaming")
            robot.stopped.set()
            await asyncio.sleep(0.5)
            assert keys.robot("udp", "u-1") not in gone_at  # site B's robot never blinked
            first, last = seqs[0], seqs[-1]
            missing = sorted(set(range(first, last + 1)) - set(seqs))
            assert not missing, f"site B lost {len(missing)} states: {missing[:10]}"
            # the WMS sees site A's robots again after the restart
            n = len(wms_msgs)
            await wait_until(
                lambda: any(t.startswith("fleetmesh/wms/sima/") for t, _ in wms_msgs[n:]),
                message="WMS fed again after the restart",
            )
    finally:
        robot.stopped.set()
        wms.disconnect()
        wms.loop_stop()
        gw_a.stop()
        gw_b.stop()
        broker.close()
