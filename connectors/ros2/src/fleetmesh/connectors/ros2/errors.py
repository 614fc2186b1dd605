"""The ROS 2 connector's exceptions.

Hierarchy::

    Ros2Error                 root of everything this package raises
    ├── UnknownTypeError      a type name that is in no type store nor the config (also a ValueError)
    ├── DecodeError           bytes that are not CDR of the expected type (also a ValueError)
    ├── EncodeError           a value that does not fit the type it is sent as (also a ValueError)
    └── ServiceError          a service or action call that got no usable answer
"""

from __future__ import annotations

from fleetmesh.gateway.sdk import ConnectorError

__all__ = ["DecodeError", "EncodeError", "Ros2Error", "ServiceError", "UnknownTypeError"]


class Ros2Error(ConnectorError):
    """Root of the ROS 2 connector's errors."""

    category = "ros2"


class UnknownTypeError(Ros2Error, ValueError):
    """A ROS type name that no type store knows."""


class DecodeError(Ros2Error, ValueError):
    """Bytes that are not a CDR message of the expected type."""


class EncodeError(Ros2Error, ValueError):
    """A value that cannot be serialized as the type it is sent as."""


class ServiceError(Ros2Error):
    """A service or action call that got no usable reply (none in time, or not decodable)."""

    def __init__(self, message: str, *, no_reply: bool = False):
        super().__init__(message)
        self.no_reply = no_reply
