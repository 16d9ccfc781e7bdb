"""The batch worker's process set-up: memory it keeps for reuse between images."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import pytest

from data_synth.presets import get_preset, make_scenes
from data_synth.render import render_scene
from posekit.engines import local

ROOT = Path(__file__).resolve().parents[1]

#: Runs one worker over the images of a folder twice and prints the minor page faults per
#: image of the second pass; with "default", glibc's malloc is left as it is.
FAULTS = """
import resource, sys
from pathlib import Path
from posekit.engines import local
from posekit.camera import Camera
from posekit.inputs import Unit
from posekit.pipeline import DetectorConfig
folder, mode = Path(sys.argv[1]), sys.argv[2]
if mode == "default":
    local.keep_freed_memory = lambda: False
units = [Unit(str(f), f.name) for f in sorted(folder.glob("*.png"))]
config = DetectorConfig(camera=Camera.from_file(folder / "camera.yaml"), tag_size=0.16)
local.init_worker(config, None)
chunks = [units[i : i + local.CHUNK] for i in range(0, len(units), local.CHUNK)]
for chunk in chunks:
    local.process_chunk(chunk)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for chunk in chunks:
    assert all(r.error is None for r in local.process_chunk(chunk))
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / len(units))
"""


def faults_per_image(folder: Path, mode: str) -> float:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    env.pop("GLIBC_TUNABLES", None)
    done = subprocess.run(
        [sys.executable, "-c", FAULTS, str(folder), mode],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=300,
        check=True,
    )
    return float(done.stdout.split()[-1])


@pytest.mark.skipif(
    platform.libc_ver()[0] != "glibc", reason="the malloc thresholds set are glibc's"
)
def test_a_worker_reuses_freed_memory_instead_of_faulting_in_fresh_pages(
    tmp_path: Path,
) -> None:
    """Eight rendered 1280x720 images of 4 tags (bench/pipeline.py's kind), read from PNG.

    With glibc's defaults the worker faulted in about 440 fresh pages per image (1.7 MB,
    0.6 ms); with the worker's thresholds, under 10.
    """
    preset = replace(get_preset("standard"), name="faults", tags=(4, 4))
    specs = make_scenes(preset, 8, seed=5)
    specs = [replace(s, camera=specs[0].camera) for s in specs]
    specs[0].camera_model().to_file(tmp_path / "camera.yaml")
    for i, spec in enumerate(specs):
        cv2.imwrite(str(tmp_path / f"{i}.png"), render_scene(spec)[0])
    tuned = faults_per_image(tmp_path, "tuned")
    default = faults_per_image(tmp_path, "default")
    assert tuned < 50, f"{tuned:.0f} page faults per image (glibc's defaults: {default:.0f})"


def test_the_worker_leaves_a_tuned_malloc_alone(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MALLOC_ARENA_MAX", "2")
    assert local.keep_freed_memory() is False
    monkeypatch.delenv("MALLOC_ARENA_MAX")
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.trim_threshold=1048576")
    assert local.keep_freed_memory() is False
