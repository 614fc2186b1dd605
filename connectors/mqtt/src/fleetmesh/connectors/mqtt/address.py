"""Broker URLs: ``mqtt://host:port`` (plain TCP) and ``mqtts://host:port`` (TLS)."""

from __future__ import annotations

from typing import NamedTuple
from urllib.parse import urlsplit

__all__ = ["BrokerAddress", "parse_broker_url"]

_DEFAULT_PORTS = {"mqtt": 1883, "mqtts": 8883}


class BrokerAddress(NamedTuple):
    """Where the broker is, and whether the connection uses TLS."""

    host: str
    port: int
    tls: bool

    @property
    def url(self) -> str:
        """The URL again, normalized."""
        return f"{'mqtts' if self.tls else 'mqtt'}://{self.host}:{self.port}"


def parse_broker_url(url: str) -> BrokerAddress:
    """Parse ``mqtt://host[:port]`` or ``mqtts://host[:port]``; raise ValueError saying what is wrong."""
    parts = urlsplit(url.strip())
    scheme = parts.scheme.lower()
    if scheme not in _DEFAULT_PORTS:
        raise ValueError(f"bad broker URL {url!r}: the scheme must be mqtt:// or mqtts://")
    if parts.username is not None or parts.password is not None:
        raise ValueError("put no credentials in the broker URL: use 'username' and 'password' with ${ENV} values")
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise ValueError(f"bad broker URL {url!r}: expected only scheme, host and port")
    if not parts.hostname:
        raise ValueError(f"bad broker URL {url!r}: no host")
    try:
        port = parts.port or _DEFAULT_PORTS[scheme]
    except ValueError as exc:
        raise ValueError(f"bad broker URL {url!r}: {exc}") from None
    return BrokerAddress(parts.hostname, port, scheme == "mqtts")
