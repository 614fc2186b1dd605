"""What the two Zenoh shapes of ROS 2 put on the wire: key expressions, attachments, liveliness tokens.

rmw_zenoh (its design document, ``liveliness_utils.cpp`` and
``attachment_helpers.cpp``):

- a topic or service is ``<domain_id>/<fully qualified name without the
  leading slash>/<DDS type name>/<type hash>``, e.g.
  ``0/robot1/chatter/std_msgs::msg::dds_::String_/RIHS01_df66...``;
- every put, query and reply carries an attachment: int64 sequence number,
  int64 source timestamp (ns since the epoch), then the 16-byte GID as a
  length-prefixed byte array (zenoh's serialization, 33 bytes);
- every node and endpoint holds a liveliness token
  ``@ros2_lv/<domain>/<zid>/<nid>/<eid>/<NN|MP|MS|SS|SC>/<enclave>/<namespace>/<node>``
  followed, for endpoints, by ``/<topic>/<type>/<hash>/<qos>``, names mangled
  (``/`` written ``%``).

zenoh-bridge-ros2dds: a topic, service or action part is the plain key
``<bridge namespace>/<ROS name>`` (no type, no attachment).
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from typing import Any, Literal

import zenoh
import zenoh.ext as zext

from fleetmesh.connectors.ros2.errors import DecodeError

__all__ = [
    "ADMIN_SPACE",
    "Attachment",
    "Entity",
    "EntityKind",
    "fully_qualified",
    "liveliness_token",
    "mangle",
    "parse_token",
    "topic_key",
]

ADMIN_SPACE = "@ros2_lv"

EntityKind = Literal["NN", "MP", "MS", "SS", "SC"]
_KINDS = frozenset(("NN", "MP", "MS", "SS", "SC"))
_TYPE_HASH = re.compile(r"RIHS\d{2}_[0-9a-f]+|TypeHashNotSupported")
"""An advertised type hash goes into the keys commands are sent to: a wildcard there would reach every hash."""
_NODE_NAME = re.compile(r"[A-Za-z0-9_]{1,255}")
"""A ROS node name (rcl's characters, length at most 255): it goes into the robot's presence reason."""
_GID_SIZE = 16
_ATTACHMENT_TYPE: Any = tuple[zext.Int64, zext.Int64, bytes]


def mangle(name: str) -> str:
    """A ROS name as one key chunk: ``/`` written ``%`` (``%`` alone for an empty name)."""
    return name.replace("/", "%") or "%"


def demangle(chunk: str) -> str:
    """The inverse of :func:`mangle`."""
    return chunk.replace("%", "/")


def fully_qualified(namespace: str, name: str) -> str:
    """``/robot1`` + ``odom`` -> ``/robot1/odom``; an absolute ``name`` stays as it is."""
    if name.startswith("/"):
        return name
    ns = namespace.rstrip("/")
    return f"{ns}/{name}" if ns else f"/{name}"


def topic_key(domain_id: int, fqn: str, dds_type: str, type_hash: str) -> str:
    """rmw_zenoh's key expression of a topic or service."""
    return f"{domain_id}/{fqn.strip('/')}/{dds_type}/{type_hash}"


@dataclass(frozen=True, slots=True)
class Attachment:
    """rmw_zenoh's attachment: sequence number, source timestamp (ns) and the sender's GID."""

    sequence: int
    timestamp: int
    gid: bytes

    def encode(self) -> bytes:
        """The attachment's bytes, as zenoh's serializer writes (int64, int64, length-prefixed bytes)."""
        return zext.z_serialize((zext.Int64(self.sequence), zext.Int64(self.timestamp), self.gid)).to_bytes()

    @classmethod
    def decode(cls, data: bytes | zenoh.ZBytes) -> Attachment:
        """Parse an attachment; DecodeError when it is not one."""
        try:
            raw = data if isinstance(data, zenoh.ZBytes) else zenoh.ZBytes(data)
            seq, ts, gid = zext.z_deserialize(_ATTACHMENT_TYPE, raw)
        except Exception as exc:  # zenoh raises ZDeserializeError and friends
            raise DecodeError(f"not an rmw_zenoh attachment: {exc}") from None
        if len(gid) != _GID_SIZE:
            raise DecodeError(f"attachment GID of {len(gid)} bytes, expected {_GID_SIZE}")
        return cls(int(seq), int(ts), bytes(gid))

    @classmethod
    def now(cls, sequence: int, gid: bytes) -> Attachment:
        """An attachment stamped with the current time."""
        return cls(sequence, time.time_ns(), gid)


@dataclass(frozen=True, slots=True)
class Entity:
    """One rmw_zenoh liveliness token, parsed."""

    domain_id: int
    zid: str
    nid: str
    eid: str
    kind: EntityKind
    enclave: str
    namespace: str
    node: str
    name: str | None = None
    dds_type: str | None = None
    type_hash: str | None = None
    qos: str | None = None

    @property
    def node_key(self) -> tuple[str, str]:
        """What identifies the node this entity belongs to: session and node id."""
        return self.zid, self.nid


def liveliness_token(
    domain_id: int,
    zid: str,
    nid: str,
    eid: str,
    kind: EntityKind,
    namespace: str,
    node: str,
    *,
    enclave: str = "",
    name: str | None = None,
    dds_type: str | None = None,
    type_hash: str | None = None,
    qos: str = "::,10:,:,:,,",
) -> str:
    """The liveliness key expression rmw_zenoh declares for a node (``NN``) or an endpoint."""
    parts = [ADMIN_SPACE, str(domain_id), zid, nid, eid, kind, mangle(enclave), mangle(namespace), node]
    if kind != "NN":
        if name is None or dds_type is None or type_hash is None:
            raise ValueError("an endpoint token needs name, dds_type and type_hash")
        parts += [mangle(name), dds_type, type_hash, qos]
    return "/".join(parts)


def parse_token(key: str) -> Entity | None:
    """Parse an rmw_zenoh liveliness token; None when it is not one (other admin spaces, garbage, a node
    name that is no ROS node name, a type hash that is not ``RIHS<nn>_<hex>`` nor ``TypeHashNotSupported``)."""
    parts = key.split("/")
    if len(parts) < 9 or parts[0] != ADMIN_SPACE or parts[5] not in _KINDS or not all(parts):
        return None
    if _NODE_NAME.fullmatch(parts[8]) is None:
        return None
    try:
        domain = int(parts[1])
    except ValueError:
        return None
    kind: EntityKind = parts[5]  # type: ignore[assignment]
    base = dict(
        domain_id=domain,
        zid=parts[2],
        nid=parts[3],
        eid=parts[4],
        kind=kind,
        enclave=demangle(parts[6]),
        namespace=demangle(parts[7]),
        node=parts[8],
    )
    if kind == "NN":
        return Entity(**base) if len(parts) == 9 else None  # type: ignore[arg-type]
    if len(parts) != 13 or _TYPE_HASH.fullmatch(parts[11]) is None:
        return None
    return Entity(
        **base,  # type: ignore[arg-type]
        name=demangle(parts[9]),
        dds_type=parts[10],
        type_hash=parts[11],
        qos=parts[12],
    )
