"""``posekit annotate``: images with outlines, ids and axes, plus their records."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from posekit.batch import annotate_files

from .common import add_detector_arguments, detector_config, engine_options

EXAMPLE = """example:
  posekit annotate photos/ --camera camera.yaml --tag-size 0.16 --out-dir annotated/"""


def add_parser(commands: Any) -> None:
    parser = commands.add_parser(
        "annotate",
        help="draw detections and axes on images",
        description="Write each image with tag outlines, ids, corner 0, frame axes and a pose "
        "label under the same relative path in --out-dir (a video as a video), and the "
        "records in poses.jsonl.",
        epilog=EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_detector_arguments(parser)
    parser.add_argument("--out-dir", required=True, metavar="DIR")
    parser.add_argument(
        "--frames",
        action="store_true",
        help="write a video's annotated frames as PNGs (DIR/<video stem>/frame_NNNNNN.png) "
        "instead of a video DIR/<video stem>.mp4 at the input's frame rate",
    )
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    config = detector_config(args)
    summary = annotate_files(
        inputs=args.paths,
        out_dir=args.out_dir,
        config=config,
        workers=args.workers,
        every=args.every,
        recursive=args.recursive,
        force=args.force,
        quiet=args.quiet,
        frames=args.frames,
        **engine_options(args),
    )
    if not args.quiet:
        print(f"posekit annotate: {summary.line()}; written to {args.out_dir}", file=sys.stderr)
    return 1 if summary.failures else 0
