"""The edge fit's speed, against OpenCV's cornerSubPix on the same corners in the same run.

Run: ``.venv/bin/python bench/refine.py [--preset standard] [--scenes 40] [--passes 5]``

Both refine the AprilTag library's corners of the same rendered images. cornerSubPix (5x5
window, OpenCV's usual settings) is the baseline users reach for; the ratio is posekit's
time over it. The corner errors against the truth are printed beside the times.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from data_synth.dataset import dataset_specs
from data_synth.render import render_scene
from posekit.backends.apriltag import AprilTagBackend
from posekit.families import get_family
from posekit.image import to_gray
from posekit.refine import refine_quads_many


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="standard")
    parser.add_argument("--scenes", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--passes", type=int, default=5)
    args = parser.parse_args()

    specs = dataset_specs(args.preset, args.scenes, args.seed)
    rendered = [render_scene(spec) for spec in specs]
    grays = [to_gray(image) for image, _ in rendered]
    camera = specs[0].camera_model()
    backend = AprilTagBackend(decimate=1.0)
    found = [backend.detect(gray) for gray in grays]
    corners = [np.array([d.corners for d in dets]).reshape(-1, 4, 2) for dets in found]
    cells = [[get_family(d.family).width_at_border for d in dets] for dets in found]
    tags = sum(len(c) for c in corners)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 0.001)

    def subpix() -> list[np.ndarray]:
        out = []
        for gray, quads in zip(grays, corners, strict=True):
            points = quads.reshape(-1, 1, 2).astype(np.float32)
            if len(points):
                cv2.cornerSubPix(gray, points, (5, 5), (-1, -1), criteria)
            out.append(points.reshape(-1, 4, 2).astype(np.float64))
        return out

    def edge_fit() -> list[np.ndarray]:
        fits = refine_quads_many(grays, corners, cells, camera)
        return [np.array([f.corners for f in image]).reshape(-1, 4, 2) for image in fits]

    def best_time(run: object) -> tuple[float, list[np.ndarray]]:
        best, result = float("inf"), []
        for _ in range(args.passes):
            start = time.perf_counter()
            result = run()  # type: ignore[operator]
            best = min(best, time.perf_counter() - start)
        return best, result

    def error(result: list[np.ndarray]) -> float:
        errors = []
        for quads, dets, (_, truth) in zip(result, found, rendered, strict=True):
            by_id = {t.id: t.corners for t in truth}
            for quad, det in zip(quads, dets, strict=True):
                if det.id in by_id:
                    errors.extend(np.linalg.norm(quad - by_id[det.id], axis=1))
        return float(np.median(errors))

    base, base_result = best_time(subpix)
    ours, our_result = best_time(edge_fit)
    print(f"{args.preset}: {len(grays)} images, {tags} tags; best of {args.passes} passes")
    for name, seconds, result in (
        ("cornerSubPix 5x5", base, base_result),
        ("posekit edge fit", ours, our_result),
    ):
        print(f"{name:18s} {seconds / tags * 1e6:8.1f} us/tag   corner {error(result):.4f} px")
    print(f"ratio edge fit / cornerSubPix: {ours / base:.2f}")


if __name__ == "__main__":
    main()
