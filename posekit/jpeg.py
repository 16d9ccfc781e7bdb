"""The JPEG quantisation an image went through, read back from its decoded pixels.

A JPEG encoder rounds each 8x8 block's DCT coefficients to multiples of a step per
coefficient (the quantisation table); the decoder returns the block from those multiples.
Transformed again, a decoded block's coefficients lie within about 0.3 grey levels of
multiples of the steps (the decoder's rounding to integers), where an image that was never
compressed has them anywhere. :meth:`Quantisation.from_image` reads the luminance steps back
so: for each of the 20 lowest AC frequencies, the largest step whose multiples hold its
values. The other steps (the DC's, the high frequencies', and any the image cannot show, a
coefficient always rounded to 0) are filled from the IJG table (the one libjpeg, OpenCV and
most cameras scale by a quality) at the quality that fits the measured ones best.

``posekit.refine`` uses the steps for the part of a line's uncertainty that its residuals
cannot show: JPEG's error is smooth over a block, so it moves a whole side where the edge
crosses the blocks at one phase, as the Gaussian noise a fit's residuals measure does not
(docs/conventions.md).

The block grid is taken at the image's origin, as a decoded file has it; a cropped or resized
JPEG reads as not compressed (``None``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from posekit.validation import FloatArray

__all__ = ["IJG_LUMINANCE", "Quantisation", "dct_blocks", "dct_matrix", "ijg_table"]

#: The IJG (libjpeg) luminance table at quality 50 (ITU T.81, Annex K, Table K.1), row-major
#: over (vertical, horizontal) frequency.
IJG_LUMINANCE = np.array(
    [
        [16, 11, 10, 16, 24, 40, 51, 61],
        [12, 12, 14, 19, 26, 58, 60, 55],
        [14, 13, 16, 24, 40, 57, 69, 56],
        [14, 17, 22, 29, 51, 87, 80, 62],
        [18, 22, 37, 56, 68, 109, 103, 77],
        [24, 35, 55, 64, 81, 104, 113, 92],
        [49, 64, 78, 87, 103, 121, 120, 101],
        [72, 92, 95, 98, 112, 100, 103, 99],
    ],
    dtype=np.float64,
)

#: At most this many blocks are read (spread evenly over the image).
_MAX_BLOCKS = 256
#: A coefficient's step is measured from at least this many values off 0.
_MIN_VALUES = 12
#: A candidate step ``q`` holds a coefficient's values when this share of them lies within
#: ``max(_NEAR, _NEAR_SHARE q)`` of its multiples: a decoder's rounding leaves them within
#: about 0.3 (99 % within 0.75), where values spread evenly would be there 2 ``_NEAR`` / q of
#: the time (75 % at q = 2, 20 % from q = 8 on).
_HOLD_SHARE = 0.9
_NEAR = 0.75
_NEAR_SHARE = 0.1
#: Largest step tried.
_MAX_STEP = 128
#: An image counts as JPEG-compressed when this many coefficients show a step of 2 or more.
_MIN_MEASURED = 4
#: The coefficients whose steps are read, lowest frequencies first (zigzag order, DC left
#: out: its values span the whole range, so its test is the slowest); the others come from
#: the fitted IJG table. None of the first ``_GIVE_UP_AFTER`` showing a step ends the search.
_MEASURED_ORDER = [
    8 * u + v
    for u, v in sorted(
        ((u, v) for u in range(8) for v in range(8) if 0 < u + v <= 5),
        key=lambda uv: (uv[0] + uv[1], uv[0] if (uv[0] + uv[1]) % 2 else uv[1]),
    )
]
_GIVE_UP_AFTER = 5


def dct_matrix() -> FloatArray:
    """The orthonormal 8-point DCT-II matrix D (JPEG's, ITU T.81 A.3.3): a block's
    coefficients are ``D @ block @ D.T``."""
    k = np.arange(8)[:, None]
    n = np.arange(8)[None, :]
    D = np.cos(np.pi * (2 * n + 1) * k / 16.0) * np.sqrt(2.0 / 8.0)
    D[0] = np.sqrt(1.0 / 8.0)
    out: FloatArray = D
    return out


def dct_blocks(blocks: FloatArray) -> FloatArray:
    """The orthonormal DCT of each 8x8 block of ``blocks`` (..., 8, 8), as JPEG takes it:
    ``D @ block @ D.T`` (:func:`dct_matrix`), all blocks in one matrix product
    (``vec(D X D') = (D kron D) vec(X)`` on row-major blocks)."""
    flat = np.asarray(blocks, dtype=np.float64).reshape(-1, 64)
    out: FloatArray = (flat @ _BLOCK_DCT.T).reshape(np.shape(blocks))
    return out


def ijg_table(quality: float) -> FloatArray:
    """The IJG luminance table at ``quality`` (1-100), as libjpeg's ``jpeg_set_quality``
    scales it: ``5000 / q`` percent under 50, ``200 - 2 q`` from 50; steps 1 to 255."""
    q = float(np.clip(quality, 1, 100))
    percent = 5000.0 / q if q < 50 else 200.0 - 2.0 * q
    out: FloatArray = np.clip(np.floor((IJG_LUMINANCE * percent + 50.0) / 100.0), 1, 255)
    return out


@dataclass(frozen=True)
class Quantisation:
    """The luminance quantisation steps of a JPEG-compressed image.

    Attributes
    ----------
    table : ndarray, shape (8, 8)
        Steps in grey levels per coefficient of the orthonormal DCT (:func:`dct_matrix`),
        over (vertical, horizontal) frequency.
    measured : ndarray of bool, shape (8, 8)
        Which steps were read from the pixels; the others are the IJG table's at ``quality``.
    quality : int
        The IJG quality whose table fits the measured steps best.
    """

    table: FloatArray
    measured: npt.NDArray[np.bool_]
    quality: int

    @classmethod
    def from_image(cls, gray: npt.NDArray[np.generic]) -> Quantisation | None:
        """The steps of an 8-bit grey image decoded from a JPEG, or None where its pixels
        show no quantisation (never compressed, or cropped or resized since)."""
        if gray.dtype != np.uint8 or gray.ndim != 2:
            return None
        rows, columns = gray.shape[0] // 8, gray.shape[1] // 8
        if rows * columns < _MAX_BLOCKS // 4:
            return None
        # A spread of candidate blocks (every k-th over the image, three times the sample).
        every = max(1, rows * columns // (3 * _MAX_BLOCKS))
        index = np.arange(0, rows * columns, every)
        y0 = (index // columns)[:, None, None] * 8 + np.arange(8)[None, :, None]
        x0 = (index % columns)[:, None, None] * 8 + np.arange(8)[None, None, :]
        blocks = gray[y0, x0]
        # Blocks with a clipped pixel are not the decoder's exact inverse; flat ones show
        # nothing.
        lo, hi = blocks.min(axis=(1, 2)), blocks.max(axis=(1, 2))
        usable = np.flatnonzero((lo > 0) & (hi < 255) & (hi - lo >= 4))
        if len(usable) < _MIN_VALUES:
            return None
        picked = usable[np.linspace(0, len(usable) - 1, min(len(usable), _MAX_BLOCKS)).astype(int)]
        coefficients = dct_blocks(blocks[picked].astype(np.float64) - 128.0)  # (N, 8, 8)
        values = coefficients.reshape(len(picked), 64).T  # (64, N)
        flat = np.zeros(64)
        for k, at in enumerate(_MEASURED_ORDER):
            flat[at] = _step(values[at])
            if k + 1 == _GIVE_UP_AFTER and not (flat >= 2).any():
                return None  # no step among the lowest frequencies: not compressed
        steps = flat.reshape(8, 8)
        measured = steps >= 2
        if measured.sum() < _MIN_MEASURED:
            return None
        quality = _ijg_quality(steps, measured)
        table = np.where(measured, steps, ijg_table(quality))
        return cls(table.astype(np.float64), measured, quality)


def _step(values: FloatArray) -> int:
    """The largest step (2 to ``_MAX_STEP``) whose multiples hold ``values``, 0 where none
    does or too few values are off 0."""
    off = values[np.abs(values) > 1.0]
    if len(off) < _MIN_VALUES:
        return 0
    # A step is at most the values off 0 (multiples of it, within the rounding): the
    # smallest but the smallest third (outliers of the decoder's range limit).
    size = np.abs(off)
    third = len(size) // 3
    top = int(min(_MAX_STEP, np.floor(np.partition(size, third)[third] + 0.5)))
    if top < 2:
        return 0
    q = np.arange(top, 1, -1, dtype=np.float64)[:, None]
    residual = off[None, :] - q * np.round(off[None, :] / q)
    near = np.abs(residual) < np.maximum(_NEAR, _NEAR_SHARE * q)
    holds = near.mean(axis=1) >= _HOLD_SHARE
    return int(q[np.argmax(holds), 0]) if holds.any() else 0


def _ijg_quality(steps: FloatArray, measured: npt.NDArray[np.bool_]) -> int:
    """The IJG quality (1-100) whose table is closest to the measured steps (in log)."""
    error = ((_LOG_TABLES[:, measured] - np.log(steps[measured])) ** 2).sum(axis=1)
    return int(np.argmin(error)) + 1


#: log of :func:`ijg_table` at qualities 1 to 100.
_LOG_TABLES = np.log(np.stack([ijg_table(q) for q in range(1, 101)]))
#: :func:`dct_matrix` on row-major 8x8 blocks as one 64x64 matrix (:func:`dct_blocks`).
_BLOCK_DCT = np.kron(dct_matrix(), dct_matrix())
