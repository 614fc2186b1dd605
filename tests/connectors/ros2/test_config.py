"""The ros2 block: validation, inheritance from the connector level, the type registry's extras."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from pydantic import ValidationError

from fleetmesh.connectors.ros2.config import Ros2Config
from fleetmesh.connectors.ros2.errors import EncodeError, UnknownTypeError
from fleetmesh.connectors.ros2.types import TypeRegistry
from fleetmesh.gateway.config import load_config
from fleetmesh.gateway.contracts.plugins import registry

REPO = Path(__file__).resolve().parents[3]


def cfg(**kw: Any) -> Ros2Config:
    return Ros2Config.model_validate({"type": "ros2", **kw})


def test_a_nav2_robot_needs_only_its_namespace() -> None:
    c = cfg(profile="nav2", robots=[{"id": "robot1", "namespace": "robot1"}])
    r = c.settings(c.robots[0])
    assert (r.namespace, r.transport, r.presence, r.profile) == ("/robot1", "rmw_zenoh", "liveliness", "nav2")
    assert r.nav2 is not None and r.nav2.navigate_to_pose == "navigate_to_pose"


def test_robot_settings_win_over_the_connector_level() -> None:
    c = cfg(
        profile="nav2",
        transport="bridge",
        robots=[{"id": "a", "namespace": "/a"}, {"id": "b", "namespace": "/b", "transport": "rmw_zenoh"}],
    )
    a, b = (c.settings(r) for r in c.robots)
    assert (a.transport, a.presence, a.stale_after) == ("bridge", "messages", 5.0)
    assert (b.transport, b.presence) == ("rmw_zenoh", "liveliness")


@pytest.mark.parametrize(
    "bad, words",
    [
        ({"robots": []}, "at least 1"),
        ({"robots": [{"id": "a"}]}, "give topics"),
        ({"profile": "nav2", "robots": [{"id": "a"}, {"id": "a"}]}, "twice"),
        ({"profile": "nav2", "robots": [{"id": "a/b"}]}, "robot id"),
        ({"profile": "nav2", "robots": [{"id": "a", "namespace": "/a//b"}]}, "not a ROS name"),
        ({"profile": "nav2", "robots": [{"id": "a", "transport": "bridge", "presence": "liveliness"}]}, "liveliness"),
        (
            {
                "robots": [
                    {"id": "a", "topics": [{"topic": "odom", "type": "nav_msgs/Odometry", "state": {"pose.x": "x"}}]}
                ]
            },
            "not a ROS 2 msg type",
        ),
        (
            {"robots": [{"id": "a", "topics": [{"topic": "odom", "type": "nav_msgs/msg/Odometry"}]}]},
            "state or telemetry",
        ),
        (
            {
                "profile": "nav2",
                "robots": [{"id": "a", "commands": {"x": {"service": "s", "topic": "t", "type": "a/srv/B"}}}],
            },
            "exactly one",
        ),
        (
            {"profile": "nav2", "robots": [{"id": "a", "commands": {"x": {"service": "s", "type": "a/msg/B"}}}]},
            "srv type",
        ),
        ({"profile": "nav2", "robots": [{"id": "a", "colour": "red"}]}, "Extra inputs"),
    ],
)
def test_bad_configs_say_why(bad: dict[str, Any], words: str) -> None:
    with pytest.raises(ValidationError, match=words):
        cfg(**bad)


def test_message_files_are_the_configs_own_regular_files(tmp_path: Path) -> None:
    """A message file's path was read as given, relative to wherever the gateway was started (under systemd,
    /), and a FIFO there blocked the gateway's start in read_text. It is now relative to the config's folder,
    like every file a config names, and must be a regular file, checked at load with its position."""
    import os

    from fleetmesh.gateway.config import ConfigError, load_config
    from fleetmesh.gateway.contracts.plugins import registry

    (tmp_path / "msgs").mkdir()
    (tmp_path / "msgs" / "Beacon.msg").write_text("int32 strength\n")
    os.mkfifo(tmp_path / "msgs" / "Fifo.msg")
    block = (
        "connectors:\n  - type: ros2\n    fleet: fr\n    message_files: {{my_msgs/msg/Beacon: {path}}}\n"
        "    robots: [{{id: r1, topics: [{{topic: beacon, type: my_msgs/msg/Beacon,\n"
        "      telemetry: {{beacon: {{strength: {{path: strength}}}}}}}}]}}]\n"
    )
    good = tmp_path / "gw.yaml"
    good.write_text(block.format(path="msgs/Beacon.msg"))
    [ros2] = load_config(good, registry()).connectors
    assert isinstance(ros2, Ros2Config)
    assert ros2.definitions() == {"my_msgs/msg/Beacon": "int32 strength\n"}
    for path, words in (("msgs/Fifo.msg", "not a regular file"), ("msgs/Gone.msg", "no such file")):
        good.write_text(block.format(path=path))
        with pytest.raises(ConfigError, match=words) as err:
            load_config(good, registry())
        assert "gw.yaml:4:" in str(err.value), str(err.value)


def test_custom_interfaces_from_config_and_files(tmp_path: Path) -> None:
    path = tmp_path / "Status.msg"
    path.write_text("uint8 IDLE=0\nuint8 mode\nfloat32 charge\nstring[] faults\n")
    c = cfg(
        robots=[
            {
                "id": "a",
                "topics": [
                    {
                        "topic": "status",
                        "type": "acme_msgs/msg/Status",
                        "state": {"battery.percent": {"path": "charge", "unit": "fraction"}},
                    }
                ],
            }
        ],
        message_files={"acme_msgs/msg/Status": str(path)},
        messages={
            "acme_msgs/srv/Beep": "uint8 times\n---\nbool ok\n",
            "acme_msgs/action/Lift": "float32 height\n---\nbool done\n---\nfloat32 current\n",
        },
    )
    reg = TypeRegistry("jazzy", c.definitions())
    raw = reg.encode({"mode": 2, "charge": 0.5, "faults": ["a", "b"]}, "acme_msgs/msg/Status")
    assert reg.decode(raw, "acme_msgs/msg/Status") == {"mode": 2, "charge": 0.5, "faults": ["a", "b"]}
    for part in (
        "acme_msgs/srv/Beep_Request",
        "acme_msgs/action/Lift_SendGoal_Request",
        "acme_msgs/action/Lift_FeedbackMessage",
        "acme_msgs/action/Lift_GetResult_Response",
    ):
        assert part in reg
    assert reg.type_hash("acme_msgs/srv/Beep").startswith("RIHS01_")
    with pytest.raises(EncodeError, match="no field 'colour'"):
        reg.encode({"colour": 1}, "acme_msgs/msg/Status")
    with pytest.raises(UnknownTypeError):
        reg.decoder("acme_msgs/msg/Nothing")
    with pytest.raises(UnknownTypeError, match="bad message definition"):
        TypeRegistry("jazzy", {"acme_msgs/msg/Bad": "float32 x=abc"})
    with pytest.raises(UnknownTypeError, match="unknown type 'acme_msgs/msg/Missing'"):
        TypeRegistry("jazzy", {"acme_msgs/msg/Bad": "acme_msgs/Missing inner"})


def test_humble_and_jazzy_nav2_results_differ() -> None:
    assert "nav2_msgs/action/NavigateToPose_Result" in TypeRegistry("humble")
    humble = TypeRegistry("humble").store.fielddefs["nav2_msgs/action/NavigateToPose_Result"][1]
    jazzy = TypeRegistry("jazzy").store.fielddefs["nav2_msgs/action/NavigateToPose_Result"][1]
    assert [n for n, _ in humble] == ["result"] and [n for n, _ in jazzy] == ["error_code", "error_msg"]


def test_the_example_configs_load() -> None:
    for name in ("ros2_rmw_zenoh.yaml", "ros2_bridge.yaml"):
        loaded = load_config(REPO / "examples" / "configs" / name, registry())
        block = loaded.connectors[0]
        assert isinstance(block, Ros2Config) and block.robots
