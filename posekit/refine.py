"""Sub-pixel corner refinement by fitting a blurred step edge to each side of each tag.

For every side of every tag, the pixels in a band around the detector's line are fitted, by
damped Gauss-Newton on their own intensities (no interpolation), with the model

    I(x) = A + B * (Phi(z) + w * Phi(-z - depth / s)) + C * Phi(z - reach / s),
    z = (n . x - rho) / s

a straight step from level A (the black border) to A + B (the white quiet zone), blurred by a
Gaussian of width s (Phi the normal CDF); A and B vary linearly along the side. Each side is
fitted with its own A and B first; then all four again with the tag's, a plane each over the
image through all four sides' (``POOL_LEVELS``), which a side's line no longer trades
against. When the
decoded tag's cells are known (``posekit.families.printed_cells``) the model also holds the
steps its neighbours put in the band, which a small tag's band cannot avoid:

- ``w``: where the data cell just inside the border is white (blurred along the side), the
  step back up to white one border ``depth`` inside the line;
- the quiet zone's outer edge ``reach`` out of the line, to a level ``C`` fitted per side
  (0 where the paper stays white; the background, or a neighbouring tag, otherwise).

Without them, white data cells pull a small tag's fitted sides inwards and a dark background
outwards; with them the fit works down to cells of ``MIN_CELL_PX_KNOWN`` px (3.5 px
otherwise). The cells' places along a side come through the tag's homography where a tilted
tag's perspective or shear moves them (``PERSPECTIVE_CELLS``). The corners are the
intersections of neighbouring lines. The band is kept narrower than one cell of the tag
and than the border is deep across the side (which a tilted tag foreshortens), and it stops
short of the corners, where the neighbouring side blurs in; at a steep view's acute and
obtuse corners (``ACUTE_COS``) it keeps as far from the neighbouring side's line. The
neighbours' steps are modelled for cells under ``MODEL_CELL_PX``; above it they lie past
the band.
With lens distortion the pixel coordinates are undistorted first, so the sides are straight
where they are fitted. A pixel at its image's limit (0 or 255 in 8 bits) is censored, not
measured (Tobit's likelihood; in a JPEG, of the light the sensor clipped plus the
rounding), so a white brighter than the sensor does not flatten the step and move the
line. All sides of all tags in an image are fitted together, vectorised.

Sharpening: a camera that sharpens its images (an unsharp mask, ``image + a (image -
blurred)``) puts a halo on both sides of every step, which the model then holds
(:class:`_Sharpening`): each step ``Phi(w)`` above becomes ``(1 + a) Phi(w) - a Phi(r w)``.
The amount ``a`` is found for each image on two of its tags (:func:`_image_sharpening`), and
an image found sharpened has its sides fitted with it; one found not has the plain fit.
``Detector(sharpening=...)`` gives the amount instead, or 0 to look for none.

Everything is in OpenCV's pixel convention (``docs/conventions.md``).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt
from scipy.special import log_ndtr, ndtr, ndtri

from posekit.camera import Camera, corners_jacobian
from posekit.errors import InvalidInputError
from posekit.jpeg import _BLOCK_DCT, Quantisation, dct_blocks
from posekit.validation import FloatArray

__all__ = [
    "EdgeFit",
    "refine_corners",
    "refine_quads",
    "refine_quads_many",
    "square_homographies",
    "straighten_corners",
]

_F = np.float32
Float32Array = npt.NDArray[np.float32]
_ITERATIONS = 6
#: Iterations of a side with pixels at its image's limit in a JPEG (:func:`_censored`): past
#: the limit the model's white has no derivative, and the fit walks along the valley of
#: white level and edge width for longer (on the ``photo`` renders, 6 iterations left 5 of 46
#: tags more than 0.001 px from where 60 would, 12 left 1).
_CENSORED_ITERATIONS = 12
#: The fit starts from levels measured this far (pixels) from the detector's line, and from
#: this edge width.
_LEVEL_CLEARANCE_PX = 1.0
_BLUR_START_PX = 0.8
#: Pixels per block of the fit's padded layout (one edge per block).
_BLOCK = 64
#: A side stops when its line moves less than this over its band (pixels). Against a 2e-4 px
#: stop, the corners of the pipeline bench's 800 tags moved by 3e-7 px (median), 6.2e-4 px at
#: most; at 3e-3 px a side stopping on its own is up to 3e-3 px off.
_TOLERANCE_PX = 5e-4
#: Smallest cell (pixels) whose sides are fitted when the tag's cells are not known: below it
#: the band cannot avoid the data bits.
MIN_CELL_PX = 3.5
#: The same for tags whose cells are known, so that the fit models the data cells and the
#: quiet zone's edge. Since the cells are modelled up to ``MODEL_CELL_PX`` and every band
#: stays within the border, the fit beats the detector's corners well below the 2.8 px this
#: was: on renders blurred before the pixels integrate (noise 3, tilt up to 30 deg), corners
#: of 2.3-2.7 px cells 0.026-0.060 px off fitted, 0.09-0.15 px left to the detector. From 2.8
#: to 2.4 px the `far` regression set's corner median fell from 0.026 to 0.022 px, its p95
#: from 0.225 to 0.161 px, its range p95 from 0.60 to 0.37 %. At 2.0 px the `far` figures
#: gain more (corner p95 0.074 px), but ``refine="template"``, which starts from these
#: corners, moves by more than its thresholds' margins on the tags of 2.0-2.4 px cells (its
#: pixels are chosen by its start): up on some seeds, down on others, not a bias.
MIN_CELL_PX_KNOWN = 2.4
#: Tags whose cells are known are fitted with them modelled below this cell size (pixels):
#: the band reaches 3 px at most, so from here on the data cells' and the quiet zone's steps
#: lie more than three blur widths (0.8-1 px) past it. Between 3.5 and 6 px the plain step
#: left them in the band's edge: on noise-free renders (cells 3.6-4.5 px, tilt up to 30 deg)
#: corners 0.014-0.024 px off and 0.003-0.008 px inward, against 0.008-0.014 px and
#: 0.0015-0.004 px modelled.
MODEL_CELL_PX = 6.0
#: At a corner whose sides meet at an angle with ``|cos| >= ACUTE_COS`` (sharper than 60 or
#: blunter than 120 degrees: a steep view's), each side's band also keeps its margin from the
#: neighbouring side's line, whose blurred step reaches further along the side than the
#: margin there. On `oblique` (tilt 60-80 deg) noise-free renders the sides' ends were
#: 0.082 px RMS off each other's truth, 0.017 px kept clear; the regression set's range p95
#: fell from 0.24 to 0.040 % and `fisheye`'s from 0.17 to 0.054 %. At every corner (0) or
#: from 0.25, the milder views' bands lost pixels for no gain: `standard`'s range median
#: rose from 0.0065 to 0.0080 %, `tag16h5`'s range p95 from 0.079 to 0.090-0.095 %.
ACUTE_COS = 0.5
#: Tags whose cells are modelled: where a pixel's place along its side and its place on the
#: tag (through the tag's homography) put it more than this many cells apart, the cells'
#: steps are placed by the homography (:func:`_known_steps`).
PERSPECTIVE_CELLS = 0.3
#: A tag's four sides share its black level and its step to white, each a plane over the
#: image (a light gradient): each side is fitted once with its own levels, and again with
#: the tag's, the planes that fit all four sides' levels best (:func:`_pooled_levels`). A
#: side's own levels trade off against its line where its band is narrow: on the `small`
#: renders holding them known would leave 0.63 of the line's noise. Pooled, on the
#: regression sets, corner medians fell by 10-30 % on every preset (`small` 0.059 to 0.042 px,
#: `standard` 0.0118 to 0.0108) and rotation medians by 10-50 % (`standard` 0.028 to 0.019
#: deg); the shared levels' error moves the four sides together, and the corner covariance
#: says so (:func:`_corner_covariance`).
POOL_LEVELS = True
#: Whether the edge width follows the lens's stretch over each band (:func:`_stretch_model`).
STRETCH_BLUR = True
#: Largest corner move accepted from a fit (pixels). The detectors are better than this, but
#: at the rim of a fisheye image (straight lines in a curved image) only just.
MAX_SHIFT_PX = 2.0
#: Fitted edge width s must lie in this range (pixels) for a side to count as fitted. A
#: camera's sharpening makes edges narrower than the pixels' own 0.29 px: on the OpenCV ChArUco
#: photos they fit 0.06-0.17 px wide (tests/test_realdata.py); no render fits under 0.1.
_BLUR_RANGE = (0.05, 3.0)
_MIN_PIXELS = 12
#: Columns (or rows) sampled along one side at most; longer sides are strided.
_MAX_STEPS = 100


@dataclass(frozen=True)
class EdgeFit:
    """Result of refining one quadrilateral."""

    corners: FloatArray  # (4, 2) refined corners, or the input corners when ok is False
    ok: bool
    #: (4,) fitted edge widths s in pixels, and step heights B; NaN for a tag whose cells are
    #: too small to fit (under MIN_CELL_PX, or MIN_CELL_PX_KNOWN with its cells given)
    blur: FloatArray
    contrast: FloatArray
    shift: float  # largest corner move in pixels
    #: (8, 8) covariance of (x0, y0, ..., x3, y3) in image pixels^2, from the fits' residuals;
    #: None when ok is False.
    covariance: FloatArray | None = None
    #: The unsharp mask amount its image's sides were fitted with (0: none; the image's
    #: camera's sharpening, ``refine_quads_many``).
    sharpening: float = 0.0


class _Band(NamedTuple):
    """The pixels of a band around each of E segments, flat over all P pixels."""

    coords: FloatArray  # (P, 2) ideal coordinates
    values: FloatArray  # (P,) intensities
    edge: npt.NDArray[np.intp]  # (P,) the segment of each pixel, sorted
    tau: FloatArray  # (P,) position along the segment, -1 at p to 1 at q
    #: (M, 2) pairs of pixels of one segment that are image neighbours (across the line
    #: within a run, or along it between runs; ``_neighbour_pairs``).
    neighbours: npt.NDArray[np.intp]
    #: (P,) +1 where a pixel is at its image's brightest value, -1 at its darkest, else 0;
    #: None where no pixel is (:data:`_CLIPPED_AT`).
    clipped: npt.NDArray[np.int8] | None = None
    #: (P, 2) each pixel's column and row in its image (its JPEG block, :func:`_jpeg_lines`).
    at: npt.NDArray[np.intp] | None = None
    #: (P, 2) the darkest and brightest values of each pixel's image, where ``clipped`` is.
    limits: FloatArray | None = None


def _band(
    grays: Sequence[npt.NDArray[np.generic]],
    image: npt.NDArray[np.intp],
    p: FloatArray,
    q: FloatArray,
    width: FloatArray,
    margin: FloatArray,
    camera: Camera | None,
    ends: FloatArray,
) -> _Band:
    """Pixels near each segment p_e q_e (E segments, ideal coordinates) of image ``image[e]``.

    Pixels are enumerated in the image along the segment's major axis, a run of rows (or
    columns) across the line per step; the steps of all segments are laid end to end, so no
    segment is padded to another's length. Segments come grouped by image. A pixel is kept
    within ``width`` of the line, ``margin`` or more from both ends along it and from both
    lines ``ends`` (E, 2, 3), the neighbouring sides' at p and at q as ``(nx, ny, c)`` with
    ``n . x = c`` and n a unit vector: near a tag's acute corner, as a steep view makes
    them, the neighbouring side's blurred step reaches further along the segment than
    ``margin``. Returns, flat over all usable pixels P, their ideal coordinates (P, 2),
    intensities (P,), segment index (P,), sorted, and position along the segment (P,), -1 at
    p to 1 at q.
    """
    n = len(p)
    if camera is not None:
        pq = camera.distort_points(np.concatenate([p, q]))
        p_img, q_img = pq[:n], pq[n:]
    else:
        p_img, q_img = p, q
    delta = q_img - p_img
    horizontal = np.abs(delta[:, 0]) >= np.abs(delta[:, 1])
    major = np.where(horizontal, 0, 1)
    rows = np.arange(n)
    a_p, a_q = p_img[rows, major], q_img[rows, major]
    b_p, b_q = p_img[rows, 1 - major], q_img[rows, 1 - major]
    a_lo = np.ceil(np.minimum(a_p, a_q))
    span = np.floor(np.maximum(a_p, a_q)) - a_lo + 1
    stride = np.maximum(1.0, np.ceil(span / _MAX_STEPS))
    count = np.maximum(np.ceil(span / stride), 0).astype(np.intp)
    # Steps: (segment, position along it), laid end to end over all segments.
    step_edge = np.repeat(rows, count)
    step = np.arange(len(step_edge)) - np.repeat(np.cumsum(count) - count, count)
    a = a_lo[step_edge] + step * stride[step_edge]
    slope = (b_q - b_p) / np.where(a_q == a_p, 1.0, a_q - a_p)
    b_line = np.round(b_p[step_edge] + (a - a_p[step_edge]) * slope[step_edge])
    # Pixels: a run across the line per step (S, K), wide enough for the widest band at 45
    # degrees (with a lens the run is in image pixels, the width in ideal ones: as wide).
    half = int(np.ceil(width.max() * np.sqrt(2.0))) + 1
    offset = np.arange(-half, half + 1, dtype=np.float64)
    across = b_line[:, None] + offset  # (S, K)
    along_run = np.broadcast_to(a[:, None], across.shape)
    flip = horizontal[step_edge][:, None]
    x = np.where(flip, along_run, across)
    y = np.where(flip, across, along_run)
    sizes = np.array([g.shape[:2] for g in grays], dtype=np.intp)  # (rows, columns)
    if (sizes == sizes[0]).all():  # one camera: one size
        h, w = sizes[0]
    else:
        h = sizes[image, 0][step_edge][:, None]
        w = sizes[image, 1][step_edge][:, None]
    inside: npt.NDArray[np.bool_] | bool
    if (
        camera is None
        and x.min() >= 0
        and y.min() >= 0
        and (x <= w - 1).all()
        and (y <= h - 1).all()
    ):
        inside = True  # every band well inside its image
    else:
        inside = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    flat = y * w + x  # the pixel's index in its image, where inside
    column, row = x, y  # image pixels (x, y become ideal coordinates with a lens)
    along = q - p
    length = np.sqrt((along * along).sum(-1))
    ux, uy = (along / length[:, None]).T
    if camera is None:
        # Linear along each run: distance and position at its centre pixel (offset 0), plus
        # the offset times their rates along the run (along y for a horizontal segment).
        run_x, run_y = (~horizontal).astype(np.float64), horizontal.astype(np.float64)
        centre_x = np.where(horizontal[step_edge], a, b_line) - p[step_edge, 0]
        centre_y = np.where(horizontal[step_edge], b_line, a) - p[step_edge, 1]
        e_ux, e_uy, e_length = ux[step_edge], uy[step_edge], length[step_edge]
        rate_dist = (run_x * uy - run_y * ux)[step_edge][:, None]
        rate_tau = ((run_x * ux + run_y * uy) / length)[step_edge][:, None]
        dist = (centre_x * e_uy - centre_y * e_ux)[:, None] + offset * rate_dist
        tau = ((centre_x * e_ux + centre_y * e_uy) / e_length)[:, None] + offset * rate_tau
    else:
        ideal = camera.undistort_points(np.stack([x[inside], y[inside]], -1))
        x = np.zeros_like(x)
        y = np.zeros_like(y)
        x[inside], y[inside] = ideal[:, 0], ideal[:, 1]
        rel_x = x - p[step_edge, 0][:, None]
        rel_y = y - p[step_edge, 1][:, None]
        dist = rel_x * uy[step_edge][:, None] - rel_y * ux[step_edge][:, None]
        tau = (rel_x * ux[step_edge][:, None] + rel_y * uy[step_edge][:, None]) / length[step_edge][
            :, None
        ]
    lo = (margin / length)[step_edge][:, None]
    keep = inside & (np.abs(dist) <= width[step_edge][:, None]) & (tau >= lo) & (tau <= 1.0 - lo)
    # x, y are ideal coordinates here (with a lens, undistorted above). Only the runs of
    # segments with a neighbour's line in reach (a steep corner's) are measured against it.
    for end in range(2):
        rows = np.flatnonzero(np.isfinite(ends[step_edge, end, 2]))
        if len(rows):
            line = ends[step_edge[rows], end]
            distance = np.abs(x[rows] * line[:, :1] + y[rows] * line[:, 1:2] - line[:, 2:])
            keep[rows] &= distance >= margin[step_edge[rows]][:, None]
    flat = flat[keep].astype(np.intp)
    edge = np.broadcast_to(step_edge[:, None], keep.shape)[keep]
    values = np.empty(len(edge))
    clipped = np.zeros(len(edge), dtype=np.int8)
    limits = np.zeros((len(edge), 2))
    # The segments of one image are consecutive, so are their pixels.
    bounds = np.searchsorted(image[edge], np.arange(len(grays) + 1))
    for i, gray in enumerate(grays):
        part = slice(bounds[i], bounds[i + 1])
        values[part] = gray.reshape(-1)[flat[part]]
        limit = _CLIPPED_AT.get(gray.dtype)
        if limit is not None:
            clipped[part] = (values[part] >= limit[1]).astype(np.int8)
            clipped[part] -= values[part] <= limit[0]
            limits[part] = limit
    coords, tau = np.stack([x[keep], y[keep]], -1), 2.0 * tau[keep] - 1.0
    neighbours = _neighbour_pairs(keep, step_edge, stride, b_line)
    at = np.stack([column[keep], row[keep]], -1).astype(np.intp)
    if not clipped.any():
        return _Band(coords, values, edge, tau, neighbours, None, at)
    return _Band(coords, values, edge, tau, neighbours, clipped, at, limits)


def _neighbour_pairs(
    keep: npt.NDArray[np.bool_],
    step_edge: npt.NDArray[np.intp],
    stride: FloatArray,
    b_line: FloatArray,
) -> npt.NDArray[np.intp]:
    """(M, 2) the kept pixels (their places in the flat band) of ``_band``'s runs ``keep``
    (S, K) that are image neighbours: next in a run (across the line), and in the next run
    of the same segment at the same place across (along the line, where runs are a pixel
    apart)."""
    n_steps, width = keep.shape
    kept = np.flatnonzero(keep)  # each band pixel's place in the runs, ascending
    index = np.full(keep.size, -1, dtype=np.intp)
    index[kept] = np.arange(len(kept))
    step, k = np.divmod(kept, width)
    # Across: the next place in the same run.
    nxt = np.flatnonzero((np.diff(kept) == 1) & (k[:-1] < width - 1))
    across = np.stack([nxt, nxt + 1], -1)
    # Along: run s + 1's pixel beside run s's k-th is its (k + b_s - b_{s+1})-th.
    last = step < n_steps - 1
    mine = np.flatnonzero(last)
    s_mine = step[mine]
    beside = k[mine] + (b_line[s_mine] - b_line[s_mine + 1]).astype(np.intp)
    ok = (
        (step_edge[s_mine + 1] == step_edge[s_mine])
        & (stride[step_edge[s_mine]] == 1.0)
        & (beside >= 0)
        & (beside < width)
    )
    mine, target = mine[ok], (s_mine[ok] + 1) * width + beside[ok]
    theirs = index[target]
    along = np.stack([mine[theirs >= 0], theirs[theirs >= 0]], -1)
    return np.concatenate([across, along])


#: The values an image of each integer type clips its light to (its darkest and brightest).
#: A pixel there says only that the light was at least (at most) that: the fit clips its
#: model there too (:func:`_evaluate`).
_CLIPPED_AT = {np.dtype(np.uint8): (0.0, 255.0), np.dtype(np.uint16): (0.0, 65535.0)}


def _gauss_cdf(z: Float32Array) -> Float32Array:
    """The standard normal CDF to within 1.8e-4 (the tanh form), 3x faster than ``ndtr``.

    At a contrast of 200 grey levels the difference is under 0.04 of a level, far below image
    noise; the model is symmetric, so the fitted edge position is not biased by it.
    """
    t = z * z
    t *= _F(0.0356774081)
    t += _F(0.7978845608)
    t *= z
    np.tanh(t, out=t)
    t *= _F(0.5)
    t += _F(0.5)
    return t


def _gauss_pdf(z: Float32Array, cdf: Float32Array) -> Float32Array:
    """The derivative of :func:`_gauss_cdf` at ``z``, given its value there: the exact
    Jacobian of the fitted model (no separate ``exp``)."""
    out: Float32Array = _F(1.0) - cdf
    out *= cdf
    t = z * z
    t *= _F(2.0 * 3.0 * 0.0356774081)
    t += _F(2.0 * 0.7978845608)
    out *= t
    return out


class _Layout(NamedTuple):
    """Pixels of E edges laid out in blocks of ``_BLOCK``, each block of one edge, so that the
    normal equations are one batched matrix product per iteration (padding wastes little)."""

    counts: npt.NDArray[np.intp]  # (E,) pixels per edge
    blocks: npt.NDArray[np.intp]  # (E,) blocks per edge, at least one
    first_block: npt.NDArray[np.intp]  # (E,)
    first_pixel: npt.NDArray[np.intp]  # (E,) in the flat pixel order
    owner: npt.NDArray[np.intp]  # (n_blocks,) the edge of each block
    dest: npt.NDArray[np.intp]  # (P,) each pixel's place in the padded arrays

    @classmethod
    def of(cls, edge: npt.NDArray[np.intp], n_edges: int) -> _Layout:
        counts = np.bincount(edge, minlength=n_edges)
        blocks = np.maximum(-(-counts // _BLOCK), 1)
        first_block = np.concatenate([[0], np.cumsum(blocks)[:-1]])
        first_pixel = np.concatenate([[0], np.cumsum(counts)[:-1]])
        within = np.arange(len(edge)) - first_pixel[edge]
        dest = first_block[edge] * _BLOCK + within
        owner = np.repeat(np.arange(n_edges), blocks)
        return cls(counts, blocks, first_block, first_pixel, owner, dest)

    def per_edge(self, x: npt.NDArray[np.generic]) -> FloatArray:
        """Sums over each edge's pixels of per-pixel rows ``x`` (P, k); 0 for no pixels."""
        rows = np.concatenate([x.astype(np.float64), np.zeros((1, x.shape[1]))])
        out: FloatArray = np.add.reduceat(rows, self.first_pixel, axis=0)
        out[self.counts == 0] = 0.0
        return out

    def padded(self, *columns: FloatArray) -> Float32Array:
        """(1 + k, n_blocks, _BLOCK) float32: a mask of real pixels, then each column."""
        out = np.zeros((1 + len(columns), len(self.owner) * _BLOCK), np.float32)
        out[0, self.dest] = 1.0
        for k, x in enumerate(columns, start=1):
            out[k, self.dest] = x
        return out.reshape(1 + len(columns), len(self.owner), _BLOCK)


class _Pixels(NamedTuple):
    """The per-pixel arrays of the edges still being fitted, padded to blocks, float32."""

    mask: Float32Array
    values: Float32Array
    tau: Float32Array
    x: Float32Array  # about each band's mean point
    y: Float32Array
    #: The steps the tags' own cells put in the bands; None when no tag in the fit has them
    #: modelled (the plain step, at the plain step's cost).
    near: _Neighbours | None
    #: The edge width at each pixel over the side's ``s`` (the lens's stretch there over its
    #: stretch at the side's middle, :func:`_stretch_model`); None without lens distortion.
    widen: Float32Array | None = None
    #: The sides with pixels at their image's limit, fitted as censored there
    #: (:class:`_Censored`); None when no side has any.
    censored: _Censored | None = None
    #: The camera's sharpening of the edges (:class:`_Sharpening`); None for none.
    sharpening: _Sharpening | None = None

    def take(self, blocks: npt.NDArray[np.bool_]) -> _Pixels:
        near = None if self.near is None else _Neighbours(*(a[blocks] for a in self.near))
        censored = None if self.censored is None else self.censored.take(blocks)
        sharpening = None
        if self.sharpening is not None:
            sharpening = _Sharpening(*(a[blocks] for a in self.sharpening))
        return _Pixels(
            self.mask[blocks],
            self.values[blocks],
            self.tau[blocks],
            self.x[blocks],
            self.y[blocks],
            near,
            None if self.widen is None else self.widen[blocks],
            censored,
            sharpening,
        )


class _Sharpening(NamedTuple):
    """Per padded pixel, the unsharp mask a camera sharpened the image with: its ``amount``
    ``a`` (its image's, :func:`_image_sharpening`) and its blur's ``reach`` squared (ideal
    pixels^2, ``HALO_SIGMA_PX`` across the side). It makes each blurred step ``Phi(w)`` of
    the model ``(1 + a) Phi(w) - a Phi(r w)``, ``r = s / sqrt(s^2 + reach^2)``: the step
    overshoots on both sides, by the halo of the blur's difference from the image."""

    amount: Float32Array
    reach2: Float32Array


class _Censored(NamedTuple):
    """Per padded pixel, for the sides with pixels at their image's limit (:func:`_censored`):
    the spread of the error between the light and the decoded value (grey levels; 0 on the
    other sides' pixels), the bounds the model is clipped to (the limits in a compressed
    image, where the sensor clipped the light before JPEG rounded it; -inf and inf in the
    others, whose noise came before the clip, so that a pixel under the limit measures the
    model itself), and +1 / -1 at a censored pixel at the bright / dark limit, with that
    limit. ``blocks`` (n_blocks,): the blocks that hold any of these sides' pixels."""

    sigma: Float32Array
    lower: Float32Array
    upper: Float32Array
    sign: Float32Array
    limit: Float32Array
    blocks: npt.NDArray[np.bool_]

    def take(self, blocks: npt.NDArray[np.bool_]) -> _Censored:
        return _Censored(
            self.sigma[blocks],
            self.lower[blocks],
            self.upper[blocks],
            self.sign[blocks],
            self.limit[blocks],
            self.blocks[blocks],
        )


class _Neighbours(NamedTuple):
    """Per padded pixel, the steps of the cells next to a side (module docstring)."""

    #: How white the data cell next to the border is at the pixel's place along the side
    #: (0 to 1, blurred), and the border's depth there (ideal pixels): the inner step.
    bits: Float32Array
    depth: Float32Array
    #: Where the step at the quiet zone's outer edge is modelled (1 or 0), and its distance
    #: out of the line (ideal pixels): the outer step, to a level ``C`` fitted per side.
    outer: Float32Array
    reach: Float32Array


class _NearState(NamedTuple):
    """The inner step's ``u`` and the outer step's ``v`` at the current parameters, with
    their CDFs (module docstring)."""

    u: Float32Array
    cdf_u: Float32Array
    v: Float32Array
    cdf_v: Float32Array


class _State(NamedTuple):
    """The model at the current parameters, per padded pixel, and its cost per edge."""

    residual: Float32Array
    z: Float32Array
    cdf: Float32Array
    cost: FloatArray
    near: _NearState | None
    #: The scale of each pixel's derivatives on the sides with censored pixels (0 where the
    #: model is past its bounds; :func:`_censored`), else 1; None when no side has any.
    live: Float32Array | None = None

    def take(self, blocks: npt.NDArray[np.bool_], edges: npt.NDArray[np.bool_]) -> _State:
        near = None if self.near is None else _NearState(*(a[blocks] for a in self.near))
        live = None if self.live is None else self.live[blocks]
        return _State(
            self.residual[blocks], self.z[blocks], self.cdf[blocks], self.cost[edges], near, live
        )

    def merged(
        self, tried: _State, blocks: npt.NDArray[np.bool_], edges: npt.NDArray[np.bool_]
    ) -> _State:
        """``tried`` where ``blocks`` (n_blocks, 1) and ``edges`` (E,) say, else this: every
        field, the neighbours' steps and the clipped pixels' liveness included (both states
        come from the same pixels, so they hold the same optional fields)."""
        near = live = None
        if tried.near is not None and self.near is not None:
            near = _NearState(
                *(np.where(blocks, a, b) for a, b in zip(tried.near, self.near, strict=True))
            )
        if tried.live is not None and self.live is not None:
            live = np.where(blocks, tried.live, self.live)
        return _State(
            np.where(blocks, tried.residual, self.residual),
            np.where(blocks, tried.z, self.z),
            np.where(blocks, tried.cdf, self.cdf),
            np.where(edges, tried.cost, self.cost),
            near,
            live,
        )


class _Fit(NamedTuple):
    """Each edge's fitted line ``normal . x = rho`` and what the fit says of it."""

    normal: FloatArray  # (E, 2), out of the tag
    rho: FloatArray  # (E,)
    blur: FloatArray  # (E,) edge width s, ideal pixels
    contrast: FloatArray  # (E,) step height B0
    ok: npt.NDArray[np.bool_]  # (E,) usable
    line_cov: FloatArray  # (E, 2, 2) of (angle, rho)
    #: (E, 2, 6): the lines' share of their tag's pooled levels' uncertainty (see
    #: :func:`_line_covariance`), 0 where the levels are the edge's own.
    line_shared: FloatArray
    #: (T, 8, 8): the JPEG rounding's covariance of each tag's lines (:func:`_jpeg_lines`),
    #: None where no image in the fit was compressed.
    line_jpeg: FloatArray | None = None
    #: (E,) each edge's cost at its end: the sum of its squared residuals and its censored
    #: pixels' likelihood's (:func:`_censored`).
    cost: FloatArray | None = None
    #: (E, 2): what the residuals at the end say of a camera's halos (:func:`_halo_score`);
    #: None unless asked for.
    halo_score: FloatArray | None = None

    def taken(self, tags: npt.NDArray[np.bool_]) -> _Fit:
        """The fit of the ``tags`` (T,) alone."""
        edges = np.repeat(tags, 4)

        def take(name: str, a: Any) -> Any:
            return None if a is None else a[tags if name == "line_jpeg" else edges]

        return _Fit(*(take(name, a) for name, a in zip(_Fit._fields, self, strict=True)))

    @staticmethod
    def gathered(parts: Sequence[tuple[npt.NDArray[np.intp], _Fit]], n_tags: int) -> _Fit:
        """The fit of ``n_tags`` tags from ``parts``: each the fit of some tags (their
        indices, in order), together every tag once."""

        def gather(name: str) -> Any:
            pieces = [getattr(fit, name) for _, fit in parts]
            if any(piece is None for piece in pieces):
                return None
            per_tag = name == "line_jpeg"
            shape = (n_tags * (1 if per_tag else 4), *pieces[0].shape[1:])
            out = np.empty(shape, dtype=pieces[0].dtype)
            for (tags, _), piece in zip(parts, pieces, strict=True):
                rows = tags if per_tag else (4 * tags[:, None] + np.arange(4)).reshape(-1)
                out[rows] = piece
            return out

        return _Fit(*(gather(name) for name in _Fit._fields))


#: Parameters of the edge model, in this order.
_ALPHA, _RHO, _A0, _A1, _B0, _B1, _S, _C = range(8)
_N = 8
#: The levels (A0, A1, B0, B1), and the parameters each edge keeps its own of.
_LEVELS = np.array([_A0, _A1, _B0, _B1])
_OWN = np.array([_ALPHA, _RHO, _S, _C])
#: Levenberg-Marquardt damping: start, floor, and the factor it moves by per step.
_DAMPING_START = 1e-3
_DAMPING_FLOOR = 1e-9
_DAMPING_FACTOR = 10.0
#: Added to the damped diagonal, so that an edge with a flat direction still solves.
_JITTER = 1e-9
#: A step at most shrinks the edge width s to this share of itself: a sharp edge (s about
#: 0.2-0.3 px, as sharpened photos give) started at ``_BLUR_START_PX`` otherwise overshoots
#: below ``_MIN_STEP_BLUR`` and its first steps are all rejected. It only shapes the path.
_S_SHRINK = 0.5
#: The outer step C's damping is scaled by at least this much per pixel of the edge. Where the
#: band barely reaches the quiet zone's outer edge, C's curvature is about 0 (``Phi(v)`` tiny
#: on every pixel) and Marquardt's damping, scaled by it, never restrains C's step: every
#: trial was rejected while C alone moved by 1e5 grey levels. It too only shapes the path.
_C_DAMPING = 0.01
#: Smallest edge width (ideal pixels) a step may reach; the model divides by it.
_MIN_STEP_BLUR = 0.05
#: A fitted side counts when its step is at least this many grey levels and the residual RMS
#: at most this share of the step.
_MIN_CONTRAST = 20.0
_MAX_RMS_SHARE = 0.2
#: Drop converged edges from the arrays once this share of them has converged.
_COMPACT_SHARE = 0.25


def _pixel_width(pb: Float32Array, px: _Pixels) -> Float32Array:
    """The edge width ``s`` at each padded pixel for the blocks' parameters ``pb``: the
    side's, kept off 0, times the lens's stretch there (``px.widen``)."""
    s: Float32Array = np.maximum(pb[:, _S : _S + 1], _F(1e-3))
    if px.widen is not None:
        s = s * px.widen
    return s


def _evaluate(
    params: FloatArray,
    owner: npt.NDArray[np.intp],
    first_block: npt.NDArray[np.intp],
    px: _Pixels,
) -> _State:
    """The model against the pixels: ``A0 + A1 tau + (B0 + B1 tau) Phi(z)``, ``z = (n . x -
    rho) / s``, plus, with ``px.near``, ``(B0 + B1 tau) w Phi(u) + C Phi(v)``: ``u = -z -
    depth / s`` (the step back to white where the data cell inside the border is white, ``w``
    = ``bits``) and ``v = z - reach / s`` (the quiet zone's outer edge, where ``outer``).

    A pixel at its image's brightest value is only known to be at least that bright (and,
    darkest, the same way round): on the sides that have such pixels they are censored
    measurements, and in a JPEG the model is clipped as the sensor clipped the light
    (:func:`_censored`), so a saturated white side does not flatten the step and move the
    line."""
    pb = params[owner].astype(np.float32)
    s = _pixel_width(pb, px)
    z = px.x * np.cos(pb[:, _ALPHA : _ALPHA + 1]) + px.y * np.sin(pb[:, _ALPHA : _ALPHA + 1])
    z -= pb[:, _RHO : _RHO + 1]
    z /= s
    cdf = _gauss_cdf(z)
    step = pb[:, _B0 : _B0 + 1] + pb[:, _B1 : _B1 + 1] * px.tau
    residual = px.values - pb[:, _A0 : _A0 + 1] - pb[:, _A1 : _A1 + 1] * px.tau
    near = None
    if px.sharpening is not None:
        a = px.sharpening.amount
        r = s / np.sqrt(s * s + px.sharpening.reach2)

        def profile(w: Float32Array, cdf_w: Float32Array) -> Float32Array:
            out: Float32Array = cdf_w + a * (cdf_w - _gauss_cdf(r * w))
            return out

    else:

        def profile(w: Float32Array, cdf_w: Float32Array) -> Float32Array:
            return cdf_w

    if px.near is None:
        residual -= step * profile(z, cdf)
    else:
        u = -z - px.near.depth / s
        v = z - px.near.reach / s
        near = _NearState(u, _gauss_cdf(u), v, _gauss_cdf(v))
        residual -= step * (profile(z, cdf) + px.near.bits * profile(u, near.cdf_u))
        residual -= pb[:, _C : _C + 1] * px.near.outer * profile(v, near.cdf_v)
    residual *= px.mask
    squares = np.einsum("ij,ij->i", residual, residual, dtype=np.float64)
    live = None
    if px.censored is not None:
        live = _censored(residual, squares, px.values, px.mask, px.censored)
    return _State(residual, z, cdf, np.add.reduceat(squares, first_block, axis=0), near, live)


def _censored(
    residual: Float32Array,
    squares: FloatArray,
    values: Float32Array,
    mask: Float32Array,
    censored: _Censored,
) -> Float32Array:
    """The pixels of the sides with pixels at their image's limit, in place: their
    residuals, each block's sum of squares (``squares``), and their derivatives' scale
    (returned as :func:`_evaluate`'s ``live``).

    In a JPEG the decoded value is ``clamp(clip(M) + e)``: ``M`` the model, clipped by the
    sensor; ``e`` the rounding's error (and the noise), about normal of spread ``sigma``;
    the clamp the decoder's. In saturated paper ``e`` takes about half the pixels under the
    limit and clamps the others to it, so the ones under it are not measurements of ``M``
    (their mean is under the limit): fitted so, a white brighter than the sensor came out
    darker than the limit and the sides sat 0.1-0.2 px inside the tag (docs/conventions.md,
    "JPEG"). In an image never compressed the noise came before the clip: the value is
    ``clip(M + e)``, the same with the model's bounds (``censored.lower``, ``upper``) at
    infinity. So:

    - a pixel under the limit measures ``clip(M)`` (``M`` in a raw image): its residual is
      ``value - clip(M)``, with no derivative where ``M`` is past the bounds;
    - a pixel at the limit says ``clip(M) + e`` reached it: a censored measurement (Tobit's
      likelihood), whose cost is ``-2 sigma^2 log P(clip(M) + e >= limit)``. Its gradient is
      that of a residual ``sigma lambda(a)``, ``a = (limit - clip(M)) / sigma``, ``lambda``
      the inverse Mills ratio, and its curvature ``lambda' = lambda (lambda - a)`` (0.64 to 1
      over ``a >= 0``, towards 0 as ``M`` passes the limit in a raw image) times an ordinary
      pixel's: the residual is kept over ``sqrt(lambda')`` and the derivatives under it, so
      that ``J'r`` and ``J'J`` are the likelihood's. The dark limit is the same way round.
    """
    live = np.ones_like(residual)
    rows = np.flatnonzero(censored.blocks)
    if not len(rows):
        return live
    was, on = residual[rows], censored.sigma[rows] > 0
    m = values[rows] - was  # the model, on these sides' blocks only
    lower, upper = censored.lower[rows], censored.upper[rows]
    sensor = np.clip(m, lower, upper)
    scale = ((m > lower) & (m < upper)).astype(np.float32)
    new = np.where(on, values[rows] - sensor, was) * mask[rows]
    change = new * new - was * was
    # The censored pixels, sparse: their Tobit terms.
    r, c = np.nonzero(censored.sign[rows])
    sign, sigma = censored.sign[rows][r, c], censored.sigma[rows][r, c]
    a = sign * (censored.limit[rows][r, c] - sensor[r, c]) / sigma
    log_tail = log_ndtr(-a)
    mills = np.exp(-0.5 * a * a - _F(0.5 * np.log(2.0 * np.pi)) - log_tail)
    root = np.sqrt(np.clip(mills * (mills - a), _F(1e-12), _F(1.0)))
    new[r, c] = sign * sigma * mills / root
    # The cost of a censored pixel is its likelihood's, not its pseudo-residual's square.
    change[r, c] = -2.0 * sigma * sigma * log_tail - was[r, c] ** 2
    scale[r, c] *= root
    squares[rows] += change.sum(axis=1, dtype=np.float64)
    residual[rows] = new
    live[rows] = np.where(on, scale, _F(1.0))
    return live


def _jacobian(
    params: FloatArray, owner: npt.NDArray[np.intp], px: _Pixels, state: _State, J: Float32Array
) -> None:
    """The model's derivatives by the 8 parameters, into ``J`` (n_blocks, 8, _BLOCK); the
    rows of A0 and A1 (the mask and tau) are constant and already there, and so is C's
    (zero) without ``px.near``."""
    pb = params[owner].astype(np.float32)
    alpha = pb[:, _ALPHA : _ALPHA + 1]
    per_s = px.mask / pb[:, _S : _S + 1]
    if px.widen is not None:  # d z / d rho is -1 / (s widen); d z / d s stays -z / s
        per_s = per_s / px.widen
    scale = (pb[:, _B0 : _B0 + 1] + pb[:, _B1 : _B1 + 1] * px.tau) * per_s
    if px.sharpening is not None:
        net = _sharpened_jacobian(pb, px, state, J, scale, per_s)
    elif px.near is None or state.near is None:
        g = _gauss_pdf(state.z, state.cdf)
        g *= scale
        net = g
        np.multiply(state.cdf, px.mask, out=J[:, _B0])
        np.multiply(net, state.z, out=J[:, _S])
    else:
        near, at = px.near, state.near
        g = _gauss_pdf(state.z, state.cdf)
        g *= scale
        g_u = _gauss_pdf(at.u, at.cdf_u)
        g_u *= near.bits
        g_u *= scale
        g_v = _gauss_pdf(at.v, at.cdf_v)
        g_v *= pb[:, _C : _C + 1] * near.outer * per_s
        net = g - g_u + g_v  # z and v move with the line, u against it
        np.multiply(at.cdf_u, near.bits, out=J[:, _B0])
        J[:, _B0] += state.cdf
        J[:, _B0] *= px.mask
        np.multiply(g, state.z, out=J[:, _S])
        g_u *= at.u
        J[:, _S] += g_u
        g_v *= at.v
        J[:, _S] += g_v
        np.multiply(at.cdf_v, near.outer * px.mask, out=J[:, _C])
    np.multiply(net, px.y * np.cos(alpha) - px.x * np.sin(alpha), out=J[:, _ALPHA])
    np.negative(net, out=J[:, _RHO])
    np.multiply(px.tau, J[:, _B0], out=J[:, _B1])
    np.negative(J[:, _S], out=J[:, _S])
    if px.widen is not None:
        J[:, _S] *= px.widen
    if state.live is not None:
        # Censored sides' pixels move with the parameters by their scale (0 where the model
        # is past its bounds); the constant rows (A0, A1) are set again each time for that.
        J[:, _A0] = px.mask
        J[:, _A1] = px.tau
        J *= state.live[:, None, :]


def _sharpened_jacobian(
    pb: Float32Array,
    px: _Pixels,
    state: _State,
    J: Float32Array,
    scale: Float32Array,
    per_s: Float32Array,
) -> Float32Array:
    """:func:`_jacobian`'s rows of the levels B0 and C and of the width (before its sign),
    for a sharpened image (:class:`_Sharpening`), and the derivative ``net`` by the line's
    distance. Each step ``P(w) = (1 + a) Phi(w) - a Phi(r w)`` of ``w = d / s``, ``r w = d /
    sqrt(s^2 + reach^2)``, moves by ``(1 + a) phi(w) - a r phi(r w)`` per unit of ``w``, and
    with the width ``s`` by ``-(w / s) ((1 + a) phi(w) - a r^3 phi(r w))``."""
    assert px.sharpening is not None
    a = px.sharpening.amount
    s = _pixel_width(pb, px)
    r = s / np.sqrt(s * s + px.sharpening.reach2)

    def parts(w: Float32Array, cdf: Float32Array) -> tuple[Float32Array, ...]:
        pdf = _gauss_pdf(w, cdf)
        rw = r * w
        cdf_r = _gauss_cdf(rw)
        pdf_r = _gauss_pdf(rw, cdf_r)
        return (
            cdf + a * (cdf - cdf_r),
            (1 + a) * pdf - a * r * pdf_r,
            (1 + a) * pdf - a * r * r * r * pdf_r,
        )

    P_z, slope_z, width_z = parts(state.z, state.cdf)
    if px.near is None or state.near is None:
        J[:, _B0] = P_z * px.mask
        J[:, _S] = width_z * scale * state.z
        net: Float32Array = slope_z * scale
        return net
    near, at = px.near, state.near
    P_u, slope_u, width_u = parts(at.u, at.cdf_u)
    P_v, slope_v, width_v = parts(at.v, at.cdf_v)
    inner = near.bits * scale
    outer = pb[:, _C : _C + 1] * near.outer * per_s
    J[:, _B0] = (P_z + near.bits * P_u) * px.mask
    J[:, _S] = width_z * scale * state.z + width_u * inner * at.u + width_v * outer * at.v
    J[:, _C] = P_v * near.outer * px.mask
    net = slope_z * scale - slope_u * inner + slope_v * outer  # z and v move with the line
    return net


def _gauss_newton(
    params: FloatArray,
    layout: _Layout,
    px: _Pixels,
    extent: FloatArray,
    free: npt.NDArray[np.bool_] | None = None,
    longer: npt.NDArray[np.bool_] | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray, Float32Array, Float32Array]:
    """Damped Gauss-Newton (Levenberg-Marquardt) over all edges at once, each edge stopping
    once its line moves less than ``_TOLERANCE_PX`` over its band, whatever the others do:
    an edge's fit does not depend on the edges it is batched with. Converged edges leave the
    arrays. ``free`` (E, 8), where given, says which parameters move; the others keep their
    start. Each edge has ``_ITERATIONS``, those ``longer`` (E,) ``_CENSORED_ITERATIONS``.
    Returns the parameters (E, 8), cost (E,), normal matrices (E, 8, 8) of all the
    parameters, and the final residuals and z of the padded pixels (blocks, ``_BLOCK``)."""
    n_edges = len(params)
    cap = np.full(n_edges, _ITERATIONS)
    if longer is not None:
        cap[longer] = _CENSORED_ITERATIONS
    owner, blocks, first_block = layout.owner, layout.blocks, layout.first_block
    state = _evaluate(params, owner, first_block, px)
    residual_all, z_all = np.empty_like(state.residual), np.empty_like(state.z)
    block_rows = np.arange(len(owner))  # the active blocks' rows in the full layout
    J = np.empty((len(owner), _N, _BLOCK), np.float32)
    J[:, _A0] = px.mask
    J[:, _A1] = px.tau
    J[:, _C] = 0.0  # filled per iteration only where the outer step is modelled
    lam = np.full(n_edges, _DAMPING_START)
    done = np.zeros(n_edges, dtype=bool)
    active = np.arange(n_edges)  # the edges still in the arrays
    params_all, cost_all = params.copy(), state.cost.copy()
    JtJ_all = np.full((n_edges, _N, _N), np.nan)
    eye = np.eye(_N)
    diagonal = np.arange(_N)
    for iteration in range(cap.max(initial=0)):
        if done.sum() >= _COMPACT_SHARE * len(done):
            params_all[active], cost_all[active] = params, state.cost
            keep = ~done
            keep_blocks = keep[owner]
            left = block_rows[~keep_blocks]
            residual_all[left], z_all[left] = state.residual[~keep_blocks], state.z[~keep_blocks]
            block_rows = block_rows[keep_blocks]
            active = active[keep]
            params, lam, extent, done = params[keep], lam[keep], extent[keep], done[keep]
            cap = cap[keep]
            free = None if free is None else free[keep]
            px, state, J = px.take(keep_blocks), state.take(keep_blocks, keep), J[keep_blocks]
            owner = np.repeat(np.arange(len(active)), blocks[active])
            first_block = np.concatenate([[0], np.cumsum(blocks[active])[:-1]])
        _jacobian(params, owner, px, state, J)
        JtJ_blocks = np.matmul(J, np.ascontiguousarray(J.transpose(0, 2, 1)))
        Jtr_blocks = np.matmul(J, state.residual[:, :, None])
        JtJ = np.add.reduceat(
            JtJ_blocks.reshape(len(owner), _N * _N).astype(np.float64), first_block, axis=0
        ).reshape(-1, _N, _N)
        # A side without an outer step has no C: a unit curvature keeps its system regular.
        JtJ[:, _C, _C] += JtJ[:, _C, _C] == 0.0
        # An edge's normal matrix is the one of the iteration it converged in, whether or not
        # it is still in the arrays after it (so batching does not change it).
        JtJ_all[active[~done]] = JtJ[~done]
        Jtr = np.add.reduceat(Jtr_blocks.reshape(len(owner), _N).astype(np.float64), first_block, 0)
        scaled = JtJ[:, diagonal, diagonal].copy()
        scaled[:, _C] = np.maximum(scaled[:, _C], _C_DAMPING * layout.counts[active])
        damped = JtJ + (lam[:, None] * scaled + _JITTER)[:, :, None] * eye
        if free is not None:  # a fixed parameter's row and column: the identity, no pull
            damped = np.where(free[:, :, None] & free[:, None, :], damped, eye)
            Jtr = np.where(free, Jtr, 0.0)
        try:
            step = np.linalg.solve(damped, Jtr[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            break
        step[done] = 0.0
        trial = params + step
        trial[:, _S] = np.maximum(trial[:, _S], _S_SHRINK * params[:, _S])
        tried = _evaluate(trial, owner, first_block, px)
        better = (tried.cost < state.cost) & (trial[:, _S] > _MIN_STEP_BLUR)
        better &= np.isfinite(tried.cost)
        if (better | done).all():  # the common case: no merging (a done edge's trial is itself)
            params, state = trial, tried
        else:
            params = np.where(better[:, None], trial, params)
            state = state.merged(tried, better[owner][:, None], better)
        lam = np.where(
            better, np.maximum(lam / _DAMPING_FACTOR, _DAMPING_FLOOR), lam * _DAMPING_FACTOR
        )
        # Converged: the line moves by less than the tolerance over its band (a rejected step
        # of a converged edge is as small, so it counts too).
        done |= (np.abs(step[:, _RHO]) + np.abs(step[:, _ALPHA]) * extent) < _TOLERANCE_PX
        done |= iteration + 1 >= cap
        if done.all():
            break
    params_all[active], cost_all[active] = params, state.cost
    residual_all[block_rows], z_all[block_rows] = state.residual, state.z
    return params_all, cost_all, JtJ_all, residual_all, z_all


def _start(
    layout: _Layout,
    values: FloatArray,
    edge: npt.NDArray[np.intp],
    signed: FloatArray,
    clearance: FloatArray,
) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_]]:
    """Start levels A (inside) and B (the step) from the pixels clear of the blurred step,
    where there are some, and which edges have pixels enough on both sides to be fitted."""
    counts = layout.counts
    far_in, far_out = signed < -clearance, signed > clearance
    n_out, k_in, k_out = layout.per_edge(np.stack([signed > 0, far_in, far_out], -1)).T
    enough = (counts - n_out >= 3) & (n_out >= 3) & (counts >= _MIN_PIXELS)
    far_in |= (signed <= 0) & (k_in < 3)[edge]
    far_out |= (signed > 0) & (k_out < 3)[edge]
    sum_in, sum_out, n_far_in, n_far_out = layout.per_edge(
        np.stack([values * far_in, values * far_out, far_in, far_out], -1)
    ).T
    A = sum_in / np.maximum(n_far_in, 1)
    B = sum_out / np.maximum(n_far_out, 1) - A
    return A, B, enough


def _inverse(matrices: FloatArray) -> FloatArray:
    """Inverses of a stack of matrices, each on its own: numpy's inverts all or raises, and
    the pseudo-inverse for all would make an edge's or a tag's result depend on those
    batched with it; a singular matrix (a degenerate edge's or quad's, refused anyway) gets
    its pseudo-inverse alone. Here, in ``_known_steps`` and in ``posekit.template``."""
    out: FloatArray
    try:
        out = np.asarray(np.linalg.inv(matrices), dtype=np.float64)
    except np.linalg.LinAlgError:
        out = np.empty_like(matrices)
        for i, matrix in enumerate(matrices):
            try:
                out[i] = np.linalg.inv(matrix)
            except np.linalg.LinAlgError:
                out[i] = np.linalg.pinv(matrix)
    return out


def _pooled_levels(
    params: FloatArray,
    JtJ: FloatArray,
    cost: FloatArray,
    counts: npt.NDArray[np.intp],
    ok: npt.NDArray[np.bool_],
    p: FloatArray,
    q: FloatArray,
) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_]]:
    """One black level and one step for a whole tag, each a plane over the image (a light
    gradient), from its sides' own fits (E = 4 T edges, a tag's four in a row, each from
    ``p`` to ``q`` in ideal pixels): the planes that fit the sides' levels best under each
    side's covariance of them. Returns each side's levels (E, 4) on the planes, a square
    root (E, 4, 6) of their covariance, shared by the tag's sides (side e's levels and side
    f's covary as ``root_e @ root_f.T``), and which edges have them (their tag has three
    sides or more fitted)."""
    n_edges = len(params)
    variance = cost / np.maximum(counts - _N, 1)
    rows = np.arange(n_edges)
    with np.errstate(all="ignore"):
        cov = _inverse(JtJ)[np.ix_(rows, _LEVELS, _LEVELS)] * variance[:, None, None]
    usable = ok & np.isfinite(cov).all(axis=(1, 2))
    weight = np.zeros_like(cov)
    if usable.any():
        weight[usable] = _inverse(cov[usable])
    # Side e's levels from the planes theta = (a0, ax, ay, b0, bx, by) about the tag centre:
    # A0 = a0 + a . mid, A1 = a . half (tau runs -1 to 1 from p to q), and B the same way.
    centre = np.repeat(((p + q) / 2).reshape(-1, 4, 2).mean(axis=1), 4, axis=0)
    mid, half = (p + q) / 2 - centre, (q - p) / 2
    H = np.zeros((n_edges, 4, 6))
    for level, column in ((0, 0), (2, 3)):
        H[:, level, column] = 1.0
        H[:, level, column + 1 : column + 3] = mid
        H[:, level + 1, column + 1 : column + 3] = half
    Ht_W = H.transpose(0, 2, 1) @ weight
    information = (Ht_W @ H).reshape(-1, 4, 6, 6).sum(axis=1)
    pull = (Ht_W @ params[:, _LEVELS, None]).reshape(-1, 4, 6).sum(axis=1)
    tags = usable.reshape(-1, 4).sum(axis=1) >= 3
    theta = np.zeros((len(tags), 6))
    root = np.zeros((len(tags), 6, 6))
    if tags.any():
        with np.errstate(all="ignore"):
            # Eigenvalues of the information: a tag whose sides leave a plane undetermined
            # has one at 0 (not pooled).
            w, V = np.linalg.eigh(information[tags])
            good = (w > 1e-9 * np.abs(w).max(axis=1, keepdims=True)).all(axis=1)
            good &= np.isfinite(w).all(axis=1)
            w = np.where(w > 0, w, 1.0)
        theta_cov = (V / w[:, None, :]) @ V.transpose(0, 2, 1)
        picked = np.flatnonzero(tags)
        theta[picked] = (theta_cov @ pull[tags, :, None])[:, :, 0]
        root[picked] = V / np.sqrt(w)[:, None, :]
        tags[picked[~good]] = False
    pooled = np.repeat(tags, 4)
    levels = (H @ np.repeat(theta, 4, axis=0)[:, :, None])[:, :, 0]
    return levels, H @ np.repeat(root, 4, axis=0), pooled


def _line_covariance(
    JtJ: FloatArray,
    cost: FloatArray,
    counts: npt.NDArray[np.intp],
    normal: FloatArray,
    origin: FloatArray,
    levels_root: FloatArray | None = None,
    pooled: npt.NDArray[np.bool_] | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Covariance (E, 2, 2) of each line's (angle, rho) from the normal equations and the
    pixel residual variance; rho moved back from the band's mean point to the origin:
    d rho = d rho' + (dn/dalpha . origin) d alpha. Where ``pooled``, the edge's levels were
    held at its tag's (``levels_root``, :func:`_pooled_levels`): the covariance is the line's
    given the levels, and the second result (E, 2, 6) is what the levels' shared uncertainty
    moves the line by (line e and line f of one tag covary by ``shared_e @ shared_f.T`` on
    top; 0 for the other edges)."""
    variance = cost / np.maximum(counts - _N, 1)
    shared = np.zeros((len(cost), 2, 6))
    with np.errstate(all="ignore"):
        inverse = _inverse(JtJ)[:, :2, :2] * variance[:, None, None]
        if levels_root is not None and pooled is not None and pooled.any():
            J = JtJ[pooled]
            rows = np.arange(len(J))
            given = _inverse(J[np.ix_(rows, _OWN, _OWN)])
            # The line given the levels L moves by -given @ J_own,levels @ dL.
            coupling = -(given @ J[np.ix_(rows, _OWN, _LEVELS)])[:, :2]
            inverse[pooled] = given[:, :2, :2] * variance[pooled, None, None]
            shared[pooled] = coupling @ levels_root[pooled]
    move = _about_origin(normal, origin)
    result: FloatArray = move @ inverse @ move.transpose(0, 2, 1)
    return result, move @ shared


def _about_origin(normal: FloatArray, origin: FloatArray) -> FloatArray:
    """(E, 2, 2) what takes a line's (angle, rho about the band's mean point ``origin``) to
    (angle, rho): d rho = d rho' + (dn/dalpha . origin) d alpha."""
    move = np.zeros((len(normal), 2, 2))
    move[:, 0, 0] = move[:, 1, 1] = 1.0
    move[:, 1, 0] = (np.stack([-normal[:, 1], normal[:, 0]], -1) * origin).sum(-1)
    return move


#: The largest neighbour correlation of residuals a covariance is scaled for, per direction
#: (here and in ``posekit.template``).
MAX_CORRELATION = 0.8
#: Pixels further than this many blur widths from the fitted edge are its flat part.
_FLAT_Z = 2.0


def _correlation_inflation(
    residual: FloatArray,
    edge: npt.NDArray[np.intp],
    neighbours: npt.NDArray[np.intp],
    n_edges: int,
    flat: npt.NDArray[np.bool_],
) -> FloatArray:
    """Per edge (E,), how much more its line varies than independent pixels' residuals make
    it: ``1 + 2 rho``, ``rho`` the residuals' mean correlation with their ``neighbours``
    (across and along the line, the right and lower neighbours together, so ``2 rho`` stands
    for ``rho_x + rho_y``; clipped to 0 to ``2 MAX_CORRELATION``), as ``posekit.template``
    scales its fit's, but over the band's
    ``flat`` pixels only (more than ``_FLAT_Z`` blur widths from the edge). There the image's
    own correlation (JPEG's) shows; the misfit at the edge correlates neighbours too, but
    does not move the line (docs/conventions.md)."""
    power = np.bincount(edge[flat], residual[flat] ** 2, n_edges) / np.maximum(
        np.bincount(edge[flat], minlength=n_edges), 1
    )
    mine, theirs = neighbours[flat[neighbours].all(1)].T
    products = np.bincount(edge[mine], residual[mine] * residual[theirs], n_edges)
    pairs = np.bincount(edge[mine], minlength=n_edges)
    with np.errstate(all="ignore"):
        rho = np.where((pairs > 0) & (power > 0), products / np.maximum(pairs, 1) / power, 0.0)
    # About half the pairs are across the line and half along it.
    return 1.0 + np.clip(2.0 * rho, 0.0, 2.0 * MAX_CORRELATION)


class _Jpeg(NamedTuple):
    """The JPEG compression of the images of a fit, for :func:`_jpeg_lines`."""

    grays: Sequence[npt.NDArray[np.generic]]
    image: npt.NDArray[np.intp]  # (T,) each tag's image
    #: (n_images, 8, 8) each image's quantisation steps (``posekit.jpeg.Quantisation.table``);
    #: 0 for an image that was not compressed.
    steps: FloatArray
    #: (T,) whether each tag's blocks are its plain quad (cells of ``JPEG_MODEL_CELL_PX`` or
    #: more): its rounding error is predicted and taken off its lines.
    plain: npt.NDArray[np.bool_]
    camera: Camera | None = None


#: Tags with cells of at least this many image pixels have the JPEG rounding of their sides
#: predicted from the fitted quad and taken off (:func:`_jpeg_lines`): the blocks their sides'
#: bands touch then hold the black border and the white quiet zone and nothing else.
JPEG_MODEL_CELL_PX = 8.0
#: Terms of the rounding error's Fourier series (:func:`_rounding_moments`).
_ROUNDING_TERMS = 24
#: A term of the rounding's series whose noise damping is under this everywhere ends it.
_NEGLIGIBLE_TERM = 1e-12


def _linear_response(
    params: FloatArray, layout: _Layout, px: _Pixels, free: npt.NDArray[np.bool_]
) -> tuple[_State, Float32Array, FloatArray]:
    """The fit at its end, for what a change of its pixels does to it: the model's state,
    its Jacobian (n_blocks, 8, _BLOCK), and per edge the inverse (E, 8, 8) of its normal
    matrix over the parameters that were ``free`` (E, 8; 0 in the others' rows and
    columns), so that a pixel error ``e`` moves an edge's parameters by ``inverse J' e``."""
    state = _evaluate(params, layout.owner, layout.first_block, px)
    J = np.zeros((len(layout.owner), _N, _BLOCK), np.float32)
    J[:, _A0] = px.mask
    J[:, _A1] = px.tau
    _jacobian(params, layout.owner, px, state, J)
    JtJ = np.add.reduceat(
        np.matmul(J, J.transpose(0, 2, 1)).reshape(-1, _N * _N).astype(np.float64),
        layout.first_block,
        axis=0,
    ).reshape(-1, _N, _N)
    JtJ[:, _C, _C] += JtJ[:, _C, _C] == 0.0
    both = free[:, :, None] & free[:, None, :]
    with np.errstate(all="ignore"):
        inverse = np.where(both, _inverse(np.where(both, JtJ, np.eye(_N))), 0.0)
    return state, J, inverse


def _jpeg_lines(
    params: FloatArray,
    layout: _Layout,
    px: _Pixels,
    band: _Band,
    origin: FloatArray,
    jpeg: _Jpeg,
    free: npt.NDArray[np.bool_],
    noise: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """What JPEG's rounding did to each tag's four lines (E = 4 T edges, a tag's four in a
    row): the shift (T, 8) it is expected to have moved them by, (angle, rho) a side in turn,
    0 for a tag not ``jpeg.plain``, and the covariance (T, 8, 8) of what it moved them by
    besides.

    A pixel error ``e`` moves an edge's parameters by ``(J'J)^-1 J' e`` (the fit's linear
    response at its end, :func:`_linear_response`, over the parameters that were ``free``;
    the line's (angle, rho about the band's mean point ``origin``) taken to (angle, rho)).
    So a line moves by ``sum_p g_p e_p`` and, a block at a time, by ``sum_uv G_uv
    eps_uv``: ``G`` the DCT of the weights ``g`` over the block, ``eps`` the rounding error
    of its coefficients.

    - For a tag ``jpeg.plain``, the fitted tag (black inside its four lines, white out,
      blurred by each side's width, at a side's levels; :func:`_quad_blocks`) is transformed
      block by block, and each decoded coefficient's error has the mean and variance of
      :func:`_rounding_moments` under the image noise that :func:`_noise_before_rounding`
      reads from the sides' median residual RMS ``noise`` (T,): the mean is the shift,
      taken off the line, the variance the covariance (noise and rounding together;
      ``_fit_edges`` adds no residual covariance for these lines). Where the noise is small
      against the step, the error is about determined by the step's phase in the block; along
      a side whose blocks hold the same step at slowly moving phase it is much the same in
      every block, so it moves the whole side, and a large tag's residuals, which average it
      down along the side as if it were noise, do not show it.
    - For the others (their cells, the background, in their blocks), the mean is taken as 0
      and the variance is :func:`_rounding_variance`'s.
    - Coefficients and blocks are independent given the tag. A block holds pixels of a tag's
      neighbouring sides near their corner, so the four lines covary.

    (docs/conventions.md, "JPEG")."""
    n_tags = len(params) // 4
    edge, at = band.edge, band.at
    assert at is not None
    _, J, inverse = _linear_response(params, layout, px, free)
    normal = np.stack([np.cos(params[:, _ALPHA]), np.sin(params[:, _ALPHA])], -1)
    response = _about_origin(normal, origin) @ inverse[:, :2]  # (E, 2, 8)
    weights = np.matmul(response[layout.owner].astype(np.float32), J)  # (blocks, 2, _BLOCK)
    g = weights.transpose(0, 2, 1).reshape(-1, 2)[layout.dest].astype(np.float64)  # (P, 2)
    # Pieces: one per (side, block of its image) that the side's pixels are in; blocks: one
    # per (tag, block), which its pieces share (a block at a corner holds two sides).
    block_x, block_y = at[:, 0] // 8, at[:, 1] // 8
    key = (edge.astype(np.int64) << 40) | (block_y.astype(np.int64) << 20) | block_x
    pieces, piece = np.unique(key, return_inverse=True)
    piece_edge = (pieces >> 40).astype(np.intp)
    in_block = (at[:, 1] % 8) * 8 + at[:, 0] % 8  # each pixel's row * 8 + column in its block
    place = (piece * 64 + in_block) * 2
    size = len(pieces) * 128
    weights_by_piece = np.bincount(place, g[:, 0], size) + np.bincount(place + 1, g[:, 1], size)
    # Each piece's DCT of its side's (angle, rho) weights, (R, 2, 64).
    by_parameter = weights_by_piece.reshape(-1, 64, 2).transpose(0, 2, 1)
    G = dct_blocks(by_parameter.reshape(-1, 2, 8, 8)).reshape(-1, 2, 64)
    # A piece's block key: its edge's tag (edge = 4 tag + side, so edge >> 2) over its block.
    keys, block = np.unique((pieces >> 42 << 40) | (pieces & ((1 << 40) - 1)), return_inverse=True)
    block_tag = (keys >> 40).astype(np.intp)
    corner = np.stack([(keys >> 20) & 0xFFFFF, keys & 0xFFFFF], -1).astype(np.intp) * 8
    variance = np.empty((len(keys), 64))
    plain = jpeg.plain[block_tag]
    block_image = jpeg.image[block_tag]
    for i in np.unique(block_image[~plain]):
        rows = np.flatnonzero((block_image == i) & ~plain)
        variance[rows] = _rounding_variance(jpeg.grays[i], corner[rows], jpeg.steps[i]).reshape(
            -1, 64
        )
    shift = np.zeros((len(params), 2))
    modelled = np.flatnonzero(plain)
    if len(modelled):
        # Each block's side for its levels: the piece with the most pixels.
        count = np.bincount(piece, minlength=len(pieces))
        order = np.lexsort((-count, block))
        biggest = order[np.r_[0, np.flatnonzero(np.diff(block[order])) + 1]]  # one per block
        k_tag = block_tag[modelled]
        side = piece_edge[biggest[modelled]] % 4
        model = _quad_blocks(params, origin, k_tag, side, corner[modelled], jpeg.camera)
        # The encoder saw the light as the sensor clipped it.
        limits = np.array([_CLIPPED_AT.get(g.dtype, (-np.inf, np.inf)) for g in jpeg.grays])
        limits = limits[jpeg.image[k_tag]]
        model = np.clip(model, limits[:, :1, None], limits[:, 1:, None])
        steps = jpeg.steps[jpeg.image[k_tag]]
        coefficients = dct_blocks(model - 128.0)
        expected = np.zeros((len(keys), 64))
        slot = np.full(len(keys), -1)
        slot[modelled] = np.arange(len(modelled))
        pixel_block = slot[block[piece]]
        inside = pixel_block >= 0
        sigma = _noise_before_rounding(
            coefficients, steps, k_tag, noise, pixel_block[inside], in_block[inside]
        )
        mean, spread = _rounding_moments(coefficients, steps, sigma[k_tag])
        expected[modelled], variance[modelled] = mean.reshape(-1, 64), spread.reshape(-1, 64)
        moved = (G * expected[block][:, None, :]).sum(axis=2)  # (R, 2)
        np.add.at(shift, piece_edge, moved)
    # Per tag, the sum over its blocks of G' V G, with each block's pieces in their sides'
    # columns: X (K, 8, 64) is sqrt(V) G there.
    X = np.zeros((len(keys), 8, 64))
    column = (piece_edge % 4) * 2
    scaled = G * np.sqrt(variance)[block][:, None, :]
    X[block, column] = scaled[:, 0]
    X[block, column + 1] = scaled[:, 1]
    bounds = np.searchsorted(block_tag, np.arange(n_tags + 1))
    covariance = np.zeros((n_tags, 8, 8))
    for t in np.unique(block_tag):
        rows = X[bounds[t] : bounds[t + 1]].transpose(1, 0, 2).reshape(8, -1)
        covariance[t] = rows @ rows.T
    shift = shift.reshape(n_tags, 8)
    return shift, covariance


def _block_pixels(
    corner: npt.NDArray[np.intp],
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """The rows and columns (K, 8, 8) of the pixels of the 8x8 blocks whose top-left pixels
    (row, column) are ``corner`` (K, 2)."""
    offset = np.arange(8)
    rows = np.broadcast_to(corner[:, 0, None, None] + offset[None, :, None], (len(corner), 8, 8))
    columns = np.broadcast_to(corner[:, 1, None, None] + offset[None, None, :], (len(corner), 8, 8))
    return rows, columns


def _quad_blocks(
    params: FloatArray,
    origin: FloatArray,
    tag: npt.NDArray[np.intp],
    side: npt.NDArray[np.intp],
    corner: npt.NDArray[np.intp],
    camera: Camera | None,
) -> FloatArray:
    """(K, 8, 8) the fitted tag ``tag`` (K,) over the JPEG blocks with top-left pixels
    (row, column) ``corner`` (K, 2): ``A + B (1 - prod_e Phi(-z_e))``, ``z_e`` each of its four
    lines' signed distance out of the tag over its edge width, ``A`` and ``B`` the levels of
    side ``side`` (K,) at its band's middle."""
    rows, columns = _block_pixels(corner)
    points = np.stack([columns, rows], -1).reshape(-1, 2).astype(np.float64)
    if camera is not None:
        points = camera.undistort_points(points)
    x, y = points[:, 0].reshape(-1, 8, 8), points[:, 1].reshape(-1, 8, 8)
    inside = np.ones_like(x)
    for k in range(4):
        e = tag * 4 + k
        alpha, rho, s = (params[e, i][:, None, None] for i in (_ALPHA, _RHO, _S))
        o_x, o_y = origin[e, 0][:, None, None], origin[e, 1][:, None, None]
        z = ((x - o_x) * np.cos(alpha) + (y - o_y) * np.sin(alpha) - rho) / s
        inside *= ndtr(-z)
    own = params[tag * 4 + side]
    out: FloatArray = own[:, _A0, None, None] + own[:, _B0, None, None] * (1.0 - inside)
    return out


def _rounding_moments(
    coefficients: FloatArray, steps: FloatArray, noise: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The mean and the variance of the error ``E = Q round((c + n) / Q) - c`` of the decoded
    coefficients against the noiseless ones ``c`` (K, 8, 8), under steps ``Q`` (K, 8, 8) and
    normal noise ``n`` of sigma ``noise`` (K,): the rounding error ``R = Q round((c + n) /
    Q) - (c + n)`` plus the noise. R is the sawtooth's Fourier series, ``(Q / pi) sum_k
    (-1)^k / k sin(2 pi k (c + n) / Q)``, and its square's is ``Q^2 / 12 + (Q^2 / pi^2)
    sum_k (-1)^k / k^2 cos(2 pi k (c + n) / Q)``; over the noise each term is damped by its
    characteristic function ``d_k = exp(-2 pi^2 k^2 sigma^2 / Q^2)`` (white pixel noise is
    white over an orthonormal DCT, of the same sigma), and ``E[R n] = 2 sigma^2 sum_k (-1)^k
    d_k cos(2 pi k c / Q)`` (Stein's lemma). So ``E[E^2] = E[R^2] + 2 E[R n] + sigma^2``.
    Under noise much finer than the step, a coefficient away from a rounding boundary decodes
    to the same value whatever the noise: the error is determined, ``-c`` for one rounded to
    0, and its variance about 0 (R takes the noise off again). Under noise of half a step or
    more the rounding is uniform over the step: mean about 0, variance ``Q^2 / 12 +
    sigma^2``."""
    safe = np.where(steps > 0, steps, 1.0)
    phase = 2.0 * np.pi * coefficients / safe
    step_cos, step_sin = np.cos(phase), np.sin(phase)
    cos_k, sin_k = step_cos.copy(), step_sin.copy()  # cos(k phase), sin(k phase) at k = 1
    base = np.exp(-2.0 * np.pi**2 * (noise[:, None, None] / safe) ** 2)
    damping, growth = base.copy(), base**3  # b^(k^2) and b^(2 k + 1), at k = 1
    base2 = base * base
    sines = np.zeros_like(phase)  # sum_k (-1)^k / k sin(k phase) d_k
    cosines = np.zeros_like(phase)  # sum_k (-1)^k cos(k phase) d_k
    cosines_k2 = np.zeros_like(phase)  # sum_k (-1)^k / k^2 cos(k phase) d_k
    for k in range(1, _ROUNDING_TERMS + 1):
        sign = -1.0 if k % 2 else 1.0
        term = sign * cos_k * damping
        cosines += term
        cosines_k2 += term / (k * k)
        sines += sign / k * sin_k * damping
        if k == _ROUNDING_TERMS or not damping.max(initial=0.0) > _NEGLIGIBLE_TERM:
            break
        # Angle addition and b^((k + 1)^2) = b^(k^2) b^(2 k + 1): products, no trigonometry.
        cos_k, sin_k = cos_k * step_cos - sin_k * step_sin, sin_k * step_cos + cos_k * step_sin
        damping = damping * growth
        growth = growth * base2
    mean = safe / np.pi * sines
    rounding_square = safe**2 / 12.0 + safe**2 / np.pi**2 * cosines_k2
    sigma2 = (noise**2)[:, None, None]
    square = rounding_square + sigma2 * (1.0 + 4.0 * cosines)
    compressed = steps > 0
    return np.where(compressed, mean, 0.0), np.where(
        compressed, np.maximum(square - mean**2, 0.0), 0.0
    )


def _noise_before_rounding(
    coefficients: FloatArray,
    steps: FloatArray,
    tag: npt.NDArray[np.intp],
    rms: FloatArray,
    pixel_block: npt.NDArray[np.intp],
    pixel_place: npt.NDArray[np.intp],
) -> FloatArray:
    """(T,) each tag's image noise before JPEG rounded it: the sigma under which the decoded
    error (:func:`_rounding_moments`) at its sides' pixels has a mean square of its residuals'
    ``rms`` (T,) squared. The residuals hold the noise and the rounding together, and
    rounding can take noise off as well as add error, so the RMS itself is not the noise: on
    the ``jpeg`` renders (noise 3, quality 50-75; 42 tags of 20 scenes) the sides' median
    RMS is 2.8-5.8 (4.7 the median), and this reads 1.9-4.5 (3.2). ``coefficients`` and
    ``steps`` (K, 8, 8) are the tags' modelled blocks' (``tag`` (K,), sorted, each block's
    tag); the pixels are at ``pixel_place`` (P,) (row * 8 + column) of the blocks
    ``pixel_block`` (P,). The mean square is taken at
    ``_NOISE_GRID`` fractions of the RMS over at most about ``_NOISE_BLOCKS`` blocks a tag,
    spread along its sides, and interpolated."""
    first = np.searchsorted(tag, tag)  # each block's tag's first block
    count = np.bincount(tag, minlength=len(rms))[tag]
    kept = (np.arange(len(tag)) - first) % np.maximum(count // _NOISE_BLOCKS, 1) == 0
    slot = np.cumsum(kept) - 1
    pixels = kept[pixel_block]
    block, place = slot[pixel_block[pixels]], pixel_place[pixels]
    coefficients, steps, tag = coefficients[kept], steps[kept], tag[kept]
    basis = _BLOCK_DCT[:, place].T  # (P, 64): each coefficient's weight at the pixel
    pixel_tag = tag[block]
    counts = np.maximum(np.bincount(pixel_tag, minlength=len(rms)), 1)
    rms = rms.astype(np.float64)
    squares = np.empty((len(_NOISE_GRID), len(rms)))
    for i, fraction in enumerate(_NOISE_GRID):
        mean, variance = _rounding_moments(coefficients, steps, fraction * rms[tag])
        m, v = mean.reshape(-1, 64)[block], variance.reshape(-1, 64)[block]
        square = (basis**2 * v).sum(axis=1) + (basis * m).sum(axis=1) ** 2
        squares[i] = np.bincount(pixel_tag, square, minlength=len(rms)) / counts
    # The mean square grows with the noise; an RMS^2 past the last grid point reads as the
    # RMS itself (the residuals hold more than the noise and the rounding), one under the
    # first as its tenth (without noise the series converges slowly, and is not used).
    out: FloatArray = rms * np.array(
        [np.interp(rms[t] ** 2, squares[:, t], _NOISE_GRID) for t in range(len(rms))]
    )
    return out


#: Fractions of the residuals' RMS at which :func:`_noise_before_rounding` evaluates the
#: decoded error, and about the most blocks a tag it takes.
_NOISE_GRID = np.linspace(0.1, 1.0, 10)
_NOISE_BLOCKS = 32


def _rounding_variance(
    gray: npt.NDArray[np.generic], corner: npt.NDArray[np.intp], steps: FloatArray
) -> FloatArray:
    """(K, 8, 8) the variance of the rounding error of each coefficient of the JPEG blocks
    whose top-left pixels (row, column) are ``corner`` (K, 2), under quantisation ``steps``.

    A coefficient the decoded block has off 0 was rounded to the nearest multiple of its
    step ``Q``: its error is uniform over the step, ``Q^2 / 12``. One at 0 was smaller than
    ``Q / 2``, and its error is itself: the variance of a normal value with
    ``|c| < Q / 2``, the normal's spread set by the share ``p0`` of these blocks that have
    that coefficient at 0 (``p0 = 2 Phi(Q / 2 sigma) - 1``). Where the step is coarse
    against what the sides put in the coefficient, the error of one at 0 is far under
    ``Q^2 / 12``; on the ``jpeg`` renders' blocks at the tags' sides, 0.04-0.07 of it
    (``data_synth``, JPEG quality 50-75), and 0.3-0.7 at quality 80-90."""
    if not steps.any():
        return np.zeros((len(corner), 8, 8))
    rows, columns = _block_pixels(corner)
    rows, columns = np.minimum(rows, gray.shape[0] - 1), np.minimum(columns, gray.shape[1] - 1)
    coefficients = dct_blocks(gray[rows, columns].astype(np.float64) - 128.0)
    half = steps / 2.0
    zero = np.abs(coefficients) < half
    p0 = np.clip(zero.mean(axis=0), 1e-3, 1.0 - 0.5 / len(corner))
    a = ndtri((1.0 + p0) / 2.0)  # half the step over the normal's sigma
    density = np.exp(-0.5 * a * a) / np.sqrt(2.0 * np.pi)
    truncated = (half / a) ** 2 * (1.0 - 2.0 * a * density / p0)
    out: FloatArray = np.where(zero, truncated, steps**2 / 12.0)
    return out


def _fit_edges(
    band: _Band,
    normal: FloatArray,
    rho: FloatArray,
    scale: FloatArray,
    steps: tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None,
    sides: tuple[FloatArray, FloatArray] | None = None,
    stretch: FloatArray | None = None,
    jpeg: _Jpeg | None = None,
    sharpening: FloatArray | None = None,
    cost_only: bool = False,
    halo_score: bool = False,
) -> _Fit:
    """Batched fit of ``A(tau) + B(tau) Phi((n.x - rho) / s)`` to the pixels of E edges, with
    the neighbouring cells' steps where ``steps`` (per pixel ``bits, depth, outer, reach``,
    :func:`_known_steps`) holds them (the module docstring).

    Pixels come flat (``band.edge`` telling whose they are, sorted). The per-pixel work is in
    float32 (coordinates are taken about each band's mean point, so float32 resolves 1e-5 px);
    parameters, sums and the solve are float64. The levels vary linearly along the edge
    (``A = A0 + A1 tau``, ``B = B0 + B1 tau``): a lighting gradient would otherwise tilt the
    fitted line. ``normal`` points out of the tag; ``scale`` (E,) is ideal pixels per image
    pixel across each edge, for the limits that are set in image pixels. With ``sides``
    (each edge's ends ``p``, ``q``; the edges four a tag, in a row), the tag's sides are
    fitted again with its pooled levels held (``POOL_LEVELS``, :func:`_pooled_levels`).
    With ``stretch`` (E, 2; :func:`_stretch_model`) the edge width follows the lens's stretch
    over the band: ``s`` is the width at the side's middle. With ``jpeg`` (the edges four a
    tag, in a row), the images' JPEG compression: the lines' covariance from its rounding,
    and on tags ``jpeg.plain`` the rounding's expected shift taken off the lines
    (:func:`_jpeg_lines`). With ``sharpening`` (E,), each edge's image's unsharp mask amount
    (:class:`_Sharpening`), the steps have its halos. With ``cost_only`` only the fit's
    ``cost`` is wanted: JPEG's share of the lines is not worked out. With ``halo_score``
    the fit's ``halo_score`` is worked out (:func:`_halo_score`).
    """
    n_edges = len(rho)
    layout = _Layout.of(band.edge, n_edges)
    safe_counts = np.maximum(layout.counts, 1)
    # Work about each band's mean point: better conditioned; rho is moved back at the end.
    origin = layout.per_edge(band.coords) / safe_counts[:, None]
    rel_x = band.coords[:, 0] - origin[band.edge, 0]
    rel_y = band.coords[:, 1] - origin[band.edge, 1]
    rho = rho - (normal * origin).sum(-1)
    signed = rel_x * normal[band.edge, 0] + rel_y * normal[band.edge, 1] - rho[band.edge]
    clearance = (_LEVEL_CLEARANCE_PX * scale)[band.edge]
    A, B, enough = _start(layout, band.values, band.edge, signed, clearance)
    near = None
    if steps is not None:
        _mask, bits, depth, outer, reach = layout.padded(*steps)
        near = _Neighbours(bits, depth, outer, reach)
    mask, values, tau, x, y = layout.padded(band.values, band.tau, rel_x, rel_y)
    widen = None
    if stretch is not None:
        per_pixel = 1.0 + stretch[band.edge, 0] * band.tau + stretch[band.edge, 1] * signed
        widen = layout.padded(np.clip(per_pixel, 0.5, 2.0))[1]
        widen[mask == 0.0] = 1.0
    px = _Pixels(mask, values, tau, x, y, near, widen)
    if sharpening is not None:
        _, amount, reach2 = layout.padded(
            sharpening[band.edge], (HALO_SIGMA_PX * scale[band.edge]) ** 2
        )
        px = px._replace(sharpening=_Sharpening(amount, reach2))
    censored, clipped_sides, longer = _censored_pixels(band, jpeg, layout)
    px = px._replace(censored=censored)
    # The band's reach from its mean point, for the stop test.
    extent = np.sqrt(
        np.maximum.reduceat((px.x * px.x + px.y * px.y).max(1), layout.first_block).astype(
            np.float64
        )
    )
    zero = np.zeros(n_edges)
    start = [
        np.arctan2(normal[:, 1], normal[:, 0]),
        rho,
        A,
        zero,
        B,
        zero,
        _BLUR_START_PX * scale,
        zero,
    ]
    params, cost, JtJ, residual, z = _gauss_newton(
        np.stack(start, -1), layout, px, extent, longer=longer
    )
    # The pixels that measured something: a clipped one is censored (a likelihood, not a
    # residual), so the residual variance is over the others.
    measured = layout.counts
    if band.clipped is not None:
        measured = measured - np.bincount(band.edge[band.clipped != 0], minlength=n_edges)
    pooled = levels_root = None
    if sides is not None and POOL_LEVELS:
        first_ok = enough & np.isfinite(params).all(1) & np.isfinite(JtJ).all(axis=(1, 2))
        squares = _measured_squares(cost, residual, layout, band, clipped_sides)
        levels, levels_root, pooled = _pooled_levels(
            params, JtJ, squares, measured, first_ok, *sides
        )
        if pooled.any():
            # Again, each side with its tag's levels held, from where it ended; the other
            # edges keep their first fit (held, then put back, so that an edge's result does
            # not depend on whether a tag batched with it is pooled).
            start_again = params.copy()
            start_again[np.ix_(pooled, _LEVELS)] = levels[pooled]
            free = np.zeros_like(params, dtype=bool)
            free[pooled] = True
            free[np.ix_(pooled, _LEVELS)] = False
            again = _gauss_newton(start_again, layout, px, extent, free, longer)
            blocks = pooled[layout.owner]
            params = np.where(pooled[:, None], again[0], params)
            cost = np.where(pooled, again[1], cost)
            JtJ = np.where(pooled[:, None, None], again[2], JtJ)
            residual = np.where(blocks[:, None], again[3], residual)
            z = np.where(blocks[:, None], again[4], z)
    n = np.stack([np.cos(params[:, _ALPHA]), np.sin(params[:, _ALPHA])], -1)
    cost = _measured_squares(cost, residual, layout, band, clipped_sides)
    rms = np.sqrt(cost / np.maximum(measured, 1))
    blur = params[:, _S] / scale
    contrast = np.abs(params[:, _B0])
    ok = enough & np.isfinite(params).all(1)
    ok &= (blur > _BLUR_RANGE[0]) & (blur < _BLUR_RANGE[1])
    ok &= (contrast > _MIN_CONTRAST) & (rms < _MAX_RMS_SHARE * contrast)
    line_cov, line_shared = _line_covariance(JtJ, cost, measured, n, origin, levels_root, pooled)
    flat = np.abs(z.reshape(-1)[layout.dest]) > _FLAT_Z
    final = residual.reshape(-1)[layout.dest].astype(np.float64)
    if band.clipped is not None:
        # A censored pixel's residual is its likelihood's gradient, not a measured error
        # (every clipped pixel's side is fitted as censored, _censored_pixels).
        final[band.clipped != 0] = 0.0
    factor = _correlation_inflation(final, band.edge, band.neighbours, n_edges, flat)
    modelled = np.zeros(n_edges, dtype=bool)
    if jpeg is not None:
        # JPEG's correlation of a plain tag's residuals is its rounding, which _jpeg_lines
        # models: they are not scaled for it too.
        modelled = np.repeat(jpeg.steps[jpeg.image].any(axis=(1, 2)) & jpeg.plain, 4)
        factor = np.where(modelled, 1.0, factor)
    if sides is not None:  # the levels' share, by their tag's sides' mean factor
        tag_factor = np.repeat(factor.reshape(-1, 4).mean(axis=1), 4)
        line_shared *= np.sqrt(tag_factor)[:, None, None]
    # A plain tag's lines get the covariance of its decoded pixels' error from _jpeg_lines,
    # the noise and the rounding together; the residuals', which take that same error as
    # independent pixels', is not added to it.
    line_cov *= np.where(modelled & (band.at is not None), 0.0, factor)[:, None, None]
    ok &= np.isfinite(line_cov).all(axis=(1, 2))
    alpha, rho_out = params[:, _ALPHA], params[:, _RHO] + (n * origin).sum(-1)
    score = None
    if halo_score:
        held = np.ones_like(params, dtype=bool)
        if pooled is not None:
            held[np.ix_(pooled, _LEVELS)] = False
        score = _halo_score(params, layout, px, held, scale)
    line_jpeg = None
    if jpeg is not None and band.at is not None and not cost_only:
        free = np.ones_like(params, dtype=bool)
        if pooled is not None:
            free[np.ix_(pooled, _LEVELS)] = False
        # The image noise under each tag: its sides' median residual RMS.
        noise = np.median(rms.reshape(-1, 4), axis=1)
        shift, line_jpeg = _jpeg_lines(params, layout, px, band, origin, jpeg, free, noise)
        shift = np.where(np.isfinite(shift), shift, 0.0).reshape(-1, 2)
        alpha = alpha - shift[:, 0]
        rho_out = rho_out - shift[:, 1]
        n = np.stack([np.cos(alpha), np.sin(alpha)], -1)
    return _Fit(
        n,
        rho_out,
        params[:, _S],
        params[:, _B0],
        ok,
        line_cov,
        line_shared,
        line_jpeg,
        cost,
        score,
    )


def _halo_score(
    params: FloatArray,
    layout: _Layout,
    px: _Pixels,
    free: npt.NDArray[np.bool_],
    scale: FloatArray,
) -> FloatArray:
    """Per edge (E, 2), at the fit's end: ``H'r`` and ``H'H`` for the part of the halos'
    derivative ``H`` that the fit's ``free`` parameters do not hold, so that their ratio
    is the unsharp mask amount the residuals ``r`` point to, to first order from none.

    ``H`` is each step's ``Phi(w) - Phi(r w)`` (:class:`_Sharpening` at an amount of 0),
    the border's, the data cells' and the quiet zone's, at its height. A side whose quiet
    zone's edge lies at the band's limit can fit that step's level to any size, so it counts
    at no more than the border's."""
    state, J, inverse = _linear_response(params, layout, px, free)
    pb = params[layout.owner].astype(np.float32)
    s = _pixel_width(pb, px)
    reach = (HALO_SIGMA_PX * scale[layout.owner]).astype(np.float32)[:, None]
    r = (s / np.sqrt(s * s + reach * reach)).astype(np.float32, copy=False)
    step = pb[:, _B0 : _B0 + 1] + pb[:, _B1 : _B1 + 1] * px.tau
    H = step * (state.cdf - _gauss_cdf(r * state.z))
    if px.near is not None and state.near is not None:
        at = state.near
        H += step * px.near.bits * (at.cdf_u - _gauss_cdf(r * at.u))
        bound = np.abs(pb[:, _B0 : _B0 + 1])
        outer = np.clip(pb[:, _C : _C + 1], -bound, bound)
        H += outer * px.near.outer * (at.cdf_v - _gauss_cdf(r * at.v))
    H *= px.mask
    if state.live is not None:
        H *= state.live

    def per_edge(x: FloatArray) -> FloatArray:
        out: FloatArray = np.add.reduceat(x.astype(np.float64), layout.first_block, axis=0)
        return out

    JtH = per_edge(np.matmul(J, H[:, :, None])[:, :, 0])
    Jtr = per_edge(np.matmul(J, state.residual[:, :, None])[:, :, 0])
    HtH = per_edge(np.einsum("ij,ij->i", H, H)[:, None])[:, 0]
    Htr = per_edge(np.einsum("ij,ij->i", H, state.residual)[:, None])[:, 0]
    with np.errstate(all="ignore"):
        held = (inverse @ JtH[:, :, None])[:, :, 0]
        out = np.stack([Htr - (Jtr * held).sum(1), HtH - (JtH * held).sum(1)], -1)
    return np.where(np.isfinite(out), out, 0.0)


def _measured_squares(
    cost: FloatArray,
    residual: Float32Array,
    layout: _Layout,
    band: _Band,
    censoring: npt.NDArray[np.bool_] | None,
) -> FloatArray:
    """Each edge's sum of squared residuals over its pixels that measured (not at the
    image's limit), for the residual variance: the fit's ``cost`` but on the sides of
    ``censoring`` (E,), whose cost also holds their censored pixels' likelihood
    (:func:`_censored`)."""
    if censoring is None or band.clipped is None or not censoring.any():
        return cost
    final = residual.reshape(-1)[layout.dest].astype(np.float64)
    kept = band.clipped == 0
    squares = np.bincount(band.edge[kept], final[kept] ** 2, minlength=len(cost))
    return np.where(censoring, squares, cost)


#: The least spread (grey levels) of the error a clipped side's pixels are given
#: (:func:`_censored_pixels`).
MIN_CENSORED_SIGMA = 1.0


def _censored_pixels(
    band: _Band, jpeg: _Jpeg | None, layout: _Layout
) -> tuple[_Censored | None, npt.NDArray[np.bool_] | None, npt.NDArray[np.bool_] | None]:
    """:class:`_Censored` for the sides with a pixel at its image's limit in their band
    (whose fit then models the decoder's clamp, :func:`_censored`), which sides those are
    (E,), and which of them are in a compressed image (E,); None three times where there
    are none.

    The rounding's spread in a block that holds a step is taken from the image's low steps
    (``jpeg``): the pixel variance of uniform rounding, ``Q^2 / 12`` each, of the
    coefficients ``u + v <= 4`` (those a step puts off 0), over the block's 64 pixels; at
    least ``MIN_CENSORED_SIGMA``, which is what a raw image gets. Rough, and the fit barely
    depends on it: on a saturated tag at quality 50, spreads of 3, 6 and 10 grey levels gave
    sides within 0.01 px of each other. An image whose compression was not read back (a JPEG
    of quality 95 or more, its steps too fine to read under the noise) is fitted as raw,
    though its rounding too takes a saturated white off the limit (docs/conventions.md)."""
    if band.clipped is None or band.limits is None:
        return None, None, None
    n_edges = len(layout.counts)
    censoring = np.bincount(band.edge[band.clipped != 0], minlength=n_edges) > 0
    spread = np.zeros(n_edges)
    reach = np.full(n_edges, np.inf)
    if jpeg is not None:
        u, v = np.indices((8, 8))
        low = (u + v <= 4) & (u + v > 0)
        per_image = np.sqrt((jpeg.steps[:, low] ** 2).sum(axis=1) / 12.0 / 64.0)
        spread = np.repeat(per_image[jpeg.image], 4)
        reach = np.where(spread > 0, 0.0, reach)
    on = censoring[band.edge]
    sigma = np.where(on, np.maximum(spread, MIN_CENSORED_SIGMA)[band.edge], 0.0)
    low, high = band.limits.T
    sign = np.where(on, band.clipped, 0).astype(np.float64)
    limit = np.where(sign > 0, high, low)
    lower, upper = low - reach[band.edge], high + reach[band.edge]
    _mask, sigma_px, lower_px, upper_px, sign_px, limit_px = layout.padded(
        sigma, lower, upper, sign, limit
    )
    censored = _Censored(sigma_px, lower_px, upper_px, sign_px, limit_px, censoring[layout.owner])
    return censored, censoring, censoring & (reach == 0.0)


#: Image pixels either side of a side's middle where :func:`_stretch_model` measures the
#: stretch's change across the band.
_STRETCH_REACH_PX = 2.0


def _stretch_model(quads: FloatArray, camera: Camera, normal: FloatArray) -> FloatArray:
    """How the image's blur, seen in ideal pixels across each side, changes over the side's
    band, relative to the side's middle: (4 T, 2), per unit of ``tau`` (-1 at the side's
    first corner, 1 at its second) and per ideal pixel out of the tag (``normal``, (4 T, 2),
    ideal, out of the tag).

    The image's blur is the same everywhere in the image; in ideal pixels, where the fit
    runs, an isotropic blur of sigma has sigma ``|J' n|`` across a line of normal ``n`` (J the
    undistortion's Jacobian), wider where the lens stretches more. On a fisheye a large
    tag's band widens outwards from the image centre, and a symmetric step fitted to that
    lopsided one sat 0.007 px out of the tag (cells over 10 px, blur 0.8; 0.019 at blur 1.2).
    """
    after, across, middle = _side_frames(quads)
    reach = _STRETCH_REACH_PX
    places = np.stack(
        [middle, quads, after, middle + reach * across, middle - reach * across]
    ).reshape(5, -1, 2)  # (5, 4 T, 2)
    step = 0.5 * np.eye(2)
    probes = np.stack([places + step[0], places - step[0], places + step[1], places - step[1]])
    ideal = camera.undistort_points(probes.reshape(-1, 2)).reshape(probes.shape)
    jx, jy = ideal[0] - ideal[1], ideal[2] - ideal[3]  # (5, 4 T, 2): d ideal / d image
    width = np.hypot((jx * normal).sum(-1), (jy * normal).sum(-1))  # (5, 4 T)
    centres = 0.25 * ideal.sum(axis=0)
    offset = ((centres[3] - centres[4]) * normal).sum(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        along_rate = 0.5 * (width[2] - width[1]) / width[0]
        across_rate = (width[3] - width[4]) / width[0] / offset
    model = np.stack([along_rate, across_rate], -1)
    return np.asarray(np.where(np.isfinite(model), model, 0.0))


def _side_frames(quads: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """For each side i of quads (T, 4, 2), from corner i to corner i + 1: that next corner,
    the unit vector across the side (image pixels) and the side's middle, each (T, 4, 2)."""
    after = np.roll(quads, -1, axis=1)
    along = after - quads
    across = np.stack([along[..., 1], -along[..., 0]], -1)
    across /= np.maximum(np.linalg.norm(across, axis=-1, keepdims=True), 1e-12)
    return after, across, 0.5 * (quads + after)


def _scale_across(quads: FloatArray, camera: Camera | None) -> FloatArray:
    """Ideal (undistorted) pixels per image pixel across each side of each quad, (T, 4),
    measured over one image pixel at the side's midpoint."""
    if camera is None:
        return np.ones(quads.shape[:2])
    _after, across, middle = _side_frames(quads)
    ends = camera.undistort_points(np.stack([middle - 0.5 * across, middle + 0.5 * across]))
    return np.asarray(np.maximum(np.linalg.norm(ends[1] - ends[0], axis=-1), 1e-6))


def _intersect(normals: FloatArray, rho: FloatArray) -> FloatArray:
    """Corner i of each quad where side i-1 meets side i; lines ``n . x = rho``, (T, 4, ...).

    Near-parallel sides give NaN."""
    prev_n, prev_rho = np.roll(normals, 1, axis=1), np.roll(rho, 1, axis=1)
    det = prev_n[..., 0] * normals[..., 1] - prev_n[..., 1] * normals[..., 0]
    safe = np.where(np.abs(det) < 1e-9, np.nan, det)
    return np.stack(
        [
            (prev_rho * normals[..., 1] - rho * prev_n[..., 1]) / safe,
            (prev_n[..., 0] * rho - normals[..., 0] * prev_rho) / safe,
        ],
        -1,
    )


#: Points per side, and fixed-point rounds, of :func:`straighten_corners`.
_CURVE_POINTS, _STRAIGHTEN_ROUNDS = 16, 3


def _line_fit_corners(corners: FloatArray, camera: Camera) -> FloatArray:
    """The corners a detector that fits straight lines in the image reports for a quad whose
    true corners are ``corners`` (T, 4, 2): each side is straight in ideal pixels, curved in
    the image; a least-squares line through its image meets its neighbours'."""
    ideal = camera.undistort_points(corners)
    t = (np.arange(_CURVE_POINTS) + 0.5) / _CURVE_POINTS
    start, end = ideal, np.roll(ideal, -1, axis=1)
    along = start[:, :, None] + t[None, None, :, None] * (end - start)[:, :, None]
    curve = camera.distort_points(along.reshape(-1, 2)).reshape(along.shape)  # (T, 4, N, 2)
    centre = curve.mean(axis=2)
    _u, _s, vt = np.linalg.svd(curve - centre[:, :, None])
    normals = vt[:, :, 1]  # least-squares line: across the points' main direction
    rho = (normals * centre).sum(-1)
    out: FloatArray = _intersect(normals, rho)  # side i runs from corner i to corner i+1
    return out


def straighten_corners(corners: FloatArray, camera: Camera) -> FloatArray:
    """Corners of quads found by fitting straight lines in a distorted image, moved to where
    the sides, straight in ideal pixels, really meet.

    The AprilTag library fits a line to each side's edge pixels in the image; with lens
    distortion the sides are curves, and the lines' intersections sit off the corners
    (outwards from the image centre with barrel and fisheye lenses). This finds corners whose
    line-fit image is the detector's: ``c <- c + (detected - line_fit(c))``, a few rounds.
    On a fisheye room walk (fx 620) the corners the edge fit leaves alone moved from 0.041 px
    outwards on average to 0.0005 px, their error from 0.116 to 0.100 px (median).

    Parameters
    ----------
    corners : ndarray, shape (T, 4, 2)
        The detector's corners, in posekit's order.
    camera : Camera
        With distortion (else the corners come back as they are).

    Returns
    -------
    ndarray, shape (T, 4, 2)
    """
    detected: FloatArray = np.array(corners, dtype=np.float64).reshape(-1, 4, 2)
    if not camera.has_distortion or len(detected) == 0:
        return detected
    estimate = detected.copy()
    for _ in range(_STRAIGHTEN_ROUNDS):
        estimate = estimate + (detected - _line_fit_corners(estimate, camera))
    ok = np.isfinite(estimate).all(axis=(1, 2))
    out: FloatArray = np.where(ok[:, None, None], estimate, detected)
    return out


def refine_quads(
    gray: npt.NDArray[np.generic],
    corners: FloatArray,
    width_at_border: npt.ArrayLike,
    camera: Camera | None = None,
    *,
    max_shift: float = MAX_SHIFT_PX,
    sharpening: float | None = None,
) -> list[EdgeFit]:
    """Refine the corners of several tags at once by fitting their sides.

    Parameters
    ----------
    gray : ndarray, shape (H, W)
    corners : ndarray, shape (T, 4, 2)
        The detector's corners in posekit's order.
    width_at_border : array_like of int, shape (T,)
        Cells across each detection square (``Family.width_at_border``); bounds the band.
    camera : Camera, optional
        With lens distortion, sides are fitted in undistorted coordinates.
    max_shift : float
        A fit that moves a corner further than this (pixels) is refused.
    sharpening : float, optional
        The amount of the unsharp mask the camera sharpened the image with (0 for none);
        by default it is found in the image (:func:`refine_quads_many`).

    Returns
    -------
    list of EdgeFit
        One per tag; ``ok`` is False (and the input corners kept) where a side cannot be fitted.
    """
    return refine_quads_many(
        [gray], [corners], [width_at_border], camera, max_shift=max_shift, sharpening=sharpening
    )[0]


def refine_quads_many(
    grays: Sequence[npt.NDArray[np.generic]],
    corners: Sequence[FloatArray],
    width_at_border: Sequence[npt.ArrayLike],
    camera: Camera | None = None,
    *,
    max_shift: float = MAX_SHIFT_PX,
    cells: Sequence[Sequence[npt.ArrayLike | None]] | None = None,
    quantisation: Sequence[Quantisation | None] | None = None,
    sharpening: float | None = None,
) -> list[list[EdgeFit]]:
    """:func:`refine_quads` for several images (one camera) in one fit, per image the same
    result: every side's fit runs on its own, so it does not depend on the others, but the
    fit's fixed cost is paid once.

    ``cells``, per image and per tag, is the decoded tag as printed (``printed_cells``: True
    = white, quiet zone included) or None. Tags with cells under ``MODEL_CELL_PX`` whose
    cells are given are fitted with their data cells and quiet zone edge modelled, down to
    ``MIN_CELL_PX_KNOWN`` (the module docstring); the others with the plain step, down to
    ``MIN_CELL_PX``. ``quantisation``, per image, is its JPEG compression
    (``posekit.jpeg.Quantisation``) or None: the corners' covariance then holds the rounding's
    error, which moves a whole side, and tags with cells of ``JPEG_MODEL_CELL_PX`` or more
    have its expected part taken off their sides (:func:`_jpeg_lines`). ``sharpening`` is the
    amount of the unsharp mask the camera sharpened its images with (:class:`_Sharpening`;
    0 for none), or None to find it in each image (:func:`_image_sharpening`)."""
    quads_per_image = [np.asarray(c, dtype=np.float64).reshape(-1, 4, 2) for c in corners]
    sizes = [len(q) for q in quads_per_image]
    if sum(sizes) == 0:
        return [[] for _ in sizes]
    use_camera = camera if camera is not None and camera.has_distortion else None
    quads = np.concatenate(quads_per_image)
    sides = np.linalg.norm(np.roll(quads, -1, axis=1) - quads, axis=2)  # (T, 4), image px
    across = np.concatenate([np.asarray(c, dtype=np.float64).reshape(-1) for c in width_at_border])
    cell_px = sides.min(axis=1) / across
    # The cells are modelled where their steps reach the band (cells under MODEL_CELL_PX).
    printed = [
        c if small else None
        for c, small in zip(_printed_cells(cells, sizes), cell_px < MODEL_CELL_PX, strict=True)
    ]
    # Tags with cells smaller than the fit takes are not fitted at all (each side's fit is its
    # own, so leaving them out changes no other): on real photos most of the small tags.
    modelled = np.array([c is not None for c in printed])
    fitted = np.flatnonzero(cell_px >= np.where(modelled, MIN_CELL_PX_KNOWN, MIN_CELL_PX))
    fits = [
        EdgeFit(quad.copy(), False, np.full(4, np.nan), np.full(4, np.nan), 0.0) for quad in quads
    ]
    if len(fitted):
        image = np.repeat(np.arange(len(sizes)), sizes)[fitted]
        chosen = [printed[i] for i in fitted]
        subset = (quads[fitted], across[fitted], cell_px[fitted], chosen)
        jpeg = None
        if quantisation is not None and any(q is not None for q in quantisation):
            none = np.zeros((8, 8))
            steps = np.stack([none if q is None else q.table for q in quantisation])
            plain = cell_px[fitted] >= JPEG_MODEL_CELL_PX
            jpeg = _Jpeg(grays, image, steps, plain, use_camera)
        done = _fit_tags(grays, image, *subset, use_camera, max_shift, jpeg, sharpening)
        for i, fit in zip(fitted, done, strict=True):
            fits[i] = fit
    bounds = itertools.accumulate(sizes, initial=0)
    return [fits[a:b] for a, b in itertools.pairwise(bounds)]


def _fit_tags(
    grays: Sequence[npt.NDArray[np.generic]],
    image: npt.NDArray[np.intp],
    quads: FloatArray,
    across: FloatArray,
    cell_px: FloatArray,
    printed: Sequence[npt.NDArray[np.bool_] | None],
    use_camera: Camera | None,
    max_shift: float,
    jpeg: _Jpeg | None = None,
    sharpening: float | None = None,
) -> list[EdgeFit]:
    """The edge fit of tags (T, 4, 2) in the images ``grays[image]`` (``image`` (T,), sorted),
    ``across`` cells from side to side, ``cell_px`` (T,) image pixels a cell along the
    shortest side, their cells where ``printed`` gives them, their images' JPEG compression
    where ``jpeg`` gives it (:func:`_jpeg_lines`), with the halos of ``sharpening``: an
    amount, or None for each image's own (:func:`_image_sharpening`; an image found not
    sharpened is fitted with the plain model)."""
    tags = _Tags(grays, image, quads, across, cell_px, printed)
    done: list[tuple[npt.NDArray[np.intp], _Fit]] = []
    if sharpening is None:
        amount, done = _image_sharpening(tags, use_camera, jpeg)
    else:
        amount = np.full(len(grays), float(sharpening))
    # The tags still to fit: the unsharpened images' with the plain model, the others' with
    # their halos (an image's tags all in its sharpening sample already have their plain fit).
    left = np.ones(len(image), dtype=bool)
    for rows, _ in done:
        left[rows] = False
    sharp = amount[image] > 0
    for group in (left & ~sharp, left & sharp):
        rows = np.flatnonzero(group)
        if len(rows):
            halos = np.repeat(amount[image[rows]], 4) if sharp[rows[0]] else None
            fitted = _sides(tags.taken(rows), use_camera).fit(_jpeg_of(jpeg, rows), halos)
            done.append((rows, fitted))
    fit = done[0][1] if len(done) == 1 else _Fit.gathered(done, len(image))
    scale = _scale_across(quads, use_camera).reshape(-1)
    blur = (fit.blur / scale).reshape(-1, 4)  # image pixels
    contrast = fit.contrast.reshape(-1, 4)
    n_fit = fit.normal.reshape(-1, 4, 2)
    refined = _intersect(n_fit, fit.rho.reshape(-1, 4))
    # Near-parallel sides meet nowhere; judged here, before a lens map hides the NaN.
    finite = np.isfinite(refined).all(axis=(1, 2))
    ideal_corners = np.nan_to_num(refined)
    line_cov = fit.line_cov.copy()
    line_cov[:, 1, 1] += _phase_variance(quads).reshape(-1) * scale**2
    corner_cov = _corner_covariance(
        n_fit,
        ideal_corners,
        line_cov.reshape(-1, 4, 2, 2),
        fit.line_shared.reshape(-1, 4, 2, 6),
        fit.line_jpeg,
    )
    if use_camera is not None:
        refined = use_camera.distort_points(ideal_corners)
        J = corners_jacobian(use_camera.distort_points, ideal_corners)  # (T, 8, 8)
        corner_cov = J @ corner_cov @ J.transpose(0, 2, 1)
    shift = np.linalg.norm(refined - quads, axis=2).max(axis=1)
    good = fit.ok.reshape(-1, 4).all(axis=1) & finite & (shift <= max_shift)
    return [
        EdgeFit(
            refined[i].copy() if good[i] else quads[i].copy(),
            bool(good[i]),
            blur[i].copy(),
            contrast[i].copy(),
            float(shift[i]) if good[i] else 0.0,
            corner_cov[i].copy() if good[i] else None,
            float(amount[image[i]]),
        )
        for i in range(len(quads))
    ]


class _Tags(NamedTuple):
    """The tags of a fit (T of them) and their images, as :func:`_fit_tags` takes them."""

    grays: Sequence[npt.NDArray[np.generic]]
    image: npt.NDArray[np.intp]  # (T,) sorted
    quads: FloatArray
    across: FloatArray
    cell_px: FloatArray
    printed: Sequence[npt.NDArray[np.bool_] | None]

    def taken(self, rows: npt.NDArray[np.intp]) -> _Tags:
        """The tags ``rows`` (their images in order), a tag as often as it is named."""
        if len(rows) == len(self.image) and (rows == np.arange(len(rows))).all():
            return self
        chosen = [self.printed[int(i)] for i in rows]
        return _Tags(
            self.grays,
            self.image[rows],
            self.quads[rows],
            self.across[rows],
            self.cell_px[rows],
            chosen,
        )


class _Sides(NamedTuple):
    """:func:`_fit_edges`' inputs for the sides of some tags (:func:`_sides`)."""

    band: _Band
    normal: FloatArray
    rho: FloatArray
    scale: FloatArray
    steps: tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None
    ends: tuple[FloatArray, FloatArray]
    stretch: FloatArray | None

    def fit(
        self,
        jpeg: _Jpeg | None,
        sharpening: FloatArray | None = None,
        cost_only: bool = False,
        halo_score: bool = False,
    ) -> _Fit:
        return _fit_edges(
            self.band,
            self.normal,
            self.rho,
            self.scale,
            self.steps,
            self.ends,
            self.stretch,
            jpeg,
            sharpening,
            cost_only,
            halo_score,
        )


def _sides(tags: _Tags, use_camera: Camera | None) -> _Sides:
    """The bands, start lines and neighbouring cells' steps of the tags' sides, for
    :func:`_fit_edges`."""
    grays, image, quads, across, cell_px, printed = tags
    ideal = use_camera.undistort_points(quads) if use_camera is not None else quads
    # Band and blur are chosen in image pixels; the fit runs in ideal ones. ``scale``: ideal
    # pixels per image pixel across each side (1 without distortion; 3 and more at the rim
    # of a fisheye image).
    scale = _scale_across(quads, use_camera)  # (T, 4)
    # The band is narrower than the cells next to it: the tag's smallest cell and the
    # border's depth across the side where it is shallowest, in image pixels. A tilted tag's
    # cells are foreshortened across its long sides, most at their far ends: there a band as
    # wide as the shortest side's cells reached into the data cells, and, where they are
    # modelled, past the step back to white that the model places (a tag16h5 at 47 deg, 3.8 px
    # cells: rotation 0.09 deg with the plain step, 0.20 modelled, 0.17 with the band kept
    # inside the border).
    p = ideal.reshape(-1, 2)
    q = np.roll(ideal, -1, axis=1).reshape(-1, 2)
    along = q - p
    normal = np.stack([along[:, 1], -along[:, 0]], -1) / np.linalg.norm(along, axis=1)[:, None]
    rho = (normal * p).sum(-1)
    centre = np.repeat(ideal.mean(axis=1), 4, axis=0)
    inward = (normal * centre).sum(-1) - rho > 0
    normal = np.where(inward[:, None], -normal, normal)  # out of the tag
    rho = np.where(inward, -rho, rho)
    into = -normal.reshape(-1, 4, 2)
    depth = _border_depth(ideal, across, into) / scale
    clear_px = np.fmin(cell_px[:, None], depth)  # NaN for a degenerate quad
    scale = scale.reshape(-1)
    edge_width = np.clip(0.8 * clear_px, 1.2, 3.0).reshape(-1) * scale
    margin = 0.5 * edge_width + scale
    band = _band(
        grays,
        np.repeat(image, 4),
        p,
        q,
        edge_width,
        margin,
        use_camera,
        _neighbour_lines(normal, rho),
    )
    steps = _known_steps(band, ideal, normal, printed, across, _BLUR_START_PX * scale)
    stretch = None
    if use_camera is not None and use_camera.has_distortion and STRETCH_BLUR:
        stretch = _stretch_model(quads, use_camera, normal)
    return _Sides(band, normal, rho, scale, steps, (p, q), stretch)


#: The blur (image pixels) of the unsharp mask a camera is taken to sharpen with.
HALO_SIGMA_PX = 1.0
#: The largest unsharp mask amount a fit takes (``Detector``'s ``sharpening``).
MAX_SHARPENING = 4.0
#: The amounts of unsharp masking tried on an image's sample of tags, and how many tags (its
#: first) the sample holds.
_SHARPENING_AMOUNTS = (1.0, 2.0)
_SHARPENING_SAMPLE = 2
#: The amount a sample's plain residuals must point to, to first order, for its image to
#: be tried with halos (:func:`_halo_score`). On renders (20 scenes a preset, seeds 0 and
#: 1) the sharpened `photo` images point to 0.046-0.36; raw images mostly under 0.02
#: (`standard` -0.04 to 0.005), and JPEG's ringing to 0.03-0.3, which the halos' fit then
#: refuses (``SHARPENING_GAIN``).
_HALO_POINTED = 0.02
#: The share of its plain fit's residual squares that the halos of an amount of 1 must take
#: off an image's sample for the image to be taken as sharpened.
SHARPENING_GAIN = 0.1


def _jpeg_of(jpeg: _Jpeg | None, rows: npt.NDArray[np.intp]) -> _Jpeg | None:
    """``jpeg`` for the tags ``rows``, as :meth:`_Tags.taken`."""
    if jpeg is None:
        return None
    return jpeg._replace(image=jpeg.image[rows], plain=jpeg.plain[rows])


def _image_sharpening(
    tags: _Tags, use_camera: Camera | None, jpeg: _Jpeg | None
) -> tuple[FloatArray, list[tuple[npt.NDArray[np.intp], _Fit]]]:
    """Each image's unsharp mask amount (n_images,), 0 where its camera did not sharpen it,
    and the plain fit of the tags of the unsharpened images whose tags are all in the
    sample (their indices and their fit; none, or one such pair).

    A camera's sharpening puts a halo on both sides of each step (:class:`_Sharpening`),
    which the plain model cannot follow: a small tag's sides come out too far in or out
    (their cells' steps' halos reach their band), and its covariance does not hold that.
    The amount is the camera's, so it is found once for each image, on a sample of its tags
    (its first ``_SHARPENING_SAMPLE``): their sides are fitted (:func:`_fit_edges`) without
    halos; where their residuals point to halos at all (:func:`_halo_score`, an amount of
    ``_HALO_POINTED`` or more, to first order), with those of the first of
    ``_SHARPENING_AMOUNTS``, all images' in one batch. An image whose halos of that amount
    take ``SHARPENING_GAIN`` or more of the plain fit's residual squares off is sharpened;
    its sample is fitted with the other amounts too, and its amount is the vertex of the
    parabola through the least squares and its neighbours. The squares are compared at the
    same parameters (the amount is not fitted, so it takes no freedom) and over the same
    sides: a sampled tag counts where every amount's fit took it."""
    image = tags.image
    n_images = len(tags.grays)
    amount = np.zeros(n_images)
    reused: list[tuple[npt.NDArray[np.intp], _Fit]] = []
    rank = np.arange(len(image)) - np.searchsorted(image, image)  # within its image (sorted)
    sample = np.flatnonzero(rank < _SHARPENING_SAMPLE)
    if not len(sample):
        return amount, reused
    grid = np.array((0.0, *_SHARPENING_AMOUNTS))
    # (sample, amounts): each sampled tag's squares; the plain fit's is the one the image
    # keeps where all its tags are sampled and it is not sharpened.
    table = np.full((len(sample), len(grid)), np.nan)
    plain_fit = _sides(tags.taken(sample), use_camera).fit(_jpeg_of(jpeg, sample), halo_score=True)
    assert plain_fit.cost is not None
    took = plain_fit.ok.reshape(-1, 4).all(axis=1)
    table[:, 0] = np.where(took, plain_fit.cost.reshape(-1, 4).sum(axis=1), np.nan)

    def tried(picked: npt.NDArray[np.bool_], levels: npt.NDArray[np.intp]) -> None:
        """The squares of the ``picked`` sampled tags with each of the halos ``grid[levels]``
        (each tag once per amount, next to each other: the images stay in order)."""
        rows = np.repeat(sample[picked], len(levels))
        amounts = np.repeat(np.tile(grid[levels], picked.sum()), 4)
        sides = _sides(tags.taken(rows), use_camera)
        probe = sides.fit(_jpeg_of(jpeg, rows), amounts, cost_only=True)
        assert probe.cost is not None
        took = probe.ok.reshape(-1, len(levels), 4).all(axis=2)
        squares = probe.cost.reshape(-1, len(levels), 4).sum(axis=2)
        table[np.ix_(picked, levels)] = np.where(took, squares, np.nan)

    sample_image = image[sample]
    # The first amount on the samples whose residuals point to halos at all; the others on
    # the images it finds sharpened.
    assert plain_fit.halo_score is not None
    score = (
        np.where(np.repeat(took, 4)[:, None], plain_fit.halo_score, 0.0)
        .reshape(-1, 4, 2)
        .sum(axis=1)
    )
    towards, along = (np.bincount(sample_image, score[:, k], n_images) for k in range(2))
    with np.errstate(all="ignore"):
        pointed = towards / along
    pointing = np.isin(sample_image, np.flatnonzero(pointed >= _HALO_POINTED))
    if pointing.any():
        tried(pointing, np.array([1]))
    sharp = []
    for i in np.unique(sample_image):
        mine = (sample_image == i) & np.isfinite(table[:, :2]).all(axis=1)
        plain, with_halos = table[mine, :2].sum(axis=0)
        # (A noise-free render's plain fit can leave no squares at all.)
        if plain > 0 and 1.0 - with_halos / plain >= SHARPENING_GAIN:
            sharp.append(i)
    counts = np.bincount(image, minlength=n_images)
    whole = (counts[sample_image] <= _SHARPENING_SAMPLE) & ~np.isin(sample_image, sharp)
    if whole.any():
        reused.append((sample[whole], plain_fit.taken(whole)))
    if not sharp:
        return amount, reused
    tried(np.isin(sample_image, sharp), np.arange(2, len(grid)))
    usable = np.isfinite(table).all(axis=1)
    for i in sharp:
        if not (usable & (sample_image == i)).any():
            continue
        total = table[usable & (sample_image == i)].sum(axis=0)
        best = int(np.argmin(total))
        if 0 < best < len(grid) - 1:
            # The vertex of the parabola through the least squares and its neighbours.
            c_lo, c_mid, c_hi = total[best - 1 : best + 2]
            curvature = c_lo - 2.0 * c_mid + c_hi
            step = grid[best] - grid[best - 1]
            vertex = grid[best] + 0.5 * step * (c_lo - c_hi) / max(curvature, 1e-12)
            amount[i] = np.clip(vertex, grid[best - 1], grid[best + 1])
        else:
            amount[i] = grid[best]
    return amount, reused


#: RMS (image pixels) of a side's fitted offset over its sub-pixel phase when the side lies
#: along a pixel row or column and the image was filtered after its pixels integrated, as
#: a camera's demosaicing and sharpening do and as data_synth's default blur does. The edge
#: model blurs before the pixels integrate (a lens's blur), and a discrete filter of the
#: integrated pixels moves the edge's profile periodically with where the edge falls in its
#: pixel. On noise-free renders of a fronto 0.10 m tag along the pixel axes, 20 phases each:
#: 0.014-0.019 px at blur 0.5-1.2 and cells of 4.5-7.5 px, against 0.004 px blurred before
#: the pixels integrate; a tag turned by 2 deg sweeps the phases and 0.0014-0.004 px remain
#: (:func:`_phase_variance`).
PHASE_ERROR_PX = 0.016


def _phase_variance(quads: FloatArray) -> FloatArray:
    """(T, 4) each side's variance of offset (image pixels squared) from the sub-pixel phase
    (``PHASE_ERROR_PX``). A side from p to q crosses ``n = min(|dx|, |dy|)`` pixel rows or
    columns, and so sweeps n periods of that error, which its fit averages. A sinusoid's
    mean over n periods from a random start has an RMS of ``|sin(pi n)| / (pi n)`` of its
    own, whose square is ``1 / (2 pi^2 n^2)`` on average over n's fraction;
    ``1 / (1 + 2 pi^2 n^2)`` joins that to 1 at n = 0."""
    along = np.roll(quads, -1, axis=1) - quads
    periods = np.abs(along).min(axis=2)
    variance: FloatArray = PHASE_ERROR_PX**2 / (1.0 + 2.0 * (np.pi * periods) ** 2)
    return variance


def _neighbour_lines(normal: FloatArray, rho: FloatArray) -> FloatArray:
    """(4 T, 2, 3): for each side of T quads, given as lines ``normal . x = rho`` (4 T, a
    quad's sides in order, ``normal`` unit), the lines of the sides before it (through its
    first corner) and after it (through its second), as ``(nx, ny, c)``; ``(0, 0, inf)``,
    out of every band's reach, where the corner is within ``ACUTE_COS`` of a right angle (or
    a side is degenerate)."""
    lines = np.concatenate([normal, rho[:, None]], -1).reshape(-1, 4, 3)
    out: FloatArray = np.stack(
        [np.roll(lines, 1, axis=1).reshape(-1, 3), np.roll(lines, -1, axis=1).reshape(-1, 3)], 1
    )
    cos = np.abs((out[:, :, :2] * normal[:, None, :]).sum(-1))
    out[~(cos >= ACUTE_COS)] = (0.0, 0.0, np.inf)  # NaN for a degenerate side: far too
    return out


def _printed_cells(
    cells: Sequence[Sequence[npt.ArrayLike | None]] | None, sizes: Sequence[int]
) -> list[npt.NDArray[np.bool_] | None]:
    """One (n, n) array of the printed tag per tag (True = white, quiet zone included), or
    None where the tag's cells are not known."""
    total = int(sum(sizes))
    if cells is None:
        return [None] * total
    flat = [None if c is None else np.asarray(c, dtype=bool) for per in cells for c in per]
    if len(flat) != total or [len(per) for per in cells] != list(sizes):
        raise InvalidInputError(f"Expected cells for each of the {total} tags, got {len(flat)}.")
    return flat


def _inner_rows(printed: npt.NDArray[np.bool_], width: int) -> tuple[FloatArray, int]:
    """The cells just inside the border along each side, from the side's first corner (4, W),
    and the quiet zone's width in cells, of a printed tag (True = white)."""
    quiet = (len(printed) - width) // 2
    c = printed[quiet : quiet + width, quiet : quiet + width].astype(np.float64)
    rows = np.stack([c[1, :], c[:, width - 2], c[width - 2, ::-1], c[::-1, 1]])
    return rows, quiet


def _known_steps(
    band: _Band,
    ideal: FloatArray,
    outward: FloatArray,
    printed: Sequence[npt.NDArray[np.bool_] | None],
    across: FloatArray,
    blur: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None:
    """What the printed cells put in each band pixel besides its own side's step, for the
    sides of tags (``ideal`` (T, 4, 2), ``outward`` their unit normals (4 T, 2)):

    - ``bits``: how white the data cell inside the border is at the pixel's place along the
      side (blurred along it by ``blur``, ideal px, per edge); ``depth``: the border's depth
      there (ideal px), where the step back to that white lies;
    - ``outer`` (1 or 0) and ``reach``: whether the quiet zone's outer edge is modelled, and
      its distance out of the line (ideal px);

    the depths from each tag's homography (the detector's corners); None where no tag's cells
    are known.
    """
    T = len(ideal)
    known = np.array([c is not None for c in printed])
    if not known.any():
        return None
    width = across.astype(np.intp)
    rows = np.zeros((T, 4, int(width.max())))
    quiet = np.zeros(T)
    for t, c in enumerate(printed):
        if c is not None:
            r, quiet[t] = _inner_rows(c, int(width[t]))
            rows[t, :, : width[t]] = r
    e = band.edge
    tag, side = e // 4, e % 4
    pos = 0.5 * (band.tau + 1.0)  # 0 at the side's first corner, 1 at its second
    p = ideal.reshape(-1, 2)
    q = np.roll(ideal, -1, axis=1).reshape(-1, 2)
    length = np.linalg.norm(q - p, axis=1)
    sigma = (blur / np.maximum(length, 1e-9))[e]
    H = square_homographies(ideal)
    # Which cell along the side a pixel faces, from its place on the tag (through the
    # homography): a tilted tag's cells shrink along its sides towards the far corner, and
    # their boundaries run along the neighbouring sides, not square to this one. At 55-60
    # degrees the pixel's place along the side put the cells' steps up to a third of a cell
    # off. Where the two differ by less than PERSPECTIVE_CELLS everywhere on a tag, the place
    # along the side is kept: below that the homography's place (from the detector's
    # corners) moved `far` tags' errors both ways; above it every measure improved.
    mine = known[tag]  # only the modelled tags' pixels use their cells
    h = _inverse(H)[tag[mine]]  # a degenerate quad's pseudo-inverse; it is refused later
    x, y = band.coords[mine, 0], band.coords[mine, 1]
    w = h[:, 2, 0] * x + h[:, 2, 1] * y + h[:, 2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):  # a degenerate quad's, refused later
        u = (h[:, 0, 0] * x + h[:, 0, 1] * y + h[:, 0, 2]) / w
        v = (h[:, 1, 0] * x + h[:, 1, 1] * y + h[:, 1, 2]) / w
    on_tag = np.choose(side[mine], [u, v, 1.0 - u, 1.0 - v])
    off_cells = np.zeros(T)
    np.maximum.at(off_cells, tag[mine], np.abs(on_tag - pos[mine]) * across[tag[mine]])
    at = np.where((off_cells > PERSPECTIVE_CELLS)[tag[mine]], on_tag, pos[mine])
    # The cells' whiteness along the side, blurred: a sum of blurred steps, one at each cell
    # boundary where the whiteness changes, for the modelled tags' pixels.
    bits = np.zeros(len(e))
    t_m = tag[mine]
    steps = np.diff(rows[t_m, side[mine]], axis=1, prepend=0.0, append=0.0)  # (P_m, W + 1)
    blurred = sigma[mine]
    whiteness = np.zeros(len(t_m))
    for j in range(steps.shape[1]):
        whiteness += steps[:, j] * ndtr((at - j / across[t_m]) / blurred)
    bits[mine] = whiteness
    # The border's inner square (one cell in) and the quiet zone's outer one, through each
    # tag's homography from the unit square.
    inner_sq = _inner_square(H, across)
    outer_sq = _apply(H, _UNIT_SQUARE - _INWARD * (quiet / across)[:, None, None])
    inward = -outward.reshape(-1, 4, 2)

    def depth_along(square: FloatArray, frac: FloatArray) -> FloatArray:
        d0, d1 = (d.reshape(-1)[e] for d in _side_depths(square, ideal, inward))
        out: FloatArray = d0 + (d1 - d0) * frac
        return out

    c_e = 1.0 / across[tag]
    depth = depth_along(inner_sq, np.clip((pos - c_e) / np.maximum(1.0 - 2.0 * c_e, 1e-9), 0, 1))
    q_e = quiet[tag] * c_e
    reach = -depth_along(outer_sq, np.clip((pos + q_e) / (1.0 + 2.0 * q_e), 0, 1))
    outer = (known & (quiet > 0))[tag].astype(np.float64)
    reach = np.where(outer > 0, reach, 1e3)
    return bits, np.where(known[tag], depth, 1e3), outer, reach


def _border_depth(ideal: FloatArray, across: FloatArray, inward: FloatArray) -> FloatArray:
    """(T, 4): how deep the black border is across each side of each quad (T, 4, 2), at the
    side's shallower end, in the quad's pixels: the distance from the side to the border's
    inner square (one cell in, through the quad's homography; ``across`` (T,) cells from side
    to side; ``inward`` (T, 4, 2) the sides' unit normals into the quad)."""
    with np.errstate(divide="ignore", invalid="ignore"):  # NaN for a degenerate quad
        inner = _inner_square(square_homographies(ideal), across)
        out: FloatArray = np.minimum(*_side_depths(inner, ideal, inward))
    return out


def _inner_square(H: FloatArray, across: FloatArray) -> FloatArray:
    """(T, 4, 2): the corners of the border's inner square, one cell in from each quad's
    corners, through its homography from the unit square (``across`` (T,) cells)."""
    return _apply(H, _UNIT_SQUARE + _INWARD / across[:, None, None])


def _side_depths(
    square: FloatArray, ideal: FloatArray, inward: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """How far inside each side of the quads ``ideal`` (T, 4, 2), along ``inward`` (T, 4, 2),
    the two ends of the matching side of ``square`` (T, 4, 2) lie: (T, 4) at the side's first
    corner, (T, 4) at its second."""
    at_p = ((square - ideal) * inward).sum(-1)
    at_q = ((np.roll(square, -1, axis=1) - ideal) * inward).sum(-1)
    return at_p, at_q


#: The unit square's corners, in the order of a tag's corners, and the way into the square
#: from each.
_UNIT_SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
_INWARD = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])


def square_homographies(corners: FloatArray) -> FloatArray:
    """(T, 3, 3): the maps from the unit square's corners (0, 0), (1, 0), (1, 1), (0, 1) to
    each quad's four corners (T, 4, 2); least squares for a degenerate quad.

    Parameters
    ----------
    corners : ndarray, shape (T, 4, 2)

    Returns
    -------
    ndarray, shape (T, 3, 3)
    """
    T = len(corners)
    x = np.array([0.0, 1.0, 1.0, 0.0])
    y = np.array([0.0, 0.0, 1.0, 1.0])
    u, v = corners[..., 0], corners[..., 1]
    A = np.zeros((T, 8, 8))
    A[:, 0::2, 0], A[:, 0::2, 1], A[:, 0::2, 2] = x, y, 1.0
    A[:, 1::2, 3], A[:, 1::2, 4], A[:, 1::2, 5] = x, y, 1.0
    A[:, 0::2, 6], A[:, 0::2, 7] = -u * x, -u * y
    A[:, 1::2, 6], A[:, 1::2, 7] = -v * x, -v * y
    b = corners.reshape(T, 8)
    try:
        h = np.linalg.solve(A, b[..., None])[..., 0]
    except np.linalg.LinAlgError:  # a degenerate quad (its corners on a line): refused later
        h = (np.linalg.pinv(A) @ b[..., None])[..., 0]
    out: FloatArray = np.concatenate([h, np.ones((T, 1))], axis=1).reshape(T, 3, 3)
    return out


def _apply(H: FloatArray, points: FloatArray) -> FloatArray:
    """Points (T, K, 2) through homographies (T, 3, 3)."""
    ph = np.concatenate([points, np.ones(points.shape[:-1] + (1,))], -1) @ H.transpose(0, 2, 1)
    out: FloatArray = ph[..., :2] / ph[..., 2:]
    return out


def _corner_covariance(
    normals: FloatArray,
    corners: FloatArray,
    line_cov: FloatArray,
    line_shared: FloatArray | None = None,
    line_jpeg: FloatArray | None = None,
) -> FloatArray:
    """Covariance (T, 8, 8) of the corners (x0, y0, ..., x3, y3) from each side's (angle, rho)
    covariance (T, 4, 2, 2), sides independent, plus, with ``line_shared`` (T, 4, 2, k), what
    their shared levels move them by together (:func:`_line_covariance`), and with
    ``line_jpeg`` (T, 8, 8) the JPEG rounding's covariance of all four (:func:`_jpeg_lines`).
    Corner i is where side i-1 meets side i: n_k . c = rho_k, so n_k . dc = d rho_k - (dn_k /
    dalpha . c) d alpha_k."""
    T = len(normals)
    prev = np.roll(normals, 1, axis=1)  # side i-1 of corner i, (T, 4, 2)
    det = prev[..., 0] * normals[..., 1] - prev[..., 1] * normals[..., 0]
    det = np.where(np.abs(det) < 1e-12, np.nan, det)
    # Columns of N^-1 for N = [n_{i-1}; n_i]: what a unit change of each side's rho does.
    for_prev = np.stack([normals[..., 1], -normals[..., 0]], -1) / det[..., None]
    for_this = np.stack([-prev[..., 1], prev[..., 0]], -1) / det[..., None]
    tangent = np.stack([-normals[..., 1], normals[..., 0]], -1)  # of each side, (T, 4, 2)
    lever_this = (tangent * corners).sum(-1)[..., None]  # side i at corner i
    lever_prev = (np.roll(tangent, 1, axis=1) * corners).sum(-1)[..., None]  # side i-1
    # G[t, i, k, p, c]: d corner_i coordinate c / d side_k parameter p (alpha, rho).
    G = np.zeros((T, 4, 4, 2, 2))
    i = np.arange(4)
    G[:, i, (i - 1) % 4, 0] = -for_prev * lever_prev
    G[:, i, (i - 1) % 4, 1] = for_prev
    G[:, i, i, 0] = -for_this * lever_this
    G[:, i, i, 1] = for_this
    by_side = G.transpose(0, 2, 1, 4, 3).reshape(T, 4, 8, 2)  # (T, side, corner coord, param)
    per_side = by_side @ line_cov @ by_side.transpose(0, 1, 3, 2)  # (T, 4, 8, 8)
    result: FloatArray = per_side.sum(axis=1)
    if line_shared is not None:
        together = (by_side @ line_shared).sum(axis=1)  # (T, 8, k)
        result += together @ together.transpose(0, 2, 1)
    if line_jpeg is not None:
        every = by_side.transpose(0, 2, 1, 3).reshape(T, 8, 8)  # (T, corner coord, line param)
        result += every @ line_jpeg @ every.transpose(0, 2, 1)
    return result


def refine_corners(
    gray: npt.NDArray[np.generic],
    corners: FloatArray,
    width_at_border: int,
    camera: Camera | None = None,
    *,
    max_shift: float = MAX_SHIFT_PX,
) -> EdgeFit:
    """Refine the four corners ``(4, 2)`` of one tag; see :func:`refine_quads`."""
    return refine_quads(
        gray, np.asarray(corners)[None], [width_at_border], camera, max_shift=max_shift
    )[0]
