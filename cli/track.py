"""``posekit track``: ``detect``'s records with each tag's pose resolved over time."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from posekit.batch import FORMATS, format_for, track_files
from posekit.errors import UsageError
from posekit.track import LAG_S
from posekit.video import DEFAULT_FPS

from .common import add_detector_arguments, detector_config, engine_options

EXAMPLE = """examples:
  posekit track clip.mp4 --camera camera.yaml --tag-size 0.16 --out poses.jsonl
  posekit track frames/ --fps 60 --fov 70 --tag-size 0.1 --smooth --annotate tracked/
  posekit track 0 --camera webcam.yaml --tag-size 0.16 --annotate live/ --max-frames 900"""


def add_parser(commands: Any) -> None:
    parser = commands.add_parser(
        "track",
        help="detect tags in a video, a frame folder or a camera, poses resolved over time",
        description="As posekit detect, for a video file, a folder of frames (one sequence, "
        "name order) or a live source (a camera index such as 0, or a stream URL, read "
        "through cv2.VideoCapture). Each tag's two pose solutions are weighed over its recent "
        "sightings and the one they agree on is written (pose.resolved_by: track); every "
        "sighting is kept. Records carry time_s (docs/conventions.md, 'Tracking').",
        epilog=EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_detector_arguments(parser)
    parser.add_argument("--out", default="-", metavar="FILE", help="output file, - for stdout")
    parser.add_argument(
        "--format",
        choices=FORMATS,
        help="record format (default: by --out's suffix, else JSON Lines), as for detect",
    )
    parser.add_argument(
        "--fps",
        type=float,
        metavar="HZ",
        help=f"frame rate of a folder of frames, for time_s (default {DEFAULT_FPS:g}); videos "
        "and live sources have their own timestamps",
    )
    parser.add_argument(
        "--smooth",
        nargs="?",
        type=float,
        const=1.5,
        metavar="SECONDS",
        help="write a constant-velocity fit of each tag's pose over the last SECONDS (1.5 if "
        "not given) instead of the frame's own: less jitter, no lag at constant velocity, a "
        "lag of about acceleration x SECONDS^2 / 12 otherwise. Off by default",
    )
    parser.add_argument(
        "--max-gap",
        type=float,
        default=1.0,
        metavar="SECONDS",
        help="a tag unseen for longer starts a new track (default 1)",
    )
    parser.add_argument(
        "--lag",
        type=float,
        metavar="SECONDS",
        help=f"hold each frame until SECONDS of later frames have voted on its tags' "
        f"solutions (default {LAG_S:g} for videos and folders, 0 for live sources: "
        "later sightings leave about a fifth of the wrong choices on far, near-frontal tags)",
    )
    parser.add_argument(
        "--annotate",
        metavar="DIR",
        help="draw the tracked poses: videos and live sources as DIR/<name>.mp4, images as PNGs",
    )
    parser.add_argument(
        "--frames", action="store_true", help="with --annotate: PNG frames instead of a video"
    )
    parser.add_argument(
        "--max-frames", type=int, metavar="N", help="stop a live source after N frames"
    )
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    fmt = format_for(args.out, args.format)
    if args.layout and fmt != "jsonl":
        raise UsageError("--layout writes camera records, which need --format jsonl.")
    if args.fps is not None and not args.fps > 0:
        raise UsageError(f"--fps: expected a frame rate > 0, got {args.fps:g}.")
    if args.smooth is not None and not args.smooth > 0:
        raise UsageError(f"--smooth: expected seconds > 0, got {args.smooth:g}.")
    if not args.max_gap >= 0:
        raise UsageError(f"--max-gap: expected seconds >= 0, got {args.max_gap:g}.")
    if args.lag is not None and not args.lag >= 0:
        raise UsageError(f"--lag: expected seconds >= 0, got {args.lag:g}.")
    if args.max_frames is not None and args.max_frames < 1:
        raise UsageError(f"--max-frames: expected an integer >= 1, got {args.max_frames}.")
    if args.frames and args.annotate is None:
        raise UsageError("--frames applies to --annotate only.")
    summary = track_files(
        inputs=args.paths,
        config=detector_config(args),
        out=args.out,
        fmt=fmt,
        fps=args.fps,
        smooth=args.smooth,
        max_gap_s=args.max_gap,
        lag_s=args.lag,
        annotate_dir=args.annotate,
        frames=args.frames,
        max_frames=args.max_frames,
        workers=args.workers,
        every=args.every,
        recursive=args.recursive,
        force=args.force,
        quiet=args.quiet,
        **engine_options(args),
    )
    if not args.quiet:
        print(f"posekit track: {summary.line()}", file=sys.stderr)
    return 1 if summary.failures else 0
