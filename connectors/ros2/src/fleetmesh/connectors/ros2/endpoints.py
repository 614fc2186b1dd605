"""One robot's keys and calls, for its transport: rmw_zenoh keys and attachments, or the bridge's plain keys."""

from __future__ import annotations

import itertools
import secrets
from collections.abc import Mapping
from typing import Any

from fleetmesh.connectors.ros2.errors import DecodeError, ServiceError
from fleetmesh.connectors.ros2.graph import Graph
from fleetmesh.connectors.ros2.link import Reply, RosLink
from fleetmesh.connectors.ros2.types import TypeRegistry, dds_type_name
from fleetmesh.connectors.ros2.wire import Attachment, fully_qualified, topic_key

__all__ = ["Endpoints"]


class Endpoints:
    """Key expressions, publishing and service calls of one robot.

    rmw_zenoh: ``<domain>/<name>/<DDS type>/<hash>``; the hash is the one the
    robot advertises in its liveliness tokens when known (a robot built from
    other interface versions still matches), else the one computed from the
    type store. Subscriptions match any hash: a message that does not decode
    as the configured type is a counted rejection, not silence.
    Bridge: ``[<bridge prefix>/]<name>``.
    """

    def __init__(
        self,
        link: RosLink,
        types: TypeRegistry,
        *,
        transport: str,
        namespace: str,
        domain_id: int,
        bridge_prefix: str | None,
        graph: Graph | None,
        max_payload: int,
    ):
        self.link = link
        self.types = types
        self.transport = transport
        self.namespace = namespace
        self.domain_id = domain_id
        self.prefix = bridge_prefix.strip("/") if bridge_prefix else ""
        self.graph = graph
        self.max_payload = max_payload
        self.gid = secrets.token_bytes(16)
        self._seq = itertools.count(1)

    def name(self, name: str) -> str:
        """The fully qualified ROS name of ``name`` (relative to the robot's namespace)."""
        return fully_qualified(self.namespace, name)

    def key(self, name: str, typename: str, *, subscribe: bool = False, kind: str = "MP") -> str:
        """The key expression of a topic or service.

        ``typename`` is the message (topics) or the service description
        (``pkg/srv/X``, an action's ``pkg/action/X_SendGoal``...)."""
        fqn = self.name(name)
        if self.transport == "bridge":
            stripped = fqn.strip("/")
            return f"{self.prefix}/{stripped}" if self.prefix else stripped
        dds = dds_type_name(typename)
        if subscribe:
            return topic_key(self.domain_id, fqn, dds, "*")
        advertised = self.graph.type_hash(fqn, dds, kind) if self.graph is not None else None
        return topic_key(self.domain_id, fqn, dds, advertised or self.types.type_hash(typename))

    def attachment(self) -> bytes | None:
        """A fresh attachment for a put or query (rmw_zenoh), none for the bridge."""
        if self.transport == "bridge":
            return None
        return Attachment.now(next(self._seq), self.gid).encode()

    def publish(self, name: str, typename: str, value: Mapping[str, Any]) -> None:
        """Publish one message on a topic (its subscribers advertise the hash: kind ``MS``)."""
        self.link.put(self.key(name, typename, kind="MS"), self.types.encode(value, typename), self.attachment())

    async def call(
        self,
        name: str,
        service_type: str,
        request_type: str,
        response_type: str,
        request: Mapping[str, Any],
        timeout: float,
    ) -> dict[str, Any]:
        """Call a service; returns its decoded response. ServiceError when there is none, or it is over
        ``max_payload`` bytes (checked before decoding, as samples are)."""
        payload = self.types.encode(request, request_type)
        reply: Reply = await self.link.call(
            self.key(name, service_type, kind="SS"), payload, self.attachment(), timeout
        )
        if len(reply.payload) > self.max_payload:
            raise ServiceError(
                f"{self.name(name)}: response of {len(reply.payload)} bytes (max_payload {self.max_payload})"
            )
        try:
            return self.types.decode(reply.payload, response_type)
        except DecodeError as exc:
            raise ServiceError(f"{self.name(name)}: undecodable response: {exc}") from None
