"""The wire shapes, checked against the examples in rmw_zenoh's design document (docs/design.md, 2025)
and its attachment layout, and the stand-in robot against the same examples."""

from __future__ import annotations

import struct
from types import ModuleType

import pytest

from fleetmesh.connectors.ros2.errors import DecodeError, EncodeError
from fleetmesh.connectors.ros2.types import TypeRegistry, dds_type_name
from fleetmesh.connectors.ros2.wire import (
    Attachment,
    fully_qualified,
    liveliness_token,
    parse_token,
    topic_key,
)

# Copied from rmw_zenoh's docs/design.md ("Topic and Service name mapping to Zenoh key expressions",
# "Graph Cache").
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
ADD_TWO_INTS_HASH = "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"
CHATTER_KEY = f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
NAMESPACED_CHATTER_KEY = f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
SERVICE_KEY = f"2/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/{ADD_TWO_INTS_HASH}"
LISTENER_NODE = "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
LISTENER_SUB = (
    "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
    f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,10:,:,:,,"
)
TALKER_PUB = (
    "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
    f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,"
)
SERVER = (
    "@ros2_lv/2/f9980ee0495eaafb3e38f0d19e2eae12/0/10/SS/%/%/add_two_ints_server/%add_two_ints/"
    f"example_interfaces::srv::dds_::AddTwoInts_/{ADD_TWO_INTS_HASH}/::,10:,:,:,,"
)
ADD_TWO_INTS = {"example_interfaces/srv/AddTwoInts": "int64 a\nint64 b\n---\nint64 sum\n"}


def test_type_hashes_match_the_design_document() -> None:
    reg = TypeRegistry("jazzy", ADD_TWO_INTS)
    assert reg.type_hash("std_msgs/msg/String") == STRING_HASH
    # a service's hash covers request, response and the event rosidl composes (service_msgs' char[16]
    # client_gid is uint8 in the type description)
    assert reg.type_hash("example_interfaces/srv/AddTwoInts") == ADD_TWO_INTS_HASH


def test_humble_has_no_type_hash() -> None:
    assert TypeRegistry("humble").type_hash("nav_msgs/msg/Odometry") == "TypeHashNotSupported"


def test_topic_and_service_keys_match_the_design_document() -> None:
    reg = TypeRegistry("jazzy", ADD_TWO_INTS)
    string = "std_msgs/msg/String"
    assert topic_key(0, "/chatter", dds_type_name(string), reg.type_hash(string)) == CHATTER_KEY
    assert (
        topic_key(0, fully_qualified("/robot1", "chatter"), dds_type_name(string), reg.type_hash(string))
        == NAMESPACED_CHATTER_KEY
    )
    srv = "example_interfaces/srv/AddTwoInts"
    assert topic_key(2, "/add_two_ints", dds_type_name(srv), reg.type_hash(srv)) == SERVICE_KEY
    assert (
        dds_type_name("nav2_msgs/action/NavigateToPose_SendGoal") == "nav2_msgs::action::dds_::NavigateToPose_SendGoal_"
    )


@pytest.mark.parametrize("token", [LISTENER_NODE, LISTENER_SUB, TALKER_PUB, SERVER])
def test_liveliness_tokens_of_the_design_document_parse_and_rebuild(token: str) -> None:
    e = parse_token(token)
    assert e is not None and e.domain_id == 2 and e.namespace == "/" and e.enclave == "/"
    rebuilt = liveliness_token(
        e.domain_id,
        e.zid,
        e.nid,
        e.eid,
        e.kind,
        e.namespace,
        e.node,
        enclave=e.enclave,
        name=e.name,
        dds_type=e.dds_type,
        type_hash=e.type_hash,
        qos=e.qos or "::,10:,:,:,,",
    )
    assert rebuilt == token


def test_liveliness_token_fields() -> None:
    e = parse_token(SERVER)
    assert e is not None
    assert (e.kind, e.node, e.name, e.dds_type, e.type_hash) == (
        "SS",
        "add_two_ints_server",
        "/add_two_ints",
        "example_interfaces::srv::dds_::AddTwoInts_",
        ADD_TWO_INTS_HASH,
    )
    ns = parse_token("@ros2_lv/0/abc/3/3/NN/%/%robot1/amcl")
    assert ns is not None and ns.namespace == "/robot1" and ns.node == "amcl"


@pytest.mark.parametrize(
    "garbage",
    [
        "",
        "@ros2_lv",
        "@ros2_lv/x/a/0/0/NN/%/%/n",
        "@ros2_lv/0/a/0/0/XX/%/%/n",
        "other/0/a/0/0/NN/%/%/n",
        "@ros2_lv/0/a/0/0/NN/%/%/n/extra",
        "@ros2_lv/0/a/0/10/MP/%/%/n/%t/type",
        "@ros2_lv/0//0/0/NN/%/%/n",
        # a type hash is put into the keys commands go to: a wildcard there reached every hash's subscribers
        *(
            f"@ros2_lv/0/a/0/10/MS/%/%/n/%cmd_vel/geometry_msgs::msg::dds_::Twist_/{h}/::,10:,:,:,,"
            for h in ("*", "**", "$*", "RIHS01_$*", "x")
        ),
        # a node name goes into the robot's presence reason: only a ROS node name (letters, digits, _; 255 at most)
        *(f"@ros2_lv/0/a/0/0/NN/%/%robot1/{n}" for n in ("*", "$*", "no de", "n" * 256, "x\u00e9")),
    ],
)
def test_bad_tokens_are_none(garbage: str) -> None:
    assert parse_token(garbage) is None


def test_attachment_is_the_documented_33_bytes() -> None:
    gid = bytes(range(0xE0, 0xF0))
    raw = Attachment(42, 1_234_567, gid).encode()
    # 8 bytes LE sequence number, 8 bytes LE ns timestamp, 1 byte GID length (16), the 16 GID bytes
    assert raw == struct.pack("<qqB", 42, 1_234_567, 16) + gid
    assert Attachment.decode(raw) == Attachment(42, 1_234_567, gid)


@pytest.mark.parametrize("bad", [b"", b"\x01" * 10, struct.pack("<qqB", 1, 2, 4) + b"abcd"])
def test_a_bad_attachment_is_a_decode_error(bad: bytes) -> None:
    with pytest.raises(DecodeError):
        Attachment.decode(bad)


def test_cdr_carries_the_little_endian_encapsulation_header(jazzy: TypeRegistry) -> None:
    raw = jazzy.encode({"data": "hello"}, "std_msgs/msg/String")
    assert raw[:4] == b"\x00\x01\x00\x00"  # CDR_LE, options 0
    assert raw[4:8] == struct.pack("<I", 6) and raw[8:14] == b"hello\x00"
    assert jazzy.decode(raw, "std_msgs/msg/String") == {"data": "hello"}


def test_the_stand_in_robot_speaks_the_documented_shapes(ros2: ModuleType, jazzy: TypeRegistry) -> None:
    """The test robot's keys, tokens and attachments against the same examples (no session needed)."""
    robot = object.__new__(ros2.Robot)
    robot.ns, robot.transport, robot.domain, robot.types, robot.prefix = "/", "rmw_zenoh", 0, jazzy, ""
    assert robot.key("chatter", "std_msgs/msg/String") == CHATTER_KEY
    robot.ns = "/robot1"
    assert robot.key("chatter", "std_msgs/msg/String") == NAMESPACED_CHATTER_KEY
    gid = bytes(range(16))
    assert ros2.attachment(7, gid, ts=99) == Attachment(7, 99, gid).encode()
    robot.transport, robot.prefix = "bridge", "site"
    assert robot.key("odom", "nav_msgs/msg/Odometry") == "site/robot1/odom"


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        (True, True),
        (False, False),
        (0, False),
        (1, True),
        ("false", False),
        ("False", False),
        ("0", False),
        ("off", False),
        ("true", True),
        (" ON ", True),
        ("1", True),
        (None, False),
    ],
)
def test_a_bool_field_takes_a_bool_or_its_text(jazzy: TypeRegistry, value: object, expected: bool) -> None:
    """A command's text param "false" (or "0", "off") went into a bool field as Python's bool() of the text:
    True, a SetBool service told to engage what it was asked to release."""
    assert jazzy.decode(jazzy.encode({"data": value}, "std_msgs/msg/Bool"), "std_msgs/msg/Bool") == {"data": expected}


@pytest.mark.parametrize("value", ["no such", "yes please", "", 2, -1, 0.5, [True], {"x": 1}])
def test_anything_else_in_a_bool_field_is_an_encode_error(jazzy: TypeRegistry, value: object) -> None:
    with pytest.raises(EncodeError, match=r"std_msgs/msg/Bool\.data"):
        jazzy.encode({"data": value}, "std_msgs/msg/Bool")
