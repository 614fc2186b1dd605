"""Platforms and their permissions: who may read which robots, and who may command them.

A platform identifies itself on a command with the Zenoh query attachment
``{"platform": "<id>", "token": "<secret>"}`` (the ``fleetmesh send``
command and :mod:`fleetmesh.gateway.client` do this). Its secret comes from the
environment variable named by ``token_env``, never from the YAML. With no
platforms configured, every command is allowed (a single-tenant bus).

Robot selectors are ``<fleet>/<robot>`` patterns with Zenoh wildcards
(``mir/*``, ``*/agv-7``, ``**``).
"""

from __future__ import annotations

import hmac
import json
import os
from typing import Any

import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator

from fleetmesh.gateway import keys
from fleetmesh.schemas import Command

__all__ = ["Authorizer", "PlatformConfig", "Selector"]


class Selector:
    """Robot patterns compiled into Zenoh key expressions."""

    def __init__(self, patterns: list[str]):
        self.patterns = patterns
        self._exprs = [zenoh.KeyExpr(f"{keys.ROBOT}/{p}") for p in patterns]

    def matches(self, fleet: str, robot_id: str) -> bool:
        """Whether ``fleet/robot_id`` is selected."""
        key = zenoh.KeyExpr(keys.robot(fleet, robot_id))
        return any(e.intersects(key) for e in self._exprs)


def _check_patterns(value: list[str]) -> list[str]:
    for p in value:
        try:
            zenoh.KeyExpr(f"{keys.ROBOT}/{p}")
        except Exception as exc:
            raise ValueError(f"bad robot selector {p!r}: {exc}") from None
    return value


class PlatformConfig(BaseModel):
    """A platform that uses the bus: what it may read and command, and its credentials."""

    model_config = ConfigDict(extra="forbid")

    id: str = Field(..., pattern=r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$", description="Platform id, sent with its commands.")
    token_env: str | None = Field(
        None, pattern=r"^[A-Z_][A-Z0-9_]*$",
        description="Environment variable holding the platform's secret; commands must carry it.",
    )
    read: list[str] = Field(default_factory=lambda: ["**"], description="Robots it may read: <fleet>/<robot> patterns.")
    command: list[str] = Field(default_factory=list, description="Robots it may command: <fleet>/<robot> patterns.")
    actions: list[str] | None = Field(None, description="Actions it may send (default: all).")
    egress: dict[str, Any] | None = Field(None, description="Re-publish its robots in its own protocol (see docs).")

    _check_read = field_validator("read", "command")(classmethod(lambda cls, v: _check_patterns(v)))

    def secret(self) -> str | None:
        """The platform's secret, read from the environment now."""
        return os.environ.get(self.token_env) if self.token_env else None


class Authorizer:
    """Decides whether a command may be carried out, from the platform config."""

    def __init__(self, platforms: list[PlatformConfig]):
        self.platforms = {p.id: p for p in platforms}
        self._command = {p.id: Selector(p.command) for p in platforms}

    def __call__(self, command: Command, attachment: str | None) -> str | None:
        """None when allowed, else the reason it is refused. Sets ``command.issuer`` from the credentials."""
        if not self.platforms:
            return None
        try:
            creds = json.loads(attachment) if attachment else {}
        except ValueError:
            creds = {}
        pid = creds.get("platform") if isinstance(creds, dict) else None
        platform = self.platforms.get(pid) if isinstance(pid, str) else None
        if platform is None:
            return f"unknown platform {pid!r}" if pid else "no platform credentials"
        secret = platform.secret()
        if platform.token_env and (secret is None or not hmac.compare_digest(str(creds.get("token", "")), secret)):
            return f"bad credentials for platform {pid!r}"
        command.issuer = pid
        if not self._command[pid].matches(command.fleet, command.robot_id):
            return f"platform {pid!r} may not command {command.fleet}/{command.robot_id}"
        action = getattr(command.action, "type", "")
        if platform.actions is not None and action not in platform.actions:
            return f"platform {pid!r} may not send {action!r}"
        return None
