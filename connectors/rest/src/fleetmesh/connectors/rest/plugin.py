"""fleetmesh-connector-rest plugin registration: the ``rest`` connector and the ``webhook`` egress.

The classes are imported when the hooks are called, not with this module: loading every
plugin's entry point (what any ``fleetmesh`` command does first) stays cheap.
"""

from __future__ import annotations

from typing import Any

from fleetmesh.gateway.sdk import hookimpl


@hookimpl
def fleetmesh_connectors() -> list[type]:
    """The ``rest`` connector."""
    from fleetmesh.connectors.rest.connector import RestConnector

    return [RestConnector]


@hookimpl
def fleetmesh_egresses() -> list[type[Any]]:
    """The ``webhook`` egress."""
    from fleetmesh.connectors.rest.webhook import WebhookEgress

    return [WebhookEgress]
