"""Plugin hook specifications.

A plugin is any module registered under the ``fleetmesh`` entry-point group
that implements one or more of these hooks with ``@hookimpl``. Every hook here
is documented in ``docs/plugins.md``; a test fails when one is not.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING, Any

import pluggy

if TYPE_CHECKING:
    from fleetmesh.gateway.contracts.connector import Connector
    from fleetmesh.gateway.contracts.egress import Egress
    from fleetmesh.gateway.contracts.service import Service

PROJECT = "fleetmesh"

hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


@hookspec
def fleetmesh_connectors() -> list[type[Connector[Any]]]:
    """Return the connector classes this plugin provides.

    Each class has a unique ``type_name`` (the ``type:`` a config's connector
    block names) and a pydantic ``Config`` model for its block.
    """
    raise NotImplementedError


@hookspec
def fleetmesh_services() -> list[type[Service[Any]]]:
    """Return the bus service classes this plugin provides.

    Each class has a unique ``type_name`` (the ``type:`` in the config's
    ``services:`` list) and a pydantic ``Config`` model.
    """
    raise NotImplementedError


@hookspec
def fleetmesh_egresses() -> list[type[Egress[Any]]]:
    """Return the egress classes this plugin provides.

    An egress re-publishes the robots a platform may read to that platform in
    its own protocol (``platforms[].egress.type`` names it) and takes the
    platform's commands back; see :mod:`fleetmesh.gateway.contracts.egress`.
    """
    raise NotImplementedError


@hookspec
def fleetmesh_cli_commands(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add sub-commands to the ``fleetmesh`` CLI.

    Call ``subparsers.add_parser(...)`` and set ``func`` with
    ``parser.set_defaults(func=callable)``; the callable gets the parsed
    ``argparse.Namespace`` and returns the process exit code.
    """
    raise NotImplementedError
