"""The Dask engine against the local engine, in one run: speed, a kill test, client memory.

Run: ``.venv/bin/python bench/scale.py [--images 2000] [--unique 100] [--kills-every 100]
[--memory 1000,20000] [--data DIR]``

Renders ``--unique`` 1280x720 images of 4 tags (one camera) and links them under
``--images`` names, then, on the same inputs:

1. **Speed.** ``posekit.batch.detect_files`` (JSON Lines to a file) with the local engine, one
   in-process worker, and with a ``LocalCluster`` of 1 and of 2 single-threaded worker
   processes. Each cluster's start-up (cluster, plugin, a first batch of 16 images) is timed
   apart; the batch after it is the steady state. Targets: dask 2 / dask 1 >= 1.7; dask 1 /
   local >= 0.9 (within 10 %).
2. **Kill test.** A ``LocalCluster`` of 3 workers; after every ``--kills-every`` images taken,
   one worker picked at random is SIGKILLed (its nanny starts a new one). Target: every image's
   record written once, the output identical to the clean run's.
3. **Client memory.** Resident memory of this process (the client, and the LocalCluster's
   scheduler, which lives in it) over a run of ``--memory`` inputs, small 320x240 images of
   one tag through 2 workers, sampled as results arrive. Target: flat from the first count
   to the last.
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
from distributed import Client, LocalCluster
from pipeline import rss_mb  # bench/pipeline.py, beside this script

from data_synth.presets import get_preset, make_scenes
from data_synth.render import render_scene
from posekit.batch import DetectorConfig, detect_files
from posekit.camera import Camera
from posekit.engines import run_batch
from posekit.inputs import expand_inputs
from posekit.records import RecordWriter

TAG = 0.16


def make_data(folder: Path, unique: int, images: int, width: int, height: int, tags: int) -> None:
    """``unique`` renders of one camera, linked under ``images`` names in folder/images."""
    base = get_preset("standard")
    preset = replace(base, name="scale", tags=(tags, tags), width=width, height=height)
    specs = make_scenes(preset, unique, seed=5)
    specs = [replace(s, camera=specs[0].camera) for s in specs]
    folder.mkdir(parents=True, exist_ok=True)
    specs[0].camera_model().to_file(folder / "camera.yaml")
    rendered, linked = folder / "rendered", folder / "images"
    rendered.mkdir(parents=True, exist_ok=True)
    linked.mkdir(parents=True, exist_ok=True)
    for i, spec in enumerate(specs):
        image, _ = render_scene(spec)
        cv2.imwrite(str(rendered / f"{i:05d}.png"), image)
    for i in range(images):
        os.link(rendered / f"{i % unique:05d}.png", linked / f"{i:06d}.png")


def cluster(workers: int) -> tuple[LocalCluster, Client]:
    local = LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=":0",
        silence_logs=40,
    )
    return local, Client(local)


def timed_run(folder: Path, config: DetectorConfig, out: Path, **engine: Any) -> float:
    start = time.perf_counter()
    summary = detect_files(
        inputs=[folder / "images"], config=config, out=out, force=True, quiet=True, **engine
    )
    assert not summary.failures, summary.failures[:3]
    return time.perf_counter() - start


def speed(folder: Path, config: DetectorConfig, scratch: Path, images: int) -> Path:
    warm = scratch / "warm"
    warm.mkdir(exist_ok=True)
    for file in sorted((folder / "images").iterdir())[:16]:
        os.link(file, warm / file.name)
    outputs = {}
    seconds = {}
    out = scratch / "local.jsonl"
    seconds["local"] = timed_run(folder, config, out, workers=1)
    outputs["local"] = out
    for workers in (1, 2):
        start = time.perf_counter()
        local, client = cluster(workers)
        detect_files(
            inputs=[warm], config=config, out=scratch / "warm.jsonl", force=True, quiet=True,
            executor=client,
        )  # fmt: skip
        startup = time.perf_counter() - start
        out = scratch / f"dask{workers}.jsonl"
        seconds[f"dask{workers}"] = timed_run(folder, config, out, executor=client)
        outputs[f"dask{workers}"] = out
        client.close()
        local.close()
        print(f"  LocalCluster of {workers}: start-up {startup:.1f} s (cluster and 16 images)")
    for name, value in seconds.items():
        print(f"  {name:8s} {images / value:7.1f} images/s  ({value:.1f} s)")
    print(f"dask 2 / dask 1: {seconds['dask1'] / seconds['dask2']:.3f}   (target >= 1.7)")
    print(f"dask 1 / local:  {seconds['local'] / seconds['dask1']:.3f}   (target >= 0.9)")
    same = {
        name: path.read_bytes() == outputs["local"].read_bytes() for name, path in outputs.items()
    }
    print(f"output identical to the local engine's: {same}")
    return outputs["local"]


def kill_test(folder: Path, config: DetectorConfig, clean: Path, scratch: Path, every: int) -> None:
    rng = random.Random(11)
    local, client = cluster(3)
    killed = 0
    out = scratch / "killed.jsonl"
    items = expand_inputs([folder / "images"])
    start = time.perf_counter()
    with out.open("w", encoding="utf-8") as stream:
        writer = RecordWriter(stream)
        for i, result in enumerate(run_batch(items, config, executor=client), start=1):
            assert result.error is None, result.error
            writer.write(result.records)
            if i % every == 0 and i < len(items):
                pids = client.run(os.getpid)
                os.kill(rng.choice(sorted(pids.values())), signal.SIGKILL)
                killed += 1
    seconds = time.perf_counter() - start
    client.close()
    local.close()
    written = [line.split('"image":"', 1)[1].split('"', 1)[0] for line in out.open()]
    expected = [line.split('"image":"', 1)[1].split('"', 1)[0] for line in clean.open()]
    lost = len(set(expected) - set(written))
    duplicated = len(written) - len(expected) if set(written) == set(expected) else "n/a"
    print(
        f"kill test: 3 workers, {killed} killed over {len(items)} images ({seconds:.0f} s): "
        f"{lost} images lost, {duplicated} records duplicated, output identical to the clean "
        f"run: {out.read_bytes() == clean.read_bytes()}"
    )


def memory(scratch: Path, counts: list[int]) -> None:
    folder = scratch / "small"
    make_data(folder, 50, max(counts), 320, 240, 1)
    config = DetectorConfig(camera=Camera.from_file(folder / "camera.yaml"), tag_size=TAG)
    items = expand_inputs([folder / "images"])
    local, client = cluster(2)
    samples = {}
    marks = set(counts)
    with (scratch / "memory.jsonl").open("w", encoding="utf-8") as stream:
        writer = RecordWriter(stream)
        for i, result in enumerate(run_batch(items, config, executor=client), start=1):
            writer.write(result.records)
            if i in marks:
                samples[i] = rss_mb()
    client.close()
    local.close()
    first, last = min(counts), max(counts)
    print(
        "client RSS (images: MB): "
        + ", ".join(f"{n}: {mb:.0f}" for n, mb in sorted(samples.items()))
        + f"; growth from {first} to {last} images: {samples[last] - samples[first]:+.1f} MB"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=2000)
    parser.add_argument("--unique", type=int, default=100)
    parser.add_argument("--kills-every", type=int, default=100)
    parser.add_argument("--memory", default="1000,5000,10000,20000")
    parser.add_argument("--data", type=Path, help="folder to keep the rendered images in")
    parser.add_argument("--skip", default="", help="comma-separated: speed, kill, memory")
    args = parser.parse_args()
    skip = set(filter(None, args.skip.split(",")))
    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as tmp:
        scratch = Path(tmp)
        folder = args.data or scratch / "data"
        if not (folder / "camera.yaml").is_file():
            start = time.perf_counter()
            make_data(folder, args.unique, args.images, 1280, 720, 4)
            print(f"rendered {args.unique} images in {time.perf_counter() - start:.0f} s")
        config = DetectorConfig(camera=Camera.from_file(folder / "camera.yaml"), tag_size=TAG)
        images = len(expand_inputs([folder / "images"]))
        print(f"{images} images 1280x720, {os.cpu_count()} CPUs")
        clean = scratch / "local.jsonl"
        if "speed" not in skip:
            clean = speed(folder, config, scratch, images)
        elif "kill" not in skip:
            timed_run(folder, config, clean, workers=1)
        if "kill" not in skip:
            kill_test(folder, config, clean, scratch, args.kills_every)
        if "memory" not in skip:
            memory(scratch, sorted(int(n) for n in args.memory.split(",")))


if __name__ == "__main__":
    main()
