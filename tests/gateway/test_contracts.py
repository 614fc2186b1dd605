"""The plugin contracts: what a robot handle counts, when it is down, and the one error base."""

from __future__ import annotations

import importlib

import pytest
from pydantic import Field, ValidationError

from fleetmesh.gateway.configmodels import BusConfig, GatewaySection, ServiceConfig
from fleetmesh.gateway.contracts.connector import ConnectorContext, RobotRefused
from fleetmesh.gateway.contracts.service import Service
from fleetmesh.gateway.engine.sim import SimConfig, SimConnector
from fleetmesh.gateway.errors import ConnectorError
from fleetmesh.gateway.infra.bus import Bus
from fleetmesh.gateway.infra.counters import GatewayStats
from fleetmesh.gateway.lang.normalize import StateNormalizer
from fleetmesh.gateway.testing import free_port


@pytest.fixture
async def context():
    async with Bus(BusConfig(listen=[f"tcp/127.0.0.1:{free_port()}"])) as bus:
        connector = SimConnector(SimConfig(type="sim", name="t", offline_after=2))
        ctx = ConnectorContext(connector, bus, GatewayStats("gw"), GatewaySection())
        yield ctx
        ctx.close()


async def test_a_rejected_payload_counts_as_received_once(context: ConnectorContext) -> None:
    robot = context.robot("r1")
    robot.reject("bad_json", "not JSON")
    assert (robot.counters.received, dict(robot.counters.rejected)) == (1, {"bad_json": 1})
    assert not robot.ingest({"pos": {}}, state=StateNormalizer({"pose.x": {"path": "pos.x"}}))  # mapped: counted once
    assert (robot.counters.received, dict(robot.counters.rejected)) == (2, {"bad_json": 1, "mapping": 1})
    robot.reject("short_response", "a part of the last poll", counted=True)
    assert robot.counters.received == 2 and robot.counters.rejected["short_response"] == 1
    assert context.counters.received == 2  # the connector's roll-up agrees


async def test_down_after_offline_after_failures_until_one_success(context: ConnectorContext) -> None:
    robot = context.robot("r1")
    assert robot.succeeded() is False  # nothing to recover from
    robot.failure("refused", "connection")
    assert (robot.failures, robot.down) == (1, False)
    robot.failure("refused", "connection")
    assert (robot.failures, robot.down, robot.online) == (2, True, False)
    assert robot.succeeded() is True  # the recovery: a backoff resets once
    assert (robot.failures, robot.down) == (0, False) and robot.succeeded() is False
    robot.failure("refused", "connection")
    robot.failure("refused", "connection")
    robot.set_online("answered")  # an online robot is no longer down either
    assert (robot.failures, robot.down, robot.online) == (0, False, True)


@pytest.mark.parametrize(
    ("module", "root"),
    [
        ("fleetmesh.connectors.rest.errors", "RestError"),
        ("fleetmesh.connectors.mqtt.errors", "MQTTError"),
        ("fleetmesh.connectors.tcp.errors", "TcpError"),
        ("fleetmesh.connectors.modbus.errors", "ModbusConnectorError"),
        ("fleetmesh.connectors.ros2.errors", "Ros2Error"),
    ],
)
def test_every_connector_error_has_the_one_base_and_a_category(module: str, root: str) -> None:
    mod = importlib.import_module(module)
    classes = [getattr(mod, name) for name in mod.__all__ if isinstance(getattr(mod, name), type)]
    assert issubclass(getattr(mod, root), ConnectorError)
    for cls in classes:
        assert issubclass(cls, ConnectorError), cls
        assert isinstance(cls.category, str | property), cls


def test_a_refused_robot_id_is_a_connector_error() -> None:
    assert issubclass(RobotRefused, ConnectorError) and issubclass(RobotRefused, ValueError)


class _EveryConfig(ServiceConfig):
    every: float = Field(1.0, gt=0)
    site: str


class _OtherConfig(ServiceConfig):
    """Another service's model holding the same keys (what a block validated elsewhere may be)."""

    every: float
    site: str


class _EveryService(Service[_EveryConfig]):
    type_name = "every"
    Config = _EveryConfig


def test_a_service_gets_its_own_config_model_from_the_base() -> None:
    own = _EveryConfig(type="every", name="tick", every=2.5, site="hall")
    assert _EveryService(own).config is own  # already its model: kept as it is
    # a block validated by another model is validated again by the service's Config: its checks ran
    again = _EveryService(_OtherConfig(type="every", name="tick", site="hall", every=3.0))
    assert type(again.config) is _EveryConfig and (again.config.every, again.config.site, again.name) == (
        3.0,
        "hall",
        "tick",
    )
    with pytest.raises(ValidationError, match="greater than 0"):
        _EveryService(_OtherConfig(type="every", name="tick", site="hall", every=-1.0))
    with pytest.raises(ValidationError, match="site"):
        _EveryService(ServiceConfig(type="every", name="tick"))
