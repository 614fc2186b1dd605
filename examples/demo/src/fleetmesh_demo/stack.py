"""The demo's orchestration: broker, simulated robots, gateway, map merging, a live view, a few commands."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fleetmesh.gateway.config import load_config
from fleetmesh.gateway.contracts.plugins import registry
from fleetmesh.gateway.engine.runtime import Gateway
from fleetmesh.gateway.sdk import (
    Bus,
    BusConfig,
    ConfigError,
    FleetClient,
    Message,
    RobotTable,
    keys,
)
from fleetmesh.gateway.testing import free_port
from fleetmesh.schemas import (
    MoveTo,
    MoveToGoal,
    OccupancyGrid,
    Pause,
    Presence,
    RegistrationStatus,
    Resume,
    RobotState,
    SiteRegistration,
    Telemetry,
)

__all__ = ["EXAMPLES", "Processes", "run_demo"]

EXAMPLES = Path(__file__).resolve().parents[3]
"""The examples/ folder of the checkout this demo runs from."""

MAPPING_ROBOTS = [("mir", "mir-1"), ("mir", "mir-2"), ("vda", "agv-1")]
"""The robots that explore the building and serve their maps (REST and MQTT), which map merging merges."""

EXPLORE_SPEED = "3"
"""Metres per second the mapping robots explore at: fast enough for a merged map within half a minute."""


class Processes:
    """Child processes with their output in log files; all stopped on exit."""

    def __init__(self, logs: Path):
        self.logs = logs
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def spawn(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> None:
        log = open(self.logs / f"{name}.log", "wb")  # noqa: SIM115 (kept open for the child's lifetime)
        self.procs[name] = subprocess.Popen(
            argv, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})}, start_new_session=True
        )

    def check(self) -> None:
        for name, proc in self.procs.items():
            if proc.poll() is not None:
                raise RuntimeError(f"{name} exited with {proc.returncode}; see {self.logs / (name + '.log')}")

    def stop(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 5
        for proc in self.procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(max(0.1, deadline - time.monotonic()))
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def wait_port(port: int, timeout: float = 20.0) -> None:
    """Until something accepts TCP connections on 127.0.0.1:``port``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise RuntimeError(f"nothing listens on 127.0.0.1:{port} after {timeout:.0f} s")


@dataclass
class Status:
    """What the view shows besides the robots."""

    merged: OccupancyGrid | None = None
    robot_maps: dict[tuple[str, str], str] = field(default_factory=dict)
    """The map id each robot has on the bus (through its connector's ``map:`` section)."""
    report: dict[str, Any] = field(default_factory=dict)
    registrations: dict[tuple[str, str], SiteRegistration] = field(default_factory=dict)
    """Each robot's registration in the demo's site frame (the site service)."""
    merges: int = 0
    events: list[str] = field(default_factory=list)
    telemetry: dict[str, str] = field(default_factory=dict)
    started: float = field(default_factory=time.monotonic)
    web: str | None = None

    def event(self, text: str) -> None:
        self.events.append(f"[{time.monotonic() - self.started:5.1f}s] {text}")
        del self.events[:-12]


def render(table: RobotTable, status: Status, maps_progress: float) -> str:
    title = "fleetmesh demo: robots on the bus (Ctrl-C to stop)"
    if status.web:
        title += f"; in a browser: {status.web}"
    lines = [title, "", table.render(), ""]
    if status.merged is not None:
        rep = status.report
        merged = int(rep.get("inputs", 0)) - len(rep.get("left_out", []))
        lines.append(
            f"merged map: {status.merged.width}x{status.merged.height} cells at "
            f"{status.merged.resolution:.2f} m, {merged} robot maps merged, {status.merges} merges, "
            f"robot maps {maps_progress:.0%}"
        )
        for item in rep.get("left_out", [])[:3]:
            lines.append(f"  left out: {item.get('name') or item.get('index')}: {item.get('reason')}")
    else:
        lines.append(f"merged map: waiting for the robots' maps (robot maps {maps_progress:.0%})")
    lines += ["", "site frame (robots' own maps registered; site poses from the gateway):"]
    for (fleet, robot), reg in sorted(status.registrations.items()):
        state = table.states.get((fleet, robot))
        site = state.site_pose if state is not None else None
        if reg.status is RegistrationStatus.REGISTERED and reg.transform is not None:
            t = reg.transform
            where = f", now at {site.x:.2f}, {site.y:.2f} m" if site is not None else ""
            lines.append(
                f"  {fleet}/{robot}: registered ({reg.source}, score {reg.score or 0:.2f}), map frame -> site: "
                f"{t.x:.2f}, {t.y:.2f} m, {math.degrees(t.theta):.0f} deg{where}"
            )
        else:
            lines.append(f"  {fleet}/{robot}: unregistered: {reg.reason}")
    lines += ["", "telemetry:"] + [f"  {k}: {v}" for k, v in sorted(status.telemetry.items())]
    lines += ["", "commands:"] + [f"  {e}" for e in status.events]
    return "\n".join(lines)


PLAN: list[tuple[float, str, str, Any]] = [
    (2, "mir", "mir-1", MoveToGoal(goal="A")),
    (3, "vda", "agv-1", MoveTo(pose={"x": 6.0, "y": 3.0, "theta": 1.57})),
    (4, "mir", "mir-2", Pause()),
    (5, "modbus", "agv-1", MoveTo(pose={"x": 2.0, "y": 1.5, "theta": 1.57})),
    (6, "arcl", "ld-1", MoveToGoal(goal="goal_2")),
    (7, "vda", "agv-2", MoveTo(pose={"x": 4.0, "y": 2.0, "theta": 0.0})),
    (9, "mir", "mir-2", Resume()),
    (10, "mir", "mir-3", MoveToGoal(goal="B")),
    (12, "sensors", "air-1", Pause()),  # a sensor takes no such command: an explicit refusal
]
"""When (seconds into the demo) each command is sent, to whom."""


async def choreography(client: FleetClient, status: Status) -> None:
    """A few commands that show each protocol taking orders; each runs on its own, as platforms' would."""

    async def one(at: float, fleet: str, rid: str, action: Any) -> None:
        await asyncio.sleep(max(0.0, at - (time.monotonic() - status.started)))
        status.event(f"{action.type:<13} -> {fleet}/{rid}: sent")
        reply = await client.send(fleet, rid, action, timeout=60)
        status.event(
            f"{action.type:<13} -> {fleet}/{rid}: {reply.status.value}"
            f"{' (' + reply.message[:70] + ')' if reply.message else ''}"
        )

    await asyncio.gather(*(one(*step) for step in PLAN))


async def demo(args: argparse.Namespace) -> int:
    out = Path(args.out).resolve()
    (out / "logs").mkdir(parents=True, exist_ok=True)
    procs = Processes(out / "logs")
    robots = EXAMPLES / "robots"
    from fleetmesh.connectors.mqtt.broker import start_broker

    broker = start_broker()
    env = {
        "MIR_PORT": str(free_port()),
        "MIR_PASSWORD": secrets.token_hex(8),
        "ARCL_PORT": str(free_port()),
        "ARCL_PASSWORD": secrets.token_hex(8),
        "MODBUS_PORT": str(free_port()),
        "MQTT_URL": broker.url,
        "FLEETMESH_EXAMPLES": str(EXAMPLES),
    }
    os.environ.update(env)
    py = sys.executable
    try:
        # mir-1, mir-2 and agv-1 explore one building, each its strip and in its own frame, and serve their maps
        procs.spawn(
            "rest_robot",
            [
                py,
                str(robots / "rest_robot.py"),
                "--port",
                env["MIR_PORT"],
                "--robots",
                "3",
                "--map-robots",
                "2",
                "--map-bands",
                "3",
                "--explore-speed",
                EXPLORE_SPEED,
            ],
        )
        procs.spawn(
            "vda5050_agv",
            [
                py,
                str(robots / "vda5050_agv.py"),
                "--broker",
                broker.url,
                "--count",
                "2",
                "--map-robots",
                "1",
                "--map-bands",
                "3",
                "--map-band-start",
                "2",
                "--explore-speed",
                EXPLORE_SPEED,
                "--map-period",
                "1",
            ],
        )
        procs.spawn("air_sensor", [py, str(robots / "air_sensor.py"), "--broker", broker.url, "--count", "1"])
        procs.spawn(
            "arcl_robot",
            [py, str(robots / "arcl_robot.py"), "--port", env["ARCL_PORT"], "--password", env["ARCL_PASSWORD"]],
        )
        procs.spawn("modbus_agv", [py, str(robots / "modbus_agv.py"), "--port", env["MODBUS_PORT"], "--units", "3"])
        for port in ("MIR_PORT", "ARCL_PORT", "MODBUS_PORT"):
            wait_port(int(env[port]))
        try:
            config = load_config(EXAMPLES / "configs" / "demo.yaml", registry())
        except ConfigError as exc:
            print(exc, file=sys.stderr)
            return 1
        config.bus.listen = [f"tcp/127.0.0.1:{args.port}"]
        return await _run(args, config, procs, out)
    finally:
        procs.stop()
        broker.stop()


async def _run(args: argparse.Namespace, config: Any, procs: Processes, out: Path) -> int:
    from fleetmesh_demo.web import WebView

    gateway = Gateway(config)
    await gateway.start()
    table, status = RobotTable(), Status()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    if args.duration:
        loop.call_later(args.duration, stop.set)
    consumer = Bus(BusConfig(mode="client", listen=[], connect=config.bus.listen))
    tasks: list[asyncio.Task[Any]] = []

    def progress() -> float:
        return len(set(status.robot_maps) & set(MAPPING_ROBOTS)) / len(MAPPING_ROBOTS)

    web = WebView(consumer, status, progress)
    try:
        await consumer.open()
        if args.web >= 0:
            try:
                status.web = await web.start(args.web)
            except OSError:  # the port is taken: any free one will do
                status.web = await web.start(0)

        def on_state(m: Message) -> None:
            table.on_state(m.model(RobotState))

        def on_map(m: Message) -> None:
            status.merged = m.model(OccupancyGrid)
            status.merges += 1

        def on_robot_map(m: Message) -> None:
            grid = m.model(OccupancyGrid)
            status.robot_maps[(str(grid.fleet), str(grid.robot_id))] = grid.map_id

        def on_registration(m: Message) -> None:
            reg = m.model(SiteRegistration)
            status.registrations[(reg.fleet, reg.robot_id)] = reg

        def on_report(m: Message) -> None:
            status.report = m.json()

        def on_telemetry(m: Message) -> None:
            t = m.model(Telemetry)
            status.telemetry[f"{t.fleet}/{t.robot_id} {t.name}"] = ", ".join(
                f"{r.name} {r.value:g}{(' ' + r.unit) if r.unit else ''}"
                if isinstance(r.value, int | float)
                else f"{r.name} {r.value}"
                for r in t.readings
            )

        consumer.subscribe(keys.ALL_STATES, on_state)
        consumer.subscribe(keys.ALL_PRESENCE, lambda m: table.on_presence(m.model(Presence)))
        consumer.watch_liveliness(keys.ALL_ROBOTS, table.on_alive)
        consumer.subscribe(keys.service("mapmerge", "map"), on_map)
        consumer.subscribe(keys.ALL_MAPS, on_robot_map)
        consumer.subscribe(keys.service("mapmerge", "report"), on_report)
        consumer.subscribe(keys.ALL_TELEMETRY, on_telemetry)
        consumer.subscribe(keys.ALL_REGISTRATIONS, on_registration)
        # what was published before these subscriptions (a robot's presence comes once): the gateway's cache
        for m in await consumer.get(keys.ALL_PRESENCE, timeout=2.0):
            table.on_presence(m.model(Presence))
        for m in await consumer.get(keys.ALL_STATES, timeout=2.0):
            on_state(m)
        tasks.append(asyncio.create_task(choreography(FleetClient(consumer), status)))
        tty = sys.stdout.isatty() and not args.plain
        next_draw = 0.0
        while not stop.is_set():
            now = time.monotonic()
            if now >= next_draw:
                procs.check()
                text = render(table, status, progress())
                print(("\x1b[H\x1b[2J" if tty else "\n") + text, flush=True)
                next_draw = now + (1.0 if tty else 5.0)
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(0.2):
                    await stop.wait()
        print(render(table, status, progress()), flush=True)
        _write_outputs(out, table, status)
        return 0
    finally:
        for t in tasks:
            t.cancel()
        await web.close()
        await consumer.close()
        await gateway.stop()


def _write_outputs(out: Path, table: RobotTable, status: Status) -> None:
    from fleetmesh.mapmerge.grid import from_occupancy_grid, save_map

    summary = {
        "robots": {
            f"{f}/{r}": {
                "state": s.operational_state.value,
                "protocol": (
                    table.presence.get((f, r)).protocol  # type: ignore[union-attr]
                    if (f, r) in table.presence
                    else None
                ),
            }
            for (f, r), s in sorted(table.states.items())
        },
        "telemetry": status.telemetry,
        "merges": status.merges,
        "commands": status.events,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if status.merged is not None:
        path = save_map(from_occupancy_grid(status.merged), out / "merged_map.yaml")
        (out / "merge_report.json").write_text(json.dumps(status.report, indent=2))
        print(f"\nmerged map written to {path} (report: {out / 'merge_report.json'}); logs in {out / 'logs'}")
    else:
        print(f"\nno merged map yet (run longer); logs in {out / 'logs'}")


def run_demo(args: argparse.Namespace) -> int:
    """Entry point of ``fleetmesh demo``."""
    import logging

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # the gateway's log goes to a file: the terminal belongs to the live view
    logging.basicConfig(
        level=logging.INFO,
        filename=str(out / "gateway.log"),
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
    )
    return asyncio.run(demo(args))
