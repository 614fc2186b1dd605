"""Fixtures for the ROS 2 connector: a real Zenoh router for the ROS side, stand-in Nav2 robots
(examples/robots/ros2_robot.py, in this process or in their own), and a gateway config."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import zenoh

from fleetmesh.connectors.ros2.types import TypeRegistry
from fleetmesh.gateway.testing import free_port, import_script

REPO = Path(__file__).resolve().parents[3]
ROBOT_SCRIPT = REPO / "examples" / "robots" / "ros2_robot.py"


@pytest.fixture(scope="session")
def ros2() -> ModuleType:
    """The stand-in robot's module."""
    return import_script(ROBOT_SCRIPT, "fleetmesh_example_ros2_robot")


@pytest.fixture(scope="session")
def jazzy(ros2: ModuleType) -> TypeRegistry:
    """A Jazzy type registry with the stand-in's extra interfaces."""
    return TypeRegistry("jazzy", ros2.INTERFACES)


@pytest.fixture
def router(ros2: ModuleType) -> Iterator[str]:
    """A Zenoh router on 127.0.0.1 (the ROS side's rmw_zenohd); yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(ros2.zenoh_conf([endpoint], [], "router"))
    try:
        yield endpoint
    finally:
        session.close()


@pytest.fixture
def robots(ros2: ModuleType, router: str, jazzy: TypeRegistry) -> Iterator[Callable[..., Any]]:
    """``make(namespace, **kw)`` starts a stand-in robot on the router, closed at the end."""
    made: list[Any] = []

    def make(namespace: str, **kw: Any) -> Any:
        kw.setdefault("types", jazzy if kw.get("distro", "jazzy") == "jazzy" else None)
        robot = ros2.Robot(namespace, connect=[router], **kw)
        made.append(robot)
        return robot

    yield make
    for r in made:
        if r.running:
            r.close()


class RobotProcess:
    """Stand-in robots in their own process (their own Zenoh sessions): killing it is a robot vanishing."""

    def __init__(self, router: str, *args: str):
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            [sys.executable, str(ROBOT_SCRIPT), "--connect", router, *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line.startswith("ready"):
            raise RuntimeError(f"robot process failed: {line}{self.proc.stderr.read() if self.proc.stderr else ''}")

    def kill(self) -> None:
        """SIGKILL: no clean shutdown; the router drops the session and its tokens."""
        self.proc.kill()
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.kill()


@pytest.fixture
def robot_process(router: str) -> Iterator[Callable[..., RobotProcess]]:
    """``start(*args)`` runs examples/robots/ros2_robot.py in a subprocess on the router."""
    started: list[RobotProcess] = []

    def start(*args: str) -> RobotProcess:
        p = RobotProcess(router, *args)
        started.append(p)
        return p

    yield start
    for p in started:
        p.stop()


@pytest.fixture
def gateway_yaml(router: str) -> Callable[..., str]:
    """``make(robots, extra="")``: a gateway config with one ros2 connector (``nav2``, fleet ``amr``) towards
    the router; ``robots`` is the YAML list body, ``extra`` more keys of the connector block."""

    def make(robots: str, extra: str = "", fleet: str = "amr") -> str:
        return _gateway_yaml(router, robots, extra, fleet)

    return make


def _gateway_yaml(router: str, robots: str, extra: str, fleet: str) -> str:
    return f"""
gateway: {{id: gw-ros2, command_timeout: 20}}
connectors:
  - type: ros2
    name: nav2
    fleet: {fleet}
    zenoh: {{mode: client, connect: [{router}], listen: []}}
{extra}
    robots:
{robots}
"""
