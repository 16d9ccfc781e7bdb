"""Real photographs with their publishers' ground truth (skipped where ../shared is absent)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

import posekit
from posekit.backends.apriltag import APRILTAG_PIXEL_OFFSET
from posekit.families import Family

pytestmark = pytest.mark.realdata


def _apriltag_reference(path: Path) -> list[np.ndarray]:
    corners = []
    for line in path.read_text().splitlines():
        numbers = [float(x) for x in re.findall(r"-?\d+(?:\.\d+)?", line)]
        if numbers:
            corners.append(np.array(numbers[1:9]).reshape(4, 2))
    return corners


def test_apriltag_reference_corners_after_the_convention_change(realdata: Path) -> None:
    """The library's 47 reference corners: posekit's corners, turned back into the library's
    convention (order p0..p3 = bl, br, tr, tl; +0.5 px), land within 0.5 px of them."""
    folder = realdata / "apriltag-aprilrobotics"
    total = 0
    for txt in sorted(folder.glob("*.txt")):
        reference = _apriltag_reference(txt)
        # The reference's settings: full resolution, no edge refinement, the C default hamming.
        found = posekit.detect(
            txt.with_suffix(".jpg"), decimate=1.0, refine_edges=False, refine=False, max_hamming=2
        )
        assert len(found) == len(reference), txt.name
        library = [d.corners[[3, 2, 1, 0]] + APRILTAG_PIXEL_OFFSET for d in found]
        for ref in reference:
            best = min(np.abs(c - ref).max() for c in library)
            assert best < 0.5, (txt.name, ref.tolist())
        total += len(reference)
    assert total == 47


def test_edge_refinement_stays_near_the_reference_corners(realdata: Path) -> None:
    folder = realdata / "apriltag-aprilrobotics"
    for txt in sorted(folder.glob("*.txt")):
        reference = _apriltag_reference(txt)
        found = posekit.detect(txt.with_suffix(".jpg"), decimate=1.0, refine_edges=False)
        assert len(found) == len(reference)
        ours = [d.corners for d in found]
        for ref in reference:
            converted = ref[[3, 2, 1, 0]] - APRILTAG_PIXEL_OFFSET
            assert min(np.abs(c - converted).max() for c in ours) < 1.0


@pytest.mark.parametrize(
    "image",
    ["singlemarkersoriginal.jpg", "gboriginal.png", "choriginal.jpg", "chocclusion_original.jpg"],
)
def test_opencv_gold_corners(realdata: Path, image: str) -> None:
    """OpenCV's own regression corners (integers, its test accepts 1 px), every marker found.
    They come from OpenCV's unrefined contours, so they are compared with OpenCV's settings."""
    folder = realdata / "opencv-contrib-aruco"
    gold = json.loads((folder / "gold_corners.json").read_text())["images"][image]
    if gold["dictionary"].endswith(".yml"):
        family: str | Family = Family.from_dictionary_file(folder / gold["dictionary"])
    else:
        family = gold["dictionary"]
    found = {
        d.id: d
        for d in posekit.detect(
            folder / image,
            families=(family,),
            backend="aruco",
            corner_refinement="none",
            refine=False,
        )
    }
    assert set(found) >= {int(k) for k in gold["markers"]}
    for key, corners in gold["markers"].items():
        assert np.abs(found[int(key)].corners - np.array(corners)).max() <= 1.0 + 1e-9, key
    # posekit's defaults (sub-pixel corners) find the same markers, a pixel or two away.
    default = {d.id: d for d in posekit.detect(folder / image, families=(family,), backend="aruco")}
    assert set(default) == set(found)
    for key, corners in gold["markers"].items():
        assert np.abs(default[int(key)].corners - np.array(corners)).max() < 2.5, key


CHARUCO_PHOTOS = (
    "choriginal.jpg",
    "chocclusion_original.jpg",
    "img_00.jpg",
    "img_02.jpg",
    "img_03.jpg",
)


def test_refined_corners_fit_a_real_charuco_board_better_than_the_backends(
    realdata: Path,
) -> None:
    """The five ChArUco photos the tutorial camera was calibrated from (13-17 DICT_6X6_250
    markers each, cells about 2.6 px): every marker's corners against the board's geometry
    under the board pose that fits them (``board_residuals``; bench/board.py prints all
    rows). The edge fit's corners are closer than OpenCV's sub-pixel ones on every photo (RMS
    0.48-0.72 against 0.76-0.95 px, medians about half). These sharpened photos' edges fit
    0.06-0.17 px wide, and the fit refused every side narrower than 0.1 px: 3 of 81 markers
    were refined, and the corners were the backend's."""
    from data_synth.evaluate import board_residuals, charuco_marker_points

    folder = realdata / "opencv-contrib-aruco"
    camera = posekit.Camera.from_file(folder / "tutorial_camera_charuco.yml")
    board = charuco_marker_points((5, 7), 0.04, 0.02, "DICT_6X6_250")
    refined = 0
    for name in CHARUCO_PHOTOS:
        rms = {}
        for refine in ("edges", "none"):
            dets = posekit.detect(
                folder / name, families=("DICT_6X6_250",), backend="aruco", camera=camera,
                refine=refine,
            )  # fmt: skip
            refined += sum(d.refined for d in dets)
            e = board_residuals({d.id: d.corners for d in dets}, board, camera)
            rms[refine] = float(np.sqrt((e**2).mean()))
        assert rms["edges"] < 0.9 * rms["none"], (name, rms)
    assert refined >= 50


def test_duckietown_rotation_series_follows_the_yaw(realdata: Path) -> None:
    """Rectified robot photos of one 0.065 m tag yawed by the angle in the file name: the tag's
    rotation relative to the 0-degree photo follows that angle (about 5 degrees apart at most,
    as published), and the distance stays about 0.30 m."""
    folder = realdata / "dt-apriltags-duckietown"
    info = yaml.safe_load((folder / "test_info.yaml").read_text())["rotation_test"]
    K = np.array(info["K"], dtype=float).reshape(3, 3)
    camera = posekit.Camera(K, width=info["width"], height=info["height"])
    poses = {}
    for name in info["files"]:
        angle = int(re.search(r"rotation_(-?\d+)", name).group(1))  # type: ignore[union-attr]
        (det,) = posekit.detect(folder / name, camera=camera, tag_size=info["tag_size"])
        assert det.pose is not None
        poses[angle] = det.pose
    reference = poses[0].tag2cam.R
    for angle, pose in poses.items():
        relative = np.degrees(posekit.angle_between(pose.tag2cam.R, reference))
        assert abs(relative - abs(angle)) < 6.0, angle
        assert 0.2 < pose.distance < 0.4
        assert pose.pnp_agreement_deg < 1e-9
