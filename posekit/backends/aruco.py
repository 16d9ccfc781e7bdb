"""OpenCV's ``cv2.aruco.ArucoDetector``: every predefined ArUco and AprilTag dictionary.

Conventions converted here, once (``docs/conventions.md``): OpenCV's corners are in
OpenCV's pixel convention and in the order top-left, top-right, bottom-right, bottom-left of
the marker as OpenCV draws it, except with ``CORNER_REFINE_APRILTAG``: then its candidates
come from its port of the AprilTag quad detector, whose corners keep AprilTag's pixel
convention (centres at +0.5), and posekit subtracts ``APRILTAG_PIXEL_OFFSET`` as for the
apriltag backend. OpenCV draws its AprilTag dictionaries turned 180 degrees from the AprilTag
project's upright images, so for those families the corners are rolled by
``Family.opencv_turns`` quarter turns to start at the AprilTag-upright top-left.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from posekit.backends.apriltag import APRILTAG_PIXEL_OFFSET
from posekit.detection import Detection, quad_center
from posekit.errors import InvalidInputError
from posekit.families import Family, get_family, opencv_dictionary
from posekit.image import GrayImage

__all__ = ["ArucoBackend"]

_REFINEMENT = {
    "none": cv2.aruco.CORNER_REFINE_NONE,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
}


class ArucoBackend:
    """Detect OpenCV dictionaries with ``cv2.aruco.ArucoDetector``.

    ``corner_refinement="subpix"`` is on by default; other ``DetectorParameters`` keep
    OpenCV's defaults unless given in ``parameters`` (attribute name -> value).
    """

    name = "aruco"

    def __init__(
        self,
        families: Sequence[str | Family] = ("tag36h11",),
        *,
        corner_refinement: str = "subpix",
        parameters: dict[str, Any] | None = None,
    ) -> None:
        resolved = {family.name: family for family in map(get_family, families)}
        self.families = tuple(resolved)
        if corner_refinement not in _REFINEMENT:
            raise InvalidInputError(
                f"Expected corner_refinement in {sorted(_REFINEMENT)}, got {corner_refinement!r}."
            )
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = _REFINEMENT[corner_refinement]
        for key, value in (parameters or {}).items():
            if not hasattr(params, key):
                raise InvalidInputError(
                    f"Expected a cv2.aruco.DetectorParameters attribute, got {key!r}."
                )
            setattr(params, key, value)
        # Measured on the `aruco` renders: 0.46 px in x and in y with it (0.48 at blur 1.5),
        # as the AprilTag library's 0.50; the rest is the port's own.
        self._offset = (
            APRILTAG_PIXEL_OFFSET
            if params.cornerRefinementMethod == cv2.aruco.CORNER_REFINE_APRILTAG
            else 0.0
        )
        self._detectors: list[tuple[str, int, Any]] = []
        for name, family in resolved.items():
            dictionary = opencv_dictionary(family)
            self._detectors.append(
                (name, family.opencv_turns, cv2.aruco.ArucoDetector(dictionary, params))
            )
        self._lock = threading.Lock()

    def detect(self, gray: GrayImage) -> list[Detection]:
        results: list[Detection] = []
        with self._lock:
            raw = [
                (name, turns, detector.detectMarkers(gray))
                for name, turns, detector in self._detectors
            ]
        for name, turns, (corners_list, ids, _rejected) in raw:
            if ids is None:
                continue
            for quad, marker_id in zip(corners_list, ids.reshape(-1), strict=True):
                quad_px = np.asarray(quad, dtype=np.float64).reshape(4, 2) - self._offset
                corners = np.roll(quad_px, -turns, axis=0)
                results.append(
                    Detection(
                        family=name,
                        id=int(marker_id),
                        corners=corners,
                        center=quad_center(corners),
                        hamming=0,
                        decision_margin=float("nan"),
                        backend=self.name,
                    )
                )
        return results
