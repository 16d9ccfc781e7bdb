"""Reading inputs ahead: a video's frames decoded in a thread while the caller works."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from posekit.errors import InvalidInputError
from posekit.inputs import FrameRange, Unit, iter_units, prefetch, read_frames


def _clip(path: Path, frames: int = 12) -> Path:
    """A small video whose frames differ (a bar moving across)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 10.0, (160, 120))
    for i in range(frames):
        image = np.full((120, 160, 3), 40, np.uint8)
        image[:, 10 * i : 10 * i + 8] = 220
        writer.write(image)
    writer.release()
    return path


def test_prefetched_frames_are_the_frames_in_order(tmp_path: Path) -> None:
    video = _clip(tmp_path / "clip.avi")
    direct = list(iter_units([(str(video), "clip.avi")]))
    ahead = list(prefetch(iter_units([(str(video), "clip.avi")]), depth=2))
    assert len(direct) == len(ahead) == 12
    for a, b in zip(direct, ahead, strict=True):
        assert (a.name, a.frame, a.time_s) == (b.name, b.frame, b.time_s)
        assert a.image is not None and b.image is not None
        assert np.array_equal(a.image, b.image)


def test_an_error_while_reading_reaches_the_caller_after_the_units_before_it() -> None:
    def units() -> Iterator[Unit]:
        yield Unit("a.png", "a.png")
        yield Unit("b.png", "b.png")
        raise InvalidInputError("c.png: broken")

    seen = []
    with pytest.raises(InvalidInputError, match=r"c\.png: broken"):
        for unit in prefetch(units()):
            seen.append(unit.source)
    assert seen == ["a.png", "b.png"]


def test_stopping_early_stops_the_reader_and_releases_the_video(tmp_path: Path) -> None:
    """A consumer that stops after two frames (a failed run, ``--max-frames``) leaves no
    thread behind, and the video's generator is closed in the reader (its capture
    released)."""
    video = _clip(tmp_path / "clip.avi", frames=40)
    closed = threading.Event()

    def frames() -> Iterator[Unit]:
        try:
            yield from read_frames(FrameRange(str(video), "clip.avi", 0, None, 1))
        finally:
            closed.set()

    ahead = prefetch(frames(), depth=3)
    first = [next(ahead), next(ahead)]
    ahead.close()
    assert [u.frame for u in first] == [0, 1]
    assert closed.is_set()
    assert not [t for t in threading.enumerate() if t.name == "posekit-prefetch"]


def test_a_depth_below_one_is_refused() -> None:
    with pytest.raises(InvalidInputError, match="depth"):
        next(prefetch([], depth=0))
