"""``posekit synth``: render a synthetic dataset with ground truth."""

from __future__ import annotations

import argparse
from typing import Any

from data_synth.dataset import write_dataset, write_room, write_sequence
from data_synth.presets import PRESETS
from data_synth.sequence import SEQUENCES
from posekit.errors import UsageError

EXAMPLE = """examples:
  posekit synth --out synth/easy --preset easy --scenes 50 --seed 1
  posekit synth --out synth/drift --sequence drift --frames 300
  posekit synth --out synth/room --room --views 300"""


def add_parser(commands: Any) -> None:
    parser = commands.add_parser(
        "synth",
        help="render scenes with ground truth",
        description="Render scenes of a preset into OUT/images, OUT/camera.yaml and "
        "OUT/truth.jsonl (docs/output.md). Presets: "
        + ", ".join(f"{k} ({v.description})" for k, v in PRESETS.items())
        + ". Or, with --sequence, the frames of one tag moving (truth per frame): "
        + ", ".join(SEQUENCES)
        + " (data_synth/sequence.py). Or, with --room, a walk through a room of 32 tags "
        "(data_synth/room.py), its true layout in OUT/truth_layout.yaml, for posekit map.",
        epilog=EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", required=True, metavar="DIR")
    parser.add_argument("--preset", default="standard", metavar="NAME")
    parser.add_argument("--scenes", type=int, default=20, metavar="N")
    parser.add_argument("--seed", type=int, default=0, metavar="S")
    parser.add_argument(
        "--sequence", choices=tuple(SEQUENCES), help="render a frame sequence instead of scenes"
    )
    parser.add_argument("--frames", type=int, default=200, metavar="N", help="with --sequence")
    parser.add_argument(
        "--room", action="store_true", help="render a walk through a room instead of scenes"
    )
    parser.add_argument("--views", type=int, default=300, metavar="N", help="with --room")
    parser.add_argument(
        "--walk-seed", type=int, metavar="S", help="with --room: another walk, the same room"
    )
    parser.add_argument("--force", action="store_true", help="overwrite existing output")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    if args.room:
        if args.sequence is not None:
            raise UsageError("--room and --sequence: expected one of them, got both.")
        path = write_room(
            out=args.out,
            views=args.views,
            seed=args.seed,
            walk_seed=args.walk_seed,
            force=args.force,
        )
        print(f"posekit synth: {args.views} views of a room written; truth in {path}")
        return 0
    if args.sequence is not None:
        path = write_sequence(
            out=args.out, kind=args.sequence, frames=args.frames, seed=args.seed, force=args.force
        )
        print(f"posekit synth: {args.frames} '{args.sequence}' frames written; truth in {path}")
        return 0
    path = write_dataset(
        out=args.out, preset=args.preset, scenes=args.scenes, seed=args.seed, force=args.force
    )
    print(f"posekit synth: {args.scenes} '{args.preset}' scenes written; truth in {path}")
    return 0
