"""The AprilTag 3 C library through the ``apriltag-python`` binding.

Conventions converted here, once (``docs/conventions.md``):
- the library's corners ``lb, rb, rt, lt`` (its ``det->p``, counter-clockwise as seen for an
  upright tag) become posekit's top-left, top-right, bottom-right, bottom-left;
- the library puts pixel centres at +0.5 (a pixel spans [i, i + 1]); OpenCV and posekit put
  them on integer coordinates, so 0.5 px is subtracted from every coordinate.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import Any

import numpy as np

from posekit.detection import Detection, quad_center
from posekit.errors import InvalidInputError
from posekit.families import get_family
from posekit.image import GrayImage

__all__ = ["APRILTAG_PIXEL_OFFSET", "AprilTagBackend"]

#: The library's pixel convention minus OpenCV's, in x and in y.
APRILTAG_PIXEL_OFFSET = 0.5

#: The library's corner order lb, rb, rt, lt -> posekit's tl, tr, br, bl.
_TO_POSEKIT_ORDER = [3, 2, 1, 0]


class AprilTagBackend:
    """Detect AprilTag families with the AprilTag 3 library.

    Parameters take the libraries' defaults: ``decimate=2.0``,
    ``blur=0.0``, ``refine_edges=True``, ``threads=1`` (apriltag-python's) and ``max_hamming=2``
    (the C library's own default for a family; apriltag-python's is 1).
    """

    name = "apriltag"

    def __init__(
        self,
        families: Sequence[str] = ("tag36h11",),
        *,
        decimate: float = 2.0,
        blur: float = 0.0,
        refine_edges: bool = True,
        threads: int = 1,
        max_hamming: int = 2,
    ) -> None:
        import apriltag  # the C extension loads libapriltag.so.3; see docs/conventions.md

        self.families = tuple(get_family(f).name for f in families)
        self._detectors: list[tuple[str, Any]] = []
        for name in self.families:
            family = get_family(name)
            if family.apriltag is None:
                raise InvalidInputError(
                    f"Expected a family the apriltag backend decodes, got {name!r}; "
                    "use backend='aruco' for OpenCV's dictionaries."
                )
            try:
                detector = apriltag.apriltag(
                    family.apriltag,
                    threads=int(threads),
                    maxhamming=int(max_hamming),
                    decimate=float(decimate),
                    blur=float(blur),
                    refine_edges=bool(refine_edges),
                )
            except (RuntimeError, ValueError) as exc:
                raise InvalidInputError(f"AprilTag detector for {name!r} refused: {exc}") from exc
            self._detectors.append((name, detector))
        # The C detector keeps per-call state: one call at a time per detector object.
        self._lock = threading.Lock()

    def detect(self, gray: GrayImage) -> list[Detection]:
        results: list[Detection] = []
        with self._lock:
            raw = [(name, detector.detect(gray)) for name, detector in self._detectors]
        for name, detections in raw:
            for det in detections:
                corners = (
                    np.asarray(det["lb-rb-rt-lt"], dtype=np.float64)[_TO_POSEKIT_ORDER]
                    - APRILTAG_PIXEL_OFFSET
                )
                results.append(
                    Detection(
                        family=name,
                        id=int(det["id"]),
                        corners=corners,
                        center=quad_center(corners),
                        hamming=int(det["hamming"]),
                        decision_margin=float(det["margin"]),
                        backend=self.name,
                    )
                )
        return results
