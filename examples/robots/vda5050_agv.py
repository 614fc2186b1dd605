"""Simulated VDA 5050 v2 AGVs on an MQTT broker: they follow orders and instant actions.

Each AGV is its own MQTT connection (its own last will) and talks on
``<interface>/v2/<manufacturer>/<serial>/...``:

* ``connection``: ONLINE (retained, QoS 1) once connected, OFFLINE on a clean
  exit; the broker publishes the last will CONNECTIONBROKEN if the process dies.
* ``order``: drives node to node (at ``--speed`` m/s) to each ``nodePosition``,
  or to a known station when a node has no position (``--stations``); unknown
  nodes give a ``noRouteError`` that references the order. Unreleased nodes
  (the horizon) wait for an order update that releases them.
* ``instantActions``: startPause, stopPause, cancelOrder (FAILED with
  ``noOrderToCancel`` when there is none), startCharging (FAILED while
  driving), stopCharging, stateRequest, factsheetRequest (a retained
  ``factsheet`` listing these actions), initPosition; any other actionType
  FAILS as unsupported.
* ``state`` at ``--rate`` Hz and on every change: agvPosition, velocity,
  batteryState, driving, paused, operatingMode, orderId, nodeStates,
  actionStates, errors, safetyState.

* ``map`` (``--map-robots K``: the first K AGVs explore one building with a ray-cast lidar, see
  explorer.py): the map so far, in the AGV's own frame, retained, every ``--map-period`` s while it
  grows: mapId, mapVersion, map (base64 PNG, map_saver's grey levels; or, with ``--map-format cells``,
  cells: a ROS-order array with width and height), resolution, origin {x, y, theta}. An exploring
  AGV drives its route whenever it has no order; its agvPosition.mapId is that map's id.

Run: ``python examples/robots/vda5050_agv.py --broker mqtt://127.0.0.1:1883 --count 3``.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time
from datetime import UTC, datetime
from typing import Any
from urllib.parse import urlsplit

import paho.mqtt.client as mqtt
from paho.mqtt.enums import CallbackAPIVersion

TICK = 0.05
"""Kinematics step, seconds."""

STATIONS = {"dock": (0.0, 0.0), "A": (4.0, 0.0), "B": (4.0, 3.0), "C": (0.0, 3.0)}


def now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


class AGV:
    """One simulated AGV with its own MQTT connection."""

    def __init__(self, args: argparse.Namespace, serial: str, index: int):
        self.serial = serial
        self.args = args
        self.base = f"{args.interface}/v2/{args.manufacturer}/{serial}"
        self.lock = threading.Lock()
        self.inbox: list[tuple[str, bytes]] = []
        self.headers: dict[str, int] = {}
        self.x, self.y, self.theta = 0.5 * index, 0.0, 0.0
        self.speed = 0.0
        self.battery = 90.0 - 5.0 * (index % 5)
        self.charging = False
        self.paused = False
        self.order_id = ""
        self.order_update_id = 0
        self.last_node_id = ""
        self.last_node_seq = 0
        self.nodes: list[dict[str, Any]] = []
        self.actions: list[dict[str, Any]] = []
        self.pending: list[dict[str, Any]] = []
        self.errors: list[tuple[float, dict[str, Any]]] = []
        self.changed = True
        self.explorer: Any = None
        self.map_sent = -1
        if index < args.map_robots:
            # explorer.py is beside this script; it needs numpy, OpenCV and mapmerge, so only when mapping
            from explorer import Explorer

            self.explorer = Explorer(
                args.map_seed, args.map_band_start + index, args.map_bands or args.map_robots, name=f"{serial} map"
            )
            self.x = self.y = 0.0
        self.connected = threading.Event()
        url = urlsplit(args.broker)
        self.client = mqtt.Client(CallbackAPIVersion.VERSION2, client_id=f"agv-{args.manufacturer}-{serial}")
        self.client.will_set(f"{self.base}/connection", self.connection("CONNECTIONBROKEN"), qos=1, retain=True)
        self.client.on_connect = self.on_connect
        self.client.on_message = self.on_message
        self.client.reconnect_delay_set(0.2, 2.0)  # type: ignore[arg-type]  # floats work
        self.client.connect_async(url.hostname or "127.0.0.1", url.port or 1883, keepalive=10)
        self.client.loop_start()

    # ------------------------------------------------------------------ MQTT

    def header(self, topic: str) -> dict[str, Any]:
        self.headers[topic] = self.headers.get(topic, -1) + 1
        return {
            "headerId": self.headers[topic],
            "timestamp": now_iso(),
            "version": "2.0.0",
            "manufacturer": self.args.manufacturer,
            "serialNumber": self.serial,
        }

    def connection(self, state: str) -> str:
        return json.dumps({**self.header("connection"), "connectionState": state})

    def on_connect(self, client: mqtt.Client, userdata: Any, flags: Any, reason: Any, props: Any) -> None:
        if reason.is_failure:
            return
        client.subscribe([(f"{self.base}/order", 1), (f"{self.base}/instantActions", 1)])
        client.publish(f"{self.base}/connection", self.connection("ONLINE"), qos=1, retain=True)
        self.changed = True
        self.connected.set()

    def on_message(self, client: mqtt.Client, userdata: Any, msg: mqtt.MQTTMessage) -> None:
        with self.lock:
            self.inbox.append((msg.topic.rsplit("/", 1)[-1], bytes(msg.payload)))

    def shutdown(self) -> None:
        info = self.client.publish(f"{self.base}/connection", self.connection("OFFLINE"), qos=1, retain=True)
        info.wait_for_publish(2.0)
        self.client.disconnect()
        self.client.loop_stop()

    # ------------------------------------------------------------------ protocol

    def error(self, kind: str, description: str, refs: dict[str, str], level: str = "WARNING") -> None:
        self.errors.append(
            (
                time.monotonic() + 5.0,
                {
                    "errorType": kind,
                    "errorLevel": level,
                    "errorDescription": description,
                    "errorReferences": [{"referenceKey": k, "referenceValue": v} for k, v in refs.items()],
                },
            )
        )

    def handle(self, topic: str, payload: bytes) -> None:
        try:
            doc = json.loads(payload)
            if not isinstance(doc, dict):
                raise ValueError("not an object")
        except ValueError as exc:
            self.error("validationError", f"{topic}: {exc}", {"topic": topic})
            return
        if topic == "instantActions":
            for action in doc.get("actions") or doc.get("instantActions") or []:
                if isinstance(action, dict) and action.get("actionId"):
                    self.actions.append(
                        {
                            "actionId": action["actionId"],
                            "actionType": action.get("actionType", ""),
                            "actionStatus": "WAITING",
                            "resultDescription": "",
                        }
                    )
                    self.pending.append(action)
            del self.actions[:-20]
        elif topic == "order":
            self.take_order(doc)

    def take_order(self, doc: dict[str, Any]) -> None:
        order_id = str(doc.get("orderId") or "")
        nodes = doc.get("nodes")
        if not order_id or not isinstance(nodes, list) or not nodes:
            self.error("validationError", "order without orderId or nodes", {"orderId": order_id})
            return
        if order_id == self.order_id and int(doc.get("orderUpdateId", 0)) <= self.order_update_id:
            return  # a duplicate
        resolved = []
        for node in nodes:
            pos = node.get("nodePosition")
            if isinstance(pos, dict) and "x" in pos and "y" in pos:
                target = (float(pos["x"]), float(pos["y"]), pos.get("theta"))
            elif node.get("nodeId") in STATIONS:
                target = (*STATIONS[node["nodeId"]], None)
            else:
                self.error(
                    "noRouteError",
                    f"no route to node {node.get('nodeId')!r}",
                    {"orderId": order_id, "nodeId": str(node.get("nodeId"))},
                )
                return
            resolved.append(
                {
                    "nodeId": node.get("nodeId"),
                    "sequenceId": node.get("sequenceId", 0),
                    "released": node.get("released", True),
                    "target": target,
                }
            )
        self.order_id, self.order_update_id = order_id, int(doc.get("orderUpdateId", 0))
        self.nodes = resolved
        self.charging = False

    def run_action(self, action: dict[str, Any]) -> tuple[str, str]:
        kind = action.get("actionType")
        if kind == "startPause":
            self.paused = True
        elif kind == "stopPause":
            self.paused = False
        elif kind == "cancelOrder":
            if not self.nodes:
                self.error("noOrderToCancel", "there is no order to cancel", {"actionId": action["actionId"]})
                return "FAILED", "no order to cancel"
            self.nodes = []
        elif kind == "startCharging":
            if self.nodes and self.nodes[0]["released"] and not self.paused:  # the horizon waits for an update
                return "FAILED", "cannot charge while driving an order"
            self.charging = True
        elif kind == "stopCharging":
            self.charging = False
        elif kind == "stateRequest":
            self.changed = True
        elif kind == "factsheetRequest":
            self.publish_factsheet()
        elif kind == "initPosition":
            params = {p.get("key"): p.get("value") for p in action.get("actionParameters") or []}
            try:
                self.x, self.y, self.theta = float(params["x"]), float(params["y"]), float(params.get("theta", 0.0))
            except (KeyError, TypeError, ValueError):
                return "FAILED", "initPosition needs numeric x and y"
            self.last_node_id = str(params.get("lastNodeId") or "")
        else:
            return "FAILED", f"unsupported actionType {kind!r}"
        return "FINISHED", ""

    # ------------------------------------------------------------------ simulation

    def step(self, dt: float) -> None:
        with self.lock:
            inbox, self.inbox = self.inbox, []
        for topic, payload in inbox:
            self.handle(topic, payload)
            self.changed = True
        for action in self.pending:
            status, result = self.run_action(action)
            for state in self.actions:
                if state["actionId"] == action["actionId"]:
                    state.update(actionStatus=status, resultDescription=result)
            self.changed = True
        self.pending = []
        now = time.monotonic()
        if any(t < now for t, _ in self.errors):
            self.errors = [(t, e) for t, e in self.errors if t >= now]
            self.changed = True
        self.speed = 0.0
        if self.nodes and self.nodes[0]["released"] and not self.paused:  # the horizon waits for an update
            tx, ty, ttheta = self.nodes[0]["target"]
            dx, dy = tx - self.x, ty - self.y
            dist = math.hypot(dx, dy)
            step = self.args.speed * dt
            if dist <= max(step, 0.01):
                self.x, self.y = tx, ty
                if ttheta is not None:
                    self.theta = float(ttheta)
                node = self.nodes.pop(0)
                self.last_node_id, self.last_node_seq = node["nodeId"], node["sequenceId"]
                self.changed = True
            else:
                self.theta = math.atan2(dy, dx)
                self.x += dx / dist * step
                self.y += dy / dist * step
                self.speed = self.args.speed
        elif not self.nodes and not self.paused and self.explorer is not None and not self.explorer.done:
            self.x, self.y, heading = self.explorer.follow(
                self.x, self.y, (self.args.explore_speed or self.args.speed) * dt
            )
            if heading is not None:
                self.theta = math.radians(heading)
            self.speed = self.args.explore_speed or self.args.speed
        if self.charging:
            self.battery = min(100.0, self.battery + 2.0 * dt)
        else:
            self.battery = max(1.0, self.battery - (0.05 if self.speed else 0.005) * dt)

    def state(self) -> dict[str, Any]:
        return {
            **self.header("state"),
            "orderId": self.order_id,
            "orderUpdateId": self.order_update_id,
            "zoneSetId": "",
            "lastNodeId": self.last_node_id,
            "lastNodeSequenceId": self.last_node_seq,
            "driving": self.speed > 0,
            "paused": self.paused,
            "newBaseRequest": False,
            "distanceSinceLastNode": 0.0,
            "operatingMode": "AUTOMATIC",
            "nodeStates": [
                {"nodeId": n["nodeId"], "sequenceId": n["sequenceId"], "released": n["released"]} for n in self.nodes
            ],
            "edgeStates": [],
            "agvPosition": {
                "x": round(self.x, 4),
                "y": round(self.y, 4),
                "theta": round(self.theta, 4),
                "mapId": self.explorer.guid if self.explorer else self.args.map,
                "positionInitialized": True,
            },
            "velocity": {"vx": self.speed, "vy": 0.0, "omega": 0.0},
            "loads": [],
            "actionStates": list(self.actions),
            "batteryState": {
                "batteryCharge": round(self.battery, 2),
                "batteryVoltage": 48.0,
                "charging": self.charging,
            },
            "errors": [e for _, e in self.errors],
            "information": [],
            "safetyState": {"eStop": "NONE", "fieldViolation": False},
        }

    def publish_factsheet(self) -> None:
        """A short factsheet: the actions this simulator takes, the limits it keeps."""
        actions = [
            {"actionType": t, "actionScopes": ["INSTANT"]}
            for t in (
                "startPause",
                "stopPause",
                "cancelOrder",
                "startCharging",
                "stopCharging",
                "stateRequest",
                "factsheetRequest",
                "initPosition",
            )
        ]
        doc = {
            **self.header("factsheet"),
            "typeSpecification": {
                "seriesName": "fleetmesh-sim-agv",
                "agvKinematic": "DIFF",
                "agvClass": "CARRIER",
                "maxLoadMass": 0.0,
                "localizationTypes": ["NATURAL"],
                "navigationTypes": ["AUTONOMOUS"],
            },
            "physicalParameters": {
                "speedMin": 0.0,
                "speedMax": self.args.speed,
                "accelerationMax": 1.0,
                "decelerationMax": 1.0,
                "heightMin": 0.3,
                "heightMax": 0.3,
                "width": 0.6,
                "length": 0.9,
            },
            "protocolLimits": {"maxStringLens": {}, "maxArrayLens": {}, "timing": {}},
            "protocolFeatures": {"optionalParameters": [], "agvActions": actions},
            "agvGeometry": {},
            "loadSpecification": {},
        }
        self.client.publish(f"{self.base}/factsheet", json.dumps(doc), qos=1, retain=True)

    def publish_map(self) -> None:
        """The map so far, retained, when it changed since the last one sent."""
        e = self.explorer
        if e is None or e.version == self.map_sent:
            return
        if self.args.map_format == "cells":
            doc = {**self.header("map"), **e.cells_document()}
        else:
            mir = e.mir_document()
            doc = {
                **self.header("map"),
                "mapId": e.guid,
                "mapVersion": str(e.version),
                "map": mir["map"],
                "resolution": mir["resolution"],
                "origin": {"x": mir["origin_x"], "y": mir["origin_y"], "theta": 0.0},
            }
        self.client.publish(f"{self.base}/map", json.dumps(doc), qos=1, retain=True)
        self.map_sent = e.version

    def publish_state(self) -> None:
        self.client.publish(f"{self.base}/state", json.dumps(self.state()), qos=0)
        self.changed = False


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--broker", default="mqtt://127.0.0.1:1883", help="broker URL")
    parser.add_argument("--count", type=int, default=1, help="AGVs in this process")
    parser.add_argument("--serial-prefix", default="agv-", help="serial numbers are <prefix><n>")
    parser.add_argument("--manufacturer", default="acme")
    parser.add_argument("--interface", default="uagv")
    parser.add_argument("--rate", type=float, default=2.0, help="state messages per second (1-5)")
    parser.add_argument("--speed", type=float, default=1.0, help="driving speed, m/s")
    parser.add_argument("--map", default="warehouse", help="mapId (of the AGVs that do not explore)")
    parser.add_argument("--map-robots", type=int, default=0, help="the first K AGVs explore and publish maps")
    parser.add_argument("--map-seed", type=int, default=7, help="which building they explore")
    parser.add_argument(
        "--map-bands",
        type=int,
        default=None,
        help="the building is split into this many overlapping strips (default: --map-robots)",
    )
    parser.add_argument("--map-band-start", type=int, default=0, help="AGV 1 explores this strip, AGV 2 the next...")
    parser.add_argument("--explore-speed", type=float, default=None, help="exploring speed, m/s (default --speed)")
    parser.add_argument("--map-period", type=float, default=2.0, help="seconds between map messages while it grows")
    parser.add_argument("--map-format", choices=("png", "cells"), default="png", help="how the map is sent")
    args = parser.parse_args()

    agvs = [AGV(args, f"{args.serial_prefix}{i + 1}", i) for i in range(args.count)]
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    for agv in agvs:
        agv.connected.wait(10)
    print(f"{len(agvs)} AGVs up on {args.broker}", flush=True)
    period = 1.0 / max(0.2, args.rate)
    next_state = next_map = time.monotonic()
    last = time.monotonic()
    while not stop.is_set():
        now = time.monotonic()
        dt, last = now - last, now
        due = now >= next_state
        if due:
            next_state += period
        map_due = now >= next_map
        if map_due:
            next_map = now + args.map_period
        for agv in agvs:
            agv.step(dt)
            if (due or agv.changed) and agv.connected.is_set():
                agv.publish_state()
            if map_due and agv.connected.is_set():
                agv.publish_map()
        stop.wait(TICK)
    for agv in agvs:
        agv.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
