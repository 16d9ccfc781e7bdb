"""``posekit synth``: render a synthetic dataset with ground truth."""

from __future__ import annotations

import argparse
from typing import Any

from data_synth.dataset import write_dataset
from data_synth.presets import PRESETS

EXAMPLE = """example:
  posekit synth --out synth/easy --preset easy --scenes 50 --seed 1"""


def add_parser(commands: Any) -> None:
    parser = commands.add_parser(
        "synth",
        help="render scenes with ground truth",
        description="Render scenes of a preset into OUT/images, OUT/camera.yaml and "
        "OUT/truth.jsonl (docs/output.md). Presets: "
        + ", ".join(f"{k} ({v.description})" for k, v in PRESETS.items()),
        epilog=EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", required=True, metavar="DIR")
    parser.add_argument("--preset", default="standard", metavar="NAME")
    parser.add_argument("--scenes", type=int, default=20, metavar="N")
    parser.add_argument("--seed", type=int, default=0, metavar="S")
    parser.add_argument("--force", action="store_true", help="overwrite existing output")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    path = write_dataset(
        out=args.out, preset=args.preset, scenes=args.scenes, seed=args.seed, force=args.force
    )
    print(f"posekit synth: {args.scenes} '{args.preset}' scenes written; truth in {path}")
    return 0
