"""The massrobotics egress against a real WebSocket server fed by a real gateway with sim robots."""

from __future__ import annotations

import uuid
from datetime import UTC, datetime
from pathlib import Path
from typing import cast

import pytest

from fleetmesh.connectors.massrobotics.egress import MassRoboticsEgress
from fleetmesh.connectors.massrobotics.report import NAMESPACE
from fleetmesh.gateway import keys
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.config import ConfigError, load_config
from fleetmesh.gateway.contracts.plugins import registry
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until
from fleetmesh.schemas import (
    CommandStatus,
    MoveTo,
    Pose,
    RegistrationSource,
    RegistrationStatus,
    SiteRegistration,
    Transform2D,
)
from fleetmesh.schemas.models import FollowRoute, Waypoint

from .conftest import DeafPlatform, PingFloodPlatform, Platform, check

PLANT_DATUM = "6f1c2f7e-0d4e-4a51-9a43-2f3f5b0b7c11"


def amr(fleet: str, robot_id: str) -> str:
    return str(uuid.uuid5(NAMESPACE, f"robot/{fleet}/{robot_id}"))


def config(tmp_path: Path, url: str, interval: float = 0.0, ack_timeout: float = 5.0) -> str:
    """Fleet a (2 sim robots) readable by platform coord; fleet b (1 robot) not."""
    return f"""
        gateway: {{sites: [plant]}}
        connectors:
          - {{type: sim, name: a, fleet: a, robots: 2, rate: 20}}
          - {{type: sim, name: b, fleet: b, robots: 1, rate: 20}}
        platforms:
          - id: coord
            read: ["a/*"]
            egress:
              type: massrobotics
              url: {url}
              headers: {{Authorization: "Bearer ${{MR_TOKEN}}"}}
              status_interval: {interval}
              ack_timeout: {ack_timeout}
              backoff: {{initial: 0.05, maximum: 0.2}}
              buffer: {{path: {tmp_path}/coord.sqlite, flush_interval: 0.02}}
              planar_datums: {{plant: {PLANT_DATUM}}}
              identity: {{base_robot_envelope: {{x: 0.9, y: 0.6}}, max_speed: 1.2}}
              groups:
                - robots: ["a/sim-1"]
                  manufacturer_name: Acme
                  mapping:
                    robot_serial_number: {{path: $robot_id}}
                    robot_model: {{const: AMR-7}}
    """


@pytest.fixture(autouse=True)
def _token(monkeypatch):
    monkeypatch.setenv("MR_TOKEN", "s3cret-token")  # checked by the suite: never in a log line


async def test_identity_once_then_status_reports_that_validate(tmp_path, platform: Platform):
    async with running_gateway(config(tmp_path, platform.url)):
        await wait_until(
            lambda: all(len(platform.of("statusReport", amr("a", r))) >= 5 for r in ("sim-0", "sim-1")),
            message="status reports of both robots",
        )
    for _, message in platform.messages:
        check(message)
    received = [m["uuid"] for _, m in platform.messages]
    for robot in ("sim-0", "sim-1"):
        ids = platform.of("identityReport", amr("a", robot))
        assert len(ids) == 1, "one identity per robot and connection"
        assert received.index(amr("a", robot)) == platform.messages.index((1, ids[0])), "identity first"
    assert amr("b", "sim-0") not in received, "a robot the platform may not read is never reported"
    assert platform.authorization == ["Bearer s3cret-token"], "the handshake carries the header from the environment"
    default, grouped = (
        platform.of("identityReport", amr("a", "sim-0"))[0],
        platform.of("identityReport", amr("a", "sim-1"))[0],
    )
    assert default["robotSerialNumber"] == "sim-0" and default["baseRobotEnvelope"] == {"x": 0.9, "y": 0.6}
    assert default["maxSpeed"] == 1.2 and default["manufacturerName"] == "a"  # no vendor: the fleet
    assert (grouped["manufacturerName"], grouped["robotModel"], grouped["robotSerialNumber"]) == (
        "Acme",
        "AMR-7",
        "sim-1",
    )
    status = platform.of("statusReport", amr("a", "sim-0"))[-1]
    assert status["operationalState"] == "navigating" and 0 <= status["batteryPercentage"] <= 100
    assert status["location"]["planarDatum"] == str(uuid.uuid5(NAMESPACE, "map/a/map"))


async def test_status_reports_are_rate_limited_per_robot(tmp_path, platform: Platform):
    async with running_gateway(config(tmp_path, platform.url, interval=3600)) as gw:
        egress = cast(MassRoboticsEgress, gw.extensions[0])
        await wait_until(lambda: egress.reports.counts["rate_limited"] > 100, message="states held back")
        await wait_until(lambda: len(egress.buffer) == 0, message="delivered")
    for robot in ("sim-0", "sim-1"):
        # the first report, then only changes of operationalState or errorCodes (none while a sim loops)
        assert 1 <= len(platform.of("statusReport", amr("a", robot))) <= 2


async def test_site_pose_and_site_datum_when_registered(tmp_path, platform: Platform):
    async with running_gateway(config(tmp_path, platform.url)) as gw:
        reg = SiteRegistration(
            site="plant",
            fleet="a",
            robot_id="sim-0",
            map_id=None,
            status=RegistrationStatus.REGISTERED,
            transform=Transform2D(x=1000.0, y=-500.0),
            score=0.9,
            source=RegistrationSource.PINNED,
        )
        gw.bus.publish(keys.registration("plant", "a", "sim-0"), reg)

        def in_site() -> list[dict]:
            return [
                m for m in platform.of("statusReport", amr("a", "sim-0")) if m["location"]["planarDatum"] == PLANT_DATUM
            ]

        await wait_until(lambda: len(in_site()) >= 3, message="site poses of sim-0")
        await wait_until(lambda: len(platform.of("statusReport", amr("a", "sim-1"))) >= 3, message="sim-1")
    for m in in_site():
        check(m)
        assert m["location"]["x"] > 900 and m["location"]["y"] < -400, "the site pose, not the robot's own"
    assert all(m["location"]["planarDatum"] != PLANT_DATUM for m in platform.of("statusReport", amr("a", "sim-1")))


def _at(message: dict) -> datetime:
    return datetime.fromisoformat(message["timestamp"])


def _unique(messages: list[dict]) -> list[dict]:
    """Messages without repeats (a batch cut by the lost connection is sent again: at-least-once)."""
    seen, out = set(), []
    for m in messages:
        key = repr(sorted(m.items()))
        if key not in seen:
            seen.add(key)
            out.append(m)
    return out


async def test_server_killed_and_restarted_buffered_reports_arrive_in_order(tmp_path, platform: Platform):
    async with running_gateway(config(tmp_path, platform.url)) as gw:
        egress = cast(MassRoboticsEgress, gw.extensions[0])
        await wait_until(lambda: len(platform.of("statusReport")) >= 10, message="first connection delivers")
        await platform.kill()
        await wait_until(lambda: not egress.connected, message="the egress notices")
        before = len(platform.messages)
        await wait_until(lambda: len(egress.buffer) >= 50, message="reports buffered while the platform is away")
        assert len(platform.messages) == before
        last_seen = max(_at(m) for _, m in platform.messages)
        restarted = datetime.now(UTC)
        await platform.start()
        await wait_until(lambda: egress.connected and platform.connections == 2, message="reconnected")
        await wait_until(lambda: len(egress.buffer) == 0, message="the buffer drained")
        await wait_until(
            lambda: all(platform.of("statusReport", amr("a", r), connection=2) for r in ("sim-0", "sim-1")),
            message="both robots on the new connection",
        )
    for robot in ("sim-0", "sim-1"):
        again = [m for n, m in platform.messages if n == 2 and m["uuid"] == amr("a", robot)]
        assert "manufacturerName" in again[0], "identity again first on the new connection"
        assert len(platform.of("identityReport", amr("a", robot), connection=2)) == 1
        statuses = _unique(platform.of("statusReport", amr("a", robot)))
        stamps = [_at(m) for m in statuses]
        assert stamps == sorted(stamps), "reports in the order they were made"
    missed = [m for m in platform.of("statusReport", connection=2) if last_seen < _at(m) < restarted]
    assert len(missed) >= 40, "what was made while the platform was away is delivered, not only new reports"
    assert egress.stats()["connections"] == 2


async def test_reports_the_platform_never_answered_are_sent_again(tmp_path, platform: Platform):
    """A platform that takes the connection, reads nothing and dies: what went into the socket without a pong
    after it is not taken as delivered, and goes out on the next connection."""
    await platform.kill()
    deaf = DeafPlatform(platform.port)
    await deaf.start()
    async with running_gateway(config(tmp_path, platform.url, interval=3600, ack_timeout=0.3)) as gw:
        egress = cast(MassRoboticsEgress, gw.extensions[0])
        await wait_until(lambda: egress.sent["statusReport"] >= 4, message="reports written twice, never answered")
        assert egress.buffer.as_dict()["delivered"] == 0, "nothing unanswered counts as delivered"
        await deaf.kill()
        await platform.start()
        await wait_until(
            lambda: all(platform.of("statusReport", amr("a", r)) for r in ("sim-0", "sim-1")),
            message="the first reports, on the new connection",
        )
        await wait_until(lambda: len(egress.buffer) == 0, message="delivered")
    for robot in ("sim-0", "sim-1"):  # rate-limited for an hour: these are the reports made at the start
        assert len(platform.of("identityReport", amr("a", robot))) == 1
        assert len(platform.of("statusReport", amr("a", robot))) == 1


@pytest.mark.parametrize(
    ("block", "error"),
    [
        ("url: http://127.0.0.1:1/", r"x\.yaml:7:\d+: .*egress.url.*expected ws:// or wss://"),
        ("url: ws://h/\n        status_interval: .nan", r"x\.yaml:8:\d+: .*status_interval"),
        ("url: ws://h/\n        colour: red", r"x\.yaml:8:\d+: .*colour"),
        ("url: ws://h/\n        streams: [map]", r"x\.yaml:8:\d+: .*state and presence only"),
        ("url: ws://h/\n        planar_datums: {plant: not-a-uuid}", r"x\.yaml:8:\d+: .*planar_datums"),
        (
            "url: ws://h/\n        identity: {base_robot_envelope: {x: -1, y: 1}}",
            r"x\.yaml:8:\d+: .*base_robot_envelope",
        ),
        (
            "url: ws://h/\n        groups: [{robots: ['a/*'], mapping: {colour: {const: 1}}}]",
            r"x\.yaml:8:\d+: .*not an identity field",
        ),
        ("url: ws://h/\n        groups: [{robots: ['a//b']}]", r"x\.yaml:8:\d+: .*robots"),
    ],
)
def test_hostile_config_is_rejected_with_its_place(block: str, error: str):
    text = f"""connectors:
  - {{type: sim, fleet: a, robots: 1}}
platforms:
  - id: coord
    egress:
        type: massrobotics
        {block}
"""
    with pytest.raises(ConfigError, match=error):
        load_config("x.yaml", registry(), text=text)


def _moving_config(tmp_path: Path, url: str) -> str:
    """Platform coord reads fleet a (massrobotics egress); platform fm commands it over the bus."""
    return f"""
        connectors:
          - {{type: sim, name: a, fleet: a, robots: 2, rate: 20}}
        platforms:
          - id: coord
            read: ["a/*"]
            egress:
              type: massrobotics
              url: {url}
              status_interval: 0.2
              backoff: {{initial: 0.05, maximum: 0.2}}
              buffer: {{path: {tmp_path}/coord.sqlite, flush_interval: 0.02}}
          - {{id: fm, token_env: FM_TOKEN, command: ["a/*"]}}
    """


def _with_destinations(platform: Platform, robot: str) -> list[dict]:
    return [m for m in platform.of("statusReport", amr("a", robot)) if "destinations" in m]


async def test_a_robot_sent_on_a_move_reports_its_destinations_and_path_until_it_arrives(
    tmp_path, platform: Platform, monkeypatch
):
    """A move sent by another platform over the bus: the robot's status reports carry the stops ahead with
    their predicted arrival and its short-term path toward them, then none once it has arrived."""
    monkeypatch.setenv("FM_TOKEN", "fm-secret")
    async with running_gateway(_moving_config(tmp_path, platform.url)) as gw, consumer_bus(gw) as bus:
        await wait_until(lambda: platform.of("statusReport", amr("a", "sim-0")), message="first reports")
        client = FleetClient(bus, "fm", "fm-secret")
        first = await client.send("a", "sim-0", MoveTo(pose=Pose(x=-3.0, y=-3.0, theta=0.5)), timeout=30)
        assert first.status is CommandStatus.SUCCEEDED, first
        moving = _with_destinations(platform, "sim-0")
        assert len(moving) >= 3, "reports while it drove there"
        route = FollowRoute(waypoints=[Waypoint(pose=Pose(x=-3.0, y=-1.0)), Waypoint(pose=Pose(x=-1.0, y=-1.0))])
        second = await client.send("a", "sim-0", route, timeout=30)
        assert second.status is CommandStatus.SUCCEEDED, second
        done = len(platform.messages)
        await wait_until(lambda: len(platform.messages) > done + 4, message="reports after the route")
    for m in _with_destinations(platform, "sim-0"):
        check(m)
        assert 1 <= len(m["path"]) <= 10 and all(_at(p) > _at(m) for p in m["destinations"] + m["path"])
        assert [_at(p) for p in m["path"]] == sorted(_at(p) for p in m["path"])
        assert "planarDatumUUID" not in m["destinations"][0], "the robot's own frame: no datum named"
    assert [(d["x"], d["y"]) for d in moving[0]["destinations"]] == [(-3.0, -3.0)]
    here = moving[0]["location"]
    step = moving[0]["path"][0]
    assert abs(((step["x"] - here["x"]) ** 2 + (step["y"] - here["y"]) ** 2) ** 0.5 - 1.0) < 0.05, (
        "one second ahead at the sim's 1 m/s"
    )
    on_route = [m for m in _with_destinations(platform, "sim-0") if m["destinations"][-1]["x"] == -1.0]
    assert on_route, "reports along the route"
    assert [(d["x"], d["y"]) for d in on_route[0]["destinations"]] == [(-3.0, -1.0), (-1.0, -1.0)]
    assert [(d["x"], d["y"]) for d in on_route[-1]["destinations"]] == [(-1.0, -1.0)], "a stop reached leaves"
    after = platform.of("statusReport", amr("a", "sim-0"))[-1]
    assert "destinations" not in after and "path" not in after, "arrived: nothing ahead"
    assert not _with_destinations(platform, "sim-1"), "only the robot that was sent"


async def test_a_ping_flood_of_a_platform_that_reads_nothing_does_not_grow_memory(tmp_path, platform: Platform):
    """A platform sending pings as fast as it can and reading nothing: websockets wrote a pong for each ping
    it read into the socket's write buffer, whatever that held (tens of MB a second, without end). Now
    the egress stops reading while its writes wait: the flood stalls at the socket, the buffer stays small."""
    await platform.kill()
    flood = PingFloodPlatform(platform.port)
    await flood.start()
    try:
        async with running_gateway(config(tmp_path, platform.url, interval=3600, ack_timeout=60)) as gw:
            egress = cast(MassRoboticsEgress, gw.extensions[0])
            await wait_until(lambda: flood.sent > 0 and egress.ws is not None, message="the flood started")
            ws = egress.ws
            assert ws is not None
            await wait_until(
                lambda: flood.stuck_for > 3 or ws.transport.get_write_buffer_size() > 1_000_000,
                timeout=60,
                message=lambda: f"the flood stalled ({flood.sent} B sent)",
            )
            assert ws.transport.get_write_buffer_size() < 1_000_000, f"{flood.sent} B of pings sent"
    finally:
        await flood.kill()
