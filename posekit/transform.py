"""Rigid transforms named for their frames: ``tag2cam`` maps tag coordinates to camera ones."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from posekit.errors import InvalidInputError
from posekit.validation import (
    FloatArray,
    as_float_array,
    check_finite,
    check_rotation,
    check_trailing_shape,
)

__all__ = ["Transform"]


@dataclass(frozen=True, eq=False)
class Transform:
    """``p_B = R @ p_A + t`` for a transform named ``A2B`` (``docs/conventions.md``).

    Attributes
    ----------
    R : ndarray, shape (3, 3)
        A rotation: orthonormal and of determinant 1 within ``MATRIX_TOLERANCE`` (1e-6), or
        :class:`~posekit.InvalidInputError` is raised.
    t : ndarray, shape (3,)
    """

    R: FloatArray
    t: FloatArray

    def __init__(self, R: npt.ArrayLike, t: npt.ArrayLike) -> None:
        R = check_rotation(np.array(as_float_array(R, "R")), "R")
        t = check_trailing_shape(np.array(as_float_array(t, "t")), "t", (3,))
        if R.ndim != 2 or t.ndim != 1:
            raise InvalidInputError(
                f"Expected one rotation (3, 3) and one translation (3,), got {R.shape} and "
                f"{t.shape}."
            )
        check_finite(t, "t", 1)
        R.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    @classmethod
    def _of(cls, R: FloatArray, t: FloatArray) -> Transform:
        """From arrays known to be a rotation and a translation (products and inverses of
        checked transforms): no second check, no copy."""
        R.setflags(write=False)
        t.setflags(write=False)
        out = object.__new__(cls)
        object.__setattr__(out, "R", R)
        object.__setattr__(out, "t", t)
        return out

    @classmethod
    def from_rvec_tvec(cls, rvec: npt.ArrayLike, tvec: npt.ArrayLike) -> Transform:
        """From OpenCV's rotation vector and translation (``solvePnP``'s output).

        Parameters
        ----------
        rvec : array_like, shape (3,)
            Rotation vector (axis times angle, radians).
        tvec : array_like, shape (3,)

        Returns
        -------
        Transform
        """
        r = check_trailing_shape(as_float_array(rvec, "rvec").reshape(-1), "rvec", (3,))
        t = check_trailing_shape(np.array(as_float_array(tvec, "tvec")).reshape(-1), "tvec", (3,))
        check_finite(r, "rvec", 1)
        check_finite(t, "tvec", 1)
        matrix, _ = cv2.Rodrigues(r.reshape(3, 1))
        return cls._of(np.asarray(matrix, dtype=np.float64), t)

    @classmethod
    def from_matrix(cls, matrix: npt.ArrayLike) -> Transform:
        """From a 4x4 homogeneous matrix.

        Parameters
        ----------
        matrix : array_like, shape (4, 4)

        Returns
        -------
        Transform

        Raises
        ------
        InvalidInputError
            If the matrix is not 4x4 or its rotation block is not a rotation.
        """
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4):
            raise InvalidInputError(f"Expected matrix to have shape (4, 4), got {m.shape}.")
        return cls(m[:3, :3], m[:3, 3])

    @classmethod
    def identity(cls) -> Transform:
        """The transform that maps every point to itself.

        Returns
        -------
        Transform
        """
        return cls(np.eye(3), np.zeros(3))

    def inv(self) -> Transform:
        """The inverse: ``tag2cam.inv()`` is ``cam2tag``.

        Returns
        -------
        Transform
        """
        return Transform._of(self.R.T.copy(), -self.R.T @ self.t)

    def __mul__(self, other: Transform) -> Transform:
        """Composition: ``b2c * a2b`` is ``a2c`` (the right operand applies first)."""
        if not isinstance(other, Transform):
            return NotImplemented
        return Transform._of(self.R @ other.R, self.R @ other.t + self.t)

    def apply(self, points: npt.ArrayLike) -> FloatArray:
        """Map points ``(..., 3)`` from the source frame to the target frame.

        Parameters
        ----------
        points : array_like, shape (..., 3)

        Returns
        -------
        ndarray, shape (..., 3)
        """
        pts = check_trailing_shape(as_float_array(points, "points"), "points", (3,))
        result: FloatArray = pts @ self.R.T + self.t
        return result

    def as_matrix(self) -> FloatArray:
        """4x4 homogeneous matrix.

        Returns
        -------
        ndarray, shape (4, 4)
        """
        m = np.eye(4)
        m[:3, :3] = self.R
        m[:3, 3] = self.t
        return m

    @property
    def rvec(self) -> FloatArray:
        """OpenCV rotation vector (axis times angle, radians)."""
        rvec, _ = cv2.Rodrigues(np.ascontiguousarray(self.R))
        result: FloatArray = np.asarray(rvec, dtype=np.float64).reshape(3)
        return result

    @property
    def quat(self) -> FloatArray:
        """Quaternion ``(x, y, z, w)``, ``w >= 0`` (Shepperd's method: the largest component
        first, so that no division is by a small number)."""
        (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = self.R.tolist()
        trace = m00 + m11 + m22
        best = max(trace, m00, m11, m22)
        if best == trace:
            w = 0.5 * math.sqrt(1.0 + trace)
            q = [(m21 - m12) / (4 * w), (m02 - m20) / (4 * w), (m10 - m01) / (4 * w), w]
        elif best == m00:
            x = 0.5 * math.sqrt(1.0 + m00 - m11 - m22)
            q = [x, (m01 + m10) / (4 * x), (m02 + m20) / (4 * x), (m21 - m12) / (4 * x)]
        elif best == m11:
            y = 0.5 * math.sqrt(1.0 - m00 + m11 - m22)
            q = [(m01 + m10) / (4 * y), y, (m12 + m21) / (4 * y), (m02 - m20) / (4 * y)]
        else:
            z = 0.5 * math.sqrt(1.0 - m00 - m11 + m22)
            q = [(m02 + m20) / (4 * z), (m12 + m21) / (4 * z), z, (m10 - m01) / (4 * z)]
        norm = math.sqrt(sum(v * v for v in q))
        if q[3] < 0:
            norm = -norm
        return np.array([v / norm for v in q])

    def __repr__(self) -> str:
        return f"Transform(rvec={self.rvec.round(6).tolist()}, t={self.t.round(6).tolist()})"
