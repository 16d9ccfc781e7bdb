"""Pose ambiguity resolved over time: each tag's recent sightings vote (:class:`Tracker`).

A planar tag's corners fit two poses (the IPPE pair) that differ by a mirror of the tag's
*tilt* about the line of sight: with ``n`` the tag's normal and ``v`` the unit ray to its
centre, the tilt ``tau = n - (n . v) v`` of one solution is nearly minus the other's
(:func:`tilt`). A single frame picks the solution with the lower reprojection error; on a far,
near-frontal tag that choice is wrong in 10-20 % of frames, because the corners carry small
biases shared by neighbouring frames. The tracker pools the evidence of the tag's recent
sightings instead:

- every sighting votes for the tilt of its better solution, weighted by its evidence (the
  alternative's excess chi-square over the chosen pose's at the corners' sigma, clipped to
  ``EVIDENCE_CLIP``): a sighting whose two solutions explain the corners equally well hardly
  counts;
- a straight line in time is fitted to the votes of the last ``window`` sightings (weighted
  least squares), so that a tag turning through frontal, whose tilt passes through zero and
  changes sign, is followed rather than averaged away;
- the written solution is the one whose tilt is nearer the line at the frame's time.

A run of frames whose corners favour the wrong solution is outvoted by the sightings around it
as long as their evidence outweighs it; no state but the window is kept, so a wrong choice
cannot lock in. Every sighting is kept, whatever its ambiguity, and its ``resolved_by``
becomes ``"track"``. A tag unseen for longer than ``max_gap_s`` starts a new track when it
comes back. With ``smooth`` (seconds), the written pose is a constant-velocity fit to the
written poses over that window, evaluated at the frame's time (docs/conventions.md,
"Tracking").
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from posekit.detection import Detection
from posekit.errors import InvalidInputError
from posekit.orientation import angle_between
from posekit.pose import _corner_sigma, _orientation_of
from posekit.transform import Transform
from posekit.validation import FloatArray, check_int, check_number

__all__ = ["EVIDENCE_CLIP", "EVIDENCE_FLOOR", "WINDOW", "Tracker", "tilt"]

#: One sighting's evidence (chi-square units) is clipped to this: a frame can tell the two
#: solutions apart, but not outvote its neighbours on its own.
EVIDENCE_CLIP = 25.0
#: The least weight a vote has (a sighting whose solutions explain the corners equally well).
EVIDENCE_FLOOR = 1e-3
#: Sightings per tag in the line fit. Measured on rendered drift sequences (far, near-frontal
#: tags at 30 frames/s): 20 sightings leave 3.5 % of frames wrong, 40 leave 2.3 %, 80 leave 2.5 %.
WINDOW = 40


def tilt(tag2cam: Transform) -> FloatArray:
    """A pose's tilt: the tag normal's component across the line of sight to the tag centre
    (camera frame; its length is the sine of the angle between the normal and the line of
    sight). The two IPPE solutions of a tag have nearly opposite tilts."""
    ray = tag2cam.t / np.linalg.norm(tag2cam.t)
    normal = tag2cam.R[:, 2]
    result: FloatArray = normal - (normal @ ray) * ray
    return result


@dataclass
class _Track:
    """A tag's recent sightings: time, the tilt its better solution votes for, the vote's
    weight; and the written poses (time, tag2cam) for ``smooth``."""

    times: deque[float]
    votes: deque[FloatArray]
    weights: deque[float]
    written: deque[tuple[float, Transform]] = field(default_factory=deque)

    @classmethod
    def empty(cls, window: int) -> _Track:
        return cls(deque(maxlen=window), deque(maxlen=window), deque(maxlen=window))

    def add(self, time_s: float, vote: FloatArray, weight: float) -> None:
        self.times.append(time_s)
        self.votes.append(vote)
        self.weights.append(weight)

    def tilt_at(self, time_s: float) -> FloatArray:
        """The tilt the votes give at ``time_s``: a weighted straight-line fit in time (the
        weighted mean with fewer than 3 sightings, or all at one time)."""
        times = np.array(self.times) - time_s
        votes = np.array(self.votes)
        weights = np.array(self.weights)
        if len(times) < 3 or np.ptp(times) <= 0:
            mean: FloatArray = weights @ votes / weights.sum()
            return mean
        return _line_at_zero(times, votes, weights)


class Tracker:
    """Resolve every tag's pose ambiguity over a sequence of frames.

    Feed it each frame's detections in time order (``update``); it returns them with each
    pose's ``tag2cam`` chosen between the two IPPE solutions by the tag's recent sightings,
    and ``resolved_by`` set to ``"track"``. A pose already resolved by a layout keeps its
    solution (and votes for it with the most weight a sighting has). Detections without a
    pose, and an id seen twice in one frame, pass through unchanged.

    Parameters
    ----------
    max_gap_s : float
        A tag unseen for longer than this (seconds) starts a new track.
    window : int
        Sightings per tag in the line fit (at least 3).
    smooth : float, optional
        Write a constant-velocity fit to the written poses over this many seconds (rotation
        in the tangent space at the newest pose, translation in R^3) instead of the frame's
        own solution: less jitter, no lag at constant velocity, a lag that grows with the
        acceleration (docs/conventions.md, "Tracking"). Off (None) by default.

    Examples
    --------
    >>> tracker = Tracker()
    >>> tracker.update([], time_s=0.0)
    []
    """

    def __init__(
        self, *, max_gap_s: float = 1.0, window: int = WINDOW, smooth: float | None = None
    ) -> None:
        self.max_gap_s = check_number(max_gap_s, "max_gap_s", low=0.0)
        self.window = check_int(window, "window", 3)
        self.smooth = None if smooth is None else check_number(smooth, "smooth", low=0.0)
        self._tracks: dict[tuple[str, int], _Track] = {}
        self._last_time = -math.inf

    def reset(self) -> None:
        """Forget every track (a new sequence)."""
        self._tracks.clear()
        self._last_time = -math.inf

    def update(self, detections: Sequence[Detection], time_s: float) -> list[Detection]:
        """One frame's detections, with each tracked pose resolved.

        Parameters
        ----------
        detections : sequence of Detection
            Everything found in one frame.
        time_s : float
            The frame's time in seconds; not earlier than the previous frame's.

        Returns
        -------
        list of Detection
            In the same order.

        Raises
        ------
        InvalidInputError
            If ``time_s`` is not a finite number or goes back in time.
        """
        time_s = check_number(time_s, "time_s")
        if time_s < self._last_time:
            raise InvalidInputError(
                f"Expected frame times in order, got {time_s:g} s after {self._last_time:g} s."
            )
        self._last_time = time_s
        keys = [(d.family, d.id) for d in detections]
        out = []
        for det, key in zip(detections, keys, strict=True):
            if det.pose is None or keys.count(key) > 1:
                out.append(det)
                continue
            out.append(self._resolve(det, key, time_s))
        return out

    def _resolve(self, det: Detection, key: tuple[str, int], time_s: float) -> Detection:
        pose = det.pose
        assert pose is not None
        track = self._tracks.get(key)
        if track is None or time_s - track.times[-1] > self.max_gap_s:
            track = self._tracks[key] = _Track.empty(self.window)
        take_alternative = False
        by_layout = pose.resolved_by == "layout"
        if pose.alternative is not None:
            tilts = (tilt(pose.tag2cam), tilt(pose.alternative.tag2cam))
            if by_layout:  # the camera solved from several tags: the strongest vote
                track.add(time_s, tilts[0], EVIDENCE_CLIP)
            else:
                evidence = _evidence(det)
                track.add(time_s, tilts[evidence < 0], max(abs(evidence), EVIDENCE_FLOOR))
                expected = track.tilt_at(time_s)
                take_alternative = bool(
                    np.linalg.norm(tilts[1] - expected) < np.linalg.norm(tilts[0] - expected)
                )
        resolved = pose.choose(take_alternative, "layout" if by_layout else "track")
        if self.smooth is not None and self.smooth > 0:
            written = track.written
            if written and angle_between(written[-1][1].R, resolved.tag2cam.R) > _JUMP_RAD:
                written.clear()  # the other side now: do not smooth across the mirror
            written.append((time_s, resolved.tag2cam))
            while written[0][0] < time_s - self.smooth - 1e-9:
                written.popleft()
            fitted = _constant_velocity(written, time_s)
            orientation, agreement = _orientation_of(fitted, pose.tag_size)
            resolved = replace(
                resolved, tag2cam=fitted, orientation=orientation, pnp_agreement_deg=agreement
            )
        return replace(det, pose=resolved)


#: A written rotation this far (radians) from the previous one is the other side of the
#: ambiguity: smoothing starts again.
_JUMP_RAD = math.radians(20.0)


def _evidence(det: Detection) -> float:
    """The sighting's evidence for the chosen solution over the alternative: the
    alternative's excess chi-square (4 corners, at the corners' sigma), clipped to
    +-``EVIDENCE_CLIP``."""
    pose = det.pose
    assert pose is not None
    if pose.alternative is None:
        return 0.0
    sigma = max(_corner_sigma(det), 1e-6)
    excess = 4.0 * (pose.alternative.reprojection_error**2 - pose.reprojection_error**2)
    return float(np.clip(excess / sigma**2, -EVIDENCE_CLIP, EVIDENCE_CLIP))


def _line_at_zero(times: FloatArray, values: FloatArray, weights: FloatArray) -> FloatArray:
    """A weighted least-squares straight line through ``values`` (N, k) at ``times`` (N,),
    evaluated at time 0."""
    root = np.sqrt(weights)[:, None]
    design = np.column_stack([np.ones(len(times)), times]) * root
    coef, *_ = np.linalg.lstsq(design, values * root, rcond=None)
    at: FloatArray = coef[0]
    return at


def _constant_velocity(poses: Sequence[tuple[float, Transform]], time_s: float) -> Transform:
    """A constant-velocity fit to timed poses evaluated at ``time_s``: rotation in the tangent
    space at the newest pose, translation in R^3; the newest pose with fewer than 3."""
    newest = poses[-1][1]
    times = np.array([t for t, _p in poses]) - poses[-1][0]
    if len(poses) < 3 or np.ptp(times) <= 0:
        return newest
    rotvecs = Rotation.from_matrix(np.array([p.R @ newest.R.T for _t, p in poses])).as_rotvec()
    values = np.hstack([rotvecs, np.array([p.t for _t, p in poses])])
    at = _line_at_zero(times - (time_s - poses[-1][0]), values, np.ones(len(poses)))
    R = Rotation.from_rotvec(at[:3]).as_matrix() @ newest.R
    return Transform(R, at[3:])
