"""Commands as register writes: compiled once per profile, executed per command.

A command is a list of writes ``{register: <field>, value: <template>}``; the
field's register-map entry says how the value is encoded (``int32`` mm, word
order, a bit of a control word...). Consecutive writes to adjacent fields of one
table are sent as one request (function 16 or 15), so a target ``x, y, theta``
lands atomically before its trigger. A write to a masked field changes only its
bits (function 22, mask write). With ``readback: true`` every written range is
read back afterwards and compared: a mismatch makes the command ``failed``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from fleetmesh.connectors.modbus.codec import FieldCodec, Table
from fleetmesh.connectors.modbus.errors import (
    EncodeError,
    ModbusExceptionResponse,
    ModbusRequestError,
)
from fleetmesh.connectors.modbus.link import Link
from fleetmesh.gateway.sdk import Template

__all__ = ["CommandPlan", "Outcome", "WriteGroup", "group_writes"]

MAX_WRITE_REGISTERS = 123
"""Most registers one write (function 16) may carry."""
MAX_WRITE_COILS = 1968
"""Most coils one write (function 15) may carry."""


@dataclass(frozen=True, slots=True)
class WriteGroup:
    """One write request: adjacent fields of one table, or one masked field."""

    table: Table
    address: int
    items: tuple[tuple[FieldCodec, Template], ...]

    @property
    def mask(self) -> int | None:
        """The bit mask of a masked single-field write, else None."""
        return self.items[0][0].mask if len(self.items) == 1 else None

    @property
    def names(self) -> str:
        """The written fields, comma separated."""
        return ", ".join(f.name for f, _ in self.items)

    def encode(self, ctx: Mapping[str, Any]) -> list[Any]:
        """The words (or bits) to write, rendered from ``ctx``; raises MappingError or EncodeError."""
        out: list[Any] = []
        for codec, template in self.items:
            value = template.render(ctx)
            try:
                out.extend(codec.encode(value))
            except EncodeError as exc:
                raise EncodeError(f"{exc} (writing {codec.name!r}, {codec.describe()})") from None
        return out

    async def write(self, link: Link, unit: int, values: Sequence[Any]) -> None:
        """Send the request."""
        mask = self.mask
        if mask is not None:
            # function 22: result = (current & and_mask) | (or_mask & ~and_mask)
            await link.mask_write(self.address, 0xFFFF & ~mask, values[0] & mask, unit)
        elif self.table is Table.COILS:
            await link.write_coils(self.address, values, unit)
        else:
            await link.write_registers(self.address, values, unit)

    async def verify(self, link: Link, unit: int, values: Sequence[Any]) -> str | None:
        """Read the range back; None when it holds what was written, else what differs."""
        got = await link.read(self.table, self.address, len(values), unit)
        mask = self.mask
        if mask is not None:
            if got[0] & mask == values[0] & mask:
                return None
            return (
                f"read-back of {self.names} ({self.table.value} {self.address}): bits 0x{mask:04X} are "
                f"0x{got[0] & mask:04X}, wrote 0x{values[0] & mask:04X}"
            )
        got = list(got[: len(values)])
        if got == list(values):
            return None
        first = next(i for i, (a, b) in enumerate(zip(got, values, strict=False)) if a != b)
        return (
            f"read-back of {self.names} ({self.table.value} {self.address}..{self.address + len(values) - 1}):"
            f" address {self.address + first} is {got[first]!r}, wrote {values[first]!r}"
        )


def group_writes(items: Sequence[tuple[FieldCodec, Template]]) -> tuple[WriteGroup, ...]:
    """Merge consecutive writes to adjacent unmasked fields of one table into single requests."""
    groups: list[WriteGroup] = []
    current: list[tuple[FieldCodec, Template]] = []
    for codec, template in items:
        if current:
            last = current[-1][0]
            size = codec.end - current[0][0].address
            limit = MAX_WRITE_COILS if codec.table is Table.COILS else MAX_WRITE_REGISTERS
            if (
                codec.table is last.table
                and codec.mask is None
                and last.mask is None
                and codec.address == last.end
                and size <= limit
            ):
                current.append((codec, template))
                continue
            groups.append(WriteGroup(current[0][0].table, current[0][0].address, tuple(current)))
        current = [(codec, template)]
    if current:
        groups.append(WriteGroup(current[0][0].table, current[0][0].address, tuple(current)))
    return tuple(groups)


@dataclass(frozen=True, slots=True)
class CommandPlan:
    """A compiled command: its write requests in order, and whether to read them back."""

    name: str
    groups: tuple[WriteGroup, ...]
    readback: bool

    def encode(self, ctx: Mapping[str, Any]) -> list[list[Any]]:
        """Every group's values, all rendered before anything is written."""
        return [g.encode(ctx) for g in self.groups]

    async def execute(self, link: Link, unit: int, values: Sequence[Sequence[Any]]) -> Outcome:
        """Write every group in order, then (with readback) verify them."""
        done = 0
        try:
            for group, vals in zip(self.groups, values, strict=True):
                await group.write(link, unit, vals)
                done += 1
            if self.readback:
                for group, vals in zip(self.groups, values, strict=True):
                    problem = await group.verify(link, unit, vals)
                    if problem:
                        return Outcome("failed", problem)
        except ModbusExceptionResponse as exc:
            if done == 0:
                return Outcome("rejected", f"device refused {self.name}: {exc}")
            return Outcome("failed", f"{self.name} partly written ({done} of {len(self.groups)} requests): {exc}")
        except ModbusRequestError as exc:
            return Outcome("failed", f"{self.name}: {exc}")
        names = ", ".join(g.names for g in self.groups)
        return Outcome("succeeded", f"{self.name}: wrote {names}" + (" (read back)" if self.readback else ""))


@dataclass(frozen=True, slots=True)
class Outcome:
    """How a command ended: ``succeeded``, ``rejected`` (the device refused) or ``failed``."""

    status: str
    message: str
