"""What a batch reads: paths, folders and globs expanded to images and videos, videos to frames.

A path that does not exist, or a video OpenCV cannot open, is kept as a unit that carries its
error, so that it fails as an input of its own (named in the summary) rather than vanishing.
"""

from __future__ import annotations

import glob
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from posekit.validation import check_int

__all__ = ["IMAGE_SUFFIXES", "VIDEO_SUFFIXES", "Unit", "expand_inputs", "iter_units"]

IMAGE_SUFFIXES = frozenset(
    {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm", ".pnm"}
)
VIDEO_SUFFIXES = frozenset({".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg"})


@dataclass(frozen=True)
class Unit:
    """One image to process: a file, or a frame of a video (then ``image`` holds its pixels).

    Attributes
    ----------
    source : str
        The input as the user named it (the record's ``image``).
    name : str
        Output name relative to an annotation folder.
    frame : int or None
        The frame index within a video; None for an image file.
    image : ndarray or None
        The decoded frame of a video; None for a file read by the worker.
    error : str or None
        Why the input cannot be processed, when that is known before any worker sees it.
    """

    source: str
    name: str
    frame: int | None = None
    image: npt.NDArray[np.uint8] | None = None
    error: str | None = None

    def where(self) -> str:
        """The input and frame, as messages name them."""
        return self.source if self.frame is None else f"{self.source} frame {self.frame}"


def expand_inputs(paths: Sequence[str | Path], *, recursive: bool = False) -> list[tuple[str, str]]:
    """Images and videos named by paths, folders and globs, as (path, output name) pairs.

    Folders list their images (and videos) sorted; with ``recursive`` their subfolders too,
    output names keep the relative path. A path that does not exist is kept, so that it fails
    as an input of its own rather than vanishing.
    """
    items: list[tuple[str, str]] = []
    suffixes = IMAGE_SUFFIXES | VIDEO_SUFFIXES
    for raw in paths:
        text = str(raw)
        path = Path(text)
        if path.is_dir():
            pattern = "**/*" if recursive else "*"
            for file in sorted(path.glob(pattern)):
                if file.is_file() and file.suffix.lower() in suffixes:
                    items.append((str(file), str(file.relative_to(path))))
        elif glob.has_magic(text):
            for match in sorted(glob.glob(text, recursive=recursive)):
                file = Path(match)
                if file.is_file() and file.suffix.lower() in suffixes:
                    items.append((match, file.name))
        else:
            items.append((text, path.name))
    return items


def iter_units(items: Iterable[tuple[str, str]], *, every: int = 1) -> Iterator[Unit]:
    """One unit per image file, and one per ``every``-th frame of each video (read here)."""
    check_int(every, "every", 1)
    for source, name in items:
        if Path(source).suffix.lower() not in VIDEO_SUFFIXES:
            yield Unit(source, name)
            continue
        capture = cv2.VideoCapture(source)
        if not capture.isOpened():
            yield Unit(source, name, error=f"{source}: not a readable video.")
            continue
        index = 0
        try:
            while True:
                ok, frame = capture.read()
                if not ok:
                    break
                if index % every == 0:
                    stem = Path(name).with_suffix("")
                    pixels = np.asarray(frame, dtype=np.uint8)
                    yield Unit(source, f"{stem}/frame_{index:06d}.png", index, pixels)
                index += 1
        finally:
            capture.release()
