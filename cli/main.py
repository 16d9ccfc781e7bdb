"""Entry point of the ``posekit`` command: parse, dispatch, turn errors into exit codes.

Exit status: 0 all fine, 1 some inputs failed, 2 a usage or configuration error.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import posekit
from posekit.errors import PosekitError
from posekit_cli import annotate, demo, detect, eval, synth

EXAMPLE = """examples:
  posekit demo
  posekit detect photos/ --camera camera.yaml --tag-size 0.16 --out poses.jsonl
  posekit annotate photos/ --camera camera.yaml --tag-size 0.16 --out-dir annotated/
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
    for module in (detect, annotate, demo, synth, eval):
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
    except PosekitError as exc:
        print(f"posekit {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"posekit {args.command}: interrupted", file=sys.stderr)
        return 130
    return code


if __name__ == "__main__":
    sys.exit(main())
