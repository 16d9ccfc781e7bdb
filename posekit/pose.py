"""Per-tag pose: both IPPE solutions, Levenberg-Marquardt refinement, a,b,d,f,g,h.

The tag frame and the object points are in ``docs/conventions.md``: origin at the tag
centre, x to the printed right, y to the printed top, z out of the face towards the viewer.
``SOLVEPNP_IPPE_SQUARE`` needs the object points in exactly posekit's corner order:
(-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace
from functools import cached_property

import cv2
import numpy as np
import numpy.typing as npt

from posekit.camera import Camera, corners_jacobian
from posekit.detection import Detection
from posekit.errors import InvalidInputError
from posekit.orientation import Orientation, angle_between
from posekit.transform import Transform
from posekit.validation import FloatArray, check_positive

__all__ = [
    "PoseSolution",
    "TagPose",
    "estimate_pose",
    "is_ambiguous",
    "pose_covariance",
    "tag_object_points",
]

#: A larger agreement between the a..h orientation and solvePnP's rotation is a bug.
PNP_AGREEMENT_LIMIT_DEG = 1e-9
#: The ambiguity rule (:func:`is_ambiguous`, docs/conventions.md "Ambiguous poses"): flagged
#: when the other IPPE solution's error is within this ratio of the best's...
AMBIGUITY_LIMIT = 0.2
#: ... or explains the corners nearly as well given their noise: its excess chi-square over the
#: chosen pose's (4 corners, 2 coordinates each, at the corners' own sigma) below this.
CHI2_MARGIN = 25.0
#: Levenberg-Marquardt from the worse IPPE solution that ends within this angle (degrees) of
#: the chosen pose has slid into it; the alternative then stays IPPE's own solution.
DISTINCT_DEG = 5.0
#: Corner standard deviation assumed for corners without a covariance (pixels), at least.
UNREFINED_CORNER_SIGMA_PX = 0.05
#: The ways a written pose was chosen among the two (``TagPose.resolved_by``).
RESOLVED_BY = ("single", "layout", "track")


def tag_object_points(tag_size: float) -> FloatArray:
    """The detection corners in the tag frame, in posekit's (and IPPE_SQUARE's) order."""
    h = tag_size / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True, eq=False)
class PoseSolution:
    """One IPPE solution: ``tag2cam`` and its RMS reprojection error in pixels."""

    tag2cam: Transform
    reprojection_error: float


@dataclass(frozen=True, eq=False)
class TagPose:
    """The pose of one tag in the camera frame.

    Attributes
    ----------
    tag2cam : Transform
        The refined best solution: tag coordinates to camera coordinates.
    tag_size : float
        Side of the detection square, metres.
    solutions : tuple of PoseSolution
        Both ``SOLVEPNP_IPPE_SQUARE`` solutions, best (lowest reprojection error) first,
        before refinement.
    reprojection_error : float
        RMS reprojection error of ``tag2cam`` in pixels, measured in the (distorted) image.
    ambiguity : float
        Best solution's error over the other's, in [0, 1]: near 1, the two flip-related poses
        explain the corners equally well and the rotation may be the wrong one.
    orientation : Orientation
        ``Orientation.from_points(nose, side)``: nose = tag2cam applied to (s/2, 0, 0), side =
        tag2cam applied to (0, s/2, 0), both relative to the tag centre; the tag's a,b,d,f,g,h
        in the camera frame.
    pnp_agreement_deg : float
        Angle between ``orientation`` and ``tag2cam.R`` (chordal formula, exact to 1e-14 deg).
    alternative : PoseSolution or None
        The other IPPE solution, refined by Levenberg-Marquardt as long as it stays distinct
        (more than ``DISTINCT_DEG`` from ``tag2cam``), else as IPPE gave it; None when IPPE
        gave one solution.
    ambiguous : bool
        Whether the alternative explains the corners nearly as well (:func:`is_ambiguous`):
        the rotation may be the flipped one.
    resolved_by : {"single", "layout", "track"}
        How ``tag2cam`` was chosen: the lower reprojection error of this tag alone, the
        camera solved from a layout (:func:`posekit.resolve_with_layout`), or a track.
    """

    tag2cam: Transform
    tag_size: float
    solutions: tuple[PoseSolution, ...]
    reprojection_error: float
    ambiguity: float
    orientation: Orientation
    pnp_agreement_deg: float
    alternative: PoseSolution | None = None
    ambiguous: bool = False
    resolved_by: str = "single"

    @cached_property
    def cam2tag(self) -> Transform:
        return self.tag2cam.inv()

    @property
    def distance(self) -> float:
        """Distance from the camera centre to the tag centre, metres."""
        return float(np.linalg.norm(self.tag2cam.t))

    @property
    def nose(self) -> FloatArray:
        """tag2cam applied to (s/2, 0, 0), relative to the tag centre."""
        result: FloatArray = self.tag2cam.R[:, 0] * (self.tag_size / 2.0)
        return result

    @property
    def side(self) -> FloatArray:
        """tag2cam applied to (0, s/2, 0), relative to the tag centre."""
        result: FloatArray = self.tag2cam.R[:, 1] * (self.tag_size / 2.0)
        return result

    @cached_property
    def camera_orientation(self) -> Orientation:
        """The camera's orientation in the tag frame: nose along the optical axis (+z),
        side to the camera's left (-x). Its angles are the camera's heading, elevation and roll
        relative to the tag."""
        R = self.cam2tag.R
        return Orientation.from_points(R[:, 2], -R[:, 0])

    @property
    def abdfgh(self) -> FloatArray:
        """The tag's a, b, d, f, g, h in the camera frame (``orientation.abdfgh``)."""
        return self.orientation.abdfgh

    def choose(self, alternative: bool, resolved_by: str) -> TagPose:
        """This pose with the choice between the two solutions made by other evidence.

        Parameters
        ----------
        alternative : bool
            Take the alternative as ``tag2cam`` (the current one becomes the alternative).
        resolved_by : {"single", "layout", "track"}

        Returns
        -------
        TagPose
            With ``orientation``, ``reprojection_error`` and ``pnp_agreement_deg`` of the
            chosen solution; ``ambiguous`` and ``ambiguity`` as the corners alone give them.
        """
        if resolved_by not in RESOLVED_BY:
            raise InvalidInputError(
                f"Expected resolved_by in {', '.join(RESOLVED_BY)}, got {resolved_by!r}."
            )
        if not alternative:
            return replace(self, resolved_by=resolved_by)
        if self.alternative is None:
            raise InvalidInputError(
                "Expected a pose with an alternative solution, got one without."
            )
        orientation, agreement = _orientation_of(self.alternative.tag2cam, self.tag_size)
        return replace(
            self,
            tag2cam=self.alternative.tag2cam,
            reprojection_error=self.alternative.reprojection_error,
            orientation=orientation,
            pnp_agreement_deg=agreement,
            alternative=PoseSolution(self.tag2cam, self.reprojection_error),
            resolved_by=resolved_by,
        )

    def __repr__(self) -> str:
        theta, phi, psi = self.orientation.as_angles(degrees=True)
        return (
            f"TagPose(distance={self.distance:.4f} m, theta={theta:.3f}, phi={phi:.3f}, "
            f"psi={psi:.3f} deg, reprojection_error={self.reprojection_error:.4f} px, "
            f"ambiguity={self.ambiguity:.3f})"
        )


def _rms_error(
    camera: Camera, rvec: npt.ArrayLike, tvec: npt.ArrayLike, obj: FloatArray, pixels: FloatArray
) -> float:
    """RMS distance (pixels) from the projections of ``obj`` placed by ``rvec, tvec`` to
    ``pixels`` (N, 2), in the distorted image."""
    d = camera.project_posed(obj, rvec, tvec) - pixels
    return math.sqrt(float(np.vdot(d, d)) / len(d))


def _refine_lm_rvec(
    points: FloatArray,
    ideal: FloatArray,
    K: FloatArray,
    rvec: npt.ArrayLike,
    tvec: npt.ArrayLike,
    iterations: int = 50,
) -> tuple[FloatArray, FloatArray]:
    """:func:`refine_lm` on OpenCV's ``rvec, tvec``; returns them refined, (3, 1) each."""
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, iterations, 1e-12)
    rvec_out, tvec_out = cv2.solvePnPRefineLM(
        np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 1, 3),
        np.ascontiguousarray(ideal, dtype=np.float64).reshape(-1, 1, 2),
        K,
        None,
        np.array(rvec, dtype=np.float64).reshape(3, 1),
        np.array(tvec, dtype=np.float64).reshape(3, 1),
        criteria=criteria,
    )
    return np.asarray(rvec_out, dtype=np.float64), np.asarray(tvec_out, dtype=np.float64)


def refine_lm(
    points: FloatArray, ideal: FloatArray, camera: Camera, start: Transform, iterations: int = 50
) -> Transform:
    """Levenberg-Marquardt on the reprojection error of ``points`` (N, 3) in the source frame
    against undistorted pixels ``ideal`` (N, 2), from ``start`` (source to camera)."""
    rvec, tvec = _refine_lm_rvec(points, ideal, camera.K, start.rvec, start.t, iterations)
    return Transform.from_rvec_tvec(rvec, tvec)


def is_ambiguous(
    ambiguity: float, error_px: float, other_error_px: float, corner_sigma_px: float
) -> bool:
    """The one rule for flagging a pose whose rotation may be the flipped one.

    Ambiguous when the other IPPE solution's error is within ``AMBIGUITY_LIMIT`` (0.2) of the
    best's (``ambiguity`` above it: PhotonVision's rule for discarding a sighting), or when the
    other solution's excess chi-square ``4 (e_other^2 - e^2) / sigma^2`` (4 corners, RMS errors
    in pixels, ``sigma`` the corners' standard deviation) is below ``CHI2_MARGIN`` (25): the
    corners cannot tell the two apart at 5 sigma. Measured on 60 scenes of each of 13 presets
    (docs/conventions.md): every flipped pose flagged, 3 % of the standard preset's.

    Parameters
    ----------
    ambiguity : float
        The best IPPE error over the other's.
    error_px, other_error_px : float
        RMS reprojection errors of the chosen pose and of the other IPPE solution, pixels.
    corner_sigma_px : float
        Standard deviation of one corner coordinate, pixels.

    Returns
    -------
    bool
    """
    if not math.isfinite(other_error_px):
        return False
    excess = 4.0 * (other_error_px**2 - error_px**2) / max(corner_sigma_px, 1e-6) ** 2
    return bool(ambiguity > AMBIGUITY_LIMIT or excess < CHI2_MARGIN)


def _orientation_of(tag2cam: Transform, size: float) -> tuple[Orientation, float]:
    """The a..h orientation of a tag2cam (nose and side of the tag) and its angle to R."""
    orientation = Orientation.from_points(
        tag2cam.R[:, 0] * (size / 2.0), tag2cam.R[:, 1] * (size / 2.0)
    )
    agreement = float(np.rad2deg(angle_between(orientation.as_matrix(), tag2cam.R)))
    return orientation, agreement


def _corner_sigma(detection: Detection) -> float:
    """One corner coordinate's standard deviation: from the edge fit's covariance, else
    ``UNREFINED_CORNER_SIGMA_PX``."""
    if detection.corner_covariance is None:
        return UNREFINED_CORNER_SIGMA_PX
    return math.sqrt(max(float(np.trace(detection.corner_covariance)) / 8.0, 0.0))


def estimate_pose(detection: Detection, camera: Camera, tag_size: float) -> TagPose:
    """Estimate a tag's pose from its corners.

    The corners are undistorted with the camera's own model (fisheye included), both
    ``SOLVEPNP_IPPE_SQUARE`` solutions are computed, and the better one is refined by
    Levenberg-Marquardt on the reprojection error.

    Parameters
    ----------
    detection : Detection
    camera : Camera
    tag_size : float
        Side of the detection square in metres (``docs/conventions.md``, "Tag size").

    Returns
    -------
    TagPose
        Both IPPE solutions (best first), the refined pose, ``ambiguity`` and the a..h
        orientation checked against solvePnP's rotation.

    Raises
    ------
    InvalidInputError
        If ``tag_size`` is not a finite number > 0.
    """
    size = check_positive(tag_size, "tag_size")
    obj = tag_object_points(size)
    pixels = np.asarray(detection.corners, dtype=np.float64)
    ideal = camera.undistort_points(pixels).reshape(4, 1, 2)
    n, rvecs, tvecs, ippe_errors = cv2.solvePnPGeneric(
        obj, ideal, camera.K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
    )
    if camera.has_distortion:
        errors = [_rms_error(camera, rvecs[i], tvecs[i], obj, pixels) for i in range(n)]
    else:  # ideal pixels are the image's: OpenCV's RMS per coordinate, times sqrt(2) per point
        errors = (np.ravel(ippe_errors)[:n] * math.sqrt(2.0)).tolist()
    ranked = sorted((e, i) for i, e in enumerate(errors))
    solutions = [PoseSolution(Transform.from_rvec_tvec(rvecs[i], tvecs[i]), e) for e, i in ranked]
    best = ranked[0][1]
    rvec, tvec = _refine_lm_rvec(obj, ideal, camera.K, rvecs[best], tvecs[best])
    error = _rms_error(camera, rvec, tvec, obj, pixels)
    if error > ranked[0][0]:  # LM never makes it worse; keep IPPE's if so
        refined, error = solutions[0].tag2cam, ranked[0][0]
    else:
        refined = Transform.from_rvec_tvec(rvec, tvec)
    if len(solutions) > 1 and solutions[1].reprojection_error > 0:
        ambiguity = solutions[0].reprojection_error / solutions[1].reprojection_error
    else:
        ambiguity = 0.0 if len(solutions) == 1 else 1.0
    alternative = None
    if len(solutions) > 1:
        other = ranked[1][1]
        rvec2, tvec2 = _refine_lm_rvec(obj, ideal, camera.K, rvecs[other], tvecs[other])
        other_refined = Transform.from_rvec_tvec(rvec2, tvec2)
        other_error = _rms_error(camera, rvec2, tvec2, obj, pixels)
        slid = np.degrees(angle_between(other_refined.R, refined.R)) < DISTINCT_DEG
        if slid or not other_error <= ranked[1][0]:
            alternative = solutions[1]
        else:
            alternative = PoseSolution(other_refined, other_error)
    ambiguous = len(solutions) > 1 and is_ambiguous(
        ambiguity, error, solutions[1].reprojection_error, _corner_sigma(detection)
    )
    orientation, agreement = _orientation_of(refined, size)
    if not agreement <= PNP_AGREEMENT_LIMIT_DEG:
        warnings.warn(
            f"a,b,d,f,g,h orientation of {detection.family} id {detection.id} disagrees with "
            f"solvePnP's rotation by {agreement:.3g} deg (limit {PNP_AGREEMENT_LIMIT_DEG:g}): "
            "this is a posekit bug, please report it",
            RuntimeWarning,
            stacklevel=2,
        )
    return TagPose(
        tag2cam=refined,
        tag_size=size,
        solutions=tuple(solutions),
        reprojection_error=error,
        ambiguity=float(ambiguity),
        orientation=orientation,
        pnp_agreement_deg=agreement,
        alternative=alternative,
        ambiguous=bool(ambiguous),
    )


def _scatter_sigma(pose: TagPose) -> float:
    """One corner coordinate's sigma from the corners' own scatter about the pose: the better
    IPPE solution's error, whichever pose was chosen, per coordinate over the 2 degrees of
    freedom the pose leaves of the 8 (the RMS distance over 4 corners is sqrt(RSS / 4), so
    sigma^2 = RSS / 2)."""
    errors = [s.reprojection_error for s in pose.solutions] or [pose.reprojection_error]
    return math.sqrt(2.0) * min(errors)


def _isotropic_corner_covariance(sigma: float) -> FloatArray:
    """Corners without a covariance of their own: isotropic, each coordinate's standard
    deviation ``sigma`` px (at least ``UNREFINED_CORNER_SIGMA_PX``)."""
    floored = max(float(sigma), UNREFINED_CORNER_SIGMA_PX)
    return np.eye(8) * floored**2


def corner_covariance_ideal(detection: Detection, camera: Camera) -> FloatArray:
    """The (8, 8) covariance of a detection's corners in undistorted (ideal) pixels.

    From ``Detection.corner_covariance`` (the edge fits), carried through the undistortion's
    local Jacobian; without one, isotropic with sigma from the better IPPE solution's
    reprojection error (sqrt(2) times the RMS distance: the pose takes 6 of the 8 degrees of
    freedom; at least ``UNREFINED_CORNER_SIGMA_PX``), and with lens distortion isotropic in
    the image (that error over the lens's mean stretch at the corners) and carried through the
    Jacobian too: on fisheye room views the chi-square per degree of freedom of such corners
    against the truth fell from 2.9 to 1.6 (median), the fisheye map's error from 5.4 to 3.9 mm.
    """
    sigma = 0.0
    if detection.corner_covariance is None and detection.pose is not None:
        sigma = _scatter_sigma(detection.pose)
    if not camera.has_distortion:
        if detection.corner_covariance is None:
            return _isotropic_corner_covariance(sigma)
        return np.asarray(detection.corner_covariance, dtype=np.float64)
    J = corners_jacobian(camera.undistort_points, detection.corners)
    if detection.corner_covariance is None:
        # Isotropic in the image, where the detector measured them; the error (in ideal
        # pixels) brought back by the lens's mean stretch at the corners.
        stretch = float(abs(np.linalg.det(J)) ** (1.0 / 8.0))
        image_cov = _isotropic_corner_covariance(sigma / max(stretch, 1e-12))
    else:
        image_cov = np.asarray(detection.corner_covariance, dtype=np.float64)
    result: FloatArray = J @ image_cov @ J.T
    return result


def pose_covariance(
    detection: Detection | TagPose, camera: Camera, corner_covariance: FloatArray | None = None
) -> FloatArray:
    """Covariance (6, 6) of ``(rvec, t)`` of a tag's ``tag2cam`` from its corners'.

    The pose is least squares on the undistorted corners, so this is the sandwich
    ``A (J' S J) A``, ``A = (J'J)^-1``, J the corners' Jacobian in (rvec, t), S the corners'
    covariance in undistorted pixels: ``corner_covariance`` if given, else that of the
    detection (:func:`corner_covariance_ideal`); a bare TagPose without one takes isotropic
    corners with the sigma an unrefined detection's get (sqrt(2) x the better solution's RMS
    reprojection distance, at least ``UNREFINED_CORNER_SIGMA_PX``). Its lower-right 3x3 is the
    covariance of the tag centre in the camera frame (m^2), long along the line of sight.

    Raises
    ------
    InvalidInputError
        If the detection has no pose.
    """
    if isinstance(detection, TagPose):
        pose = detection
        if corner_covariance is None:
            corner_covariance = _isotropic_corner_covariance(_scatter_sigma(detection))
    else:
        if detection.pose is None:
            raise InvalidInputError(
                f"Expected a detection with a pose, got {detection.family} id {detection.id} "
                "without one (give the detector a camera and a tag size)."
            )
        pose = detection.pose
        if corner_covariance is None:
            corner_covariance = corner_covariance_ideal(detection, camera)
    obj = tag_object_points(pose.tag_size)
    _, jac = cv2.projectPoints(obj, pose.tag2cam.rvec, pose.tag2cam.t, camera.K, None)
    J = np.asarray(jac[:, :6], dtype=np.float64)
    A = np.linalg.pinv(J.T @ J)
    result: FloatArray = A @ (J.T @ corner_covariance @ J) @ A
    return result
