"""Egress: the robots a platform may read, re-published to it in its own protocol (work in progress)."""

from __future__ import annotations

from typing import Any

__all__ = ["Egress", "start_egress"]


class Egress:
    """Base class of egress plugins."""

    type_name: str = ""


async def start_egress(gateway: Any) -> list[Any]:
    """Start the egress of every platform that has one; returns them (closed on stop)."""
    return []
