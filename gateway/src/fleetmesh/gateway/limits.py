"""Motion limits of a robot model: what a command may ask of it, checked once, centrally.

A connector block (one robot model or group) carries ``limits``::

    limits:
      max_speed: 1.2               # m/s, forward or sideways, of a velocity command
      max_angular_speed: 1.0       # rad/s
      max_duration: 2.0            # s, of one velocity command
      area: {x: [-5, 40], y: [-10, 25]}   # metres: where a goal pose may lie

The runtime checks every command against them before the connector sees it
(:meth:`MotionLimits.violation`) and replies ``rejected`` with the reason. The
check walks the action's fields, so an action with several poses (a route)
has each of them checked, and every number is checked finite whatever the
action. A limited quantity given as a text (``{"speed": "5"}``) is refused
while its limit is set. ``area`` checks :class:`~fleetmesh.schemas.Pose` values only, never a custom action's
params named like coordinates (what such a param means is the connector template's; docs/config.md,
"Motion limits", says why that cannot be checked soundly).
"""

from __future__ import annotations

import math
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator

from fleetmesh.schemas import Pose

__all__ = ["Area", "MotionLimits"]

_SPEEDS = frozenset({"linear", "lateral", "speed", "max_speed"})
_ANGULAR_SPEEDS = frozenset({"angular", "angular_speed", "max_angular_speed"})


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class Area(_Strict):
    """A rectangle in the robot's map frame."""

    x: tuple[float, float] = Field(..., description="[min, max] along x, metres.")
    y: tuple[float, float] = Field(..., description="[min, max] along y, metres.")

    @field_validator("x", "y")
    @classmethod
    def _ordered(cls, value: tuple[float, float]) -> tuple[float, float]:
        if value[0] > value[1]:
            raise ValueError(f"[min, max] with min above max: {list(value)}")
        return value


class MotionLimits(_Strict):
    """What a command may ask of one robot model; a limit left out is not checked."""

    max_speed: float | None = Field(None, gt=0, description="Largest forward or sideways speed asked, m/s.")
    max_angular_speed: float | None = Field(None, gt=0, description="Largest yaw rate asked, rad/s.")
    max_duration: float | None = Field(None, gt=0, description="Longest velocity command, seconds.")
    area: Area | None = Field(
        None,
        description="Where a goal pose may lie (every pose of the action), metres; a custom action's params are "
        "not checked against it (docs/config.md says why).",
    )

    def violation(self, action: BaseModel) -> str | None:
        """Why ``action`` is outside these limits (or carries a non-finite number); None when it is within."""
        stack: list[tuple[str, Any]] = [(str(getattr(action, "type", "action")), action)]
        while stack:
            where, value = stack.pop()
            if isinstance(value, Pose):
                why = self._pose(where, value)
                if why:
                    return why
            if isinstance(value, BaseModel):
                stack.extend((f"{where}.{name}", getattr(value, name)) for name in type(value).model_fields)
            elif isinstance(value, dict):
                stack.extend((f"{where}.{k}", v) for k, v in value.items())
            elif isinstance(value, list | tuple):
                stack.extend((f"{where}[{i}]", v) for i, v in enumerate(value))
            elif isinstance(value, float | int) and not isinstance(value, bool):
                why = self._number(where, float(value))
                if why:
                    return why
            elif isinstance(value, str) and (why := self._text(where, value)):
                return why
        return None

    def _text(self, where: str, value: str) -> str | None:
        """A limited quantity given as a text (a custom action's ``{"speed": "5"}``): a template's ``|float``
        would make it a number this check never saw."""
        name = where.rsplit(".", 1)[-1]
        if (
            (name in _SPEEDS and self.max_speed is not None)
            or (name in _ANGULAR_SPEEDS and self.max_angular_speed is not None)
            or (name == "duration" and self.max_duration is not None)
        ):
            return f"{where} is a text ({value[:20]!r}), not a number: a limited quantity must be a number"
        return None

    def _number(self, where: str, value: float) -> str | None:
        name = where.rsplit(".", 1)[-1]
        if not math.isfinite(value):
            return f"{where} is {value}, not a finite number"
        if name in _SPEEDS and self.max_speed is not None and abs(value) > self.max_speed:
            return f"{where} {value:g} m/s is beyond max_speed {self.max_speed:g} m/s"
        if name in _ANGULAR_SPEEDS and self.max_angular_speed is not None and abs(value) > self.max_angular_speed:
            return f"{where} {value:g} rad/s is beyond max_angular_speed {self.max_angular_speed:g} rad/s"
        if name == "duration" and self.max_duration is not None and value > self.max_duration:
            return f"{where} {value:g} s is beyond max_duration {self.max_duration:g} s"
        return None

    def _pose(self, where: str, pose: Pose) -> str | None:
        if self.area is None:
            return None
        for axis, (low, high) in (("x", self.area.x), ("y", self.area.y)):
            value = getattr(pose, axis)
            if not low <= value <= high:  # a NaN is never within
                return f"{where}.{axis} {value:g} m is outside the area's {axis} [{low:g}, {high:g}]"
        return None
