"""``fleetmesh dashboard``: the web dashboard of a bus, as a platform (or read-only), until Ctrl-C."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import signal
import sys

from fleetmesh.gateway.sdk import add_bus_options, bus_config_from_args, seconds

__all__ = ["add_arguments", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The command's options."""
    p.add_argument(
        "--http",
        default="127.0.0.1:8080",
        metavar="HOST:PORT",
        help="where the page is served (default 127.0.0.1:8080, loopback; port 0: any free one)",
    )
    p.add_argument("--site", default="site", help="the site frame drawn (default: site)")
    p.add_argument(
        "--map-key",
        default=None,
        metavar="KEY",
        help="an OccupancyGrid key in the site frame to draw, e.g. fleetmesh/service/mapmerge/map "
        "(default: the registered robots' own maps)",
    )
    p.add_argument("--platform", default=None, help="platform id the page's commands are sent as")
    p.add_argument("--token-env", default=None, metavar="VAR", help="environment variable holding its secret")
    p.add_argument("--read-only", action="store_true", help="no command controls (also without --platform)")
    p.add_argument("--duration", type=seconds, default=None, help="stop after this many seconds")
    add_bus_options(p, mode="client")


def run(args: argparse.Namespace) -> int:
    """Serve until SIGINT/SIGTERM (or ``--duration``)."""
    from fleetmesh.dashboard.access import BusAccess
    from fleetmesh.dashboard.server import Dashboard, parse_listen
    from fleetmesh.gateway.sdk import Bus

    try:
        parse_listen(args.http)
    except ValueError as exc:
        print(f"fleetmesh dashboard: {exc}", file=sys.stderr)
        return 2
    token = os.environ.get(args.token_env) if args.token_env else None
    if args.token_env and token is None:
        print(
            f"fleetmesh dashboard: {args.token_env} is not set; the gateways will refuse its commands", file=sys.stderr
        )
    read_only = args.read_only or args.platform is None

    async def go() -> int:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, stop.set)
        if args.duration is not None:
            loop.call_later(args.duration, stop.set)
        async with Bus(bus_config_from_args(args)) as bus:
            dash = Dashboard(
                bus,
                BusAccess(bus, args.platform, token, read_only=read_only),
                site=args.site,
                map_key=args.map_key,
                listen=args.http,
            )
            try:
                url = await dash.start()
            except OSError as exc:
                print(f"fleetmesh dashboard: cannot listen on {args.http}: {exc.strerror or exc}", file=sys.stderr)
                return 1
            print(
                f"fleetmesh dashboard: {url} (site {args.site}, "
                f"{'read-only' if read_only else 'commands as ' + str(args.platform)})",
                flush=True,
            )
            try:
                await stop.wait()
            finally:
                await dash.close()
        return 0

    return asyncio.run(go())
