"""Errors of the tcp connector.

Every exception this package raises derives from :class:`TcpError`; each has a
short ``category`` the connector counts failures under::

    TcpError                    root of the package's errors
    ├── ConnectionClosed        the peer closed the connection, or it broke          (closed)
    ├── SessionError            the session did not go as the config declares
    │   ├── HandshakeError      an ``expect`` step of the login timed out, or the
    │   │   │                   connection closed during the login                   (login)
    │   │   └── LoginRefused    a ``fail`` pattern matched: the robot refused the
    │   │                       login (a wrong password)                             (login)
    │   └── IdentifyError       a robot that dialed in could not be identified       (identify)
    ├── RobotUnresponsive       polls went unanswered, nothing arrived for
    │                           ``idle_timeout``, or the robot stopped reading       (unresponsive)
    ├── NoReply                 one poll got no line within its timeout (a failure;
    │                           ``offline_after`` in a row: RobotUnresponsive)       (poll)
    └── FramingError            the byte stream cannot be framed any more (a binary
                                length header beyond ``max_length``)                 (framing)

Malformed input that can be skipped (an over-long line, bad bytes, a frame of
the wrong size) is never raised: it is counted with ``robot.reject``.
"""

from __future__ import annotations

from fleetmesh.gateway.sdk import ConnectorError

__all__ = [
    "ConnectionClosed",
    "FramingError",
    "HandshakeError",
    "IdentifyError",
    "LoginRefused",
    "NoReply",
    "RobotUnresponsive",
    "SessionError",
    "TcpError",
]


class TcpError(ConnectorError):
    """Root of the tcp connector's errors."""

    category = "tcp"


class ConnectionClosed(TcpError):
    """The peer closed the connection (EOF) or it broke."""

    category = "closed"


class SessionError(TcpError):
    """The session did not go as the config declares."""

    category = "session"


class HandshakeError(SessionError):
    """A login ``expect`` step timed out, or the connection closed during the login."""

    category = "login"


class LoginRefused(HandshakeError):
    """A ``fail`` pattern matched during the login: the robot refused it (a wrong password)."""

    category = "login"


class IdentifyError(SessionError):
    """A robot that dialed in could not be identified (no handshake line, unknown peer or id)."""

    category = "identify"


class RobotUnresponsive(TcpError):
    """Polls went unanswered, nothing arrived for ``idle_timeout``, or the robot stopped reading."""

    category = "unresponsive"


class NoReply(TcpError):
    """One poll got no line within its timeout: the session's poller counts it, and ends the session
    (:class:`RobotUnresponsive`) after ``offline_after`` in a row."""

    category = "poll"


class FramingError(TcpError):
    """The byte stream cannot be framed any more (a length header beyond ``max_length``)."""

    category = "framing"
