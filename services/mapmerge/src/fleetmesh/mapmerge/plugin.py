"""fleetmesh-mapmerge plugin registration.

Provides the ``fleetmesh map`` command (sub-commands ``merge`` and
``evaluate``) and the map-merging bus service.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Any

from fleetmesh.gateway.sdk import hookimpl

__all__ = ["fleetmesh_cli_commands", "fleetmesh_services"]


@hookimpl
def fleetmesh_services() -> list[type[Any]]:
    """The map-merging and the site registration bus services."""
    from fleetmesh.mapmerge.service import MapMergeService
    from fleetmesh.mapmerge.site import SiteService

    return [MapMergeService, SiteService]


def _missing(name: str, exc: Exception) -> Any:
    def func(args: argparse.Namespace) -> int:
        print(f"fleetmesh map {name}: not available ({type(exc).__name__}: {exc})", file=sys.stderr)
        return 1

    return func


@hookimpl
def fleetmesh_cli_commands(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``fleetmesh map merge`` and ``fleetmesh map evaluate``."""
    p = subparsers.add_parser(
        "map", help="occupancy-grid maps: merge, evaluate", description="Occupancy-grid map tools."
    )
    sub = p.add_subparsers(dest="map_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    from fleetmesh.mapmerge import cli

    merge_p = sub.add_parser(
        "merge",
        help="merge ROS map_server maps into one",
        description="Merge map_server maps (YAML + PGM/PNG) by feature matching; write the merged map and a report. "
        "Exit codes: 0 all merged, 3 some maps left out, 1 error.",
    )
    cli.add_arguments(merge_p)
    merge_p.set_defaults(func=cli.run)

    eval_p = sub.add_parser(
        "evaluate", help="evaluate map merging against baselines", description="Evaluate map merging."
    )
    try:
        evaluate = importlib.import_module("fleetmesh.mapmerge.evaluate")
        evaluate.add_arguments(eval_p)
        eval_p.set_defaults(func=evaluate.run)
    except Exception as exc:  # the evaluation is optional: keep 'merge' working
        eval_p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
        eval_p.set_defaults(func=_missing("evaluate", exc))
