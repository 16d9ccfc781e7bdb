"""Sub-pixel corners of a small tag from all of its pixels: its printed image, fitted whole.

A tag whose cells are a few pixels wide has sides of a few dozen pixels, and an edge fit of
those sides alone (``posekit.refine``) sees little of it. Its data cells are known once it is
decoded (``posekit.families.printed_cells``), and every step between them is a measurement of
where the tag lies. This module fits the whole printed tag to the pixels around it, with the
model

    I(x) = a + (b + c . (x - x0)) * T(H^-1 x) + g . (x - x0),
    T(u, v) = sum over cells (i, j) of W[i, j] * P(cell (i, j) | u, v)

``H`` the homography from the tag's square (``u, v`` in cells, 0 to ``width_at_border``
across its black border, ``u`` to the right and ``v`` down as printed) to the image, set by
the four corners; ``W`` the printed cells (1 white, 0 black) with a white quiet zone;
``P(cell | u, v)`` the share of the image's Gaussian blur (``s`` px, isotropic in the image)
about the pixel that falls in the cell's box, in the tag's square, where the blur is an
anisotropic Gaussian (``s`` times the lengths of grad u and grad v, and their correlation
``rho`` where the tag is sheared in the image); ``a`` the black level, ``b`` the contrast, ``c``
its gradient and ``g`` the light's (light falls on the paper, so it scales the contrast as
well as adding). The 15 parameters (8 corner coordinates, ``a, b, c, g, s``) are fitted by
damped Gauss-Newton (Levenberg-Marquardt) on the pixels' own values at their centres, with
the pixels inside the tag and half a cell of its quiet zone, where nothing but the tag is.

A box's share of a correlated Gaussian is not the product of its two intervals'; the bivariate
normal CDF's tetrachoric series ``Phi2(x, y; rho) = Phi(x) Phi(y) + phi(x) phi(y) sum_k rho^k /
k! He_{k-1}(x) He_{k-1}(y)`` keeps it a sum of such products, one per term. Left out, the
shear of a tilted tag moved its fitted corners by up to 0.05 px (measured on renders).

The corner covariance is the fit's: the residual variance, scaled for the residuals'
correlation between neighbours (``_correlation_inflation``), times the corner block of the
inverse normal matrix. With lens distortion the pixel centres are undistorted first, so the
tag is a homography where it is fitted, the blur is carried through the undistortion's
Jacobian at each pixel, and the corners are distorted back. A pixel at the
image's limit (0 or 255 in 8 bits) is clipped, not measured: where the model is past the
limit it has no residual, as in ``posekit.refine``. All tags of an image are fitted together,
vectorised.

Everything is in OpenCV's pixel convention (``docs/conventions.md``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from posekit.camera import Camera, corners_jacobian
from posekit.errors import InvalidInputError
from posekit.refine import (
    _CLIPPED_AT,
    HALO_SIGMA_PX,
    MAX_CORRELATION,
    _gauss_cdf,
    _inverse,
    square_homographies,
)
from posekit.validation import FloatArray

__all__ = [
    "TEMPLATE_MAX_CELL_PX",
    "TemplateFit",
    "fit_template",
    "fit_templates",
    "quad_cell_px",
]

#: Tags whose cells are narrower than this (px, along the quad's shortest side) are fitted
#: whole by ``posekit.Detector``; larger tags keep the edge fit, which is nearly as good there
#: and costs far less than fitting every pixel.
TEMPLATE_MAX_CELL_PX = 6.0
#: Pixels of the quiet zone the fit uses, in cells out of the black border.
QUIET_CELLS = 0.5
#: The blur the fit starts from (px), and the range it may end in.
START_BLUR_PX = 0.8
BLUR_RANGE_PX = (0.2, 4.0)
#: A fit has converged when a step would move no corner by more than this (px).
TOLERANCE_PX = 1e-3
#: A step that moves a corner further than this (px) has the Jacobian computed again.
REFRESH_PX = 0.02
ITERATIONS = 12
#: A fit whose residual RMS is more than this share of the tag's contrast is refused: the
#: printed image does not explain the pixels (an occlusion, a wrong decode, a glare).
MAX_RMS_SHARE = 0.25
#: Least contrast (grey levels of 8 bits, scaled to the image's depth) a fitted tag needs.
MIN_CONTRAST = 10.0
#: A fit that moves a corner further than this share of a cell from its start is refused.
MAX_SHIFT_CELLS = 0.75
#: Fewest pixels a fit needs: more than a few per parameter.
MIN_PIXELS = 60

_F = np.float32
Float32Array = npt.NDArray[np.float32]
IntArray = npt.NDArray[np.intp]
_N = 15  # 8 corners, a, b, gx, gy, s, bx, by
_A, _B, _GX, _GY, _S, _BX, _BY = 8, 9, 10, 11, 12, 13, 14
_FD_PX = 1e-4  # the corner step (px) of the homography's central differences
#: Cells each side of a pixel's own whose blurred boxes the model sums: the blur is under half
#: a cell where the fit is used, so the third cell's share is below Phi(-5).
_REACH = 2
_LOCAL = np.arange(-_REACH, _REACH + 2, dtype=np.float32)  # the edges around a pixel's cell
_SPAN = np.arange(-_REACH, _REACH + 1)
_INV_SQRT_2PI = 1.0 / np.sqrt(2.0 * np.pi)
#: |z| past which a blurred step is flat to float32 precision.
_Z_FLAT = 8.0
#: The most terms of the tetrachoric series past the product (``_model``); fewer are summed
#: where the tags' shear is small enough that the first term left out is under
#: ``_SHEAR_ERROR`` of the contrast.
_SHEAR_TERMS = 3
_SHEAR_ERROR = 1e-3
#: Pixels per chunk of the model's arrays (``_Chunk``).
CHUNK_PX = 4096


@dataclass(frozen=True)
class TemplateFit:
    """One tag's template fit.

    Attributes
    ----------
    corners : ndarray, shape (4, 2)
        Fitted corners (the start's where ``ok`` is False).
    covariance : ndarray, shape (8, 8), or None
        Their covariance (px^2), corners flattened as x0, y0, x1, y1, ...; None when refused.
    blur_px : float
        The fitted Gaussian blur (px).
    rms_share : float
        Residual RMS over the fitted contrast.
    ok : bool
        Whether the fit converged and passed its checks (``MAX_RMS_SHARE``, ``MIN_CONTRAST``,
        ``BLUR_RANGE_PX``, ``MAX_SHIFT_CELLS``).
    """

    corners: FloatArray
    covariance: FloatArray | None
    blur_px: float
    rms_share: float
    ok: bool


def quad_cell_px(corners: FloatArray, width_at_border: int) -> float:
    """A quad's cell size (px) along its shortest side.

    Parameters
    ----------
    corners : ndarray, shape (4, 2)
    width_at_border : int
        Cells across the black border.

    Returns
    -------
    float
    """
    sides = np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)
    return float(sides.min()) / width_at_border


def _to_square(corners: FloatArray, widths: FloatArray) -> FloatArray:
    """The homographies (K, 3, 3) from the image (undistorted) to quads' squares (K, 4, 2),
    in cells: ``u, v`` from 0 to ``width`` across the black border."""
    to_square = np.asarray(np.linalg.inv(square_homographies(corners)), dtype=np.float64)
    to_square[:, :2] *= widths[:, None, None]
    return to_square


class _Chunk:
    """Some consecutive tags' pixels, as ``_model`` reads them: few enough to stay in the
    processor's cache (``CHUNK_PX``): a quarter faster than the whole batch's arrays on
    ``crowded`` images."""

    def __init__(
        self,
        homogeneous: FloatArray,
        values: FloatArray,
        tag: IntArray,
        offset: FloatArray,
        origin: IntArray,
        cells: Float32Array,
        clipped: Float32Array | None,
        cells_per_px: FloatArray,
        rho: FloatArray,
        motion: Float32Array,
        parts: list[tuple[int, slice]],
    ) -> None:
        self.homogeneous = homogeneous
        self.values = values
        self.tag = tag
        self.offset = offset
        self.origin = origin
        self.cells = cells
        self.clipped = clipped if clipped is not None and clipped.any() else None
        self.cells_per_px = cells_per_px
        self.motion = motion
        #: (tag, its pixels' slice in the chunk) for each tag of the chunk
        self.parts = parts
        most = float(np.abs(rho).max()) if len(rho) else 0.0
        terms = next(
            (
                k
                for k in range(_SHEAR_TERMS + 1)
                if most ** (k + 1) / math.factorial(k + 1) * _INV_SQRT_2PI**2
                < _SHEAR_ERROR  # phi He_k is about phi(0) at most
            ),
            _SHEAR_TERMS,
        )
        self.shear = np.stack([rho**k / math.factorial(k) for k in range(terms + 1)]).astype(
            np.float32
        )
        self._index: IntArray | None = None
        self._local: Float32Array | None = None

    def neighbourhoods(self, index: IntArray) -> Float32Array:
        """(5, 5, P): the cells within ``_REACH`` of each pixel's own (``index``, (P, 2) as
        u, v), rows along v; kept while no pixel changes cell."""
        if self._local is None or self._index is None or not np.array_equal(index, self._index):
            rows = index[:, 1] + _SPAN[:, None]  # (5, P)
            cols = index[:, 0] + _SPAN[:, None]
            self._local = self.cells[self.tag, rows[:, None, :], cols[None, :, :]]
            self._index = index
        return self._local


class _Batch:
    """The pixels of several tags, each tag's consecutive: image coordinates (undistorted),
    values, and each pixel's place in its tag at the start (``_frame``), in chunks."""

    def __init__(
        self,
        points: FloatArray,
        values: FloatArray,
        tag: IntArray,
        cells: Float32Array,
        origins: IntArray,
        widths: FloatArray,
        starts: FloatArray,
        clipped: Float32Array | None,
        windows: list[tuple[tuple[int, ...], IntArray]],
        lens: FloatArray | None = None,
    ) -> None:
        homogeneous = np.concatenate([points, np.ones((len(points), 1))], 1)
        #: Per tag, its pixels' window (rows, columns) and their flat places in it.
        self.windows = windows
        self.values = values
        self.tag = tag
        self.widths = widths
        self.bounds = np.searchsorted(tag, np.arange(len(starts) + 1))
        self.counts = np.diff(self.bounds)
        centres = np.add.reduceat(points, self.bounds[:-1], axis=0) / self.counts[:, None]
        offset = points - centres[tag]
        origin = origins[tag]  # each pixel's index of its tag's cell 0
        cells_per_px, rho, motion = _frame(homogeneous, self.bounds, starts, widths, lens)
        self.chunks: list[tuple[slice, _Chunk]] = []
        first = 0
        while first < len(starts):
            last = first + 1
            while last < len(starts) and self.bounds[last + 1] - self.bounds[first] <= CHUNK_PX:
                last += 1
            part = slice(self.bounds[first], self.bounds[last])
            parts = [
                (k, slice(self.bounds[k] - part.start, self.bounds[k + 1] - part.start))
                for k in range(first, last)
            ]
            self.chunks.append(
                (
                    part,
                    _Chunk(
                        homogeneous[part],
                        values[part],
                        tag[part],
                        offset[part],
                        origin[part],
                        cells,
                        None if clipped is None else clipped[part],
                        cells_per_px[part],
                        rho[part],
                        motion[part],
                        parts,
                    ),
                )
            )
            first = last

    def per_tag(self, values: FloatArray) -> FloatArray:
        """Sums over each tag's pixels, (K, ...)."""
        out: FloatArray = np.add.reduceat(values, self.bounds[:-1], axis=0)
        return out


def _evaluate(
    params: FloatArray,
    px: _Batch,
    derivatives: bool,
    active: npt.NDArray[np.bool_] | None = None,
    sharpening: float = 0.0,
) -> tuple[FloatArray, Float32Array | None]:
    """``_model`` over the batch's chunks: residuals (P,) and the Jacobian (P, 15); with
    ``active`` (K,), only over chunks holding an active tag (the others' rows are zero)."""
    residual = np.zeros(len(px.values))
    J = np.zeros((len(px.values), _N), np.float32) if derivatives else None
    H = _to_square(params[:, :8].reshape(-1, 4, 2), px.widths)
    for part, chunk in px.chunks:
        if active is not None and not active[chunk.tag[0] : chunk.tag[-1] + 1].any():
            continue
        r, j = _model(params, H, chunk, derivatives, sharpening)
        residual[part] = r
        if J is not None:
            J[part] = j
    return residual, J


def _frame(
    homogeneous: FloatArray,
    bounds: IntArray,
    corners: FloatArray,
    widths: FloatArray,
    lens: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray, Float32Array]:
    """At each pixel, for its tag's quad (``corners``, (K, 8); tag k's pixels are
    ``bounds[k]:bounds[k + 1]``): the cells per pixel along u
    and along v (P, 2; the lengths of grad u and grad v), the correlation ``rho`` (P,) of an
    image Gaussian's u and v, and how u and v move with the 8 corner coordinates (P, 2, 8;
    the homography's derivatives by central differences)."""
    K = len(corners)
    moved = np.repeat(corners[:, None, :], 17, axis=1)  # (K, 17, 8)
    moved[:, 1:9] += _FD_PX * np.eye(8)
    moved[:, 9:] -= _FD_PX * np.eye(8)
    maps = _to_square(moved.reshape(K * 17, 4, 2), np.repeat(widths, 17)).reshape(K, 17, 3, 3)
    maps /= maps[:, :, 2:3, 2:3]  # one projective representative, so that differences mean
    H = maps[:, 0]
    dH = (maps[:, 1:9] - maps[:, 9:]) / (2 * _FD_PX)  # (K, 8, 3, 3)
    tag = np.repeat(np.arange(K), np.diff(bounds))
    h = np.empty_like(homogeneous)
    dh = np.empty((len(homogeneous), 3, 8))
    for k in range(K):
        part = slice(bounds[k], bounds[k + 1])
        h[part] = homogeneous[part] @ H[k].T
        dh[part] = (homogeneous[part] @ dH[k].transpose(2, 1, 0).reshape(3, 24)).reshape(-1, 3, 8)
    w = h[:, 2:]
    q = h[:, :2] / w
    Hp = H[tag][:, :, :2]  # (P, 3, 2)
    grad = (Hp[:, :2] - q[:, :, None] * Hp[:, 2:3]) / w[:, :, None]  # (P, 2, 2)
    if lens is not None:
        # The blur is the image's, isotropic in distorted pixels: through the undistortion's
        # Jacobian at each pixel first.
        grad = grad @ lens
    cells_per_px = np.sqrt((grad**2).sum(-1))
    rho = (grad[:, 0] * grad[:, 1]).sum(-1) / (cells_per_px[:, 0] * cells_per_px[:, 1])
    motion = (dh[:, :2] - q[:, :, None] * dh[:, 2:3]) / w[:, :, None]
    return cells_per_px, rho, motion.astype(np.float32)


def _printed_image(
    within: FloatArray,
    blur: FloatArray,
    cells_per_px: FloatArray,
    local: Float32Array,
    shear: Float32Array,
    derivatives: bool,
) -> tuple[Float32Array, tuple[Float32Array, Float32Array, Float32Array] | None]:
    """``T`` (P,) at pixels ``within`` (P, 2) of their cells (u, v), their cells' neighbourhood
    ``local`` (5, 5, P) printed, under a blur of ``blur`` (P,) px; with ``derivatives``, its
    derivatives by u, by v and by the blur."""
    # z at the edges around each pixel's cell, per axis: (2, 2 * _REACH + 2, P), clipped
    # where the blurred step is flat (and float32's exp would underflow slowly).
    s_cells = (blur[:, None] * cells_per_px).T.astype(np.float32)[:, None, :]
    z = within.T.astype(np.float32)[:, None, :] - _LOCAL[None, :, None]
    z /= s_cells
    np.clip(z, _F(-_Z_FLAT), _F(_Z_FLAT), out=z)
    pdf = z * z
    pdf *= _F(-0.5)
    np.exp(pdf, out=pdf)
    pdf *= _F(_INV_SQRT_2PI)
    terms = len(shear) - 1
    # The series' functions at the edges: F_0 = Phi, F_k = phi He_{k-1} (k >= 1), and one
    # more for the derivatives: dF_0/dz = F_1, dF_k/dz = -F_{k+1}.
    hermite = [np.ones_like(z), z]
    for k in range(2, terms + 1):
        hermite.append(z * hermite[-1] - (k - 1) * hermite[-2])
    F = [_gauss_cdf(z)] + [pdf * he for he in hermite[: terms + 1]]
    T = np.zeros(len(within), np.float32)
    parts = []
    for k in range(terms + 1):
        box = F[k][:, :-1] - F[k][:, 1:]  # (2, 5, P): the term's cells along u, and along v
        along_v = np.einsum("ijp,jp->ip", local, box[0])  # summed over u
        T += shear[k] * np.einsum("ip,ip->p", along_v, box[1])
        parts.append((box, along_v))
    if not derivatives:
        return T, None
    dT_du = np.zeros(len(within), np.float32)
    dT_dv = np.zeros(len(within), np.float32)
    dT_ds = np.zeros(len(within), np.float32)
    for k, (box, along_v) in enumerate(parts):
        dF = F[1] if k == 0 else -F[k + 1]  # dF_k / dz at the edges
        d_box = dF[:, :-1] - dF[:, 1:]
        dF = dF * z
        s_box = dF[:, 1:] - dF[:, :-1]  # d box / d s, times s: dz/ds = -z/s
        along_u = np.einsum("ijp,ip->jp", local, box[1])  # summed over v
        c = shear[k]
        dT_du += c * np.einsum("jp,jp->p", along_u, d_box[0])
        dT_dv += c * np.einsum("ip,ip->p", along_v, d_box[1])
        dT_ds += c * (
            np.einsum("jp,jp->p", along_u, s_box[0]) + np.einsum("ip,ip->p", along_v, s_box[1])
        )
    dT_du /= s_cells[0, 0]
    dT_dv /= s_cells[1, 0]
    dT_ds /= blur.astype(np.float32)
    return T, (dT_du, dT_dv, dT_ds)


def _model(
    params: FloatArray, H: FloatArray, px: _Chunk, derivatives: bool, sharpening: float = 0.0
) -> tuple[FloatArray, Float32Array | None]:
    """The residuals ``values - I(x)`` (P,) for the tags' parameters (K, 15), whose maps to
    their squares are ``H`` (K, 3, 3; ``_to_square``), and, with
    ``derivatives``, the model's Jacobian (P, 15) by each pixel's tag's parameters. With
    ``sharpening`` (the image's unsharp mask amount ``a``, ``posekit.refine``), the printed
    image is ``(1 + a) T(s) - a T(sqrt(s^2 + h^2))``, ``h`` = ``HALO_SIGMA_PX``: its halos.

    The blur's scale in cells, ``rho`` and the pixels' motion with the corners are the
    start's (``_frame``): over the fit's sub-pixel moves they change by well under 1 %, which
    only slows Gauss-Newton a little."""
    tag = px.tag
    h = np.empty_like(px.homogeneous)
    for k, part in px.parts:
        h[part] = px.homogeneous[part] @ H[k].T
    q = h[:, :2] / h[:, 2:]
    base = np.floor(q)
    # A wild trial step can carry pixels far out of the tag: they see its white rings, and
    # the step's cost refuses it.
    index = np.clip(
        base.astype(np.intp) + px.origin[:, None], _REACH, px.cells.shape[1] - 1 - _REACH
    )
    blur = params[tag, _S]
    local = px.neighbourhoods(index)  # (5, 5, P), [v, u]
    T, parts = _printed_image(q - base, blur, px.cells_per_px, local, px.shear, derivatives)
    if sharpening > 0:
        # The camera's unsharp mask: (1 + a) T(s) - a T(sqrt(s^2 + h^2)).
        wide = np.sqrt(blur * blur + HALO_SIGMA_PX**2)
        T_wide, parts_wide = _printed_image(
            q - base, wide, px.cells_per_px, local, px.shear, derivatives
        )
        T = _F(1.0 + sharpening) * T - _F(sharpening) * T_wide
    T64 = T.astype(np.float64)
    contrast = np.empty(len(q))
    level = np.empty(len(q))
    for k, part in px.parts:
        contrast[part] = params[k, _B] + px.offset[part] @ params[k, _BX : _BY + 1]
        level[part] = params[k, _A] + px.offset[part] @ params[k, _GX : _GY + 1]
    residual = px.values - (level + contrast * T64)
    live = None
    if px.clipped is not None:
        # A pixel at the image's limit is only known to be at least that bright (or dark):
        # where the model is past the limit it has no residual.
        live = ~(px.clipped * residual < 0)
        residual = residual * live
    if not derivatives:
        return residual, None
    assert parts is not None
    dT_du, dT_dv, dT_ds = parts
    if sharpening > 0:
        assert parts_wide is not None
        wide_du, wide_dv, wide_ds = parts_wide
        keep, take = _F(1.0 + sharpening), _F(sharpening)
        dT_du = keep * dT_du - take * wide_du
        dT_dv = keep * dT_dv - take * wide_dv
        # The wide blur moves with s by s / wide.
        dT_ds = keep * dT_ds - take * wide_ds * (blur / wide).astype(np.float32)
    scale = contrast.astype(np.float32)
    J = np.empty((len(q), _N), np.float32)
    np.multiply(dT_du[:, None], px.motion[:, 0], out=J[:, :8])
    J[:, :8] += dT_dv[:, None] * px.motion[:, 1]
    J[:, :8] *= scale[:, None]
    J[:, _A] = 1.0
    J[:, _B] = T
    J[:, _GX : _GY + 1] = px.offset
    J[:, _S] = scale * dT_ds
    J[:, _BX : _BY + 1] = px.offset * T[:, None]
    if live is not None:
        J *= live[:, None]
    return residual, J


def _gather(
    gray: npt.NDArray[np.generic],
    quads: Sequence[FloatArray],
    cells: Sequence[npt.NDArray[np.bool_]],
    widths: Sequence[int],
    camera: Camera | None,
) -> tuple[_Batch | None, list[int], FloatArray]:
    """The batch of the tags that have pixels enough (inside the black border and
    ``QUIET_CELLS`` of the quiet zone), which tags those are, and their (undistorted)
    starts."""
    height, image_width = gray.shape[:2]
    limits = _CLIPPED_AT.get(gray.dtype)
    size = max(len(c) for c in cells) + 2 * (_REACH + 1)
    points_list, values_list, tags, grids, origins, kept_widths, starts = [], [], [], [], [], [], []
    used: list[int] = []
    windows: list[tuple[tuple[int, ...], IntArray]] = []
    lenses: list[FloatArray] = []
    for i, (corners, printed, width) in enumerate(zip(quads, cells, widths, strict=True)):
        lo = np.floor(corners.min(0)).astype(int) - 2
        hi = np.ceil(corners.max(0)).astype(int) + 2
        x0, y0 = max(lo[0], 0), max(lo[1], 0)
        x1, y1 = min(hi[0], image_width - 1), min(hi[1], height - 1)
        if x1 - x0 < 3 or y1 - y0 < 3:
            continue
        ys, xs = np.mgrid[y0 : y1 + 1, x0 : x1 + 1]
        points = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float64)
        values = gray[ys.ravel(), xs.ravel()].astype(np.float64)
        start = np.asarray(corners, np.float64)
        lens = None
        if camera is not None:
            lens = _undistortion_jacobian(camera, points)
            points = camera.undistort_points(points)
            start = camera.undistort_points(start)
        H = _to_square(start[None], np.array([float(width)]))[0]
        h = points @ H[:, :2].T + H[:, 2]
        q = h[:, :2] / h[:, 2:]
        keep = (h[:, 2] > 0) & (q > -QUIET_CELLS).all(1) & (q < width + QUIET_CELLS).all(1)
        if keep.sum() < MIN_PIXELS:
            continue
        k = len(used)
        used.append(i)
        windows.append((ys.shape, np.flatnonzero(keep)))
        points_list.append(points[keep])
        if lens is not None:
            lenses.append(lens[keep])
        values_list.append(values[keep])
        tags.append(np.full(int(keep.sum()), k))
        grid = np.ones((size, size), np.float32)
        n = len(printed)
        pad = (size - n) // 2
        grid[pad : pad + n, pad : pad + n] = printed
        grids.append(grid)
        origins.append(pad + (n - width) // 2)
        kept_widths.append(float(width))
        starts.append(start.reshape(8))
    if not used:
        return None, [], np.zeros((0, 8))
    values_all = np.concatenate(values_list)
    clipped = None
    if limits is not None:
        flags = (values_all >= limits[1]).astype(np.float32) - (values_all <= limits[0])
        clipped = flags if flags.any() else None
    start_all = np.array(starts)
    batch = _Batch(
        np.concatenate(points_list),
        values_all,
        np.concatenate(tags),
        np.array(grids),
        np.array(origins, dtype=np.intp),
        np.array(kept_widths),
        start_all,
        clipped,
        windows,
        np.concatenate(lenses) if lenses else None,
    )
    return batch, used, start_all


def _undistortion_jacobian(camera: Camera, points: FloatArray) -> FloatArray:
    """(P, 2, 2): d undistorted / d distorted pixel at each point, by central differences."""
    step = 0.5
    columns = [
        (camera.undistort_points(points + d) - camera.undistort_points(points - d)) / (2 * step)
        for d in (np.array([step, 0.0]), np.array([0.0, step]))
    ]
    return np.stack(columns, -1)


def _correlation_inflation(residual: FloatArray, shape: tuple[int, ...], where: IntArray) -> float:
    """How much more the corners vary than independent pixels' residuals make them:
    ``1 + rho_x + rho_y``, the rhos the residuals' correlations with their right and lower
    neighbours (negative ones taken as 0, at most ``MAX_CORRELATION``).

    A corner moves with sums of residuals weighted by the model's derivatives, which change
    sign across each edge: a correlation along an edge adds to their variance, one across it
    mostly cancels, and the sides run along x or along y about equally, hence the first
    order term, half of what a uniform weight would see. Measured on the ``small`` renders
    (JPEG quality 80, rho about 0.2 and 0.26): the corners' chi-square per degree of freedom
    1.44 unscaled, 0.58 with a separable autoregression's factor, about 1 with this one."""
    grid = np.full(int(np.prod(shape)), np.nan)
    grid[where] = residual
    table = grid.reshape(shape)
    power = float(np.nanmean(table**2))
    if not power > 0:
        return 1.0
    factor = 1.0
    for a, b in ((table[:, :-1], table[:, 1:]), (table[:-1], table[1:])):
        products = a * b
        rho = float(np.nanmean(products)) / power if np.isfinite(products).any() else 0.0
        factor += min(max(rho, 0.0), MAX_CORRELATION)
    return factor


def _normal_matrices(
    px: _Batch, J: Float32Array, residual: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Each tag's ``J^T J`` (K, 15, 15) and ``J^T r`` (K, 15), in float64."""
    K = len(px.counts)
    JtJ = np.empty((K, _N, _N))
    for k in range(K):
        part = J[px.bounds[k] : px.bounds[k + 1]].astype(np.float64)
        JtJ[k] = part.T @ part
    return JtJ, _gradients(px, J, residual)


def _gradients(px: _Batch, J: Float32Array, residual: FloatArray) -> FloatArray:
    """Each tag's ``J^T r`` (K, 15), in float64."""
    out = np.empty((len(px.counts), _N))
    for k in range(len(out)):
        part = slice(px.bounds[k], px.bounds[k + 1])
        out[k] = residual[part] @ J[part].astype(np.float64)
    return out


def fit_templates(
    gray: npt.NDArray[np.generic],
    quads: Sequence[FloatArray],
    cells: Sequence[npt.NDArray[np.bool_]],
    width_at_border: Sequence[int],
    camera: Camera | None = None,
    sharpening: float = 0.0,
) -> list[TemplateFit]:
    """Fit decoded tags' printed images to their pixels, all in one batch (the module
    docstring).

    Parameters
    ----------
    gray : ndarray, shape (H, W)
        The image, grey (8 or 16 bits, or float).
    quads : sequence of ndarray, shape (4, 2)
        The starts: top-left, top-right, bottom-right, bottom-left of each black border.
    cells : sequence of ndarray of bool, shape (n, n)
        Each tag as printed, white True, its quiet zone included (``printed_cells``).
    width_at_border : sequence of int
        Cells across each black border.
    camera : Camera, optional
        With distortion, the fit is done on undistorted pixel centres.
    sharpening : float
        The unsharp mask amount the camera sharpened the image with (``posekit.refine``;
        ``EdgeFit.sharpening``): the printed image is fitted with its halos.

    Returns
    -------
    list of TemplateFit
        One per quad, in order.
    """
    if np.ndim(gray) != 2:
        raise InvalidInputError(f"Expected a grey image (H, W), got shape {np.shape(gray)}.")
    if not len(quads) == len(cells) == len(width_at_border):
        raise InvalidInputError(
            f"Expected as many cells and widths as quads ({len(quads)}), got {len(cells)} "
            f"and {len(width_at_border)}."
        )
    for quad in quads:
        if np.shape(quad) != (4, 2):
            raise InvalidInputError(f"Expected quads of shape (4, 2), got {np.shape(quad)}.")
    starts = [np.asarray(q, dtype=np.float64).reshape(4, 2) for q in quads]
    out = [TemplateFit(s, None, float("nan"), float("nan"), False) for s in starts]
    if not starts:
        return out
    use_camera = camera if camera is not None and camera.has_distortion else None
    px, used, ideal = _gather(gray, starts, cells, width_at_border, use_camera)
    if px is None:
        return out
    K = len(used)
    params = np.zeros((K, _N))
    params[:, :8] = ideal
    params[:, _S] = START_BLUR_PX
    # The levels from a linear fit under the start's template, per tag.
    residual, J = _evaluate(params, px, True, None, sharpening)
    assert J is not None
    JtJ, Jtr = _normal_matrices(px, J, px.values)
    rows = [_A, _B, _GX, _GY, _BX, _BY]
    sub = JtJ[:, rows][:, :, rows] + 1e-9 * np.eye(len(rows))
    params[:, rows] = np.linalg.solve(sub, Jtr[:, rows][:, :, None])[:, :, 0]
    residual, J = _evaluate(params, px, True, None, sharpening)
    assert J is not None
    cost = px.per_tag(residual**2)
    damping = np.full(K, 1e-3)
    converged = np.zeros(K, dtype=bool)
    done = np.zeros(K, dtype=bool)
    eye = np.eye(_N)
    JtJ, _ = _normal_matrices(px, J, residual)
    for _ in range(ITERATIONS):
        # The Jacobian is kept while the steps are small (``REFRESH_PX``): the trials need
        # only the model's values, a third of its cost with derivatives.
        Jtr = _gradients(px, J, residual)
        diagonal = np.diagonal(JtJ, axis1=1, axis2=2)
        damped = JtJ + (damping[:, None] * diagonal + 1e-9)[:, :, None] * eye
        try:
            step = np.linalg.solve(damped, Jtr[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            break
        step[done] = 0.0
        trial = params + step
        trial_residual, _ = _evaluate(trial, px, False, ~done, sharpening)
        trial_cost = px.per_tag(trial_residual**2)
        in_range = (trial[:, _S] > 0.5 * BLUR_RANGE_PX[0]) & (trial[:, _S] < 2 * BLUR_RANGE_PX[1])
        better = (trial_cost < cost) & in_range & ~done & np.isfinite(trial_cost)
        # A decrease within float32's rounding of the model: at the minimum.
        settled = better & (cost - trial_cost < 1e-6 * cost)
        params = np.where(better[:, None], trial, params)
        residual = np.where(better[px.tag], trial_residual, residual)
        cost = np.where(better, trial_cost, cost)
        damping = np.where(better, np.maximum(damping / 3, 1e-7), damping * 10)
        # Converged once a step would move no corner by more than the tolerance, taken or
        # not (at the minimum, float32's rounding refuses steps that small).
        moved = np.abs(step[:, :8]).max(1)
        newly = ~done & ((moved < TOLERANCE_PX) | settled)
        converged |= newly
        done |= newly | (damping > 1e6)
        if done.all():
            break
        refresh = better & ~done & (moved > REFRESH_PX)
        if refresh.any():
            _, fresh = _evaluate(params, px, True, refresh, sharpening)
            assert fresh is not None
            J = np.where(refresh[px.tag][:, None], fresh, J)
            JtJ = np.where(refresh[:, None, None], _normal_matrices(px, J, residual)[0], JtJ)
    JtJ, _ = _normal_matrices(px, J, residual)
    variance = cost / np.maximum(px.counts - _N, 1)
    # Neighbouring pixels' residuals are correlated where the image was compressed (JPEG's
    # blocks) or the model misses a smooth part of it; the fit's variance counts every pixel
    # as independent, so it is scaled by how many the correlation makes them worth.
    variance *= [
        _correlation_inflation(residual[px.bounds[k] : px.bounds[k + 1]], *px.windows[k])
        for k in range(K)
    ]
    with np.errstate(all="ignore"):
        inverse = _inverse(JtJ)
    covariance = inverse[:, :8, :8] * variance[:, None, None]
    fitted = params[:, :8].reshape(K, 4, 2)
    if use_camera is not None:
        jac = corners_jacobian(use_camera.distort_points, fitted)
        covariance = jac @ covariance @ jac.transpose(0, 2, 1)
        fitted = use_camera.distort_points(fitted.reshape(-1, 2)).reshape(K, 4, 2)
    full_scale = 65535.0 if gray.dtype == np.uint16 else 255.0
    for k, i in enumerate(used):
        contrast = float(params[k, _B])
        rms_share = float(np.sqrt(variance[k]) / abs(contrast)) if contrast else float("inf")
        blur = float(params[k, _S])
        cell_px = quad_cell_px(starts[i], int(width_at_border[i]))
        ok = bool(
            converged[k]
            and np.isfinite(covariance[k]).all()
            and (np.diagonal(covariance[k]) > 0).all()
            and contrast >= MIN_CONTRAST * full_scale / 255.0
            and rms_share <= MAX_RMS_SHARE
            and BLUR_RANGE_PX[0] <= blur <= BLUR_RANGE_PX[1]
            and float(np.abs(fitted[k] - starts[i]).max()) <= MAX_SHIFT_CELLS * cell_px
        )
        if ok:
            out[i] = TemplateFit(fitted[k], covariance[k], blur, rms_share, True)
        else:
            out[i] = TemplateFit(starts[i], None, blur, rms_share, False)
    return out


def fit_template(
    gray: npt.NDArray[np.generic],
    corners: FloatArray,
    cells: npt.NDArray[np.bool_],
    width_at_border: int,
    camera: Camera | None = None,
    sharpening: float = 0.0,
) -> TemplateFit:
    """:func:`fit_templates` for one tag.

    Parameters
    ----------
    gray : ndarray, shape (H, W)
    corners : ndarray, shape (4, 2)
        The start: top-left, top-right, bottom-right, bottom-left of the black border.
    cells : ndarray of bool, shape (n, n)
        The tag as printed, white True, its quiet zone included (``printed_cells``).
    width_at_border : int
        Cells across the black border.
    camera : Camera, optional
    sharpening : float
        As :func:`fit_templates`'.

    Returns
    -------
    TemplateFit
    """
    return fit_templates(gray, [corners], [cells], [width_at_border], camera, sharpening)[0]
