"""From one ROS sample to the bus: CDR decoded, mapped, checked, published; never raising.

A sample that is too large, not CDR of the topic's type, does not fit the
mapping, or maps to NaN or infinity is rejected: counted under
``rejected.<category>`` (``too_large``, ``bad_cdr``, ``mapping``,
``non_finite``, ``map``) and logged, rate-limited.
"""

from __future__ import annotations

import math
from collections.abc import Callable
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
    """The robot's occupancy grid and its patches, published as the robot's map."""

    def __init__(
        self, cfg: MapConfig, robot: RobotHandle, types: TypeRegistry, seen: Callable[[], None], *, max_payload: int
    ):
        self.cfg = cfg
        self.robot = robot
        self.types = types
        self.max_payload = max_payload
        self.map_id = cfg.map_id or f"{robot.fleet}-{robot.robot_id}"
        self.seen = seen
        self.grid: OccupancyGrid | None = None
        self.cells: bytearray | None = None
        self.maps = 0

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
            grid = OccupancyGrid.from_cells(
                cells,
                map_id=self.map_id,
                robot_id=self.robot.robot_id,
                fleet=self.robot.fleet,
                resolution=res,
                origin=Pose(**origin, frame_id=msg.header.frame_id or None),
                width=width,
                height=height,
            )
        except (DecodeError, ValueError) as exc:
            self.robot.reject("map", f"{self.cfg.topic}: {exc}")
            return
        self.seen()
        self.grid, self.cells = grid, bytearray(cells)
        self._publish(grid)

    def handle_update(self, sample: Sample) -> None:
        """A map_msgs/OccupancyGridUpdate: a rectangle of cells written into the last grid."""
        if too_large(self.robot, str(self.cfg.updates), sample, self.max_payload):
            return
        try:
            if self.grid is None or self.cells is None:
                raise ValueError("an update before any map")
            msg = self.types.decode_object(sample.payload, GRID_UPDATE)
            x, y, w, h = int(msg.x), int(msg.y), int(msg.width), int(msg.height)
            data = np.asarray(msg.data, dtype=np.int8).tobytes()
            if len(data) != w * h:
                raise ValueError(f"{len(data)} cells for a {w}x{h} update")
            if x < 0 or y < 0 or x + w > self.grid.width or y + h > self.grid.height:
                raise ValueError(f"update {w}x{h} at ({x}, {y}) outside the {self.grid.width}x{self.grid.height} map")
        except (DecodeError, ValueError) as exc:
            self.robot.reject("map", f"{self.cfg.updates}: {exc}")
            return
        self.seen()
        width = self.grid.width
        for row in range(h):
            start = (y + row) * width + x
            self.cells[start : start + w] = data[row * w : (row + 1) * w]
        grid = OccupancyGrid.from_cells(
            bytes(self.cells), **self.grid.model_dump(exclude={"data", "encoding", "timestamp", "schema_version"})
        )
        self.grid = grid
        self._publish(grid)

    def _publish(self, grid: OccupancyGrid) -> None:
        self.robot.counters.receive()
        self.robot.set_online()
        self.robot.publish_map(grid)
        self.robot.counters.normalize()
        self.maps += 1
