"""Camera intrinsics, lens distortion and the calibration file formats people have.

Pixel coordinates follow OpenCV: pixel centres on integer coordinates, x right, y down; the
camera frame is x right, y down, z forward (``docs/conventions.md``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import numpy.typing as npt

from posekit.errors import CameraFileError, InvalidInputError, OutputError
from posekit.validation import FloatArray, as_float_array, check_trailing_shape

__all__ = ["Camera", "DistortionModel", "check_hfov", "corners_jacobian", "point_jacobian"]

DistortionModel = Literal["pinhole", "fisheye"]

_PINHOLE_SIZES = (0, 4, 5, 8, 12, 14)


@dataclass(frozen=True, eq=False)
class Camera:
    """A calibrated camera: intrinsics ``K``, lens distortion and image size.

    Parameters
    ----------
    K : array_like, shape (3, 3)
        ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in OpenCV's pixel convention.
    dist : array_like, shape (n,)
        ``model="pinhole"``: OpenCV's 0, 4, 5, 8, 12 or 14 coefficients
        ``(k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3, s4[, tx, ty]]]])``.
        ``model="fisheye"``: OpenCV's 4 fisheye coefficients ``(k1, k2, k3, k4)``.
    width, height : int or None
        The calibrated image size. ``None`` accepts any image.
    model : {"pinhole", "fisheye"}

    Examples
    --------
    >>> cam = Camera.from_fov(1280, 720, hfov_deg=90.0)
    >>> round(cam.fx, 3)
    640.0
    """

    K: FloatArray
    dist: FloatArray = field(default_factory=lambda: np.zeros(0))
    width: int | None = None
    height: int | None = None
    model: DistortionModel = "pinhole"
    #: Whether any distortion coefficient is non-zero; set once, as K and dist are read-only.
    _distorted: bool = field(init=False, repr=False)

    def __init__(
        self,
        K: npt.ArrayLike,
        dist: npt.ArrayLike = (),
        width: int | None = None,
        height: int | None = None,
        model: DistortionModel = "pinhole",
    ) -> None:
        for name, value in (
            ("K", K),
            ("dist", dist),
            ("width", width),
            ("height", height),
            ("model", model),
        ):
            object.__setattr__(self, name, value)
        self.__post_init__()

    def __post_init__(self) -> None:
        K = check_trailing_shape(as_float_array(self.K, "K"), "K", (3, 3))
        if K.shape != (3, 3):
            raise InvalidInputError(f"Expected K to have shape (3, 3), got {K.shape}.")
        if not np.isfinite(K).all():
            raise InvalidInputError("Expected K to be finite, got NaN or inf.")
        if not (K[0, 0] > 0 and K[1, 1] > 0) or abs(np.linalg.det(K)) < 1e-12:
            raise InvalidInputError(
                f"Expected K to be invertible with fx, fy > 0, got fx={K[0, 0]:g}, "
                f"fy={K[1, 1]:g}, det={np.linalg.det(K):g}."
            )
        if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0.0:
            raise InvalidInputError(
                f"Expected K's last row to be [0, 0, 1] and K[1, 0] = 0, got {K.tolist()}."
            )
        dist = as_float_array(self.dist, "dist").reshape(-1)
        if not np.isfinite(dist).all():
            raise InvalidInputError("Expected dist to be finite, got NaN or inf.")
        if self.model not in ("pinhole", "fisheye"):
            raise InvalidInputError(
                f"Expected model to be 'pinhole' or 'fisheye', got {self.model!r}."
            )
        if self.model == "pinhole" and dist.size not in _PINHOLE_SIZES:
            raise InvalidInputError(
                f"Expected 0, 4, 5, 8, 12 or 14 pinhole distortion coefficients, got {dist.size}."
            )
        if self.model == "fisheye":
            if dist.size == 0:
                dist = np.zeros(4)
            if dist.size != 4:
                raise InvalidInputError(
                    f"Expected 4 fisheye distortion coefficients, got {dist.size}."
                )
        for name in ("width", "height"):
            value = getattr(self, name)
            if value is not None and (int(value) != value or value <= 0):
                raise InvalidInputError(f"Expected {name} to be a positive integer, got {value}.")
        object.__setattr__(self, "K", K.copy())
        object.__setattr__(self, "dist", dist.copy())
        object.__setattr__(self, "width", None if self.width is None else int(self.width))
        object.__setattr__(self, "height", None if self.height is None else int(self.height))
        self.K.setflags(write=False)
        self.dist.setflags(write=False)
        # A fisheye lens with zero coefficients is still equidistant (r = f theta), not a
        # pinhole (r = f tan theta): it is always undistorted.
        distorted = self.model == "fisheye" or bool(np.any(self.dist != 0.0))
        object.__setattr__(self, "_distorted", distorted)

    # Constructors ---------------------------------------------------------------------------

    @classmethod
    def from_intrinsics(
        cls,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        *,
        dist: npt.ArrayLike = (),
        width: int | None = None,
        height: int | None = None,
        model: DistortionModel = "pinhole",
    ) -> Camera:
        """Camera from focal lengths and principal point in pixels.

        Parameters
        ----------
        fx, fy : float
            Focal lengths in pixels.
        cx, cy : float
            Principal point in OpenCV's pixel convention (pixel centres on integers).
        dist : array_like, optional
            Distortion coefficients, as for ``Camera``.
        width, height : int, optional
            The calibrated image size.
        model : {"pinhole", "fisheye"}

        Returns
        -------
        Camera
        """
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)
        return cls(K, np.asarray(dist, dtype=np.float64), width, height, model)

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> Camera:
        """An approximate camera from the image size and the horizontal field of view.

        Square pixels, principal point at the image centre, no distortion. Poses from it are
        only as good as that guess; calibrate for real work.

        Parameters
        ----------
        width, height : int
            Image size in pixels.
        hfov_deg : float
            Horizontal field of view in degrees, in (0, 180).

        Returns
        -------
        Camera
            Calibrated for ``width`` x ``height``.
        """
        hfov_deg = check_hfov(hfov_deg)
        fx = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls.from_intrinsics(
            fx, fx, (width - 1) / 2.0, (height - 1) / 2.0, width=width, height=height
        )

    @classmethod
    def from_file(cls, path: str | Path) -> Camera:
        """Read a calibration file as the tool that wrote it writes it (``docs/cameras.md``).

        OpenCV ``FileStorage`` YAML/XML/JSON (the calibration sample's ``out_camera_data`` in
        every version, the tutorials' ``calibration_matrix.yaml``), ROS ``camera_info`` (files,
        ``rostopic echo`` and ``ros2 topic echo`` dumps), Kalibr camchains, PhotonVision
        calibration JSON, ViSP XML and JSON, and posekit's JSON (:meth:`as_dict`).
        ``path#NAME`` picks one camera of a file that holds several (``chain.yaml#cam1``).
        A distortion posekit does not read is refused, never dropped.

        Parameters
        ----------
        path : str or Path
            The file, optionally with ``#NAME`` for one camera of several.

        Returns
        -------
        Camera

        Raises
        ------
        CameraFileError
            Naming the file, the key and what was expected.
        """
        from posekit.camera_files import read_camera

        K, dist, width, height, model = read_camera(path)
        try:
            return cls(np.asarray(K, dtype=np.float64), np.asarray(dist), width, height, model)  # type: ignore[arg-type]
        except InvalidInputError as exc:
            raise CameraFileError(f"{str(path).split('#')[0]}: {exc}") from exc

    # Properties -----------------------------------------------------------------------------

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def size(self) -> tuple[int, int] | None:
        """``(width, height)`` or ``None`` when not calibrated for a size."""
        if self.width is None or self.height is None:
            return None
        return (self.width, self.height)

    @property
    def has_distortion(self) -> bool:
        """Whether pixels must be undistorted to be pinhole pixels: a pinhole model with a
        coefficient that is not zero, or any fisheye model (its zero-coefficient case is
        the equidistant projection, not the pinhole one)."""
        return self._distorted

    def key(self) -> tuple[bytes, bytes, int | None, int | None, str]:
        """A hashable value that two cameras share exactly when they are the same camera.

        Returns
        -------
        tuple
            ``K`` and the coefficients as bytes, the size and the model.
        """
        return (self.K.tobytes(), self.dist.tobytes(), self.width, self.height, self.model)

    # Operations -----------------------------------------------------------------------------

    def scaled(self, width: int, height: int) -> Camera:
        """The same camera for images resized to ``width`` x ``height``.

        Pixel centres stay on integer coordinates: ``c' = (c + 0.5) s - 0.5``.

        Parameters
        ----------
        width, height : int
            The resized images' size.

        Returns
        -------
        Camera
            With ``K`` scaled; the distortion coefficients are unchanged.

        Raises
        ------
        InvalidInputError
            If the camera has no calibrated size.
        """
        if self.size is None:
            raise InvalidInputError(
                "Expected a camera with a calibrated image size to scale, got none."
            )
        sx = width / self.size[0]
        sy = height / self.size[1]
        K = self.K.copy()
        K[0, :2] *= sx
        K[1, 1] *= sy
        K[0, 2] = (self.cx + 0.5) * sx - 0.5
        K[1, 2] = (self.cy + 0.5) * sy - 0.5
        return Camera(K, self.dist, width, height, self.model)

    def check_image_size(self, width: int, height: int, name: str = "image") -> None:
        """Raise unless an image of this size matches the calibrated size.

        Parameters
        ----------
        width, height : int
            The image's size.
        name : str
            What to call the image in the error message.

        Raises
        ------
        InvalidInputError
            If the camera has a calibrated size and the image is not of it.
        """
        if self.size is not None and (width, height) != self.size:
            raise InvalidInputError(
                f"Expected {name} to be {self.size[0]}x{self.size[1]} as calibrated, got "
                f"{width}x{height}; use camera.scaled({width}, {height}) if it was resized."
            )

    def undistort_points(self, pixels: npt.ArrayLike) -> FloatArray:
        """Distorted pixel coordinates ``(..., 2)`` to ideal (undistorted) pixel coordinates.

        The ideal image is the pinhole projection with the same ``K``.

        Parameters
        ----------
        pixels : array_like, shape (..., 2)

        Returns
        -------
        ndarray, shape (..., 2)
        """
        pts = check_trailing_shape(as_float_array(pixels, "pixels"), "pixels", (2,))
        flat = pts.reshape(-1, 1, 2)
        if not self.has_distortion:
            return np.array(pts, dtype=np.float64)
        # Iterate to convergence: OpenCV's default is a fixed 5 iterations (its docs' note).
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        if self.model == "fisheye":
            out = cv2.fisheye.undistortPoints(flat, self.K, self.dist, P=self.K, criteria=criteria)
        else:
            out = cv2.undistortPoints(flat, self.K, self.dist, P=self.K, criteria=criteria)
        result: FloatArray = np.asarray(out, dtype=np.float64).reshape(pts.shape)
        return result

    def project(self, points_cam: npt.ArrayLike) -> FloatArray:
        """Camera-frame points ``(..., 3)`` to distorted pixel coordinates ``(..., 2)``.

        Parameters
        ----------
        points_cam : array_like, shape (..., 3)
            Points in the camera frame (x right, y down, z forward), metres.

        Returns
        -------
        ndarray, shape (..., 2)
        """
        pts = check_trailing_shape(as_float_array(points_cam, "points"), "points", (3,))
        zero = np.zeros(3)
        return self.project_posed(pts.reshape(-1, 3), zero, zero).reshape(pts.shape[:-1] + (2,))

    def project_posed(
        self, points: npt.ArrayLike, rvec: npt.ArrayLike, tvec: npt.ArrayLike
    ) -> FloatArray:
        """Points ``(N, 3)`` of a frame placed by OpenCV's ``rvec, tvec`` (the frame to the
        camera, as ``solvePnP`` returns it) to distorted pixels ``(N, 2)``, in one OpenCV call.

        For the inner loops of pose estimation: the arrays are not validated.

        Parameters
        ----------
        points : array_like, shape (N, 3)
        rvec, tvec : array_like, shape (3,)
            The frame to the camera (OpenCV's rotation vector and translation).

        Returns
        -------
        ndarray, shape (N, 2)
        """
        flat = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 1, 3)
        r = np.asarray(rvec, dtype=np.float64)
        t = np.asarray(tvec, dtype=np.float64)
        if self.model == "fisheye":
            out, _ = cv2.fisheye.projectPoints(flat, r, t, self.K, self.dist)
        else:
            out, _ = cv2.projectPoints(flat, r, t, self.K, self.dist)
        result: FloatArray = np.asarray(out, dtype=np.float64).reshape(-1, 2)
        return result

    def distort_points(self, ideal: npt.ArrayLike) -> FloatArray:
        """Ideal (undistorted) pixel coordinates ``(..., 2)`` to distorted ones: the inverse
        of :meth:`undistort_points`.

        Parameters
        ----------
        ideal : array_like, shape (..., 2)

        Returns
        -------
        ndarray, shape (..., 2)
        """
        pts = check_trailing_shape(as_float_array(ideal, "ideal"), "ideal", (2,))
        if not self.has_distortion:
            return np.array(pts, dtype=np.float64)
        rays = np.concatenate([pts, np.ones(pts.shape[:-1] + (1,))], -1) @ np.linalg.inv(self.K).T
        return self.project(rays)

    def to_file(self, path: str | Path) -> None:
        """Write an OpenCV ``FileStorage`` file (YAML, XML or JSON by the suffix).

        Parameters
        ----------
        path : str or Path
            ``.yaml``/``.yml``, ``.xml`` or ``.json``; :meth:`from_file` reads it back.

        Raises
        ------
        OutputError
            The file cannot be created (no such folder, no permission, an unknown suffix).
        """
        try:
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        except cv2.error as exc:
            raise OutputError(f"{path}: cannot write a camera file: {exc.err}.") from exc
        if not fs.isOpened():
            raise OutputError(f"{path}: cannot write a camera file (does its folder exist?).")
        try:
            if self.width is not None and self.height is not None:
                fs.write("image_width", self.width)
                fs.write("image_height", self.height)
            fs.write("camera_matrix", self.K)
            fs.write("distortion_coefficients", self.dist.reshape(1, -1))
            fs.write("distortion_model", "fisheye" if self.model == "fisheye" else "plumb_bob")
        finally:
            fs.release()

    def as_dict(self) -> dict[str, Any]:
        """Plain-JSON form (readable back with :meth:`from_file`).

        Returns
        -------
        dict
            ``fx``, ``fy``, ``cx``, ``cy``, ``skew``, ``dist``, ``width``, ``height`` and
            ``model``, as JSON-ready values.
        """
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "skew": float(self.K[0, 1]),
            "dist": self.dist.tolist(),
            "width": self.width,
            "height": self.height,
            "model": self.model,
        }

    def __repr__(self) -> str:
        size = "any size" if self.size is None else f"{self.size[0]}x{self.size[1]}"
        return (
            f"Camera(fx={self.fx:.3f}, fy={self.fy:.3f}, cx={self.cx:.3f}, cy={self.cy:.3f}, "
            f"{self.model}, {self.dist.size} coefficients, {size})"
        )


def check_hfov(hfov_deg: Any) -> float:
    """A horizontal field of view in degrees, in (0, 180), or InvalidInputError."""
    try:
        value = float(hfov_deg)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"Expected hfov_deg to be a number, got {hfov_deg!r}.") from exc
    if not 0.0 < value < 180.0:
        raise InvalidInputError(f"Expected hfov_deg in (0, 180), got {hfov_deg}.")
    return value


def point_jacobian(f: Callable[[FloatArray], FloatArray], points: npt.ArrayLike) -> FloatArray:
    """The 2x2 Jacobian ``d f / d point`` of a pixel map ``(..., 2) -> (..., 2)`` (such as
    :meth:`Camera.undistort_points`) at each point, ``(..., 2, 2)``, by central differences
    over 1e-3 px: lens maps are smooth on that scale."""
    pts = check_trailing_shape(as_float_array(points, "points"), "points", (2,))
    step = 1e-3
    columns = []
    for axis in range(2):
        offset = np.zeros(2)
        offset[axis] = step
        columns.append((f(pts + offset) - f(pts - offset)) / (2 * step))
    result: FloatArray = np.stack(columns, -1)
    return result


def corners_jacobian(f: Callable[[FloatArray], FloatArray], corners: npt.ArrayLike) -> FloatArray:
    """The Jacobian ``(..., 8, 8)`` of a pixel map applied to each of four corners
    ``(..., 4, 2)``, in the order ``(x0, y0, ..., x3, y3)``: block diagonal, one
    :func:`point_jacobian` block per corner. ``J @ cov @ J.T`` carries a corner covariance."""
    D = point_jacobian(f, corners)
    out = np.zeros(D.shape[:-3] + (8, 8))
    for k in range(4):
        out[..., 2 * k : 2 * k + 2, 2 * k : 2 * k + 2] = D[..., k, :, :]
    return out
