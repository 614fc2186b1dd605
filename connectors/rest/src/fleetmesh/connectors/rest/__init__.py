"""fleetmesh connector for robots with an HTTP/JSON API (MiR-style REST and the like).

Polls each robot's endpoints on their own periods with ``requests`` (one
Session per robot, on a bounded thread pool), maps them into RobotState and
Telemetry with the shared mapping language, sends commands as configured
requests, and can accept states that robots push. See the README for the
config.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from fleetmesh.gateway.sdk import lazy_exports

if TYPE_CHECKING:
    from fleetmesh.connectors.rest.config import RestConfig
    from fleetmesh.connectors.rest.connector import RestConnector
    from fleetmesh.connectors.rest.errors import (
        AuthenticationError,
        BadResponse,
        HttpStatusError,
        PushError,
        RequestError,
        RequestTimeout,
        RestError,
        RobotUnreachable,
    )

__all__ = [
    "AuthenticationError",
    "BadResponse",
    "HttpStatusError",
    "PushError",
    "RequestError",
    "RequestTimeout",
    "RestConfig",
    "RestConnector",
    "RestError",
    "RobotUnreachable",
]

__getattr__, __dir__ = lazy_exports(__name__, __file__)
