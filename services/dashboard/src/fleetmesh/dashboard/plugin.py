"""fleetmesh-dashboard plugin registration: the ``dashboard`` egress and the ``fleetmesh dashboard`` command."""

from __future__ import annotations

import argparse
from typing import Any

from fleetmesh.gateway.sdk import hookimpl

__all__ = ["fleetmesh_cli_commands", "fleetmesh_egresses"]


@hookimpl
def fleetmesh_egresses() -> list[type[Any]]:
    """A platform's web dashboard, served by the gateway."""
    from fleetmesh.dashboard.egress import DashboardEgress

    return [DashboardEgress]


@hookimpl
def fleetmesh_cli_commands(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``fleetmesh dashboard``."""
    from fleetmesh.dashboard import cli

    p = subparsers.add_parser(
        "dashboard",
        help="web dashboard of the robots on a bus",
        description="Serve the web dashboard of a bus: the site map with every robot at its site pose, the robot "
        "table, telemetry, counters; a click on the map sends a site move_to as --platform. "
        "Read-only without --platform. See docs/dashboard.md.",
    )
    cli.add_arguments(p)
    p.set_defaults(func=cli.run)
