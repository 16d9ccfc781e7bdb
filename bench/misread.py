"""What refusing misread markers costs: detection of a weak family with and without the check.

Run: ``.venv/bin/python bench/misread.py [--passes 15]``

The checks (``posekit.misread``): ``finer_markers`` reads each weak-family detection on the
finer grids and compares two markers' images for the few whose reading comes near a finer
code; ``unprinted`` fits each one's own marker image and judges its flat white paper. The images
are GridBoards of 35 markers (5x7, 1280x720, blur 0.8) of DICT_4X4_50 and DICT_5X5_100. Each
row times ``Detector.detect`` with ``refuse_misread=False`` (the baseline) and with the
default, with the edge fit off and on, in the same run; the ratio is the check's over it.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

import posekit


def board_image(dictionary: int) -> np.ndarray:
    """A 5x7 GridBoard of 35 markers, 660 px tall, on a 1280x720 white canvas, blurred."""
    board = cv2.aruco.GridBoard((5, 7), 0.04, 0.01, cv2.aruco.getPredefinedDictionary(dictionary))
    canvas = np.full((720, 1280), 255, np.uint8)
    canvas[30:690, 400:880] = board.generateImage((480, 660), marginSize=20)
    return np.asarray(cv2.GaussianBlur(canvas, (0, 0), 0.8))


def best_time(detector: posekit.Detector, image: np.ndarray, passes: int) -> tuple[int, float]:
    found = len(detector.detect(image))
    best = float("inf")
    for _ in range(passes):
        start = time.perf_counter()
        detector.detect(image)
        best = min(best, time.perf_counter() - start)
    return found, best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--passes", type=int, default=15)
    args = parser.parse_args()
    print(f"{'family':14s} {'refine':6s} {'markers':>7s} {'keep ms':>8s} {'check ms':>8s} ratio")
    for family, dictionary in (
        ("DICT_4X4_50", cv2.aruco.DICT_4X4_50),
        ("DICT_5X5_100", cv2.aruco.DICT_5X5_100),
    ):
        image = board_image(dictionary)
        for refine in (False, True):
            kept, base = best_time(
                posekit.Detector(family, backend="aruco", refine=refine, refuse_misread=False),
                image,
                args.passes,
            )
            checked, seconds = best_time(
                posekit.Detector(family, backend="aruco", refine=refine), image, args.passes
            )
            print(
                f"{family:14s} {refine!s:6s} {checked:3d}/{kept:<3d} {base * 1e3:8.2f} "
                f"{seconds * 1e3:8.2f} {seconds / base:5.2f}"
            )


if __name__ == "__main__":
    main()
