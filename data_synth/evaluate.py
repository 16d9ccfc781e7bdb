"""Compare detections with ground truth: recall, corner, rotation and range errors."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from data_synth.render import TagTruth, render_scene
from data_synth.spec import SceneSpec
from posekit.camera import Camera
from posekit.detect import Detector
from posekit.detection import Detection
from posekit.families import get_family
from posekit.orientation import angle_between
from posekit.pose import TagPose, corner_covariance_ideal
from posekit.transform import Transform
from posekit.validation import FloatArray

__all__ = [
    "Match",
    "Summary",
    "board_residuals",
    "charuco_marker_points",
    "corner_chi2",
    "default_backend",
    "detector_for",
    "evaluate_rendered",
    "evaluate_scenes",
    "match_detections",
    "sequence_jitter",
    "summarize",
]


@dataclass(frozen=True)
class Match:
    """One ground-truth tag and what the pipeline made of it."""

    truth: TagTruth
    detection: Detection | None
    corner_error: float = float("nan")  # mean distance of the four corners, px
    corner_errors: tuple[float, ...] = ()
    rotation_error_deg: float = float("nan")
    range_error_pct: float = float("nan")
    flipped: bool = False  # the pose is the other IPPE solution's side of the ambiguity
    #: The rotation error of the solution on the other side, degrees (nan without one).
    other_rotation_error_deg: float = float("nan")
    pnp_agreement_deg: float = float("nan")
    distance: float = float("nan")
    tilt_deg: float = float("nan")

    @property
    def flip_cost_deg(self) -> float:
        """How much larger the written pose's rotation error is than the other solution's
        (degrees; positive where ``flipped``)."""
        return self.rotation_error_deg - self.other_rotation_error_deg


def _tilt_deg(truth: TagTruth) -> float:
    to_camera = -truth.t / np.linalg.norm(truth.t)
    return float(np.degrees(np.arccos(np.clip(truth.R[:, 2] @ to_camera, -1.0, 1.0))))


def _other_side(pose: TagPose) -> Transform | None:
    """The pose on the other side of the ambiguity from the written one: IPPE's other solution
    where the corners chose (as the regression thresholds were measured), else the solution
    the layout or the track set aside (``alternative``)."""
    if pose.resolved_by == "single":
        return pose.solutions[1].tag2cam if len(pose.solutions) > 1 else None
    return None if pose.alternative is None else pose.alternative.tag2cam


def match_detections(
    detections: Sequence[Detection], truths: Sequence[TagTruth]
) -> tuple[list[Match], list[Detection]]:
    """Pair detections with truths by (family, id); return matches and false positives."""
    by_key = {(t.family, t.id): t for t in truths}
    used: set[tuple[str, int]] = set()
    false_positives: list[Detection] = []
    found: dict[tuple[str, int], Detection] = {}
    for candidate in detections:
        key = (candidate.family, candidate.id)
        if key not in by_key or key in used:
            false_positives.append(candidate)
            continue
        used.add(key)
        found[key] = candidate
    matches = []
    for truth in truths:
        det = found.get((truth.family, truth.id))
        distance = float(np.linalg.norm(truth.t))
        tilt = _tilt_deg(truth)
        if det is None:
            matches.append(Match(truth, None, distance=distance, tilt_deg=tilt))
            continue
        errors = np.linalg.norm(det.corners - truth.corners, axis=1)
        rotation = range_err = agreement = other_error = float("nan")
        flipped = False
        if det.pose is not None:
            rotation = float(np.degrees(angle_between(det.pose.tag2cam.R, truth.R)))
            range_err = 100.0 * abs(det.pose.distance - distance) / distance
            agreement = det.pose.pnp_agreement_deg
            other_side = _other_side(det.pose)
            if other_side is not None:
                other_error = float(np.degrees(angle_between(other_side.R, truth.R)))
                flipped = other_error < rotation
        matches.append(
            Match(
                truth,
                det,
                corner_error=float(errors.mean()),
                corner_errors=tuple(float(e) for e in errors),
                rotation_error_deg=rotation,
                range_error_pct=range_err,
                flipped=flipped,
                other_rotation_error_deg=other_error,
                pnp_agreement_deg=agreement,
                distance=distance,
                tilt_deg=tilt,
            )
        )
    return matches, false_positives


@dataclass(frozen=True)
class Summary:
    """Figures over many matches (medians and 95th percentiles)."""

    tags: int
    detected: int
    false_positives: int
    recall: float
    corner_median: float
    corner_p95: float
    rotation_median: float
    rotation_p95: float
    range_median: float
    range_p95: float
    flips: int
    agreement_max: float
    #: Tags whose pose is flagged ambiguous, and flipped poses that are not flagged.
    flagged: int = 0
    flips_unflagged: int = 0
    extra: dict[str, float] = field(default_factory=dict)

    def as_dict(self) -> dict[str, float]:
        return {
            "tags": self.tags,
            "detected": self.detected,
            "false_positives": self.false_positives,
            "recall": self.recall,
            "corner_median_px": self.corner_median,
            "corner_p95_px": self.corner_p95,
            "rotation_median_deg": self.rotation_median,
            "rotation_p95_deg": self.rotation_p95,
            "range_median_pct": self.range_median,
            "range_p95_pct": self.range_p95,
            "flips": self.flips,
            "flagged": self.flagged,
            "flips_unflagged": self.flips_unflagged,
            "pnp_agreement_max_deg": self.agreement_max,
            **self.extra,
        }


def sequence_jitter(matches: Sequence[Match]) -> dict[str, float]:
    """How much each tag's pose error moves from frame to frame over a sequence.

    Per tag seen in at least 3 frames: the standard deviation over frames of its position
    error (``t - t_true``, RMS over the three axes) and of its rotation error (the rotation
    vector of ``R_true^T R``, RMS over the axes); the median over tags. On a static tag it is
    the jitter; a frame whose pose is the flipped one adds to it.

    Parameters
    ----------
    matches : sequence of Match
        The matches of every frame of one sequence.

    Returns
    -------
    dict
        ``jitter_position_mm`` and ``jitter_rotation_deg`` (NaN without 3 frames of a tag).
    """
    errors: dict[tuple[str, int], list[FloatArray]] = {}
    for m in matches:
        pose = None if m.detection is None else m.detection.pose
        if pose is None:
            continue
        turn = Rotation.from_matrix(m.truth.R.T @ pose.tag2cam.R).as_rotvec()
        errors.setdefault((m.truth.family, m.truth.id), []).append(
            np.concatenate([pose.tag2cam.t - m.truth.t, turn])
        )
    position, rotation = [], []
    for rows in errors.values():
        if len(rows) >= 3:
            spread = np.std(np.array(rows), axis=0)
            position.append(1000.0 * float(np.sqrt(np.mean(spread[:3] ** 2))))
            rotation.append(float(np.degrees(np.sqrt(np.mean(spread[3:] ** 2)))))
    return {
        "jitter_position_mm": float(np.median(position)) if position else float("nan"),
        "jitter_rotation_deg": float(np.median(rotation)) if rotation else float("nan"),
    }


def charuco_marker_points(
    squares: tuple[int, int], square: float, marker: float, dictionary: str
) -> dict[int, FloatArray]:
    """Each marker's four corners on a ChArUco board (metres, z 0), in OpenCV's corner
    order (as posekit's aruco backend reports them), from OpenCV's own board layout.

    Parameters
    ----------
    squares : (int, int)
        Squares across and down, as ``cv2.aruco.CharucoBoard`` takes them.
    square, marker : float
        Side of a chessboard square and of a marker, metres.
    dictionary : str
        An OpenCV predefined dictionary, e.g. ``"DICT_6X6_250"``.

    Returns
    -------
    dict of int to ndarray, shape (4, 3)
    """
    predefined = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    board = cv2.aruco.CharucoBoard(squares, square, marker, predefined)
    return {
        int(i): np.asarray(points, dtype=np.float64).reshape(4, 3)
        for i, points in zip(
            np.asarray(board.getIds()).reshape(-1), board.getObjPoints(), strict=True
        )
    }


def board_residuals(
    corners: dict[int, FloatArray], board: dict[int, FloatArray], camera: Camera
) -> FloatArray:
    """How far each detected marker corner lies from its board point under the board pose
    that fits them all (``cv2.solvePnP``, then ``solvePnPRefineLM``, through ``camera``
    with its distortion): the corners' error against a real board's geometry, over a floor
    that the print, the calibration and the board's flatness set for every detector alike.

    Parameters
    ----------
    corners : dict of int to ndarray, shape (4, 2)
        Detected corners per marker id (image pixels, OpenCV's convention and order).
    board : dict of int to ndarray, shape (4, 3)
        The markers' corners on the board (:func:`charuco_marker_points`).
    camera : Camera

    Returns
    -------
    ndarray, shape (4 N,)
        Pixels, for the N markers in both, by increasing id.
    """
    ids = sorted(set(corners) & set(board))
    world = np.concatenate([board[i] for i in ids])
    image = np.concatenate([np.asarray(corners[i], dtype=np.float64) for i in ids])
    dist = np.asarray(camera.dist, dtype=np.float64)
    _ok, rvec, tvec = cv2.solvePnP(world, image, camera.K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    rvec, tvec = cv2.solvePnPRefineLM(world, image, camera.K, dist, rvec, tvec)
    projected = cv2.projectPoints(world, rvec, tvec, camera.K, dist)[0].reshape(-1, 2)
    return np.asarray(np.linalg.norm(projected - image, axis=1))


def corner_chi2(match: Match, camera: Camera) -> float:
    """The corners' chi-square per degree of freedom against the truth under the covariance
    posekit reports for them: ``e' S^-1 e / 8``, e the eight corner coordinates' errors and
    S their covariance (:func:`posekit.pose.corner_covariance_ideal`), both in undistorted
    pixels. About 1 on average where the covariance is honest (its median is then 0.918);
    NaN for a tag not found or without a pose.

    Parameters
    ----------
    match : Match
    camera : Camera
        The camera the detection's corners were taken with.

    Returns
    -------
    float
    """
    det = match.detection
    if det is None or det.pose is None:
        return float("nan")
    error = camera.undistort_points(det.corners) - camera.undistort_points(match.truth.corners)
    e = error.reshape(8)
    return float(e @ np.linalg.solve(corner_covariance_ideal(det, camera), e)) / 8.0


def _flagged(match: Match) -> bool:
    pose = None if match.detection is None else match.detection.pose
    return pose is not None and pose.ambiguous


def _stat(values: list[float], q: float) -> float:
    finite = [v for v in values if np.isfinite(v)]
    return float(np.percentile(finite, q)) if finite else float("nan")


def summarize(
    matches: Sequence[Match], false_positives: int = 0, *, min_visible: float = 1.0
) -> Summary:
    """Summarise matches of tags at least ``min_visible`` visible (recall counts only those)."""
    counted = [m for m in matches if m.truth.visible_fraction >= min_visible]
    found = [m for m in counted if m.detection is not None]
    corners = [e for m in found for e in m.corner_errors]
    rotation = [m.rotation_error_deg for m in found]
    ranges = [m.range_error_pct for m in found]
    agreement = [m.pnp_agreement_deg for m in found if np.isfinite(m.pnp_agreement_deg)]
    return Summary(
        tags=len(counted),
        detected=len(found),
        false_positives=false_positives,
        recall=len(found) / len(counted) if counted else float("nan"),
        corner_median=_stat(corners, 50),
        corner_p95=_stat(corners, 95),
        rotation_median=_stat(rotation, 50),
        rotation_p95=_stat(rotation, 95),
        range_median=_stat(ranges, 50),
        range_p95=_stat(ranges, 95),
        flips=sum(m.flipped for m in found),
        flagged=sum(_flagged(m) for m in found),
        flips_unflagged=sum(m.flipped and not _flagged(m) for m in found),
        agreement_max=max(agreement) if agreement else float("nan"),
    )


def default_backend(truths: Sequence[TagTruth]) -> str:
    """``apriltag``, or ``aruco`` when a family is one the AprilTag library does not decode."""
    names = {t.family for t in truths}
    return "apriltag" if all(get_family(n).apriltag is not None for n in names) else "aruco"


def detector_for(
    truths: Sequence[TagTruth], camera: Camera, backend: str | None = None, **options: Any
) -> Detector:
    """The detector ``posekit eval`` runs: the truth's families and sizes, posekit defaults."""
    sizes = {(t.family, t.id): t.size for t in truths}
    families = sorted({t.family for t in truths}) or ["tag36h11"]
    return Detector(
        families,
        backend=backend or default_backend(truths),
        camera=camera,
        tag_size=next(iter(sizes.values()), None),
        tag_sizes=sizes,
        **options,
    )


def evaluate_scenes(
    specs: Sequence[SceneSpec], backend: str | None = None, **options: Any
) -> tuple[Summary, list[Match]]:
    """Render scenes in memory, run the pipeline, compare with the truth (no files).

    The scenes must share one camera (as :func:`data_synth.dataset.dataset_specs` makes them).
    """
    rendered = [render_scene(spec) for spec in specs]
    return evaluate_rendered(rendered, specs[0].camera_model(), backend, **options)


def evaluate_rendered(
    rendered: Sequence[tuple[npt.NDArray[np.uint8], list[TagTruth]]],
    camera: Camera,
    backend: str | None = None,
    **options: Any,
) -> tuple[Summary, list[Match]]:
    """Run the pipeline on scenes :func:`~data_synth.render.render_scene` rendered with one
    ``camera``, and compare with their truth."""
    truths = [t for _image, scene_truth in rendered for t in scene_truth]
    detector = detector_for(truths, camera, backend, **options)
    matches: list[Match] = []
    false_positives = 0
    for image, scene_truth in rendered:
        found, extra = match_detections(detector.detect(image), scene_truth)
        matches.extend(found)
        false_positives += len(extra)
    return summarize(matches, false_positives), matches
