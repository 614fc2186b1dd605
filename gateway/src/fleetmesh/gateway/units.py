"""Unit conversions shared by the mapping (vendor unit to SI) and templates (SI to vendor unit).

Each unit names the factor that turns a value *in that unit* into its SI
counterpart, and the SI symbol it becomes. ``fraction`` (0-1) becomes percent,
the schema's unit for battery charge.
"""

from __future__ import annotations

import math
from typing import NamedTuple


class Unit(NamedTuple):
    factor: float
    si: str


UNITS: dict[str, Unit] = {
    "m": Unit(1.0, "m"),
    "cm": Unit(0.01, "m"),
    "mm": Unit(0.001, "m"),
    "km": Unit(1000.0, "m"),
    "rad": Unit(1.0, "rad"),
    "deg": Unit(math.pi / 180.0, "rad"),
    "centideg": Unit(math.pi / 18000.0, "rad"),
    "mrad": Unit(0.001, "rad"),
    "m/s": Unit(1.0, "m/s"),
    "mm/s": Unit(0.001, "m/s"),
    "cm/s": Unit(0.01, "m/s"),
    "km/h": Unit(1000.0 / 3600.0, "m/s"),
    "rad/s": Unit(1.0, "rad/s"),
    "deg/s": Unit(math.pi / 180.0, "rad/s"),
    "s": Unit(1.0, "s"),
    "ms": Unit(0.001, "s"),
    "min": Unit(60.0, "s"),
    "V": Unit(1.0, "V"),
    "mV": Unit(0.001, "V"),
    "percent": Unit(1.0, "%"),
    "%": Unit(1.0, "%"),
    "fraction": Unit(100.0, "%"),
    "permille": Unit(0.1, "%"),
    "tenths": Unit(0.1, ""),
    "hundredths": Unit(0.01, ""),
}
"""Known units: name -> (factor to SI, SI symbol)."""


def to_si(value: float, unit: str) -> float:
    """Convert ``value`` from ``unit`` to SI."""
    return value * UNITS[unit].factor


def from_si(value: float, unit: str) -> float:
    """Convert an SI ``value`` to ``unit``."""
    return value / UNITS[unit].factor


def check_unit(unit: str) -> str:
    """Return ``unit`` if known, else raise ValueError listing the known ones."""
    if unit not in UNITS:
        raise ValueError(f"unknown unit {unit!r}; known: {', '.join(UNITS)}")
    return unit
