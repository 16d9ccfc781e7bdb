"""Reading images and converting them to the 8-bit grayscale the detectors take."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from posekit.errors import ImageError

__all__ = ["GrayImage", "load_image", "to_gray"]

GrayImage = npt.NDArray[np.uint8]


def load_image(path: str | Path) -> npt.NDArray[Any]:
    """Read an image file as OpenCV does (BGR, or gray, 8 or 16 bit), or raise ImageError."""
    file = Path(path)
    if not file.is_file():
        if not file.exists():
            raise ImageError(f"{file}: no such image file.")
        raise ImageError(f"{file}: not a file.")
    if file.stat().st_size == 0:
        raise ImageError(f"{file}: empty file, not an image.")
    image = cv2.imread(str(file), cv2.IMREAD_UNCHANGED)
    if image is not None:
        return image
    # Read the bytes ourselves, to say why: unreadable, or not an image. A path OpenCV
    # cannot open (non-ASCII on Windows) is decoded from them.
    try:
        data = np.fromfile(file, dtype=np.uint8)
    except OSError as exc:
        raise ImageError(f"{file}: cannot read image: {exc.strerror}.") from exc
    if not str(file).isascii():
        image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ImageError(f"{file}: not a readable image (corrupt, truncated or unknown format).")
    return image


def to_gray(image: Any, name: str = "image") -> GrayImage:
    """Convert a path or an array (gray, BGR, BGRA; uint8 or uint16) to contiguous gray uint8.

    16-bit images are scaled by 255/65535. Float images are refused: their range is ambiguous.
    """
    if isinstance(image, (str, Path)):
        name = str(image)
        image = load_image(image)
    if not isinstance(image, np.ndarray):
        raise ImageError(
            f"Expected {name} to be a path or a numpy array, got {type(image).__name__}."
        )
    if image.size == 0:
        raise ImageError(f"Expected {name} to be a non-empty image, got shape {image.shape}.")
    if image.dtype == np.uint16:
        image = cv2.convertScaleAbs(image, alpha=255.0 / 65535.0)
    elif image.dtype != np.uint8:
        raise ImageError(f"Expected {name} to have dtype uint8 or uint16, got {image.dtype}.")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2:
        gray = image
    elif image.ndim == 3 and image.shape[2] == 3:
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    elif image.ndim == 3 and image.shape[2] == 4:
        gray = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    else:
        raise ImageError(
            f"Expected {name} to have shape (H, W), (H, W, 3) or (H, W, 4), got {image.shape}."
        )
    return np.ascontiguousarray(gray)
