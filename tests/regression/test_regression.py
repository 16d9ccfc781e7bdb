"""The synthetic-data regression suite: posekit against rendered ground truth, per preset.

Every preset of ``data_synth`` is rendered from a seed at test time (no committed images) and
run through the pipeline ``posekit eval`` runs. Its recall and errors must stay within
``thresholds.toml``; see that file for how thresholds are set and tightened.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from data_synth.presets import PRESETS
from posekit import Orientation
from posekit.orientation import angle_between
from tests.regression.measure import CHECKS, load_thresholds, measure

THRESHOLDS = load_thresholds()
#: refine="template" (the whole-tag fit of small tags), on some of the same scenes.
TEMPLATE = load_thresholds("template")


def _measured(preset: str):
    entry = THRESHOLDS[preset]
    return measure(preset, entry["scenes"], entry["seed"])


#: Presets without tags: nothing to be accurate about; tests/test_ghosts.py checks them.
TAGLESS = {name for name, preset in PRESETS.items() if preset.tags == (0, 0)}


def test_every_preset_has_thresholds() -> None:
    assert {"negatives"} == TAGLESS
    assert set(THRESHOLDS) == set(PRESETS) - TAGLESS
    assert set(TEMPLATE) <= set(THRESHOLDS)
    for name, entry in {**THRESHOLDS, **TEMPLATE}.items():
        assert set(CHECKS) <= set(entry), f"{name} lacks {set(CHECKS) - set(entry)}"


@pytest.mark.parametrize("preset", sorted(THRESHOLDS))
def test_truth_abdfgh_reproduce_truth_rotation(preset: str) -> None:
    _, matches = _measured(preset)
    truths = [m.truth for m in matches]
    assert truths
    nose = np.array([t.nose for t in truths])
    side = np.array([t.side for t in truths])
    R_truth = np.array([t.R for t in truths])
    from_points = Orientation.from_points(nose, side)
    np.testing.assert_allclose(from_points.as_matrix(), R_truth, rtol=0, atol=1e-12)
    stored = Orientation.from_abdfgh(np.array([t.abdfgh for t in truths]))
    np.testing.assert_allclose(stored.as_matrix(), R_truth, rtol=0, atol=1e-12)


@pytest.mark.parametrize("preset", sorted(THRESHOLDS))
def test_pipeline_abdfgh_agree_with_solvepnp(preset: str) -> None:
    _, matches = _measured(preset)
    poses = [m.detection.pose for m in matches if m.detection is not None]
    assert poses and all(p is not None for p in poses)
    for pose in poses:
        assert pose is not None
        assert pose.pnp_agreement_deg < 1e-9
        # Recomputed here from the pose, not taken from the pipeline's own figure.
        redo = np.degrees(angle_between(pose.orientation.as_matrix(), pose.tag2cam.R))
        assert redo < 1e-9


def _failures(summary: Any, entry: dict[str, Any]) -> list[str]:
    """The checks of ``CHECKS`` a summary misses, against one entry of thresholds.toml."""
    failures = []
    for key, (attribute, kind) in CHECKS.items():
        value = getattr(summary, attribute)
        limit = entry[key]
        ok = value >= limit if kind == "min" else value <= limit
        if not (ok and np.isfinite(value)):
            failures.append(f"{key}: measured {value:.5g}, threshold {limit}")
    return failures


@pytest.mark.parametrize("preset", sorted(THRESHOLDS))
def test_accuracy_within_thresholds(preset: str) -> None:
    summary, _ = _measured(preset)
    failures = _failures(summary, THRESHOLDS[preset])
    assert not failures, f"preset {preset}: " + "; ".join(failures)


@pytest.mark.parametrize("preset", sorted(TEMPLATE))
def test_template_fit_within_thresholds(preset: str) -> None:
    """``refine="template"`` (``posekit detect --refine template``) on the same scenes."""
    entry = TEMPLATE[preset]
    summary, _ = measure(preset, entry["scenes"], entry["seed"], "template")
    failures = _failures(summary, entry)
    assert not failures, f"template, preset {preset}: " + "; ".join(failures)


@pytest.mark.parametrize("preset", sorted(TEMPLATE))
def test_template_fit_is_never_worse_than_the_edge_fit(preset: str) -> None:
    """Corners no further off than the default's on any preset, in median and in p95."""
    entry = TEMPLATE[preset]
    whole, _ = measure(preset, entry["scenes"], entry["seed"], "template")
    edges, _ = _measured(preset)
    assert whole.tags == edges.tags
    assert whole.corner_median <= edges.corner_median
    assert whole.corner_p95 <= edges.corner_p95
