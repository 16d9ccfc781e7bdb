"""``posekit eval``: accuracy of the pipeline on a synthetic folder."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from data_synth.dataset import ROOM_LAYOUT
from data_synth.map_eval import compare_layouts
from data_synth.report import evaluate_dataset, format_report
from posekit.errors import UsageError
from posekit.layout import Layout

EXAMPLE = """examples:
  posekit eval synth/easy --backend apriltag --backend aruco --report report/
  posekit eval synth/room --layout mapped.yaml    # a posekit map of synth/room"""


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
    parser.add_argument(
        "--layout",
        metavar="FILE",
        help="instead: compare this mapped layout (posekit map) with DIR/truth_layout.yaml, "
        "tag errors relative to an origin tag",
    )
    parser.set_defaults(run=run)


def _layout_report(folder: Path, mapped_file: str) -> str:
    truth_file = folder / ROOM_LAYOUT
    if not truth_file.is_file():
        raise UsageError(f"{truth_file}: no such file; is {folder} a room from posekit synth?")
    mapped, truth = Layout.from_file(mapped_file), Layout.from_file(truth_file)
    own, per_origin = compare_layouts(mapped, truth)
    lines = [f"{mapped_file} against {truth_file}: {len(mapped)} tags mapped of {len(truth)}"]
    if own is not None:
        lines.append(
            f"relative to the map's origin {own.origin[0]}:{own.origin[1]}: position RMS "
            f"{1000 * own.position_rms_m:.3f} mm (max {1000 * max(own.position_m.values()):.3f}),"
            f" rotation RMS {own.rotation_rms_deg:.4f} deg; per-axis 2-sigma coverage "
            f"{own.coverage:.3f}"
        )
    positions = [e.position_rms_m for e in per_origin]
    rotations = [e.rotation_rms_deg for e in per_origin]
    lines.append(
        f"median over {len(per_origin)} origins (the most common size): position RMS "
        f"{1000 * float(np.median(positions)):.3f} mm, rotation RMS "
        f"{float(np.median(rotations)):.4f} deg"
    )
    missing = [f"{t.family}:{t.id}" for t in truth if t.key not in mapped]
    if missing:
        lines.append("not mapped: " + ", ".join(missing))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    if args.layout is not None:
        print(_layout_report(Path(args.folder), args.layout))
        return 0
    report = evaluate_dataset(folder=args.folder, backends=args.backend, report_dir=args.report)
    print(format_report(report))
    return 0
