"""ROS 2 message types: CDR (de)serialization with rosbags, DDS type names and RIHS01 type hashes.

Messages come from rosbags' Humble or Jazzy type store, plus the Nav2 and
action types a fleet needs (:mod:`.interfaces`) and any ``.msg`` text given in
the config. Services and actions are composed the way rosidl composes them
(``X_Request``/``X_Response``/``X_Event`` under a ``X`` description; an
action's ``X_SendGoal``, ``X_GetResult`` and ``X_FeedbackMessage``), so their
RIHS01 hashes (REP-2011) come out as rosidl's: rosbags computes the hash; the
only adjustment is that a ``.msg`` ``char`` is ``uint8`` in a type description.

A decoded message is a plain dict (lists for arrays), so the shared mapping
language reads it by path; every ``geometry_msgs/msg/Quaternion`` also carries
``yaw`` (radians, from the quaternion), so ``pose.theta`` maps from
``pose.pose.orientation.yaw``.
"""

from __future__ import annotations

import keyword
import math
import re
from collections.abc import Callable, Mapping
from typing import Any, Literal

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import Nodetype
from rosbags.typesys.store import Typestore

from fleetmesh.connectors.ros2.errors import DecodeError, EncodeError, UnknownTypeError
from fleetmesh.connectors.ros2.interfaces import interface_definitions, standard_definitions

__all__ = ["Distro", "TypeRegistry", "dds_type_name", "parse_definitions", "yaw_of"]

Distro = Literal["humble", "jazzy"]

_STORES: dict[str, Stores] = {"humble": Stores.ROS2_HUMBLE, "jazzy": Stores.ROS2_JAZZY}
_NESTED = re.compile(r"^(\w+)/(srv|action)/msg/(\w+)$")
_TYPE = re.compile(r"^(\w+)/(msg|srv|action)/(\w+)$")
_SMALL_ARRAY = 4096
"""Primitive arrays up to this length become lists; longer ones (map cells, images) stay bytes/arrays."""


def dds_type_name(typename: str) -> str:
    """``nav_msgs/msg/Odometry`` -> ``nav_msgs::msg::dds_::Odometry_``, the name rmw_zenoh puts in keys."""
    m = _TYPE.match(typename)
    if m is None:
        raise UnknownTypeError(f"not a ROS 2 type name: {typename!r} (expected pkg/msg/Name)")
    pkg, kind, name = m.groups()
    return f"{pkg}::{kind}::dds_::{name}_"


def yaw_of(q: Mapping[str, float]) -> float:
    """Heading (rotation about z, radians) of a quaternion {x, y, z, w}."""
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _fix_name(name: str) -> str:
    # rosbags files every parsed type under .../msg/...; service and action parts keep their own kind
    return _NESTED.sub(r"\1/\2/\3", name)


def _fix_desc(desc: Any) -> Any:
    kind, rest = desc
    if kind == Nodetype.NAME:
        return kind, _fix_name(rest)
    if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        return kind, (_fix_desc(rest[0]), rest[1])
    return desc


def parse_definitions(text: str, typename: str) -> dict[str, Any]:
    """Parse ``.msg`` text (several types separated by ``MSG: pkg/msg/Name`` lines, as in
    rosbag2) into rosbags field definitions, keeping ``srv``/``action`` type names."""
    try:
        parsed = get_types_from_msg(text, typename)
    except Exception as exc:  # rosbags raises its own parse errors; one clear message here
        detail = " ".join(str(exc).split())
        raise UnknownTypeError(f"{typename}: bad message definition: {detail}") from None
    return {_fix_name(k): (consts, [(n, _fix_desc(d)) for n, d in fields]) for k, (consts, fields) in parsed.items()}


def _unknown_reference(desc: Any, known: Mapping[str, Any]) -> str | None:
    kind, rest = desc
    if kind == Nodetype.NAME:
        return None if rest in known else str(rest)
    if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        return _unknown_reference(rest[0], known)
    return None


def _hash_desc(desc: Any) -> Any:
    kind, rest = desc
    if kind == Nodetype.BASE and rest[0] == "char":
        return kind, ("uint8", rest[1])  # rosidl: a .msg char is an IDL uint8
    if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        return kind, (_hash_desc(rest[0]), rest[1])
    return desc


class TypeRegistry:
    """One distro's type store with the connector's extra types; decode, encode and hash by name."""

    def __init__(self, distro: Distro = "jazzy", definitions: Mapping[str, str] | None = None):
        self.distro = distro
        self.store: Typestore = get_typestore(_STORES[distro])
        extra: dict[str, Any] = {}
        for name, text in standard_definitions(distro).items():
            extra.update(parse_definitions(text, name))
        for name, text in (definitions or {}).items():
            try:
                composed = interface_definitions(name, text, distro)
            except ValueError as exc:
                raise UnknownTypeError(str(exc)) from None
            for part, part_text in composed.items():
                extra.update(parse_definitions(part_text, part))
        self.store.register({k: v for k, v in extra.items() if k not in self.store.fielddefs})
        for name in extra:
            for field, desc in self.store.fielddefs[name][1]:
                missing = _unknown_reference(desc, self.store.fielddefs)
                if missing:
                    raise UnknownTypeError(f"{name}.{field}: unknown type {missing!r}")
        self._decoders: dict[str, Callable[[bytes | memoryview], dict[str, Any]]] = {}
        self._to_dict: dict[str, Callable[[Any], Any]] = {}
        self._hashes: dict[str, str] = {}

    def __contains__(self, typename: str) -> bool:
        return typename in self.store.fielddefs

    def check(self, typename: str) -> str:
        """``typename`` if known, else UnknownTypeError naming it."""
        if typename not in self.store.fielddefs:
            raise UnknownTypeError(
                f"unknown ROS type {typename!r}: not in the {self.distro} type store nor in the connector's 'messages'"
            )
        return typename

    # ------------------------------------------------------------------ hashes

    def type_hash(self, typename: str) -> str:
        """The RIHS01 hash rmw_zenoh puts in keys (``TypeHashNotSupported`` on Humble, as rmw_zenoh there).

        ``typename`` is a message, or a service/action part (``pkg/srv/X``,
        ``pkg/action/X_SendGoal``) whose description was composed as rosidl does.
        """
        if self.distro == "humble":
            return "TypeHashNotSupported"
        cached = self._hashes.get(typename)
        if cached is None:
            self.check(typename)
            shadow = Typestore()
            shadow.fielddefs = {
                k: (c, [(n, _hash_desc(d)) for n, d in f]) for k, (c, f) in self.store.fielddefs.items()
            }
            cached = self._hashes[typename] = shadow.hash_rihs01(typename)
        return cached

    # ------------------------------------------------------------------ decode

    def decoder(self, typename: str) -> Callable[[bytes | memoryview], dict[str, Any]]:
        """A function from CDR bytes (with their 4-byte encapsulation header) to the message as a dict;
        raises DecodeError for anything that is not one."""
        dec = self._decoders.get(typename)
        if dec is not None:
            return dec
        self.check(typename)
        deserialize = self.store.deserialize_cdr
        to_dict = self._converter(typename)

        def decode(data: bytes | memoryview) -> dict[str, Any]:
            if len(data) < 4 or data[0] != 0 or data[1] not in (0, 1):
                raise DecodeError(f"no CDR encapsulation header ({bytes(data[:4]).hex() or 'empty'})")
            try:
                msg = deserialize(data, typename)
            except Exception as exc:  # truncated or garbage CDR: rosbags raises many kinds
                raise DecodeError(f"not a {typename}: {type(exc).__name__}: {exc}") from None
            result: dict[str, Any] = to_dict(msg)
            return result

        self._decoders[typename] = decode
        return decode

    def decode(self, data: bytes | memoryview, typename: str) -> dict[str, Any]:
        """Decode CDR bytes of ``typename`` into a dict (see :meth:`decoder`)."""
        return self.decoder(typename)(data)

    def decode_object(self, data: bytes | memoryview, typename: str) -> Any:
        """Decode into rosbags' message object (for large messages read field by field, like maps)."""
        self.check(typename)
        try:
            return self.store.deserialize_cdr(data, typename)
        except Exception as exc:
            raise DecodeError(f"not a {typename}: {type(exc).__name__}: {exc}") from None

    def _converter(self, typename: str) -> Callable[[Any], Any]:
        """One generated function per type: the whole message as one nested dict expression
        (compiled once; attribute reads only, no call per field)."""
        conv = self._to_dict.get(typename)
        if conv is None:
            env: dict[str, Any] = {"_L": _array_to_list, "_Y": _yaw_of_msg}
            source = f"def convert(m):\n    return {self._expr(typename, 'm', 0)}\n"
            exec(compile(source, f"<ros2 {typename}>", "exec"), env)
            conv = self._to_dict[typename] = env["convert"]
        return conv

    def _expr(self, typename: str, var: str, depth: int) -> str:
        items = []
        for name, desc in self.store.fielddefs[typename][1]:
            attr = (
                f"{var}.{name}" if name.isidentifier() and not keyword.iskeyword(name) else f"getattr({var}, {name!r})"
            )
            items.append(f"{name!r}: {self._field_expr(desc, attr, depth)}")
        if typename == "geometry_msgs/msg/Quaternion":
            items.append(f"'yaw': _Y({var})")
        return "{" + ", ".join(items) + "}"

    def _field_expr(self, desc: Any, attr: str, depth: int) -> str:
        kind, rest = desc
        if kind == Nodetype.NAME:
            return self._expr(rest, attr, depth)
        if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            inner = rest[0]
            if inner[0] == Nodetype.NAME:
                item = f"i{depth}"
                return f"[{self._expr(inner[1], item, depth + 1)} for {item} in {attr}]"
            return f"_L({attr})"
        return attr

    # ------------------------------------------------------------------ encode

    def encode(self, value: Mapping[str, Any], typename: str) -> bytes:
        """A dict (missing fields zero, as rosidl defaults them) into CDR bytes with the header."""
        self.check(typename)
        try:
            msg = self._build(typename, value)
            return bytes(self.store.serialize_cdr(msg, typename))
        except EncodeError:
            raise
        except Exception as exc:
            raise EncodeError(f"cannot encode {typename}: {type(exc).__name__}: {exc}") from None

    def build(self, typename: str, value: Mapping[str, Any] | None = None) -> Any:
        """A rosbags message object of ``typename`` from a dict (missing fields zero)."""
        self.check(typename)
        return self._build(typename, value or {})

    def _build(self, typename: str, value: Any) -> Any:
        if not isinstance(value, Mapping):
            if hasattr(value, "__msgtype__"):
                return value
            raise EncodeError(f"{typename}: expected a mapping, got {type(value).__name__}")
        _, fields = self.store.fielddefs[typename]
        unknown = (
            set(value) - {n for n, _ in fields} - ({"yaw"} if typename == "geometry_msgs/msg/Quaternion" else set())
        )
        if unknown:
            raise EncodeError(f"{typename} has no field {sorted(unknown)[0]!r}")
        args = {name: self._value(desc, value.get(name), f"{typename}.{name}") for name, desc in fields}
        if typename == "geometry_msgs/msg/Quaternion":
            if "yaw" in value and not {"z", "w"} & set(value):
                half = _primitive("float64", value["yaw"], f"{typename}.yaw") / 2.0
                args.update(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))
            elif value.get("w") is None:
                args["w"] = 1.0  # rosidl's default: the identity rotation
        return self.store.types[typename](**args)

    def _value(self, desc: Any, value: Any, where: str) -> Any:
        kind, rest = desc
        if kind == Nodetype.NAME:
            return self._build(rest, {} if value is None else value)
        if kind == Nodetype.BASE:
            return _primitive(rest[0], value, where)
        inner, size = rest
        items = [] if value is None else value
        if kind == Nodetype.ARRAY and value is None:
            items = [None] * size
        if isinstance(items, str | bytes) and inner[0] == Nodetype.BASE and inner[1][0] in ("uint8", "byte", "char"):
            items = list(items.encode() if isinstance(items, str) else items)
        if not isinstance(items, list | tuple | np.ndarray):
            raise EncodeError(f"{where}: expected a list")
        if kind == Nodetype.ARRAY and len(items) != size:
            raise EncodeError(f"{where}: expected {size} items, got {len(items)}")
        if inner[0] == Nodetype.BASE and inner[1][0] != "string":
            return np.array([_primitive(inner[1][0], v, where) for v in items], dtype=_DTYPES[inner[1][0]])
        return [self._value(inner, v, where) for v in items]


_DTYPES = {
    "bool": np.bool_,
    "byte": np.uint8,
    "char": np.uint8,
    "int8": np.int8,
    "uint8": np.uint8,
    "int16": np.int16,
    "uint16": np.uint16,
    "int32": np.int32,
    "uint32": np.uint32,
    "int64": np.int64,
    "uint64": np.uint64,
    "float32": np.float32,
    "float64": np.float64,
}


_BOOL_TEXTS = {"true": True, "1": True, "on": True, "false": False, "0": False, "off": False}
_BOOL_NUMBERS = (bool, int, float, np.bool_, np.integer, np.floating)


def _boolean(value: Any, where: str) -> bool:
    """A bool, 0 or 1, or their text ("false", "0", "off"...): Python's bool() of a text is True but for ""."""
    if isinstance(value, str):
        found = _BOOL_TEXTS.get(value.strip().lower())
        if found is not None:
            return found
    elif isinstance(value, _BOOL_NUMBERS) and value in (0, 1):
        return bool(value)
    raise EncodeError(f"{where}: {value!r} is not a bool (true/false, 1/0, on/off)")


def _primitive(kind: str, value: Any, where: str) -> Any:
    if kind == "string":
        return "" if value is None else str(value)
    if value is None:
        return False if kind == "bool" else 0.0 if kind.startswith("float") else 0
    if kind == "bool":
        return _boolean(value, where)
    try:
        if not kind.startswith("float"):
            return int(value)
        number = float(value)
    except (TypeError, ValueError):
        raise EncodeError(f"{where}: {value!r} is not a {kind}") from None
    # a float NaN or infinity is the caller's (a LaserScan's "no return"); a text that reads as one is a
    # command's free-form param ("nan", "1e999") smuggling past the schema, whose numbers are all finite
    if isinstance(value, str) and not math.isfinite(number):
        raise EncodeError(f"{where}: {value!r} is not a finite number")
    return number


def _yaw_of_msg(q: Any) -> float:
    return yaw_of({"x": q.x, "y": q.y, "z": q.z, "w": q.w})


def _array_to_list(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist() if value.size <= _SMALL_ARRAY else value
    return list(value)
