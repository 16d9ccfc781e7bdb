"""Annotated frames written as videos: one ``cv2.VideoWriter`` per input video, in frame order.

``posekit annotate`` and ``posekit track --annotate`` on a video write ``DIR/<video stem>.mp4``
at the input's frame rate (over ``--every``); a live source writes ``DIR/live.mp4``. Asked
for frames (``--frames``), they write one PNG per frame instead, as for images.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from posekit.errors import OutputError

__all__ = ["DEFAULT_FPS", "VIDEO_CODECS", "VideoSink"]

#: The frame rate of a video written for a source that declares none (frames/s).
DEFAULT_FPS = 30.0
#: FourCC by output suffix; both are in every OpenCV build's own encoders.
VIDEO_CODECS = {".mp4": "mp4v", ".avi": "MJPG"}


class VideoSink:
    """Annotated frames, written into one video per source as they arrive.

    Parameters
    ----------
    folder : str or Path
        Where the videos go: ``folder / (stem + suffix)``, the stem being the frame's output
        name's folder (``clip/frame_000012.png`` goes into ``clip.mp4``).
    suffix : {".mp4", ".avi"}
    """

    def __init__(self, folder: str | Path, suffix: str = ".mp4") -> None:
        if suffix not in VIDEO_CODECS:
            raise OutputError(
                f"Expected a video suffix in {', '.join(VIDEO_CODECS)}, got {suffix!r}."
            )
        self.folder = Path(folder)
        self.suffix = suffix
        self.paths: list[Path] = []
        self._writers: dict[str, tuple[Any, tuple[int, int]]] = {}

    def target(self, name: str) -> Path:
        """The video a frame with output name ``name`` goes into."""
        return self.folder / Path(name).parent.with_suffix(self.suffix)

    def write(self, name: str, image: npt.NDArray[np.uint8], fps: float | None) -> None:
        """Append a BGR (or gray) frame to its video, opening it at ``fps`` on its first frame.

        Raises
        ------
        OutputError
            If the video cannot be opened for writing.
        """
        key = str(self.target(name))
        if key not in self._writers:
            path = Path(key)
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise OutputError(
                    f"{path}: cannot write the video: {exc.strerror or exc}."
                ) from exc
            size = (int(image.shape[1]), int(image.shape[0]))
            rate = fps if fps is not None and fps > 0 else DEFAULT_FPS
            fourcc = cv2.VideoWriter.fourcc(*VIDEO_CODECS[self.suffix])
            writer = cv2.VideoWriter(str(path), fourcc, rate, size)
            if not writer.isOpened():
                raise OutputError(f"{path}: OpenCV cannot open a video for writing there.")
            self._writers[key] = (writer, size)
            self.paths.append(path)
        writer, size = self._writers[key]
        frame = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        if (frame.shape[1], frame.shape[0]) != size:
            frame = cv2.resize(frame, size, interpolation=cv2.INTER_AREA)
        writer.write(np.ascontiguousarray(frame[:, :, :3]))

    def close(self) -> None:
        """Finish every video."""
        for writer, _size in self._writers.values():
            writer.release()
        self._writers.clear()

    def __enter__(self) -> VideoSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
