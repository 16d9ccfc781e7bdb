"""Detection accuracy and speed on rendered scenes, against the libraries in the same run.

Run: ``.venv/bin/python bench/accuracy.py [--preset standard] [--scenes 150] [--seed 0]``

Every configuration sees the same images and feeds its corners to the same pose code
(posekit.estimate_pose: IPPE_SQUARE + LM). Time per image is the best of 3 passes, one thread.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

import posekit
from data_synth.dataset import dataset_specs
from data_synth.evaluate import match_detections, summarize
from data_synth.render import render_scene
from posekit.backends.apriltag import APRILTAG_PIXEL_OFFSET, AprilTagBackend
from posekit.backends.aruco import ArucoBackend
from posekit.detection import Detection


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="standard")
    parser.add_argument("--scenes", type=int, default=150)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--passes", type=int, default=3)
    args = parser.parse_args()

    # One camera for all scenes (as posekit synth writes them), so detectors can be given it.
    specs = dataset_specs(args.preset, args.scenes, args.seed)
    t0 = time.perf_counter()
    scenes = [(spec, *render_scene(spec)) for spec in specs]
    print(
        f"rendered {len(scenes)} '{args.preset}' scenes in {time.perf_counter() - t0:.1f} s, "
        f"{sum(len(s[2]) for s in scenes)} tags"
    )
    camera = specs[0].camera_model()

    def with_poses(dets: list[Detection], cam: posekit.Camera) -> list[Detection]:
        return [d.with_pose(posekit.estimate_pose(d, cam, 0.16)) for d in dets]

    lib2 = AprilTagBackend(decimate=2.0)
    lib1 = AprilTagBackend(decimate=1.0)
    aruco = ArucoBackend()

    def shifted(backend: AprilTagBackend) -> Callable[[np.ndarray], list[Detection]]:
        def run(gray: np.ndarray) -> list[Detection]:
            # Undo posekit's convention change: the corners exactly as the library gives them.
            return [
                d.with_corners(d.corners + APRILTAG_PIXEL_OFFSET, refined=False)
                for d in backend.detect(gray)
            ]

        return run

    configs: dict[str, tuple[Callable[[np.ndarray], list[Detection]], bool]] = {
        "apriltag d2, library corners (+0.5 px)": (shifted(lib2), True),
        "apriltag d2, offset removed": (lib2.detect, True),
        "apriltag d1, offset removed": (lib1.detect, True),
        "aruco subpix": (aruco.detect, True),
    }
    detectors = {
        # The camera lets the edge fit work in undistorted coordinates (straight sides).
        "posekit default (apriltag)": posekit.Detector(camera=camera),
        "posekit aruco + edge fit": posekit.Detector(backend="aruco", camera=camera),
    }
    for name, det in detectors.items():
        configs[name] = (det.detect, True)

    bare_time = float("inf")
    for _ in range(args.passes):
        start = time.perf_counter()
        for _spec, image, _truth in scenes:
            lib2.detect(image)
        bare_time = min(bare_time, (time.perf_counter() - start) / len(scenes))

    print(
        f"{'configuration':42s} {'recall':>7s} {'corner px':>10s} {'rot deg':>8s} "
        f"{'range %':>8s} {'p95 rot':>8s} {'flips':>5s} {'ms/img':>7s} {'vs lib d2':>9s}"
    )
    for name, (run, _) in configs.items():
        matches_all = []
        fps = 0
        best = float("inf")
        for pass_index in range(args.passes):
            start = time.perf_counter()
            outputs = [run(image) for _spec, image, _truth in scenes]
            best = min(best, (time.perf_counter() - start) / len(scenes))
            if pass_index == 0:
                for (spec, _image, truth), dets in zip(scenes, outputs, strict=True):
                    cam = spec.camera_model()
                    matches, fp = match_detections(with_poses(dets, cam), truth)
                    matches_all.extend(matches)
                    fps += len(fp)
        s = summarize(matches_all, fps)
        print(
            f"{name:42s} {s.recall:7.3f} {s.corner_median:10.4f} {s.rotation_median:8.4f} "
            f"{s.range_median:8.4f} {s.rotation_p95:8.3f} {s.flips:5d} {best * 1e3:7.1f} "
            f"{best / bare_time:8.2f}x"
        )
    print(
        f"(library at decimation 2, one thread: {bare_time * 1e3:.1f} ms per image; "
        f"camera fx {camera.fx:.0f})"
    )


if __name__ == "__main__":
    main()
