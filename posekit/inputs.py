"""What a batch reads: paths, folders and globs expanded to images and videos, videos to frames.

A path that does not exist, or a video OpenCV cannot open, is kept as a unit that carries its
error, so that it fails as an input of its own (named in the summary) rather than vanishing.
"""

from __future__ import annotations

import glob
import math
import queue
import threading
import time
from collections.abc import Generator, Iterable, Iterator, Sequence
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
    "frame_rate",
    "frame_time",
    "is_live",
    "iter_units",
    "prefetch",
    "read_frames",
    "read_live",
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
    time_s : float or None
        A video frame's timestamp (seconds from the video's start, as OpenCV reads it), a
        live frame's time since the source opened, or a frame folder's index over its frame
        rate; None for an image on its own.
    """

    source: str
    name: str
    frame: int | None = None
    image: npt.NDArray[np.uint8] | None = None
    data: bytes | None = None
    error: str | None = None
    time_s: float | None = None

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


#: Units a :func:`prefetch` thread reads ahead at most.
PREFETCH_DEPTH = 8


def prefetch(units: Iterable[Unit], depth: int = PREFETCH_DEPTH) -> Generator[Unit, None, None]:
    """The same units, read ahead by a thread: a video decodes its next frames while the
    caller detects tags in this one.

    OpenCV's decoder and the AprilTag library both release the GIL, so the two share the
    process's cores. At most ``depth`` units wait (a 1280x720 frame is 2.8 MB). An error in
    ``units`` is raised here, where the caller reads the unit it stopped at; stopping early
    (closing this iterator) stops the thread at its next unit.
    """
    check_int(depth, "depth", 1)
    waiting: queue.Queue[tuple[str, object]] = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(item: tuple[str, object]) -> bool:
        while not stop.is_set():
            try:
                waiting.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def read() -> None:
        source = iter(units)
        try:
            for unit in source:
                if not put(("unit", unit)):
                    return
            put(("end", None))
        except BaseException as exc:  # re-raised in the caller's thread
            put(("error", exc))
        finally:
            close = getattr(source, "close", None)
            if close is not None:
                close()  # a video's capture is released in the thread that read it

    reader = threading.Thread(target=read, name="posekit-prefetch", daemon=True)
    reader.start()
    try:
        while True:
            kind, item = waiting.get()
            if kind == "end":
                return
            if kind == "error":
                assert isinstance(item, BaseException)
                raise item
            assert isinstance(item, Unit)
            yield item
    finally:
        stop.set()
        reader.join()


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
                name = f"{stem}/frame_{index:06d}.png"
                time_s = frame_time(capture, index)
                yield Unit(frames.source, name, index, pixels, time_s=time_s)
            index += 1
    finally:
        capture.release()


def frame_time(capture: cv2.VideoCapture, index: int) -> float | None:
    """The timestamp (seconds) of the frame a capture has just read: OpenCV's position in
    milliseconds, or, for a video that reports none after its first frame, the index over the
    declared frame rate (None without one)."""
    ms = float(capture.get(cv2.CAP_PROP_POS_MSEC))
    if ms > 0 or index == 0:
        return ms / 1000.0
    fps = float(capture.get(cv2.CAP_PROP_FPS))
    return index / fps if fps > 0 else None


def frame_rate(source: str) -> float | None:
    """The frame rate a video declares, or None (none declared, or not readable)."""
    capture = cv2.VideoCapture(source)
    try:
        fps = float(capture.get(cv2.CAP_PROP_FPS)) if capture.isOpened() else 0.0
    finally:
        capture.release()
    return fps if math.isfinite(fps) and fps > 0 else None


def is_live(source: str) -> bool:
    """Whether an input names a live source for ``cv2.VideoCapture``: a camera index (``0``)
    or a stream URL (``rtsp://...``, ``http://...``)."""
    return source.isdigit() or "://" in source


def read_live(source: str, *, every: int = 1, max_frames: int | None = None) -> Iterator[Unit]:
    """Frames of a live source (a camera index or a stream URL) as they arrive, until it
    ends (or ``max_frames`` frames were read); a source that cannot be opened is one unit
    that carries the error.

    ``time_s`` is seconds since the first frame: by the source's own timestamps where it
    gives them, by this machine's clock for a frame that comes without one, and never going
    back (a camera's timestamps may be seconds since boot, a frame's may be missing: one
    clock, so that a tracker sees time go forward); ``frame`` counts the frames read.
    """
    check_int(every, "every", 1)
    capture = cv2.VideoCapture(int(source) if source.isdigit() else source)
    try:
        if not capture.isOpened():
            yield Unit(source, source, error=f"{source}: cannot open the live source.")
            return
        origin: float | None = None  # the source's timestamp of the first frame
        last_time, last_clock = 0.0, time.monotonic()
        index = 0
        while max_frames is None or index < max_frames:
            ok, frame = capture.read()
            if not ok:
                break
            clock = time.monotonic()
            stamp = float(capture.get(cv2.CAP_PROP_POS_MSEC)) / 1000.0
            if stamp > 0 or index == 0:
                origin = stamp if origin is None else origin
                time_s = stamp - origin
            else:  # no timestamp: the time since the previous frame, by this machine
                time_s = last_time + (clock - last_clock)
            time_s = max(time_s, last_time)
            last_time, last_clock = time_s, clock
            if index % every == 0:
                pixels = np.asarray(frame, dtype=np.uint8)
                name = f"live/frame_{index:06d}.png"
                yield Unit(source, name, index, pixels, time_s=time_s)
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
