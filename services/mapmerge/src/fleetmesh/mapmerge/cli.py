"""``fleetmesh map merge``: merge ROS map_server maps from the command line.

Exit codes: 0 every input merged; 3 the merged map was written but some inputs
were left out (see the report); 1 an input could not be read or an option is
invalid.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fleetmesh.mapmerge.errors import MapMergeError
from fleetmesh.mapmerge.features import DETECTORS
from fleetmesh.mapmerge.fuse import FUSION_RULES
from fleetmesh.mapmerge.grid import load_map, save_map
from fleetmesh.mapmerge.merge import DEFAULT_DETECTOR, merge
from fleetmesh.mapmerge.pair import SCALE_MODES

__all__ = ["EXIT_LEFT_OUT", "add_arguments", "run"]

EXIT_LEFT_OUT = 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``map merge`` options to ``parser``."""
    parser.add_argument("maps", nargs="+", metavar="MAP.yaml", help="input maps (map_server YAML files)")
    parser.add_argument("-o", "--output", required=True, metavar="OUT.yaml", help="merged map to write (YAML + image)")
    parser.add_argument("--report", metavar="REPORT.json", default=None, help="write the merge report as JSON ('-' for stdout)")
    parser.add_argument("--detector", choices=DETECTORS, default=DEFAULT_DETECTOR, help=f"feature detector (default {DEFAULT_DETECTOR})")
    parser.add_argument(
        "--scale",
        choices=SCALE_MODES,
        default="auto",
        help="auto: trust resolutions unless the maps disagree; fixed: rigid at the resolutions' ratio; free: estimate scale",
    )
    parser.add_argument("--rule", choices=FUSION_RULES, default="max", help="fusion rule (default max: occupied wins)")
    parser.add_argument("--format", choices=("pgm", "png"), default="pgm", help="image format of the output (default pgm)")


def run(args: argparse.Namespace) -> int:
    """Run ``map merge`` with parsed ``args``; returns the exit code."""
    try:
        maps = [load_map(p) for p in args.maps]
        result = merge(maps, detector=args.detector, scale=args.scale, rule=args.rule)
    except MapMergeError as exc:
        print(f"fleetmesh map merge: error: {exc}", file=sys.stderr)
        return 1
    report = result.report
    assert result.merged is not None
    out = save_map(result.merged, Path(args.output), image_format=args.format)
    doc = report.model_dump(mode="json")
    if args.report == "-":
        print(json.dumps(doc, indent=2))
    elif args.report:
        Path(args.report).write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    stream = sys.stderr if args.report == "-" else sys.stdout
    merged = report.merged
    assert merged is not None
    print(
        f"merged {len(maps) - len(result.left_out)} of {len(maps)} maps into {out} "
        f"({merged.width}x{merged.height} cells at {merged.resolution:g} m) in {report.seconds:.2f} s",
        file=stream,
    )
    for place in report.maps:
        if place.world_transform is not None:
            w = place.world_transform
            tag = " (reference)" if place.reference else ""
            print(f"  {args.maps[place.index]}: x={w.x:.3f} m y={w.y:.3f} m yaw={w.yaw:.4f} rad scale={w.scale:.4f}{tag}", file=stream)
    for left in report.left_out:
        print(f"  left out: {args.maps[left.index]}: {left.reason}", file=stream)
    return EXIT_LEFT_OUT if result.left_out else 0
