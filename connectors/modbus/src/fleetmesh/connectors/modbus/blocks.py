"""Read coalescing: neighbouring fields of one table are fetched in one request.

:func:`plan_blocks` runs once, when a profile loads. Fields are sorted by
address within each table and merged greedily into blocks as long as the gap
between them is at most ``max_gap`` unused registers (bits) and the block stays
within the per-request limit (125 registers, 2000 bits by the Modbus spec). A
poll then costs one round trip per block, not one per field.

Reading a gap reads registers no field needs; a device that does not implement
them answers ``illegal address`` for the whole block. Set ``max_gap: 0`` for
such devices.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from fleetmesh.connectors.modbus.codec import Decoder, FieldCodec, Table

__all__ = ["MAX_BITS", "MAX_REGISTERS", "Block", "plan_blocks"]

MAX_REGISTERS = 125
"""Most registers one read (function 3 or 4) may ask for."""
MAX_BITS = 2000
"""Most coils or discrete inputs one read (function 1 or 2) may ask for."""


@dataclass(frozen=True, slots=True)
class Block:
    """One read request: ``count`` registers (or bits) of ``table`` from ``address``."""

    table: Table
    address: int
    count: int
    fields: tuple[tuple[str, int, Decoder], ...]
    """``(name, offset in the block, decoder)`` of every field the block carries."""

    def describe(self) -> str:
        """``input_registers 0..11`` style location."""
        return f"{self.table.value} {self.address}..{self.address + self.count - 1}"

    @property
    def names(self) -> tuple[str, ...]:
        """The field names the block carries."""
        return tuple(name for name, _, _ in self.fields)


def plan_blocks(
    fields: Iterable[FieldCodec],
    *,
    max_gap: int,
    max_bit_gap: int,
    max_registers: int = MAX_REGISTERS,
    max_bits: int = MAX_BITS,
) -> tuple[Block, ...]:
    """The fewest read requests covering ``fields`` under the gap and size limits.

    Every field must fit one request on its own (the profile checks that first).
    """
    by_table: dict[Table, list[FieldCodec]] = {}
    for f in fields:
        by_table.setdefault(f.table, []).append(f)
    blocks: list[Block] = []
    for table in Table:
        members = sorted(by_table.get(table, ()), key=lambda f: (f.address, f.size))
        if not members:
            continue
        gap, limit = (max_bit_gap, max_bits) if table.bits else (max_gap, max_registers)
        group: list[FieldCodec] = [members[0]]
        start, end = members[0].address, members[0].end
        for f in members[1:]:
            new_end = max(end, f.end)
            if f.address - end <= gap and new_end - start <= limit:
                group.append(f)
                end = new_end
                continue
            blocks.append(_block(table, start, end, group))
            group, start, end = [f], f.address, f.end
        blocks.append(_block(table, start, end, group))
    return tuple(blocks)


def _block(table: Table, start: int, end: int, group: list[FieldCodec]) -> Block:
    return Block(table, start, end - start, tuple((f.name, f.address - start, f.decode) for f in group))
