"""fleetmesh-connector-massrobotics plugin registration: the ``massrobotics`` egress.

The class is imported when the hook is called, not with this module: loading every plugin's
entry point (what any ``fleetmesh`` command does first) stays cheap.
"""

from __future__ import annotations

from typing import Any

from fleetmesh.gateway.sdk import hookimpl


@hookimpl
def fleetmesh_egresses() -> list[type[Any]]:
    """The ``massrobotics`` egress."""
    from fleetmesh.connectors.massrobotics.egress import MassRoboticsEgress

    return [MassRoboticsEgress]
