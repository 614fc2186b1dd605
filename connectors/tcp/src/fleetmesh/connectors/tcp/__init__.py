"""fleetmesh-connector-tcp: robots that speak a line (ARCL-style) or packed binary protocol over TCP.

The gateway dials each robot (``mode: client``) or listens for robots that
dial in (``mode: server``); a declarative session script logs in, polls and
keeps the connection alive; regex patterns (lines) or struct layouts (binary
frames) feed the shared mapping; commands are line templates whose replies are
decided by success, failure and acceptance patterns. See the README.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from fleetmesh.gateway.sdk import lazy_exports

if TYPE_CHECKING:
    from fleetmesh.connectors.tcp.config import TcpConfig
    from fleetmesh.connectors.tcp.connector import TcpConnector
    from fleetmesh.connectors.tcp.errors import (
        ConnectionClosed,
        FramingError,
        HandshakeError,
        IdentifyError,
        LoginRefused,
        NoReply,
        RobotUnresponsive,
        SessionError,
        TcpError,
    )

__all__ = [
    "ConnectionClosed",
    "FramingError",
    "HandshakeError",
    "IdentifyError",
    "LoginRefused",
    "NoReply",
    "RobotUnresponsive",
    "SessionError",
    "TcpConfig",
    "TcpConnector",
    "TcpError",
]

__getattr__, __dir__ = lazy_exports(__name__, __file__)
