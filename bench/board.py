"""Corners on real photos against a board's known geometry: the OpenCV ChArUco photos.

Run: ``.venv/bin/python bench/board.py [--passes 3]``

The five photos of ``../shared/realdata/opencv-contrib-aruco`` that the tutorial camera file
was calibrated from (``choriginal.jpg``, ``chocclusion_original.jpg``, ``img_00/02/03.jpg``;
5x7 ChArUco board, 0.04 m squares, 0.02 m DICT_6X6_250 markers, 13-17 markers a photo,
cells about 2.6 px). Each row's marker corners, on the markers every row finds, are fitted
with the board's pose (``cv2.solvePnP`` then ``solvePnPRefineLM``, the calibrated camera);
the residual is the distance of each corner to its board point's projection. The print,
the calibration and the board's flatness put a floor under it for every row alike, so the
rows compare by it; the AprilTag-style corners' constant pixel offset moves the pose, not
the residual.

Rows: posekit's aruco backend with OpenCV's ``subpix`` corners (its default) and with
``apriltag`` ones, each with posekit's edge fit (its default) and without (``none``); and
OpenCV's ``ArucoDetector`` alone with each of its corner refinements. Columns: RMS and
median residual (px) per photo, refined markers (posekit rows) and time per photo (best of
``--passes``) over OpenCV's default detector's in the same run.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

import posekit
from data_synth.evaluate import board_residuals, charuco_marker_points
from posekit.image import GrayImage, load_image, to_gray

FOLDER = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "opencv-contrib-aruco"
PHOTOS = ("choriginal.jpg", "chocclusion_original.jpg", "img_00.jpg", "img_02.jpg", "img_03.jpg")
Corners = dict[int, np.ndarray]


def opencv_row(method: int) -> Callable[[GrayImage], tuple[Corners, int]]:
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = method
    detector = cv2.aruco.ArucoDetector(dictionary, params)

    def run(gray: GrayImage) -> tuple[Corners, int]:
        found, ids, _ = detector.detectMarkers(gray)
        flat = np.asarray(ids if ids is not None else [], dtype=np.int64).reshape(-1)
        return {
            int(i): np.asarray(c, dtype=np.float64).reshape(4, 2)
            for c, i in zip(found, flat, strict=True)
        }, 0

    return run


def posekit_row(
    camera: posekit.Camera, corners: str, refine: str
) -> Callable[[GrayImage], tuple[Corners, int]]:
    detector = posekit.Detector(
        ("DICT_6X6_250",), backend="aruco", camera=camera, refine=refine,
        corner_refinement=corners,
    )  # fmt: skip

    def run(gray: GrayImage) -> tuple[Corners, int]:
        dets = detector.detect(gray)
        return {d.id: d.corners for d in dets}, sum(d.refined for d in dets)

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--passes", type=int, default=3)
    args = parser.parse_args()
    if not FOLDER.is_dir():
        print(f"real photos: not present at {FOLDER}; skipped")
        return
    camera = posekit.Camera.from_file(FOLDER / "tutorial_camera_charuco.yml")
    board = charuco_marker_points((5, 7), 0.04, 0.02, "DICT_6X6_250")
    grays = [to_gray(load_image(FOLDER / name)) for name in PHOTOS]
    rows = {
        "posekit subpix": posekit_row(camera, "subpix", "edges"),
        "posekit subpix none": posekit_row(camera, "subpix", "none"),
        "posekit apriltag": posekit_row(camera, "apriltag", "edges"),
        "posekit apriltag none": posekit_row(camera, "apriltag", "none"),
        "opencv subpix": opencv_row(cv2.aruco.CORNER_REFINE_SUBPIX),
        "opencv none": opencv_row(cv2.aruco.CORNER_REFINE_NONE),
        "opencv contour": opencv_row(cv2.aruco.CORNER_REFINE_CONTOUR),
        "opencv apriltag": opencv_row(cv2.aruco.CORNER_REFINE_APRILTAG),
    }
    results: dict[str, tuple[list[tuple[Corners, int]], float]] = {}
    for name, run in rows.items():
        best = float("inf")
        outputs: list[tuple[Corners, int]] = []
        for _ in range(args.passes):
            start = time.perf_counter()
            outputs = [run(gray) for gray in grays]
            best = min(best, (time.perf_counter() - start) / len(grays))
        results[name] = (outputs, best)
    baseline = results["opencv none"][1]
    print(f"board residual (px) per photo: {', '.join(PHOTOS)}")
    print(f"{'row':22s} {'rms':>31s} {'median':>31s} {'refined':>8s} {'ms':>6s} {'x cv':>5s}")
    for name, (outputs, seconds) in results.items():
        rms, median = [], []
        for k in range(len(grays)):
            common = set(board).intersection(*(set(r[0][k][0]) for r in results.values()))
            e = board_residuals({i: outputs[k][0][i] for i in common}, board, camera)
            rms.append(float(np.sqrt((e**2).mean())))
            median.append(float(np.median(e)))
        refined = sum(n for _, n in outputs)
        total = sum(len(c) for c, _ in outputs)
        shown = f"{refined}/{total}" if name.startswith("posekit") else ""
        print(
            f"{name:22s} {' '.join(f'{v:5.3f}' for v in rms):>31s} "
            f"{' '.join(f'{v:5.3f}' for v in median):>31s} {shown:>8s} "
            f"{seconds * 1e3:6.1f} {seconds / baseline:5.2f}"
        )


if __name__ == "__main__":
    main()
