"""Pose ambiguity resolved over time: each tag's recent sightings vote (:class:`Tracker`).

A planar tag's corners fit two poses (the IPPE pair) that differ by a mirror of the tag's
*tilt* about the line of sight: with ``n`` the tag's normal and ``v`` the unit ray to its
centre, the tilt ``tau = n - (n . v) v`` of one solution is nearly minus the other's
(:func:`tilt`). A single frame picks the solution with the lower reprojection error; on a far,
near-frontal tag that choice is wrong in 10-20 % of frames, because the corners carry small
biases shared by neighbouring frames. The tracker pools the evidence of the tag's recent
sightings instead:

- every sighting first votes for the tilt of its better solution, weighted by its evidence
  (the alternative's excess chi-square over the chosen pose's at the corners' sigma, clipped
  to ``EVIDENCE_CLIP``): a sighting whose two solutions explain the corners equally well
  hardly counts;
- a curve in time is fitted to the votes of the last ``window`` sightings, and of the later
  ones within ``lag_s`` where the frame is held for them (weighted least squares: a parabola
  where votes lie on both sides of the frame, else a straight line), so that a tag turning
  through frontal, whose tilt passes through zero and changes sign, is followed rather than
  averaged away;
- then, ``REVOTE_PASSES`` times, every sighting short of decisive evidence (``EVIDENCE_CLIP``)
  votes again for whichever of its two tilts is nearer the curve, and the curve is fitted
  again to these votes with equal weights: the evidence only starts the fit, the shape of the
  tag's motion decides it;
- the written solution is the one whose tilt is nearer the curve at the frame's time.

A run of frames whose corners favour the wrong solution is biased together (their evidence
nearly as strong as their neighbours'), so it is the curve through the sightings around it, not
the run's own evidence, that outvotes it; no state but the window is kept, so a wrong choice
cannot lock in. Every sighting is kept, whatever its ambiguity, and its ``resolved_by``
becomes ``"track"``. A tag unseen for longer than ``max_gap_s`` starts a new track when it
comes back. With ``smooth`` (seconds), the written pose is a constant-velocity fit to the
written poses over that window, evaluated at the frame's time (docs/conventions.md,
"Tracking").
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from posekit.detection import Detection
from posekit.errors import InvalidInputError
from posekit.orientation import angle_between
from posekit.pose import _corner_sigma, _orientation_of
from posekit.transform import Transform
from posekit.validation import FloatArray, check_int, check_number

__all__ = [
    "EVIDENCE_CLIP",
    "EVIDENCE_FLOOR",
    "LAG_S",
    "REVOTE_PASSES",
    "WINDOW",
    "Resolved",
    "Tracker",
    "tilt",
    "track_sequence",
]

#: One sighting's evidence (chi-square units) is clipped to this: a frame can tell the two
#: solutions apart, but not outvote its neighbours on its own.
EVIDENCE_CLIP = 25.0
#: The least weight a vote has (a sighting whose solutions explain the corners equally well).
EVIDENCE_FLOOR = 1e-3
#: Sightings per tag in the line fit. Measured on rendered drift sequences (far, near-frontal
#: tags at 30 frames/s): 20 sightings leave 3.5 % of frames wrong, 40 leave 2.3 %, 80 leave 2.5 %.
WINDOW = 40
#: How long ``posekit track`` holds a recorded frame for later sightings to vote (seconds).
#: Measured on 13 rendered drift sequences (far, near-frontal tags, 300 frames at 30 frames/s;
#: wrong after frame 10, of which costing over 1 deg of rotation error): at once (lag 0)
#: 3.3 % (1.9 %); lag 0.5 s 2.0 % (0.42 %); lag 1.5 s, with the parabola, 1.8 % (0.34 %).
LAG_S = 1.5
#: Votes needed on each side of a frame for the fit to be a parabola rather than a line.
BRACKET = 5
#: Times the sightings vote again for their tilt nearer the fitted curve (0: the evidence
#: alone decides). Measured on the detections of 5 rendered drift sequences (seeds 11-15 as
#: bench/track.py renders them; lag 1.5 s): wrong after frame 10 1.17 % with none, 0.41 %
#: with 1, 0.34 % with 3 or 5.
REVOTE_PASSES = 3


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
    """A tag's sightings: for each, its time, the tilt its better solution votes for, the
    other solution's tilt (the same where the vote is fixed) and the vote's weight, numbered
    from ``first``, the oldest kept; and the written poses (time, tag2cam) for ``smooth``."""

    times: list[float] = field(default_factory=list)
    votes: list[FloatArray] = field(default_factory=list)
    others: list[FloatArray] = field(default_factory=list)
    weights: list[float] = field(default_factory=list)
    first: int = 0
    written: deque[tuple[float, Transform]] = field(default_factory=deque)

    def add(
        self, time_s: float, vote: FloatArray, weight: float, other: FloatArray | None = None
    ) -> int:
        """Add a vote, and the tilt it may change to (none: the vote is fixed); return its
        number. A vote of weight :data:`EVIDENCE_CLIP` or more is fixed too."""
        self.times.append(time_s)
        self.votes.append(vote)
        self.others.append(vote if other is None or weight >= EVIDENCE_CLIP else other)
        self.weights.append(weight)
        return self.first + len(self.times) - 1

    def tilt_at(
        self, number: int, window: int, lag_s: float, passes: int = REVOTE_PASSES
    ) -> FloatArray:
        """The tilt the votes give at vote ``number``'s time: a weighted fit in time to the
        ``window`` votes up to it and to the later ones within ``lag_s``; a parabola where
        :data:`BRACKET` votes lie on each side, else a straight line (the weighted mean with
        fewer than 3 votes, or all at one time). Then ``passes`` times, each vote moves to
        whichever of its two tilts is nearer the curve and the curve is fitted again to the
        votes with equal weights."""
        at = number - self.first
        time_s = self.times[at]
        stop = at + 1
        while stop < len(self.times) and self.times[stop] <= time_s + lag_s + 1e-9:
            stop += 1
        begin = max(0, at + 1 - window)
        times = np.array(self.times[begin:stop]) - time_s
        votes = np.array(self.votes[begin:stop])
        weights = np.array(self.weights[begin:stop])
        if len(times) < 3 or np.ptp(times) <= 0:
            mean: FloatArray = weights @ votes / weights.sum()
            return mean
        # Bracketed by later votes, a parabola follows a tilt that turns; a line extrapolates
        # more safely past the newest vote.
        later = stop - at - 1
        degree = 2 if later >= BRACKET and at - begin >= BRACKET else 1
        design = np.column_stack([times**k for k in range(degree + 1)])
        coef = _weighted_lstsq(design, votes, weights)
        if passes:
            others = np.array(self.others[begin:stop])
            both = np.stack([votes, others])
            equal = np.ones(len(times))
            for _ in range(passes):
                curve = design @ coef
                nearer = np.linalg.norm(others - curve, axis=1) < np.linalg.norm(
                    votes - curve, axis=1
                )
                coef = _weighted_lstsq(
                    design, both[nearer.astype(int), np.arange(len(times))], equal
                )
        at_zero: FloatArray = coef[0]
        return at_zero

    def forget_before(self, number: int) -> None:
        """Drop the votes numbered below ``number``."""
        drop = max(0, min(number - self.first, len(self.times)))
        del self.times[:drop], self.votes[:drop], self.others[:drop], self.weights[:drop]
        self.first += drop


class Resolved(NamedTuple):
    """A frame the tracker has resolved: its time, its detections (in the order given) and the
    item pushed with it."""

    time_s: float
    detections: list[Detection]
    item: Any


@dataclass
class _Pending:
    """A frame waiting for later sightings: per detection, its track and vote number (None
    where the tracker leaves the detection as it is)."""

    time_s: float
    detections: list[Detection]
    item: Any
    votes: list[tuple[_Track, int] | None]


class Tracker:
    """Resolve every tag's pose ambiguity over a sequence of frames.

    Feed it each frame's detections in time order; it returns them with each pose's
    ``tag2cam`` chosen between the two IPPE solutions by the tag's sightings, and
    ``resolved_by`` set to ``"track"``. A pose already resolved by a layout keeps its
    solution (and votes for it with the most weight a sighting has). Detections without a
    pose, and an id seen twice in one frame, pass through unchanged.

    Two ways to feed it:

    - ``update(detections, time_s)`` resolves the frame at once, from the sightings up to it
      (a live source that cannot wait);
    - ``push(detections, time_s, item)`` holds the frame until ``lag_s`` seconds of later
      frames have voted too, and returns the frames that are ready (with the ``item`` given
      with each, such as the image); ``flush()`` returns the rest at the end. Later sightings
      leave about a fifth of the wrong choices on far, near-frontal tags
      (docs/conventions.md, "Tracking").

    Parameters
    ----------
    max_gap_s : float
        A tag unseen for longer than this (seconds) starts a new track.
    window : int
        Sightings per tag up to the frame in the line fit (at least 3).
    lag_s : float
        How long ``push`` holds a frame for later sightings (seconds; 0 resolves at once).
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
    >>> tracker = Tracker(lag_s=0.5)
    >>> tracker.push([], time_s=0.0, item="frame 0")
    []
    >>> [r.item for r in tracker.push([], time_s=0.5, item="frame 1")]
    ['frame 0']
    >>> [r.item for r in tracker.flush()]
    ['frame 1']
    """

    def __init__(
        self,
        *,
        max_gap_s: float = 1.0,
        window: int = WINDOW,
        lag_s: float = 0.0,
        smooth: float | None = None,
    ) -> None:
        self.max_gap_s = check_number(max_gap_s, "max_gap_s", low=0.0)
        self.window = check_int(window, "window", 3)
        self.lag_s = check_number(lag_s, "lag_s", low=0.0)
        self.smooth = None if smooth is None else check_number(smooth, "smooth", low=0.0)
        self._tracks: dict[tuple[str, int], _Track] = {}
        self._pending: deque[_Pending] = deque()
        self._last_time = -math.inf

    def reset(self) -> None:
        """Forget every track and every held frame (a new sequence)."""
        self._tracks.clear()
        self._pending.clear()
        self._last_time = -math.inf

    def update(self, detections: Sequence[Detection], time_s: float) -> list[Detection]:
        """One frame's detections, resolved at once from the sightings up to this frame.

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
        self._add(detections, time_s, None)
        return self.flush()[-1].detections

    def push(
        self, detections: Sequence[Detection], time_s: float, item: Any = None
    ) -> list[Resolved]:
        """Add a frame; return the frames now ``lag_s`` or more older than it, resolved.

        Parameters
        ----------
        detections : sequence of Detection
            Everything found in one frame.
        time_s : float
            The frame's time in seconds; not earlier than the previous frame's.
        item : object, optional
            Anything to come back with the frame (its image, its source).

        Returns
        -------
        list of Resolved
            The frames released, oldest first (none while the newest is within ``lag_s``).

        Raises
        ------
        InvalidInputError
            If ``time_s`` is not a finite number or goes back in time.
        """
        self._add(detections, time_s, item)
        ready = []
        while self._pending and self._pending[0].time_s <= time_s - self.lag_s + 1e-9:
            ready.append(self._release(self._pending.popleft()))
        return ready

    def flush(self) -> list[Resolved]:
        """The frames still held, resolved from the sightings there are (the end of input).

        Returns
        -------
        list of Resolved
            Oldest first.
        """
        return [self._release(self._pending.popleft()) for _ in range(len(self._pending))]

    def _add(self, detections: Sequence[Detection], time_s: float, item: Any) -> None:
        time_s = check_number(time_s, "time_s")
        if time_s < self._last_time:
            raise InvalidInputError(
                f"Expected frame times in order, got {time_s:g} s after {self._last_time:g} s."
            )
        self._last_time = time_s
        keys = [(d.family, d.id) for d in detections]
        votes: list[tuple[_Track, int] | None] = []
        for det, key in zip(detections, keys, strict=True):
            pose = det.pose
            if pose is None or keys.count(key) > 1:
                votes.append(None)
                continue
            track = self._tracks.get(key)
            if track is None or time_s - track.times[-1] > self.max_gap_s:
                track = self._tracks[key] = _Track()
            if pose.alternative is None or pose.resolved_by == "layout":
                # one solution, or the camera solved from several tags: the strongest vote
                number = track.add(time_s, tilt(pose.tag2cam), EVIDENCE_CLIP)
            else:
                evidence = _evidence(det)
                better, worse = pose.tag2cam, pose.alternative.tag2cam
                if evidence < 0:
                    better, worse = worse, better
                weight = max(abs(evidence), EVIDENCE_FLOOR)
                number = track.add(time_s, tilt(better), weight, tilt(worse))
            votes.append((track, number))
        self._pending.append(_Pending(time_s, list(detections), item, votes))

    def _release(self, frame: _Pending) -> Resolved:
        out = []
        for det, vote in zip(frame.detections, frame.votes, strict=True):
            out.append(det if vote is None else self._resolve(det, *vote))
        return Resolved(frame.time_s, out, frame.item)

    def _resolve(self, det: Detection, track: _Track, number: int) -> Detection:
        pose = det.pose
        assert pose is not None
        time_s = track.times[number - track.first]
        take_alternative = False
        by_layout = pose.resolved_by == "layout"
        if pose.alternative is not None and not by_layout:
            expected = track.tilt_at(number, self.window, self.lag_s)
            take_alternative = bool(
                np.linalg.norm(tilt(pose.alternative.tag2cam) - expected)
                < np.linalg.norm(tilt(pose.tag2cam) - expected)
            )
        track.forget_before(number + 2 - self.window)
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


def track_sequence(
    frames: Iterable[tuple[float, Sequence[Detection]]], **options: Any
) -> list[list[Detection]]:
    """Every frame of a recorded sequence resolved by one :class:`Tracker`, later sightings
    voting as its ``lag_s`` allows.

    Parameters
    ----------
    frames : iterable of (float, sequence of Detection)
        Each frame's time (seconds) and detections, in time order.
    **options
        The tracker's parameters (``lag_s``, ``window``, ``max_gap_s``, ``smooth``).

    Returns
    -------
    list of list of Detection
        Per frame, in the order given.
    """
    tracker = Tracker(**options)
    out: list[list[Detection]] = []
    for time_s, detections in frames:
        out.extend(r.detections for r in tracker.push(detections, time_s))
    out.extend(r.detections for r in tracker.flush())
    return out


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


def _weighted_lstsq(design: FloatArray, values: FloatArray, weights: FloatArray) -> FloatArray:
    """The weighted least-squares coefficients (P, k) of ``design`` (N, P) for ``values``
    (N, k)."""
    root = np.sqrt(weights)[:, None]
    coef, *_ = np.linalg.lstsq(design * root, values * root, rcond=None)
    result: FloatArray = coef.astype(np.float64, copy=False)
    return result


def _fit_at_zero(
    times: FloatArray, values: FloatArray, weights: FloatArray, degree: int = 1
) -> FloatArray:
    """A weighted least-squares polynomial in time (a straight line by default) through
    ``values`` (N, k) at ``times`` (N,), evaluated at time 0."""
    design = np.column_stack([times**k for k in range(degree + 1)])
    at: FloatArray = _weighted_lstsq(design, values, weights)[0]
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
    at = _fit_at_zero(times - (time_s - poses[-1][0]), values, np.ones(len(poses)))
    R = Rotation.from_rotvec(at[:3]).as_matrix() @ newest.R
    return Transform(R, at[3:])
