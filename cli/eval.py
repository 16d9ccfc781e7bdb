"""``posekit eval``: accuracy of the pipeline on a synthetic folder."""

from __future__ import annotations

import argparse
from typing import Any

from data_synth.report import evaluate_dataset, format_report

EXAMPLE = """example:
  posekit eval synth/easy --backend apriltag --backend aruco --report report/"""


def add_parser(commands: Any) -> None:
    parser = commands.add_parser(
        "eval",
        help="evaluate against synthetic ground truth",
        description="Run the pipeline on DIR/images, match detections to DIR/truth.jsonl and "
        "print recall, corner, rotation and range errors per preset, distance and tilt.",
        epilog=EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("folder", metavar="DIR")
    parser.add_argument(
        "--backend",
        action="append",
        choices=("apriltag", "aruco"),
        help="backend(s) to compare side by side (repeatable; default apriltag, or aruco "
        "for ArUco dictionaries)",
    )
    parser.add_argument(
        "--report", metavar="REPORT_DIR", help="also write report.json and plots there"
    )
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    report = evaluate_dataset(folder=args.folder, backends=args.backend, report_dir=args.report)
    print(format_report(report))
    return 0
