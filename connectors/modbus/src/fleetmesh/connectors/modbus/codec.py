"""Raw register decoding and encoding: data types, byte and word order, bit masks.

This is the register map's half of the work: turning the 16-bit words (or bits)
of a table into one plain Python value per named field, and back for writes.
Everything about meaning (scale, offset, units, enum maps) belongs to the shared
mapping (:mod:`fleetmesh.gateway.lang.mapping`) and is not done here.

Byte order is the order of the two bytes inside each 16-bit register; word
order is the order of the registers of a multi-register value. ``big``/``big``
is the Modbus convention (``AB CD``); ``word_order: little`` gives ``CD AB``,
``byte_order: little`` gives ``BA DC``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Literal

from fleetmesh.connectors.modbus.errors import EncodeError

__all__ = [
    "BIT_TABLES",
    "TYPE_WIDTH",
    "WRITABLE_TABLES",
    "DataType",
    "FieldCodec",
    "Order",
    "Table",
    "lowest_bit",
]

Order = Literal["big", "little"]


class Table(StrEnum):
    """The four Modbus data tables."""

    COILS = "coils"
    DISCRETE_INPUTS = "discrete_inputs"
    INPUT_REGISTERS = "input_registers"
    HOLDING_REGISTERS = "holding_registers"

    @property
    def bits(self) -> bool:
        """Whether the table holds single bits (coils, discrete inputs)."""
        return self in BIT_TABLES


BIT_TABLES = frozenset({Table.COILS, Table.DISCRETE_INPUTS})
WRITABLE_TABLES = frozenset({Table.COILS, Table.HOLDING_REGISTERS})

DataType = Literal["bool", "int16", "uint16", "int32", "uint32", "int64", "uint64", "float32", "float64", "string"]

TYPE_WIDTH: dict[str, int] = {
    "bool": 1,
    "int16": 1,
    "uint16": 1,
    "int32": 2,
    "uint32": 2,
    "int64": 4,
    "uint64": 4,
    "float32": 2,
    "float64": 4,
}
"""Registers per value of each fixed-size type (a masked ``bool`` reads one register)."""

_STRUCT = {
    "int16": "h",
    "uint16": "H",
    "int32": "i",
    "uint32": "I",
    "int64": "q",
    "uint64": "Q",
    "float32": "f",
    "float64": "d",
}
_UNSIGNED = {1: "H", 2: "I", 4: "Q"}


def lowest_bit(mask: int) -> int:
    """Index of the lowest set bit of a non-zero mask."""
    return (mask & -mask).bit_length() - 1


Decoder = Callable[[Sequence[Any], int], Any]
"""``decode(words_or_bits, offset)``: the field's value from a block read at ``offset``."""


@dataclass(frozen=True, slots=True)
class FieldCodec:
    """One named field of a register map, compiled: where it is and how to (de)code it."""

    name: str
    table: Table
    address: int
    size: int
    """Registers (register tables) or bits (bit tables) the field occupies."""
    type: str
    mask: int | None
    """The field's bit mask; for a one-register field, over the register as sent (bytes as on the wire)."""
    decode: Decoder
    encode: Callable[[Any], list[int] | list[bool]]
    """``encode(value)``: the words (or bits) to write; for a masked field, the word already shifted
    into the mask (write it with the mask). Raises :class:`EncodeError`."""

    @property
    def end(self) -> int:
        """The first address after the field."""
        return self.address + self.size

    def describe(self) -> str:
        """``holding_registers 100..101`` style location."""
        last = self.end - 1
        span = f"{self.address}" if last == self.address else f"{self.address}..{last}"
        return f"{self.table.value} {span}"

    @classmethod
    def build(
        cls,
        name: str,
        table: Table,
        address: int,
        type_: str,
        *,
        byte_order: Order = "big",
        word_order: Order = "big",
        length: int | None = None,
        mask: int | None = None,
        encoding: str = "utf-8",
    ) -> FieldCodec:
        """Compile one field; the arguments must already be validated (see ``RegisterSpec``)."""
        if table.bits:
            return cls(name, table, address, 1, "bool", None, _decode_bit, _encode_bit)
        if type_ == "string":
            size = (int(length or 0) + 1) // 2
            return cls(
                name,
                table,
                address,
                size,
                type_,
                None,
                _string_decoder(size, byte_order, word_order, encoding),
                _string_encoder(name, size, int(length or 0), byte_order, word_order, encoding),
            )
        width = TYPE_WIDTH[type_]
        words = struct.Struct(f"{'>' if byte_order == 'big' else '<'}{width}H")
        reverse = word_order == "little" and width > 1
        if mask is not None:
            raw = struct.Struct(f">{_UNSIGNED[width]}")
            decode = _masked_decoder(width, words, raw, reverse, mask, as_bool=type_ == "bool")
            encode = _masked_encoder(name, type_, words, raw, reverse, mask)
            if width == 1 and byte_order == "little":
                mask = ((mask & 0xFF) << 8) | (mask >> 8)
            return cls(name, table, address, width, type_, mask, decode, encode)
        value = struct.Struct(f">{_STRUCT[type_]}")
        return cls(
            name,
            table,
            address,
            width,
            type_,
            None,
            _decoder(width, words, value, reverse, type_),
            _encoder(name, type_, words, value, reverse),
        )


# --------------------------------------------------------------------------- bits


def _decode_bit(bits: Sequence[Any], offset: int) -> bool:
    return bool(bits[offset])


def _encode_bit(value: Any) -> list[bool]:
    return [_to_bool(value)]


def _to_bool(value: Any) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, int | float) and value in (0, 1):
        return bool(value)
    if isinstance(value, str) and value.strip().lower() in ("0", "1", "true", "false", "on", "off"):
        return value.strip().lower() in ("1", "true", "on")
    raise EncodeError(f"{value!r} is not a boolean")


# --------------------------------------------------------------------------- numbers


def _decoder(width: int, words: struct.Struct, value: struct.Struct, reverse: bool, type_: str) -> Decoder:
    if width == 1:
        if words.format.startswith(">"):
            if type_ == "uint16":
                return lambda regs, off: regs[off]
            return lambda regs, off: regs[off] - 0x10000 if regs[off] & 0x8000 else regs[off]
        unpack1 = value.unpack
        pack1 = words.pack
        return lambda regs, off: unpack1(pack1(regs[off]))[0]
    pack, unpack = words.pack, value.unpack
    end = width
    if reverse:
        return lambda regs, off: unpack(pack(*reversed(regs[off : off + end])))[0]
    return lambda regs, off: unpack(pack(*regs[off : off + end]))[0]


def _integer(value: Any, type_: str) -> int:
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, int):
        return value
    if isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(value, str):
        try:
            return int(value.strip(), 0)
        except ValueError:
            pass
    raise EncodeError(f"{value!r} is not an integer (for {type_}; a template can round with '|int')")


def _encoder(
    name: str, type_: str, words: struct.Struct, value: struct.Struct, reverse: bool
) -> Callable[[Any], list[int]]:
    is_float = type_.startswith("float")

    def encode(v: Any) -> list[int]:
        if is_float:
            try:
                num: float | int = float(v)
            except (TypeError, ValueError):
                raise EncodeError(f"{name}: {v!r} is not a number") from None
            if not math.isfinite(num):  # a text ("nan", "inf", "1e999"): the schema's numbers are all finite
                raise EncodeError(f"{name}: {v!r} is not a finite number")
            if type_ == "float32" and abs(num) > 3.4028234663852886e38:
                raise EncodeError(f"{name}: {v!r} does not fit float32")
        else:
            num = _integer(v, type_)
        try:
            out = list(words.unpack(value.pack(num)))
        except struct.error:
            raise EncodeError(f"{name}: {v!r} does not fit {type_}") from None
        if reverse:
            out.reverse()
        return out

    return encode


def _masked_decoder(
    width: int, words: struct.Struct, raw: struct.Struct, reverse: bool, mask: int, as_bool: bool
) -> Decoder:
    shift = lowest_bit(mask)
    if width == 1 and words.format.startswith(">"):
        if as_bool:
            return lambda regs, off: bool(regs[off] & mask)
        return lambda regs, off: (regs[off] & mask) >> shift
    pack, unpack = words.pack, raw.unpack

    def decode(regs: Sequence[Any], off: int) -> Any:
        chunk = regs[off : off + width]
        v = unpack(pack(*(reversed(chunk) if reverse else chunk)))[0] & mask
        return bool(v) if as_bool else v >> shift

    return decode


def _masked_encoder(
    name: str, type_: str, words: struct.Struct, raw: struct.Struct, reverse: bool, mask: int
) -> Callable[[Any], list[int]]:
    shift = lowest_bit(mask)
    limit = mask >> shift

    def encode(v: Any) -> list[int]:
        n = int(_to_bool(v)) * limit if type_ == "bool" else _integer(v, type_)
        if not 0 <= n <= limit:
            raise EncodeError(f"{name}: {v!r} does not fit the mask 0x{mask:X} (0..{limit})")
        out = list(words.unpack(raw.pack(n << shift)))
        if reverse:
            out.reverse()
        return out

    return encode


# --------------------------------------------------------------------------- strings


def _string_decoder(size: int, byte_order: Order, word_order: Order, encoding: str) -> Decoder:
    pack = struct.Struct(f"{'>' if byte_order == 'big' else '<'}{size}H").pack
    reverse = word_order == "little"

    def decode(regs: Sequence[Any], off: int) -> str:
        chunk = regs[off : off + size]
        data = pack(*(reversed(chunk) if reverse else chunk))
        return data.rstrip(b"\x00").decode(encoding, errors="replace")

    return decode


def _string_encoder(
    name: str, size: int, length: int, byte_order: Order, word_order: Order, encoding: str
) -> Callable[[Any], list[int]]:
    unpack = struct.Struct(f"{'>' if byte_order == 'big' else '<'}{size}H").unpack
    reverse = word_order == "little"

    def encode(v: Any) -> list[int]:
        try:
            data = str(v).encode(encoding)
        except UnicodeEncodeError:
            raise EncodeError(f"{name}: {v!r} cannot be encoded as {encoding}") from None
        if len(data) > length:
            raise EncodeError(f"{name}: {len(data)} bytes do not fit the string's length {length}")
        out = list(unpack(data.ljust(size * 2, b"\x00")))
        if reverse:
            out.reverse()
        return out

    return encode
