"""``posekit detect``: one record per detection, JSON Lines or CSV."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from posekit.batch import FORMATS, detect_files, format_for
from posekit.errors import UsageError

from .common import add_detector_arguments, detector_config, engine_options

EXAMPLE = """example:
  posekit detect photos/ --camera camera.yaml --tag-size 0.16 --out poses.jsonl
  posekit detect clip.mp4 --every 5 --fov 70 --tag-size 0.1 --format csv --out -
  posekit detect /shared/frames --scheduler tcp://head:8786 --fov 70 --out poses.parquet"""


def add_parser(commands: Any) -> None:
    parser = commands.add_parser(
        "detect",
        help="detect tags and write their poses",
        description="Detect tags in images, folders, globs or videos and write one record per "
        "detection (schema in docs/output.md).",
        epilog=EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_detector_arguments(parser)
    parser.add_argument("--out", default="-", metavar="FILE", help="output file, - for stdout")
    parser.add_argument(
        "--format",
        choices=FORMATS,
        help="record format (default: by --out's suffix: .csv CSV, .parquet Parquet, else JSON "
        "Lines); CSV and Parquet hold detections only. Parquet needs pip install "
        "'posekit[parquet]'",
    )
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    fmt = format_for(args.out, args.format)
    if args.layout and fmt != "jsonl":
        raise UsageError("--layout writes camera records, which need --format jsonl.")
    config = detector_config(args)
    engine = engine_options(args)
    summary = detect_files(
        inputs=args.paths,
        config=config,
        out=args.out,
        fmt=fmt,
        workers=args.workers,
        every=args.every,
        recursive=args.recursive,
        force=args.force,
        quiet=args.quiet,
        **engine,
    )
    if not args.quiet:
        print(f"posekit detect: {summary.line()}", file=sys.stderr)
    return 1 if summary.failures else 0
