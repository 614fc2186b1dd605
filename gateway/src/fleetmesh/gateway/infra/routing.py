"""Platforms and their permissions: who may read which robots, and who may command them.

A platform identifies itself on a command with the Zenoh query attachment
``{"platform": "<id>", "token": "<secret>"}`` (the ``fleetmesh send``
command and :mod:`fleetmesh.gateway.client` do this). Its secret comes from the
environment variable named by ``token_env``, never from the YAML. A platform
that may command needs a ``token_env``: without one, any peer could claim its
id, so such a config is refused at load unless the platform says
``insecure: true`` (a closed test bus). With no platforms configured, every
command is allowed (a single-tenant bus).

Robot selectors are ``<fleet>/<robot>`` patterns with Zenoh wildcards
(``mir/*``, ``*/agv-7``, ``**``), or whole key expressions starting with
``fleetmesh/robot/`` (``fleetmesh/robot/mir/**``). Read selectors decide what
a platform's egress re-publishes; on the bus itself, reads are enforced by
Zenoh's access control (see docs/security.md), since a gateway cannot stop a
subscriber from seeing a sample.
"""

from __future__ import annotations

import hmac
import json
import logging
from typing import Any

import zenoh
from pydantic import BaseModel

from fleetmesh.gateway import keys
from fleetmesh.gateway.configmodels import CUSTOM_ACTION, PlatformConfig, selector_expr
from fleetmesh.schemas import Command, Custom

__all__ = ["Authorizer", "Selector", "claimed_id", "claimed_platform", "credentials"]

log = logging.getLogger(__name__)


class Selector:
    """Robot patterns compiled into Zenoh key expressions; matches are memoized per robot."""

    def __init__(self, patterns: list[str]):
        self.patterns = patterns
        self._exprs = [zenoh.KeyExpr(selector_expr(p)) for p in patterns]
        self._memo: dict[tuple[str, str], bool] = {}

    def matches(self, fleet: str, robot_id: str) -> bool:
        """Whether ``fleet/robot_id`` is selected."""
        hit = self._memo.get((fleet, robot_id))
        if hit is None:
            key = zenoh.KeyExpr(keys.robot(fleet, robot_id))
            hit = any(e.intersects(key) for e in self._exprs)
            if len(self._memo) < 100_000:
                self._memo[(fleet, robot_id)] = hit
        return hit

    def matches_key(self, key: str) -> bool:
        """Whether a robot key (``fleetmesh/robot/<fleet>/<robot>/...``) belongs to a selected robot."""
        parsed = keys.parse_robot_key(key)
        return parsed is not None and self.matches(parsed.fleet, parsed.robot_id)


def credentials(platform: PlatformConfig) -> str:
    """The query attachment a platform's own commands carry (used by egresses on its behalf)."""
    return json.dumps({"platform": platform.id, "token": platform.secret() or ""})


def _claims(attachment: str | None) -> dict[str, Any]:
    try:
        creds = json.loads(attachment) if attachment else {}
    except (ValueError, RecursionError):  # RecursionError: an attachment nested too deep for the parser
        return {}
    return creds if isinstance(creds, dict) else {}


def claimed_id(attachment: str | None) -> str | None:
    """The platform id a command's attachment claims, unverified; None when it claims none."""
    pid = _claims(attachment).get("platform")
    return pid if isinstance(pid, str) else None


def claimed_platform(attachment: str | None) -> str:
    """Who a command's attachment says it is from, unverified and shortened, for logs and replies: the
    platform id only, never the token (the attachment itself must never be logged)."""
    pid = claimed_id(attachment)
    return repr(pid[:64]) if pid is not None else "no platform"


def _same_secret(given: object, secret: str | None) -> bool:
    """Whether a token as sent (any JSON value) is the platform's secret, in constant time. Compared as
    UTF-8 bytes: ``compare_digest`` raises on a str with a non-ASCII character (lone surrogates included)."""
    if secret is None or not isinstance(given, str):
        return False
    return hmac.compare_digest(given.encode("utf-8", "surrogatepass"), secret.encode("utf-8", "surrogatepass"))


class Authorizer:
    """Decides whether a command may be carried out, from the platform config.

    Every refusal is logged by the caller and answered ``rejected`` with
    ``not permitted: <reason>``.
    """

    def __init__(self, platforms: list[PlatformConfig]):
        self._rules = _Rules(platforms)

    def replace(self, platforms: list[PlatformConfig]) -> None:
        """Judge by these platforms from now on (a config reload). One assignment: a command is judged
        wholly by the old rules or wholly by the new, never by a mix."""
        self._rules = _Rules(platforms)

    @property
    def platforms(self) -> dict[str, PlatformConfig]:
        """The platforms by id."""
        return self._rules.platforms

    def __call__(self, command: Command, attachment: str | None) -> str | None:
        """None when allowed, else the reason it is refused. Sets ``command.issuer`` from the credentials."""
        rules = self._rules
        if not rules.platforms:
            return None
        creds = _claims(attachment)
        pid = creds.get("platform")
        platform = rules.platforms.get(pid) if isinstance(pid, str) else None
        if platform is None:
            return f"unknown platform {claimed_platform(attachment)}" if pid else "no platform credentials"
        if platform.token_env and not _same_secret(creds.get("token"), platform.secret()):
            return f"bad credentials for platform {pid!r}"
        command.issuer = platform.id
        return rules.permitted(command, platform.id)

    def permitted(self, command: Command, platform_id: str) -> str | None:
        """The permission part alone, for an already authenticated platform: None when allowed."""
        return self._rules.permitted(command, platform_id)

    def speaks_for(self, command: Command, platform: PlatformConfig) -> str | None:
        """For a command an egress carries on behalf of ``platform`` (its own credentials): None when
        allowed, else why not (its permissions, then a secret that is not set: such a platform's commands
        are all refused, wherever they come from)."""
        why = self._rules.permitted(command, platform.id)
        if why is None and platform.token_env and platform.secret() is None:
            why = f"bad credentials for platform {platform.id!r}"
        return why

    def may_read(self, platform_id: str, fleet: str, robot_id: str) -> bool:
        """Whether the platform may read ``fleet/robot_id``."""
        sel = self._rules.read.get(platform_id)
        return sel is not None and sel.matches(fleet, robot_id)


def _action_entries(action: BaseModel) -> tuple[str, ...]:
    """The ``actions`` entries that allow ``action``, the most specific last: its type, and for a custom action
    ``custom:<name>`` too."""
    kind = str(getattr(action, "type", ""))
    return (kind, f"{CUSTOM_ACTION}{action.name}") if isinstance(action, Custom) else (kind,)


class _Rules:
    """One generation of platform rules, never changed once built."""

    def __init__(self, platforms: list[PlatformConfig]):
        self.platforms = {p.id: p for p in platforms}
        self.command = {p.id: Selector(p.command) for p in platforms}
        self.read = {p.id: Selector(p.read) for p in platforms}
        self.actions = {p.id: frozenset(p.actions) for p in platforms if p.actions is not None}

    def permitted(self, command: Command, platform_id: str) -> str | None:
        platform = self.platforms.get(platform_id)
        if platform is None:
            return f"unknown platform {platform_id!r}"
        if not self.command[platform_id].matches(command.fleet, command.robot_id):
            return f"platform {platform_id!r} may not command {command.fleet}/{command.robot_id}"
        allowed = self.actions.get(platform_id)
        if allowed is not None and allowed.isdisjoint(entries := _action_entries(command.action)):
            return f"platform {platform_id!r} may not send {entries[-1][:100]!r}"
        return None
