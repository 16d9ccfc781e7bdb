"""The camera's pose from every visible tag of a layout, and a body's orientation from tags.

``locate_camera`` solves for ``cam2world`` from all layout tags' corners jointly:
hypotheses from each tag's two IPPE poses, the one most tags agree with (a RANSAC over tags,
exhaustive since there are few), then Levenberg-Marquardt on the agreeing tags' corners, with
its covariance from the Jacobian and the residual variance.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from posekit.camera import Camera
from posekit.detection import Detection
from posekit.errors import InvalidInputError
from posekit.layout import Body, Layout, TagKey
from posekit.orientation import Orientation
from posekit.pose import TagPose, estimate_pose, refine_lm
from posekit.transform import Transform
from posekit.validation import FloatArray

__all__ = ["CameraLocation", "body_orientation", "locate_camera"]

#: A tag agrees with a pose when its corners reproject within this RMS (pixels).
INLIER_RMS_PX = 2.0


@dataclass(frozen=True, eq=False)
class CameraLocation:
    """The camera's pose in the layout's world frame, with its uncertainty.

    Attributes
    ----------
    cam2world : Transform
        ``t`` is the camera centre in the world.
    covariance : ndarray, shape (6, 6)
        Of (rotation vector of a small world-frame rotation, radians; camera position, metres),
        from the Jacobian of the reprojection and the residual variance.
    residuals_px : dict
        RMS reprojection error of each used tag's corners, pixels.
    used, dropped : tuple of (family, id)
        Layout tags in the solve, and seen layout tags left out as disagreeing.
    """

    cam2world: Transform
    covariance: FloatArray
    residuals_px: dict[TagKey, float]
    used: tuple[TagKey, ...]
    dropped: tuple[TagKey, ...]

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
        R = self.cam2world.R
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
        pose = estimate_pose(det, camera, layout[key].size)
        world2tag = layout[key].tag2world.inv()
        hypotheses += [solution.tag2cam * world2tag for solution in pose.solutions]
        source += [index] * len(pose.solutions)

    def agreeing(world2cam: Transform) -> list[int]:
        return [
            i
            for i, (_k, ideal, world, _d) in enumerate(obs)
            if _rms(world2cam, camera, world, ideal) <= inlier_rms_px
        ]

    def score(world2cam: Transform) -> tuple[int, float]:
        inliers = agreeing(world2cam)
        total = sum(_rms(world2cam, camera, obs[i][2], obs[i][1]) for i in inliers)
        return len(inliers), -total

    chosen_index = max(range(len(hypotheses)), key=lambda i: score(hypotheses[i]))
    best = hypotheses[chosen_index]
    # No tag within the threshold (a poor calibration, say): keep the hypothesis's own tag.
    used = agreeing(best) or [source[chosen_index]]
    for _ in range(2):  # refine on the agreeing tags, then re-check who agrees
        best = _refine(best, camera, [obs[i] for i in used])
        again = agreeing(best)
        if not again or again == used:
            break
        used = again
    chosen = [obs[i] for i in used]
    covariance = _covariance(best, camera, chosen)
    return CameraLocation(
        cam2world=best.inv(),
        covariance=covariance,
        residuals_px={k: _rms(best, camera, w, x) for k, x, w, _d in chosen},
        used=tuple(k for k, *_ in chosen),
        dropped=tuple(o[0] for i, o in enumerate(obs) if i not in used),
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

    From the reprojection Jacobian in (rvec, tvec) of world2cam, the residual variance over
    2N - 6 degrees of freedom, and the linearised map to the camera's rotation and position.
    """
    world, ideal = _stack(chosen)
    projected, jac = cv2.projectPoints(world, world2cam.rvec, world2cam.t, camera.K, None)
    residual = projected.reshape(-1) - ideal.reshape(-1)
    J = np.asarray(jac[:, :6], dtype=np.float64)
    dof = max(1, residual.size - 6)
    sigma2 = float(residual @ residual) / dof
    cov_params = sigma2 * np.linalg.pinv(J.T @ J)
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


def body_orientation(
    poses: Mapping[int, TagPose] | Sequence[Detection],
    *,
    origin: int | None = None,
    nose: int | None = None,
    side: int | None = None,
    body: Body | None = None,
) -> Orientation:
    """A rigid body's orientation in the camera frame from the positions of three of its tags.

    The paper's method needs only two points on a body: the nose direction is from the
    ``origin`` tag's centre to the ``nose`` tag's, and the ``side`` tag's centre fixes the roll.
    At distance, tag positions are far steadier than one tag's own rotation.

    Parameters
    ----------
    poses : mapping of id to TagPose, or detections carrying poses
    origin, nose, side : int
        Tag ids; or ``body``, a :class:`~posekit.layout.Body` declared in a layout.
    """
    if body is not None:
        origin, nose, side = body.origin, body.nose, body.side
    if origin is None or nose is None or side is None:
        raise InvalidInputError("Expected origin, nose and side tag ids, or a body.")
    if isinstance(poses, Mapping):
        table: dict[int, TagPose] = dict(poses)
    else:
        table = {d.id: d.pose for d in poses if d.pose is not None}
    roles = {"origin": origin, "nose": nose, "side": side}
    missing = [f"{role} (id {i})" for role, i in roles.items() if i not in table]
    if missing:
        raise InvalidInputError(
            f"Expected poses of the origin, nose and side tags, got none for {', '.join(missing)}."
        )
    centre = table[origin].tag2cam.t
    return Orientation.from_points(table[nose].tag2cam.t - centre, table[side].tag2cam.t - centre)
