"""The detection record every backend returns, and the Protocol backends implement."""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Protocol

import numpy as np

from posekit.image import GrayImage
from posekit.validation import FloatArray

if TYPE_CHECKING:
    from posekit.pose import TagPose

__all__ = ["Backend", "Detection", "quad_center"]


@dataclass(frozen=True, eq=False)
class Detection:
    """One marker found in an image, in posekit's conventions (``docs/conventions.md``).

    Attributes
    ----------
    family : str
        posekit's family name, e.g. ``"tag36h11"`` or ``"DICT_4X4_50"``.
    id : int
    corners : ndarray, shape (4, 2)
        Top-left, top-right, bottom-right, bottom-left of the tag as printed upright, in
        OpenCV's pixel convention (pixel centres on integer coordinates).
    center : ndarray, shape (2,)
        Image of the tag centre: the intersection of the diagonals.
    hamming : int
        Bits corrected when decoding.
    decision_margin : float
        The AprilTag library's decision margin (its header: "the average difference between
        the intensity of a data bit versus the decision threshold", in grey levels; higher is
        a surer decode); NaN from the aruco backend, for which OpenCV gives no margin.
        Records write NaN as null.
    backend : str
        ``"apriltag"`` or ``"aruco"``.
    refined : bool
        Whether posekit's sub-pixel edge refinement moved the corners.
    pose : TagPose or None
        Set when a camera and tag size were given.
    corner_covariance : ndarray, shape (8, 8), or None
        Covariance of the corners ``(x0, y0, ..., x3, y3)`` in pixels^2, propagated from the
        edge fits' residuals (set when ``refined``). ``posekit.locate_camera`` uses it.
    """

    family: str
    id: int
    corners: FloatArray
    center: FloatArray
    hamming: int
    decision_margin: float
    backend: str
    refined: bool = False
    pose: TagPose | None = None
    corner_covariance: FloatArray | None = None

    def __post_init__(self) -> None:
        # Own, contiguous float64 copies: OpenCV refuses strided views of a larger array.
        for name in ("corners", "center", "corner_covariance"):
            if getattr(self, name) is None:
                continue
            value = np.array(getattr(self, name), dtype=np.float64, order="C")
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    def with_corners(
        self, corners: FloatArray, *, refined: bool, covariance: FloatArray | None = None
    ) -> Detection:
        """A copy with new corners (and the centre recomputed from them).

        Parameters
        ----------
        corners : array_like, shape (4, 2)
            posekit's corner order and pixel convention.
        refined : bool
            Whether the corners come from the edge fit.
        covariance : ndarray, shape (8, 8), optional
            Their covariance (``corner_covariance``).

        Returns
        -------
        Detection
            Its ``pose`` is carried over as it was; pose it again (:meth:`with_pose`) after
            changing the corners.
        """
        corners = np.array(corners, dtype=np.float64).reshape(4, 2)
        return replace(
            self,
            corners=corners,
            center=quad_center(corners),
            refined=refined,
            corner_covariance=covariance,
        )

    def with_pose(self, pose: TagPose | None) -> Detection:
        """A copy with ``pose`` (the arrays, read-only, are shared rather than copied).

        Parameters
        ----------
        pose : TagPose or None

        Returns
        -------
        Detection
        """
        out = copy.copy(self)
        object.__setattr__(out, "pose", pose)
        return out

    def __repr__(self) -> str:
        c = self.center
        pose = "" if self.pose is None else f", distance={self.pose.distance:.3f} m"
        return (
            f"Detection({self.family} id={self.id}, center=({c[0]:.2f}, {c[1]:.2f}), "
            f"hamming={self.hamming}, margin={self.decision_margin:.1f}, {self.backend}{pose})"
        )


def quad_center(corners: FloatArray) -> FloatArray:
    """Intersection of the diagonals of a quadrilateral ``(4, 2)``: the image of its centre."""
    c = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    (x0, y0), (x1, y1), (x2, y2), (x3, y3) = c.tolist()
    # Diagonal 0-2: p0 + u (p2 - p0); diagonal 1-3: p1 + v (p3 - p1).
    ax, ay, bx, by = x2 - x0, y2 - y0, x3 - x1, y3 - y1
    det = ax * by - ay * bx
    if abs(det) < 1e-12 * max(1.0, ax * ax + ay * ay, bx * bx + by * by):
        mean: FloatArray = c.mean(axis=0)
        return mean
    u = ((x1 - x0) * by - (y1 - y0) * bx) / det
    return np.array([x0 + u * ax, y0 + u * ay])


class Backend(Protocol):
    """A marker detector. Each backend converts its library's output to posekit's
    conventions itself, once, and returns :class:`Detection` records without a pose."""

    name: str

    def detect(self, gray: GrayImage) -> list[Detection]:
        """Detect markers in an 8-bit gray image; safe to call from several threads."""
        ...
