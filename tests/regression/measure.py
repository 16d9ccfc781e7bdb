"""The regression suite's measurements, shared by its tests and by a printout for thresholds.

``python -m tests.regression.measure [PRESET...]`` prints each preset's figures in the form of
``thresholds.toml``, to read when a change improves accuracy and the thresholds are tightened.
"""

from __future__ import annotations

import sys
import time
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from data_synth.dataset import dataset_specs
from data_synth.evaluate import Match, Summary, evaluate_rendered
from data_synth.render import TagTruth, render_scene
from posekit.camera import Camera

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10
    import tomli as tomllib

THRESHOLDS = Path(__file__).with_name("thresholds.toml")

#: thresholds.toml key -> (Summary attribute, "max" or "min").
CHECKS = {
    "recall_min": ("recall", "min"),
    "false_positives_max": ("false_positives", "max"),
    "corner_median_px_max": ("corner_median", "max"),
    "corner_p95_px_max": ("corner_p95", "max"),
    "rotation_median_deg_max": ("rotation_median", "max"),
    "rotation_p95_deg_max": ("rotation_p95", "max"),
    "range_median_pct_max": ("range_median", "max"),
    "range_p95_pct_max": ("range_p95", "max"),
    "flips_max": ("flips", "max"),
    "flips_unflagged_max": ("flips_unflagged", "max"),
}


def load_thresholds(table: str = "preset") -> dict[str, dict[str, Any]]:
    """The thresholds of the default pipeline (``table="preset"``), or of ``refine="template"``
    (``table="template"``), per preset."""
    with THRESHOLDS.open("rb") as file:
        entries: dict[str, dict[str, Any]] = tomllib.load(file)[table]
    return entries


#: The detector option each table of thresholds.toml measures.
REFINE = {"preset": "edges", "template": "template"}


@cache
def measure(
    preset: str, scenes: int, seed: int, refine: str = "edges"
) -> tuple[Summary, tuple[Match, ...]]:
    """posekit's pipeline (``refine`` as ``posekit eval --refine`` takes it) on the seeded
    scenes ``posekit synth`` would write."""
    camera, rendered = _rendered(preset, scenes, seed)
    summary, matches = evaluate_rendered(rendered, camera, refine=refine)
    return summary, tuple(matches)


@cache
def _rendered(
    preset: str, scenes: int, seed: int
) -> tuple[Camera, tuple[tuple[npt.NDArray[np.uint8], list[TagTruth]], ...]]:
    """The scenes, rendered once for both tables (rendering is most of a measurement: 19 of
    20 s on ``occluded``), read-only."""
    specs = dataset_specs(preset, scenes, seed)
    rendered = tuple(render_scene(spec) for spec in specs)
    for image, _truth in rendered:
        image.flags.writeable = False
    return specs[0].camera_model(), rendered


def main(names: list[str]) -> None:
    for table_name, refine in REFINE.items():
        table = load_thresholds(table_name)
        _print_table(table_name, table, [n for n in names or list(table) if n in table], refine)


def _print_table(
    table_name: str, table: dict[str, dict[str, Any]], names: list[str], refine: str
) -> None:
    for name in names:
        entry = table[name]
        start = time.perf_counter()
        summary, _ = measure(name, entry["scenes"], entry["seed"], refine)
        print(f"[{table_name}.{name}]  # measured, {time.perf_counter() - start:.1f} s")
        print(f"scenes = {entry['scenes']}\nseed = {entry['seed']}\ntags = {summary.tags}")
        for key, (attribute, _) in CHECKS.items():
            print(f"# {key} measured {getattr(summary, attribute):.5g}")
        print(f"# pnp agreement max {summary.agreement_max:.3g} deg\n")


if __name__ == "__main__":
    main(sys.argv[1:])
