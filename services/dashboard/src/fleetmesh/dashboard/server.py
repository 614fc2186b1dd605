"""The dashboard's server: follows the bus into a :class:`~fleetmesh.dashboard.view.FleetView`, serves the page.

Over the gateway's shared HTTP server (:mod:`fleetmesh.gateway.infra.http`), on loopback by default:

* ``GET /`` the page; ``GET /static/<file>`` its script and style (package data, nothing from a CDN);
* ``GET /api/view`` everything the page shows (polled twice a second), ``GET /api/map`` the site grid;
* ``POST /api/command`` ``{"fleet", "robot_id", "x", "y", "theta"}``: a site ``move_to`` to a placed robot,
  sent as the dashboard's platform; ``202 {"id"}`` and the reply shows in the view when it comes.
  ``403`` when the dashboard is read-only or may not command that robot, ``409`` when the robot has no
  site pose (a site command needs a registered robot), ``400`` for a bad body, ``429`` past
  :data:`MAX_PENDING` commands in flight.

Every request must name this server in its ``Host`` (a page of another site reaching loopback through
DNS rebinding is refused), and a command must be ``application/json`` from this origin (a cross-site
form cannot post one).
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import logging
import math
import ssl
import time
import uuid
from collections.abc import Callable
from importlib.resources import files
from typing import Any

import orjson

from fleetmesh.dashboard.access import Access
from fleetmesh.dashboard.sitemap import MAX_COORDINATE
from fleetmesh.dashboard.view import FleetView
from fleetmesh.gateway.sdk import (
    Bus,
    HttpError,
    HttpLimits,
    HttpServer,
    RateLimitedLog,
    Request,
    Response,
    keys,
)
from fleetmesh.schemas import Command, CommandReply, CommandStatus, MoveTo, Pose

__all__ = ["MAX_PENDING", "Dashboard", "parse_listen"]

log = logging.getLogger(__name__)

MAX_PENDING = 32
"""Commands in flight at once; more are answered 429."""
STATS_PERIOD = 2.0
"""Seconds between reads of the gateways' counters."""
COMPOSE_PERIOD = 0.25
"""Seconds between checks whether the site map must be composed again."""
START_TIMEOUT = 2.0
"""Seconds each start-up read of the gateways' last-value caches may take."""
LIMITS = HttpLimits(max_connections=64, idle_timeout=30.0)
"""A few browsers: few connections, idle ones kept 30 s."""
_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
}
_NO_STORE = (("cache-control", "no-store"),)


def parse_listen(listen: str) -> tuple[str, int]:
    """``host:port`` (``[v6]:port`` for IPv6) into its parts; ValueError when it is not one."""
    host, sep, port = listen.rpartition(":")
    if not sep or not port.isdigit() or not host or int(port) > 65535:
        raise ValueError(f"listen must be host:port, e.g. 127.0.0.1:8080 (got {listen!r})")
    return host.strip("[]"), int(port)


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _text(body: Any, name: str) -> str:
    """``body[name]``, a JSON string (KeyError when absent, TypeError when another type)."""
    value = body[name]
    if not isinstance(value, str):
        raise TypeError(f"{name} must be a text, not {type(value).__name__}")
    return value


def _number(body: Any, name: str) -> float:
    """``body[name]`` (0 when absent), a JSON number: never a boolean or a numeric text, which ``float()`` takes."""
    value = body.get(name, 0.0)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TypeError(f"{name} must be a number, not {type(value).__name__}")
    return float(value)


def _static() -> dict[str, tuple[bytes, str]]:
    folder = files("fleetmesh.dashboard") / "static"
    return {
        f.name: (f.read_bytes(), _TYPES[ext])
        for f in folder.iterdir()
        if (ext := f.name[f.name.rfind(".") :]) in _TYPES
    }


class Dashboard:
    """The web dashboard over one bus session, as ``access`` allows; ``start`` then ``close``.

    ``notes`` adds panels to the page: a callable returning ``{title: [lines]}`` (the demo's script).
    """

    def __init__(
        self,
        bus: Bus,
        access: Access,
        *,
        site: str = "site",
        map_key: str | None = None,
        listen: str = "127.0.0.1:8080",
        title: str = "fleetmesh dashboard",
        notes: Callable[[], dict[str, list[str]]] | None = None,
        log_interval: float = 10.0,
        tls: ssl.SSLContext | None = None,
    ):
        self.bus = bus
        self.tls = tls
        self.access = access
        self.host, self.port = parse_listen(listen)
        self.title = title
        self.notes = notes
        self.log_interval = log_interval
        self.view = FleetView(site, map_key, access.may_read, log_interval)
        self.url = ""
        self.counts: dict[str, int] = {"sent": 0, "refused": 0, "busy": 0}
        self._ratelog = RateLimitedLog(log, log_interval)
        self._files = _static()
        self._server: HttpServer | None = None
        self._declared: list[Any] = []
        self._tasks: set[asyncio.Task[Any]] = set()
        self._pending = 0

    # ------------------------------------------------------------------ lifecycle

    async def start(self) -> str:
        """Follow the bus, read what the gateways hold already, listen; returns the page's URL."""
        if not _is_loopback(self.host):
            log.warning(
                "dashboard listens on %s, beyond loopback: anyone who reaches it acts as platform %s",
                self.host,
                self.access.platform or "(none)",
            )
        v, bus = self.view, self.bus
        follow = [
            (keys.ALL_STATES, v.on_state),
            (keys.ALL_PRESENCE, v.on_presence),
            (keys.ALL_TELEMETRY, v.on_telemetry),
            (keys.ALL_MAPS, v.on_robot_map),
            (keys.ALL_REGISTRATIONS, v.on_registration),
        ]
        if v.map_key is not None:
            follow.append((v.map_key, v.on_background))
        for expr, handler in follow:
            self._declared.append(bus.subscribe(expr, handler))
        self._declared.append(bus.watch_liveliness(keys.ALL_ROBOTS, v.on_alive))
        # what was published before these subscriptions: the gateways' last-value caches answer
        await asyncio.gather(*(self._catch_up(expr, handler) for expr, handler in follow))
        self._spawn(self._poll_stats(), "stats")
        self._spawn(self._compose(), "site map")
        self._server = HttpServer(
            self.handle,
            host=self.host,
            port=self.port,
            limits=LIMITS,
            max_body=4096,
            name="dashboard",
            log_interval=self.log_interval,
            ssl=self.tls,
        )
        bound = await self._server.start()
        shown = f"[{self.host}]" if ":" in self.host else self.host
        self.url = f"{'https' if self.tls else 'http'}://{shown}:{bound}/"
        self.port = bound
        log.info(
            "dashboard for site %s at %s (platform %s, %s)",
            v.site,
            self.url,
            self.access.platform or "-",
            "commands" if self.access.commands else "read-only",
        )
        return self.url

    async def _catch_up(self, expr: str, handler: Callable[[Any], None]) -> None:
        try:
            for msg in await self.bus.get(expr, timeout=START_TIMEOUT):
                handler(msg)
        except Exception as exc:  # nobody answers (yet): the subscription fills in
            log.debug("nothing cached at %s: %s", expr, exc)

    async def _poll_stats(self) -> None:
        while True:
            try:
                for msg in await self.bus.get(keys.ALL_STATS, timeout=1.0):
                    with contextlib.suppress(ValueError):
                        self.view.on_stats(msg.json())
            except Exception as exc:  # a gateway that answers badly must not stop the page
                self._ratelog.warning("stats", "reading the gateways' counters failed: %s", exc)
            await asyncio.sleep(STATS_PERIOD)

    async def _compose(self) -> None:
        while True:
            if self.view.stale():
                try:
                    await asyncio.to_thread(self.view.compose())
                except Exception:  # a bug must not stop the page: the old map stays
                    if self._ratelog.error("compose", "composing the site map failed"):
                        log.debug("compose traceback", exc_info=True)
            await asyncio.sleep(COMPOSE_PERIOD)

    def _spawn(self, coro: Any, name: str) -> asyncio.Task[Any]:
        task = asyncio.create_task(coro, name=f"dashboard {name}")
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    async def close(self) -> None:
        """Stop listening and following the bus (the bus itself stays open: it is the caller's)."""
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        for entity in self._declared:
            self.bus.undeclare(entity)
        self._declared.clear()
        if self._server is not None:
            await self._server.close()
            self._server = None

    def stats(self) -> dict[str, Any]:
        """JSON-ready counters: commands sent, refused, busy; bad messages; the HTTP server's."""
        return {
            **self.counts,
            "rejected_messages": dict(self.view.rejected),
            "http": self._server.stats() if self._server is not None else {},
        }

    # ------------------------------------------------------------------ HTTP

    def _check_host(self, req: Request) -> None:
        if not _is_loopback(self.host):
            return
        host = (req.header("host") or b"").decode("latin-1").lower()
        name, _, port = host.rpartition(":")
        if port != str(self.port) or not _is_loopback(name.strip("[]")):
            raise HttpError(421, "this dashboard answers only to its own loopback address")

    async def handle(self, req: Request) -> Response:
        """One request; see the module docstring."""
        self._check_host(req)
        path = req.path
        if path == "/api/command":
            if req.method != "POST":
                raise HttpError(405, "POST a command")
            return await self.post_command(req)
        if req.method not in ("GET", "HEAD"):
            raise HttpError(405, "only GET")
        if path in ("/", "/index.html"):
            return Response(200, self._files["index.html"][0], self._files["index.html"][1], _NO_STORE)
        if path.startswith("/static/") and path[8:] in self._files:
            body, ctype = self._files[path[8:]]
            return Response(200, body, ctype, _NO_STORE)
        if path == "/api/view":
            return Response.json(200, self.page_view(), _NO_STORE)
        if path == "/api/map":
            return Response.json(200, self.view.map_json(), _NO_STORE)
        raise HttpError(404, f"no such page: {path[:100]}")

    def page_view(self) -> dict[str, Any]:
        """The view as the page gets it: the fleet, who the page acts as, and the notes."""
        doc = self.view.snapshot(self.access.may_command)
        doc.update(
            title=self.title,
            platform=self.access.platform,
            commands=self.access.commands,
            notes=self.notes() if self.notes is not None else {},
            dashboard=self.stats(),
            now=time.time(),
        )
        return doc

    # ------------------------------------------------------------------ commands

    def _refuse(self, status: int, message: str) -> Response:
        self.counts["refused"] += 1
        self._ratelog.warning(f"refused {status}", "dashboard refused a command: %s", message)
        return Response.error(status, message)

    async def post_command(self, req: Request) -> Response:
        """A site ``move_to`` from the page: checked here, sent in the background, its reply recorded."""
        ctype = (req.header("content-type") or b"").split(b";")[0].strip().lower()
        origin, host = req.header("origin"), req.header("host") or b""
        own = (b"https://" if self.tls is not None else b"http://") + host.lower()
        if ctype != b"application/json" or (origin is not None and origin.lower() != own):
            return self._refuse(403, "a command must be JSON from this dashboard's own page")
        if not self.access.commands:
            return self._refuse(403, f"this dashboard is read-only (platform {self.access.platform or '-'})")
        try:
            body = orjson.loads(req.body)
            fleet, robot_id = _text(body, "fleet"), _text(body, "robot_id")
            x, y, theta = (_number(body, k) for k in ("x", "y", "theta"))
            keys.robot(fleet, robot_id)
        except (ValueError, KeyError, TypeError) as exc:
            return self._refuse(400, f"bad command: {exc}")
        if not all(math.isfinite(v) and abs(v) < MAX_COORDINATE for v in (x, y, theta)):
            return self._refuse(400, "x, y and theta must be finite numbers")
        if not self.access.may_read(fleet, robot_id) or not self.access.may_command(fleet, robot_id):
            return self._refuse(403, f"platform {self.access.platform or '-'} may not command {fleet}/{robot_id}")
        state = self.view.table.states.get((fleet, robot_id))
        if state is None or self.view.site_pose(state) is None:
            return self._refuse(
                409,
                f"{fleet}/{robot_id} has no pose in site {self.view.site!r}: "
                f"{self.view.why_unplaced((fleet, robot_id), state)}",
            )
        if self._pending >= MAX_PENDING:
            self.counts["busy"] += 1
            return Response.error(429, f"{MAX_PENDING} commands are in flight already")
        command = Command(
            id=uuid.uuid4().hex[:12],
            fleet=fleet,
            robot_id=robot_id,
            issuer=self.access.platform,
            action=MoveTo(pose=Pose(x=x, y=y, theta=theta, frame_id=self.view.site)),
        )
        record = {
            "id": command.id,
            "fleet": fleet,
            "robot_id": robot_id,
            "action": "move_to",
            "target": {"x": x, "y": y, "theta": theta, "frame_id": self.view.site},
            "status": "sent",
            "message": "",
            "sent": time.time(),
            "replied": None,
        }
        self.view.on_reply(record, None)
        self.counts["sent"] += 1
        self._pending += 1
        self._spawn(self._send(command, record), f"command {command.id}")
        return Response.json(202, {"id": command.id})

    async def _send(self, command: Command, record: dict[str, Any]) -> None:
        try:
            reply = await self.access.send(command)
        except Exception as exc:  # the reply says what went wrong; the dashboard goes on
            reply = CommandReply(
                id=command.id,
                robot_id=command.robot_id,
                fleet=command.fleet,
                status=CommandStatus.FAILED,
                message=f"{type(exc).__name__}: {exc}",
            )
        finally:
            self._pending -= 1
        self.view.on_reply(record, reply)
