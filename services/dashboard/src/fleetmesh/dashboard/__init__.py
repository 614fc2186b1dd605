"""fleetmesh's web dashboard: the site map, the robots live on it, their table, telemetry and site commands.

See docs/dashboard.md. :class:`~fleetmesh.dashboard.view.FleetView` holds what the page shows,
:class:`~fleetmesh.dashboard.server.Dashboard` serves it over the gateway's HTTP server.
"""
