"""The key-expression layout of the bus: the one place it is defined.

::

    fleetmesh/robot/<fleet>/<robot>/state             RobotState (JSON)
    fleetmesh/robot/<fleet>/<robot>/telemetry/<name>  Telemetry (JSON)
    fleetmesh/robot/<fleet>/<robot>/map               OccupancyGrid (JSON)
    fleetmesh/robot/<fleet>/<robot>/presence          Presence (JSON)
    fleetmesh/robot/<fleet>/<robot>/cmd               queryable: get with a Command, one CommandReply back
    fleetmesh/robot/<fleet>/<robot>                   liveliness token while the robot is reachable
    fleetmesh/service/<name>/...                      bus services
    fleetmesh/site/<site>/frame/<fleet>/<robot>       SiteRegistration (JSON): the robot's map in the site frame
    fleetmesh/site/<site>/map                         OccupancyGrid: the robots' maps merged, in the site frame
    fleetmesh/gateway/<id>/stats                      queryable: a gateway's counters
    fleetmesh/gateway/<id>/health                     queryable: its health and readiness (exact key only)
    fleetmesh/gateway/<id>                            liveliness token while the gateway runs

Payloads are JSON with the Zenoh encoding ``application/json;fleetmesh.<schema>``
where ``<schema>`` is a name in :data:`fleetmesh.schemas.MESSAGES`.
"""

from __future__ import annotations

import re
from typing import NamedTuple

ROOT = "fleetmesh"
ROBOT = f"{ROOT}/robot"
SERVICE = f"{ROOT}/service"
GATEWAY = f"{ROOT}/gateway"
SITE = f"{ROOT}/site"

ALL_STATES = f"{ROBOT}/*/*/state"
ALL_TELEMETRY = f"{ROBOT}/*/*/telemetry/*"
ALL_MAPS = f"{ROBOT}/*/*/map"
ALL_PRESENCE = f"{ROBOT}/*/*/presence"
ALL_ROBOTS = f"{ROBOT}/*/*"
"""Liveliness key expression matching every robot token."""

ALL_REGISTRATIONS = f"{SITE}/*/frame/*/*"
"""Every robot's SiteRegistration, of every site."""

ALL_STATS = f"{GATEWAY}/*/stats"
"""Every gateway's counters queryable."""

CACHED = (ALL_STATES, ALL_TELEMETRY, ALL_MAPS, ALL_PRESENCE, ALL_REGISTRATIONS)
"""Key expressions whose last values a gateway answers gets for."""

_SEGMENT_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*$")


MAX_SEGMENT = 256
"""Longest key segment (a robot id, a fleet, a telemetry name)."""


def is_segment(value: str) -> bool:
    """Whether ``value`` is safe as one key segment (no ``/``, wildcards, ``$``, spaces, newlines,
    non-ASCII; at most MAX_SEGMENT characters)."""
    return len(value) <= MAX_SEGMENT and _SEGMENT_RE.fullmatch(value) is not None


def check_segment(value: str, what: str = "segment") -> str:
    """Return ``value`` if it is safe as one key segment (no ``/``, wildcards, ``$``, spaces)."""
    if not is_segment(value):
        shown = repr(value) if len(value) <= 60 else repr(value[:57]) + "..."
        raise ValueError(
            f"{what} {shown} is not a valid key segment: use letters, digits, '_', '.', '-' (at most {MAX_SEGMENT})"
        )
    return value


def robot(fleet: str, robot_id: str) -> str:
    """The robot's prefix, also its liveliness token."""
    return f"{ROBOT}/{check_segment(fleet, 'fleet')}/{check_segment(robot_id, 'robot id')}"


def state(fleet: str, robot_id: str) -> str:
    """Where the robot's RobotState is published."""
    return f"{robot(fleet, robot_id)}/state"


def telemetry(fleet: str, robot_id: str, name: str) -> str:
    """Where the robot's telemetry stream ``name`` is published."""
    return f"{robot(fleet, robot_id)}/telemetry/{check_segment(name, 'telemetry name')}"


def map_(fleet: str, robot_id: str) -> str:
    """Where the robot's OccupancyGrid is published."""
    return f"{robot(fleet, robot_id)}/map"


def presence(fleet: str, robot_id: str) -> str:
    """Where the robot's Presence changes are published."""
    return f"{robot(fleet, robot_id)}/presence"


def cmd(fleet: str, robot_id: str) -> str:
    """The robot's command queryable."""
    return f"{robot(fleet, robot_id)}/cmd"


def fleet_cmds(fleet: str) -> str:
    """Every command key of one fleet (a connector answers its robots' commands there)."""
    return f"{ROBOT}/{check_segment(fleet, 'fleet')}/*/cmd"


def registration(site: str, fleet: str, robot_id: str) -> str:
    """Where the SiteRegistration of a robot's map in ``site`` is published."""
    return f"{SITE}/{check_segment(site, 'site')}/frame/{check_segment(fleet, 'fleet')}/{check_segment(robot_id, 'robot id')}"


def site_map(site: str) -> str:
    """Where the merged map of ``site``, in the site frame, is published."""
    return f"{SITE}/{check_segment(site, 'site')}/map"


def service(name: str, *rest: str) -> str:
    """A key under a bus service."""
    return "/".join((SERVICE, check_segment(name, "service name"), *rest))


def gateway(gateway_id: str, *rest: str) -> str:
    """A key under a gateway; ``gateway(id)`` is its liveliness token."""
    return "/".join((GATEWAY, check_segment(gateway_id, "gateway id"), *rest))


def stats(gateway_id: str) -> str:
    """A gateway's counters queryable."""
    return gateway(gateway_id, "stats")


def health(gateway_id: str) -> str:
    """A gateway's health and readiness queryable."""
    return gateway(gateway_id, "health")


class RobotKey(NamedTuple):
    """A robot key taken apart."""

    fleet: str
    robot_id: str
    kind: str
    rest: str


def parse_robot_key(key: str) -> RobotKey | None:
    """Split ``fleetmesh/robot/<fleet>/<robot>/<kind>/<rest>``; None when the key is not a robot key."""
    parts = str(key).split("/")
    if len(parts) < 4 or parts[0] != ROOT or parts[1] != "robot":
        return None
    return RobotKey(parts[2], parts[3], parts[4] if len(parts) > 4 else "", "/".join(parts[5:]))
