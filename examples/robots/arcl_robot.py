"""An ARCL-like robot: the line protocol of Omron's ARCL, simulated, on a real TCP socket.

    python examples/robots/arcl_robot.py --port 7171 --password secret
    python examples/robots/arcl_robot.py --dial 127.0.0.1:7272 --name ld-2 --password secret

Listening (default), it takes any number of clients; with ``--dial`` it
connects out (ARCL's outgoing mode), first sending ``Name: <name>``, and
redials when the connection drops. Either way a session goes:

    Enter password:                 (a prompt, no newline)
    <password>
    Welcome to the server.          (or "Invalid password", and the socket closes)
    Commands:
    goto <goal> ...                 (one line per command)
    End of commands

Then: ``status`` (Status, DockingState, StateOfCharge, Location x y th in mm
and degrees, LocalizationScore, Temperature), ``oneLineStatus``, ``goto <goal>``
(``Going to <goal>``, later ``Arrived at <goal>``; ``goal_blocked`` ends in
``Failed going to goal goal_blocked``; an unknown goal is a ``CommandError``),
``gotoPoint x y th``, ``stop``, ``dock`` (``Arrived at dock``, ``Docked``),
``getGoals`` (``Goal: ...`` lines, ``End of goals``), ``echo``, ``quit``; any
other line is ``CommandError: <line>``. Motion outcomes and the emergency stop
(``EStop pressed`` / ``EStop relieved``) go to every logged-in client.

In-process (tests, benchmarks)::

    robot = ArclRobot(password="secret", speed=4000)
    server = await robot.serve("127.0.0.1", 0)
    robot.press_estop()
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import math
import time

log = logging.getLogger("arcl_robot")

DEFAULT_GOALS: dict[str, tuple[float, float, float]] = {
    "goal_1": (2000.0, 0.0, 0.0),
    "goal_2": (2000.0, 2000.0, 90.0),
    "goal_3": (0.0, 2000.0, 180.0),
    "goal_blocked": (4000.0, 4000.0, 45.0),
    "dock": (-1000.0, 0.0, 180.0),
}
BLOCKED = {"goal_blocked"}

COMMANDS = [
    ("dock", "sends the robot to the dock"),
    ("echo", "with no args gets echo, with args sets echo"),
    ("getGoals", "lists the goals"),
    ("goto", "sends the robot to a given goal"),
    ("gotoPoint", "drives to x y th (mm, mm, degrees)"),
    ("help", "gives the listing of available commands"),
    ("oneLineStatus", "gets the status of the robot on one line"),
    ("quit", "closes this connection to the server"),
    ("status", "gets the status of the robot"),
    ("stop", "stops the robot"),
]


class _Client:
    """One connection to the robot."""

    def __init__(self, writer: asyncio.StreamWriter):
        self.writer = writer
        self.logged_in = False

    def send(self, line: str) -> None:
        if not self.writer.is_closing():
            self.writer.write(line.encode() + b"\r\n")


class ArclRobot:
    """A simulated ARCL robot: pose, battery, goals, motion and emergency stop."""

    def __init__(
        self,
        password: str,
        name: str = "ld-1",
        *,
        speed: float = 1000.0,
        start: tuple[float, float, float] = (1000.0, -2000.0, 90.0),
        charge: float = 87.5,
        goals: dict[str, tuple[float, float, float]] | None = None,
    ):
        self.password = password
        self.name = name
        self.speed = speed
        self.x, self.y, self.th = start
        self.charge = charge
        self.goals = dict(DEFAULT_GOALS if goals is None else goals)
        self.status = "Idle"
        self.docked = False
        self.estop = False
        self.clients: set[_Client] = set()
        self.connections = 0
        """Connections accepted (or made, when dialing) so far."""
        self.connection_times: list[float] = []
        self.logins = 0
        self.received: list[str] = []
        """Every command line received after a login, in order."""
        self._motion: asyncio.Task[None] | None = None
        self._servers: list[asyncio.Server] = []

    # ------------------------------------------------------------------ network

    async def serve(self, host: str = "127.0.0.1", port: int = 7171) -> asyncio.Server:
        """Listen for clients; returns the server (``server.sockets[0].getsockname()[1]`` is the port)."""
        server = await asyncio.start_server(self.handle, host, port)
        self._servers.append(server)
        return server

    async def dial(self, host: str, port: int, retry: float = 1.0, *, source: str | None = None) -> None:
        """Connect out to ``host:port`` (from the local address ``source``, if given) and serve that
        connection; redial ``retry`` s after it ends."""
        local = (source, 0) if source is not None else None
        while True:
            try:
                reader, writer = await asyncio.open_connection(host, port, local_addr=local)
            except OSError as exc:
                log.info("dial %s:%d failed: %s", host, port, exc)
            else:
                writer.write(f"Name: {self.name}\r\n".encode())
                await self.handle(reader, writer)
            await asyncio.sleep(retry)

    async def close(self) -> None:
        """Stop listening, drop every client and stop moving."""
        for server in self._servers:
            server.close()
        for c in list(self.clients):
            c.writer.close()
        if self._motion is not None:
            self._motion.cancel()
        for server in self._servers:
            with contextlib.suppress(Exception):
                await server.wait_closed()
        self._servers.clear()

    async def handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """Serve one connection: the password, then commands until it closes."""
        self.connections += 1
        self.connection_times.append(time.monotonic())
        client = _Client(writer)
        try:
            writer.write(b"Enter password:")
            line = await reader.readline()
            if line.decode(errors="replace").strip() != self.password:
                client.send("Invalid password")
                await writer.drain()
                return
            self.logins += 1
            client.logged_in = True
            self.clients.add(client)
            client.send("Welcome to the server.")
            self._help(client)
            while True:
                raw = await reader.readline()
                if not raw:
                    return
                text = raw.decode(errors="replace").strip()
                if text:
                    self.received.append(text)
                    if not self.command(client, text):
                        return
                await writer.drain()
        except (ConnectionError, asyncio.LimitOverrunError, ValueError):
            return
        finally:
            self.clients.discard(client)
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    def broadcast(self, line: str) -> None:
        """Send ``line`` to every logged-in client."""
        for c in list(self.clients):
            c.send(line)

    # ------------------------------------------------------------------ protocol

    def command(self, client: _Client, text: str) -> bool:
        """Answer one command line; False to close the connection."""
        word, _, rest = text.partition(" ")
        verb = word.lower()
        args = rest.split()
        if verb == "quit":
            client.send("Closing connection")
            return False
        if verb == "help":
            self._help(client)
        elif verb == "status":
            for line in self.status_lines():
                client.send(line)
        elif verb == "onelinestatus":
            client.send(" ".join(self.status_lines()))
        elif verb == "echo":
            client.send("Echo is on" if not args else f"Echo {' '.join(args)}")
        elif verb == "getgoals":
            for goal in self.goals:
                if goal != "dock":
                    client.send(f"Goal: {goal}")
            client.send("End of goals")
        elif verb == "goto" and len(args) == 1:
            self._goto(client, args[0])
        elif verb == "gotopoint" and len(args) == 3:
            try:
                x, y, th = (float(a) for a in args)
            except ValueError:
                client.send(f"CommandError: {text}")
            else:
                label = f"point {args[0]} {args[1]} {args[2]}"
                self._start(client, label, (x, y, th))
        elif verb == "stop":
            client.send("Stopping")
            self._halt()
            self.status = "Stopped"
            self.broadcast("Stopped")
        elif verb == "dock":
            client.send("Docking")
            self._start(client, "dock", self.goals["dock"], dock=True)
        else:
            client.send(f"CommandError: {text}")
        return True

    def status_lines(self) -> list[str]:
        """The reply to ``status``."""
        return [
            f"Status: {self.status}",
            f"DockingState: {'Docked' if self.docked else 'Undocked'}",
            f"StateOfCharge: {self.charge:.1f}",
            f"Location: {round(self.x)} {round(self.y)} {round(self.th)}",
            "LocalizationScore: 0.953",
            f"Temperature: {31 + round(self.charge) % 3}",
        ]

    def _help(self, client: _Client) -> None:
        client.send("Commands:")
        for name, text in COMMANDS:
            client.send(f"{name} {text}")
        client.send("End of commands")

    # ------------------------------------------------------------------ motion

    def _goto(self, client: _Client, goal: str) -> None:
        target = self.goals.get(goal)
        if target is None or goal == "dock":
            client.send(f"CommandError: goto {goal}")
            client.send(f"CommandErrorDescription: Unknown goal {goal}")
            return
        self._start(client, goal, target)

    def _start(self, client: _Client, label: str, target: tuple[float, float, float], dock: bool = False) -> None:
        if self.estop:
            self.broadcast(f"Failed going to goal {label}: emergency stop pressed")
            return
        self._halt()
        if not dock:
            client.send(f"Going to {label}")
        self.docked = False
        self.status = "Docking" if dock else f"Going to {label}"
        self._motion = asyncio.get_running_loop().create_task(self._drive(label, target, dock))

    def _halt(self) -> None:
        if self._motion is not None and not self._motion.done():
            self._motion.cancel()
        self._motion = None

    async def _drive(self, label: str, target: tuple[float, float, float], dock: bool) -> None:
        x0, y0 = self.x, self.y
        tx, ty, tth = target
        distance = math.hypot(tx - x0, ty - y0)
        duration = max(0.2, distance / self.speed)
        steps = max(1, int(duration / 0.05))
        for i in range(1, steps + 1):
            await asyncio.sleep(duration / steps)
            f = i / steps
            if label in BLOCKED and f >= 0.5:
                self.status = f"Failed going to goal {label}"
                self.broadcast(f"Failed going to goal {label}")
                return
            self.x, self.y = x0 + (tx - x0) * f, y0 + (ty - y0) * f
            self.charge = max(0.0, self.charge - 0.01)
        self.x, self.y, self.th = tx, ty, tth
        self.status = f"Arrived at {label}"
        self.broadcast(f"Arrived at {label}")
        if dock:
            self.docked = True
            self.status = "Docked"
            self.broadcast("Docked")
            while self.charge < 100.0:
                await asyncio.sleep(1.0)
                self.charge = min(100.0, self.charge + 0.5)

    # ------------------------------------------------------------------ events

    def press_estop(self) -> None:
        """The emergency stop is pressed: the robot halts and every client hears it."""
        self.estop = True
        self._halt()
        self.status = "EStop pressed"
        self.broadcast("EStop pressed")

    def relieve_estop(self) -> None:
        """The emergency stop is released."""
        self.estop = False
        self.status = "EStop relieved"
        self.broadcast("EStop relieved")


async def _main(args: argparse.Namespace) -> None:
    robot = ArclRobot(args.password, args.name, speed=args.speed)
    if args.dial:
        host, _, port = args.dial.rpartition(":")
        log.info("%s dialing %s", args.name, args.dial)
        await robot.dial(host or "127.0.0.1", int(port))
        return
    server = await robot.serve(args.host, args.port)
    log.info("%s listening on %s:%d", args.name, args.host, server.sockets[0].getsockname()[1])
    if args.estop_every:
        while True:
            await asyncio.sleep(args.estop_every)
            robot.press_estop()
            await asyncio.sleep(min(3.0, args.estop_every / 2))
            robot.relieve_estop()
    await server.serve_forever()


def main(argv: list[str] | None = None) -> None:
    """Command line entry point."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=7171, help="port to listen on (default 7171)")
    p.add_argument("--password", default="adept", help="the login password")
    p.add_argument("--name", default="ld-1", help="robot name (sent first in --dial mode)")
    p.add_argument("--dial", metavar="HOST:PORT", help="connect out to a gateway instead of listening")
    p.add_argument("--speed", type=float, default=1000.0, help="driving speed, mm/s")
    p.add_argument(
        "--estop-every",
        type=float,
        default=0.0,
        metavar="S",
        help="press (then release) the emergency stop every S seconds",
    )
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(_main(args))


if __name__ == "__main__":
    main()
