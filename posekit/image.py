"""Reading images and converting them to the 8-bit grayscale the detectors take."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any, BinaryIO

import cv2
import numpy as np
import numpy.typing as npt

from posekit.errors import ImageError

__all__ = ["GrayImage", "decode_image", "load_image", "read_image_bytes", "to_gray"]

GrayImage = npt.NDArray[np.uint8]


def load_image(path: str | Path) -> npt.NDArray[Any]:
    """Read an image file as OpenCV does (BGR, or gray, 8 or 16 bit), or raise ImageError."""
    file = _check_file(Path(path))
    image = _decode(file)
    if image is None:
        raise ImageError(f"{file}: not a readable image (corrupt, truncated or unknown format).")
    with file.open("rb") as stream:
        if _truncated_jpeg(stream):
            raise ImageError(_TRUNCATED.format(file=file))
    return image


def read_image_bytes(path: str | Path) -> bytes:
    """An image file's bytes, unread by OpenCV (to decode elsewhere with :func:`decode_image`),
    or the ImageError :func:`load_image` raises for a missing or empty file."""
    file = _check_file(Path(path))
    try:
        return file.read_bytes()
    except OSError as exc:
        raise ImageError(f"{file}: cannot read image: {exc.strerror}.") from exc


def decode_image(data: bytes, source: str | Path) -> npt.NDArray[Any]:
    """The image in a file's bytes, as :func:`load_image` reads the file itself: the same
    pixels and the same errors, named by ``source``."""
    if not data:
        raise ImageError(f"{source}: empty file, not an image.")
    try:
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        raise ImageError(f"{source}: not a readable image ({_cv2_reason(exc)}).") from exc
    if image is None:
        raise ImageError(f"{source}: not a readable image (corrupt, truncated or unknown format).")
    if _truncated_jpeg(io.BytesIO(data)):
        raise ImageError(_TRUNCATED.format(file=source))
    return np.asarray(image)


_TRUNCATED = (
    "{file}: truncated JPEG (no end-of-image marker after the image data); "
    "libjpeg decoded only part of it."
)


def _check_file(file: Path) -> Path:
    if not file.is_file():
        if not file.exists():
            raise ImageError(f"{file}: no such image file.")
        raise ImageError(f"{file}: not a file.")
    if file.stat().st_size == 0:
        raise ImageError(f"{file}: empty file, not an image.")
    return file


def _decode(file: Path) -> npt.NDArray[Any] | None:
    """OpenCV's decode of a file, None if it is no image. When OpenCV refuses it, the bytes
    are read to say why (unreadable, or not an image), and a path OpenCV cannot open
    (non-ASCII on Windows) is decoded from them."""
    try:
        image = cv2.imread(str(file), cv2.IMREAD_UNCHANGED)
        if image is not None:
            return image
        try:
            data = np.fromfile(file, dtype=np.uint8)
        except OSError as exc:
            raise ImageError(f"{file}: cannot read image: {exc.strerror}.") from exc
        return None if str(file).isascii() else cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:  # a header declaring more pixels than OpenCV decodes, say
        raise ImageError(f"{file}: not a readable image ({_cv2_reason(exc)}).") from exc


_JPEG_START, _JPEG_END, _JPEG_SCAN = b"\xff\xd8", b"\xff\xd9", b"\xff\xda"


def _truncated_jpeg(stream: BinaryIO) -> bool:
    """Whether a file is a JPEG whose image data has no end-of-image marker after it.

    libjpeg decodes a truncated file as far as it goes, pads the rest and only warns. The
    marker ends every complete JPEG; some cameras append data after it, so the test is for a
    marker after the last start-of-scan, not at the very end. Costs one short read for a
    whole file.
    """
    if stream.read(2) != _JPEG_START:
        return False
    stream.seek(-2, 2)
    if stream.read(2) == _JPEG_END:
        return False
    stream.seek(0)
    data = stream.read()
    return data.rfind(_JPEG_END) < data.rfind(_JPEG_SCAN)


def _cv2_reason(exc: cv2.error) -> str:
    """What OpenCV's error says, in a few words."""
    text = str(exc)
    if "CV_IO_MAX_IMAGE_PIXELS" in text:
        return "its header declares more pixels than OpenCV decodes, CV_IO_MAX_IMAGE_PIXELS"
    lines = text.strip().splitlines()
    return f"OpenCV: {lines[-1].strip()}" if lines else "OpenCV refused it"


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
