"""The ``fleetmesh`` command line.

``run``, ``validate``, ``plugins``, ``schema``, ``watch``, ``send`` and the
commands that plugins add (``map merge`` from fleetmesh-mapmerge, ``demo``).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import importlib.metadata as md
import json
import math
import os
import signal
import sys
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from pydantic import ValidationError

__all__ = ["main"]


def _version() -> str:
    try:
        return md.version("fleetmesh-gateway")
    except md.PackageNotFoundError:  # pragma: no cover
        return "unknown"


def _bus_options(parser: argparse.ArgumentParser, mode: str = "peer") -> None:
    """Add the ``-e/-l/--mode`` options that join the bus to ``parser`` (``mode``: the default session mode)."""
    g = parser.add_argument_group("bus", "how to join the Zenoh bus")
    g.add_argument(
        "--connect",
        "-e",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    g.add_argument(
        "--listen", "-l", action="append", default=None, metavar="ENDPOINT", help="endpoint to listen on (repeatable)"
    )
    g.add_argument(
        "--mode",
        choices=["peer", "client", "router"],
        default=None,
        help=f"Zenoh session mode (default: {mode}, or the config's)",
    )
    parser.set_defaults(default_mode=mode)


def _bus_config(args: argparse.Namespace, base: Any = None) -> Any:
    """The BusConfig those options give, over ``base`` (a config's own) when given."""
    from fleetmesh.gateway.configmodels import BusConfig

    cfg = base.model_copy() if base is not None else BusConfig(mode=args.default_mode, listen=[])
    if args.mode:
        cfg.mode = args.mode
    if args.connect:
        cfg.connect = args.connect
    if args.listen:
        cfg.listen = args.listen
    if base is None and not args.connect and not args.listen:
        cfg.connect = ["tcp/127.0.0.1:7447"]
    return cfg


MAX_SECONDS = 365 * 24 * 3600.0
"""The longest time an option in seconds takes (Zenoh refuses a query timeout near the float range)."""


def seconds(text: str) -> float:
    """An argparse ``type`` for a time in seconds: a finite number above 0, at most :data:`MAX_SECONDS`."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (math.isfinite(value) and 0 < value <= MAX_SECONDS):
        raise argparse.ArgumentTypeError(f"{text!r}: seconds must be above 0 and at most {MAX_SECONDS:.0f}")
    return value


add_bus_options = _bus_options
"""For plugins' commands: the ``-e/-l/--mode`` options of ``fleetmesh watch``."""
bus_config_from_args = _bus_config
"""For plugins' commands: the BusConfig those options give."""


def _setup_logging(level: str, fmt: Any = "text") -> None:
    from fleetmesh.gateway.infra.logformat import configure

    configure(level, fmt)


async def _until_signal(gateway_wait: Any, duration: float | None) -> None:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    waiters = [asyncio.ensure_future(stop.wait()), asyncio.ensure_future(gateway_wait)]
    if duration is not None:
        waiters.append(asyncio.ensure_future(asyncio.sleep(duration)))
    await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
    for w in waiters:
        w.cancel()
    for sig in (signal.SIGINT, signal.SIGTERM):  # from now on the gateway stops: another signal will not wait
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, _exit_now, sig)


def _exit_now(signum: int) -> None:
    """A SIGINT or SIGTERM during the stop (a peer that never answers holds the bus's close for seconds):
    exit at once, in one line; what the stop had not reached yet is left undone."""
    print(f"fleetmesh: {signal.Signals(signum).name} during the stop: exiting at once", file=sys.stderr, flush=True)
    os._exit(128 + signum)


def _hold_sighup() -> Callable[[], bool]:
    """Until the reload takes SIGHUP over, a SIGHUP (``systemctl reload`` while the gateway starts) is held,
    not the end of the process (SIGHUP's default); the result tells whether one came."""
    held: list[int] = []
    with contextlib.suppress(ValueError, AttributeError):  # not the main thread; a system without SIGHUP
        signal.signal(signal.SIGHUP, lambda signum, frame: held.append(signum))
    return lambda: bool(held)


# ---------------------------------------------------------------------- commands


def cmd_run(args: argparse.Namespace) -> int:
    held = _hold_sighup()  # first: a reload asked for during start-up is done once started
    asked: list[int] = []  # the SIGTERM or SIGINT that stopped the start-up
    try:
        return _run(args, held, asked)
    except _StopAsked as exc:  # before the loop ran: nothing was started yet
        asked.append(exc.signum)
    except asyncio.CancelledError:  # the loop's handler cancelled the start; what it had started is stopped
        if not asked:
            raise
    finally:  # the closed loop gave SIGHUP its default back: one now would end the process with 129, not 0
        with contextlib.suppress(ValueError, AttributeError):
            signal.signal(signal.SIGHUP, signal.SIG_IGN)
    return _stopped_starting(asked[0])


def _run(args: argparse.Namespace, held: Callable[[], bool], asked: list[int]) -> int:
    from fleetmesh.gateway.config import ConfigError, load_config
    from fleetmesh.gateway.contracts.plugins import registry
    from fleetmesh.gateway.engine.runtime import Gateway, StartError

    plugins = registry()
    try:
        config = load_config(args.config, plugins)
    except ConfigError as exc:
        print(exc.first(args.config), file=sys.stderr)
        return 1
    config.bus = _bus_config(args, config.bus)
    _setup_logging(args.log_level or config.gateway.log_level, args.log_format or config.gateway.log_format)

    async def go() -> None:
        from fleetmesh.gateway.engine.reload import install_reload

        _cancel_on_signals(asked)
        gateway = Gateway(config, plugins)
        await gateway.start()
        reloader = install_reload(gateway, args.watch_config or None)  # on SIGHUP, and on a changed file when asked
        if held():
            reloader.request()
        try:
            await _until_signal(gateway.wait(), args.duration)
        finally:
            await gateway.stop()

    try:
        asyncio.run(go())
    except StartError as exc:  # everything started is stopped again; a supervisor restarts us
        print(f"fleetmesh: cannot start: {exc}", file=sys.stderr)
        return 1
    return 0


class _StopAsked(BaseException):
    """A SIGTERM or SIGINT before the event loop handles them (reading the config, loading plugins): a
    BaseException, so that no ``except Exception`` on the way takes it for a failure of its own."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _stopped_starting(signum: int) -> int:
    """A stop asked while ``fleetmesh run`` started: one line, and 0, as a stop asked once it serves (systemd
    counts a 143 as a failed unit)."""
    print(f"fleetmesh: {signal.Signals(signum).name} during start-up: stopped", file=sys.stderr, flush=True)
    return 0


def _stop_on_signals() -> None:
    """Until the loop takes them over, SIGTERM and SIGINT raise :class:`_StopAsked` (SIGTERM's default ended
    the process with 143 and no word, in a FIFO's open or a slow plugin's import)."""

    def raise_stop(signum: int, frame: Any) -> None:
        raise _StopAsked(signum)

    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(ValueError):  # not the main thread
            signal.signal(sig, raise_stop)


def _cancel_on_signals(asked: list[int]) -> None:
    """While the gateway starts, SIGTERM or SIGINT cancel the start (the gateway stops what it had started;
    :func:`_until_signal` takes them over once it serves); a second one exits at once."""
    loop = asyncio.get_running_loop()
    task = asyncio.current_task()

    def stop(signum: int) -> None:
        if asked:
            _exit_now(signum)
        asked.append(signum)
        if task is not None:
            task.cancel()

    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop, sig)


def cmd_validate(args: argparse.Namespace) -> int:
    from fleetmesh.gateway.config import ConfigError, load_config
    from fleetmesh.gateway.contracts.plugins import registry

    status = 0
    for path in args.config:
        try:
            cfg = load_config(path, registry())
        except ConfigError as exc:
            print(exc, file=sys.stderr)
            status = 1
            continue
        print(
            f"{path}: ok ({len(cfg.connectors)} connectors, {len(cfg.services)} services, "
            f"{len(cfg.platforms)} platforms)"
        )
        for platform in cfg.platforms:
            if platform.uncredentialed:
                print(f"{path}: warning: platform {platform.id!r} may command without credentials (insecure: true)")
        for connector in cfg.connectors:
            for warning in connector.config_warnings():
                print(f"{path}: warning: connector {connector.name!r}: {warning}")
    return status


def cmd_plugins(args: argparse.Namespace) -> int:
    from fleetmesh.gateway.contracts.plugins import registry

    reg = registry()
    rows = [(i.name, i.distribution, i.version, ", ".join(i.provides) or "-", i.error or "ok") for i in reg.pm.infos]
    if args.json:
        print(
            json.dumps(
                [dict(zip(("name", "distribution", "version", "provides", "status"), r, strict=True)) for r in rows],
                indent=2,
            )
        )
        return 0
    header = ("PLUGIN", "DISTRIBUTION", "VERSION", "PROVIDES", "STATUS")
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(5)]
    for r in [header, *rows]:
        print("  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
    return 1 if any(i.error for i in reg.pm.infos) and args.strict else 0


def cmd_schema(args: argparse.Namespace) -> int:
    from fleetmesh.schemas import MESSAGES
    from fleetmesh.schemas.jsonschema import dumps, schema_of

    if args.name == "config":
        from fleetmesh.gateway.config import config_json_schema
        from fleetmesh.gateway.contracts.plugins import registry

        print(dumps(config_json_schema(registry())), end="")
        return 0
    if args.name not in MESSAGES:
        print(f"unknown schema {args.name!r}; known: config, {', '.join(MESSAGES)}", file=sys.stderr)
        return 2
    print(dumps(schema_of(args.name)), end="")
    return 0


def send_action(action: str, params: Sequence[str]) -> Any:
    """The action ``fleetmesh send ROBOT ACTION PARAMS...`` sends (values JSON where they parse); ValueError
    saying in one line what is wrong."""
    from pydantic import ValidationError

    from fleetmesh.gateway.client import parse_action

    values: dict[str, Any] = {}
    for p in params:
        key, sep, value = p.partition("=")
        if not sep:
            raise ValueError(f"parameter {_shown(p)} must be key=value")
        try:
            values[key] = json.loads(value)
        except (ValueError, RecursionError):  # not JSON, or nested past the parser's stack: the text itself
            values[key] = value
    try:
        return parse_action(action, values)
    except ValidationError as exc:
        raise ValueError(f"bad action {_shown(action)}: {_first_error(exc)}") from None
    except RecursionError:
        raise ValueError(f"bad action {_shown(action)}: its parameters are nested too deeply") from None


def _shown(text: str) -> str:
    shown = repr(text)
    return shown if len(shown) <= 80 else shown[:77] + "..."


def cmd_send(args: argparse.Namespace) -> int:
    from fleetmesh.gateway.client import FleetClient
    from fleetmesh.gateway.infra.bus import Bus
    from fleetmesh.gateway.keys import check_segment

    fleet, _, robot_id = args.robot.partition("/")
    try:  # one robot: a wildcard would ask every robot it matches, a '/' make no robot's key
        check_segment(fleet, "fleet")
        check_segment(robot_id, "robot id")
    except ValueError as exc:
        print(f"ROBOT must be <fleet>/<robot>: {exc}", file=sys.stderr)
        return 2
    try:
        action = send_action(args.action, args.params)
    except ValueError as exc:
        print(exc, file=sys.stderr)
        return 2
    token = os.environ.get(args.token_env) if args.token_env else None
    if args.token_env and not token:  # else the command goes without credentials, to be refused as forged
        print(f"--token-env: {_shown(args.token_env)} is not set", file=sys.stderr)
        return 2

    async def go() -> int:
        async with Bus(_bus_config(args)) as bus:
            result = await FleetClient(bus, args.platform, token).send(fleet, robot_id, action, timeout=args.timeout)
        print(result.model_dump_json(exclude_none=True, indent=2))
        return 0 if result.status.value in ("succeeded", "accepted") else 1

    return asyncio.run(go())


def _first_error(exc: ValidationError) -> str:
    """The first problem of a ValidationError in one line: where, and what (pydantic's own text spans lines)."""
    errors = exc.errors()
    first = errors[0]
    where = ".".join(str(p) for p in first["loc"][1:]) or "action"
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return f"{where}: {first['msg']}{more}"


def cmd_watch(args: argparse.Namespace) -> int:
    from fleetmesh.gateway.watch import watch

    return asyncio.run(
        watch(_bus_config(args), args.keyexpr, once=args.once, interval=args.interval, duration=args.duration)
    )


def cmd_status(args: argparse.Namespace) -> int:
    from fleetmesh.gateway.status import status

    return asyncio.run(status(_bus_config(args), args.gateway, args.json, args.timeout))


# ---------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    """The full parser, plugin commands included."""
    parser = argparse.ArgumentParser(
        prog="fleetmesh",
        description="fleetmesh: a robot-agnostic connectivity gateway for warehouse fleets.",
        epilog="Run 'fleetmesh COMMAND --help' for a command's options.",
    )
    parser.add_argument("--version", action="version", version=f"fleetmesh {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser(
        "run",
        help="run a gateway from a config file",
        description="Run a gateway: join the bus and serve every configured connector and service.",
    )
    p.add_argument("config", help="gateway config (YAML)")
    p.add_argument("--duration", type=seconds, default=None, help="stop after this many seconds")
    p.add_argument("--log-level", choices=["debug", "info", "warning", "error"], default=None)
    p.add_argument(
        "--log-format",
        choices=["text", "json"],
        default=None,
        help="text, or one JSON object a line (default: the config's gateway.log_format)",
    )
    p.add_argument(
        "--watch-config",
        action="store_true",
        help="reload when the config file or a file it includes changes (gateway.reload.watch)",
    )
    _bus_options(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser(
        "validate",
        help="check config files",
        description="Validate config files; print every error with file:line:column and path.",
    )
    p.add_argument("config", nargs="+", help="config files")
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser(
        "plugins",
        help="list installed plugins",
        description="List every plugin found in the 'fleetmesh' entry-point group.",
    )
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--strict", action="store_true", help="exit 1 when a plugin failed to load")
    p.set_defaults(func=cmd_plugins)

    p = sub.add_parser(
        "schema",
        help="print a JSON Schema",
        description="Print the JSON Schema of a bus message, or of the whole config ('config').",
    )
    p.add_argument("name", help="config, robot_state, telemetry, command, command_reply, occupancy_grid, presence")
    p.set_defaults(func=cmd_schema)

    p = sub.add_parser(
        "watch",
        help="live table of the robots on a bus",
        description="Show every robot seen on the bus: state, pose, battery, presence.",
    )
    p.add_argument("keyexpr", nargs="?", default="fleetmesh/robot/*/*/state", help="state key expression")
    p.add_argument("--once", action="store_true", help="print one snapshot and exit")
    p.add_argument("--interval", type=seconds, default=1.0, help="refresh period, seconds")
    p.add_argument("--duration", type=seconds, default=None, help="stop after this many seconds")
    _bus_options(p, mode="client")
    p.set_defaults(func=cmd_watch)

    p = sub.add_parser(
        "send",
        help="send a command to a robot and print the reply",
        description="Send ACTION to ROBOT (<fleet>/<robot>) and print the CommandReply. "
        "Examples: send mir/mir-1 pause; send mir/mir-1 move_to x=3 y=1.5 theta=0; "
        "send arcl/lynx-1 move_to_goal goal=goal_3",
    )
    p.add_argument("robot", help="<fleet>/<robot>")
    p.add_argument("action", help="move_to, move_to_goal, velocity, pause, resume, cancel, dock, or a custom name")
    p.add_argument("params", nargs="*", help="key=value parameters (values parsed as JSON when they can be)")
    p.add_argument("--timeout", type=seconds, default=30.0, help="seconds to wait for the reply")
    p.add_argument("--platform", default=None, help="platform id to send as")
    p.add_argument("--token-env", default=None, help="environment variable holding the platform's secret")
    _bus_options(p, mode="client")
    p.set_defaults(func=cmd_send)

    p = sub.add_parser(
        "status",
        help="health and readiness of the gateways on a bus",
        description="Ask every gateway on the bus (or --gateway ID) for its health and readiness; "
        "exit 0 when all are healthy and ready, 1 when one is not, 2 when none answers.",
    )
    p.add_argument("--gateway", "-g", default=None, metavar="ID", help="only this gateway")
    p.add_argument("--json", action="store_true", help="print the full reports as JSON")
    p.add_argument("--timeout", type=seconds, default=3.0, help="seconds to wait for answers")
    _bus_options(p, mode="client")
    p.set_defaults(func=cmd_status)

    from fleetmesh.gateway.contracts.plugins import add_cli_commands, plugin_manager

    add_cli_commands(plugin_manager(), sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``fleetmesh`` console script."""
    if (sys.argv[1:] if argv is None else list(argv))[:1] == ["run"]:
        _stop_on_signals()  # before the plugins load for the parser: a SIGTERM there is a stop too
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
    except _StopAsked as exc:
        return _stopped_starting(exc.signum)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from fleetmesh.gateway.infra.bus import BusError

    try:
        return int(args.func(args) or 0)
    except BusError as exc:  # `-e garbage`, a port in use: what the operator got wrong, not a traceback
        print(f"fleetmesh: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `fleetmesh watch | head`: the reader is gone, which is no error
        _silence_stdout()
        return 0
    except OSError as exc:  # `> /dev/full`, an output folder that is not writable: the cause, in one line
        _silence_stdout()  # its last flush would fail again, in a traceback
        print(f"fleetmesh: {exc}", file=sys.stderr)
        return 1


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so the interpreter's last flush does not fail on the closed pipe again."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
