"""``posekit map``: a tag layout from photos, tags and cameras solved jointly."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from posekit.batch import map_files
from posekit.errors import UsageError
from posekit.layout import Layout, TagKey
from posekit.mapping import SOLVERS

from .common import add_detector_arguments, detector_config, engine_options

EXAMPLE = """examples:
  posekit map walk/ --camera camera.yaml --tag-size 0.16 --origin tag36h11:0 --out layout.yaml
  posekit map walk.mp4 --every 5 --camera camera.yaml --sizes sizes.yaml \\
      --layout known.yaml --out layout.yaml --report map-report/"""


def add_parser(commands: Any) -> None:
    parser = commands.add_parser(
        "map",
        help="map tag positions from photos",
        description="Detect the tags in images, folders or videos and solve every tag's pose "
        "in the frame of one origin tag (or of a partial --layout, whose tags stay fixed), "
        "with the cameras' poses, in one bundle adjustment; write the layout that --layout "
        "and locate_camera read (docs/layouts.md, 'Mapping').",
        epilog=EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_detector_arguments(parser)
    parser.add_argument(
        "--origin",
        metavar="FAMILY:ID",
        help="the tag whose frame is the world's (x right and y up on its face, z out)",
    )
    parser.add_argument("--out", required=True, metavar="FILE", help="the layout (YAML)")
    parser.add_argument(
        "--solver",
        choices=SOLVERS,
        default="lm",
        help="the bundle adjustment: posekit's Levenberg-Marquardt with the cameras "
        "eliminated (default), or scipy.optimize.least_squares with the cameras projected "
        "out (the same optimum, about 5x slower to solve)",
    )
    parser.add_argument(
        "--report",
        metavar="DIR",
        help="also write DIR/tags.csv (sightings, sigma, residual per tag) and DIR/map.png "
        "(tags and camera path; needs posekit[plot]), and print the table",
    )
    parser.set_defaults(run=run)


def _origin(text: str) -> TagKey:
    family, sep, number = text.rpartition(":")
    try:
        if not sep or not family:
            raise ValueError(text)
        return family, int(number)
    except ValueError:
        raise UsageError(f"--origin: expected FAMILY:ID (tag36h11:0), got {text!r}.") from None


def run(args: argparse.Namespace) -> int:
    if args.camera is None:
        raise UsageError("posekit map needs a calibrated camera: pass --camera FILE.")
    if args.origin is None and args.layout is None:
        raise UsageError("expected --origin FAMILY:ID or a partial --layout, got neither.")
    origin = _origin(args.origin) if args.origin is not None else None
    fixed = Layout.from_file(args.layout) if args.layout is not None else None
    config = detector_config(args)
    if origin is not None and config.tag_sizes is None and config.tag_size is None:
        raise UsageError("posekit map needs the tags' sizes: pass --tag-size or --sizes.")
    solution, summary = map_files(
        inputs=args.paths,
        config=config,
        out=args.out,
        origin=origin,
        fixed=fixed,
        workers=args.workers,
        every=args.every,
        recursive=args.recursive,
        force=args.force,
        quiet=args.quiet,
        solver=args.solver,
        **engine_options(args),
    )
    for group in solution.groups:
        names = ", ".join(f"{f}:{i}" for f, i in group)
        print(f"warning: not connected to the origin, not mapped: {names}", file=sys.stderr)
    if args.report is not None:
        from posekit.map_report import write_report

        print(write_report(solution, Path(args.report)))
    if not args.quiet:
        print(
            f"posekit map: {summary.images} images, {len(solution.layout)} tags mapped "
            f"(chi-square per degree of freedom {solution.chi2_dof:.2f}), "
            f"{len(solution.groups)} groups not connected; written to {args.out}",
            file=sys.stderr,
        )
    return 1 if summary.failures else 0
