"""Adds ``fleetmesh demo`` to the CLI."""

from __future__ import annotations

import argparse
from typing import Any

from fleetmesh.gateway.sdk import hookimpl, seconds


def _port(text: str) -> int:
    """An argparse ``type``: a TCP port, 1 to 65535."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: a port is 1 to 65535")
    return value


def _web_port(text: str) -> int:
    """A port, or -1 for no web view."""
    return -1 if text.strip() == "-1" else _port(text)


@hookimpl
def fleetmesh_cli_commands(subparsers: Any) -> None:
    """The ``demo`` command."""
    p = subparsers.add_parser(
        "demo",
        help="run the whole system on this machine",
        description="Start an MQTT broker, simulated robots of every protocol (REST, MQTT/VDA 5050, TCP/ARCL, "
        "Modbus), a gateway and map merging on loopback, show them live, send a few commands, "
        "and write the merged map. Ctrl-C stops everything.",
    )
    p.add_argument("--duration", type=seconds, default=None, metavar="SECONDS", help="stop by itself after this long")
    p.add_argument("--out", default="demo-out", help="folder for the merged map and the logs (default: demo-out)")
    p.add_argument("--port", type=_port, default=7447, help="Zenoh port the gateway listens on (127.0.0.1)")
    p.add_argument("--plain", action="store_true", help="print snapshots instead of redrawing the screen")
    p.add_argument(
        "--web",
        type=_web_port,
        default=8765,
        metavar="PORT",
        help="port of the web view on 127.0.0.1 (default 8765, another free one when taken; -1: none)",
    )
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from fleetmesh_demo.stack import run_demo

    return run_demo(args)
