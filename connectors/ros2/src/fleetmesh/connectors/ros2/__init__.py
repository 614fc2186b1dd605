"""fleetmesh-connector-ros2: ROS 2 robots over Zenoh (rmw_zenoh or zenoh-bridge-ros2dds), no ROS install.

Messages are CDR, (de)serialized with rosbags' type system (Humble or Jazzy
store, plus interfaces from the config); rmw_zenoh keys carry RIHS01 type
hashes; topics map into the common schema with the shared mapping language;
``profile: nav2`` gives a standard Nav2 robot's pose, velocity, battery,
errors, map and commands. See the README.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from fleetmesh.gateway.sdk import lazy_exports

if TYPE_CHECKING:
    from fleetmesh.connectors.ros2.config import (
        CommandConfig,
        MapConfig,
        Nav2Config,
        RobotConfig,
        Ros2Config,
        TopicConfig,
    )
    from fleetmesh.connectors.ros2.connector import Ros2Connector
    from fleetmesh.connectors.ros2.errors import (
        DecodeError,
        EncodeError,
        Ros2Error,
        ServiceError,
        UnknownTypeError,
    )
    from fleetmesh.connectors.ros2.types import TypeRegistry

__all__ = [
    "CommandConfig",
    "DecodeError",
    "EncodeError",
    "MapConfig",
    "Nav2Config",
    "RobotConfig",
    "Ros2Config",
    "Ros2Connector",
    "Ros2Error",
    "ServiceError",
    "TopicConfig",
    "TypeRegistry",
    "UnknownTypeError",
]

__getattr__, __dir__ = lazy_exports(__name__, __file__)
