"""Pose ambiguity: both IPPE solutions kept, flips flagged, resolved by a layout."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

import posekit
from data_synth.dataset import dataset_specs
from data_synth.evaluate import detector_for, match_detections
from data_synth.render import render_scene
from posekit import Transform
from posekit.orientation import angle_between
from posekit.pose import DISTINCT_DEG
from posekit.records import CSV_COLUMNS, detection_record, flatten_record
from tests.conftest import board, pose_of, render_layout


def deg(R1: np.ndarray, R2: np.ndarray) -> float:
    return float(np.degrees(angle_between(R1, R2)))


def matches(preset: str, scenes: int) -> list:
    specs = dataset_specs(preset, scenes, 3)
    rendered = [render_scene(spec) for spec in specs]
    truths = [t for _, scene in rendered for t in scene]
    detector = detector_for(truths, specs[0].camera_model())
    out = []
    for image, scene in rendered:
        found, _ = match_detections(detector.detect(image), scene)
        out += [m for m in found if m.detection is not None and m.detection.pose is not None]
    return out


def test_every_flipped_pose_is_flagged_and_sound_poses_rarely() -> None:
    flipped = [m for preset in ("far", "small", "fronto") for m in matches(preset, 24) if m.flipped]
    assert len(flipped) >= 5  # the presets do produce flips (9 in these scenes; 4 in 16)
    assert all(pose_of(m.detection).ambiguous for m in flipped)
    standard = matches("standard", 16)
    share = np.mean([pose_of(m.detection).ambiguous for m in standard])
    assert share <= 0.2 and not any(m.flipped for m in standard)


def test_the_alternative_is_the_other_solution_not_a_copy() -> None:
    """LM from the worse IPPE solution often slides into the better one; the alternative
    must stay the other pose."""
    poses = [pose_of(m.detection) for preset in ("fronto", "standard") for m in matches(preset, 8)]
    assert poses
    for pose in poses:
        assert pose.alternative is not None
        angle = deg(pose.alternative.tag2cam.R, pose.tag2cam.R)
        if pose.alternative is pose.solutions[1]:  # LM slid: IPPE's own is kept
            assert angle > 0.1
        else:
            assert angle > DISTINCT_DEG
            assert pose.alternative.reprojection_error <= pose.solutions[1].reprojection_error


def test_records_carry_both_solutions_and_the_flag() -> None:
    (m, *_) = matches("fronto", 2)
    record = detection_record("x.png", None, m.detection)
    pose = record["pose"]
    alternative = pose_of(m.detection).alternative
    assert alternative is not None
    assert pose["ambiguous"] is pose_of(m.detection).ambiguous and pose["resolved_by"] == "single"
    np.testing.assert_allclose(pose["alternative"]["R"], alternative.tag2cam.R, atol=1e-12)
    np.testing.assert_allclose(pose["alternative"]["t"], alternative.tag2cam.t, atol=1e-9)
    row = flatten_record(json.loads(json.dumps(record)))
    assert list(row) == CSV_COLUMNS
    assert row["alt_R22"] == pose["alternative"]["R"][2][2] and row["resolved_by"] == "single"


#: A 3 x 2 board of 0.10 m tags seen nearly face-on from 4.5 m: single tags flip.
FAR_BOARD = board(spacing=0.3, size=0.1)


def far_board_view(seed: int) -> tuple[Transform, list[posekit.Detection], posekit.Camera]:
    cam2world = Transform(
        np.diag([1.0, -1.0, -1.0])
        @ Rotation.from_euler("xyz", [3, -2, 1], degrees=True).as_matrix(),
        [0.05, 0.0, 4.5],
    )
    image, camera = render_layout(FAR_BOARD, cam2world, seed=seed)
    return cam2world.inv(), posekit.detect(image, camera=camera, tag_size=0.1), camera


def test_the_layout_resolves_its_tags() -> None:
    worst_single = 0.0
    for seed in range(4):
        world2cam, detections, camera = far_board_view(seed)
        location = posekit.locate_camera(detections, camera, FAR_BOARD)
        resolved, location = posekit.resolve_with_layout(detections, location, FAR_BOARD)
        assert location.dropped == () and len(resolved) == len(detections) == 6
        for single, det in zip(detections, resolved, strict=True):
            truth = (world2cam * FAR_BOARD[(det.family, det.id)].tag2world).R
            worst_single = max(worst_single, deg(pose_of(single).tag2cam.R, truth))
            pose = pose_of(det)
            assert pose.resolved_by == "layout"
            assert pose.alternative is not None
            # The written pose is the nearer of the two to the solved camera's prediction,
            # and within 10 degrees of the truth.
            predicted = (location.world2cam * FAR_BOARD[(det.family, det.id)].tag2world).R
            nearer = deg(pose.tag2cam.R, predicted) <= deg(pose.alternative.tag2cam.R, predicted)
            assert nearer and deg(pose.tag2cam.R, truth) < 10.0
            assert pose.pnp_agreement_deg < 1e-9
    assert worst_single > 10.0  # single tags alone did get it wrong


def test_detect_with_a_layout_writes_the_resolved_poses(tmp_path: Path) -> None:
    _world2cam, _detections, camera = far_board_view(0)
    image, _ = render_layout(FAR_BOARD, far_board_view(0)[0].inv(), seed=0)
    import cv2

    cv2.imwrite(str(tmp_path / "board.png"), image)
    camera.to_file(tmp_path / "camera.yaml")
    (tmp_path / "board.yaml").write_text(yaml.safe_dump(FAR_BOARD.as_dict()))
    out = tmp_path / "out.jsonl"
    done = subprocess.run(
        [sys.executable, "-m", "posekit_cli", "detect", str(tmp_path / "board.png")]
        + ["--camera", str(tmp_path / "camera.yaml"), "--layout", str(tmp_path / "board.yaml")]
        + ["--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    records = [json.loads(line) for line in out.read_text().splitlines()]
    tags = [r for r in records if r["schema"] == "posekit.detection/1"]
    assert len(tags) == 6 and all(r["pose"]["resolved_by"] == "layout" for r in tags)
    assert any(r["schema"] == "posekit.camera/1" for r in records)


@pytest.mark.realdata
def test_choriginal_markers_take_the_boards_solution(realdata: Path) -> None:
    """OpenCV's ChArUco photo: marker 4 alone is 83 deg from the board's orientation;
    resolved by the board, every marker is within 10 deg of it. Markers 15 and 16 were 37
    and 31 deg off alone too, until the edge fit refined these sharpened markers' sides (the
    backend's corners still put them there); now they are within 10 deg alone."""
    folder = realdata / "opencv-contrib-aruco"
    camera = posekit.Camera.from_file(folder / "tutorial_camera_charuco.yml")
    layout = posekit.Layout.from_board(
        kind="charuco", family="DICT_6X6_250", size=(5, 7), marker_length=0.02, spacing=0.04
    )
    detections = posekit.detect(
        folder / "choriginal.jpg",
        families=["DICT_6X6_250"],
        backend="aruco",
        camera=camera,
        tag_size=0.02,
    )
    location = posekit.locate_camera(detections, camera, layout)
    resolved, location = posekit.resolve_with_layout(detections, location, layout)

    def off(det: posekit.Detection) -> float:
        return deg(
            pose_of(det).tag2cam.R, (location.world2cam * layout[(det.family, det.id)].tag2world).R
        )

    before = {d.id: off(d) for d in detections}
    assert before[4] > 25.0 and max(before[15], before[16]) < 10.0
    assert len(resolved) == 17 and max(off(d) for d in resolved) < 10.0


def test_annotate_draws_an_unresolved_ambiguous_pose_in_doubt() -> None:
    from posekit.draw import _OUTLINE_DOUBT, annotate

    world2cam, detections, camera = far_board_view(1)
    doubtful = [d for d in detections if pose_of(d).ambiguous]
    assert doubtful
    image, _ = render_layout(FAR_BOARD, world2cam.inv(), seed=1)
    in_doubt = annotate(image, doubtful, camera)
    resolved = [d.with_pose(pose_of(d).choose(False, "layout")) for d in doubtful]
    settled = annotate(image, resolved, camera)
    orange = np.all(in_doubt == _OUTLINE_DOUBT, axis=-1)
    assert orange.sum() > 50 and not np.all(settled == _OUTLINE_DOUBT, axis=-1).any()
    # Beyond the outline, the alternative's faint axes change pixels too.
    changed = np.any(in_doubt != settled, axis=-1)
    assert (changed & ~orange).sum() > 0.5 * orange.sum()
