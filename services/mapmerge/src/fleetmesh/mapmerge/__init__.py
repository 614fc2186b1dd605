"""fleetmesh map merging: feature-based merging of occupancy grids.

Load ROS ``map_server`` maps (:func:`load_map`), merge any number of them
(:func:`merge`) or estimate one pair (:func:`estimate_pair`), save the result
(:func:`save_map`). Pixel coordinates are OpenCV's (x = column, y = row, row 0
at the top as in the image file); every transform is a 2x3 matrix between
such pixel coordinates. Errors derive from :class:`MapMergeError`.
"""

from fleetmesh.mapmerge.errors import InvalidMapError, MapFileError, MapMergeError, MergeConfigError
from fleetmesh.mapmerge.grid import (
    GridMap,
    from_occupancy_grid,
    load_map,
    save_map,
    to_occupancy_grid,
)
from fleetmesh.mapmerge.merge import (
    DEFAULT_DETECTOR,
    DETECTORS,
    MergeResult,
    PairEstimate,
    estimate_pair,
    merge,
)
from fleetmesh.mapmerge.pair import SCALE_MODES
from fleetmesh.mapmerge.report import LeftOut, MapPlacement, MergeReport, PairReport, WorldPose

__all__ = [
    "DEFAULT_DETECTOR",
    "DETECTORS",
    "SCALE_MODES",
    "GridMap",
    "InvalidMapError",
    "LeftOut",
    "MapFileError",
    "MapMergeError",
    "MapPlacement",
    "MergeConfigError",
    "MergeReport",
    "MergeResult",
    "PairEstimate",
    "PairReport",
    "WorldPose",
    "estimate_pair",
    "from_occupancy_grid",
    "load_map",
    "merge",
    "save_map",
    "to_occupancy_grid",
]
