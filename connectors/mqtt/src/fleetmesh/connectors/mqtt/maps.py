"""Robots' own maps from an MQTT topic, published as each robot's ``map`` (the ``map:`` section).

::

    map:
      topic: uagv/v2/+/+/map            # each message is one robot's whole map (JSON)
      robot_id: {topic_level: 3}
      fields:                           # see fleetmesh.gateway.lang.gridcodec
        map_id: mapId
        stamp: {path: mapVersion, optional: true}
        data: map                       # base64 PNG/PGM, or a JSON array of cells
        resolution: resolution
        origin.x: origin.x
        origin.y: origin.y
        origin.theta: origin.theta

Maps are decoded off the event loop, one at a time; each robot has at most one
map decoding and one waiting, the newest it sent (a map is a whole snapshot: one
that a newer one overtook before its turn is dropped, counted ``map_superseded``),
so a robot that floods its map topic holds neither memory nor the other robots'
maps. A grid is published only when it differs from the robot's last one (a new
``map_id`` replaces the old map on the bus). Bad maps are counted and logged
(rate-limited) like any rejected payload.
"""

from __future__ import annotations

from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from fleetmesh.connectors.mqtt.client import Incoming
from fleetmesh.connectors.mqtt.config import MqttMapConfig, PayloadFormat
from fleetmesh.connectors.mqtt.errors import PayloadError
from fleetmesh.connectors.mqtt.payload import make_decoder
from fleetmesh.gateway.sdk import (
    ConnectorContext,
    Decoded,
    GridDecoder,
    MappingError,
    MapPublisher,
    NewestPerKey,
    RobotRefused,
    compile_mapping,
    keys,
)

__all__ = ["MapRoute"]


class MapRoute:
    """The ``map:`` subscription, compiled: messages in, each robot's map on the bus."""

    def __init__(self, cfg: MqttMapConfig, context: ConnectorContext):
        self.filter = cfg.topic
        self.qos = cfg.qos
        self.context = context
        self.decode = make_decoder(PayloadFormat(), cfg.max_payload)
        self.decoder = GridDecoder(cfg)
        self._robot_id = compile_mapping({"robot_id": cfg.robot_id})
        self.publishers: dict[str, MapPublisher] = {}
        """Each robot's map stream, by robot id."""
        self._pool = ThreadPoolExecutor(1, thread_name_prefix=f"fleetmesh-{context.name}-maps")
        # per robot one map decoding and its newest since waiting: (document, context, topic)
        self._decoding: NewestPerKey[MapPublisher, tuple[Any, Mapping[str, Any], str], Decoded] = NewestPerKey(
            lambda publisher, m: publisher.prepare(m[0], m[1]),
            lambda publisher, _m, decoded: publisher.accept(decoded),
            superseded=lambda publisher, m: publisher.handle.reject(
                "map_superseded", f"{m[2]}: a newer map came before it was decoded"
            ),
            executor=self._pool,
        )

    def _publisher(self, doc: Any, ctx: Mapping[str, Any]) -> MapPublisher:
        try:
            value = self._robot_id(doc, ctx).get("robot_id")
        except MappingError as exc:
            raise PayloadError(f"no robot id: {exc}", "robot_id") from None
        if value is None or isinstance(value, dict | list) or value == "":
            raise PayloadError(f"no robot id (got {value!r})", "robot_id")
        robot_id = str(value)
        publisher = self.publishers.get(robot_id)
        if publisher is None:
            try:
                keys.check_segment(robot_id, "robot id")
            except ValueError as exc:
                raise PayloadError(str(exc), "robot_id") from None
            publisher = self.publishers[robot_id] = MapPublisher(self.decoder, self.context.robot(robot_id))
        return publisher

    def handle(self, msg: Incoming, ctx: Mapping[str, Any]) -> None:
        """Hand one map message to the decoding thread; what cannot be read is counted at once."""
        try:
            doc = self.decode(msg.payload, msg.oversize or None)
        except PayloadError as exc:
            try:  # a robot id from the topic alone: that robot's rejection
                publisher = self._publisher(None, ctx)
            except PayloadError:
                self.context.reject(f"map_{exc.category}", f"{msg.topic}: {exc}")
                return
            except RobotRefused:  # one past max_robots: counted and logged there
                return
            publisher.handle.reject(f"map_{exc.category}", f"{msg.topic}: {exc}")
            return
        try:
            publisher = self._publisher(doc, ctx)
        except PayloadError as exc:
            self.context.reject(exc.category, f"{msg.topic}: {exc}")
            return
        except RobotRefused:
            return
        self._decoding.submit(publisher, (doc, ctx, msg.topic))

    def close(self) -> None:
        """Stop the decoding thread (maps in flight are dropped)."""
        self._decoding.close()
        self._pool.shutdown(wait=False, cancel_futures=True)
