"""The REST connector's exceptions.

Hierarchy::

    RestError                    root of everything this package raises
    ├── RequestError             one HTTP exchange with a robot did not give a usable answer
    │   ├── RobotUnreachable     no connection: refused, reset, DNS
    │   │   └── TlsFailure       the TLS handshake failed (bad or untrusted certificate, protocol)
    │   ├── RequestTimeout       no answer within the configured timeouts
    │   ├── HttpStatusError      an answer whose status code is not a success
    │   │   └── AuthenticationError   401 or 403: the credentials are wrong or missing
    │   │       └── TokenRefused      the token endpoint or login call gave no token
    │   └── BadResponse          a success whose body is not JSON
    │       ├── BadEncoding      ... because it is not UTF-8
    │       └── BodyTooLarge     ... because it is over the connector's max_response
    └── PushError                a pushed request that the push endpoint refuses (carries its status)

Each :class:`RequestError` has a short ``category`` (``timeout``, ``connection``,
``tls``, ``http_500``, ``auth``, ``bad_json``, ``bad_encoding``, ``too_large``,
``request``) used as the counter and log key.
"""

from __future__ import annotations

from fleetmesh.gateway.sdk import ConnectorError

__all__ = [
    "AuthenticationError",
    "BadEncoding",
    "BadResponse",
    "BodyTooLarge",
    "HttpStatusError",
    "PushError",
    "RequestError",
    "RequestTimeout",
    "RestError",
    "RobotUnreachable",
    "TlsFailure",
    "TokenRefused",
]


class RestError(ConnectorError):
    """Root of the REST connector's errors."""

    category = "rest"


class RequestError(RestError):
    """An HTTP exchange with a robot gave no usable answer."""

    category = "request"


class RobotUnreachable(RequestError):
    """The robot could not be connected to (refused, reset, name resolution, TLS handshake)."""

    category = "connection"


class TlsFailure(RobotUnreachable):
    """The TLS handshake with the robot failed (its certificate is not trusted, expired, for another name...)."""

    category = "tls"


class RequestTimeout(RequestError):
    """The robot did not answer within the configured timeouts."""

    category = "timeout"


class HttpStatusError(RequestError):
    """The robot answered with a status code that is not a success; ``message`` is its own text."""

    def __init__(self, status: int, message: str, url: str = ""):
        self.status = status
        self.message = message
        self.url = url
        super().__init__(f"HTTP {status}{f' from {url}' if url else ''}: {message}" if message else f"HTTP {status}")

    @property
    def category(self) -> str:  # type: ignore[override]
        return f"http_{self.status}"


class AuthenticationError(HttpStatusError):
    """401 or 403: the robot refused the credentials."""

    def __init__(self, status: int, message: str, url: str = ""):
        super().__init__(status, message, url)
        self.args = (
            f"authentication failed (HTTP {status}{f' from {url}' if url else ''}): "
            f"check the connector's auth settings{f'; robot says: {message}' if message else ''}",
        )

    @property
    def category(self) -> str:  # type: ignore[override]
        return "auth"


class TokenRefused(AuthenticationError):
    """The token endpoint (``oauth2``) or the login call (``login``) answered without a success."""

    def __init__(self, status: int, message: str, url: str = ""):
        super().__init__(status, message, url)
        self.args = (
            f"no token: {url or 'the token endpoint'} answered HTTP {status}: "
            f"check the connector's auth settings{f'; it says: {message}' if message else ''}",
        )


class BadResponse(RequestError):
    """A success whose body is not JSON."""

    category = "bad_json"


class BadEncoding(BadResponse):
    """A success whose body is not UTF-8 (so not JSON)."""

    category = "bad_encoding"


class BodyTooLarge(BadResponse):
    """A success whose body is over the connector's ``max_response``."""

    category = "too_large"


class PushError(RestError):
    """A pushed request the push endpoint refuses; ``status`` is the HTTP status it answers with;
    ``counted`` when a robot's counters already hold the rejection."""

    def __init__(self, status: int, message: str, counted: bool = False):
        self.status = status
        self.message = message
        self.counted = counted
        super().__init__(f"{status}: {message}")
