"""Device profiles: a robot model's register map, state/telemetry mapping and commands.

A profile is written once per robot model (inline under ``profiles:`` or in its
own YAML file) and used by every device of that model. It is checked and
compiled when the config loads: overlapping fields, fields past the address
space or the per-request limit, unknown register names in the mapping or the
commands are config errors positioned at their YAML line.

Who does what:

* the **register map** (``registers:``) does raw decoding only: table, address,
  data type, string length and encoding, byte and word order, bit masks. It
  yields a document ``{field name: raw value}`` per poll;
* the **mapping** (``state:``, ``telemetry:``, the shared language of
  :mod:`fleetmesh.gateway.lang.mapping`) does meaning: ``scale``/``offset``,
  ``unit`` conversion to SI, enum ``map``, ``default``, ``type`` coercion.
"""

from __future__ import annotations

import codecs
import re
from functools import cached_property
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from fleetmesh.connectors.modbus.blocks import MAX_BITS, MAX_REGISTERS, Block, plan_blocks
from fleetmesh.connectors.modbus.codec import (
    TYPE_WIDTH,
    WRITABLE_TABLES,
    DataType,
    FieldCodec,
    Order,
    Table,
)
from fleetmesh.connectors.modbus.commands import CommandPlan, group_writes
from fleetmesh.gateway.sdk import (
    ReadingSpec,
    StateMapping,
    StateNormalizer,
    TelemetryNormalizer,
    Template,
    located_error,
)

__all__ = ["CommandSpec", "Profile", "RegisterSpec", "WriteSpec", "load_profile_file", "located_error"]

_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_MASKABLE = {"bool", "uint16", "uint32", "uint64"}


class RegisterSpec(BaseModel):
    """One named field of the register map (raw decoding only)."""

    model_config = ConfigDict(extra="forbid")

    table: Table = Field(..., description="coils, discrete_inputs, input_registers or holding_registers.")
    address: int = Field(..., ge=0, le=65535, description="Zero-based address of the (first) register or bit.")
    type: DataType | None = Field(
        None,
        description="bool, int16, uint16, int32, uint32, int64, uint64, float32, float64 or string "
        "(default: bool in bit tables, bool with bit/mask, else uint16).",
    )
    length: int | None = Field(None, ge=1, le=2 * MAX_REGISTERS, description="A string's length in bytes.")
    encoding: str = Field("utf-8", description="A string's text encoding; trailing NULs are dropped.")
    byte_order: Order | None = Field(None, description="Byte order inside each register (default: the profile's).")
    word_order: Order | None = Field(
        None, description="Register order of multi-register values (default: the profile's)."
    )
    bit: int | None = Field(None, ge=0, le=15, description="Read one bit of a register (0 = least significant).")
    mask: int | None = Field(None, ge=1, description="Read the bits of a mask, shifted down (e.g. 0x00F0 gives 0-15).")
    description: str | None = Field(None, description="What the field is, for people.")

    @model_validator(mode="after")
    def _consistent(self) -> RegisterSpec:
        if self.table.bits:
            if self.type not in (None, "bool"):
                raise ValueError(f"{self.table.value} hold single bits: type must be bool, not {self.type}")
            for key in ("length", "bit", "mask", "byte_order", "word_order"):
                if getattr(self, key) is not None:
                    raise ValueError(f"{key!r} does not apply to {self.table.value} (single bits)")
            return self
        if self.bit is not None and self.mask is not None:
            raise ValueError("give 'bit' or 'mask', not both")
        kind = self.kind
        if kind == "string":
            if self.length is None:
                raise ValueError("a string needs 'length' (bytes)")
        elif self.length is not None:
            raise ValueError("'length' applies to strings only")
        try:
            codecs.lookup(self.encoding)
        except LookupError:
            raise ValueError(f"unknown text encoding {self.encoding!r}") from None
        if kind == "bool" and self.bit is None and self.mask is None:
            raise ValueError("a bool in a register needs 'bit' or 'mask'")
        if self.mask is not None or self.bit is not None:
            if kind not in _MASKABLE:
                raise ValueError(f"a bit mask applies to bool and unsigned types, not {kind}")
            width = TYPE_WIDTH[kind]
            if self.mask is not None and self.mask >= 1 << (16 * width):
                raise ValueError(f"mask 0x{self.mask:X} is wider than {kind} ({16 * width} bits)")
        if self.address + self.size > 65536:
            raise ValueError(f"registers {self.address}..{self.address + self.size - 1} run past 65535")
        return self

    @property
    def kind(self) -> str:
        """The data type with its default filled in."""
        if self.table.bits:
            return "bool"
        if self.type is not None:
            return self.type
        return "bool" if self.bit is not None or self.mask is not None else "uint16"

    @property
    def effective_mask(self) -> int | None:
        """``mask``, or the mask of ``bit``."""
        return (1 << self.bit) if self.bit is not None else self.mask

    @property
    def size(self) -> int:
        """Registers (or bits) the field occupies."""
        if self.table.bits:
            return 1
        if self.kind == "string":
            return ((self.length or 0) + 1) // 2
        return TYPE_WIDTH[self.kind]


class WriteSpec(BaseModel):
    """One write of a command: a register-map field and the value for it."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    target: str = Field(
        ..., alias="register", description="Name of a coils or holding_registers field of the register map."
    )
    value: Template = Field(..., description="Constant or template, e.g. '${pose.x|mm|int}'.")


class CommandSpec(BaseModel):
    """A command: writes in order, and whether to read them back (a list alone is the writes)."""

    model_config = ConfigDict(extra="forbid")

    write: list[WriteSpec] = Field(..., min_length=1, description="The writes, in order.")
    readback: bool = Field(False, description="Read every written range back; a mismatch is 'failed'.")

    @model_validator(mode="before")
    @classmethod
    def _short_form(cls, data: Any) -> Any:
        return {"write": data} if isinstance(data, list) else data


class Profile(BaseModel):
    """A robot model's register map, mapping and commands."""

    model_config = ConfigDict(extra="forbid")

    description: str | None = Field(None, description="What the profile is for.")
    byte_order: Order = Field("big", description="Default byte order inside registers.")
    word_order: Order = Field("big", description="Default register order of multi-register values.")
    max_gap: int = Field(
        8,
        ge=0,
        le=MAX_REGISTERS - 1,
        description="Unused registers a read may span to join two fields into one request.",
    )
    max_bit_gap: int = Field(64, ge=0, le=MAX_BITS - 1, description="The same for coils and discrete inputs.")
    max_registers: int = Field(MAX_REGISTERS, ge=1, le=MAX_REGISTERS, description="Most registers per read.")
    max_bits: int = Field(MAX_BITS, ge=1, le=MAX_BITS, description="Most bits per read.")
    registers: dict[str, RegisterSpec] = Field(..., min_length=1, description="Field name -> register spec.")
    state: StateMapping | None = Field(None, description="RobotState mapping over the decoded fields.")
    telemetry: dict[str, dict[str, ReadingSpec]] = Field(
        default_factory=dict, description="Telemetry stream -> reading -> spec, over the decoded fields."
    )
    commands: dict[str, CommandSpec] = Field(
        default_factory=dict, description="Action name (move_to, pause, ..., or a custom name) -> writes."
    )

    @model_validator(mode="after")
    def _check(self) -> Profile:
        errors: list[tuple[tuple[Any, ...], str, Any]] = []
        for name, spec in self.registers.items():
            if not _NAME_RE.match(name):
                errors.append((("registers", name), f"bad field name {name!r}: use letters, digits and '_'", name))
            limit = self.max_bits if spec.table.bits else self.max_registers
            if spec.size > limit:
                errors.append(
                    (
                        ("registers", name, "length"),
                        f"{name} takes {spec.size} registers, more than one read may carry ({limit})",
                        spec.length,
                    )
                )
        errors += self._overlaps()
        if self.state is None and not self.telemetry:
            errors.append(((), "a profile needs 'state' or 'telemetry' (or both)", None))
        errors += self._mapping_paths()
        errors += self._command_errors()
        if errors:
            raise located_error(errors, "modbus profile")
        return self

    def _overlaps(self) -> list[tuple[tuple[Any, ...], str, Any]]:
        errors = []
        by_table: dict[Table, list[tuple[str, RegisterSpec]]] = {}
        for name, spec in self.registers.items():
            by_table.setdefault(spec.table, []).append((name, spec))
        for table, members in by_table.items():
            members.sort(key=lambda m: m[1].address)
            for i, (name, spec) in enumerate(members):
                for other, ospec in members[:i]:
                    if ospec.address + ospec.size <= spec.address:
                        continue
                    if self._shares_bits(spec, ospec):
                        continue
                    errors.append(
                        (
                            ("registers", name, "address"),
                            f"{name} ({table.value} {_span(spec)}) overlaps {other} ({table.value} {_span(ospec)})",
                            spec.address,
                        )
                    )
                    break
        return errors

    def _shares_bits(self, a: RegisterSpec, b: RegisterSpec) -> bool:
        """Masked fields of one register may share it, when their masks do not overlap."""
        ma, mb = a.effective_mask, b.effective_mask
        return (
            ma is not None
            and mb is not None
            and a.size == b.size == 1
            and a.address == b.address
            and not self.codec(a, "a").mask & self.codec(b, "b").mask  # type: ignore[operator]
        )

    def _mapping_paths(self) -> list[tuple[tuple[Any, ...], str, Any]]:
        errors = []
        specs: list[tuple[tuple[Any, ...], Any]] = []
        if self.state is not None:
            specs += [(("state", target), fs) for target, fs in self.state.root.items()]
        for stream, readings in self.telemetry.items():
            specs += [(("telemetry", stream, reading), fs) for reading, fs in readings.items()]
        for loc, fs in specs:
            if fs.path is None or fs.path.startswith("$"):
                continue
            head = re.split(r"[.\[]", fs.path, maxsplit=1)[0].strip()
            if head not in self.registers:
                errors.append(
                    (
                        (*loc, "path"),
                        f"{fs.path!r} names no field of the register map; known: {', '.join(self.registers)}",
                        fs.path,
                    )
                )
        return errors

    def _command_errors(self) -> list[tuple[tuple[Any, ...], str, Any]]:
        errors = []
        for cname, cmd in self.commands.items():
            seen: set[str] = set()
            for i, w in enumerate(cmd.write):
                loc = ("commands", cname, "write", i, "register")
                spec = self.registers.get(w.target)
                if spec is None:
                    errors.append((loc, f"no field {w.target!r} in the register map", w.target))
                elif spec.table not in WRITABLE_TABLES:
                    errors.append((loc, f"{w.target} is in {spec.table.value}, which is read-only", w.target))
                elif spec.effective_mask is not None and spec.size != 1:
                    errors.append(
                        (
                            loc,
                            f"{w.target} is a masked {spec.kind}: only one-register bit fields can be written",
                            w.target,
                        )
                    )
                elif w.target in seen:
                    errors.append((loc, f"{w.target} is written twice", w.target))
                seen.add(w.target)
        return errors

    # ------------------------------------------------------------------ compiled

    def codec(self, spec: RegisterSpec, name: str) -> FieldCodec:
        """Compile one field with the profile's default orders."""
        return FieldCodec.build(
            name,
            spec.table,
            spec.address,
            spec.kind,
            byte_order=spec.byte_order or self.byte_order,
            word_order=spec.word_order or self.word_order,
            length=spec.length,
            mask=spec.effective_mask,
            encoding=spec.encoding,
        )

    @cached_property
    def fields(self) -> dict[str, FieldCodec]:
        """Every field, compiled."""
        return {name: self.codec(spec, name) for name, spec in self.registers.items()}

    @cached_property
    def blocks(self) -> tuple[Block, ...]:
        """The read requests of one poll (see :mod:`~fleetmesh.connectors.modbus.blocks`)."""
        return plan_blocks(
            self.fields.values(),
            max_gap=self.max_gap,
            max_bit_gap=self.max_bit_gap,
            max_registers=self.max_registers,
            max_bits=self.max_bits,
        )

    @cached_property
    def plans(self) -> dict[str, CommandPlan]:
        """Every command, compiled into write requests."""
        return {
            name: CommandPlan(name, group_writes([(self.fields[w.target], w.value) for w in cmd.write]), cmd.readback)
            for name, cmd in self.commands.items()
        }

    @cached_property
    def state_normalizer(self) -> StateNormalizer | None:
        """The compiled state mapping."""
        return StateNormalizer(self.state) if self.state is not None else None

    @cached_property
    def telemetry_normalizer(self) -> TelemetryNormalizer | None:
        """The compiled telemetry mapping."""
        return TelemetryNormalizer(self.telemetry) if self.telemetry else None

    def compile(self) -> Profile:
        """Build every compiled part now (at config load), not on the first poll."""
        _ = self.fields, self.blocks, self.plans, self.state_normalizer, self.telemetry_normalizer
        return self


def _span(spec: RegisterSpec) -> str:
    last = spec.address + spec.size - 1
    return str(spec.address) if last == spec.address else f"{spec.address}..{last}"


_FILE_CACHE: dict[tuple[Path, float], Profile] = {}


def load_profile_file(path: str | Path, base: Path | None = None) -> Profile:
    """Load a profile file (cached by path and mtime); raises ValueError naming file:line:col."""
    from fleetmesh.gateway.sdk import ConfigError, load_yaml, validation_issues

    p = Path(path)
    if not p.is_absolute() and base is not None and (base / p).exists():
        p = base / p
    try:
        key = (p.resolve(), p.stat().st_mtime)
    except OSError as exc:
        raise ValueError(f"cannot read profile file {str(path)!r}: {exc.strerror or exc}") from None
    if key in _FILE_CACHE:
        return _FILE_CACHE[key]
    try:
        data, smap = load_yaml(p)
    except ConfigError as exc:
        raise ValueError(f"in profile {exc}") from None
    try:
        profile = Profile.model_validate(data).compile()
    except ValidationError as exc:
        issues = validation_issues(exc, smap, model=Profile)
        raise ValueError("in profile " + "; ".join(str(i) for i in issues)) from None
    _FILE_CACHE[key] = profile
    return profile
