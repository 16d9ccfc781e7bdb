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
