"""Custom ArUco dictionaries: read by OpenCV, carried in the configuration, never registered."""

from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import posekit
from posekit.engines import run_batch
from posekit.errors import InvalidInputError, PosekitError
from posekit.families import Family, opencv_dictionary
from posekit.inputs import expand_inputs
from posekit.pipeline import DetectorConfig
from posekit.records import read_jsonl

IDS = (3, 11, 17)


@pytest.fixture(scope="module")
def custom(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Path]]:
    """A 20-marker 5x5 dictionary written by OpenCV, and three images of its markers."""
    folder = tmp_path_factory.mktemp("custom")
    dictionary = cv2.aruco.extendDictionary(20, 5, randomSeed=7)
    storage = cv2.FileStorage(str(folder / "my_dict.yml"), cv2.FILE_STORAGE_WRITE)
    dictionary.writeDictionary(storage)
    storage.release()
    images = []
    for marker in IDS:
        canvas = np.full((240, 320), 255, np.uint8)
        canvas[60:180, 100:220] = cv2.aruco.generateImageMarker(dictionary, marker, 120)
        path = folder / f"marker_{marker:02d}.png"
        cv2.imwrite(str(path), cv2.GaussianBlur(canvas, (5, 5), 1.0))
        images.append(path)
    return folder / "my_dict.yml", images


def test_the_file_reads_as_opencv_reads_it_and_registers_nothing(custom: tuple) -> None:
    path, _ = custom
    family = Family.from_dictionary_file(path)
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    theirs = cv2.aruco.Dictionary()
    assert theirs.readDictionary(storage.root())
    ours = opencv_dictionary(family)
    np.testing.assert_array_equal(ours.bytesList, theirs.bytesList)
    assert (ours.markerSize, family.width_at_border, family.name) == (5, 7, "my_dict")
    assert pickle.loads(pickle.dumps(family)) == family  # travels to pool workers
    with pytest.raises(InvalidInputError, match="my_dict"):
        posekit.get_family("my_dict")  # not registered anywhere


def test_a_custom_family_detects_its_markers(custom: tuple) -> None:
    path, images = custom
    detector = posekit.Detector([Family.from_dictionary_file(path)], backend="aruco")
    for marker, image in zip(IDS, images, strict=True):
        (found,) = detector.detect(image)
        assert (found.family, found.id) == ("my_dict", marker)
        # The marker's black square spans pixels 100..219 (centres), blurred symmetrically.
        np.testing.assert_allclose(found.corners.min(0), [99.5, 59.5], atol=0.6)
        np.testing.assert_allclose(found.corners.max(0), [219.5, 179.5], atol=0.6)


def test_a_custom_family_works_in_a_process_pool(custom: tuple) -> None:
    """register_dictionary_file used to mutate module state that pool workers never saw:
    with two workers the batch died with BrokenProcessPool."""
    path, images = custom
    config = DetectorConfig(families=(Family.from_dictionary_file(path),), backend="aruco")
    results = list(run_batch(expand_inputs([str(p) for p in images]), config, workers=2))
    assert [r.error for r in results] == [None] * 3
    assert [[rec["id"] for rec in r.records] for r in results] == [[m] for m in IDS]


def test_the_cli_takes_a_dictionary_file_as_a_family(custom: tuple, tmp_path: Path) -> None:
    path, images = custom
    out = tmp_path / "out.jsonl"
    args = [sys.executable, "-m", "posekit_cli", "detect", *map(str, images)]
    flags = ["--backend", "aruco", "--workers", "2", "--out", str(out)]
    done = subprocess.run(
        [*args, "--family", str(path), *flags], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert sorted((r["family"], r["id"]) for r in read_jsonl(out.open())) == [
        ("my_dict", m) for m in IDS
    ]
    broken = tmp_path / "broken.yml"
    broken.write_text('%YAML:1.0\nnmarkers: 2\nmarkersize: 5\nmarker_0: "0101"\n')
    done = subprocess.run(
        [*args, "--family", str(broken), *flags, "--force"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "broken.yml" in done.stderr, done.stderr


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (None, "no such dictionary file"),
        ("just text\n", "not a readable OpenCV dictionary file"),
        ("%YAML:1.0\nnmarkers: 1\n", "expected an OpenCV dictionary"),
        ("%YAML:1.0\nmarkersize: 4\n", "expected an OpenCV dictionary"),
    ],
)
def test_bad_dictionary_files_name_the_file(tmp_path: Path, text: str | None, message: str) -> None:
    path = tmp_path / "dict.yml"
    if text is not None:
        path.write_text(text)
    with pytest.raises(PosekitError, match=message) as caught:
        Family.from_dictionary_file(path)
    assert str(path) in str(caught.value)


@pytest.mark.parametrize(
    ("family", "backend"),
    [("tag36h11", "apriltag"), ("tag16h5", "apriltag"), ("DICT_4X4_50", "aruco")],
)
def test_printed_cells_are_the_upright_tag_both_libraries_decode(family: str, backend: str) -> None:
    """The cells the edge fit models: drawn 20 px per cell on white paper, the tag decodes as
    its id with corner 0 on the drawing's top-left."""
    cells = posekit.families.printed_cells(family, 7)
    assert cells is not None
    image = np.kron(cells, np.ones((20, 20))).astype(np.uint8) * 255
    image = np.pad(image, 40, constant_values=255)
    (found,) = posekit.Detector(family, backend=backend).detect(image)
    assert found.id == 7
    quiet = 20 * (len(cells) - posekit.get_family(family).width_at_border) // 2 + 40
    assert np.abs(found.corners[0] - (quiet - 0.5)).max() < 0.5


def test_printed_cells_are_none_where_opencv_draws_no_image() -> None:
    assert posekit.families.printed_cells("tagStandard41h12", 0) is None
    assert posekit.families.printed_cells("tagCircle21h7", 0) is None
    with pytest.raises(posekit.InvalidInputError, match="Expected an id"):
        posekit.families.printed_cells("DICT_4X4_50", 50)
