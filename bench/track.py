"""``posekit track`` against per-frame choices, on rendered sequences with per-frame truth.

Run: ``.venv/bin/python bench/track.py [--frames 300] [--seeds 11 12 13] [--passes 3]``

1. **Wrong solutions.** ``drift`` sequences (far, near-frontal tag; data_synth/sequence.py) at
   each seed, plus ``turn``, ``static`` and ``reenter``: the share of sightings after frame 10
   whose pose is the flipped one, per frame, tracked at once (``Tracker.update``, as for a
   live source) and tracked as ``posekit track`` does a recording (``lag_s=LAG_S``), at 30
   frames/s, with the tracked flips costing over ``FLIP_COST_DEG`` of rotation error; and the
   sightings each wrote (none may be dropped). Target: on sequences whose per-frame choice is
   wrong in >= 10 % of frames, tracked <= 0.5 %. Beside them, ``oracle votes``: the tracker's
   own curve fit (``window`` back, ``LAG_S`` ahead) given every sighting's vote with the
   side taken from the truth, equal weights: the wrong rate of choosing by the curve when no
   vote is wrong, a floor for any tracker that decides by a tilt curve fitted in time; and
   ``unflagged``, the per-frame flips whose pose is not flagged ``ambiguous`` (target 0).
2. **Smoothing.** The static tag's rotation and position jitter (the frame-to-frame spread of
   the errors after the first smoothing window), tracked and with ``smooth=1.5``. Target: the
   rotation jitter falls >= 3x.
3. **Cost.** The tracker's time per frame over ``detect``'s on the same frames (target
   <= 1.05), and ``posekit.batch.track_files`` on an MP4 of the drift frames against a bare
   ``cv2.VideoCapture`` + apriltag-python loop over the same video, the best of ``--passes``
   runs each, interleaved, in this process (target >= 0.85x the bare loop's frame rate), with
   one worker and with one per core (``posekit track``'s default).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import apriltag
import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from data_synth.dataset import read_truth, write_sequence
from data_synth.evaluate import match_detections
from data_synth.report import FLIP_COST_DEG
from posekit.batch import DetectorConfig, track_files
from posekit.camera import Camera
from posekit.detect import Detector
from posekit.image import load_image
from posekit.track import LAG_S, WINDOW, Tracker, _Track, tilt, track_sequence

FPS = 30.0
WARMUP = 10


def run_sequence(folder: Path, smooth: float | None = None) -> dict[str, float]:
    truth = read_truth(folder)
    camera = Camera.from_file(folder / "camera.yaml")
    detector = Detector(["tag36h11"], camera=camera, tag_size=0.16)
    images = [load_image(folder / entry.image) for entry in truth]
    start = time.perf_counter()
    outputs = [detector.detect(image) for image in images]
    detect_s = time.perf_counter() - start
    start = time.perf_counter()
    times = [(entry.frame or 0) / FPS for entry in truth]
    frames = list(zip(times, outputs, strict=True))
    tracked = track_sequence(frames, lag_s=LAG_S, smooth=smooth)
    track_s = time.perf_counter() - start
    causal = Tracker(smooth=smooth)
    at_once = [causal.update(found, time_s) for time_s, found in frames]
    single_wrong = tracked_wrong = causal_wrong = costly = late = unflagged = 0
    errors = []
    oracle = _Track()
    # (frame, vote number, the chosen and the other solution's tilts, flipped)
    sightings: list[tuple[int, int, np.ndarray, np.ndarray, bool]] = []
    for entry, found, out, now in zip(truth, outputs, tracked, at_once, strict=True):
        plain, _ = match_detections(found, list(entry.tags))
        mine, _ = match_detections(out, list(entry.tags))
        live, _ = match_detections(now, list(entry.tags))
        for p, m, c in zip(plain, mine, live, strict=True):
            if m.detection is None or m.detection.pose is None:
                continue
            if (entry.frame or 0) >= 45:  # after a full 1.5 s smoothing window
                pose = m.detection.pose
                turn = Rotation.from_matrix(m.truth.R.T @ pose.tag2cam.R).as_rotvec()
                errors.append(np.concatenate([pose.tag2cam.t - m.truth.t, turn]))
            pose_p = p.detection.pose if p.detection is not None else None
            unflagged += p.flipped and pose_p is not None and not pose_p.ambiguous
            if pose_p is not None and pose_p.alternative is not None:
                right = pose_p.alternative.tag2cam if p.flipped else pose_p.tag2cam
                number = oracle.add((entry.frame or 0) / FPS, tilt(right), 1.0)
                chosen, other = tilt(pose_p.tag2cam), tilt(pose_p.alternative.tag2cam)
                sightings.append((entry.frame or 0, number, chosen, other, p.flipped))
            if (entry.frame or 0) >= WARMUP:
                late += 1
                single_wrong += p.flipped
                tracked_wrong += m.flipped
                causal_wrong += c.flipped
                costly += m.flipped and m.flip_cost_deg > FLIP_COST_DEG
    oracle_wrong = 0
    for frame, number, chosen, other, flipped in sightings:
        expected = oracle.tilt_at(number, WINDOW, LAG_S)
        pick_other = np.linalg.norm(other - expected) < np.linalg.norm(chosen - expected)
        oracle_wrong += frame >= WARMUP and bool(pick_other) != flipped
    spread = np.std(np.array(errors), axis=0) if errors else np.full(6, np.nan)
    return {
        "sightings": float(sum(len(f) for f in outputs)),
        "written": float(sum(len(t) for t in tracked)),
        "single": single_wrong / max(late, 1),
        "tracked": tracked_wrong / max(late, 1),
        "costly": costly / max(late, 1),
        "at_once": causal_wrong / max(late, 1),
        "oracle": oracle_wrong / max(late, 1),
        "unflagged": float(unflagged),
        "jitter_mm": 1000 * float(np.sqrt(np.mean(spread[:3] ** 2))),
        "jitter_deg": float(np.degrees(np.sqrt(np.mean(spread[3:] ** 2)))),
        "track_over_detect": track_s / detect_s,
    }


def _bgr(image: Any) -> Any:
    """A frame as a video writer takes it: three channels."""
    return image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)


def write_video(folder: Path, path: Path) -> None:
    truth = read_truth(folder)
    first = _bgr(load_image(folder / truth[0].image))
    writer = cv2.VideoWriter(
        str(path), cv2.VideoWriter.fourcc(*"mp4v"), FPS, (first.shape[1], first.shape[0])
    )
    for entry in truth:
        writer.write(_bgr(load_image(folder / entry.image)))
    writer.release()


def bare_loop(path: Path) -> float:
    detector = apriltag.apriltag("tag36h11", threads=1, decimate=2.0)
    capture = cv2.VideoCapture(str(path))
    frames = 0
    start = time.perf_counter()
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        detector.detect(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
        frames += 1
    capture.release()
    return frames / (time.perf_counter() - start)


def posekit_loop(path: Path, camera: Camera, out: Path, workers: int) -> float:
    config = DetectorConfig(camera=camera, tag_size=0.16)
    start = time.perf_counter()
    summary = track_files(
        inputs=[path], config=config, out=out, workers=workers, force=True, quiet=True
    )
    return summary.images / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--seeds", type=int, nargs="+", default=[11, 12, 13])
    parser.add_argument("--passes", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        runs = [("drift", seed) for seed in args.seeds]
        runs += [("turn", 1), ("static", 1), ("reenter", 1)]
        print(
            f"{'sequence':12s} {'sightings':>9s} {'written':>7s} {'per frame':>10s} "
            f"{'at once':>8s} {'tracked':>8s} {'costly':>7s} {'oracle votes':>12s} "
            f"{'track/detect':>12s} {'unflagged':>9s}"
        )
        results = {}
        for kind, seed in runs:
            folder = root / f"{kind}{seed}"
            write_sequence(out=folder, kind=kind, frames=args.frames, seed=seed)
            r = results[(kind, seed)] = run_sequence(folder)
            print(
                f"{kind + ' ' + str(seed):12s} {r['sightings']:9.0f} {r['written']:7.0f} "
                f"{100 * r['single']:9.2f}% {100 * r['at_once']:7.2f}% "
                f"{100 * r['tracked']:7.2f}% {100 * r['costly']:6.2f}% "
                f"{100 * r['oracle']:11.2f}% {r['track_over_detect']:12.4f} "
                f"{r['unflagged']:9.0f}"
            )
        hard = [r for r in results.values() if r["single"] >= 0.10]
        if hard:
            pooled_single = np.mean([r["single"] for r in hard])
            pooled = np.mean([r["tracked"] for r in hard])
            pooled_now = np.mean([r["at_once"] for r in hard])
            pooled_costly = np.mean([r["costly"] for r in hard])
            pooled_oracle = np.mean([r["oracle"] for r in hard])
            print(
                f"sequences with per-frame wrong >= 10 %: {len(hard)}, per frame "
                f"{100 * pooled_single:.2f} %, tracked at once (lag 0) {100 * pooled_now:.2f} %, "
                f"tracked (lag {LAG_S:g} s) {100 * pooled:.2f} % (target <= 0.5 %), of which "
                f"costing over {FLIP_COST_DEG:g} deg {100 * pooled_costly:.2f} %; the same curve "
                f"fit given only right votes (oracle votes) {100 * pooled_oracle:.2f} %"
            )
        static = root / "static1"
        plain = results[("static", 1)]
        smooth = run_sequence(static, smooth=1.5)
        print(
            f"static jitter after 1.5 s: tracked {plain['jitter_mm']:.4f} mm "
            f"{plain['jitter_deg']:.5f} deg; smooth 1.5 s {smooth['jitter_mm']:.4f} mm "
            f"{smooth['jitter_deg']:.5f} deg; rotation "
            f"{plain['jitter_deg'] / smooth['jitter_deg']:.2f}x "
            "lower (target >= 3x)"
        )
        overhead = np.mean([r["track_over_detect"] for r in results.values()])
        print(f"tracker time / detect time per frame: {overhead:.4f} (target <= 0.05)")
        video = root / "drift.mp4"
        write_video(root / f"drift{args.seeds[0]}", video)
        camera = Camera.from_file(root / f"drift{args.seeds[0]}" / "camera.yaml")
        cores = os.cpu_count() or 1
        bare: list[float] = []
        mine: dict[int, list[float]] = {1: [], cores: []}
        for _ in range(args.passes):
            bare.append(bare_loop(video))
            for workers, rates in mine.items():
                rates.append(posekit_loop(video, camera, root / "tracked.jsonl", workers))
        print(f"video: bare VideoCapture + apriltag (one thread) {max(bare):.1f} frames/s")
        for workers, rates in mine.items():
            print(
                f"  posekit track --workers {workers}: {max(rates):.1f} frames/s, "
                f"{max(rates) / max(bare):.3f}x (target >= 0.85)"
            )


if __name__ == "__main__":
    main()
