"""posekit map: tag layouts from rendered room walks, against the rooms' true layouts."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

import posekit
from data_synth.map_eval import compare_layouts, relative_errors
from data_synth.render import render_scene
from data_synth.room import room_specs
from data_synth.spec import CameraSpec
from posekit.errors import InvalidInputError, LayoutError
from posekit.layout import Layout
from posekit.mapping import solve_map

ORIGIN = ("tag36h11", 0)
FAMILIES = ("tag36h11", "tag25h9")


def walk(views: int, camera: CameraSpec | None = None, seed: int = 1):
    """A room, its camera model and each view's detections (posed with the true sizes)."""
    room, specs = room_specs(views, seed=seed, camera=camera)
    model = specs[0].camera_model()
    detector = posekit.Detector(
        FAMILIES, camera=model, tag_sizes={tag.key: tag.size for tag in room.layout}
    )
    return room, model, [detector.detect(render_scene(spec)[0]) for spec in specs]


@pytest.fixture(scope="module")
def room():
    return walk(70)


def test_the_map_beats_its_initialisation_against_the_truth(room) -> None:
    """70 views of the 32-tag room: every seen tag mapped. Relative to the origin, position
    RMS 1.3 mm and rotation 0.04 deg (the median over the wall tags as origins), about 6x
    and 5x better than the single-tag poses chained along the graph."""
    truth, camera, detections = room
    solution = solve_map(detections, camera, origin=ORIGIN)
    seen = {(d.family, d.id) for image in detections for d in image}
    assert set(solution.layout.tags) == seen and not solution.groups
    results = {}
    for name, layout in (("map", solution.layout), ("initial", solution.initial)):
        _own, per_origin = compare_layouts(layout, truth.layout)
        results[name] = (
            float(np.median([e.position_rms_m for e in per_origin])),
            float(np.median([e.rotation_rms_deg for e in per_origin])),
        )
    (position, rotation), (p_init, r_init) = results["map"], results["initial"]
    assert position < 0.0025 and rotation < 0.08, results
    assert p_init / position > 3.0 and r_init / rotation > 2.5, results
    # The corner covariances hold (1.00 measured; 1.12 before they held the sub-pixel phase
    # of the wall tags' sides along the pixel rows, posekit.refine.PHASE_ERROR_PX).
    assert 0.8 < solution.chi2_dof < 1.25
    assert max(solution.residual_px.values()) < 0.3


def test_flipped_single_tag_poses_are_outvoted(room) -> None:
    """Every third sighting's pose turned to its other IPPE solution: the graph's votes and
    the bundle adjustment (which starts from the corners, not the poses) give the same map."""
    _truth, camera, detections = room
    flipped = []
    count = 0
    for image in detections:
        out = []
        for det in image:
            if det.pose is not None and det.pose.alternative is not None and count % 3 == 0:
                det = replace(det, pose=det.pose.choose(True, "single"))
            count += 1
            out.append(det)
        flipped.append(out)
    clean = solve_map(detections, camera, origin=ORIGIN).layout
    mixed = solve_map(flipped, camera, origin=ORIGIN).layout
    errors = relative_errors(mixed, clean, ORIGIN)
    assert max(errors.position_m.values()) < 1e-5 and max(errors.rotation_deg.values()) < 1e-4


def test_disconnected_groups_are_named_not_mapped(room) -> None:
    """Two tags seen only together, never with the origin's group: reported as one group."""
    _truth, camera, detections = room
    island = []
    for image in detections[:20]:
        pair = [d for d in image if d.family == "tag36h11" and d.id in (30, 31, 33)]
        island.append([replace(d, id=d.id + 100) for d in pair])
    solution = solve_map(detections + island, camera, origin=ORIGIN)
    ghosts = {("tag36h11", i) for i in (130, 131, 133)}
    found = [group for group in solution.groups if set(group) & ghosts]
    assert found and set(found[0]) <= ghosts and not ghosts & set(solution.layout.tags)


def test_a_missing_origin_is_named(room) -> None:
    _truth, camera, detections = room
    with pytest.raises(InvalidInputError, match="tag36h11:99"):
        solve_map(detections, camera, origin=("tag36h11", 99))
    with pytest.raises(InvalidInputError, match="origin tag or a fixed layout"):
        solve_map(detections, camera)


def test_a_partial_layout_stays_fixed_and_the_rest_joins_its_frame(room) -> None:
    """Four true wall tags fixed: the other tags land in the room's own frame."""
    truth, camera, detections = room
    keys = [("tag36h11", i) for i in (0, 5, 9, 14)]
    fixed = Layout({k: truth.layout[k] for k in keys})
    solution = solve_map(detections, camera, fixed=fixed)
    for key in keys:
        assert solution.layout[key].tag2world.t.tolist() == truth.layout[key].tag2world.t.tolist()
    error = [
        np.linalg.norm(tag.tag2world.t - truth.layout[tag.key].tag2world.t)
        for tag in solution.layout
    ]
    assert float(np.sqrt(np.mean(np.square(error)))) < 0.003


def test_a_fisheye_walk_maps_as_well() -> None:
    """The lens from the camera file: a fisheye room walk (fx 620) maps every seen tag. Its
    errors are 3.9 mm against 1.4 mm for a pinhole of the same focal length (5.5 mm before
    the corners the edge fit declines were straightened and given covariances that follow
    the lens); corner residuals are 0.16 px against 0.06 in undistorted pixels, which the
    fisheye's rim stretches. A lens ignored would be far worse."""
    lens = CameraSpec(620.0, 620.0, 639.5, 359.5, dist=(-0.02, 0.004, 0.0, 0.0), model="fisheye")
    truth, camera, detections = walk(45, lens)
    solution = solve_map(detections, camera, origin=ORIGIN)
    _own, per_origin = compare_layouts(solution.layout, truth.layout)
    assert float(np.median([e.position_rms_m for e in per_origin])) < 0.0045  # pinhole: 0.0014
    assert len(solution.layout) >= 25


def test_least_squares_reaches_the_same_map(room) -> None:
    """``solver="least_squares"`` (scipy's trust-region reflective with the Huber loss, the
    cameras projected out) and posekit's Levenberg-Marquardt end at the same optimum: tag
    positions within a micrometre, the same chi-square and sigmas, both near the truth."""
    truth, camera, detections = room
    lm = solve_map(detections, camera, origin=ORIGIN)
    scipy_map = solve_map(detections, camera, origin=ORIGIN, solver="least_squares")
    assert set(lm.layout.tags) == set(scipy_map.layout.tags)
    for key in lm.layout.tags:
        a, b = lm.layout[key].tag2world, scipy_map.layout[key].tag2world
        assert np.abs(a.t - b.t).max() < 1e-6
        assert np.allclose(lm.sigma(key)[1], scipy_map.sigma(key)[1], rtol=1e-3, atol=1e-9)
    assert scipy_map.chi2_dof == pytest.approx(lm.chi2_dof, rel=1e-5)
    _own, per_origin = compare_layouts(scipy_map.layout, truth.layout)
    assert float(np.median([e.position_rms_m for e in per_origin])) < 0.0025


def test_an_unknown_solver_is_named() -> None:
    with pytest.raises(InvalidInputError, match="Expected solver to be one of lm, least_squares"):
        solve_map([[]], posekit.Camera.from_fov(1280, 720, 70.0), origin=ORIGIN, solver="gn")


def test_serial_inflation_counts_repeated_errors_once() -> None:
    """Independent residuals count in full (factor about 1); each sighting shown twice in a
    row about 1.8; an AR(1) series with lag-1 correlation 0.5 the Newey-West value, 2.2
    (200 sightings: 4 lags); the tags are taken apart and each ordered by image."""
    from posekit.mapping import serial_inflation

    rng = np.random.default_rng(3)
    white = rng.normal(size=(200, 8))
    twice = np.repeat(white[:100], 2, axis=0)
    ar = np.zeros((200, 8))
    for i in range(1, 200):
        ar[i] = 0.5 * ar[i - 1] + np.sqrt(0.75) * rng.normal(size=8)
    residuals = np.concatenate([white, twice, ar])
    keys = [("tag36h11", 1)] * 200 + [("tag36h11", 2)] * 200 + [("tag36h11", 3)] * 200
    images = list(range(200)) * 3
    order = rng.permutation(600)  # the input's order is not the images'
    factor = serial_inflation(
        residuals[order], [keys[i] for i in order], [images[i] for i in order]
    )
    by_tag = {key[1]: factor[[keys[i] == key for i in order]] for key in set(keys)}
    assert all(np.ptp(values) == 0.0 for values in by_tag.values())
    assert 1.0 <= by_tag[1][0] < 1.15
    assert 1.6 < by_tag[2][0] < 2.0
    assert 1.8 < by_tag[3][0] < 2.7


def test_a_walk_shown_twice_is_not_twice_as_sure(room) -> None:
    """Every view given twice in a row repeats its corner errors exactly: the sigmas must
    not shrink by 1/sqrt(2) (0.707, what independent sightings would give). Measured 0.83:
    the walk's own neighbouring views already repeat part of their errors, and the
    duplicates move that part to longer lags."""
    _truth, camera, detections = room
    once = solve_map(detections, camera, origin=ORIGIN)
    twice = solve_map([d for d in detections for _ in range(2)], camera, origin=ORIGIN)
    ratio = [twice.sigma(key)[1] / once.sigma(key)[1] for key in once.layout.tags if key != ORIGIN]
    assert 0.78 < float(np.median(ratio)) < 1.0


def test_layout_files_carry_the_covariance(tmp_path: Path, room) -> None:
    """The map's file reads back with each tag's covariance, and a bad one is refused."""
    _truth, camera, detections = room
    solution = solve_map(detections, camera, origin=ORIGIN)
    target = tmp_path / "map.yaml"
    target.write_text(yaml.safe_dump(solution.layout.as_dict()))
    back = Layout.from_file(target)
    key = ("tag36h11", 7)
    read, written = back[key].covariance, solution.layout[key].covariance
    assert read is not None and written is not None and np.allclose(read, written)
    assert np.allclose(back[key].tag2world.t, solution.layout[key].tag2world.t, atol=1e-12)
    data = yaml.safe_load(target.read_text())
    data["tags"][1]["covariance"] = [[1.0, 2.0]]
    target.write_text(yaml.safe_dump(data))
    with pytest.raises(LayoutError, match="covariance"):
        Layout.from_file(target)


def test_posekit_map_synth_and_eval_from_the_command_line(tmp_path: Path) -> None:
    """synth --room, map (with --report) and eval --layout, as a user runs them."""
    room = tmp_path / "room"

    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "posekit_cli", *args],
            capture_output=True,
            text=True,
            timeout=300,
        )

    made = run("synth", "--room", "--views", "40", "--out", str(room), "--seed", "1")
    assert made.returncode == 0, made.stderr
    common = [str(room / "images"), "--camera", str(room / "camera.yaml")]
    sizes = ["--sizes", str(room / "sizes.yaml"), "--family", "tag36h11", "--family", "tag25h9"]
    out = tmp_path / "map.yaml"
    mapped = run(
        "map", *common, *sizes, "--origin", "tag36h11:0", "--out", str(out), "--report",
        str(tmp_path / "report"), "--workers", "2",
    )  # fmt: skip
    assert mapped.returncode == 0, mapped.stderr
    assert "chi-square per degree of freedom" in mapped.stdout and "tag36h11:7" in mapped.stdout
    assert (tmp_path / "report" / "tags.csv").is_file()
    assert (tmp_path / "report" / "map.png").stat().st_size > 10_000
    evaluated = run("eval", str(room), "--layout", str(out))
    assert evaluated.returncode == 0, evaluated.stderr
    assert "relative to the map's origin tag36h11:0: position RMS" in evaluated.stdout
    again = run("map", *common, *sizes, "--origin", "tag36h11:0", "--out", str(out))
    assert again.returncode == 2 and "already exists" in again.stderr
    bad = run("map", *common, *sizes, "--origin", "zero", "--out", str(tmp_path / "x.yaml"))
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1, bad.stderr
    no_camera = run("map", str(room / "images"), "--origin", "tag36h11:0", "--out", "x.yaml")
    assert no_camera.returncode == 2 and "calibrated camera" in no_camera.stderr
