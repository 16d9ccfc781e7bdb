"""Speed and memory of ``posekit detect`` against a bare OpenCV + AprilTag loop, in one run.

Run: ``.venv/bin/python bench/pipeline.py [--images 200] [--memory-images 2000] [--data DIR]``

Renders (or reuses, with ``--data``) 1280x720 images with 4 tags each, one camera, then times,
on the same files, best of ``--repeat`` interleaved passes:

- bare: ``cv2.imread`` + apriltag-python ``detect`` (decimation 2, one thread) +
  ``cv2.solvePnP`` (IPPE_SQUARE) per tag, nothing written;
- ``posekit detect --workers 1`` and ``--workers 2`` (the command's library call,
  ``posekit.batch.detect_files``, writing JSON Lines to a file).

Both run under the malloc settings a posekit batch worker makes on glibc (it keeps freed
memory for reuse, ``posekit.engines.local.keep_freed_memory``): set once here before the first pass,
so the bare loop shares them; it faults in next to no fresh pages either way.

Prints images/s and the ratios (targets: workers 1 / bare >= 0.85, workers 2 / workers 1 >=
1.7), then the resident memory of a ``--workers 1`` run over ``--memory-images`` inputs (the
files cycled) sampled as it goes: it must stay flat.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import apriltag
import cv2
import numpy as np

from data_synth.presets import get_preset, make_scenes
from data_synth.render import render_scene
from posekit.batch import DetectorConfig, detect_files
from posekit.camera import Camera
from posekit.engines.local import keep_freed_memory, run_batch
from posekit.inputs import expand_inputs
from posekit.records import RecordWriter

TAG = 0.16
OBJECT = np.array(
    [[-TAG / 2, TAG / 2, 0], [TAG / 2, TAG / 2, 0], [TAG / 2, -TAG / 2, 0], [-TAG / 2, -TAG / 2, 0]]
)


def make_data(folder: Path, images: int) -> None:
    preset = replace(get_preset("standard"), name="bench4", tags=(4, 4))
    specs = make_scenes(preset, images, seed=5)
    specs = [replace(s, camera=specs[0].camera) for s in specs]
    specs[0].camera_model().to_file(folder / "camera.yaml")
    (folder / "images").mkdir(parents=True, exist_ok=True)
    for i, spec in enumerate(specs):
        image, _ = render_scene(spec)
        cv2.imwrite(str(folder / "images" / f"{i:05d}.png"), image)


def bare_loop(files: list[str], camera: Camera) -> int:
    detector = apriltag.apriltag("tag36h11", threads=1, decimate=2.0)
    tags = 0
    for file in files:
        gray = cv2.imread(file, cv2.IMREAD_GRAYSCALE)
        for det in detector.detect(gray):
            corners = np.asarray(det["lb-rb-rt-lt"], dtype=np.float64)[::-1] - 0.5
            cv2.solvePnP(OBJECT, corners, camera.K, camera.dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
            tags += 1
    return tags


def posekit_run(folder: Path, config: DetectorConfig, workers: int, out: Path) -> int:
    summary = detect_files(
        inputs=[folder / "images"],
        config=config,
        out=out,
        workers=workers,
        force=True,
        quiet=True,
    )
    assert not summary.failures, summary.failures
    return summary.tags


def rss_mb() -> float:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=200)
    parser.add_argument("--memory-images", type=int, default=2000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--data", type=Path, help="folder to keep the rendered images in")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    tuned = keep_freed_memory()
    print(f"malloc set as a posekit worker sets it (glibc): {'yes' if tuned else 'no'}")

    with tempfile.TemporaryDirectory() as scratch:
        folder = args.data or Path(scratch) / "data"
        if not (folder / "camera.yaml").is_file():
            start = time.perf_counter()
            make_data(folder, args.images)
            print(f"rendered {args.images} images in {time.perf_counter() - start:.0f} s")
        camera = Camera.from_file(folder / "camera.yaml")
        files = [p for p, _ in expand_inputs([folder / "images"])][: args.images]
        config = DetectorConfig(camera=camera, tag_size=TAG)
        out = Path(scratch) / "poses.jsonl"

        runs: dict[str, Callable[[], int]] = {
            "bare imread+apriltag+solvePnP": lambda: bare_loop(files, camera),
            "posekit detect --workers 1": lambda: posekit_run(folder, config, 1, out),
            "posekit detect --workers 2": lambda: posekit_run(folder, config, 2, out),
        }
        best = dict.fromkeys(runs, float("inf"))
        tags: dict[str, int] = {}
        for _ in range(args.repeat):
            for name, fn in runs.items():
                start = time.perf_counter()
                tags[name] = fn()
                best[name] = min(best[name], time.perf_counter() - start)
        print(f"{len(files)} images, {os.cpu_count()} CPUs; best of {args.repeat} passes")
        for name, seconds in best.items():
            print(f"  {name:32s} {len(files) / seconds:7.1f} images/s  ({tags[name]} tags)")
        bare, one, two = best.values()
        print(f"workers 1 / bare: {bare / one:.3f}   (target >= 0.85)")
        print(f"workers 2 / workers 1: {one / two:.3f}   (target >= 1.7)")

        # Memory: one in-process worker over many inputs (the files cycled), RSS as it goes.
        items = [(f, Path(f).name) for f in files] * (args.memory_images // len(files) + 1)
        items = items[: args.memory_images]
        samples = []
        with out.open("w") as stream:
            writer = RecordWriter(stream)
            for i, result in enumerate(run_batch(items, config, workers=1), start=1):
                writer.write(result.records)
                if i % (len(items) // 10) == 0:
                    samples.append((i, rss_mb()))
        print("RSS over the run (images: MB): " + ", ".join(f"{i}: {m:.0f}" for i, m in samples))
        growth = samples[-1][1] - samples[0][1]
        print(f"growth from {samples[0][0]} to {samples[-1][0]} images: {growth:+.1f} MB")


if __name__ == "__main__":
    main()
