"""The camera's pose from every visible tag of a layout, and a body's orientation from tags.

``locate_camera`` solves for ``cam2world`` from all layout tags' corners jointly:
hypotheses from each tag's two IPPE poses, the one most tags agree with (a RANSAC over tags,
exhaustive since there are few), then Levenberg-Marquardt on the agreeing tags' corners (and a
re-check against the refined residuals' own spread). Its covariance comes from the Jacobian and
the corners' covariance from their edge fits.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from posekit.camera import Camera
from posekit.detection import Detection
from posekit.errors import InvalidInputError
from posekit.layout import Body, Layout, TagKey
from posekit.orientation import Orientation, angle_between
from posekit.pose import (
    TagPose,
    corner_covariance_ideal,
    estimate_pose,
    pose_covariance,
    refine_lm,
)
from posekit.transform import Transform
from posekit.validation import FloatArray

__all__ = [
    "CameraLocation",
    "body_orientation",
    "locate_camera",
    "locate_from_pose",
    "resolve_with_layout",
]

#: A tag agrees with a pose when its corners reproject within this RMS (pixels).
INLIER_RMS_PX = 2.0
#: A tag's solution is consistent with the solved camera when its rotation is within this
#: angle (degrees) of the one the layout predicts (:func:`resolve_with_layout`).
LAYOUT_AGREEMENT_DEG = 10.0
#: After the joint refinement, a tag must also lie within this many times the median tag
#: residual, or within REFINED_FLOOR_PX (pixels), whichever is larger.
REFINED_FACTOR = 6.0
REFINED_FLOOR_PX = 0.5


@dataclass(frozen=True, eq=False)
class CameraLocation:
    """The camera's pose in the layout's world frame, with its uncertainty.

    Attributes
    ----------
    world2cam : Transform
        The solved pose: world coordinates to camera coordinates (see :attr:`cam2world`).
    covariance : ndarray, shape (6, 6)
        Of (rotation vector of a small world-frame rotation, radians; camera position, metres),
        from the reprojection Jacobian and the corners' covariance (see ``_covariance``).
    residuals_px : dict
        RMS reprojection error of each used tag's corners, pixels.
    used, dropped : tuple of (family, id)
        Layout tags in the solve, and seen layout tags left out as disagreeing.
    """

    world2cam: Transform
    covariance: FloatArray
    residuals_px: dict[TagKey, float]
    used: tuple[TagKey, ...]
    dropped: tuple[TagKey, ...]

    @property
    def cam2world(self) -> Transform:
        """The camera in the world: ``t`` is the camera centre in world coordinates."""
        return self.world2cam.inv()

    @property
    def rotation_sigma_deg(self) -> FloatArray:
        """Standard deviations of the rotation about the world x, y, z axes, degrees."""
        result: FloatArray = np.degrees(np.sqrt(np.diag(self.covariance)[:3]))
        return result

    @property
    def position_sigma(self) -> FloatArray:
        """Standard deviations of the camera position along world x, y, z, metres."""
        result: FloatArray = np.sqrt(np.diag(self.covariance)[3:])
        return result

    @property
    def orientation(self) -> Orientation:
        """The camera in the world: nose along its optical axis (+z), side to its left (-x)."""
        R = self.world2cam.R.T  # cam2world's rotation
        return Orientation.from_points(R[:, 2], -R[:, 0])


def _observations(
    detections: Sequence[Detection], camera: Camera, layout: Layout
) -> list[tuple[TagKey, FloatArray, FloatArray, Detection]]:
    seen: dict[TagKey, tuple[TagKey, FloatArray, FloatArray, Detection]] = {}
    for det in detections:
        key = (det.family, det.id)
        if key in layout and key not in seen:
            ideal = camera.undistort_points(det.corners)
            seen[key] = (key, ideal, layout[key].corners_world(), det)
    return list(seen.values())


def _rms(world2cam: Transform, camera: Camera, world: FloatArray, ideal: FloatArray) -> float:
    cam = world2cam.apply(world)
    if (cam[:, 2] <= 0).any():
        return float("inf")
    projected = cam @ camera.K.T
    error = projected[:, :2] / projected[:, 2:] - ideal
    return float(np.sqrt((error**2).sum(1).mean()))


def locate_camera(
    detections: Sequence[Detection],
    camera: Camera,
    layout: Layout,
    *,
    inlier_rms_px: float = INLIER_RMS_PX,
) -> CameraLocation:
    """``cam2world`` from every detection of a layout tag, jointly.

    Parameters
    ----------
    detections : sequence of Detection
        One image's detections; those of tags not in the layout are ignored.
    camera : Camera
    layout : Layout
    inlier_rms_px : float
        A tag whose corners reproject worse than this (RMS, pixels) under the solved pose is
        dropped as moved or misdetected.

    Returns
    -------
    CameraLocation
        The pose, its covariance, the tags used and those dropped.

    Raises
    ------
    InvalidInputError
        If no detection is a tag of the layout.
    """
    obs = _observations(detections, camera, layout)
    if not obs:
        raise InvalidInputError(
            f"Expected at least one detection of a tag in the layout {layout.source}, got none."
        )
    # Hypotheses: both IPPE solutions of every seen tag, as world2cam.
    hypotheses: list[Transform] = []
    source: list[int] = []  # which observation each hypothesis came from
    for index, (key, _ideal, _world, det) in enumerate(obs):
        size = layout[key].size
        # A detection posed with the layout's size already holds both IPPE solutions.
        pose = det.pose if det.pose is not None and det.pose.tag_size == size else None
        pose = pose if pose is not None else estimate_pose(det, camera, size)
        world2tag = layout[key].tag2world.inv()
        hypotheses += [solution.tag2cam * world2tag for solution in pose.solutions]
        source += [index] * len(pose.solutions)

    def residuals(world2cam: Transform) -> list[float]:
        """Each observed tag's RMS reprojection error under ``world2cam``, pixels."""
        return [_rms(world2cam, camera, world, ideal) for _k, ideal, world, _d in obs]

    def within(rms: list[float], limit: float) -> list[int]:
        return [i for i, e in enumerate(rms) if e <= limit]

    def score(world2cam: Transform) -> tuple[int, float]:
        rms = residuals(world2cam)
        inliers = within(rms, inlier_rms_px)
        return len(inliers), -sum(rms[i] for i in inliers)

    chosen_index = max(range(len(hypotheses)), key=lambda i: score(hypotheses[i]))
    best = hypotheses[chosen_index]
    # No tag within the threshold (a poor calibration, say): keep the hypothesis's own tag.
    used = within(residuals(best), inlier_rms_px) or [source[chosen_index]]
    for _ in range(3):  # refine on the agreeing tags, then re-check who agrees
        best = _refine(best, camera, [obs[i] for i in used])
        # Refined, the agreeing tags' residuals show how well this camera and these corners
        # fit: a tag far out of that spread (partly covered, say) disagrees too.
        rms = residuals(best)
        typical = float(np.median([rms[i] for i in used]))
        again = within(rms, min(inlier_rms_px, max(REFINED_FLOOR_PX, REFINED_FACTOR * typical)))
        if not again or again == used:
            break
        used = again
    chosen = [obs[i] for i in used]
    covariance = _covariance(best, camera, chosen)
    return CameraLocation(
        world2cam=best,
        covariance=covariance,
        residuals_px={k: _rms(best, camera, w, x) for k, x, w, _d in chosen},
        used=tuple(k for k, *_ in chosen),
        dropped=tuple(o[0] for i, o in enumerate(obs) if i not in used),
    )


def locate_from_pose(detection: Detection, camera: Camera, layout: Layout) -> CameraLocation:
    """``cam2world`` from one layout tag's written pose (``detection.pose.tag2cam``): the
    camera a track's choice of the tag's solution implies, where the camera was solved from
    that tag alone and :func:`locate_camera` could only take the corners' choice. The pose
    is used as it is (not refined again: started from the worse solution, a refinement often
    slides into the other).

    Parameters
    ----------
    detection : Detection
        A posed detection of a tag of ``layout``.
    camera : Camera
    layout : Layout

    Returns
    -------
    CameraLocation
        Used: that tag alone; its covariance from the tag's corners.

    Raises
    ------
    InvalidInputError
        If the detection has no pose or is not a tag of the layout.
    """
    key = (detection.family, detection.id)
    obs = _observations([detection], camera, layout)
    if detection.pose is None or not obs:
        raise InvalidInputError(
            f"Expected a posed detection of a tag in the layout {layout.source}, got "
            f"{key[0]}:{key[1]}{'' if detection.pose is not None else ' without a pose'}."
        )
    best = detection.pose.tag2cam * layout[key].tag2world.inv()
    return CameraLocation(
        world2cam=best,
        covariance=_covariance(best, camera, obs),
        residuals_px={k: _rms(best, camera, w, x) for k, x, w, _d in obs},
        used=(key,),
        dropped=(),
    )


def _stack(
    chosen: Sequence[tuple[TagKey, FloatArray, FloatArray, Detection]],
) -> tuple[FloatArray, FloatArray]:
    world = np.concatenate([w for _k, _x, w, _d in chosen]).reshape(-1, 1, 3)
    ideal = np.concatenate([x for _k, x, _w, _d in chosen]).reshape(-1, 1, 2)
    return world, ideal


def _refine(
    world2cam: Transform,
    camera: Camera,
    chosen: Sequence[tuple[TagKey, FloatArray, FloatArray, Detection]],
) -> Transform:
    world, ideal = _stack(chosen)
    return refine_lm(world, ideal, camera, world2cam, iterations=100)


def _covariance(
    world2cam: Transform,
    camera: Camera,
    chosen: Sequence[tuple[TagKey, FloatArray, FloatArray, Detection]],
) -> FloatArray:
    """Covariance of (world-frame rotation vector, camera position) of ``cam2world``.

    The solve is unweighted least squares on the undistorted corners, so its covariance is
    the sandwich ``A (J' S J) A`` with ``A = (J'J)^-1``, J the reprojection Jacobian in
    (rvec, tvec) of world2cam and S the corners' covariance: each tag's 8x8 from its edge fits
    (``Detection.corner_covariance``, carried into undistorted pixels), tags independent. A
    tag's four corners come from four fitted lines, so their errors are correlated; S keeps
    that. Where a used tag has no corner covariance (its fit failed, or another backend),
    S is the residual variance over 2N - 6 degrees of freedom times the identity. The result
    is then carried to the camera's rotation and position by the linearised map.
    """
    world, ideal = _stack(chosen)
    projected, jac = cv2.projectPoints(world, world2cam.rvec, world2cam.t, camera.K, None)
    J = np.asarray(jac[:, :6], dtype=np.float64)
    A = np.linalg.pinv(J.T @ J)
    tags = [d for _k, _x, _w, d in chosen]
    if all(d.corner_covariance is not None for d in tags):
        S = np.zeros((J.shape[0], J.shape[0]))
        for i, det in enumerate(tags):
            S[8 * i : 8 * i + 8, 8 * i : 8 * i + 8] = corner_covariance_ideal(det, camera)
        cov_params = A @ (J.T @ S @ J) @ A
    else:
        residual = projected.reshape(-1) - ideal.reshape(-1)
        sigma2 = float(residual @ residual) / max(1, residual.size - 6)
        cov_params = sigma2 * A
    # d(cam2world rotation in world, camera centre) / d(rvec, tvec), by central differences.
    base = world2cam.inv()
    step = 1e-7
    G = np.zeros((6, 6))
    params = np.concatenate([world2cam.rvec, world2cam.t])
    for j in range(6):
        outs = []
        for sign in (1.0, -1.0):
            p = params.copy()
            p[j] += sign * step
            moved = Transform.from_rvec_tvec(p[:3], p[3:]).inv()
            rot = Rotation.from_matrix(moved.R @ base.R.T).as_rotvec()
            outs.append(np.concatenate([rot, moved.t]))
        G[:, j] = (outs[0] - outs[1]) / (2 * step)
    result: FloatArray = G @ cov_params @ G.T
    return result


#: How closely a declared body shape holds the fitted tag positions (metres).
SHAPE_SIGMA_M = 1e-4


def resolve_with_layout(
    detections: Sequence[Detection], location: CameraLocation, layout: Layout
) -> tuple[list[Detection], CameraLocation]:
    """Each layout tag's pose chosen by the solved camera: of its two solutions, the one whose
    rotation is nearer the rotation the layout predicts (``world2cam * tag2world``).

    A single tag's corners often cannot tell its two solutions apart (``TagPose.ambiguous``);
    the camera solved from all the layout's tags can. A tag whose nearer solution is still
    more than ``LAYOUT_AGREEMENT_DEG`` from the prediction is not consistent with the camera:
    its pose is left as the corners chose it and it is listed in ``dropped``.
    A camera solved from one tag alone took that tag's own choice, so it resolves nothing:
    the tag takes the camera's solution but keeps ``resolved_by="single"`` (a track may
    still resolve it, and :func:`locate_from_pose` gives the camera its choice implies).

    Parameters
    ----------
    detections : sequence of Detection
        The image's detections, as given to :func:`locate_camera`.
    location : CameraLocation
        What :func:`locate_camera` solved from them.
    layout : Layout

    Returns
    -------
    list of Detection
        In the same order: layout tags with a pose get ``resolved_by="layout"`` (and the
        alternative as ``tag2cam`` where it is the nearer); the others unchanged.
    CameraLocation
        ``location``, with the inconsistent tags moved from ``used`` to ``dropped``.
    """
    out: list[Detection] = []
    inconsistent: list[TagKey] = []
    alone = len(location.used) == 1
    for det in detections:
        key = (det.family, det.id)
        pose = det.pose
        if pose is None or key not in layout or key in location.dropped:
            out.append(det)
            continue
        predicted = (location.world2cam * layout[key].tag2world).R
        chosen = float(np.degrees(angle_between(pose.tag2cam.R, predicted)))
        other = (
            float(np.degrees(angle_between(pose.alternative.tag2cam.R, predicted)))
            if pose.alternative is not None
            else np.inf
        )
        if min(chosen, other) > LAYOUT_AGREEMENT_DEG:
            inconsistent.append(key)
            out.append(det)
            continue
        out.append(det.with_pose(pose.choose(other < chosen, "single" if alone else "layout")))
    if inconsistent:
        location = replace(
            location,
            used=tuple(k for k in location.used if k not in inconsistent),
            dropped=location.dropped + tuple(dict.fromkeys(inconsistent)),
        )
    return out, location


def body_orientation(
    poses: Mapping[int, TagPose] | Sequence[Detection],
    *,
    origin: int | None = None,
    nose: int | None = None,
    side: int | None = None,
    body: Body | None = None,
    points: Mapping[int, npt.ArrayLike] | None = None,
    camera: Camera | None = None,
) -> Orientation:
    """A rigid body's orientation in the camera frame from the positions of three of its tags.

    The paper's method needs only two points on a body: the nose direction is from the
    ``origin`` tag's centre to the ``nose`` tag's, and the ``side`` tag's centre fixes the roll.

    A tag's position is precise across the line of sight and much less so along it (its range
    comes from its apparent size). When the body's shape is known, ``points`` (or the body's
    declared ``points``: the three tag centres in the body's frame), the three positions are
    first moved to the nearest ones, weighted by each tag's position covariance
    (:func:`posekit.pose.pose_covariance`, which needs ``camera``), that have exactly that
    shape: the precise directions then fix the ranges. Without a shape, the tags' own
    positions are used as measured.

    Parameters
    ----------
    poses : mapping of id to TagPose, or detections carrying poses
    origin, nose, side : int
        Tag ids; or ``body``, a :class:`~posekit.layout.Body` declared in a layout.
    points : mapping of id to (3,), optional
        The three tag centres in the body's frame, metres.
    camera : Camera, optional
        Needed with a shape: the tags' position covariances come from their corners.

    Returns
    -------
    Orientation
        The body's axes in the camera frame.
    """
    if body is not None:
        origin, nose, side = body.origin, body.nose, body.side
        if points is None and body.points is not None:
            points = body.points
    if origin is None or nose is None or side is None:
        raise InvalidInputError("Expected origin, nose and side tag ids, or a body.")
    if isinstance(poses, Mapping):
        table: dict[int, TagPose] = dict(poses)
        detections: dict[int, Detection] = {}
    else:
        detections = {d.id: d for d in poses if d.pose is not None}
        table = {i: d.pose for i, d in detections.items() if d.pose is not None}
    roles = {"origin": origin, "nose": nose, "side": side}
    missing = [f"{role} (id {i})" for role, i in roles.items() if i not in table]
    if missing:
        raise InvalidInputError(
            f"Expected poses of the origin, nose and side tags, got none for {', '.join(missing)}."
        )
    ids = (origin, nose, side)
    measured = np.array([table[i].tag2cam.t for i in ids])
    if points is not None:
        if camera is None:
            raise InvalidInputError(
                "Expected a camera with a body shape: the tags' position covariances need it."
            )
        shape = _body_shape(points, ids)
        covariances = [pose_covariance(detections.get(i, table[i]), camera)[3:, 3:] for i in ids]
        measured = _fit_shape(measured, covariances, shape)
    centre = measured[0]
    return Orientation.from_points(measured[1] - centre, measured[2] - centre)


#: The body's tag pairs, as indices into (origin, nose, side): its three distances.
_PAIRS = ((0, 1), (0, 2), (1, 2))


def _body_shape(points: Mapping[int, npt.ArrayLike], ids: tuple[int, int, int]) -> FloatArray:
    """Distances of a declared shape, in ``_PAIRS`` order: origin-nose, origin-side,
    nose-side."""
    try:
        p = [np.asarray(points[i], dtype=np.float64).reshape(3) for i in ids]
    except (KeyError, ValueError) as exc:
        raise InvalidInputError(
            f"Expected points for tag ids {list(ids)} as [x, y, z], got {sorted(points)}."
        ) from exc
    return np.array([np.linalg.norm(p[b] - p[a]) for a, b in _PAIRS])


def _fit_shape(
    measured: FloatArray, covariances: Sequence[FloatArray], distances: FloatArray
) -> FloatArray:
    """Positions (3, 3) nearest ``measured`` in each one's covariance whose pairwise
    distances are ``distances`` (to ``SHAPE_SIGMA_M``): Gauss-Newton, from the measurements."""
    whiten = []
    for cov in covariances:
        w, v = np.linalg.eigh(0.5 * (cov + cov.T))
        whiten.append(v @ np.diag(1.0 / np.sqrt(np.maximum(w, 1e-16))) @ v.T)
    x = measured.copy()
    for _ in range(20):
        rows, residual = [], []
        for k in range(3):
            row = np.zeros((3, 9))
            row[:, 3 * k : 3 * k + 3] = whiten[k]
            rows.append(row)
            residual.append(whiten[k] @ (x[k] - measured[k]))
        for (a, b), length in zip(_PAIRS, distances, strict=True):
            delta = x[b] - x[a]
            norm = float(np.linalg.norm(delta))
            unit = delta / max(norm, 1e-12)
            row = np.zeros((1, 9))
            row[0, 3 * b : 3 * b + 3] = unit / SHAPE_SIGMA_M
            row[0, 3 * a : 3 * a + 3] = -unit / SHAPE_SIGMA_M
            rows.append(row)
            residual.append(np.array([(norm - length) / SHAPE_SIGMA_M]))
        J, r = np.concatenate(rows), np.concatenate(residual)
        step = np.linalg.lstsq(J, -r, rcond=None)[0].reshape(3, 3)
        x = x + step
        if np.abs(step).max() < 1e-12:
            break
    result: FloatArray = x
    return result
