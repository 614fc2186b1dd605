"""Every data type, byte order and word order, decoded from a real pymodbus server through the gateway.

The server's words are built here with ``struct`` straight from the Modbus
convention (big-endian bytes, most significant word first, then swapped as the
field says), independently of the connector's codec.
"""

from __future__ import annotations

import struct

import pytest

from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until

from .conftest import RegisterServer


def words(fmt: str, value: object, *, word_order: str = "big", byte_order: str = "big") -> list[int]:
    """``value`` packed as ``fmt``, as registers in the given orders."""
    data = struct.pack(f">{fmt}", value)
    regs = [data[i : i + 2] for i in range(0, len(data), 2)]
    if word_order == "little":
        regs.reverse()
    if byte_order == "little":
        regs = [r[::-1] for r in regs]
    return [int.from_bytes(r, "big") for r in regs]


# name -> (register spec, words it occupies, expected decoded value)
CASES: dict[str, tuple[str, list[int], object]] = {}


def case(name: str, spec: str, regs: list[int], expected: object) -> None:
    CASES[name] = (spec, regs, expected)


case("i16_neg", "type: int16", words("h", -1234), -1234)
case("i16_min", "type: int16", words("h", -32768), -32768)
case("i16_bytes_little", "{type: int16, byte_order: little}", words("h", -2, byte_order="little"), -2)
case("u16", "type: uint16", words("H", 65000), 65000)
case("i32_neg", "type: int32", words("i", -123456789), -123456789)
case("u32_big", "type: uint32", words("I", 3_000_000_000), 3_000_000_000)
case(
    "u32_words_little",
    "{type: uint32, word_order: little}",
    words("I", 3_000_000_000, word_order="little"),
    3_000_000_000,
)
case(
    "u32_all_little",
    "{type: uint32, word_order: little, byte_order: little}",
    words("I", 0x11223344, word_order="little", byte_order="little"),
    0x11223344,
)
case("u32_bytes_little", "{type: uint32, byte_order: little}", words("I", 0xA1B2C3D4, byte_order="little"), 0xA1B2C3D4)
case("i64", "type: int64", words("q", -(2**40) - 7), -(2**40) - 7)
case("u64_words_little", "{type: uint64, word_order: little}", words("Q", 2**63 + 5, word_order="little"), 2**63 + 5)
case("f32", "type: float32", words("f", 3.14159), struct.unpack(">f", struct.pack(">f", 3.14159))[0])
case("f32_words_little", "{type: float32, word_order: little}", words("f", -0.5, word_order="little"), -0.5)
case("f64", "type: float64", words("d", -2.718281828459045), -2.718281828459045)
case("f64_bytes_little", "{type: float64, byte_order: little}", words("d", 1e-300, byte_order="little"), 1e-300)
case("text", "{type: string, length: 10}", words("10s", b"AGV-X-42"), "AGV-X-42")
case(
    "text_bytes_little",
    "{type: string, length: 6, byte_order: little}",
    words("6s", b"hello!", byte_order="little"),
    "hello!",
)
case("text_odd", "{type: string, length: 3}", words("4s", b"abc"), "abc")
FLAGS = 0b1010_0101_1100_0011
case("flags", "type: uint16", [FLAGS], FLAGS)


def layout() -> tuple[list[int], str]:
    """The holding registers and the register map entries, one field after the other."""
    regs: list[int] = []
    lines = []
    for name, (spec, w, _) in CASES.items():
        spec_text = spec.strip("{}")
        lines.append(f"          {name}: {{table: holding_registers, address: {len(regs)}, {spec_text}}}")
        regs += w
    flags_at = len(regs)  # a second copy of the flags word, read bit by bit (a whole field may not share it)
    regs.append(FLAGS)
    lines += [
        f"          bit0: {{table: holding_registers, address: {flags_at}, bit: 0}}",
        f"          bit2: {{table: holding_registers, address: {flags_at}, bit: 2}}",
        f"          bit15: {{table: holding_registers, address: {flags_at}, bit: 15}}",
        f"          nibble: {{table: holding_registers, address: {flags_at}, type: uint16, mask: 0x0F00}}",
        f"          top: {{table: holding_registers, address: {flags_at}, type: uint16, mask: 0x7000}}",
        # bytes swapped, 0xA5C3 reads as 0xC3A5: its bit 9 is bit 1 of the register as sent (set)
        f"          swapped_bit: {{table: holding_registers, address: {flags_at}, bit: 9, byte_order: little}}",
        "          coil3: {table: coils, address: 3}",
        "          coil4: {table: coils, address: 4}",
        "          input1: {table: discrete_inputs, address: 1}",
        "          x_mm: {table: holding_registers, address: 200, type: int32}",
    ]
    x_mm = words("i", -1500)
    regs += [0] * (200 - len(regs)) + x_mm
    return regs, "\n".join(lines)


EXPECTED_BITS = {
    "bit0": True,
    "bit2": False,
    "bit15": True,
    "nibble": 0x5,
    "top": 0x2,
    "swapped_bit": True,
    "coil3": True,
    "coil4": False,
    "input1": True,
}


def gateway_yaml(port: int, registers: str, names: list[str]) -> str:
    extra = "\n".join(f"          extra.{n}: {{path: {n}}}" for n in names)
    return f"""
gateway: {{id: gw-decode}}
connectors:
  - type: modbus
    fleet: plc
    period: 0.05
    timeout: 2
    profiles:
      decoder:
        registers:
{registers}
        state:
          pose.x: {{path: x_mm, unit: mm}}
{extra}
    devices:
      - {{id: plc-1, port: {port}, profile: decoder}}
"""


@pytest.mark.timeout(60)
async def test_every_type_and_order_decodes(port):
    regs, registers = layout()
    names = [*CASES, *EXPECTED_BITS]
    async with (
        RegisterServer(port, regs, coils=[False, False, False, True, False], inputs=[False, True]),
        running_gateway(gateway_yaml(port, registers, names)) as gw,
        consumer_bus(gw) as bus,
    ):
        client = FleetClient(bus)

        async def state():
            return (await client.states()).get("fleetmesh/robot/plc/plc-1/state")

        s = await wait_until(state, message="plc-1 state")
        for name, (_spec, _w, expected) in CASES.items():
            got = s.extra[name]
            assert got == expected, (name, got, expected)
            assert type(got) is type(expected), (name, type(got))
        for name, expected in EXPECTED_BITS.items():
            assert s.extra[name] == expected, (name, s.extra[name], expected)
            assert type(s.extra[name]) is type(expected), name
        # the register map gave -1500 (int32); the mapping's unit made it metres
        assert s.pose.x == pytest.approx(-1.5)
        # one request per block: everything in holding registers 0..201 fits two reads, plus coils and inputs
        profile = gw.connectors[0].config.device_profiles()[0][1]
        assert len(profile.blocks) == 4
