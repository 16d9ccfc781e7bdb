"""Sub-pixel corner refinement by fitting a blurred step edge to each side of each tag.

For every side of every tag, the pixels in a band around the detector's line are fitted, by
damped Gauss-Newton on their own intensities (no interpolation), with the model

    I(x) = A + B * Phi((n . x - rho) / s)

(a straight step from level A to A + B, blurred by a Gaussian of width s, Phi the normal CDF).
The corners are the intersections of neighbouring lines. The band is kept narrower than one
cell of the tag, so it sees the border on one side and the quiet zone on the other, and it
stops short of the corners, where the neighbouring side blurs in. With lens distortion the
pixel coordinates are undistorted first, so the sides are straight where they are fitted.
All sides of all tags in an image are fitted together, vectorised.

Everything is in OpenCV's pixel convention (``docs/conventions.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from posekit.camera import Camera
from posekit.validation import FloatArray

__all__ = ["EdgeFit", "refine_corners", "refine_quads"]

_INV_SQRT_2PI = 1.0 / np.sqrt(2.0 * np.pi)
_ITERATIONS = 6
_TOLERANCE_PX = 2e-4  # stop when no line moves further over its band
#: Smallest cell (pixels) whose sides are fitted: below it the band cannot avoid the data bits.
MIN_CELL_PX = 3.5
#: Largest corner move accepted from a fit (pixels): the detectors are better than this.
MAX_SHIFT_PX = 1.5
#: Fitted edge width s must lie in this range (pixels) for a side to count as fitted.
_BLUR_RANGE = (0.1, 3.0)
_MIN_PIXELS = 12
#: Columns (or rows) sampled along one side at most; longer sides are strided.
_MAX_STEPS = 100


@dataclass(frozen=True)
class EdgeFit:
    """Result of refining one quadrilateral."""

    corners: FloatArray  # (4, 2) refined corners, or the input corners when ok is False
    ok: bool
    blur: FloatArray  # (4,) fitted edge widths s in pixels
    contrast: FloatArray  # (4,) fitted step heights B
    shift: float  # largest corner move in pixels


def _band(
    gray: npt.NDArray[np.generic],
    p: FloatArray,
    q: FloatArray,
    width: FloatArray,
    margin: FloatArray,
    camera: Camera | None,
) -> tuple[FloatArray, FloatArray, npt.NDArray[np.intp], FloatArray]:
    """Pixels near each segment p_e q_e (E segments, ideal coordinates).

    Pixels are enumerated in the image along the segment's major axis (a fixed number of
    rows or columns per step), so that every segment yields a same-shaped block.
    Returns, flat over all usable pixels P, their ideal coordinates (P, 2), intensities (P,),
    segment index (P,), sorted, and position along the segment (P,), -1 at p to 1 at q.
    """
    h, w = gray.shape[:2]
    if camera is not None:
        pq = camera.project_ideal(np.concatenate([p, q]))
        p_img, q_img = pq[: len(p)], pq[len(p) :]
    else:
        p_img, q_img = p, q
    delta = q_img - p_img
    horizontal = np.abs(delta[:, 0]) >= np.abs(delta[:, 1])
    major = np.where(horizontal, 0, 1)
    rows = np.arange(len(p))
    a_p, a_q = p_img[rows, major], q_img[rows, major]
    b_p, b_q = p_img[rows, 1 - major], q_img[rows, 1 - major]
    a_lo = np.ceil(np.minimum(a_p, a_q))
    span = np.floor(np.maximum(a_p, a_q)) - a_lo + 1
    stride = np.maximum(1.0, np.ceil(span / _MAX_STEPS))
    count = np.ceil(span / stride).astype(int)
    steps = int(max(1, count.max()))
    half = int(np.ceil(width.max() * np.sqrt(2.0))) + 1
    a = a_lo[:, None] + np.arange(steps)[None, :] * stride[:, None]  # (E, M)
    slope = (b_q - b_p) / np.where(a_q == a_p, 1.0, a_q - a_p)
    b_line = b_p[:, None] + (a - a_p[:, None]) * slope[:, None]
    b = np.round(b_line)[:, :, None] + np.arange(-half, half + 1)[None, None, :]  # (E, M, K)
    a3 = np.broadcast_to(a[:, :, None], b.shape)
    x = np.where(horizontal[:, None, None], a3, b).reshape(len(p), -1)
    y = np.where(horizontal[:, None, None], b, a3).reshape(len(p), -1)
    valid = (np.arange(steps)[None, :] < count[:, None])[:, :, None]
    valid = np.broadcast_to(valid, b.shape).reshape(len(p), -1)
    valid = valid & (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    xi = np.clip(x, 0, w - 1).astype(np.intp)
    yi = np.clip(y, 0, h - 1).astype(np.intp)
    if camera is not None:
        ideal = camera.undistort_points(np.stack([x, y], -1).reshape(-1, 2)).reshape(x.shape + (2,))
        x, y = ideal[..., 0], ideal[..., 1]
    along = q - p
    length = np.sqrt((along * along).sum(-1))
    ux, uy = (along / length[:, None]).T[:, :, None]  # unit direction, (E, 1) each
    px, py = p.T[:, :, None]
    rel_x, rel_y = x - px, y - py
    dist = rel_x * uy - rel_y * ux  # signed distance to the line through p and q
    tau = (rel_x * ux + rel_y * uy) / length[:, None]
    lo = (margin / length)[:, None]
    valid &= (np.abs(dist) <= width[:, None]) & (tau >= lo) & (tau <= 1.0 - lo)
    values = gray[yi[valid], xi[valid]].astype(np.float64)
    coords = np.stack([x[valid], y[valid]], -1)
    edge = np.nonzero(valid)[0]  # row-major: sorted by edge
    return coords, values, edge, 2.0 * tau[valid] - 1.0


def _gauss_cdf(z: FloatArray) -> FloatArray:
    """The standard normal CDF to within 1.8e-4 (the tanh form), 3x faster than ``ndtr``.

    At a contrast of 200 grey levels the difference is under 0.04 of a level, far below image
    noise; the model is symmetric, so the fitted edge position is not biased by it.
    """
    t = z * z
    t *= 0.0356774081
    t += 0.7978845608
    t *= z
    np.tanh(t, out=t)
    t *= 0.5
    t += 0.5
    return t


def _fit_edges(
    coords: FloatArray,
    values: FloatArray,
    edge: npt.NDArray[np.intp],
    tau: FloatArray,
    normal: FloatArray,
    rho: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, npt.NDArray[np.bool_]]:
    """Batched damped Gauss-Newton fit of ``A(tau) + B(tau) Phi((n.x - rho) / s)`` for E edges.

    Pixels come flat (P of them, ``edge`` telling whose they are, sorted) and are laid out
    padded, one row per edge, so that every per-edge sum is a contiguous row sum and the normal
    equations are one batched matrix product. The levels vary linearly along the edge
    (``A = A0 + A1 tau``, ``B = B0 + B1 tau``): a lighting gradient would otherwise tilt the
    fitted line. ``normal`` points out of the tag. Returns normals (E, 2), rho (E,), s (E,),
    B0 (E,) and which fits are usable.
    """
    n_edges = len(rho)
    counts = np.bincount(edge, minlength=n_edges)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    width = max(1, int(counts.max(initial=0)))
    slot = np.arange(len(edge)) - starts[edge]

    def pad(x: FloatArray) -> FloatArray:
        out = np.zeros((n_edges, width))
        out[edge, slot] = x
        return out

    mask = pad(np.ones(len(edge)))
    values_p, tau_p = pad(values), pad(tau)
    # Work about each band's mean point: better conditioned; rho is moved back at the end.
    safe_counts = np.maximum(counts, 1)
    origin = np.stack([pad(coords[:, 0]).sum(1), pad(coords[:, 1]).sum(1)], -1)
    origin /= safe_counts[:, None]
    cx = pad(coords[:, 0] - origin[edge, 0])
    cy = pad(coords[:, 1] - origin[edge, 1])
    rho = rho - (normal * origin).sum(-1)
    dist = cx * normal[:, :1] + cy * normal[:, 1:] - rho[:, None]
    outside = (dist > 0) * mask
    inside = mask - outside
    n_out = outside.sum(1)
    n_in = counts - n_out
    enough = (n_in >= 3) & (n_out >= 3) & (counts >= _MIN_PIXELS)
    A = (values_p * inside).sum(1) / np.maximum(n_in, 1)
    B = (values_p * outside).sum(1) / np.maximum(n_out, 1) - A
    zero = np.zeros(n_edges)
    # alpha, rho, A0, A1, B0, B1, s
    params = np.stack(
        [np.arctan2(normal[:, 1], normal[:, 0]), rho, A, zero, B, zero, np.ones(n_edges)], -1
    )
    lam = np.full(n_edges, 1e-3)
    extent = np.sqrt((cx * cx + cy * cy).max(1))

    def evaluate(pr: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        inv_s = (1.0 / np.maximum(pr[:, 6], 1e-3))[:, None]
        z = (cx * np.cos(pr[:, :1]) + cy * np.sin(pr[:, :1]) - pr[:, 1:2]) * inv_s
        cdf = _gauss_cdf(z)
        residual = (
            values_p - pr[:, 2:3] - pr[:, 3:4] * tau_p - (pr[:, 4:5] + pr[:, 5:6] * tau_p) * cdf
        )
        residual *= mask
        return residual, z, cdf, np.einsum("ij,ij->i", residual, residual)

    residual, z, cdf, cost = evaluate(params)
    eye = np.eye(7)
    diagonal = np.arange(7)
    J = np.empty((n_edges, 7, width))
    J[:, 2] = mask  # d model / d A0
    J[:, 3] = tau_p  # d model / d A1 (tau is 0 in the padding)
    for _ in range(_ITERATIONS):
        c, sn = np.cos(params[:, :1]), np.sin(params[:, :1])
        g = (params[:, 4:5] + params[:, 5:6] * tau_p) * np.exp(-0.5 * z * z)
        g *= mask * (_INV_SQRT_2PI / params[:, 6:7])
        np.multiply(g, cy * c - cx * sn, out=J[:, 0])  # d model / d alpha
        np.negative(g, out=J[:, 1])  # d model / d rho
        np.multiply(cdf, mask, out=J[:, 4])  # d model / d B0
        np.multiply(tau_p, J[:, 4], out=J[:, 5])  # d model / d B1
        np.multiply(J[:, 1], z, out=J[:, 6])  # d model / d s
        JtJ = np.matmul(J, np.ascontiguousarray(J.transpose(0, 2, 1)))  # BLAS: 3x faster
        Jtr = np.matmul(J, residual[:, :, None])
        diag = JtJ[:, diagonal, diagonal]
        damped = JtJ + (lam[:, None] * diag + 1e-9)[:, :, None] * eye
        try:
            step = np.linalg.solve(damped, Jtr)[:, :, 0]
        except np.linalg.LinAlgError:
            break
        trial = params + step
        r_t, z_t, cdf_t, cost_t = evaluate(trial)
        better = (cost_t < cost) & (trial[:, 6] > 0.05) & np.isfinite(cost_t)
        params = np.where(better[:, None], trial, params)
        take = better[:, None]
        residual = np.where(take, r_t, residual)
        z = np.where(take, z_t, z)
        cdf = np.where(take, cdf_t, cdf)
        cost = np.where(better, cost_t, cost)
        lam = np.where(better, np.maximum(lam / 10.0, 1e-9), lam * 10.0)
        # Converged: no line moves by more than 1e-5 px over its band (a rejected step of a
        # converged edge is as small, so it counts too).
        if ((np.abs(step[:, 1]) + np.abs(step[:, 0]) * extent) < _TOLERANCE_PX).all():
            break
    n = np.stack([np.cos(params[:, 0]), np.sin(params[:, 0])], -1)
    ok = enough & np.isfinite(params).all(1)
    rms = np.sqrt(cost / safe_counts)
    ok &= (params[:, 6] > _BLUR_RANGE[0]) & (params[:, 6] < _BLUR_RANGE[1])
    ok &= (np.abs(params[:, 4]) > 20.0) & (rms < 0.2 * np.abs(params[:, 4]))
    return n, params[:, 1] + (n * origin).sum(-1), params[:, 6], params[:, 4], ok


def refine_quads(
    gray: npt.NDArray[np.generic],
    corners: FloatArray,
    cells: npt.ArrayLike,
    camera: Camera | None = None,
    *,
    max_shift: float = MAX_SHIFT_PX,
) -> list[EdgeFit]:
    """Refine the corners of several tags at once by fitting their sides.

    Parameters
    ----------
    gray : ndarray, shape (H, W)
    corners : ndarray, shape (T, 4, 2)
        The detector's corners in posekit's order.
    cells : array_like of int, shape (T,)
        Cells across each detection square (``Family.width_at_border``); bounds the band.
    camera : Camera, optional
        With lens distortion, sides are fitted in undistorted coordinates.
    max_shift : float
        A fit that moves a corner further than this (pixels) is refused.

    Returns
    -------
    list of EdgeFit
        One per tag; ``ok`` is False (and the input corners kept) where a side cannot be fitted.
    """
    quads = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    if len(quads) == 0:
        return []
    use_camera = camera if camera is not None and camera.has_distortion else None
    ideal = use_camera.undistort_points(quads) if use_camera is not None else quads
    sides = np.linalg.norm(np.roll(ideal, -1, axis=1) - ideal, axis=2)  # (T, 4)
    cell_px = sides.min(axis=1) / np.asarray(cells, dtype=np.float64).reshape(-1)
    width = np.clip(0.8 * cell_px, 1.2, 3.0)
    p = ideal.reshape(-1, 2)
    q = np.roll(ideal, -1, axis=1).reshape(-1, 2)
    edge_width = np.repeat(width, 4)
    coords, values, edge, tau = _band(gray, p, q, edge_width, 0.5 * edge_width + 1.0, use_camera)
    along = q - p
    normal = np.stack([along[:, 1], -along[:, 0]], -1) / np.linalg.norm(along, axis=1)[:, None]
    rho = (normal * p).sum(-1)
    centre = np.repeat(ideal.mean(axis=1), 4, axis=0)
    inward = (normal * centre).sum(-1) - rho > 0
    normal = np.where(inward[:, None], -normal, normal)
    rho = np.where(inward, -rho, rho)
    n_fit, rho_fit, blur, contrast, ok = _fit_edges(coords, values, edge, tau, normal, rho)

    n_fit = n_fit.reshape(-1, 4, 2)
    rho_fit = rho_fit.reshape(-1, 4)
    prev_n, prev_rho = np.roll(n_fit, 1, axis=1), np.roll(rho_fit, 1, axis=1)
    system = np.stack([prev_n, n_fit], axis=2)  # corner i: side i-1 meets side i
    det = np.linalg.det(system)
    safe = np.where(np.abs(det) < 1e-9, 1.0, det)
    rhs = np.stack([prev_rho, rho_fit], -1)
    refined = np.stack(
        [
            (rhs[..., 0] * system[..., 1, 1] - rhs[..., 1] * system[..., 0, 1]) / safe,
            (system[..., 0, 0] * rhs[..., 1] - system[..., 1, 0] * rhs[..., 0]) / safe,
        ],
        -1,
    )
    if use_camera is not None:
        refined = use_camera.project_ideal(refined)
    ok_tag = ok.reshape(-1, 4).all(axis=1) & (np.abs(det) >= 1e-9).all(axis=1)
    results = []
    for i in range(len(quads)):
        shift = float(np.linalg.norm(refined[i] - quads[i], axis=1).max())
        good = bool(
            ok_tag[i]
            and cell_px[i] >= MIN_CELL_PX
            and np.isfinite(refined[i]).all()
            and shift <= max_shift
        )
        results.append(
            EdgeFit(
                refined[i].copy() if good else quads[i].copy(),
                good,
                blur.reshape(-1, 4)[i].copy(),
                contrast.reshape(-1, 4)[i].copy(),
                shift if good else 0.0,
            )
        )
    return results


def refine_corners(
    gray: npt.NDArray[np.generic],
    corners: FloatArray,
    cells: int,
    camera: Camera | None = None,
    *,
    max_shift: float = MAX_SHIFT_PX,
) -> EdgeFit:
    """Refine the four corners ``(4, 2)`` of one tag; see :func:`refine_quads`."""
    return refine_quads(gray, np.asarray(corners)[None], [cells], camera, max_shift=max_shift)[0]
