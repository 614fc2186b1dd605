"""``fleetmesh map merge``: merge ROS map_server maps from the command line.

Exit codes: 0 every input merged; 3 the merged map was written but some inputs
were left out (see the report); 1 an input could not be read or an option is
invalid.

Outputs are checked before any work: ``-o`` (its YAML or the image written beside
it) or ``--report`` naming an input's YAML or image, or each other, is refused, and
their folders are created (an uncreatable folder is refused), so nothing is half
written and no input is overwritten.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2

from fleetmesh.mapmerge.errors import MapMergeError
from fleetmesh.mapmerge.features import DETECTORS
from fleetmesh.mapmerge.fuse import FUSION_RULES
from fleetmesh.mapmerge.grid import image_path_of, load_map, save_map
from fleetmesh.mapmerge.merge import DEFAULT_DETECTOR, merge
from fleetmesh.mapmerge.pair import SCALE_MODES

__all__ = ["EXIT_LEFT_OUT", "add_arguments", "run"]

EXIT_LEFT_OUT = 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``map merge`` options to ``parser``."""
    parser.add_argument("maps", nargs="+", metavar="MAP.yaml", help="input maps (map_server YAML files)")
    parser.add_argument("-o", "--output", required=True, metavar="OUT.yaml", help="merged map to write (YAML + image)")
    parser.add_argument(
        "--report", metavar="REPORT.json", default=None, help="write the merge report as JSON ('-' for stdout)"
    )
    parser.add_argument(
        "--detector", choices=DETECTORS, default=DEFAULT_DETECTOR, help=f"feature detector (default {DEFAULT_DETECTOR})"
    )
    parser.add_argument(
        "--scale",
        choices=SCALE_MODES,
        default="auto",
        help="auto: trust resolutions unless the maps disagree; fixed: rigid at the resolutions' ratio; free: estimate scale",
    )
    parser.add_argument("--rule", choices=FUSION_RULES, default="max", help="fusion rule (default max: occupied wins)")
    parser.add_argument(
        "--format", choices=("pgm", "png"), default="pgm", help="image format of the output (default pgm)"
    )


def _same(p: Path, q: Path) -> bool:
    try:
        return p.resolve() == q.resolve() or (p.exists() and q.exists() and p.samefile(q))
    except OSError:
        return False


def _check_outputs(args: argparse.Namespace) -> str | None:
    """Why the outputs cannot be written as asked (before any work), or None; creates their folders."""
    out_yaml = Path(args.output)
    out_image = out_yaml.with_suffix(f".{args.format}")
    outputs = {"-o": out_yaml, f"the image -o writes ({out_image.name})": out_image}
    if args.report and args.report != "-":
        outputs["--report"] = Path(args.report)
    inputs: list[tuple[str, Path]] = []
    for p in args.maps:
        inputs += [(p, Path(p)), (f"{p}'s image", image_path_of(p))]
    for what, path in outputs.items():
        for name, inp in inputs:
            if _same(path, inp):
                return f"{what} {path} would overwrite the input {name}; write the merged map elsewhere"
    if "--report" in outputs and any(_same(outputs["--report"], q) for q in (out_yaml, out_image)):
        return f"--report {args.report} is the merged map's own file"
    for what, path in outputs.items():
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            return f"{what}: cannot create the folder {path.parent}: {exc.strerror or exc}"
        if path.is_dir():
            return f"{what} {path} is a folder"
    return None


def run(args: argparse.Namespace) -> int:
    """Run ``map merge`` with parsed ``args``; returns the exit code."""

    def error(message: object) -> int:
        print(f"fleetmesh map merge: error: {message}", file=sys.stderr)
        return 1

    if (problem := _check_outputs(args)) is not None:
        return error(problem)
    # a refused input is one line of ours, not OpenCV's warnings about it besides
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    try:
        maps = [load_map(p) for p in args.maps]
        result = merge(maps, detector=args.detector, scale=args.scale, rule=args.rule)
    except MapMergeError as exc:
        return error(exc)
    report = result.report
    assert result.merged is not None
    doc = report.model_dump(mode="json")
    try:
        out = save_map(result.merged, Path(args.output), image_format=args.format)
        if args.report and args.report != "-":
            Path(args.report).write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    except (OSError, MapMergeError) as exc:
        return error(f"cannot write the output: {exc}")
    if args.report == "-":
        print(json.dumps(doc, indent=2))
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
            print(
                f"  {args.maps[place.index]}: x={w.x:.3f} m y={w.y:.3f} m yaw={w.yaw:.4f} rad scale={w.scale:.4f}{tag}",
                file=stream,
            )
    for left in report.left_out:
        print(f"  left out: {args.maps[left.index]}: {left.reason}", file=stream)
    return EXIT_LEFT_OUT if result.left_out else 0
