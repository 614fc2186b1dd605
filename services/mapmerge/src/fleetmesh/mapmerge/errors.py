"""Errors raised by :mod:`fleetmesh.mapmerge`.

Every error the package raises on purpose derives from one root::

    MapMergeError                 root: catch this to catch them all
    ├── MapFileError              a map file (YAML or image) is missing or malformed;
    │                             the message names the file
    ├── InvalidMapError           a GridMap (or OccupancyGrid) holds impossible contents
    └── MergeConfigError          an unknown detector, scale mode or fusion rule

A merge that finds no overlap is *not* an error: it is reported in
:class:`~fleetmesh.mapmerge.report.MergeReport` (``left_out``).
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["InvalidMapError", "MapFileError", "MapMergeError", "MergeConfigError"]


class MapMergeError(Exception):
    """Root of every error raised by the map-merging package."""


class MapFileError(MapMergeError):
    """A map file is missing, unreadable or malformed; ``path`` names it."""

    def __init__(self, path: str | Path, message: str) -> None:
        self.path = Path(path)
        super().__init__(f"{self.path}: {message}")


class InvalidMapError(MapMergeError, ValueError):
    """A grid's contents are impossible (wrong shape, dtype, values or resolution)."""


class MergeConfigError(MapMergeError, ValueError):
    """An option names something that does not exist (detector, scale mode, rule)."""
