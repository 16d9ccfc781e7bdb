"""Layouts, the joint camera pose from several tags, and orientation from tag positions."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

import posekit
from data_synth.render import render_scene
from data_synth.spec import SceneSpec, TagSpec, as_mat3, as_vec3
from posekit import Layout, LayoutError, Transform, body_orientation, locate_camera
from posekit.orientation import angle_between
from posekit.pose import UNREFINED_CORNER_SIGMA_PX, pose_covariance
from tests.conftest import CAM2WORLD, CAMERA, ON_BODY, board, body_scene, pose_of, render_layout


def deg(R1: np.ndarray, R2: np.ndarray) -> float:
    return float(np.degrees(angle_between(R1, R2)))


def test_layout_orientation_forms_give_the_same_pose(tmp_path: Path) -> None:
    R = Rotation.from_euler("zyx", [30, -20, 10], degrees=True)
    center = np.array([1.0, 2.0, 0.5])
    o = posekit.Orientation.from_matrix(R.as_matrix())
    forms = [
        {
            "nose": (center + 0.3 * R.as_matrix()[:, 0]).tolist(),
            "side": (center + 0.2 * R.as_matrix()[:, 1] + 0.05 * R.as_matrix()[:, 0]).tolist(),
        },
        {"quat_xyzw": R.as_quat().tolist()},
        {"abdfgh": o.abdfgh.tolist()},
    ]
    (tmp_path / "a.yaml").write_text(
        yaml.safe_dump({"size": 0.1, "tags": [{"id": 1, "center": center.tolist(), **forms[0]}]})
    )
    (tmp_path / "b.json").write_text(
        json.dumps({"size": 0.1, "tags": [{"id": 1, "center": center.tolist(), **forms[1]}]})
    )
    layouts = [
        Layout.from_file(tmp_path / "a.yaml"),
        Layout.from_file(tmp_path / "b.json"),
        Layout.from_dict({"size": 0.1, "tags": [{"id": 1, "center": center.tolist(), **forms[2]}]}),
    ]
    for layout in layouts:
        tag = layout[("tag36h11", 1)]
        np.testing.assert_allclose(tag.tag2world.R, R.as_matrix(), atol=1e-12)
        np.testing.assert_allclose(tag.tag2world.t, center, atol=0)
    again = Layout.from_dict(layouts[0].as_dict())
    np.testing.assert_allclose(again[("tag36h11", 1)].tag2world.R, R.as_matrix(), atol=1e-12)
    corners = layouts[0][("tag36h11", 1)].corners_world()
    np.testing.assert_allclose(corners[1] - corners[0], 0.1 * R.as_matrix()[:, 0], atol=1e-12)


@pytest.mark.parametrize(
    ("tags", "message"),
    [
        (
            [{"id": 1, "center": [0, 0, 0], "quat_xyzw": [0, 0, 0, 1]}] * 2,
            "duplicate tag tag36h11 id 1",
        ),
        ([{"id": 1, "center": [0, 0, 0], "nose": [1, 0, 0], "side": [2, 0, 0]}], "parallel"),
        (
            [{"id": 1, "family": "tag99h1", "center": [0, 0, 0], "quat_xyzw": [0, 0, 0, 1]}],
            "tag99h1",
        ),
        ([{"id": 1, "quat_xyzw": [0, 0, 0, 1]}], "expected 'center' to be 3 finite numbers"),
        (
            [
                {
                    "id": 1,
                    "center": [0, 0, 0],
                    "quat_xyzw": [0, 0, 0, 1],
                    "abdfgh": [1, 0, 1, 0, 1, 0],
                }
            ],
            "exactly one of",
        ),
        ([{"id": 1, "center": [0, 0, 0], "nose": [1, 0, 0]}], "expected 'side'"),
        ([{"id": "x", "center": [0, 0, 0], "quat_xyzw": [0, 0, 0, 1]}], "integer 'id'"),
        ([{"id": 1, "size": -1, "center": [0, 0, 0], "quat_xyzw": [0, 0, 0, 1]}], "'size'"),
    ],
)
def test_malformed_layouts_name_file_tag_and_reason(
    tmp_path: Path, tags: list, message: str
) -> None:
    path = tmp_path / "layout.yaml"
    path.write_text(yaml.safe_dump({"size": 0.16, "tags": tags}))
    with pytest.raises(LayoutError, match=r"layout\.yaml: tags\[\d\]") as info:
        Layout.from_file(path)
    assert message in str(info.value)


def test_unreadable_layout_files(tmp_path: Path) -> None:
    with pytest.raises(LayoutError, match="no such layout file"):
        Layout.from_file(tmp_path / "none.yaml")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(LayoutError, match=r"bad\.json: not valid JSON"):
        Layout.from_file(tmp_path / "bad.json")
    (tmp_path / "list.yaml").write_text("- 1\n")
    with pytest.raises(LayoutError, match="list under 'tags'"):
        Layout.from_file(tmp_path / "list.yaml")


def test_joint_pose_from_a_board_beats_every_single_tag() -> None:
    layout = board()
    image, camera = render_layout(layout)
    detections = posekit.detect(image, camera=camera, tag_size=0.16)
    located = locate_camera(detections, camera, layout)
    assert sorted(i for _f, i in located.used) == list(range(6)) and located.dropped == ()
    rotation = np.degrees(angle_between(located.cam2world.R, CAM2WORLD.R))
    position = np.linalg.norm(located.cam2world.t - CAM2WORLD.t)
    singles = []
    for det in detections:
        assert det.pose is not None
        cam2world = layout[(det.family, det.id)].tag2world * det.pose.cam2tag
        singles.append(np.degrees(angle_between(cam2world.R, CAM2WORLD.R)))
    assert rotation < 0.05 and position < 0.003, (rotation, position)
    assert rotation < min(singles)
    assert max(located.residuals_px.values()) < 0.1
    sigmas = np.concatenate([located.rotation_sigma_deg, located.position_sigma])
    assert np.isfinite(sigmas).all() and (sigmas > 0).all()
    assert (located.rotation_sigma_deg < 0.05).all() and (located.position_sigma < 0.005).all()
    # The camera looks into the wall: its nose (optical axis) points down the world's -z.
    f = located.orientation.abdfgh[3]
    assert f < -0.9


def test_a_moved_tag_is_dropped_and_named() -> None:
    layout = board()
    image, camera = render_layout(layout, moved={4: np.array([0.0, 0.2, 0.0])}, seed=3)
    detections = posekit.detect(image, camera=camera, tag_size=0.16)
    located = locate_camera(detections, camera, layout)
    assert located.dropped == (("tag36h11", 4),)
    assert ("tag36h11", 4) not in located.used and len(located.used) == 5
    assert np.degrees(angle_between(located.cam2world.R, CAM2WORLD.R)) < 0.05
    assert np.linalg.norm(located.cam2world.t - CAM2WORLD.t) < 0.003


def test_no_layout_tag_seen_is_an_error() -> None:
    layout = board(ids=range(100, 106))
    image, camera = render_layout(board())
    detections = posekit.detect(image, camera=camera, tag_size=0.16)
    with pytest.raises(posekit.InvalidInputError, match="at least one detection"):
        locate_camera(detections, camera, layout)


def test_body_orientation_from_three_tag_positions() -> None:
    """Three tags 0.5 m apart on one rigid body at 3 m; the body's axes from their centres."""
    body2cam, detections, _camera = body_scene((20.0, 25.0, 10.0), seed=4)
    orientation = body_orientation(detections, origin=0, nose=1, side=2)
    error = np.degrees(angle_between(orientation.as_matrix(), body2cam.R))
    assert error < 0.2  # measured 0.046 deg
    # Each tag lies flat on the body, so each single-tag pose is the body's rotation too.
    per_tag = [deg(pose_of(d).tag2cam.R, body2cam.R) for d in detections]
    assert len(per_tag) == 3 and max(per_tag) < 0.2  # measured 0.03-0.06 deg
    with pytest.raises(posekit.InvalidInputError, match=r"side \(id 9\)"):
        body_orientation(detections, origin=0, nose=1, side=9)


@pytest.mark.parametrize(("dictionary", "turns"), [("DICT_6X6_250", 0), ("DICT_APRILTAG_36h11", 2)])
def test_grid_board_layout_matches_opencvs_board(dictionary: str, turns: int) -> None:
    import cv2

    layout = Layout.from_dict(
        {
            "board": {
                "type": "grid",
                "dictionary": dictionary,
                "markers_x": 4,
                "markers_y": 3,
                "marker_length": 0.1,
                "separation": 0.03,
                "first_id": 5,
            }
        }
    )
    family = posekit.get_family(dictionary).name
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    board = cv2.aruco.GridBoard((4, 3), 0.1, 0.03, d, np.arange(5, 17, dtype=np.int32))
    assert len(layout) == 12
    for marker, points in zip(
        np.asarray(board.getIds()).ravel(), board.getObjPoints(), strict=True
    ):
        expected = np.roll(np.asarray(points, dtype=np.float64), -turns, axis=0)
        tag = layout[(family, int(marker))]
        np.testing.assert_allclose(tag.corners_world(), expected, atol=1e-7)
        assert tag.size == 0.1


@pytest.mark.parametrize(
    ("size", "square", "marker"),
    [((5, 7), 0.04, 0.02), ((4, 6), 0.035, 0.0261), ((8, 5), 0.03, 0.022)],
)
def test_charuco_board_layout_matches_opencvs_board(
    size: tuple[int, int], square: float, marker: float
) -> None:
    """OpenCV keeps board points in float32; the tags' frames must still be rotations (the
    tutorials' 5x7 board of 0.04 m squares was refused once Transform checked its R)."""
    import cv2

    layout = Layout.from_board(
        kind="charuco", family="DICT_6X6_250", size=size, marker_length=marker, spacing=square
    )
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)
    board = cv2.aruco.CharucoBoard(size, square, marker, d)
    ids = np.asarray(board.getIds()).ravel()
    assert len(layout) == len(ids) > 0
    for marker_id, points in zip(ids, board.getObjPoints(), strict=True):
        tag = layout[("DICT_6X6_250", int(marker_id))]
        np.testing.assert_allclose(tag.corners_world(), np.asarray(points), atol=2e-7)


def test_located_board_pose_agrees_with_opencvs_own_board_solve() -> None:
    import cv2

    layout = Layout.from_dict(
        {
            "board": {
                "type": "grid",
                "dictionary": "DICT_6X6_250",
                "markers_x": 3,
                "markers_y": 2,
                "marker_length": 0.12,
                "separation": 0.04,
            }
        }
    )
    board2cam = Transform(
        Rotation.from_euler("xyz", [15, -10, 5], degrees=True).as_matrix(), [-0.2, -0.1, 1.8]
    )
    image, camera = render_layout(layout, board2cam.inv())
    detections = posekit.detect(
        image, families=("DICT_6X6_250",), backend="aruco", camera=camera, tag_size=0.12
    )
    located = locate_camera(detections, camera, layout)
    assert len(located.used) == 6
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)
    board = cv2.aruco.GridBoard((3, 2), 0.12, 0.04, d)
    corners, ids, _ = cv2.aruco.ArucoDetector(d).detectMarkers(image)
    obj, img = board.matchImagePoints(corners, ids)
    _ok, rvec, tvec = cv2.solvePnP(obj, img, camera.K, camera.dist)
    opencv = Transform.from_rvec_tvec(rvec, tvec)
    ours = located.cam2world.inv()
    # The same board frame as OpenCV's (OpenCV's corners, without sub-pixel refinement by
    # default, put its own solve about 0.6 deg and 6 mm off here).
    assert np.degrees(angle_between(ours.R, opencv.R)) < 1.0
    assert np.linalg.norm(ours.t - opencv.t) < 0.01
    assert np.degrees(angle_between(ours.R, board2cam.R)) < 0.05
    assert np.linalg.norm(ours.t - board2cam.t) < 0.002
    # And ours is the nearer to the truth.
    assert angle_between(ours.R, board2cam.R) <= angle_between(opencv.R, board2cam.R)


def test_malformed_board_is_refused() -> None:
    with pytest.raises(LayoutError, match="board: expected 'type'"):
        Layout.from_dict({"board": {"type": "hex"}}, source="b.yaml")
    with pytest.raises(LayoutError, match="board: missing or non-numeric"):
        Layout.from_dict({"board": {"type": "grid", "dictionary": "DICT_4X4_50"}})
    with pytest.raises(LayoutError, match="DICT_9X9"):
        Layout.from_dict(
            {
                "board": {
                    "type": "grid",
                    "dictionary": "DICT_9X9",
                    "markers_x": 2,
                    "markers_y": 2,
                    "marker_length": 0.1,
                    "separation": 0.01,
                }
            }
        )


def wpilib_field(*tags: tuple[int, tuple[float, float, float], float]) -> dict:
    """A WPILib AprilTagFieldLayout JSON tree: (ID, translation, yaw in degrees) per tag."""
    entries = []
    for marker, (x, y, z), yaw_deg in tags:
        qx, qy, qz, qw = Rotation.from_euler("z", yaw_deg, degrees=True).as_quat()
        quaternion = {"W": qw, "X": qx, "Y": qy, "Z": qz}
        entries.append(
            {
                "ID": marker,
                "pose": {
                    "translation": {"x": x, "y": y, "z": z},
                    "rotation": {"quaternion": quaternion},
                },
            }
        )
    return {"tags": entries, "field": {"length": 16.54, "width": 8.21}}


def test_wpilib_field_layout_tags_face_where_wpilib_says() -> None:
    field = wpilib_field((4, (16.5, 5.5, 1.45), 180.0), (7, (0.0, 4.0, 1.45), 0.0))
    layout = Layout.from_dict(field, source="field.json")
    red = layout[("tag36h11", 4)]
    assert red.size == pytest.approx(0.1651)
    # On the red wall, facing the field (-x); upright; printed right is the viewer's right.
    np.testing.assert_allclose(red.tag2world.R[:, 2], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(red.tag2world.R[:, 1], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(red.tag2world.R[:, 0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(red.tag2world.t, [16.5, 5.5, 1.45])
    blue = layout[("tag36h11", 7)]
    np.testing.assert_allclose(blue.tag2world.R[:, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(blue.tag2world.R[:, 0], [0, 1, 0], atol=1e-12)
    bad = {"tags": [{"ID": 1, "pose": {"translation": {"x": 0}}}], "field": {}}
    with pytest.raises(LayoutError, match=r"field\.json: tags\[0\]: expected 'ID' and 'pose'"):
        Layout.from_dict(bad, source="field.json")


def test_bodies_declared_in_a_layout() -> None:
    layout = Layout.from_dict(
        {"tags": [], "bodies": [{"name": "arm", "origin": 0, "nose": 1, "side": 2}]},
        source="robot.yaml",
    )
    arm = layout.bodies["arm"]
    assert (arm.origin, arm.nose, arm.side) == (0, 1, 2) and len(layout) == 0
    # Poses that differ only in where the tag centres are (all else from one estimate).
    camera = posekit.Camera.from_fov(640, 480, 60)
    square = np.array([[300.0, 220.0], [340.0, 220.0], [340.0, 260.0], [300.0, 260.0]])
    seed = posekit.estimate_pose(
        posekit.Detection("tag36h11", 0, square, square.mean(0), 0, 1.0, "test"), camera, 0.1
    )
    centres = {0: [0.0, 0.0, 2.0], 1: [0.5, 0.0, 2.0], 2: [0.0, -0.5, 2.1]}
    poses = {i: replace(seed, tag2cam=Transform(np.eye(3), t)) for i, t in centres.items()}
    by_body = body_orientation(poses, body=arm)
    by_ids = body_orientation(poses, origin=0, nose=1, side=2)
    np.testing.assert_array_equal(by_body.as_matrix(), by_ids.as_matrix())
    expected = posekit.Orientation.from_points([0.5, 0, 0], [0, -0.5, 0.1]).as_matrix()
    np.testing.assert_allclose(by_body.as_matrix(), expected, atol=1e-15)
    for bodies, message in (
        ([{"name": "a", "origin": 1, "nose": 1, "side": 2}], "three different tag ids"),
        ([{"origin": 1, "nose": 2, "side": 3}], "expected 'name'"),
        ([{"name": "a", "origin": 1, "nose": 2, "side": 3}] * 2, "duplicate body 'a'"),
    ):
        with pytest.raises(LayoutError, match=rf"robot\.yaml: bodies\[\d\].*{message}"):
            Layout.from_dict({"tags": [], "bodies": bodies}, source="robot.yaml")


def test_body_shape_makes_orientation_from_positions_beat_each_tag() -> None:
    """Ranges are the weak part of tag positions; with the body's declared shape the precise
    directions fix them. Over 8 oblique views at 3 m, the orientation from the fitted
    positions has a lower median error than any tag's own rotation, and than the positions
    as measured (bench/locate.py measures the same on 40 views)."""
    arm = Layout.from_dict(
        {"bodies": [{"name": "arm", "origin": 0, "nose": 1, "side": 2, "points": ON_BODY}]}
    ).bodies["arm"]
    rng = np.random.default_rng(5)
    shaped: list[float] = []
    plain: list[float] = []
    per_tag: list[list[float]] = []
    for seed in range(8):
        euler = tuple(rng.uniform(15, 35, 3) * rng.choice([-1, 1], 3))
        body2cam, dets, camera = body_scene(euler, seed)
        assert len(dets) == 3
        for found, orientation in (
            (shaped, body_orientation(dets, body=arm, camera=camera)),
            (plain, body_orientation(dets, origin=0, nose=1, side=2)),
        ):
            found.append(deg(orientation.as_matrix(), body2cam.R))
        per_tag.append([deg(pose_of(d).tag2cam.R, body2cam.R) for d in dets])
    best_tag = np.median(per_tag, axis=0).min()
    assert np.median(shaped) < best_tag
    assert np.median(shaped) < 0.5 * np.median(plain)


def test_a_bare_pose_gets_the_corner_sigma_its_detection_would() -> None:
    """Without corner covariances, a TagPose on its own and its detection give the same pose
    covariance: both take sqrt(2) x the better solution's RMS reprojection distance as the
    corners' sigma (the pose takes 6 of their 8 degrees of freedom)."""
    _, dets, camera = body_scene((20.0, 25.0, 10.0), 4)
    rng = np.random.default_rng(0)
    noisy = replace(dets[0], corners=dets[0].corners + rng.normal(0, 0.3, (4, 2)))
    unrefined = replace(noisy, corner_covariance=None, refined=False)
    pose = posekit.estimate_pose(unrefined, camera, 0.16)
    sigma = np.sqrt(2.0) * min(s.reprojection_error for s in pose.solutions)
    assert sigma > 2 * UNREFINED_CORNER_SIGMA_PX  # the floor does not decide
    from_detection = pose_covariance(unrefined.with_pose(pose), camera)
    np.testing.assert_allclose(pose_covariance(pose, camera), from_detection, rtol=1e-12)
    expected = pose_covariance(pose, camera, np.eye(8) * sigma**2)
    np.testing.assert_allclose(from_detection, expected, rtol=1e-12)


def test_body_shape_needs_a_camera_and_its_points() -> None:
    _, dets, camera = body_scene((20.0, 25.0, 10.0), 4)
    with pytest.raises(posekit.InvalidInputError, match="Expected a camera with a body shape"):
        body_orientation(dets, origin=0, nose=1, side=2, points=ON_BODY)
    with pytest.raises(posekit.InvalidInputError, match=r"points for tag ids \[0, 1, 2\]"):
        body_orientation(dets, origin=0, nose=1, side=2, points={0: [0, 0, 0]}, camera=camera)
    for points, message in (
        ({0: [0, 0, 0], 1: [1, 0, 0]}, r"expected 'points' for ids \[0, 1, 2\], got \[0, 1\]"),
        ({0: [0, 0, 0], 1: [1, 0], 2: [0, 1, 0]}, r"expected points\[1\] to be \[x, y, z\]"),
        ({0: [0, 0, 0], 1: [1, 0, 0], 2: [2, 0, 0]}, "expected three points not on one line"),
        ([1, 2, 3], "expected 'points' to map ids"),
    ):
        entry = {"name": "arm", "origin": 0, "nose": 1, "side": 2, "points": points}
        with pytest.raises(LayoutError, match=rf"robot\.yaml: bodies\[0\] \(arm\): {message}"):
            Layout.from_dict({"bodies": [entry]}, source="robot.yaml")


def test_camera_covariance_is_honest_over_noisy_renders() -> None:
    """One 6-tag scene rendered with 60 noise seeds: the errors of the located camera fall
    within the reported 2 sigma about 95 % of the time (pooled over the six axes), and their
    spread matches the reported sigma. bench/locate.py runs 200 renders of an 8-tag board."""
    layout = board()
    errors, sigmas = [], []
    for seed in range(60):
        image, camera = render_layout(layout, seed=100 + seed)
        located = locate_camera(posekit.detect(image, camera=camera), camera, layout)
        rot = Rotation.from_matrix(located.cam2world.R @ CAM2WORLD.R.T).as_rotvec()
        errors.append(np.concatenate([rot, located.cam2world.t - CAM2WORLD.t]))
        sigmas.append(np.sqrt(np.diag(located.covariance)))
    errors_a, sigmas_a = np.array(errors), np.array(sigmas)
    share = float(np.mean(np.abs(errors_a) <= 2 * sigmas_a))
    assert 0.88 <= share <= 0.995, share
    spread = errors_a.std(axis=0) / sigmas_a.mean(axis=0)
    assert ((spread > 0.7) & (spread < 1.3)).all(), spread


def test_corner_covariance_matches_the_spread_of_refits() -> None:
    """The corners' covariance propagated from the edge fits against the scatter of the
    fitted corners over 80 noise seeds of one tag: per coordinate within 25 %."""
    body2cam, _, camera = body_scene((20.0, 25.0, 10.0), 0)
    tag2cam = body2cam * Transform(np.eye(3), [-0.25, -0.25, 0.0])
    corners, predicted = [], []
    for seed in range(80):
        spec = SceneSpec(
            1280,
            720,
            CAMERA,
            (TagSpec("tag36h11", 0, 0.16, as_mat3(tag2cam.R), as_vec3(tag2cam.t)),),
            seed=seed,
            blur_sigma=0.8,
            noise_sigma=3.0,
        )
        image, _ = render_scene(spec)
        (det,) = posekit.detect(image, camera=camera)
        assert det.refined and det.corner_covariance is not None
        corners.append(det.corners.reshape(-1))
        predicted.append(np.sqrt(np.diag(det.corner_covariance)))
    ratio = np.std(corners, axis=0) / np.mean(predicted, axis=0)
    assert ((ratio > 0.75) & (ratio < 1.25)).all(), ratio


def test_camera_records_on_a_wpilib_field_carry_wpilibs_camera_axes() -> None:
    """A camera 3 m in front of the blue wall's tag 7, turned back towards it (yaw 170 deg,
    pitched 5 deg down): the record's WPILib pose is that Pose3d (x forward, y left, z up)."""
    from posekit.records import camera_record

    wall = wpilib_field((7, (0.0, 4.0, 1.45), 0.0))
    layout = Layout.from_dict(wall, source="field.json")
    assert layout.world == "wpilib"
    wpilib = Rotation.from_euler("ZYX", [170.0, 5.0, 0.0], degrees=True).as_matrix()
    to_opencv = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # columns
    cam2field = Transform(wpilib @ to_opencv.T, [3.0, 4.2, 1.2])
    image, camera = render_layout(layout, cam2field)
    detections = posekit.detect(image, camera=camera, tag_size=0.1651)
    location = locate_camera(detections, camera, layout)
    record = camera_record("x.png", None, location, wpilib=True)["cam2field_wpilib"]
    np.testing.assert_allclose(record["t"], [3.0, 4.2, 1.2], atol=0.01)
    assert record["yaw_deg"] == pytest.approx(170.0, abs=0.5)
    assert record["pitch_deg"] == pytest.approx(5.0, abs=0.5)
    assert record["roll_deg"] == pytest.approx(0.0, abs=0.5)
    np.testing.assert_allclose(record["R"], wpilib, atol=0.01)
    w, x, y, z = record["quat_wxyz"]
    np.testing.assert_allclose(Rotation.from_quat([x, y, z, w]).as_matrix(), wpilib, atol=0.01)
    assert "cam2field_wpilib" not in camera_record("x.png", None, location)
