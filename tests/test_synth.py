"""data_synth: exact ground truth, determinism, presets, and the synth/eval commands."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import posekit
from data_synth.dataset import dataset_specs, read_truth, write_dataset
from data_synth.evaluate import evaluate_scenes
from data_synth.presets import PRESETS, make_scene
from data_synth.render import TagTruth, render_scene
from data_synth.spec import CameraSpec, SceneSpec, TagSpec
from posekit.errors import PosekitError
from tests.conftest import tag_spec

FACING = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))  # tag up = image up


def posekit_cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "posekit_cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


def test_rendered_edges_lie_on_the_truth_corners() -> None:
    """An independent sub-pixel fit of the black square's four sides against the truth.

    With a flat background, no blur or noise, the dark fraction summed across an edge is the
    dark length inside those pixels (pixel j covers [j - 0.5, j + 0.5]): the edge position
    follows exactly, to the 8-bit quantisation. Half a texel of slip would show as 0.5 px.
    """
    tag = TagSpec("tag36h11", 3, 0.16, FACING, (0.01234, -0.00711, 1.0))
    spec = SceneSpec(640, 480, CameraSpec(900.0, 900.0, 319.5, 239.5), (tag,), background="flat")
    image, (truth,) = render_scene(spec)
    dark = (spec.white - image.astype(np.float64)) / (spec.white - spec.black)
    c = truth.corners
    left, right, top, bottom = c[0, 0], c[1, 0], c[0, 1], c[3, 1]
    assert np.allclose([c[3, 0], c[2, 0], c[1, 1], c[2, 1]], [left, right, top, bottom])
    cell = (right - left) / 8
    inner = np.arange(int(np.ceil(top + 2 * cell)), int(np.floor(bottom - 2 * cell)))
    across = np.arange(int(np.ceil(left + 2 * cell)), int(np.floor(right - 2 * cell)))

    def rising(profile: np.ndarray, edge: float) -> np.ndarray:
        """Edge position from white (before) to black (after) along increasing coordinate."""
        lo, hi = int(np.floor(edge)) - 2, int(np.floor(edge + cell / 2))
        return hi + 0.5 - profile[..., lo : hi + 1].sum(-1)

    def falling(profile: np.ndarray, edge: float) -> np.ndarray:
        lo, hi = int(np.ceil(edge - cell / 2)), int(np.ceil(edge)) + 2
        return lo - 0.5 + profile[..., lo : hi + 1].sum(-1)

    found = {
        "left": rising(dark[inner], left) - left,
        "right": falling(dark[inner], right) - right,
        "top": rising(dark[:, across].T, top) - top,
        "bottom": falling(dark[:, across].T, bottom) - bottom,
    }
    for side, error in found.items():
        assert np.abs(error).max() < 0.005, f"{side} edge off by {np.abs(error).max():.4f} px"
    # Corners lie on pixel edges in general, not on pixel centres: not integer-aligned here.
    assert np.abs(c - np.round(c)).max() > 0.05


def test_truth_carries_corners_in_posekit_order_and_the_points() -> None:
    tag = TagSpec("tag36h11", 3, 0.16, FACING, (0.0, 0.0, 1.0))
    spec = SceneSpec(640, 480, CameraSpec(900.0, 900.0, 319.5, 239.5), (tag,), background="flat")
    _, (truth,) = render_scene(spec)
    top_left, top_right, bottom_right, bottom_left = truth.corners
    assert top_left[0] < top_right[0] and top_left[1] < bottom_left[1]
    np.testing.assert_allclose(bottom_right, [top_right[0], bottom_left[1]])
    np.testing.assert_allclose(truth.nose, [0.08, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(truth.side, [0.0, -0.08, 0.0], atol=1e-15)
    assert truth.visible_fraction == 1.0


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_synth_is_deterministic_for_a_seed(preset: str, tmp_path: Path) -> None:
    for run in ("one", "two"):
        write_dataset(out=tmp_path / run, preset=preset, scenes=1, seed=5)
    files = sorted(p.relative_to(tmp_path / "one") for p in (tmp_path / "one").rglob("*.*"))
    assert len(files) == 3  # camera.yaml, truth.jsonl, one image
    for name in files:
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes()
    other, _ = render_scene(make_scene(preset, 6))
    first, _ = render_scene(make_scene(preset, 5))
    assert not np.array_equal(first, other)


def test_scene_spec_round_trips_through_json() -> None:
    spec = make_scene("occluded", 3)
    again = SceneSpec.from_dict(json.loads(spec.to_json()))
    assert again == spec
    assert np.array_equal(render_scene(again)[0], render_scene(spec)[0])


def test_presets_span_what_they_promise() -> None:
    def tags(preset: str, n: int = 6) -> list:
        return [t for i in range(n) for t in render_scene(make_scene(preset, i))[1]]

    far = tags("far")
    sides = [np.linalg.norm(t.corners[1] - t.corners[0]) for t in far]
    assert min(sides) < 25 and max(sides) < 60
    assert all(len(render_scene(make_scene("crowded", i))[1]) >= 30 for i in range(2))
    for t in tags("oblique", 4):
        to_camera = -t.t / np.linalg.norm(t.t)
        tilt = np.degrees(np.arccos(t.R[:, 2] @ to_camera))
        assert 59.0 < tilt < 81.0
    assert make_scene("fisheye", 0).camera.model == "fisheye"
    assert any(t.visible_fraction < 1.0 for t in tags("occluded"))


def _preset_sides(preset: str) -> tuple[list[SceneSpec], list[TagTruth], float, float]:
    """12 scenes of a preset, their tags, and the 5th and 95th percentiles of the tags' mean
    side (px)."""
    specs = [make_scene(preset, i) for i in range(12)]
    truths = [t for spec in specs for t in render_scene(spec)[1]]
    sides = [
        np.linalg.norm(t.corners - np.roll(t.corners, 1, axis=0), axis=1).mean() for t in truths
    ]
    low, high = np.percentile(sides, [5, 95])
    return specs, truths, float(low), float(high)


def test_small_preset_looks_like_the_photos_posekit_loses_tags_on() -> None:
    """Mean sides about 15-60 px (5th to 95th percentile), tilt up to 70 deg, about half the
    contrast of `standard`, a lighting ramp and JPEG quality 80."""
    specs, truths, low, high = _preset_sides("small")
    assert 12.0 < low < 18.0 and 45.0 < high < 62.0
    tilts = [np.degrees(np.arccos(t.R[:, 2] @ (-t.t / np.linalg.norm(t.t)))) for t in truths]
    assert max(tilts) > 50.0 and max(tilts) <= 70.0 + 1e-9
    standard = make_scene("standard", 0)
    for spec in specs:
        assert 0.4 < (spec.white - spec.black) / (standard.white - standard.black) < 0.6
        assert spec.jpeg_quality == 80 and spec.lighting_gradient >= 0.3


def test_sharpening_puts_halos_on_both_sides_of_a_step() -> None:
    """``SceneSpec.sharpen``: across a fronto tag's outer edge (flat 128 background, white
    quiet zone, black border) the unsharp mask overshoots the white and undershoots the black,
    each by about 0.085 ``sharpen`` of the step, and leaves the plateaus where they were."""
    tag = tag_spec(distance=1.0, tilt_deg=(0.0, 0.0), spin_deg=0.0)
    rows = {}
    for amount in (0.0, 1.5):
        spec = SceneSpec(
            640, 480, CameraSpec(900.0, 900.0, 319.5, 239.5), (tag,), seed=1,
            background="flat", blur_sigma=0.5, sharpen=amount, blur_first=True,
            black=60.0, white=180.0,
        )  # fmt: skip
        image, truths = render_scene(spec)
        left = int(np.floor(truths[0].corners[:, 0].min()))
        rows[amount] = image[240, left - 25 : left + 8].astype(float)
    plain, sharp = rows[0.0], rows[1.5]
    assert plain.max() == 180.0 and plain.min() == 60.0  # no halo without it
    overshoot, undershoot = (sharp.max() - 180.0) / 120.0, (60.0 - sharp.min()) / 120.0
    assert 0.1 < overshoot < 0.16 and 0.1 < undershoot < 0.16
    assert sharp[0] == 128.0 and sharp[-1] == 60.0  # the plateaus


def test_photo_preset_looks_like_the_shared_real_photos() -> None:
    """Mean sides 13-40 px (5th to 95th percentile), as the aprilrobotics and duckietown
    photos' tags; a sharp lens blur (0.4-0.7 px, before the pixels integrate), the camera's
    sharpening, JPEG quality 75-90."""
    specs, _truths, low, high = _preset_sides("photo")
    assert 11.0 < low < 16.0 and 34.0 < high < 45.0
    for spec in specs:
        assert spec.blur_first and 0.4 <= spec.blur_sigma <= 0.7
        assert 0.5 <= spec.sharpen <= 2.0
        assert spec.jpeg_quality is not None and 75 <= spec.jpeg_quality <= 90
    assert make_scene("standard", 0).sharpen == 0.0 and not make_scene("standard", 0).blur_first


def test_synth_then_eval_report_matches_the_library(tmp_path: Path) -> None:
    data, report = tmp_path / "data", tmp_path / "report"
    made = posekit_cli(
        "synth", "--out", str(data), "--preset", "standard", "--scenes", "4", "--seed", "3"
    )
    assert made.returncode == 0, made.stderr
    assert sorted(p.name for p in data.iterdir()) == ["camera.yaml", "images", "truth.jsonl"]
    evaluated = posekit_cli("eval", str(data), "--report", str(report))
    assert evaluated.returncode == 0, evaluated.stderr
    assert "apriltag  all" in evaluated.stdout and "tilt 0-20 deg" in evaluated.stdout
    written = json.loads((report / "report.json").read_text())["backends"]["apriltag"]
    for plot in ("rotation_vs_distance.png", "rotation_vs_tilt.png", "rotation_histogram.png"):
        assert (report / plot).stat().st_size > 1000
    # The same scenes through the library, in memory: the figures must be the report's.
    summary, _ = evaluate_scenes(dataset_specs("standard", 4, 3))
    expected = summary.as_dict()
    for key in ("tags", "detected", "false_positives", "flips"):
        assert written["overall"][key] == expected[key], key
    for key in (
        "recall",
        "corner_median_px",
        "corner_p95_px",
        "rotation_median_deg",
        "range_median_pct",
        "range_p95_pct",
    ):
        assert written["overall"][key] == pytest.approx(expected[key], rel=1e-12), key
    assert written["overall"]["pnp_agreement_max_deg"] < 1e-9
    assert len(read_truth(data)) == 4


def test_eval_compares_backends_side_by_side(tmp_path: Path) -> None:
    write_dataset(out=tmp_path, preset="easy", scenes=2, seed=1)
    done = posekit_cli("eval", str(tmp_path), "--backend", "apriltag", "--backend", "aruco")
    assert done.returncode == 0, done.stderr
    assert "apriltag  all" in done.stdout and "aruco     all" in done.stdout


def _one_line_error(done: subprocess.CompletedProcess[str]) -> str:
    assert done.returncode == 2
    assert "Traceback" not in done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    return lines[0]


def test_unknown_preset_is_a_one_line_error(tmp_path: Path) -> None:
    line = _one_line_error(posekit_cli("synth", "--out", str(tmp_path), "--preset", "nope"))
    assert "preset" in line and "'nope'" in line and "easy" in line


def test_folder_without_truth_is_a_one_line_error(tmp_path: Path) -> None:
    line = _one_line_error(posekit_cli("eval", str(tmp_path)))
    assert str(tmp_path / "truth.jsonl") in line


@pytest.mark.parametrize(
    ("line", "reason"),
    [
        ("{not json", "not valid JSON"),
        ('{"image": "images/a.png"}', "expected an object with 'image' and 'tags'"),
        ('{"image": "images/a.png", "tags": [{"family": "tag36h11"}]}', "a tag does not parse"),
    ],
)
def test_truth_line_that_does_not_parse_names_file_and_line(
    tmp_path: Path, line: str, reason: str
) -> None:
    write_dataset(out=tmp_path, preset="easy", scenes=2, seed=1)
    truth = tmp_path / "truth.jsonl"
    good = truth.read_text().splitlines()
    truth.write_text("\n".join([good[0], line, good[1]]) + "\n")
    with pytest.raises(PosekitError, match=f"truth.jsonl:2: {reason}"):
        read_truth(tmp_path)
    message = _one_line_error(posekit_cli("eval", str(tmp_path)))
    assert f"{truth}:2: {reason}" in message


def test_existing_dataset_is_not_overwritten_without_force(tmp_path: Path) -> None:
    write_dataset(out=tmp_path, preset="easy", scenes=1, seed=1)
    line = _one_line_error(posekit_cli("synth", "--out", str(tmp_path), "--preset", "easy"))
    assert "--force" in line
    assert (
        posekit_cli(
            "synth", "--out", str(tmp_path), "--preset", "easy", "--scenes", "1", "--force"
        ).returncode
        == 0
    )


def test_sequences_follow_their_trajectories() -> None:
    from data_synth.sequence import sequence_specs

    def truths(kind: str, frames: int = 40) -> list:
        return [render_scene(spec)[1] for spec in sequence_specs(kind, frames, seed=2)]

    def tilt(t: Any) -> float:
        return float(np.degrees(np.arccos(t.R[:, 2] @ (-t.t / np.linalg.norm(t.t)))))

    drift = [t for frame in truths("drift") for t in frame]
    assert len(drift) == 40
    assert all(4.0 <= np.linalg.norm(t.t) <= 5.6 and tilt(t) <= 10.0 for t in drift)
    turn = [t for frame in truths("turn") for t in frame]
    assert min(tilt(t) for t in turn) < 5.0 and max(tilt(t) for t in turn) > 30.0
    static = [t for frame in truths("static", 5) for t in frame]
    assert all(np.array_equal(t.corners, static[0].corners) for t in static)
    reenter = [len(frame) for frame in truths("reenter")]
    assert reenter[0] == reenter[-1] == 1 and 0 in reenter  # leaves the view, comes back


def test_a_drifting_far_tag_flips_per_frame_and_every_flip_is_flagged() -> None:
    """The case a tracker must fix: single frames pick the wrong solution often."""
    from data_synth.sequence import sequence_specs

    specs = sequence_specs("drift", 120, seed=1)
    summary, _ = evaluate_scenes(specs)
    assert summary.recall == 1.0
    assert summary.flips >= 0.1 * summary.tags  # measured 15 % over 120 frames
    assert summary.flips_unflagged == 0


def test_synth_writes_a_sequence_with_frames(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "posekit_cli", "synth", "--out", str(tmp_path / "seq")]
        + ["--sequence", "reenter", "--frames", "12"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    truth = read_truth(tmp_path / "seq")
    assert [t.frame for t in truth] == list(range(12))
    assert len(list((tmp_path / "seq" / "images").iterdir())) == 12
    assert any(not t.tags for t in truth) and truth[0].tags


def test_eval_reports_the_jitter_of_a_sequence(tmp_path: Path) -> None:
    from data_synth.dataset import write_sequence
    from data_synth.report import evaluate_dataset, format_report

    write_sequence(out=tmp_path / "static", kind="static", frames=12, seed=1)
    write_sequence(out=tmp_path / "drift", kind="drift", frames=12, seed=1)
    static = evaluate_dataset(folder=tmp_path / "static").backends["apriltag"]["overall"]
    drift = evaluate_dataset(folder=tmp_path / "drift").backends["apriltag"]["overall"]
    # A static tag 2 m away at noise 3: a fraction of a millimetre, a few hundredths of a degree.
    assert 0.0 < static["jitter_position_mm"] < 0.5 and 0.0 < static["jitter_rotation_deg"] < 0.1
    assert drift["jitter_rotation_deg"] > 10 * static["jitter_rotation_deg"]
    assert "sequence jitter" in format_report(evaluate_dataset(folder=tmp_path / "static"))
    write_dataset(out=tmp_path / "scenes", preset="easy", scenes=2, seed=1)
    scenes = evaluate_dataset(folder=tmp_path / "scenes").backends["apriltag"]["overall"]
    assert "jitter_position_mm" not in scenes


def test_corner_chi2_measures_corner_errors_against_their_covariance() -> None:
    """Truth corners score 0; corners moved by a known offset score its Mahalanobis
    distance under the detection's own covariance, per degree of freedom."""
    from dataclasses import replace

    import posekit
    from data_synth.evaluate import Match, corner_chi2

    spec = make_scene("standard", seed=4)
    image, truths = render_scene(spec)
    camera = spec.camera_model()
    detected = posekit.Detector("tag36h11", camera=camera, tag_size=0.16).detect(image)
    truth = next(t for t in truths if t.id == detected[0].id)
    det = detected[0]
    assert det.corner_covariance is not None
    assert corner_chi2(Match(truth, replace(det, corners=truth.corners)), camera) == 0.0
    shift = np.tile([0.01, -0.02], 4)
    moved = replace(det, corners=truth.corners + shift.reshape(4, 2))
    expected = shift @ np.linalg.solve(det.corner_covariance, shift) / 8
    assert corner_chi2(Match(truth, moved), camera) == pytest.approx(expected, rel=1e-9)
    assert np.isnan(corner_chi2(Match(truth, None), camera))


def _fronto_edge_errors(blur_first: bool) -> list[float]:
    """The fitted right side of a fronto tag (18 px cells, blur 0.6, no noise) against the
    truth, the tag moved by 0, 0.2, ..., 0.8 px across the pixel grid."""
    detector = posekit.Detector("tag36h11")
    errors = []
    for step in range(5):
        tag = tag_spec(
            distance=1.0, tilt_deg=(0.0, 0.0), spin_deg=0.0, offset=(0.2 * step / 900, 0)
        )
        spec = SceneSpec(
            1280, 720, CameraSpec(900.0, 900.0, 639.5, 359.5), (tag,),
            seed=1, blur_sigma=0.6, noise_sigma=0.0, blur_first=blur_first,
        )  # fmt: skip
        image, truths = render_scene(spec)
        corners = detector.detect(image)[0].corners
        top, bottom = truths[0].corners[1], truths[0].corners[2]  # the right side, TR to BR
        along = (bottom - top) / np.linalg.norm(bottom - top)
        normal = np.array([along[1], -along[0]])
        errors.append(float(normal @ ((corners[1] + corners[2]) - (top + bottom)) / 2.0))
    return errors


def test_blurring_before_the_pixels_leaves_an_edge_where_it_is() -> None:
    """Blurring the rendered pixels (the default) moves an edge along a pixel column by up to
    0.03 px with its sub-pixel phase; ``blur_first`` blurs the scene, as a lens does, and the
    edge stays within 0.004 px of the truth at every phase (the edge fit itself is within
    0.001 px on an analytic image of the same edge)."""
    assert max(map(abs, _fronto_edge_errors(blur_first=True))) < 0.006
    assert max(map(abs, _fronto_edge_errors(blur_first=False))) > 0.02
