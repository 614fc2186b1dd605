"""From one ROS sample to the bus: CDR decoded, mapped, checked, published; never raising.

A sample that is too large, not CDR of the topic's type, does not fit the
mapping, or maps to NaN or infinity is rejected: counted under
``rejected.<category>`` (``too_large``, ``bad_cdr``, ``mapping``,
``non_finite``, ``map``) and logged, rate-limited.
"""

from __future__ import annotations

import asyncio
import functools
import math
from collections.abc import Callable
from concurrent.futures import Executor
from typing import Any

import numpy as np

from fleetmesh.connectors.ros2.config import MapConfig, TopicConfig
from fleetmesh.connectors.ros2.errors import DecodeError
from fleetmesh.connectors.ros2.link import Sample
from fleetmesh.connectors.ros2.types import TypeRegistry, yaw_of
from fleetmesh.gateway.sdk import MappingError, RobotHandle, StateNormalizer, TelemetryNormalizer
from fleetmesh.schemas import OccupancyGrid, Pose

__all__ = ["MapRoute", "TopicRoute", "first_non_finite", "too_large"]

GRID = "nav_msgs/msg/OccupancyGrid"
GRID_UPDATE = "map_msgs/msg/OccupancyGridUpdate"


def first_non_finite(value: Any, path: str = "") -> str | None:
    """The path of the first NaN or infinite number in a mapped value, or None."""
    if isinstance(value, float):
        return None if math.isfinite(value) else path or "value"
    if isinstance(value, dict):
        for k, v in value.items():
            found = first_non_finite(v, f"{path}.{k}" if path else str(k))
            if found:
                return found
    elif isinstance(value, list):
        for i, v in enumerate(value):
            found = first_non_finite(v, f"{path}[{i}]")
            if found:
                return found
    elif isinstance(value, np.ndarray) and value.dtype.kind == "f" and not np.isfinite(value).all():
        return path or "value"
    return None


def too_large(robot: RobotHandle, topic: str, sample: Sample, max_payload: int) -> bool:
    """Whether ``sample`` is over ``max_payload`` bytes (then rejected as ``too_large``, before any decoding)."""
    if len(sample.payload) <= max_payload:
        return False
    robot.reject("too_large", f"{topic}: {len(sample.payload)} bytes (max_payload {max_payload})")
    return True


class TopicRoute:
    """One configured topic of one robot, compiled."""

    def __init__(
        self, cfg: TopicConfig, robot: RobotHandle, types: TypeRegistry, *, max_payload: int, seen: Callable[[], None]
    ):
        self.topic = cfg.topic
        self.robot = robot
        self.decode = types.decoder(cfg.type)
        self.state = StateNormalizer(cfg.state) if cfg.state is not None else None
        self.telemetry = TelemetryNormalizer(cfg.telemetry) if cfg.telemetry else None
        self.max_payload = max_payload
        self.seen = seen

    def handle(self, sample: Sample) -> None:
        """Map one sample and publish what it yields; problems are counted, never raised."""
        robot = self.robot
        if too_large(robot, self.topic, sample, self.max_payload):
            return
        try:
            doc = self.decode(sample.payload)
        except DecodeError as exc:
            robot.reject("bad_cdr", f"{self.topic}: {exc}")
            return
        self.seen()
        try:
            self._publish(doc)
        except Exception as exc:  # a bug here must not take the connector down: count it, keep going
            robot.reject("internal", f"{self.topic}: {type(exc).__name__}: {exc}", counted=True)

    def _publish(self, doc: dict[str, Any]) -> None:
        robot = self.robot
        messages = []
        if self.telemetry is not None:
            bad = first_non_finite(doc)
            if bad is not None and self.state is None:
                robot.reject("non_finite", f"{self.topic}: {bad} is not a finite number")
                return
            if bad is None:
                try:
                    messages = self.telemetry(doc, robot.vars, robot_id=robot.robot_id, fleet=robot.fleet)
                except MappingError as exc:
                    robot.reject("mapping", f"{self.topic}: {exc}")
                    return
        if self.state is not None:
            try:
                fields = self.state.partial(doc, robot.vars)
            except MappingError as exc:
                robot.reject("mapping", f"{self.topic}: {exc}")
                return
            bad = first_non_finite(fields)
            if bad is not None:
                robot.reject("non_finite", f"{self.topic}: {bad} is not a finite number")
                return
            if not robot.update(fields):
                return
        else:
            robot.counters.receive()
        for t in messages:
            robot.publish_telemetry(t)


class MapRoute:
    """The robot's occupancy grid and its patches, published as the robot's map.

    Samples are checked and patched into the robot's cells on the loop (cheap); the grid is encoded
    (zlib over every cell: 0.1 s for 16 M cells) on ``encoder``, one at a time per robot: what came
    meanwhile is folded into the next grid, so frequent updates of a large map neither hold the event
    loop nor queue up."""

    def __init__(
        self,
        cfg: MapConfig,
        robot: RobotHandle,
        types: TypeRegistry,
        seen: Callable[[], None],
        *,
        max_payload: int,
        encoder: Executor,
    ):
        self.cfg = cfg
        self.robot = robot
        self.types = types
        self.max_payload = max_payload
        self.encoder = encoder
        self.map_id = cfg.map_id or f"{robot.fleet}-{robot.robot_id}"
        self.seen = seen
        self.grid: OccupancyGrid | None = None
        """The grid published last."""
        self.fields: dict[str, Any] | None = None
        """The current map's fields but its cells (checked)."""
        self.cells: bytearray | None = None
        """The current map's cells, with every update in."""
        self.maps = 0
        self._encoding = False
        self._changed = False

    def handle_map(self, sample: Sample) -> None:
        """A whole nav_msgs/OccupancyGrid."""
        if too_large(self.robot, self.cfg.topic, sample, self.max_payload):
            return
        try:
            msg = self.types.decode_object(sample.payload, GRID)
            info = msg.info
            width, height = int(info.width), int(info.height)
            if width * height > self.cfg.max_cells:
                raise ValueError(f"{width}x{height} cells exceed max_cells {self.cfg.max_cells}")
            res = float(info.resolution)
            o = info.origin
            origin = {
                "x": float(o.position.x),
                "y": float(o.position.y),
                "theta": yaw_of(
                    {"x": o.orientation.x, "y": o.orientation.y, "z": o.orientation.z, "w": o.orientation.w}
                ),
            }
            bad = first_non_finite({"resolution": res, **origin})
            if bad is not None:
                raise ValueError(f"{bad} is not a finite number")
            cells = np.asarray(msg.data, dtype=np.int8).tobytes()
            if len(cells) != width * height:
                raise ValueError(f"{len(cells)} cells for a {width}x{height} grid")
            fields = {
                "map_id": self.map_id,
                "robot_id": self.robot.robot_id,
                "fleet": self.robot.fleet,
                "resolution": res,
                "origin": Pose(**origin, frame_id=msg.header.frame_id or None),
                "width": width,
                "height": height,
            }
            OccupancyGrid(data="", **fields)  # every field checked now, the cells encoded later
        except (DecodeError, ValueError) as exc:
            self.robot.reject("map", f"{self.cfg.topic}: {exc}")
            return
        self.seen()
        self.fields, self.cells = fields, bytearray(cells)
        self._accepted()

    def handle_update(self, sample: Sample) -> None:
        """A map_msgs/OccupancyGridUpdate: a rectangle of cells written into the current map."""
        if too_large(self.robot, str(self.cfg.updates), sample, self.max_payload):
            return
        try:
            if self.fields is None or self.cells is None:
                raise ValueError("an update before any map")
            msg = self.types.decode_object(sample.payload, GRID_UPDATE)
            x, y, w, h = int(msg.x), int(msg.y), int(msg.width), int(msg.height)
            data = np.asarray(msg.data, dtype=np.int8).tobytes()
            if len(data) != w * h:
                raise ValueError(f"{len(data)} cells for a {w}x{h} update")
            width, height = self.fields["width"], self.fields["height"]
            if x < 0 or y < 0 or x + w > width or y + h > height:
                raise ValueError(f"update {w}x{h} at ({x}, {y}) outside the {width}x{height} map")
        except (DecodeError, ValueError) as exc:
            self.robot.reject("map", f"{self.cfg.updates}: {exc}")
            return
        self.seen()
        for row in range(h):
            start = (y + row) * width + x
            self.cells[start : start + w] = data[row * w : (row + 1) * w]
        self._accepted()

    def _accepted(self) -> None:
        """A map or an update is in the cells: counted now, on the bus with the next grid encoded."""
        robot = self.robot
        robot.counters.receive()
        robot.set_online()
        robot.counters.normalize()
        if self._encoding:
            self._changed = True
        else:
            self._encode()

    def _encode(self) -> None:
        assert self.fields is not None and self.cells is not None
        self._encoding, self._changed = True, False
        encode = functools.partial(OccupancyGrid.from_cells, bytes(self.cells), **self.fields)
        future = asyncio.get_running_loop().run_in_executor(self.encoder, encode)
        future.add_done_callback(self._encoded)

    def _encoded(self, future: asyncio.Future[OccupancyGrid]) -> None:
        self._encoding = False
        if future.cancelled():
            return
        exc = future.exception()
        if exc is not None:  # the fields were checked: a surprise, this map's rejection
            self.robot.reject("map", f"{self.cfg.topic}: {type(exc).__name__}: {exc}"[:300], counted=True)
        else:
            self.grid = future.result()
            self.robot.publish_map(self.grid)
            self.maps += 1
        if self._changed:
            self._encode()
