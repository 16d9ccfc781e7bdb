"""Reading an image's JPEG quantisation back from its pixels (``posekit.jpeg``)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from posekit.jpeg import Quantisation, dct_matrix, ijg_table
from tests.conftest import imread

REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"


def _texture(seed: int = 0) -> np.ndarray:
    """A 480x640 grey image with edges and texture at every scale, never compressed."""
    rng = np.random.default_rng(seed)
    coarse = cv2.resize(rng.uniform(30, 220, (30, 40)), (640, 480), interpolation=cv2.INTER_CUBIC)
    image = coarse + rng.normal(0, 6, coarse.shape)
    for _ in range(40):
        x, y = rng.integers(0, 600), rng.integers(0, 440)
        cv2.rectangle(
            image, (int(x), int(y)), (int(x) + 30, int(y) + 25), float(rng.uniform(20, 235)), -1
        )
    return np.clip(image, 1, 254).astype(np.uint8)


def _jpeg(image: np.ndarray, quality: int) -> np.ndarray:
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    decoded = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)
    assert decoded is not None
    return decoded


def test_the_dct_is_jpegs_orthonormal_one() -> None:
    D = dct_matrix()
    np.testing.assert_allclose(D @ D.T, np.eye(8), atol=1e-12)
    block = np.random.default_rng(1).uniform(0, 255, (8, 8)).astype(np.float32)
    np.testing.assert_allclose(D @ block @ D.T, cv2.dct(block), atol=1e-3)


def test_ijg_tables_are_libjpegs() -> None:
    """Quality 50 is the table of ITU T.81 Annex K; 90 and 75 as libjpeg scales it."""
    assert ijg_table(50)[0, 0] == 16 and ijg_table(50)[7, 7] == 99
    assert ijg_table(90)[0].tolist() == [3, 2, 2, 3, 5, 8, 10, 12]
    assert ijg_table(75)[0, :3].tolist() == [8, 6, 5]
    assert ijg_table(100).max() == 1


@pytest.mark.parametrize("quality", [40, 60, 75, 90])
def test_the_quantisation_is_read_back_from_a_decoded_jpeg(quality: int) -> None:
    """OpenCV's encoder (libjpeg) scales the IJG table by the quality: the steps read from
    the decoded pixels are that table's, and so is the quality."""
    found = Quantisation.from_image(_jpeg(_texture(), quality))
    assert found is not None
    assert found.quality == quality
    truth = ijg_table(quality)
    assert found.measured.sum() >= 8
    # A large step can read one off (its multiples hold values at +-1 of it).
    np.testing.assert_allclose(found.table[found.measured], truth[found.measured], atol=1)
    np.testing.assert_array_equal(found.table[~found.measured], truth[~found.measured])


def test_an_image_never_compressed_or_cropped_since_has_no_quantisation() -> None:
    image = _texture()
    assert Quantisation.from_image(image) is None
    assert Quantisation.from_image(_jpeg(image, 60)[3:, 5:]) is None  # the grid moved
    assert Quantisation.from_image(_jpeg(image, 60).astype(np.uint16)) is None
    assert Quantisation.from_image(np.full((480, 640), 128, np.uint8)) is None  # flat
    assert Quantisation.from_image(np.zeros((16, 16), np.uint8)) is None  # too small


def test_the_shared_photos_quantisation() -> None:
    """The AprilTag library's test photos are IJG quality 90 (the steps their files'
    tables hold); the Duckietown set is PNG."""
    folder = REALDATA / "apriltag-aprilrobotics"
    if not folder.is_dir():
        pytest.skip(f"the shared real photos are not beside the checkout ({folder})")
    for path in sorted(folder.glob("*.jpg")):
        found = Quantisation.from_image(imread(path, cv2.IMREAD_GRAYSCALE))
        assert found is not None and found.quality == 90, path.name
    png = REALDATA / "dt-apriltags-duckietown" / "test_image.png"
    assert Quantisation.from_image(imread(png, cv2.IMREAD_GRAYSCALE)) is None
