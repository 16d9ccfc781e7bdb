"""Camera files: every format loads to the same K and distortion; malformed ones say why."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from posekit import Camera, CameraFileError, InvalidInputError

K = np.array([[612.5, 0.0, 321.25], [0.0, 611.75, 243.5], [0.0, 0.0, 1.0]])
DIST = np.array([0.1, -0.25, 0.001, -0.002, 0.05])


def _opencv_yaml(key_k: str = "camera_matrix", key_d: str = "distortion_coefficients") -> str:
    k = ", ".join(repr(float(v)) for v in K.ravel())
    d = ", ".join(repr(float(v)) for v in DIST)
    return (
        "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n"
        f"{key_k}: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ {k} ]\n"
        f"{key_d}: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: [ {d} ]\n"
    )


def _ros_yaml(model: str = "plumb_bob", dist: np.ndarray = DIST) -> str:
    return (
        "image_width: 640\nimage_height: 480\ncamera_name: webcam\n"
        f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: {K.ravel().tolist()}\n"
        f"distortion_model: {model}\n"
        f"distortion_coefficients:\n  rows: 1\n  cols: {dist.size}\n  data: {dist.tolist()}\n"
        "rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n"
    )


def _plain_json() -> str:
    return json.dumps(
        {
            "fx": K[0, 0],
            "fy": K[1, 1],
            "cx": K[0, 2],
            "cy": K[1, 2],
            "dist": DIST.tolist(),
            "width": 640,
            "height": 480,
        }
    )


def _opencv_json(key_k: str = "cameraMatrix", key_d: str = "dist_coeffs") -> str:
    def mat(a: np.ndarray) -> dict[str, object]:
        a2 = a.reshape(1, -1) if a.ndim == 1 else a
        return {
            "type_id": "opencv-matrix",
            "rows": a2.shape[0],
            "cols": a2.shape[1],
            "dt": "d",
            "data": a2.ravel().tolist(),
        }

    return json.dumps({"image_width": 640, "image_height": 480, key_k: mat(K), key_d: mat(DIST)})


@pytest.mark.parametrize(
    ("name", "text"),
    [
        ("opencv.yaml", _opencv_yaml()),
        ("opencv_camelcase.yml", _opencv_yaml("cameraMatrix", "dist_coeffs")),
        ("ros.yaml", _ros_yaml()),
        ("plain.json", _plain_json()),
        ("opencv.json", _opencv_json()),
    ],
)
def test_every_format_loads_the_same_camera(tmp_path: Path, name: str, text: str) -> None:
    path = tmp_path / name
    path.write_text(text)
    cam = Camera.from_file(path)
    np.testing.assert_array_equal(cam.K, K)
    np.testing.assert_array_equal(cam.dist, DIST)
    assert cam.size == (640, 480) and cam.model == "pinhole"


@pytest.mark.parametrize("suffix", [".yaml", ".xml", ".json"])
def test_written_filestorage_reads_back(tmp_path: Path, suffix: str) -> None:
    cam = Camera(K, DIST, 640, 480)
    path = tmp_path / f"cam{suffix}"
    cam.to_file(path)
    back = Camera.from_file(path)
    np.testing.assert_array_equal(back.K, K)
    np.testing.assert_array_equal(back.dist, DIST)
    assert back.size == (640, 480)


@pytest.mark.parametrize(
    ("model", "dist", "expected"),
    [
        ("rational_polynomial", np.arange(1, 9) * 1e-3, "pinhole"),
        ("equidistant", np.array([0.01, -0.02, 0.003, -0.0004]), "fisheye"),
    ],
)
def test_ros_distortion_models(tmp_path: Path, model: str, dist: np.ndarray, expected: str) -> None:
    path = tmp_path / "info.yaml"
    path.write_text(_ros_yaml(model, dist))
    cam = Camera.from_file(path)
    assert cam.model == expected
    np.testing.assert_array_equal(cam.dist, dist)


def test_undistort_and_project_are_inverse_for_both_models() -> None:
    rng = np.random.default_rng(0)
    pixels = rng.uniform([50, 50], [590, 430], (100, 2))
    for cam in (
        Camera(K, DIST, 640, 480),
        Camera(K, [0.01, -0.02, 0.003, -0.0004], 640, 480, model="fisheye"),
    ):
        back = cam.distort_points(cam.undistort_points(pixels))
        assert np.abs(back - pixels).max() < 1e-6


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("empty.yaml", "", r"empty.yaml: expected a mapping of calibration keys, got NoneType"),
        ("list.json", "[1, 2]", r"list.json: expected a mapping of calibration keys, got list"),
        ("bad.json", "{", r"bad.json: not valid JSON \(line 1"),
        ("bad.yaml", "a: [1, 2", r"bad.yaml: not valid YAML"),
        ("nok.yaml", "image_width: 640\n", r"nok.yaml: key 'camera_matrix': expected a 3x3 camera"),
        (
            "shape.yaml",
            "camera_matrix:\n  rows: 2\n  cols: 3\n  data: [1, 0, 1, 0, 1, 1]\n",
            r"shape.yaml: key 'camera_matrix': expected a 3x3 matrix, got shape \(2, 3\)",
        ),
        (
            "rows.yaml",
            "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 1]\n",
            r"rows.yaml: key 'camera_matrix': expected rows x cols = 3 x 3 numbers, got 3",
        ),
        (
            "text.yaml",
            "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [a, b, c, d, e, f, g, h, i]\n",
            r"text.yaml: key 'camera_matrix': expected numbers",
        ),
        (
            "dist.yaml",
            "camera_matrix: [600, 0, 320, 0, 600, 240, 0, 0, 1]\n"
            "distortion_coefficients: [1, 2, 3]\n",
            r"dist.yaml: key 'distortion_coefficients': expected 0, 4, 5, 8, 12 or 14",
        ),
        (
            "fx.json",
            '{"fx": "wide", "fy": 1, "cx": 1, "cy": 1}',
            r"fx.json: key 'fx': expected a number, got 'wide'",
        ),
        (
            "cy.json",
            '{"fx": 1, "fy": 1, "cx": 1}',
            r"cy.json: key 'cy': expected a number, got none",
        ),
        (
            "width.json",
            '{"fx": 600, "fy": 600, "cx": 1, "cy": 1, "width": -3}',
            r"width.json: key 'width': expected a positive integer, got -3",
        ),
        (
            "model.yaml",
            "camera_matrix: [600, 0, 320, 0, 600, 240, 0, 0, 1]\ndistortion_model: banana\n",
            r"model.yaml: key 'distortion_model': expected one of",
        ),
        (
            "singular.yaml",
            "camera_matrix: [0, 0, 320, 0, 0, 240, 0, 0, 1]\n",
            r"singular.yaml: Expected K to be invertible",
        ),
        (
            "nan.yaml",
            "camera_matrix: [.nan, 0, 320, 0, 600, 240, 0, 0, 1]\n",
            r"nan.yaml: key 'camera_matrix': expected finite numbers",
        ),
    ],
)
def test_malformed_camera_files_name_file_key_and_expectation(
    tmp_path: Path, name: str, text: str, message: str
) -> None:
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(CameraFileError, match=message):
        Camera.from_file(path)


def test_missing_camera_file(tmp_path: Path) -> None:
    with pytest.raises(CameraFileError, match=r"nope\.yaml: no such camera file"):
        Camera.from_file(tmp_path / "nope.yaml")


def test_from_fov_and_scaled() -> None:
    cam = Camera.from_fov(1280, 720, 90.0)
    assert cam.fx == pytest.approx(640.0) and cam.cx == 639.5 and cam.cy == 359.5
    half = cam.scaled(640, 360)
    assert half.fx == pytest.approx(320.0) and half.cx == pytest.approx(319.5)
    with pytest.raises(InvalidInputError, match="hfov_deg in"):
        Camera.from_fov(1280, 720, 180.0)
    with pytest.raises(InvalidInputError, match="to be 1280x720 as calibrated, got 640x360"):
        cam.check_image_size(640, 360)
    with pytest.raises(InvalidInputError, match="4 fisheye distortion coefficients, got 5"):
        Camera(K, DIST, model="fisheye")


def test_malformed_opencv_matrix_node(tmp_path: Path) -> None:
    path = tmp_path / "broken.yml"
    path.write_text(
        "%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
        "   data: [ one, two ]\n"
    )
    with pytest.raises(CameraFileError, match=r"broken.yml: key 'camera_matrix': expected"):
        Camera.from_file(path)


def test_to_file_into_a_missing_folder_names_the_file(tmp_path) -> None:
    """Used to raise cv2.error 'Emitter is not available' from FileStorage.write."""
    from posekit.errors import OutputError

    camera = Camera(np.array([[900.0, 0, 640], [0, 900.0, 360], [0, 0, 1]]))
    target = tmp_path / "missing" / "camera.yaml"
    with pytest.raises(OutputError, match=r"missing/camera\.yaml: cannot write a camera file"):
        camera.to_file(target)
    camera.to_file(tmp_path / "camera.yaml")
    assert Camera.from_file(tmp_path / "camera.yaml").K[0, 0] == 900.0


def test_a_fisheye_lens_with_zero_coefficients_is_still_undistorted() -> None:
    """OpenCV's fisheye model with k1..k4 = 0 is the equidistant projection (r = f theta), not
    the pinhole one (r = f tan theta): its pixels must still be undistorted. Read as a
    pinhole, a point 40 deg off axis lands 87 px away (corners of tags 4.4 px off on renders)."""
    import cv2

    K = np.array([[620.0, 0.0, 639.5], [0.0, 620.0, 359.5], [0.0, 0.0, 1.0]])
    camera = Camera(K, np.zeros(4), model="fisheye")
    assert camera.has_distortion
    angles = np.radians([0.0, 10.0, 25.0, 40.0])
    points = np.stack([np.sin(angles), np.zeros(4), np.cos(angles)], -1).reshape(-1, 1, 3)
    pixels, _ = cv2.fisheye.projectPoints(points, np.zeros(3), np.zeros(3), K, np.zeros(4))
    ideal = camera.undistort_points(pixels.reshape(-1, 2))
    pinhole = points[:, 0, :2] / points[:, 0, 2:] * 620.0 + [639.5, 359.5]
    np.testing.assert_allclose(ideal, pinhole, atol=1e-6)
    np.testing.assert_allclose(camera.distort_points(pinhole), pixels.reshape(-1, 2), atol=1e-6)
    assert abs(pixels[3, 0, 0] - pinhole[3, 0]) > 85.0
