#!/usr/bin/env python3
"""A simulated fleet of robots with a MiR-like REST API (standard library only, but for the maps).

One process serves many robots, either under one port by path::

    python examples/robots/rest_robot.py --port 8081 --robots 3
    curl -u admin:secret http://127.0.0.1:8081/robots/2/api/v2.0.0/status

or one port per robot (``--base-port 9001``: robot n on port 9000+n, at ``/api/v2.0.0/...``).
With one robot, ``/api/v2.0.0/...`` at the root is robot 1 as well.

API of each robot (MiR semantics, JSON bodies)::

    GET    /api/v2.0.0/status         battery_percentage, position {x, y, orientation (deg)},
                                      velocity {linear, angular}, state_id, state_text,
                                      mission_text, mission_queue_id, errors [{code, description, module}]
    PUT    /api/v2.0.0/status         {"state_id": 4} pauses, {"state_id": 3} resumes
    GET    /api/v2.0.0/missions       the missions this robot knows: [{guid, name, url}]
    POST   /api/v2.0.0/mission_queue  {"mission_id": guid or name, "parameters": [{id, value}]}
                                      the "move" mission takes x, y (m) and orientation (deg)
    GET    /api/v2.0.0/mission_queue  [{id, mission_id, state, url}]
    DELETE /api/v2.0.0/mission_queue  abort the running mission and clear the queue

Maps (``--map-robots K``: the first K robots explore one building with a ray-cast lidar, see
explorer.py; needs numpy, OpenCV and fleetmesh-mapmerge, as in the workspace)::

    GET    /api/v2.0.0/maps           [{guid, name, url}]
    GET    /api/v2.0.0/maps/<guid>    guid, name, map (base64 PNG, map_saver's grey levels), resolution,
                                      origin_x, origin_y, origin_theta: the map so far, in the robot's own
                                      frame; the status names it in ``map_id``

An exploring robot drives its route whenever it has no mission (state Executing, "Exploring").

Basic auth when a password is set (``--password`` or ``MIR_PASSWORD``; user ``--username`` or
``MIR_USERNAME``, default ``admin``). Refusals carry ``{"error_code", "error_human"}`` like MiR.

Push mode (``--push http://127.0.0.1:8090/push/mir-{n}``): every robot also POSTs its status
there every ``--push-period`` seconds, as robots of vendors that push do.

Admin (no auth, for tests and demos)::

    POST /admin/robots/<n>   {"fail": "500" | "garbage" | "partial" | "slow" | "close" | null,
                              "state_id": 10, "errors": [...], "battery": 12.5, "position": {...},
                              "new_map": true (re-map: a new guid), "map_doc": {...} | null (served
                              instead of the map, for hostile-input tests)}
    GET  /admin/stats        requests served, by robot

The robots move at ``--speed`` m/s toward their mission goal and drain their battery. The
world advances lazily, at each request, so thousands of idle robots cost nothing.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import json
import math
import os
import re
import signal
import sys
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

API = "/api/v2.0.0"
STATE_TEXT = {
    1: "Starting",
    2: "ShuttingDown",
    3: "Ready",
    4: "Pause",
    5: "Executing",
    6: "Aborted",
    7: "Completed",
    8: "Docked",
    9: "Docking",
    10: "EmergencyStop",
    11: "ManualControl",
    12: "Error",
}
GOALS: dict[str, tuple[float, float, float]] = {
    "A": (5.0, 0.0, 0.0),
    "B": (5.0, 5.0, 90.0),
    "C": (0.0, 5.0, 180.0),
    "charger": (0.0, 0.0, 270.0),
}
MOVE = "move"


def mission_guid(name: str) -> str:
    """The stable guid of a simulated mission."""
    return str(uuid.uuid5(uuid.NAMESPACE_URL, f"fleetmesh-rest-robot/{name}"))


MISSIONS = {mission_guid(n): n for n in [MOVE, *GOALS]}
FAULTS = {"500", "garbage", "partial", "slow", "close"}


class HttpError(Exception):
    """A MiR-style refusal: status and human text."""

    def __init__(self, status: int, human: str):
        super().__init__(human)
        self.status = status
        self.human = human


@dataclass
class Mission:
    """One queued mission."""

    id: int
    guid: str
    goal: tuple[float, float, float]
    state: str = "Pending"


@dataclass
class SimRobot:
    """One robot's world: pose, battery, mission queue, faults."""

    n: int
    speed: float
    drain: float
    x: float = 0.0
    y: float = 0.0
    heading: float = 0.0
    battery: float = 100.0
    state_id: int = 3
    paused: bool = False
    queue: deque[Mission] = field(default_factory=deque)
    errors: list[dict[str, Any]] = field(default_factory=list)
    fail: str | None = None
    moving: float = 0.0
    last: float = field(default_factory=time.monotonic)
    started: float = field(default_factory=time.monotonic)
    next_mission: int = 1
    requests: int = 0
    explorer: Any = None
    explore_speed: float = 1.0
    map_doc: Any = None

    def __post_init__(self) -> None:
        self.x = float((self.n - 1) % 10)
        self.y = float((self.n - 1) // 10 % 10)
        self.battery = 100.0 - (self.n * 7) % 40

    def advance(self, now: float) -> None:
        """Move the world to ``now``: drive toward the current goal, drain the battery."""
        dt, self.last = now - self.last, now
        self.moving = 0.0
        if dt <= 0:
            return
        running = self.queue[0] if self.queue and self.queue[0].state in ("Pending", "Executing") else None
        if running is None and self.explorer is not None and self._explore(dt):
            return
        if self.state_id in (10, 11, 12) or self.paused or running is None:
            self.battery = max(0.0, self.battery - self.drain * 0.1 * dt)
            if running is None and self.state_id == 5:
                self.state_id = 3
            return
        running.state = "Executing"
        self.state_id = 5
        gx, gy, gdeg = running.goal
        dx, dy = gx - self.x, gy - self.y
        dist = math.hypot(dx, dy)
        step = self.speed * dt
        if dist <= step:
            self.x, self.y, self.heading = gx, gy, gdeg
            running.state = "Done"
            self.queue.popleft()
            self.state_id = 5 if self.queue else 3
        else:
            self.x += dx / dist * step
            self.y += dy / dist * step
            self.heading = math.degrees(math.atan2(dy, dx))
            self.moving = self.speed
        self.battery = max(0.0, self.battery - self.drain * dt)

    def _explore(self, dt: float) -> bool:
        """Drive the exploration route (no mission queued); False when there is nothing to explore now."""
        if self.state_id in (10, 11, 12) or self.paused or self.explorer.done:
            return False
        self.x, self.y, heading = self.explorer.follow(self.x, self.y, self.explore_speed * dt)
        if heading is not None:
            self.heading = heading
        self.moving = self.explore_speed
        self.state_id = 5
        self.battery = max(0.0, self.battery - self.drain * dt)
        return True

    # ------------------------------------------------------------------ API

    def status(self) -> dict[str, Any]:
        running = self.queue[0] if self.queue else None
        if self.paused and running is not None:
            text = f"Paused: moving to {MISSIONS.get(running.guid, running.guid)}"
        elif running is not None:
            text = f"Moving to {MISSIONS.get(running.guid, running.guid)}"
        elif self.explorer is not None and self.state_id == 5:
            text = "Exploring"
        else:
            text = "Waiting for new missions..."
        state_id = 4 if self.paused and self.state_id in (3, 5) else self.state_id
        return {
            "robot_name": f"MiR_{self.n}",
            "serial_number": f"SIM{self.n:05d}",
            "battery_percentage": round(self.battery, 3),
            "battery_time_remaining": int(self.battery * 36),
            "position": {"x": round(self.x, 4), "y": round(self.y, 4), "orientation": round(self.heading, 3)},
            "velocity": {"linear": 0.0 if state_id != 5 else round(self.moving, 3), "angular": 0.0},
            "state_id": state_id,
            "state_text": STATE_TEXT.get(state_id, "Unknown"),
            "mode_id": 7,
            "mode_text": "Mission",
            "mission_text": text,
            "mission_queue_id": running.id if running else None,
            "errors": list(self.errors),
            "uptime": int(time.monotonic() - self.started),
            **({"map_id": self.explorer.guid} if self.explorer is not None else {}),
        }

    def map_document(self, guid: str) -> dict[str, Any]:
        if self.map_doc is not None:
            return dict(self.map_doc)
        if self.explorer is None or guid != self.explorer.guid:
            raise HttpError(404, f"no map with guid {guid!r}")
        return dict(self.explorer.mir_document())

    def set_state(self, body: Any) -> dict[str, Any]:
        state_id = body.get("state_id") if isinstance(body, dict) else None
        if state_id not in (3, 4):
            raise HttpError(400, f"Argument error: state_id must be 3 (Ready) or 4 (Pause), got {state_id!r}")
        if self.state_id in (10, 11, 12):
            raise HttpError(409, f"Cannot change state while the robot is in {STATE_TEXT[self.state_id]}")
        self.paused = state_id == 4
        return self.status()

    def add_mission(self, body: Any) -> dict[str, Any]:
        if not isinstance(body, dict) or not isinstance(body.get("mission_id"), str):
            raise HttpError(400, "Argument error: mission_id (a mission guid) is required")
        if self.state_id in (10, 12):
            raise HttpError(409, f"Cannot queue missions while the robot is in {STATE_TEXT[self.state_id]}")
        key = body["mission_id"]
        name = MISSIONS.get(key, key if key in GOALS or key == MOVE else None)
        if name is None:
            raise HttpError(400, f"Argument error: no mission with guid {key!r}")
        if name == MOVE:
            params: dict[Any, Any] = {
                p.get("id"): p.get("value") for p in body.get("parameters") or [] if isinstance(p, dict)
            }
            try:
                goal = (float(params["x"]), float(params["y"]), float(params.get("orientation", 0.0)))
            except (KeyError, TypeError, ValueError):
                raise HttpError(400, "Argument error: the move mission needs numeric x and y parameters") from None
        else:
            goal = GOALS[name]
        mission = Mission(self.next_mission, mission_guid(name), goal)
        self.next_mission += 1
        self.queue.append(mission)
        return {
            "id": mission.id,
            "mission_id": mission.guid,
            "state": mission.state,
            "url": f"/v2.0.0/mission_queue/{mission.id}",
        }

    def list_queue(self) -> list[dict[str, Any]]:
        return [
            {"id": m.id, "mission_id": m.guid, "state": m.state, "url": f"/v2.0.0/mission_queue/{m.id}"}
            for m in self.queue
        ]

    def clear_queue(self) -> None:
        self.queue.clear()
        if self.state_id == 5:
            self.state_id = 3

    def admin(self, body: dict[str, Any]) -> dict[str, Any]:
        if "fail" in body:
            if body["fail"] is not None and str(body["fail"]) not in FAULTS:
                raise HttpError(400, f"fail must be one of {sorted(FAULTS)} or null")
            self.fail = None if body["fail"] is None else str(body["fail"])
        if "state_id" in body:
            self.state_id = int(body["state_id"])
            if self.state_id not in (4, 5):
                self.paused = False
        if "errors" in body:
            self.errors = list(body["errors"])
        if "battery" in body:
            self.battery = float(body["battery"])
        if body.get("new_map") and self.explorer is not None:
            self.explorer.rebuild()
        if "map_doc" in body:
            self.map_doc = body["map_doc"]
        if "position" in body:
            pos = body["position"]
            self.x, self.y = float(pos.get("x", self.x)), float(pos.get("y", self.y))
            self.heading = float(pos.get("orientation", self.heading))
        return {"n": self.n, "fail": self.fail, **self.status()}


# --------------------------------------------------------------------------- HTTP


_REASONS = {
    200: "OK",
    201: "Created",
    204: "No Content",
    400: "Bad Request",
    401: "Unauthorized",
    404: "Not Found",
    405: "Method Not Allowed",
    409: "Conflict",
    413: "Payload Too Large",
    500: "Internal Server Error",
}
_ROBOT_PATH = re.compile(r"^/robots/(\d+)(/.*)$")
_ADMIN_PATH = re.compile(r"^/admin/robots/(\d+)$")
MAX_BODY = 1 << 20


@dataclass
class Response:
    status: int
    body: bytes = b""
    content_type: str = "application/json"
    headers: tuple[tuple[str, str], ...] = ()
    delay: float = 0.0
    close: bool = False


def _json(status: int, doc: Any) -> Response:
    return Response(status, json.dumps(doc, separators=(",", ":")).encode())


def _error(status: int, human: str) -> Response:
    return _json(status, {"error_code": str(status), "error_human": human})


class Simulator:
    """Routes requests to robots; shared by every port it listens on."""

    def __init__(
        self,
        robots: int,
        speed: float,
        drain: float,
        auth: str | None,
        fail: str | None,
        per_port: bool,
        slow: float,
        maps: argparse.Namespace | None = None,
    ):
        self.robots = {n: SimRobot(n, speed, drain) for n in range(1, robots + 1)}
        for r in self.robots.values():
            r.fail = fail
        if maps is not None and maps.map_robots > 0:
            # explorer.py is beside this script; it needs numpy, OpenCV and mapmerge, so only when mapping
            from explorer import Explorer

            bands = maps.map_bands or maps.map_robots
            for n in range(1, min(robots, maps.map_robots) + 1):
                r = self.robots[n]
                r.explorer = Explorer(maps.map_seed, maps.map_band_start + n - 1, bands, name=f"MiR_{n} map")
                r.x = r.y = r.heading = 0.0
                r.explore_speed = maps.explore_speed or speed
        self.auth = auth
        self.per_port = per_port
        self.slow = slow
        self.total = 0

    def handle(
        self, method: str, target: str, headers: dict[str, str], body: bytes, port_robot: int | None
    ) -> Response:
        self.total += 1
        path = target.split("?", 1)[0]
        if path.startswith("/admin/"):
            return self._admin(method, path, body)
        robot_n: int | None = port_robot
        if robot_n is None:
            m = _ROBOT_PATH.match(path)
            if m:
                robot_n, path = int(m.group(1)), m.group(2)
            elif len(self.robots) == 1:
                robot_n = 1
        robot = self.robots.get(robot_n) if robot_n is not None else None
        if robot is None:
            return _error(404, f"no robot at {target}")
        if self.auth is not None and headers.get("authorization") != self.auth:
            resp = _error(401, "Unauthorized: bad or missing credentials")
            resp.headers = (("WWW-Authenticate", 'Basic realm="robot"'),)
            return resp
        robot.requests += 1
        if robot.fail is not None:
            fault = self._fault(robot)
            if fault is not None:
                return fault
        robot.advance(time.monotonic())
        try:
            doc = json.loads(body) if body else None
        except ValueError:
            return _error(400, "Argument error: the body is not JSON")
        try:
            return self._route(robot, method, path, doc)
        except HttpError as exc:
            return _error(exc.status, exc.human)

    def _fault(self, robot: SimRobot) -> Response | None:
        if robot.fail == "500":
            return Response(500, b"Internal Server Error", "text/plain")
        if robot.fail == "garbage":
            return Response(200, b"<html><body>Oops, upgrading firmware</body></html>", "text/html")
        if robot.fail == "partial":
            return _json(200, {"robot_name": f"MiR_{robot.n}", "uptime": 1})
        if robot.fail == "slow":
            resp = _json(200, robot.status())
            resp.delay = self.slow
            return resp
        if robot.fail == "close":
            return Response(0, close=True)
        return None

    @staticmethod
    def _route(robot: SimRobot, method: str, path: str, doc: Any) -> Response:
        if path == f"{API}/status":
            if method == "GET":
                return _json(200, robot.status())
            if method == "PUT":
                return _json(200, robot.set_state(doc))
        elif path == f"{API}/mission_queue":
            if method == "GET":
                return _json(200, robot.list_queue())
            if method == "POST":
                return _json(201, robot.add_mission(doc))
            if method == "DELETE":
                robot.clear_queue()
                return Response(204)
        elif path == f"{API}/maps" and method == "GET":
            maps = [robot.explorer] if robot.explorer is not None else []
            return _json(200, [{"guid": e.guid, "name": e.name, "url": f"/v2.0.0/maps/{e.guid}"} for e in maps])
        elif path.startswith(f"{API}/maps/") and method == "GET":
            return _json(200, robot.map_document(path.rsplit("/", 1)[1]))
        elif path == f"{API}/missions":
            if method == "GET":
                return _json(200, [{"guid": g, "name": n, "url": f"/v2.0.0/missions/{g}"} for g, n in MISSIONS.items()])
        else:
            return _error(404, f"no such resource {path}")
        return _error(405, f"{method} is not allowed on {path}")

    def _admin(self, method: str, path: str, body: bytes) -> Response:
        if path == "/admin/stats" and method == "GET":
            return _json(200, {"total": self.total, "robots": {n: r.requests for n, r in self.robots.items()}})
        m = _ADMIN_PATH.match(path)
        if m and method == "POST":
            robot = self.robots.get(int(m.group(1)))
            if robot is None:
                return _error(404, "no such robot")
            try:
                doc = json.loads(body or b"{}")
                return _json(200, robot.admin(doc))
            except HttpError as exc:
                return _error(exc.status, exc.human)
            except (ValueError, TypeError, AttributeError) as exc:
                return _error(400, f"bad admin request: {exc}")
        return _error(404, f"no such admin resource {path}")


class HttpProtocol(asyncio.Protocol):
    """A small HTTP/1.1 server protocol: keep-alive, Content-Length bodies, pipelining in order."""

    def __init__(self, sim: Simulator, port_robot: int | None):
        self.sim = sim
        self.port_robot = port_robot
        self.buf = bytearray()
        self.transport: asyncio.Transport | None = None
        self.busy = False

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def connection_lost(self, exc: Exception | None) -> None:
        self.transport = None

    def data_received(self, data: bytes) -> None:
        self.buf += data
        if not self.busy:
            self._process()

    def _process(self) -> None:
        while self.transport is not None and not self.busy:
            end = self.buf.find(b"\r\n\r\n")
            if end < 0:
                if len(self.buf) > 65536:
                    self._send(_error(413, "headers too large"), close=True)
                return
            head = bytes(self.buf[:end]).decode("latin-1")
            lines = head.split("\r\n")
            try:
                method, target, version = lines[0].split(" ", 2)
            except ValueError:
                self._send(_error(400, "bad request line"), close=True)
                return
            headers = {}
            for line in lines[1:]:
                name, _, value = line.partition(":")
                headers[name.strip().lower()] = value.strip()
            try:
                length = int(headers.get("content-length", "0"))
            except ValueError:
                self._send(_error(400, "bad Content-Length"), close=True)
                return
            if length > MAX_BODY or "chunked" in headers.get("transfer-encoding", "").lower():
                self._send(_error(413, "body too large or chunked"), close=True)
                return
            if len(self.buf) < end + 4 + length:
                return
            body = bytes(self.buf[end + 4 : end + 4 + length])
            del self.buf[: end + 4 + length]
            close = headers.get("connection", "").lower() == "close" or version == "HTTP/1.0"
            resp = self.sim.handle(method, target, headers, body, self.port_robot)
            if resp.close:
                self.transport.close()
                return
            if resp.delay > 0:
                self.busy = True
                asyncio.get_running_loop().call_later(resp.delay, self._resume, resp, close)
                return
            self._send(resp, close)

    def _resume(self, resp: Response, close: bool) -> None:
        self.busy = False
        if self.transport is not None:
            self._send(resp, close)
            self._process()

    def _send(self, resp: Response, close: bool = False) -> None:
        if self.transport is None:
            return
        head = [f"HTTP/1.1 {resp.status} {_REASONS.get(resp.status, 'Status')}"]
        if resp.status != 204:
            head.append(f"Content-Type: {resp.content_type}")
            head.append(f"Content-Length: {len(resp.body)}")
        head.extend(f"{k}: {v}" for k, v in resp.headers)
        if close:
            head.append("Connection: close")
        self.transport.write(("\r\n".join(head) + "\r\n\r\n").encode("latin-1") + resp.body)
        if close:
            self.transport.close()


async def push_loop(sim: Simulator, url_template: str, period: float, token: str | None) -> None:
    """Push every robot's status to ``url_template`` (``{n}`` is the robot number) every ``period`` s."""
    parts = urlsplit(url_template)
    host, port = parts.hostname or "127.0.0.1", parts.port or 80
    conns: dict[int, tuple[asyncio.StreamReader, asyncio.StreamWriter]] = {}
    auth = f"Authorization: Bearer {token}\r\n" if token else ""
    while True:
        started = time.monotonic()
        for n, robot in sim.robots.items():
            robot.advance(time.monotonic())
            body = json.dumps(robot.status(), separators=(",", ":")).encode()
            path = (parts.path or "/").replace("{n}", str(n))
            head = (
                f"POST {path} HTTP/1.1\r\nHost: {host}:{port}\r\nContent-Type: application/json\r\n"
                f"{auth}Content-Length: {len(body)}\r\n\r\n"
            ).encode()
            try:
                if n not in conns:
                    conns[n] = await asyncio.open_connection(host, port)
                reader, writer = conns[n]
                writer.write(head + body)
                await writer.drain()
                status_head = await reader.readuntil(b"\r\n\r\n")
                length = re.search(rb"(?i)content-length:\s*(\d+)", status_head)
                if length:
                    await reader.readexactly(int(length.group(1)))
            except (OSError, asyncio.IncompleteReadError, asyncio.LimitOverrunError):
                conn = conns.pop(n, None)
                if conn is not None:
                    conn[1].close()
        await asyncio.sleep(max(0.0, period - (time.monotonic() - started)))


async def serve(args: argparse.Namespace, ready: Callable[[list[int]], None] | None = None) -> None:
    """Listen until SIGINT/SIGTERM."""
    password = args.password if args.password is not None else os.environ.get("MIR_PASSWORD")
    username = args.username or os.environ.get("MIR_USERNAME") or "admin"
    auth = None
    if password:
        auth = "Basic " + base64.b64encode(f"{username}:{password}".encode()).decode()
    sim = Simulator(args.robots, args.speed, args.drain, auth, args.fail, args.base_port is not None, args.slow, args)
    loop = asyncio.get_running_loop()
    servers = []

    def protocol_for(n: int | None) -> Callable[[], HttpProtocol]:
        return lambda: HttpProtocol(sim, n)

    if args.base_port is not None:
        for n in sim.robots:
            servers.append(await loop.create_server(protocol_for(n), args.host, args.base_port + n - 1))
    else:
        servers.append(await loop.create_server(lambda: HttpProtocol(sim, None), args.host, args.port))
    ports = [s.sockets[0].getsockname()[1] for s in servers]
    where = f"ports {ports[0]}-{ports[-1]}" if len(ports) > 1 else f"port {ports[0]}"
    print(f"rest_robot: {len(sim.robots)} robots on {args.host} {where}{' (basic auth)' if auth else ''}", flush=True)
    if ready is not None:
        ready(ports)
    pusher = None
    if args.push:
        pusher = asyncio.create_task(push_loop(sim, args.push, args.push_period, args.push_token))
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    if pusher is not None:
        pusher.cancel()
    for s in servers:
        s.close()


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8081, help="port serving /robots/<n>/api/v2.0.0/...")
    p.add_argument("--robots", type=int, default=1, help="how many robots (default 1)")
    p.add_argument("--base-port", type=int, default=None, help="one port per robot: robot n on base-port+n-1")
    p.add_argument("--username", default=None, help="basic-auth user (or MIR_USERNAME; default admin)")
    p.add_argument("--password", default=None, help="basic-auth password (or MIR_PASSWORD; none = no auth)")
    p.add_argument("--speed", type=float, default=1.0, help="driving speed, m/s")
    p.add_argument("--drain", type=float, default=0.05, help="battery drain while driving, percent per second")
    p.add_argument("--fail", choices=sorted(FAULTS), default=None, help="start every robot in this fault mode")
    p.add_argument("--slow", type=float, default=10.0, help="seconds a 'slow' robot takes to answer")
    p.add_argument(
        "--push",
        default=None,
        metavar="URL",
        help="also POST each robot's status to URL ({n} is the robot number), e.g. http://127.0.0.1:8090/push/mir-{n}",
    )
    p.add_argument("--push-period", type=float, default=0.5, help="seconds between pushes")
    p.add_argument("--map-robots", type=int, default=0, help="the first K robots explore and serve maps")
    p.add_argument("--map-seed", type=int, default=7, help="which building they explore")
    p.add_argument(
        "--map-bands",
        type=int,
        default=None,
        help="the building is split into this many overlapping strips (default: --map-robots)",
    )
    p.add_argument("--map-band-start", type=int, default=0, help="robot 1 explores this strip, robot 2 the next...")
    p.add_argument("--explore-speed", type=float, default=None, help="exploring speed, m/s (default --speed)")
    p.add_argument("--push-token", default=os.environ.get("PUSH_TOKEN"), help="bearer token for pushes (or PUSH_TOKEN)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.robots < 1:
        print("--robots must be at least 1", file=sys.stderr)
        return 2
    asyncio.run(serve(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
