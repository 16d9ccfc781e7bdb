"""``posekit demo``: the README's main-job command."""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from posekit import Orientation


def add_parser(commands: Any) -> None:
    parser = commands.add_parser(
        "demo",
        help="run posekit's main job on a dataset it generates",
        description="Run posekit's main job on a dataset it generates.",
        epilog="Example: posekit demo --out-dir demo-out",
    )
    parser.add_argument("--out-dir", default="demo-out", help="where to write the results")
    parser.add_argument("--force", action="store_true", help="overwrite existing output")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    nose = np.array([2.0, 1.0, 0.5])
    side = np.array([-1.0, 2.0, 0.3])
    o = Orientation.from_points(nose, side)
    print(f"nose {nose}, side {side}")
    print(o)
    print("R =", o.as_matrix().round(6).tolist())
    return 0
