"""Entry point of the ``posekit`` command: dispatch to one module per command."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import posekit
from posekit_cli import demo


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="posekit",
        description="Camera pose from AprilTag and ArUco markers.",
        epilog="Example: posekit demo --out-dir demo-out",
    )
    parser.add_argument("--version", action="version", version=f"posekit {posekit.__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    demo.add_parser(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    code: int = args.run(args)
    return code


if __name__ == "__main__":
    sys.exit(main())
