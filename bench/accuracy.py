"""posekit against the bare AprilTag library, side by side: renders and the shared real photos.

Run: ``.venv/bin/python bench/accuracy.py [--presets standard,small,far] [--scenes 40]``

Rows, all in one run and on the same images:

- ``posekit``: ``posekit.Detector`` with its defaults (the camera of the scene, the truth's sizes);
- ``posekit sharp0``: the same with ``sharpening=0`` (no camera sharpening looked for or
  fitted: the default's cost and gain from it);
- ``posekit tmpl``: the same with ``refine="template"`` (small tags fitted whole);
- ``posekit d1.5`` / ``posekit d1``: the same at ``decimate=1.5`` and ``1`` (``--decimate``);
- ``library d2`` / ``library d1``: apriltag-python as its constructor builds it (one thread,
  ``maxhamming=1``, edge refinement on) at decimation 2 and 1, with the library's half-pixel
  offset removed (docs/conventions.md) and the same pose code (``posekit.estimate_pose``).

Columns, per preset (rendered, ground truth):

- ``recall``: tags fully in view that were found; ``ghosts``: detections that match no tag;
- ``corner``: median corner error (px) on the tags *every* row found, so the rows compare on the
  same tags; ``own``: the median over the row's own detections;
- ``rot`` / ``range``: median rotation error (deg) and range error (%) on the common tags;
- ``chi2``: the mean, over the row's own detections, of the corners' chi-square per degree of
  freedom against the truth under the covariance posekit reports for them
  (``data_synth.evaluate.corner_chi2``; 1 where it is honest), and ``chi2 med`` its median
  over the chi-square median's (0.918), which the few corners with a large systematic error
  do not move;
- ``ms`` and ``x d2``: time per image (best of ``--passes``) and its ratio to ``library d2``.

Per shared real set (``../shared/realdata``, skipped when absent): recall of the tags the
library finds at decimation 1 with no bit corrected (the reference the issue sets); ghosts on
all 36 photos for families none of them holds (tag16h5 and tag25h9 through the AprilTag rows,
the ArUco 4x4 dictionaries through posekit's aruco backend and OpenCV's defaults); and, for
the aprilrobotics photos, the distance to the corners that set publishes (the library's own at
decimation 1 without edge refinement, so a check of agreement, not of truth). The same ghost
counts follow on the 200 ``negatives`` renders (textures and random quads, seed 3).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

import posekit
from data_synth.dataset import dataset_specs
from data_synth.evaluate import Match, corner_chi2, detector_for, match_detections
from data_synth.presets import make_scenes
from data_synth.render import TagTruth, render_scene
from posekit.backends.apriltag import APRILTAG_PIXEL_OFFSET, from_library
from posekit.detection import Detection
from posekit.families import get_family, opencv_dictionary
from posekit.image import GrayImage, load_image, to_gray

REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"
REAL_SETS = {
    "apriltag-aprilrobotics": "*.jpg",
    "dt-apriltags-duckietown": "*.png",
}
Run = Callable[[GrayImage], list[Detection]]
#: The median of a chi-square of 8 degrees of freedom, per degree of freedom.
CHI2_MEDIAN_8 = 0.9180


def library(families: Sequence[str], decimate: float) -> Run:
    """apriltag-python with its constructor's defaults, corners in posekit's convention."""
    import apriltag

    detectors = [(f, apriltag.apriltag(f, decimate=decimate)) for f in families]

    def run(gray: GrayImage) -> list[Detection]:
        return [
            from_library(det, family)
            for family, detector in detectors
            for det in detector.detect(gray)
        ]

    return run


def timed(run: Run, images: Sequence[GrayImage], passes: int) -> tuple[list[Any], float]:
    best = float("inf")
    outputs: list[Any] = []
    for _ in range(passes):
        start = time.perf_counter()
        outputs = [run(image) for image in images]
        best = min(best, (time.perf_counter() - start) / len(images))
    return outputs, best


def _median(values: Sequence[float]) -> float:
    finite = [v for v in values if np.isfinite(v)]
    return float(np.median(finite)) if finite else float("nan")


def bench_preset(preset: str, scenes: int, seed: int, passes: int) -> None:
    specs = dataset_specs(preset, scenes, seed)
    rendered = [render_scene(spec) for spec in specs]
    images = [to_gray(image) for image, _ in rendered]
    truths: list[TagTruth] = [t for _, scene in rendered for t in scene]
    camera = specs[0].camera_model()
    families = sorted({t.family for t in truths}) or ["tag36h11"]
    if any(posekit.get_family(f).apriltag is None for f in families):
        print(f"\n{preset}: families {families} are not AprilTag's; skipped")
        return
    posekit_default = detector_for(truths, camera)
    posekit_plain = detector_for(truths, camera, sharpening=0)
    posekit_template = detector_for(truths, camera, refine="template")
    posekit_d15 = detector_for(truths, camera, decimate=1.5)
    posekit_d1 = detector_for(truths, camera, decimate=1.0)
    sizes = {(t.family, t.id): t.size for t in truths}

    def posed(run: Run) -> Run:
        def with_pose(gray: GrayImage) -> list[Detection]:
            return [
                d.with_pose(posekit.estimate_pose(d, camera, sizes.get((d.family, d.id), 0.16)))
                for d in run(gray)
            ]

        return with_pose

    runs: dict[str, Run] = {
        "posekit": posekit_default.detect,
        "posekit sharp0": posekit_plain.detect,
        "posekit tmpl": posekit_template.detect,
        "posekit d1.5": posekit_d15.detect,
        "posekit d1": posekit_d1.detect,
        "library d2": posed(library(families, 2.0)),
        "library d1": posed(library(families, 1.0)),
    }
    results: dict[str, tuple[list[Match], int, float]] = {}
    for name, run in runs.items():
        outputs, seconds = timed(run, images, passes)
        matches: list[Match] = []
        ghosts = 0
        for dets, (_, scene) in zip(outputs, rendered, strict=True):
            found, extra = match_detections(dets, scene)
            matches.extend(m for m in found if m.truth.visible_fraction >= 1.0)
            ghosts += len(extra)
        results[name] = (matches, ghosts, seconds)

    def key(m: Match) -> tuple[int, str, int]:
        return (id(m.truth), m.truth.family, m.truth.id)

    common = set.intersection(
        *(
            {key(m) for m in matches if m.detection is not None}
            for matches, _, _ in results.values()
        )
    )
    bare = results["library d2"][2]
    print(
        f"\n{preset}: {len(images)} scenes, {len(results['posekit'][0])} tags in view, "
        f"{len(common)} found by every row"
    )
    print(
        f"{'row':14s} {'recall':>7s} {'ghosts':>6s} {'corner':>7s} {'own':>7s} "
        f"{'rot':>7s} {'range':>7s} {'flips':>5s} {'chi2':>6s} {'chi2 med':>8s} {'ms':>6s} "
        f"{'x d2':>5s}"
    )
    for name, (matches, ghosts, seconds) in results.items():
        shared = [m for m in matches if key(m) in common]
        found = [m for m in matches if m.detection is not None]
        chi2 = [corner_chi2(m, camera) for m in found]
        print(
            f"{name:14s} {len(found) / max(len(matches), 1):7.3f} {ghosts:6d} "
            f"{_median([e for m in shared for e in m.corner_errors]):7.4f} "
            f"{_median([e for m in found for e in m.corner_errors]):7.4f} "
            f"{_median([m.rotation_error_deg for m in shared]):7.4f} "
            f"{_median([m.range_error_pct for m in shared]):7.4f} "
            f"{sum(m.flipped for m in shared):5d} {np.nanmean(chi2) if chi2 else np.nan:6.2f} "
            f"{_median(chi2) / CHI2_MEDIAN_8:8.2f} {seconds * 1e3:6.1f} {seconds / bare:5.2f}"
        )


def _reference_corners(txt: Path) -> list[np.ndarray]:
    """The aprilrobotics set's published corners, in posekit's order and pixel convention."""
    corners = []
    for line in txt.read_text().splitlines():
        numbers = [
            float(x) for x in line.replace("(", " ").replace(")", " ").replace(",", " ").split()
        ]
        if len(numbers) >= 9:
            corners.append(
                np.array(numbers[1:9]).reshape(4, 2)[[3, 2, 1, 0]] - APRILTAG_PIXEL_OFFSET
            )
    return corners


def bench_real(passes: int) -> None:
    if not REALDATA.is_dir():
        print(f"\nreal photos: not present at {REALDATA}; skipped")
        return
    runs: dict[str, Run] = {
        "posekit": posekit.Detector().detect,
        "posekit sharp0": posekit.Detector(sharpening=0).detect,
        "posekit tmpl": posekit.Detector(refine="template").detect,
        "posekit d1.5": posekit.Detector(decimate=1.5).detect,
        "posekit d1": posekit.Detector(decimate=1.0).detect,
        "library d2": library(["tag36h11"], 2.0),
        "library d1": library(["tag36h11"], 1.0),
    }
    for folder, pattern in REAL_SETS.items():
        paths = sorted((REALDATA / folder).glob(pattern))
        images = [to_gray(load_image(p)) for p in paths]
        reference = [
            [d for d in dets if d.hamming == 0] for dets in map(runs["library d1"], images)
        ]
        published = (
            [_reference_corners(p.with_suffix(".txt")) for p in paths]
            if folder == "apriltag-aprilrobotics"
            else None
        )
        total = sum(map(len, reference))
        timings = {name: timed(run, images, passes) for name, run in runs.items()}
        bare = timings["library d2"][1]
        print(f"\n{folder}: {len(images)} photos, {total} reference tags (library d1, hamming 0)")
        print(
            f"{'row':14s} {'recall':>7s} {'extra':>6s} {'to published':>12s} "
            f"{'ms':>6s} {'x d2':>5s}"
        )
        for name, (outputs, seconds) in timings.items():
            hits = 0
            extra = 0
            distances: list[float] = []
            for i, dets in enumerate(outputs):
                for ref in reference[i]:
                    if any(np.linalg.norm(d.center - ref.center) < 3 for d in dets):
                        hits += 1
                extra += sum(
                    not any(np.linalg.norm(d.center - ref.center) < 3 for ref in reference[i])
                    for d in dets
                )
                if published is not None:
                    for corners in published[i]:
                        near = [np.abs(d.corners - corners).max() for d in dets]
                        if near and min(near) < 3:
                            distances.append(min(near))
            print(
                f"{name:14s} {hits / max(total, 1):7.3f} {extra:6d} "
                f"{_median(distances):12.3f} {seconds * 1e3:6.1f} {seconds / bare:5.2f}"
            )
    photos = sorted(REALDATA.glob("*/*.jpg")) + sorted(REALDATA.glob("*/*.png"))
    images = [to_gray(load_image(p)) for p in photos]
    bench_ghosts(images, f"the {len(images)} shared photos")


def bench_ghosts(images: Sequence[GrayImage], what: str) -> None:
    """Detections of weak families on images that hold none."""
    print(f"\nghosts on {what} (none holds these families)")
    for family in ("tag16h5", "tag25h9"):
        counts = {
            "posekit": posekit.Detector(family, refine=False),
            "posekit d1": posekit.Detector(family, refine=False, decimate=1.0),
        }
        row = [f"{name} {sum(len(det.detect(g)) for g in images)}" for name, det in counts.items()]
        for decimate in (2.0, 1.0):
            run = library([family], decimate)
            row.append(f"library d{decimate:g} {sum(len(run(g)) for g in images)}")
        print(f"  {family:12s} " + ", ".join(row))
    for family in (
        "DICT_4X4_50",
        "DICT_4X4_100",
        "DICT_4X4_250",
        "DICT_4X4_1000",
        "tag16h5",
        "tag25h9",
    ):
        det = posekit.Detector(family, backend="aruco", refine=False)
        kept = posekit.Detector(family, backend="aruco", refine=False, refuse_misread=False)
        opencv = cv2.aruco.ArucoDetector(opencv_dictionary(get_family(family)))
        ours = sum(len(det.detect(g)) for g in images)
        misread = sum(len(kept.detect(g)) for g in images)
        theirs = sum(
            0 if ids is None else len(ids)
            for _, ids, _ in (opencv.detectMarkers(g) for g in images)
        )
        print(
            f"  {family:12s} posekit aruco {ours} ({misread} with --keep-misread), "
            f"OpenCV ArucoDetector defaults {theirs}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", default="standard,small,far,photo,crowded,tag16h5")
    parser.add_argument("--scenes", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--passes", type=int, default=3)
    parser.add_argument("--no-real", action="store_true", help="renders only")
    args = parser.parse_args()
    for preset in args.presets.split(","):
        if preset:
            bench_preset(preset, args.scenes, args.seed, args.passes)
    if not args.no_real:
        bench_real(args.passes)
    negatives = [to_gray(render_scene(spec)[0]) for spec in make_scenes("negatives", 200, seed=3)]
    bench_ghosts(negatives, "the 200 `negatives` renders (seed 3)")


if __name__ == "__main__":
    main()
