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

__all__ = [
    "IMAGE_SUFFIXES",
    "VIDEO_SUFFIXES",
    "FrameRange",
    "Unit",
    "expand_inputs",
    "frame_count",
    "iter_units",
    "read_frames",
]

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
    data : bytes or None
        The file's bytes, read where the batch runs and shipped to a worker that cannot see
        the file (``--ship-bytes``); None where the worker reads the file itself.
    error : str or None
        Why the input cannot be processed, when that is known before any worker sees it.
    """

    source: str
    name: str
    frame: int | None = None
    image: npt.NDArray[np.uint8] | None = None
    data: bytes | None = None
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


@dataclass(frozen=True)
class FrameRange:
    """Frames ``start`` to ``stop`` (excluded; None: to the end) of a video, every ``every``-th
    one counted from frame 0: what a worker that opens the video itself reads
    (:func:`read_frames`). ``declared`` is the frame count the video declares, which an
    open-ended range uses to split (declared counts can be short, so the last range reads on
    to the end)."""

    source: str
    name: str
    start: int
    stop: int | None
    every: int = 1
    declared: int = 0

    def where(self) -> str:
        """The video and its frames, as messages name them."""
        end = "the end" if self.stop is None else str(self.stop - 1)
        return f"{self.source} frames {self.start} to {end}"

    def split(self) -> list[FrameRange]:
        """One range per frame it reads (to retry them one by one); the last stays open-ended,
        as frame counts can be short."""
        first = -(-self.start // self.every) * self.every
        last = self.stop if self.stop is not None else max(first, self.declared)
        singles = [
            FrameRange(self.source, self.name, i, i + 1, self.every)
            for i in range(first, last, self.every)
        ]
        if self.stop is None:
            singles.append(FrameRange(self.source, self.name, last, None, self.every, last))
        return singles


def iter_units(items: Iterable[tuple[str, str]], *, every: int = 1) -> Iterator[Unit]:
    """One unit per image file, and one per ``every``-th frame of each video (read here)."""
    check_int(every, "every", 1)
    for source, name in items:
        if Path(source).suffix.lower() not in VIDEO_SUFFIXES:
            yield Unit(source, name)
        else:
            yield from read_frames(FrameRange(source, name, 0, None, every))


def read_frames(frames: FrameRange) -> Iterator[Unit]:
    """The units of a video's frames, decoded; a video OpenCV cannot open (or seek to
    ``frames.start`` in) is one unit that carries the error."""
    capture = cv2.VideoCapture(frames.source)
    try:
        if not capture.isOpened():
            yield Unit(frames.source, frames.name, error=f"{frames.source}: not a readable video.")
            return
        index = frames.start
        arrived = _seek(capture, index) if index > 0 else True
        if arrived is None:
            message = f"{frames.source}: cannot seek to frame {index}."
            yield Unit(frames.source, frames.name, index, error=message)
            return
        if not arrived:
            return  # the video ends before the range starts
        stem = Path(frames.name).with_suffix("")
        while frames.stop is None or index < frames.stop:
            ok, frame = capture.read()
            if not ok:
                break
            if index % frames.every == 0:
                pixels = np.asarray(frame, dtype=np.uint8)
                yield Unit(frames.source, f"{stem}/frame_{index:06d}.png", index, pixels)
            index += 1
    finally:
        capture.release()


def _seek(capture: cv2.VideoCapture, index: int) -> bool | None:
    """Put the capture before frame ``index``: by OpenCV's frame-index seek where the video
    reports that it arrived there, else by reading from the start. False if the video ends
    before ``index``; None if it can be neither sought nor rewound."""
    moved = capture.set(cv2.CAP_PROP_POS_FRAMES, index)
    if moved and capture.get(cv2.CAP_PROP_POS_FRAMES) == index:
        return True
    capture.set(cv2.CAP_PROP_POS_FRAMES, 0)
    if capture.get(cv2.CAP_PROP_POS_FRAMES) != 0:
        return None
    return all(capture.grab() for _ in range(index))


def frame_count(source: str) -> int | None:
    """The frame count a video declares (0 for none), or None when OpenCV cannot open it."""
    capture = cv2.VideoCapture(source)
    try:
        if not capture.isOpened():
            return None
        return max(0, int(capture.get(cv2.CAP_PROP_FRAME_COUNT)))
    finally:
        capture.release()
