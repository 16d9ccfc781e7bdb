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
from posekit import misread
from tests.conftest import warped_marker

WEAK = ("tag16h5", "tag25h9", "tagCircle21h7")


@pytest.fixture(scope="module")
def negatives() -> list[np.ndarray]:
    """200 images of textures and random quads, no tag."""
    return [render_scene(spec)[0] for spec in make_scenes("negatives", 200, seed=3)]


@pytest.mark.parametrize("decimate", [2.0, 1.0])
@pytest.mark.parametrize("family", [*WEAK, "tag36h11"])
def test_no_ghosts_on_tagless_renders(negatives: list, family: str, decimate: float) -> None:
    """All 200 at the default decimation; the first 100 at decimation 1, which sees the most
    candidate quads and costs 71 ms an image in the C library (the other 100 passed too when
    measured, and took a minute of the suite's time)."""
    detector = posekit.Detector(family, decimate=decimate, refine=False)
    images = negatives if decimate == 2.0 else negatives[:100]
    assert sum(len(detector.detect(image)) for image in images) == 0


@pytest.mark.parametrize("family", ["DICT_4X4_1000", "DICT_4X4_50", "tag16h5"])
def test_no_aruco_ghosts_on_tagless_renders(negatives: list, family: str) -> None:
    """OpenCV's ArucoDetector decodes one texture of the 200 as a marker of every 4x4
    dictionary; its paper is not flat (0.81 of its contrast), and it is refused."""
    detector = posekit.Detector(family, backend="aruco", refine=False)
    assert sum(len(detector.detect(image)) for image in negatives) == 0


def test_the_old_acceptance_lets_ghosts_in(negatives: list) -> None:
    """The same images at the C library's max_hamming=2 and no margin floor: the defaults are
    what keeps them out, not the images (the misread checks off: they refuse some of these
    too)."""
    detector = posekit.Detector(
        "tag16h5", max_hamming=2, min_margin=0.0, refine=False, refuse_misread=False
    )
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


# Misread markers (posekit.misread): a finer marker read on a weak family's coarser grid.


def test_a_finer_marker_read_as_a_weak_familys_is_refused() -> None:
    """tag36h11 and 6x6 markers that OpenCV's DICT_4X4_1000 decodes (a 4x4 grid's cell centres
    fall on some of their cells, and one such pattern in 16 is a code) are refused; kept with
    ``refuse_misread=False``. Of these 7, one stays: a 6x6 marker of 23 px whose cells, under
    blur, read 5 bits off its code on the finer grid, so no finer marker is proposed."""
    rng = np.random.default_rng(5)
    images = [
        warped_marker(rng, cv2.aruco.getPredefinedDictionary(name), marker_id, rng.uniform(20, 60))
        for name in (cv2.aruco.DICT_APRILTAG_36h11, cv2.aruco.DICT_6X6_250)
        for marker_id in range(200)
    ]
    opencv = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_1000))
    misread = sum(0 if ids is None else len(ids) for _, ids, _ in map(opencv.detectMarkers, images))
    kept = posekit.Detector("DICT_4X4_1000", backend="aruco", refine=False, refuse_misread=False)
    default = posekit.Detector("DICT_4X4_1000", backend="aruco", refine=False)
    assert misread >= 5
    assert sum(len(kept.detect(image)) for image in images) == misread
    assert sum(len(default.detect(image)) for image in images) <= misread // 5


@pytest.mark.parametrize(
    ("family", "dictionary", "count"),
    [
        ("DICT_4X4_1000", cv2.aruco.DICT_4X4_1000, 400),
        ("tag16h5", cv2.aruco.DICT_APRILTAG_16h5, 30),
        ("DICT_5X5_1000", cv2.aruco.DICT_5X5_1000, 300),
        ("tag25h9", cv2.aruco.DICT_APRILTAG_25h9, 35),
    ],
)
def test_a_weak_familys_own_markers_are_never_taken_for_finer_ones(
    family: str, dictionary: int, count: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Read on a finer grid, a true 4x4 marker repeats rows and columns, and some of those
    readings come within a few bits of a 36-bit code: the images decide, and keep every one
    (on 2600 markers, the closest a finer marker's image came was 1.23x the own image's
    residual; the refusal needs 0.8x or less). Accepting on the bits alone would refuse some."""
    rng = np.random.default_rng(7)
    drawn = cv2.aruco.getPredefinedDictionary(dictionary)
    images = [warped_marker(rng, drawn, i, rng.uniform(15, 60)) for i in range(count)]
    opencv = cv2.aruco.ArucoDetector(drawn)
    found = [
        [] if ids is None else sorted(ids.ravel().tolist())
        for _, ids, _ in map(opencv.detectMarkers, images)
    ]
    detector = posekit.Detector(family, backend="aruco", refine=False)
    assert sum(map(len, found)) >= 0.8 * count
    assert [sorted(d.id for d in detector.detect(image)) for image in images] == found
    if family == "DICT_4X4_1000":
        monkeypatch.setattr(misread, "FINER_FIT", np.inf)  # the bits alone decide
        on_bits = sum(len(detector.detect(image)) for image in images)
        assert on_bits < sum(map(len, found))


@pytest.mark.realdata
def test_no_misread_ghosts_on_the_shared_photos(realdata: Path) -> None:
    """OpenCV's defaults decode 7 DICT_4X4_1000 markers and 4 tag16h5 on the photos, none of
    which holds one: 6 and 4 of them are tag36h11 tags and 6x6 markers, refused as misreads
    of finer markers."""
    photos = sorted(realdata.glob("*/*.jpg")) + sorted(realdata.glob("*/*.png"))
    images = [(p.name, cv2.imread(str(p))) for p in photos]
    for family in ("DICT_4X4_1000", "DICT_4X4_50", "tag16h5"):
        detector = posekit.Detector(family, backend="aruco", refine=False)
        found = [(name, d.id) for name, image in images for d in detector.detect(image)]
        assert found == [], family


@pytest.mark.realdata
def test_a_printed_symbol_read_as_a_marker_is_refused(
    realdata: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The "fragile" glass on the box in singlemarkersoriginal.jpg reads as DICT_4X4_50
    marker 17 with every bit right, and fits that marker's image as well as true markers fit
    their own (``misread.finer_markers`` keeps it). Its white paper is not flat: its thin
    strokes leave 0.35 of the contrast where the marker is white."""
    image = cv2.imread(str(realdata / "opencv-contrib-aruco" / "singlemarkersoriginal.jpg"))
    detector = posekit.Detector("DICT_4X4_50", backend="aruco", refine=False)
    assert detector.detect(image) == []
    monkeypatch.setattr(misread, "MAX_WHITE_SHARE", np.inf)
    assert [d.id for d in detector.detect(image)] == [17]


@pytest.mark.parametrize(
    ("family", "dictionary"),
    [("DICT_4X4_50", cv2.aruco.DICT_4X4_50), ("tag16h5", cv2.aruco.DICT_APRILTAG_16h5)],
)
@pytest.mark.parametrize(("noise", "quality"), [(10.0, None), (6.0, 40)])
def test_noisy_or_compressed_true_markers_are_not_taken_for_symbols(
    family: str, dictionary: int, noise: float, quality: int | None
) -> None:
    """Noise of 10 gray levels on top of ``warped_marker``'s 3, or JPEG at quality 40: every
    marker OpenCV finds is kept (their flat paper's residual reached 0.25 of the contrast on
    200 such markers, against the limit's 0.3)."""
    rng = np.random.default_rng(11)
    drawn = cv2.aruco.getPredefinedDictionary(dictionary)
    images = []
    for i in range(100):
        image = warped_marker(rng, drawn, i % 30, rng.uniform(15, 80)).astype(float)
        image = np.clip(image + rng.normal(0.0, noise, image.shape), 0, 255).astype(np.uint8)
        if quality is not None:
            encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])[1]
            image = np.asarray(cv2.imdecode(encoded, cv2.IMREAD_GRAYSCALE))
        images.append(image)
    checked = posekit.Detector(family, backend="aruco")
    kept = posekit.Detector(family, backend="aruco", refuse_misread=False)
    found = [sorted(d.id for d in kept.detect(image)) for image in images]
    assert sum(map(len, found)) >= 80
    assert [sorted(d.id for d in checked.detect(image)) for image in images] == found
