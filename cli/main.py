"""Entry point of the ``posekit`` command: parse, dispatch, turn errors into exit codes.

Exit status: 0 all fine, 1 some inputs failed, 2 a usage or configuration error.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

import posekit
from posekit.errors import OutputExistsError, PosekitError

from . import annotate, demo, detect, eval, map, synth, track

EXAMPLE = """examples:
  posekit demo
  posekit detect photos/ --camera camera.yaml --tag-size 0.16 --out poses.jsonl
  posekit track clip.mp4 --camera camera.yaml --tag-size 0.16 --out tracked.jsonl
  posekit annotate photos/ --camera camera.yaml --tag-size 0.16 --out-dir annotated/
  posekit map walk/ --camera camera.yaml --tag-size 0.16 --origin tag36h11:0 --out layout.yaml
  posekit synth --out synth/easy --preset easy --scenes 50
  posekit eval synth/easy"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="posekit",
        description="Camera pose from AprilTag and ArUco markers.",
        epilog=EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"posekit {posekit.__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in (detect, track, annotate, map, demo, synth, eval):
        module.add_parser(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        code: int = args.run(args)
        sys.stdout.flush()
    except OutputExistsError as exc:
        message = f"{exc} Pass --force to overwrite it."
        print(f"posekit {args.command}: error: {message}", file=sys.stderr)
        return 2
    except PosekitError as exc:
        print(f"posekit {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"posekit {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (``posekit detect ... | head``): stop quietly, as `yes | head`
        # does. Point stdout at devnull so that Python's own flush at exit cannot fail again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141  # 128 + SIGPIPE, what a shell reports for a process ended by a closed pipe
    return code


if __name__ == "__main__":
    sys.exit(main())
