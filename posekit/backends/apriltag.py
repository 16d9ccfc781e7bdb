"""The AprilTag 3 C library through the ``apriltag-python`` binding.

Conventions converted here, once (``docs/conventions.md``):
- the library's corners ``lb, rb, rt, lt`` (its ``det->p``, counter-clockwise as seen for an
  upright tag) become posekit's top-left, top-right, bottom-right, bottom-left;
- the library puts pixel centres at +0.5 (a pixel spans [i, i + 1]); OpenCV and posekit put
  them on integer coordinates, so 0.5 px is subtracted from every coordinate.
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import replace
from typing import Any

import numpy as np

from posekit.detection import Detection, quad_center
from posekit.errors import InvalidInputError
from posekit.families import Family, get_family
from posekit.image import GrayImage
from posekit.validation import check_int, check_number

__all__ = ["APRILTAG_PIXEL_OFFSET", "AprilTagBackend", "from_library"]

#: The library's pixel convention minus OpenCV's, in x and in y.
APRILTAG_PIXEL_OFFSET = 0.5

#: The library's corner order lb, rb, rt, lt -> posekit's tl, tr, br, bl.
_TO_POSEKIT_ORDER = [3, 2, 1, 0]

#: Pixels an image (after decimation) needs on each side before the library is called. The C
#: library crashes below 3 rows after decimation (SIGSEGV) and on 1-2 columns at fractional
#: factors (SIGFPE); no tag fits in fewer than 8 pixels (a tag16h5 square of 1-pixel cells
#: with its white border).
MIN_SIDE_PX = 8
#: The largest Hamming distance the library corrects (its decode table grows with it).
MAX_HAMMING = 3
#: The largest tag (pixels across its quad's bounding box) that
#: :meth:`AprilTagBackend.detect_at_full_resolution` finds again: the decimated quads of
#: small tags are the ones a pixel off, and a larger crop costs the library more.
REDETECT_MAX_PX = 64.0
#: Pixels of margin beyond a quarter of a tag's size (its quiet zone and as much again)
#: around its quad, for :meth:`AprilTagBackend.detect_at_full_resolution`'s crop.
_CROP_MARGIN_PX = 4.0


class AprilTagBackend:
    """Detect AprilTag families with the AprilTag 3 library.

    Parameters take the libraries' defaults: ``decimate=2.0`` (a whole number or 1.5),
    ``blur=0.0``,
    ``refine_edges=True``, ``threads=1`` (apriltag-python's). ``max_hamming`` (bits corrected)
    and ``min_margin`` (decision-margin floor) default per family (``Family.max_hamming``,
    ``Family.min_margin``): 2 and 0 where the family's code distance keeps noise out, as the C
    library does; 0 and 25 for tag16h5, 1 and 5 for tag25h9, 0 for tagCircle21h7.
    """

    name = "apriltag"

    def __init__(
        self,
        families: Sequence[str | Family] = ("tag36h11",),
        *,
        decimate: float = 2.0,
        blur: float = 0.0,
        refine_edges: bool = True,
        threads: int = 1,
        max_hamming: int | None = None,
        min_margin: float | None = None,
    ) -> None:
        resolved = {family.name: family for family in map(get_family, families)}
        self.families = tuple(resolved)
        decimate = check_number(decimate, "decimate", 1.0)
        if decimate != 1.5 and not decimate.is_integer():
            # The library decimates by floor(decimate) (1.5 has its own filter) but scales
            # the quads back by decimate itself: other factors find no tag at all (measured
            # on the shared photos: 1.1, 1.25, 1.75, 2.5 and 3.5 gave 0 where 2 gave 84).
            raise InvalidInputError(
                f"Expected decimate to be a whole number >= 1 or 1.5 (the AprilTag library "
                f"finds no tags at other factors), got {decimate:g}."
            )
        blur = check_number(blur, "blur", -math.inf)
        for name, family in resolved.items():
            if family.apriltag is None:
                raise InvalidInputError(
                    f"Expected a family the apriltag backend decodes, got {name!r}; "
                    "use backend='aruco' for OpenCV's dictionaries."
                )
        if max_hamming is not None:
            check_int(max_hamming, "max_hamming", 0, MAX_HAMMING)
        if min_margin is not None:
            min_margin = check_number(min_margin, "min_margin", 0.0)
        #: Per family: (bits corrected, decision-margin floor); the family's defaults unless
        #: given (docs/conventions.md, "Ghost tags").
        self.acceptance = {
            name: (
                family.max_hamming if max_hamming is None else int(max_hamming),
                family.min_margin if min_margin is None else min_margin,
            )
            for name, family in resolved.items()
        }
        self.decimate = decimate
        self._library_names = {name: family.apriltag for name, family in resolved.items()}
        self._settings = {
            "threads": check_int(threads, "threads", 1),
            "blur": blur,
            "refine_edges": bool(refine_edges),
        }
        self._pools = self._pools_at(decimate)
        for pool in self._pools.values():
            with pool.borrow():
                pass  # builds one now: a setting the library refuses fails here

    def _pool(self, name: str, decimate: float) -> _DetectorPool:
        """The process's pool of library detectors of family ``name`` at ``decimate`` for
        this backend's settings."""
        library_name = self._library_names[name]
        assert library_name is not None  # checked in __init__
        return _detector_pool(library_name, decimate, self.acceptance[name][0], self._settings)

    def _pools_at(self, decimate: float) -> dict[str, _DetectorPool]:
        """Per family, :meth:`_pool` at ``decimate``."""
        return {name: self._pool(name, decimate) for name in self.families}

    def _pools_for(self, gray: GrayImage) -> dict[str, _DetectorPool]:
        """The detectors to run on an image: an image too small to decimate safely is
        searched at full resolution; one too small to hold a tag is not searched."""
        side = min(gray.shape[:2])
        if side < MIN_SIDE_PX:
            return {}
        if side // self.decimate >= MIN_SIDE_PX:
            return self._pools
        return self._pools_at(1.0)

    def detect_at_full_resolution(self, gray: GrayImage, detection: Detection) -> Detection | None:
        """One tag found at the backend's decimation, found again by the library at
        decimation 1 in a crop around its quad; None where the backend does not decimate or
        the crop does not hold that tag.

        The library fits a decimated image's quad at that resolution, and a small tag's can
        be a pixel or more off: on 0.06 m tags at 2.2 m (2.9 px cells) one corner came out
        2.5 px from the truth at decimation 2, 0.2 px at decimation 1. The edge fit declines
        such a start, and a declined tag keeps the library's corners, so they are taken at
        decimation 1 (``Detector.refine_and_pose``).
        """
        if self.decimate == 1.0 or detection.family not in self._library_names:
            return None
        height, width = gray.shape[:2]
        low, high = detection.corners.min(axis=0), detection.corners.max(axis=0)
        size = float(np.max(high - low))
        if size > REDETECT_MAX_PX:
            return None  # a large tag's decimated quad is good; its crop would cost much
        pad = 0.25 * size + _CROP_MARGIN_PX
        # The crop starts on the library's 4-pixel threshold tiles, as the whole image's do.
        x0, y0 = (np.maximum(np.floor(low - pad), 0) // 4 * 4).astype(int)
        x1 = int(min(np.ceil(high[0] + pad), width))
        y1 = int(min(np.ceil(high[1] + pad), height))
        if min(x1 - x0, y1 - y0) < MIN_SIDE_PX:
            return None
        crop = np.ascontiguousarray(gray[y0:y1, x0:x1])
        with self._pool(detection.family, 1.0).borrow() as detector:
            found = detector.detect(crop)
        offset = np.array([x0, y0], dtype=np.float64)
        floor = self.acceptance[detection.family][1]
        for det in found:
            if int(det["id"]) != detection.id or det["margin"] < floor:
                continue
            again = from_library(det, detection.family)
            corners = again.corners + offset
            center = quad_center(corners)
            if np.linalg.norm(center - detection.center) <= 0.25 * size:
                return replace(again, corners=corners, center=center)
        return None

    def detect(self, gray: GrayImage) -> list[Detection]:
        results: list[Detection] = []
        raw = []
        for name, pool in self._pools_for(gray).items():
            with pool.borrow() as detector:
                raw.append((name, detector.detect(gray)))
        for name, detections in raw:
            floor = self.acceptance[name][1]
            for det in detections:
                if det["margin"] < floor:
                    continue  # a ghost: noise decodes with a small margin
                results.append(from_library(det, name))
        return results


class _DetectorPool:
    """Library detectors of one family and one set of settings, lent one caller at a time.

    The C detector keeps per-call state, so a detector serves one call at a time; a caller
    that finds none free gets a new one, so threads detect in parallel as with a detector
    each. Building one takes 49 ms for tag36h11 (its decode table), and ``posekit.detect``
    makes a backend a call: the pools are the process's (:func:`_detector_pool`), and a
    detector outlives the backend that first asked for it. The process keeps as many as
    ever detected at once for each settings, about 36 MB each for tag36h11 at
    ``max_hamming=2`` (most of it the decode table).
    """

    def __init__(self, library_name: str, build: Callable[[], Any]) -> None:
        self.library_name = library_name
        self._build = build
        self._free: list[Any] = []
        self._lock = threading.Lock()

    @contextmanager
    def borrow(self) -> Iterator[Any]:
        with self._lock:
            detector = self._free.pop() if self._free else None
        if detector is None:
            try:
                detector = self._build()
            except (RuntimeError, ValueError) as exc:
                raise InvalidInputError(
                    f"AprilTag detector for {self.library_name!r} refused: {exc}"
                ) from exc
        try:
            yield detector
        finally:
            with self._lock:
                self._free.append(detector)


_POOLS: dict[tuple[str, float, int, tuple[tuple[str, Any], ...]], _DetectorPool] = {}
_POOLS_LOCK = threading.Lock()


def _unlock_pools_in_child() -> None:
    """A forked child has one thread: a lock another thread of the parent held is free
    again. A detector that thread was using is not among the free ones, so never lent."""
    global _POOLS_LOCK
    _POOLS_LOCK = threading.Lock()
    for pool in _POOLS.values():
        pool._lock = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_unlock_pools_in_child)


def _detector_pool(
    library_name: str, decimate: float, max_hamming: int, settings: dict[str, Any]
) -> _DetectorPool:
    """The process's pool of library detectors for a family at these settings."""
    key = (library_name, float(decimate), max_hamming, tuple(sorted(settings.items())))
    with _POOLS_LOCK:
        pool = _POOLS.get(key)
        if pool is None:

            def build() -> Any:
                import apriltag  # the C extension loads libapriltag.so.3; docs/conventions.md

                return apriltag.apriltag(
                    library_name, decimate=decimate, maxhamming=max_hamming, **settings
                )

            pool = _POOLS[key] = _DetectorPool(library_name, build)
    return pool


def from_library(det: dict[str, Any], family: str) -> Detection:
    """One apriltag-python detection in posekit's conventions (corner order, pixel centres).

    Parameters
    ----------
    det : dict
        As ``apriltag.apriltag(...).detect`` gives it (``id``, ``hamming``, ``margin``,
        ``lb-rb-rt-lt``).
    family : str
        posekit's name of its family.

    Returns
    -------
    Detection
    """
    corners = (
        np.asarray(det["lb-rb-rt-lt"], dtype=np.float64)[_TO_POSEKIT_ORDER] - APRILTAG_PIXEL_OFFSET
    )
    return Detection(
        family=family,
        id=int(det["id"]),
        corners=corners,
        center=quad_center(corners),
        hamming=int(det["hamming"]),
        decision_margin=float(det["margin"]),
        backend=AprilTagBackend.name,
    )
