"""``posekit demo``: the README's main-job command."""

from __future__ import annotations

import argparse
from typing import Any

from data_synth.demo import run_demo

EXAMPLE = """example:
  posekit demo --out-dir demo-out"""


def add_parser(commands: Any) -> None:
    parser = commands.add_parser(
        "demo",
        help="generate a synthetic set, annotate it and evaluate it",
        description="Generate a small synthetic dataset (data_synth), annotate it, evaluate "
        "it against its ground truth and print where the results are.",
        epilog=EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out-dir", default="demo-out", metavar="DIR")
    parser.add_argument("--scenes", type=int, default=12, metavar="N")
    parser.add_argument("--workers", type=int, metavar="N")
    parser.add_argument("--force", action="store_true", help="overwrite existing output")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    result = run_demo(
        out_dir=args.out_dir, scenes=args.scenes, workers=args.workers, force=args.force
    )
    print(result.text())
    return 0
