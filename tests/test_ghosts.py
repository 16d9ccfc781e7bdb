"""No ghost tags: weak families decode noise as tags unless their defaults say no.

Measured with apriltag-python directly (docs/conventions.md, "Ghost tags"): at the C library's
max_hamming=2, tag16h5 gave 110 detections on the 36 shared photos (none holds a 16h5 tag) and
712 on the `negatives` preset's 200 images; tag25h9 and tagCircle21h7 ghosted at 2 and 1.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

import posekit
from data_synth.presets import make_scenes
from data_synth.render import render_scene

WEAK = ("tag16h5", "tag25h9", "tagCircle21h7")


@pytest.fixture(scope="module")
def negatives() -> list[np.ndarray]:
    """200 images of textures and random quads, no tag."""
    return [render_scene(spec)[0] for spec in make_scenes("negatives", 200, seed=3)]


@pytest.mark.parametrize("decimate", [2.0, 1.0])
@pytest.mark.parametrize("family", [*WEAK, "tag36h11"])
def test_no_ghosts_on_tagless_renders(negatives: list, family: str, decimate: float) -> None:
    detector = posekit.Detector(family, decimate=decimate, refine=False)
    assert sum(len(detector.detect(image)) for image in negatives) == 0


def test_the_old_acceptance_lets_ghosts_in(negatives: list) -> None:
    """The same images at the C library's max_hamming=2 and no margin floor: the defaults are
    what keeps them out, not the images."""
    detector = posekit.Detector("tag16h5", max_hamming=2, min_margin=0.0, refine=False)
    assert sum(len(detector.detect(image)) for image in negatives[:50]) > 50


@pytest.mark.realdata
@pytest.mark.parametrize("family", WEAK)
def test_no_ghosts_on_the_shared_photos(realdata: Path, family: str) -> None:
    photos = sorted(realdata.glob("*/*.jpg")) + sorted(realdata.glob("*/*.png"))
    assert len(photos) == 36
    detector = posekit.Detector(family, decimate=1.0, refine=False)
    found = [(p.name, d.id) for p in photos for d in detector.detect(cv2.imread(str(p)))]
    assert found == []


def test_real_16h5_tags_keep_their_recall() -> None:
    scenes = [render_scene(spec) for spec in make_scenes("tag16h5", 40, seed=3)]
    detector = posekit.Detector("tag16h5", refine=False)
    truth = sum(len(tags) for _image, tags in scenes)
    found = sum(
        len({d.id for d in detector.detect(image)} & {t.id for t in tags}) for image, tags in scenes
    )
    assert truth > 80 and found == truth


def test_bad_acceptance_options_are_refused() -> None:
    for options in ({"min_margin": -1.0}, {"min_margin": float("nan")}, {"max_hamming": -1}):
        with pytest.raises(posekit.InvalidInputError):
            posekit.Detector("tag16h5", **options)
