"""The one command path: a command from an egress or the bus is parsed once, authorised once, and reaches the
connector as it is; egresses that ask are told of the commands to robots their platform may read; the publish
tap decodes only what some egress takes."""

from __future__ import annotations

import asyncio
import json
import logging
from pathlib import Path
from typing import Any, ClassVar, Literal

import pytest
from pydantic import BaseModel

from fleetmesh.gateway import keys
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.config import ConfigError, load_config
from fleetmesh.gateway.configmodels import ConnectorConfig
from fleetmesh.gateway.contracts.connector import Connector, ConnectorContext, RobotHandle, reply
from fleetmesh.gateway.contracts.egress import Egress, EgressConfig
from fleetmesh.gateway.contracts.hookspecs import hookimpl
from fleetmesh.gateway.contracts.plugins import Registry, get_plugin_manager
from fleetmesh.gateway.engine.metrics import GatewayCollector
from fleetmesh.gateway.engine.runtime import Gateway
from fleetmesh.gateway.infra.bus import QueryError
from fleetmesh.gateway.lang.encoded import Encoded
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until
from fleetmesh.schemas import Command, CommandReply, CommandStatus, Custom, Pause, Resume


class KeeperConfig(ConnectorConfig):
    type: Literal["keeper"] = "keeper"


class KeeperConnector(Connector[KeeperConfig]):
    """Two robots (k0, k1) that keep every command they get, as they got it."""

    type_name = "keeper"
    protocol = "test"
    Config = KeeperConfig
    got: ClassVar[list[Command]] = []

    async def run(self, context: ConnectorContext) -> None:
        robots = [context.robot("k0"), context.robot("k1")]
        tick = 0
        while True:
            tick += 1
            for robot in robots:
                robot.update({"task_id": f"t{tick}"})  # JSON without a model (the direct path)
            await asyncio.sleep(0.05)

    async def handle_command(self, robot: RobotHandle, command: Command) -> CommandReply:
        type(self).got.append(command)
        if isinstance(command.action, Custom) and command.action.name == "chatter":  # a robot that says a lot
            return reply(command, CommandStatus.FAILED, "robot said: " + "blah " * 200_000)
        return reply(command, CommandStatus.SUCCEEDED, "kept")


class WatcherConfig(EgressConfig):
    type: Literal["watcher"] = "watcher"


class WatcherEgress(Egress[WatcherConfig]):
    """Delivers nowhere; keeps what it encodes and the commands it is told of."""

    type_name = "watcher"
    Config = WatcherConfig

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        self.encoded: list[str] = []
        self.seen: list[tuple[Command, CommandReply | None]] = []

    def encode(self, key: str, model: BaseModel) -> list[tuple[str, bytes]]:
        self.encoded.append(key)
        return []

    def on_command(self, command: Command, reply: CommandReply | None) -> None:
        self.seen.append((command, reply))


class StallConfig(ConnectorConfig):
    type: Literal["stall"] = "stall"


class StallConnector(Connector[StallConfig]):
    """One robot (s0) whose commands never end: a teleop loop, a goal never reached."""

    type_name = "stall"
    protocol = "test"
    Config = StallConfig

    async def run(self, context: ConnectorContext) -> None:
        robot = context.robot("s0")
        while True:
            robot.update({"task_id": "idle"})
            await asyncio.sleep(0.05)

    async def handle_command(self, robot: RobotHandle, command: Command) -> CommandReply:
        await asyncio.Event().wait()
        raise AssertionError("never")


class GateConfig(ConnectorConfig):
    type: Literal["gate"] = "gate"


class GateConnector(Connector[GateConfig]):
    """Two robots (g0, g1) slow to answer: every command waits until the test opens the gate (a custom
    ``boom`` then raises)."""

    type_name = "gate"
    protocol = "test"
    Config = GateConfig
    held: ClassVar[list[Command]] = []
    gate: ClassVar[asyncio.Event] = asyncio.Event()

    async def run(self, context: ConnectorContext) -> None:
        robots = [context.robot("g0"), context.robot("g1")]
        while True:
            for robot in robots:
                robot.update({"task_id": "idle"})
            await asyncio.sleep(0.05)

    async def handle_command(self, robot: RobotHandle, command: Command) -> CommandReply:
        type(self).held.append(command)
        await type(self).gate.wait()
        if isinstance(command.action, Custom) and command.action.name == "boom":
            raise RuntimeError("boom")
        return reply(command, CommandStatus.SUCCEEDED, "done")


def _registry() -> Registry:
    class _Plugin:
        @staticmethod
        @hookimpl
        def fleetmesh_connectors() -> list[type[Connector[Any]]]:
            return [KeeperConnector, StallConnector, GateConnector]

        @staticmethod
        @hookimpl
        def fleetmesh_egresses() -> list[type[Egress[Any]]]:
            return [WatcherEgress]

    pm = get_plugin_manager()
    pm.register(_Plugin(), name="command-path-test")
    return Registry(pm)


def _config(tmp_path: Path) -> str:
    """wms may command and read k0 only; erp reads k1 only and commands nothing; fm commands all over the bus."""
    return f"""
        connectors:
          - {{type: keeper, fleet: f}}
        platforms:
          - id: wms
            insecure: true
            read: ["f/k0"]
            command: ["f/k0"]
            egress: {{type: watcher, buffer: {{path: {tmp_path}/wms.sqlite}}}}
          - id: erp
            read: ["f/k1"]
            egress: {{type: watcher, streams: [presence], buffer: {{path: {tmp_path}/erp.sqlite}}}}
          - {{id: fm, token_env: FM_TOKEN, command: ["**"]}}
    """


def _egress(gw: Gateway, platform: str) -> WatcherEgress:
    found = next(e for e in gw.extensions if e.platform.id == platform)
    assert isinstance(found, WatcherEgress)
    return found


async def _online(gw: Gateway) -> None:
    robots = gw.contexts["keeper"].robots
    await wait_until(lambda: len(robots) == 2 and all(r.online for r in robots.values()), message="k0, k1 online")


@pytest.fixture(autouse=True)
def _fresh() -> None:
    KeeperConnector.got = []
    GateConnector.held = []
    GateConnector.gate = asyncio.Event()


async def test_a_command_object_from_an_egress_reaches_the_connector_as_it_is(tmp_path: Path) -> None:
    async with running_gateway(_config(tmp_path), plugins=_registry()) as gw:
        await _online(gw)
        wms = _egress(gw, "wms")
        command = Command(id="c1", fleet="f", robot_id="k0", action=Pause())
        result = await wms.context.command(command)
        assert result.status is CommandStatus.SUCCEEDED and result.message == "kept"
        assert KeeperConnector.got == [command] and KeeperConnector.got[0] is command, "not re-encoded"
        assert command.issuer == "wms"
        assert gw.commands.parsed == 0, "a Command is never parsed"
        refused = await wms.context.command(Command(id="c2", fleet="f", robot_id="k1", action=Pause()))
        assert refused.status is CommandStatus.REJECTED
        assert refused.message == "not permitted: platform 'wms' may not command f/k1"
        assert KeeperConnector.got == [command], "a refused command never reaches the connector"
        assert wms.stats()["commands"] == {"succeeded": 1, "rejected": 1}
        stats = gw.stats_dict()["robots"]
        assert stats["f/k0"]["commands"] == {"succeeded": 1} and not stats["f/k1"].get("commands")


async def test_command_bytes_from_an_egress_are_parsed_once(tmp_path: Path) -> None:
    async with running_gateway(_config(tmp_path), plugins=_registry()) as gw:
        await _online(gw)
        wms = _egress(gw, "wms")
        payload = json.dumps({"id": "b1", "fleet": "f", "robot_id": "k0", "action": {"type": "pause"}}).encode()
        result = await wms.context.command(payload)
        assert result.status is CommandStatus.SUCCEEDED
        assert gw.commands.parsed == 1, "bytes -> Command once, not bytes -> Command -> bytes -> Command"
        assert [c.id for c in KeeperConnector.got] == ["b1"] and KeeperConnector.got[0].issuer == "wms"
        bad = await wms.context.command(b'{"id": "b2", "fleet": "f", "robot_id": "k0", "action": {"type": 7}}')
        assert bad.status is CommandStatus.REJECTED and bad.message.startswith("malformed command: action")
        assert gw.commands.parsed == 2 and len(KeeperConnector.got) == 1


async def test_wildcard_and_unknown_targets_behave_as_before(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FM_TOKEN", "fm-secret")
    async with running_gateway(_config(tmp_path), plugins=_registry()) as gw, consumer_bus(gw) as bus:
        await _online(gw)
        wms = _egress(gw, "wms")
        for fleet, robot in (("f", "*"), ("f", "**"), ("*", "k0")):
            result = await wms.context.command(Command(id="w", fleet=fleet, robot_id=robot, action=Pause()))
            assert result.status is CommandStatus.REJECTED and "is not one robot" in result.message, (fleet, robot)
        # a wildcard get reaches no robot: the queryables compare the key exactly, and say so
        with pytest.raises(QueryError, match="exact key only"):
            await bus.get(
                "fleetmesh/robot/f/*/cmd",
                Command(id="w2", fleet="f", robot_id="k0", action=Pause()).model_dump_json(),
                timeout=2.0,
                attachment=json.dumps({"platform": "fm", "token": "fm-secret"}),
            )
        sent = await FleetClient(bus, "fm", "fm-secret").send("f", "k1", Pause(), command_id="ok")
        assert sent.status is CommandStatus.SUCCEEDED
        forged = await FleetClient(bus, "fm", "wrong").send("f", "k1", Pause(), command_id="forged")
        assert forged.status is CommandStatus.REJECTED and "bad credentials" in forged.message
        assert [c.id for c in KeeperConnector.got] == ["ok"]


async def test_hostile_credentials_are_answered_bad_credentials_and_counted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A token with a non-ASCII character made ``hmac.compare_digest`` raise, and an attachment nested too deep
    for the parser raised RecursionError: the get got an error instead of a CommandReply, uncounted, and each
    logged a traceback. Now each is one counted ``rejected`` reply."""
    monkeypatch.setenv("FM_TOKEN", "fm-secret")
    hostile = {
        "non-ASCII token": json.dumps({"platform": "fm", "token": "fm-sécret"}),
        "lone surrogate": '{"platform": "fm", "token": "\\ud800"}',
        "token not text": json.dumps({"platform": "fm", "token": ["fm-secret"]}),
        "deep attachment": "[" * 100_000,
        "deep token": '{"platform": "fm", "token": ' + "[" * 100_000,
    }
    async with running_gateway(_config(tmp_path), plugins=_registry()) as gw, consumer_bus(gw) as bus:
        await _online(gw)
        command = Command(id="h", fleet="f", robot_id="k1", action=Pause()).model_dump_json()
        for name, attachment in hostile.items():
            [answer] = await bus.get(keys.cmd("f", "k1"), command, attachment=attachment, timeout=5.0)
            result = answer.model(CommandReply)
            assert result.status is CommandStatus.REJECTED, (name, result)
            assert result.message in (
                "not permitted: bad credentials for platform 'fm'",
                "not permitted: no platform credentials",
            ), (name, result.message)
        assert KeeperConnector.got == []
        assert gw.stats_dict()["robots"]["f/k1"]["commands"] == {"rejected": len(hostile)}
        sent = await FleetClient(bus, "fm", "fm-secret").send("f", "k1", Pause(), command_id="ok")
        assert sent.status is CommandStatus.SUCCEEDED and [c.id for c in KeeperConnector.got] == ["ok"]


async def test_a_flood_of_refused_commands_costs_one_log_line_per_platform_and_interval(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """The bus's refusals were rate-limited by the platform id the sender claims (a new id each command: a line
    each), an egress's refusals not at all. Now one line per configured platform, and one for every other claim,
    per ``log_interval``; every refusal is still counted and answered, and good commands go through."""
    monkeypatch.setenv("FM_TOKEN", "fm-secret")
    caplog.set_level(logging.WARNING)
    flood = 50
    config = _config(tmp_path).replace("connectors:", "gateway: {log_interval: 3600}\n        connectors:", 1)
    async with running_gateway(config, plugins=_registry()) as gw, consumer_bus(gw) as bus:
        await _online(gw)
        wms = _egress(gw, "wms")
        # a refused command's id is the sender's, of any length: its reply echoes it whole, its log line does not
        long_id = "L" * 100_000
        huge = await FleetClient(bus, "fm", "x").send("f", "k1", Pause(), command_id=long_id)
        assert huge.status is CommandStatus.REJECTED and huge.id == long_id
        for i in range(flood):
            forged = await FleetClient(bus, f"forged-{i}", "x").send("f", "k1", Pause(), command_id=f"u{i}")
            assert forged.status is CommandStatus.REJECTED and "unknown platform" in forged.message
            wrong = await FleetClient(bus, "fm", f"guess-{i}").send("f", "k1", Pause(), command_id=f"w{i}")
            assert wrong.status is CommandStatus.REJECTED and "bad credentials" in wrong.message
            denied = await wms.context.command(Command(id=f"d{i}", fleet="f", robot_id="k1", action=Pause()))
            assert denied.status is CommandStatus.REJECTED and "may not command f/k1" in denied.message
        sent = await FleetClient(bus, "fm", "fm-secret").send("f", "k1", Pause(), command_id="ok")
        assert sent.status is CommandStatus.SUCCEEDED
        assert gw.stats_dict()["robots"]["f/k1"]["commands"] == {"rejected": 2 * flood + 1, "succeeded": 1}
        assert wms.stats()["commands"] == {"rejected": flood}
    refusals = [r.getMessage() for r in caplog.records if r.getMessage().startswith("refused command")]
    assert len(refusals) == 3, refusals[:5]
    assert refusals[0].startswith("refused command LLL") and len(refusals[0]) < 300  # not the 100,000 Ls
    assert {m.split(" from ", 1)[1].split(" ", 1)[0] for m in refusals} == {"'forged-0'", "'fm'", "wms"}


async def test_an_unreadable_answer_from_another_gateway_is_a_failed_reply(tmp_path: Path) -> None:
    """A command an egress sends over the bus (its robot served elsewhere), and the SDK's FleetClient.send, took
    the first answer as a CommandReply: a peer answering with something else (garbage, another schema) made them
    raise (the egress's command never got a reply). Now it is a ``failed`` reply saying so; a sound answer is
    used."""
    config = _config(tmp_path).replace('command: ["f/k0"]', 'command: ["f/k0", "g/*"]', 1)
    async with running_gateway(config, plugins=_registry()) as gw, consumer_bus(gw) as rogue:
        await _online(gw)
        wms = _egress(gw, "wms")
        answers = {"g/junk": b"\xff not json", "g/other": b'{"robot_id": "x", "fleet": "g"}'}

        def answer(query: Any) -> None:
            key = str(query.key_expr)
            robot = "/".join(key.split("/")[2:4])
            if robot == "g/sound":
                command = Command.model_validate_json(query.payload.to_bytes())
                query.reply(key, reply(command, CommandStatus.SUCCEEDED, "elsewhere").model_dump_json())
            else:
                query.reply(key, answers[robot])

        rogue.queryable("fleetmesh/robot/g/*/cmd", answer)
        client = FleetClient(gw.bus)

        async def answered() -> bool:  # the queryable is declared on another session: until it is known there
            return (await client.send("g", "sound", Pause(), timeout=2)).status is CommandStatus.SUCCEEDED

        await wait_until(answered, message="the other gateway's queryable reached")
        for robot in ("junk", "other"):
            result = await wms.context.command(Command(id=robot, fleet="g", robot_id=robot, action=Pause()))
            assert result.status is CommandStatus.FAILED, (robot, result)
            assert result.message.startswith(f"unreadable answer for g/{robot}: "), result.message
            sent = await client.send("g", robot, Pause())  # the SDK's client raised ValidationError
            assert sent.status is CommandStatus.FAILED and sent.message.startswith(f"unreadable answer for g/{robot}")
        sound = await wms.context.command(Command(id="s", fleet="g", robot_id="sound", action=Pause()))
        assert (sound.status, sound.message) == (CommandStatus.SUCCEEDED, "elsewhere")


async def test_a_reply_carries_no_megabytes_of_what_the_robot_said() -> None:
    """A connector put what its robot said into the reply (an HTTP error body, a service's text): a robot saying
    1 MB sent 1 MB to the platform and every log of the reply. Every reply's message is cut at
    MAX_REPLY_MESSAGE characters, saying so."""
    from fleetmesh.gateway.contracts.commands import MAX_REPLY_MESSAGE

    async with (
        running_gateway("connectors: [{type: keeper, fleet: f}]", plugins=_registry()) as gw,
        consumer_bus(gw) as bus,
    ):
        await _online(gw)
        said = await FleetClient(bus).send("f", "k0", Custom(name="chatter"))
        assert said.status is CommandStatus.FAILED and said.message.startswith("robot said: blah blah"), said
        assert len(said.message) < MAX_REPLY_MESSAGE + 50 and said.message.endswith("(cut, 1000012 characters)")


@pytest.mark.parametrize("platforms", ["", "platforms: [{id: fm, token_env: FM_TOKEN, command: ['**']}]"])
async def test_the_issuer_is_never_the_payloads(platforms: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """With no platforms configured (a single-tenant bus) a command's ``issuer`` reached the connector and the
    egresses as the payload said: any sender could name itself ``fm``. It is now the credentials' platform, or
    none; with platforms, as before, the authenticated one."""
    monkeypatch.setenv("FM_TOKEN", "fm-secret")
    config = f"connectors: [{{type: keeper, fleet: f}}]\n{platforms}\n"
    async with running_gateway(config, plugins=_registry()) as gw, consumer_bus(gw) as bus:
        await _online(gw)
        command = Command(id="i1", fleet="f", robot_id="k0", action=Pause(), issuer="fm").model_dump_json()
        attachment = json.dumps({"platform": "fm", "token": "fm-secret"}) if platforms else None
        [answer] = await bus.get(keys.cmd("f", "k0"), command, attachment=attachment, timeout=5.0)
        assert answer.model(CommandReply).status is CommandStatus.SUCCEEDED
        [got] = KeeperConnector.got
        assert got.issuer == ("fm" if platforms else None)
        if platforms:  # an issuer claimed in the payload is not what decides
            forged = Command(id="i2", fleet="f", robot_id="k0", action=Pause(), issuer="erp").model_dump_json()
            await bus.get(keys.cmd("f", "k0"), forged, attachment=attachment, timeout=5.0)
            assert KeeperConnector.got[-1].issuer == "fm"


async def test_a_far_deadline_cannot_outlast_the_gateways_command_timeout() -> None:
    """A command's deadline replaced the gateway's command_timeout instead of bounding it: a deadline in 2999
    kept a command that never ends (a ROS 2 teleop publishing cmd_vel, a goal never reached) running for as
    long, past every bound the operator set. Now the sooner of the two ends it: ``timeout``."""
    config = "gateway: {command_timeout: 1}\nconnectors: [{type: stall, fleet: f}]\n"
    async with running_gateway(config, plugins=_registry()) as gw, consumer_bus(gw) as bus:
        robot = await wait_until(lambda: gw.contexts["stall"].robots.get(("f", "s0")), message="s0")
        await wait_until(lambda: robot.online, message="s0 online")
        for deadline in ("2999-01-01T00:00:00Z", None):
            command = Command(id="far", fleet="f", robot_id="s0", action=Pause(), deadline=deadline)
            [answer] = await bus.get(keys.cmd("f", "s0"), command.model_dump_json(), timeout=20.0)
            result = answer.model(CommandReply)
            assert (result.status, result.message) == (CommandStatus.TIMEOUT, "no outcome within 1.0 s"), deadline


async def test_egresses_are_told_of_commands_to_robots_they_may_read(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("FM_TOKEN", "fm-secret")
    async with running_gateway(_config(tmp_path), plugins=_registry()) as gw, consumer_bus(gw) as bus:
        await _online(gw)
        wms, erp = _egress(gw, "wms"), _egress(gw, "erp")
        client = FleetClient(bus, "fm", "fm-secret")
        await client.send("f", "k0", Pause(), command_id="to-k0")
        await client.send("f", "k1", Pause(), command_id="to-k1")
        await wms.context.command(Command(id="own", fleet="f", robot_id="k0", action=Pause()))
        await FleetClient(bus, "fm", "wrong").send("f", "k1", Pause(), command_id="refused")
    assert [(c.id, r.status.value if r else None) for c, r in wms.seen] == [
        ("to-k0", None),
        ("to-k0", "succeeded"),
        ("own", None),
        ("own", "succeeded"),
    ]
    assert [(c.id, r.status.value if r else None) for c, r in erp.seen] == [("to-k1", None), ("to-k1", "succeeded")]
    assert wms.seen[0][0] is wms.seen[1][0], "the same command object, set off and settled"


async def test_the_tap_builds_no_model_for_what_no_egress_takes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    built: list[str] = []
    model = Encoded.model

    def counting(self: Encoded[Any]) -> Any:
        built.append(self.kind.__name__)
        return model(self)

    async with running_gateway(_config(tmp_path), plugins=_registry()) as gw:
        wms, erp = _egress(gw, "wms"), _egress(gw, "erp")
        await wait_until(lambda: len(wms.encoded) >= 20, message="states of k0 to wms")
        monkeypatch.setattr(Encoded, "model", counting)
        before = len(wms.encoded)
        await wait_until(lambda: len(wms.encoded) >= before + 20, message="more states")
        monkeypatch.undo()
    assert {k.rsplit("/", 2)[-2] for k in wms.encoded} == {"k0"}, "wms reads k0 only"
    assert all(k.endswith("/presence") and "/k1/" in k for k in erp.encoded), "erp: presence of k1 only"
    # every state published meanwhile: k0's (taken by wms) and k1's (taken by nobody: erp takes presence only)
    assert 0 < len(built) <= len(wms.encoded) - before + 2, "a model only for what an egress takes"


def _gate_config(tmp_path: Path, gateway: str = "") -> str:
    """fm commands everything over the bus; wms commands fleets f and g through its egress."""
    return f"""
        gateway: {{log_interval: 3600{gateway}}}
        connectors: [{{type: gate, fleet: f}}]
        platforms:
          - {{id: fm, token_env: FM_TOKEN, command: ["**"]}}
          - id: wms
            insecure: true
            command: ["f/*", "g/*"]
            egress: {{type: watcher, buffer: {{path: {tmp_path}/wms.sqlite}}}}
    """


async def _gate_online(gw: Gateway) -> None:
    robots = gw.contexts["gate"].robots
    await wait_until(lambda: len(robots) == 2 and all(r.online for r in robots.values()), message="g0, g1 online")


async def test_a_flood_of_slow_commands_is_answered_busy_and_nothing_else_is_lost(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """Commands in flight had no bound: a flood of permitted commands to a robot slow to answer held a task and
    a query each, without end. Past ``max_commands_per_robot`` (16 by default) a platform's command to that robot
    is now answered ``busy`` at once, counted and logged once per interval; the commands in flight, the other
    platforms and the other robots go on as before."""
    monkeypatch.setenv("FM_TOKEN", "fm-secret")
    caplog.set_level(logging.WARNING)
    async with running_gateway(_gate_config(tmp_path), plugins=_registry()) as gw, consumer_bus(gw) as bus:
        await _gate_online(gw)
        fm, wms = FleetClient(bus, "fm", "fm-secret"), _egress(gw, "wms")
        slow = [asyncio.ensure_future(fm.send("f", "g0", Pause(), command_id=f"h{i}", timeout=120)) for i in range(16)]
        await wait_until(lambda: len(GateConnector.held) == 16, message="16 commands held by g0")
        flood = 40
        for i in range(flood):  # answered while the 16 are held: nothing waits for them
            busy = await fm.send("f", "g0", Pause(), command_id=f"b{i}", timeout=30)
            assert (busy.id, busy.status) == (f"b{i}", CommandStatus.REJECTED), busy
            assert busy.message == (
                "busy: 16 commands in flight from platform 'fm' to f/g0 (gateway.max_commands_per_robot); retry later"
            )
        others = [
            asyncio.ensure_future(wms.context.command(Command(id="wms-g0", fleet="f", robot_id="g0", action=Pause()))),
            asyncio.ensure_future(fm.send("f", "g1", Pause(), command_id="fm-g1", timeout=120)),
        ]
        await wait_until(lambda: len(GateConnector.held) == 18, message="another platform and another robot served")
        assert gw.stats_dict()["commands"] == {"in_flight": {"fm": 17, "wms": 1}, "busy": {"fm": flood}}
        metrics = {f.name: [(s.labels, s.value) for s in f.samples] for f in GatewayCollector(gw).collect()}
        assert metrics["fleetmesh_commands_in_flight"] == [({"platform": "fm"}, 17), ({"platform": "wms"}, 1)]
        assert metrics["fleetmesh_commands_busy"] == [({"platform": "fm"}, flood)]
        GateConnector.gate.set()
        done = await asyncio.gather(*slow, *others)
        assert [(r.id, r.status) for r in done] == [
            *((f"h{i}", CommandStatus.SUCCEEDED) for i in range(16)),
            ("wms-g0", CommandStatus.SUCCEEDED),
            ("fm-g1", CommandStatus.SUCCEEDED),
        ]
        assert gw.stats_dict()["commands"]["in_flight"] == {}, "every slot given back"
        again = await fm.send("f", "g0", Pause(), command_id="again", timeout=30)
        assert again.status is CommandStatus.SUCCEEDED
        assert gw.stats_dict()["robots"]["f/g0"]["commands"] == {"succeeded": 18, "rejected": flood}
        assert wms.stats()["commands"] == {"succeeded": 1}
    busy_lines = [r.getMessage() for r in caplog.records if ": busy: " in r.getMessage()]
    assert busy_lines == [
        "refused command b0 to f/g0: busy: 16 commands in flight from platform 'fm' to f/g0 "
        "(gateway.max_commands_per_robot)"
    ]


async def test_the_platform_bound_spans_its_robots_remote_ones_too(tmp_path: Path) -> None:
    """``max_commands_per_platform`` bounds what one platform holds in flight over every robot, a robot of another
    gateway (sent over the bus) included; a command that ends in an error gives its slot back too."""
    config = _gate_config(tmp_path, ", max_commands_per_platform: 2")
    async with running_gateway(config, plugins=_registry()) as gw:
        await _gate_online(gw)
        wms = _egress(gw, "wms")
        held = [
            asyncio.ensure_future(wms.context.command(Command(id=r, fleet="f", robot_id=r, action=Pause())))
            for r in ("g0", "g1")
        ]
        await wait_until(lambda: len(GateConnector.held) == 2, message="g0 and g1 hold one command each")
        for fleet, robot in (("f", "g0"), ("g", "far")):
            busy = await wms.context.command(Command(id="x", fleet=fleet, robot_id=robot, action=Pause()))
            assert (busy.status, busy.message) == (
                CommandStatus.REJECTED,
                "busy: 2 commands in flight from platform 'wms' (gateway.max_commands_per_platform); retry later",
            ), (fleet, robot)
        assert gw.stats_dict()["commands"] == {"in_flight": {"wms": 2}, "busy": {"wms": 2}}
        GateConnector.gate.set()
        assert [r.status for r in await asyncio.gather(*held)] == [CommandStatus.SUCCEEDED] * 2
        boom = await wms.context.command(Command(id="boom", fleet="f", robot_id="g0", action=Custom(name="boom")))
        assert boom.status is CommandStatus.FAILED and boom.message == "RuntimeError: boom"
        far = await wms.context.command(Command(id="far", fleet="g", robot_id="far", action=Pause()))
        assert far.status is CommandStatus.UNREACHABLE, "sent over the bus: no gateway serves g/far"
        assert gw.commands.in_flight.platforms == {}
        assert wms.stats()["commands"] == {"rejected": 2, "succeeded": 2, "failed": 1, "unreachable": 1}


async def test_one_custom_action_can_be_allowed_by_its_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``actions: [custom]`` allowed every custom action and no entry allowed one alone (a platform allowed to
    calibrate could also send any other vendor action). ``custom:<name>`` now allows the custom action of that
    exact name only; ``custom`` still allows them all."""
    monkeypatch.setenv("FM_TOKEN", "fm-secret")
    monkeypatch.setenv("OPS_TOKEN", "ops-secret")
    config = f"""
        connectors: [{{type: keeper, fleet: f}}]
        platforms:
          - {{id: fm, token_env: FM_TOKEN, command: ["**"], actions: [pause, "custom:calibrate"]}}
          - {{id: ops, token_env: OPS_TOKEN, command: ["**"], actions: [custom]}}
          - id: wms
            insecure: true
            command: ["f/*"]
            actions: ["custom:calibrate"]
            egress: {{type: watcher, buffer: {{path: {tmp_path}/wms.sqlite}}}}
    """
    async with running_gateway(config, plugins=_registry()) as gw, consumer_bus(gw) as bus:
        await _online(gw)
        fm, ops, wms = FleetClient(bus, "fm", "fm-secret"), FleetClient(bus, "ops", "ops-secret"), _egress(gw, "wms")
        cases = [
            (fm, Custom(name="calibrate", params={"axis": "x"}), None),
            (fm, Pause(), None),
            (fm, Custom(name="self_destruct"), "platform 'fm' may not send 'custom:self_destruct'"),
            (fm, Custom(name="Calibrate"), "platform 'fm' may not send 'custom:Calibrate'"),
            (fm, Resume(), "platform 'fm' may not send 'resume'"),
            (ops, Custom(name="self_destruct"), None),
            (ops, Pause(), "platform 'ops' may not send 'pause'"),
        ]
        for i, (client, action, refused) in enumerate(cases):
            result = await client.send("f", "k0", action, command_id=f"c{i}")
            expected = (
                (CommandStatus.REJECTED, f"not permitted: {refused}") if refused else (CommandStatus.SUCCEEDED, "kept")
            )
            assert (result.status, result.message) == expected, (client.platform, action)
        for name, status in (("calibrate", CommandStatus.SUCCEEDED), ("reboot", CommandStatus.REJECTED)):
            result = await wms.context.command(Command(id=name, fleet="f", robot_id="k0", action=Custom(name=name)))
            assert result.status is status, result
        assert [(c.id, c.issuer) for c in KeeperConnector.got] == [
            ("c0", "fm"),
            ("c1", "fm"),
            ("c5", "ops"),
            ("calibrate", "wms"),
        ]


@pytest.mark.parametrize("entry", ["calibrate", "'custom:'", "'custom: x'", "Pause"])
def test_an_unknown_action_in_a_platforms_actions_is_a_config_error_at_its_place(entry: str) -> None:
    """An ``actions`` entry that named no action (a custom action's bare name, a typo) loaded and never matched
    anything: the platform was refused what its config seemed to allow. It is now a config error at the entry,
    saying what is expected."""
    text = f"platforms:\n  - {{id: fm, insecure: true, command: ['**'], actions: [pause, {entry}]}}\n"
    with pytest.raises(ConfigError) as err:
        load_config("p.yaml", _registry(), text=text)
    message = str(err.value)
    column = text.splitlines()[1].index(entry) + 1
    assert f"p.yaml:2:{column}: platforms[0].actions[1]: unknown action " in message, message
    assert "custom:<name> for one custom action" in message
    assert load_config("p.yaml", _registry(), text=text.replace(entry, "'custom:calibrate'")).platforms[0].actions == [
        "pause",
        "custom:calibrate",
    ]
