"""ROS 2 Nav2 robots without ROS: what rmw_zenoh or zenoh-bridge-ros2dds put on Zenoh, on zenoh + rosbags.

Written from rmw_zenoh's design document (key expressions, attachments,
liveliness tokens; its liveliness_utils.cpp and attachment_helpers.cpp) and
zenoh-bridge-ros2dds' key layout, so the connector can be tested without a
ROS install. Each robot, under its namespace (``/robot1``...):

* publishes ``odom`` (nav_msgs/Odometry) at ``--rate`` Hz, ``amcl_pose``
  (geometry_msgs/PoseWithCovarianceStamped, transient local) at 1 Hz,
  ``battery_state`` (sensor_msgs/BatteryState) and ``diagnostics``
  (diagnostic_msgs/DiagnosticArray) at 1 Hz, and ``map`` (nav_msgs/OccupancyGrid,
  transient local: a cache late subscribers query) once, with
  ``map_updates`` patches on demand;
* serves the ``navigate_to_pose`` action (nav2_msgs/action/NavigateToPose):
  ``send_goal`` accepts a goal in frame ``map`` (rejects others), drives
  there at ``--speed`` m/s with feedback at 5 Hz, answers ``get_result`` when
  it arrives (SUCCEEDED), is canceled (CANCELED) by ``cancel_goal``, aborts
  (ABORTED, error 9999) a goal farther than 100 m; and
  ``navigate_through_poses`` alike, pose after pose;
* follows ``cmd_vel`` (geometry_msgs/Twist) when no goal runs.

rmw_zenoh (``--transport rmw_zenoh``): keys ``<domain>/<name>/<type>/<hash>``,
a 33-byte attachment on every put, query and reply (int64 LE sequence number,
int64 LE ns timestamp, GID length 16, GID), and one liveliness token per
node and per endpoint (``@ros2_lv/...``). Bridge (``--transport bridge``):
plain keys ``[<prefix>/]<name>``, no attachment, no tokens.

Run: ``python examples/robots/ros2_robot.py --listen tcp/127.0.0.1:7447 --count 3``
(hosts a Zenoh router; or ``--connect`` to one). Stops on SIGTERM; killed, its
tokens vanish with its session.
"""

from __future__ import annotations

import argparse
import math
import secrets
import signal
import struct
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from fleetmesh.connectors.ros2.types import TypeRegistry

TICK = 0.05
NAV = "nav2_msgs/action/NavigateToPose"
THROUGH = "nav2_msgs/action/NavigateThroughPoses"
ACTIONS = {"navigate_to_pose": NAV, "navigate_through_poses": THROUGH}
QOS_DEFAULT = "::,10:,:,:,,"
QOS_TRANSIENT = ":1:,1:,:,:,,"
"""rmw_zenoh's compact QoS (empty fields are the defaults): transient local (1), depth 1."""

TRIGGER = "bool success\nstring message\n"
"""std_srvs/srv/Trigger's response (its request is empty)."""
INTERFACES = {"std_srvs/srv/Trigger": "---\n" + TRIGGER}

# action_msgs/msg/GoalStatus
ACCEPTED, EXECUTING, CANCELING, SUCCEEDED, CANCELED, ABORTED = 1, 2, 3, 4, 5, 6


def attachment(seq: int, gid: bytes, ts: int | None = None) -> bytes:
    """rmw_zenoh's attachment, as its design document words it."""
    return struct.pack("<qqB", seq, time.time_ns() if ts is None else ts, len(gid)) + gid


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, timestamp, GID) of an rmw_zenoh attachment."""
    seq, ts, n = struct.unpack_from("<qqB", data)
    return seq, ts, data[17 : 17 + n]


def stamp() -> dict[str, int]:
    sec, nsec = divmod(time.time_ns(), 1_000_000_000)
    return {"sec": sec, "nanosec": nsec}


def zenoh_conf(listen: list[str], connect: list[str], mode: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", f'"{mode}"')
    conf.insert_json5("listen/endpoints", str(listen).replace("'", '"'))
    conf.insert_json5("connect/endpoints", str(connect).replace("'", '"'))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("timestamping/enabled", "true")  # as rmw_zenoh's session config: advanced publishers need it
    return conf


@dataclass
class Goal:
    goal_id: bytes
    waypoints: list[tuple[float, float, float]]
    action: str = "navigate_to_pose"
    status: int = EXECUTING
    started: float = 0.0
    result_queries: list[Any] | None = None


class Robot:
    """One simulated Nav2 robot with its own Zenoh session."""

    def __init__(
        self,
        namespace: str,
        *,
        connect: list[str],
        transport: str = "rmw_zenoh",
        domain: int = 0,
        rate: float = 20.0,
        speed: float = 1.0,
        distro: str = "jazzy",
        bridge_prefix: str = "",
        x: float = 0.0,
        y: float = 0.0,
        map_size: int = 40,
        types: TypeRegistry | None = None,
    ):
        self.ns = "/" + namespace.strip("/")
        self.transport = transport
        self.domain = domain
        self.rate = rate
        self.speed = speed
        self.prefix = bridge_prefix.strip("/")
        self.types = types or TypeRegistry(distro, INTERFACES)  # type: ignore[arg-type]
        self.session = zenoh.open(zenoh_conf([], connect, "client"))
        self.zid = str(self.session.info.zid())
        self.lock = threading.Lock()
        self.x, self.y, self.theta = x, y, 0.0
        self.v, self.w = 0.0, 0.0
        self.cmd_until = 0.0
        self.battery = 0.8
        self.goal: Goal | None = None
        self.goals: dict[bytes, Goal] = {}
        self.map_size = map_size
        self.seq = 0
        self.tokens: list[Any] = []
        self.entities: list[Any] = []
        self.publishers: dict[str, tuple[Any, bytes]] = {}
        self.received_cmd_vel: list[tuple[float, float]] = []
        self.goals_received: list[dict[str, Any]] = []
        self.running = True
        self._eid = 10
        self._nodes: dict[str, str] = {}
        self._declare()
        self.thread = threading.Thread(target=self._loop, name=f"robot{self.ns}", daemon=True)
        self.thread.start()

    # ------------------------------------------------------------------ naming

    def fqn(self, name: str) -> str:
        return f"{self.ns}/{name}" if self.ns != "/" else f"/{name}"

    @staticmethod
    def dds(typename: str) -> str:
        pkg, kind, name = typename.split("/")
        return f"{pkg}::{kind}::dds_::{name}_"

    def key(self, name: str, typename: str) -> str:
        fqn = self.fqn(name).strip("/")
        if self.transport == "bridge":
            return f"{self.prefix}/{fqn}" if self.prefix else fqn
        return f"{self.domain}/{fqn}/{self.dds(typename)}/{self.types.type_hash(typename)}"

    def _token(
        self, node: str, kind: str, name: str | None = None, typename: str | None = None, qos: str = QOS_DEFAULT
    ) -> None:
        """A liveliness token as rmw_zenoh declares it (rmw_zenoh transport only)."""
        if self.transport != "rmw_zenoh":
            return
        nid = self._nodes.setdefault(node, str(len(self._nodes)))
        ns = self.ns.replace("/", "%")
        if kind == "NN":
            key = f"@ros2_lv/{self.domain}/{self.zid}/{nid}/{nid}/NN/%/{ns}/{node}"
        else:
            assert name is not None and typename is not None
            self._eid += 1
            key = (
                f"@ros2_lv/{self.domain}/{self.zid}/{nid}/{self._eid}/{kind}/%/{ns}/{node}/"
                f"{self.fqn(name).replace('/', '%')}/{self.dds(typename)}/{self.types.type_hash(typename)}/{qos}"
            )
        self.tokens.append(self.session.liveliness().declare_token(key))

    # ------------------------------------------------------------------ declarations

    def _declare(self) -> None:
        for node in ("robot_base", "amcl", "map_server", "bt_navigator", "controller_server"):
            self._token(node, "NN")
        self._publisher("robot_base", "odom", "nav_msgs/msg/Odometry")
        self._publisher("robot_base", "battery_state", "sensor_msgs/msg/BatteryState")
        self._publisher("robot_base", "diagnostics", "diagnostic_msgs/msg/DiagnosticArray")
        self._publisher("amcl", "amcl_pose", "geometry_msgs/msg/PoseWithCovarianceStamped", cache=1)
        self._publisher("map_server", "map", "nav_msgs/msg/OccupancyGrid", cache=1)
        self._publisher("map_server", "map_updates", "map_msgs/msg/OccupancyGridUpdate")
        for action, typename in ACTIONS.items():
            self._publisher("bt_navigator", f"{action}/_action/feedback", f"{typename}_FeedbackMessage")
            self._publisher("bt_navigator", f"{action}/_action/status", "action_msgs/msg/GoalStatusArray")
        self._subscriber("controller_server", "cmd_vel", "geometry_msgs/msg/Twist", self._on_cmd_vel)
        for action, typename in ACTIONS.items():
            self._service(
                "bt_navigator",
                f"{action}/_action/send_goal",
                f"{typename}_SendGoal",
                lambda req, respond, a=action: self._send_goal(req, respond, a),
            )
            self._service("bt_navigator", f"{action}/_action/get_result", f"{typename}_GetResult", self._get_result)
            self._service(
                "bt_navigator", f"{action}/_action/cancel_goal", "action_msgs/srv/CancelGoal", self._cancel_goal
            )
        self._service("robot_base", "dock", "std_srvs/srv/Trigger", self._dock)
        self.publish_map()

    def _publisher(self, node: str, name: str, typename: str, cache: int = 0) -> None:
        key = self.key(name, typename)
        pub: Any
        if cache:  # transient local: rmw_zenoh (and the bridge) use an advanced publisher with a cache
            pub = zenoh.ext.declare_advanced_publisher(
                self.session, key, cache=zenoh.ext.CacheConfig(cache), publisher_detection=True
            )
        else:
            pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        self.publishers[name] = (pub, secrets.token_bytes(16))
        self._token(node, "MP", name, typename, QOS_TRANSIENT if cache else QOS_DEFAULT)

    def publish(self, name: str, typename: str, value: dict[str, Any]) -> None:
        pub, gid = self.publishers[name]
        payload = self.types.encode(value, typename)
        if self.transport == "rmw_zenoh":
            with self.lock:
                self.seq += 1
                seq = self.seq
            pub.put(payload, attachment=attachment(seq, gid))
        else:
            pub.put(payload)

    def _subscriber(self, node: str, name: str, typename: str, handler: Any) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            if self.transport == "rmw_zenoh" and sample.attachment is None:
                return  # rmw_zenoh drops a sample without its attachment
            handler(self.types.decode(sample.payload.to_bytes(), typename))

        self.entities.append(self.session.declare_subscriber(self.key(name, typename), on_sample))
        self._token(node, "MS", name, typename)

    def _service(self, node: str, name: str, typename: str, handler: Any) -> None:
        key = self.key(name, typename)

        def on_query(query: zenoh.Query) -> None:
            if str(query.key_expr) != key:  # a wildcard query: not for this exact service
                query.drop()
                return
            request_att = query.attachment.to_bytes() if query.attachment is not None else None
            if self.transport == "rmw_zenoh" and request_att is None:
                query.drop()  # rmw_zenoh needs the client's sequence number and GID
                return
            try:
                request = self.types.decode(query.payload.to_bytes() if query.payload else b"", f"{typename}_Request")
            except ValueError as exc:
                query.reply_err(str(exc))
                query.drop()
                return
            held = handler(request, lambda response: self._reply(query, key, typename, response, request_att))
            if not held:
                query.drop()

        self.entities.append(self.session.declare_queryable(key, on_query, complete=True))
        self._token(node, "SS", name, typename)

    def _reply(
        self, query: zenoh.Query, key: str, typename: str, response: dict[str, Any], request_att: bytes | None
    ) -> None:
        payload = self.types.encode(response, f"{typename}_Response")
        if request_att is not None:
            seq, _, gid = parse_attachment(request_att)
            query.reply(key, payload, attachment=attachment(seq, gid))
        else:
            query.reply(key, payload)

    # ------------------------------------------------------------------ Nav2

    def _send_goal(self, request: dict[str, Any], respond: Any, action: str = "navigate_to_pose") -> bool:
        goal_id = bytes(request["goal_id"]["uuid"])
        poses = request["goal"]["poses"] if action == "navigate_through_poses" else [request["goal"]["pose"]]
        self.goals_received.append(request["goal"])
        accepted = bool(poses) and all(p["header"]["frame_id"] == "map" for p in poses)
        if accepted:
            waypoints = [
                (p["pose"]["position"]["x"], p["pose"]["position"]["y"], p["pose"]["orientation"]["yaw"]) for p in poses
            ]
            goal = Goal(goal_id, waypoints, action, started=time.monotonic(), result_queries=[])
            with self.lock:
                if self.goal is not None and self.goal.status in (EXECUTING, CANCELING):
                    self._end(self.goal, ABORTED)  # Nav2 preempts the running goal
                self.goal = goal
                self.goals[goal_id] = goal
        respond({"accepted": accepted, "stamp": stamp()})
        return False

    def _get_result(self, request: dict[str, Any], respond: Any) -> bool:
        goal_id = bytes(request["goal_id"]["uuid"])
        with self.lock:
            goal = self.goals.get(goal_id)
            if goal is None:
                respond({"status": 0})
                return False
            if goal.status in (SUCCEEDED, CANCELED, ABORTED):
                respond(self._result(goal))
                return False
            assert goal.result_queries is not None
            goal.result_queries.append(respond)
            return True  # answered when the goal ends

    def _result(self, goal: Goal) -> dict[str, Any]:
        result: dict[str, Any] = {}
        if self.types.distro == "jazzy" and goal.status == ABORTED:
            result = {"error_code": 9999, "error_msg": "goal too far"}
        return {"status": goal.status, "result": result}

    def _end(self, goal: Goal, status: int) -> None:
        goal.status = status
        for respond in goal.result_queries or []:
            respond(self._result(goal))
        goal.result_queries = []
        if self.goal is goal:
            self.goal = None
            self.v = self.w = 0.0

    def _cancel_goal(self, request: dict[str, Any], respond: Any) -> bool:
        goal_id = bytes(request["goal_info"]["goal_id"]["uuid"])
        canceling = []
        with self.lock:
            for g in list(self.goals.values()):
                if (goal_id == bytes(16) or g.goal_id == goal_id) and g.status in (EXECUTING, ACCEPTED):
                    canceling.append({"goal_id": {"uuid": list(g.goal_id)}, "stamp": stamp()})
                    self._end(g, CANCELED)
        code = 0 if canceling or goal_id == bytes(16) else 2  # ERROR_UNKNOWN_GOAL_ID
        respond({"return_code": code, "goals_canceling": canceling})
        return False

    def _dock(self, request: dict[str, Any], respond: Any) -> bool:
        """std_srvs/srv/Trigger: docks unless a goal runs."""
        with self.lock:
            busy = self.goal is not None
        respond({"success": not busy, "message": "busy navigating" if busy else "docking"})
        return False

    def _on_cmd_vel(self, twist: dict[str, Any]) -> None:
        with self.lock:
            self.received_cmd_vel.append((twist["linear"]["x"], twist["angular"]["z"]))
            if self.goal is None:
                self.v, self.w = twist["linear"]["x"], twist["angular"]["z"]
                self.cmd_until = time.monotonic() + 0.5

    # ------------------------------------------------------------------ simulation

    def _step(self, dt: float) -> dict[str, Any] | None:
        """Advance the kinematics; returns feedback for the running goal, if any."""
        with self.lock:
            goal = self.goal
            feedback: dict[str, Any] | None = None
            if goal is not None:
                gx, gy, gtheta = goal.waypoints[0]
                dx, dy = gx - self.x, gy - self.y
                dist = math.hypot(dx, dy)
                if dist > 100.0:
                    self._end(goal, ABORTED)
                elif dist <= self.speed * dt:
                    self.x, self.y, self.theta = gx, gy, gtheta
                    goal.waypoints.pop(0)
                    if not goal.waypoints:
                        self._end(goal, SUCCEEDED)
                else:
                    self.theta = math.atan2(dy, dx)
                    self.v, self.w = self.speed, 0.0
                    self.x += self.speed * dt * math.cos(self.theta)
                    self.y += self.speed * dt * math.sin(self.theta)
                    elapsed = time.monotonic() - goal.started
                    fb: dict[str, Any] = {
                        "current_pose": {"header": {"frame_id": "map", "stamp": stamp()}, "pose": self._pose()},
                        "navigation_time": {"sec": int(elapsed), "nanosec": int((elapsed % 1) * 1e9)},
                        "estimated_time_remaining": {"sec": int(dist / self.speed)},
                        "number_of_recoveries": 0,
                        "distance_remaining": dist,
                    }
                    if goal.action == "navigate_through_poses":
                        fb["number_of_poses_remaining"] = len(goal.waypoints)
                    feedback = {"goal_id": {"uuid": list(goal.goal_id)}, "feedback": fb}
                    feedback["action"] = goal.action
            else:
                if time.monotonic() > self.cmd_until:
                    self.v = self.w = 0.0
                self.theta += self.w * dt
                self.x += self.v * dt * math.cos(self.theta)
                self.y += self.v * dt * math.sin(self.theta)
            self.battery = max(0.05, self.battery - 0.00001)
            return feedback

    def _pose(self) -> dict[str, Any]:
        return {"position": {"x": self.x, "y": self.y}, "orientation": {"yaw": self.theta}}

    def odometry(self) -> dict[str, Any]:
        return {
            "header": {"frame_id": "odom", "stamp": stamp()},
            "child_frame_id": "base_link",
            "pose": {"pose": self._pose()},
            "twist": {"twist": {"linear": {"x": self.v}, "angular": {"z": self.w}}},
        }

    def _loop(self) -> None:
        next_odom = next_slow = next_feedback = time.monotonic()
        while self.running:
            now = time.monotonic()
            feedback = self._step(TICK)
            try:
                if now >= next_odom:
                    self.publish("odom", "nav_msgs/msg/Odometry", self.odometry())
                    next_odom += 1.0 / self.rate
                if now >= next_slow:
                    self.publish_slow()
                    next_slow += 1.0
                if feedback is not None and now >= next_feedback:
                    action = feedback.pop("action")
                    self.publish(f"{action}/_action/feedback", f"{ACTIONS[action]}_FeedbackMessage", feedback)
                    next_feedback = now + 0.2
            except zenoh.ZError:
                return  # the session closed under us
            time.sleep(TICK)

    def publish_slow(self) -> None:
        """amcl_pose, battery_state and diagnostics (1 Hz)."""
        self.publish(
            "amcl_pose",
            "geometry_msgs/msg/PoseWithCovarianceStamped",
            {"header": {"frame_id": "map", "stamp": stamp()}, "pose": {"pose": self._pose()}},
        )
        self.publish(
            "battery_state",
            "sensor_msgs/msg/BatteryState",
            {
                "header": {"stamp": stamp()},
                "voltage": 24.1,
                "percentage": self.battery,
                "power_supply_status": 2,
                "present": True,
            },
        )
        level = 0 if self.battery > 0.2 else 1
        self.publish(
            "diagnostics",
            "diagnostic_msgs/msg/DiagnosticArray",
            {
                "header": {"stamp": stamp()},
                "status": [
                    {"level": level, "name": "battery", "message": "ok" if level == 0 else "low", "hardware_id": "bms"}
                ],
            },
        )

    def map_info(self) -> dict[str, Any]:
        return {
            "resolution": 0.05,
            "width": self.map_size,
            "height": self.map_size // 2,
            "origin": {"position": {"x": -1.0, "y": -0.5}, "orientation": {"w": 1.0}},
        }

    def map_cells(self) -> np.ndarray:
        cells = np.zeros((self.map_size // 2, self.map_size), dtype=np.int8)
        cells[0, :] = 100
        cells[:, 0] = -1
        return cells

    def publish_map(self) -> None:
        """The whole map (cached for late subscribers)."""
        self.publish(
            "map",
            "nav_msgs/msg/OccupancyGrid",
            {
                "header": {"frame_id": "map", "stamp": stamp()},
                "info": self.map_info(),
                "data": self.map_cells().ravel(),
            },
        )

    def publish_map_update(self, x: int, y: int, width: int, height: int, value: int) -> None:
        """A map_updates patch: a rectangle of cells set to ``value``."""
        self.publish(
            "map_updates",
            "map_msgs/msg/OccupancyGridUpdate",
            {
                "header": {"frame_id": "map", "stamp": stamp()},
                "x": x,
                "y": y,
                "width": width,
                "height": height,
                "data": np.full(width * height, value, dtype=np.int8),
            },
        )

    def close(self) -> None:
        """Stop cleanly: tokens withdrawn, session closed."""
        self.running = False
        self.thread.join(timeout=2)
        for t in self.tokens:
            t.undeclare()
        self.session.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--listen", action="append", default=[], help="host a Zenoh router listening here")
    ap.add_argument("--connect", action="append", default=[], help="a Zenoh router to join")
    ap.add_argument("--transport", choices=["rmw_zenoh", "bridge"], default="rmw_zenoh")
    ap.add_argument("--count", type=int, default=1, help="robots /robot1 ... /robotN")
    ap.add_argument("--namespace", action="append", default=[], help="explicit namespaces instead of --count")
    ap.add_argument("--domain", type=int, default=0)
    ap.add_argument("--distro", choices=["humble", "jazzy"], default="jazzy")
    ap.add_argument("--rate", type=float, default=20.0, help="odometry Hz")
    ap.add_argument("--speed", type=float, default=1.0, help="m/s towards a goal")
    ap.add_argument("--bridge-prefix", default="")
    args = ap.parse_args(argv)
    router = zenoh.open(zenoh_conf(args.listen, [], "router")) if args.listen else None
    connect = args.connect or args.listen
    types = TypeRegistry(args.distro, INTERFACES)
    names = args.namespace or [f"robot{i + 1}" for i in range(args.count)]
    robots = [
        Robot(
            ns,
            connect=connect,
            transport=args.transport,
            domain=args.domain,
            rate=args.rate,
            speed=args.speed,
            distro=args.distro,
            bridge_prefix=args.bridge_prefix,
            x=float(i),
            types=types,
        )
        for i, ns in enumerate(names)
    ]
    print(f"ready {len(robots)}", flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    stop.wait()
    for r in robots:
        r.close()
    if router is not None:
        router.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
