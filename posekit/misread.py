"""Misread markers: a quad that shows a marker of a finer grid, decoded as a coarser family.

A weak family's decoder reads a quad on its own grid. A marker of a finer grid (a tag36h11 tag,
a 6x6 ArUco marker) read on a 4x4 marker's grid gives a pattern of cells sampled from its own,
and one such pattern in 16 is a ``DICT_4X4_1000`` code. The border passes too: the finer
marker's black border lies under the coarse one's. So ``DICT_4X4_1000`` "finds" tags on the
tag36h11 photos, and ``tag16h5`` finds them on ChArUco boards.

:func:`finer_markers` asks whether the quad is better explained by a marker of a finer family.
A cheap bit reading of the quad on each finer grid proposes the nearest code of each finer
dictionary; the proposal is accepted only when that marker's image, blurred and scaled to the
quad's gray levels, leaves at most :data:`FINER_FIT` of the residual the claimed marker's
image leaves. Bits alone cannot decide: a true 4x4 marker read on an 8-cell grid repeats rows
and columns, and 3-15 % of them come within 2-3 bits of some 36-bit code. The images can: on
the finer grid the cell edges fall where the coarse marker has none. ``docs/conventions.md``
("Ghost tags") gives the measurements.

:func:`unprinted` asks whether the quad is a printed marker at all. A printed symbol (the
"fragile" glass on a parcel) can read as a 4x4 code with every bit right: its thin light
strokes fall in the cells the code has white. Its own marker's image, fitted to the quad's
canonical square, then leaves the white paper far from flat: the strokes fill a fraction of
each cell, and the fitted contrast is their dim average.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from functools import lru_cache
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from posekit.detection import Detection
from posekit.families import FAMILIES, Family, opencv_dictionary, printed_cells
from posekit.image import GrayImage
from posekit.refine import refine_quads, square_homographies

__all__ = [
    "FINER_FIT",
    "MAX_CHECKED_BITS",
    "MAX_WHITE_SHARE",
    "PROPOSAL_BITS",
    "checks_misreads",
    "finer_markers",
    "unprinted",
]

#: A finer marker is accepted when its image leaves at most this share of the residual the
#: claimed marker's image leaves (measured: ghosts 0.05-0.85, 39 of 40 at or below 0.8;
#: true markers 1.23 and up).
FINER_FIT = 0.8
#: A finer reading within this share of its bits of a code is proposed (2 of 36, 3 of 49).
PROPOSAL_BITS = 1 / 16
#: Families of at most this many data bits are checked: there a random reading is a code one
#: time in 16 (DICT_4X4_1000) to 10^4 (tag25h9); with 36 bits, one in 2x10^4 or fewer.
MAX_CHECKED_BITS = 25
#: A checked family's detection is refused when, where its marker's image is flat white, the
#: quad's residual is more than this share of its contrast (``_paper_share``). Measured: true
#: markers at most 0.18 on the shared photos and 0.26 on renders (``small``'s 15 px tags, and
#: markers warped with noise 10 or JPEG quality 40); the printed symbol the photos show as
#: ``DICT_4X4_50`` marker 17, 0.35.
MAX_WHITE_SHARE = 0.3
#: Where the marker's blurred image is at least this share of white, it is flat white
#: (``_paper_share``).
_FLAT_WHITE = 0.9
#: A quad whose flat white is under this share of its square is not judged.
_MIN_FLAT_SHARE = 0.02
#: The predefined dictionaries a misread marker may truly belong to (the largest of each kind;
#: the smaller dictionaries of a size are their first codes).
FINER_FAMILIES = (
    "DICT_5X5_1000",
    "DICT_ARUCO_ORIGINAL",
    "tag25h9",
    "DICT_6X6_1000",
    "DICT_ARUCO_MIP_36h12",
    "tag36h10",
    "tag36h11",
    "DICT_7X7_1000",
)
#: Pixels across the quad's canonical image, in which the two markers' images are compared.
_CANONICAL = 48
#: Blurs (sigma, image pixels) tried for each marker's image; the best is kept.
_BLURS_PX = (0.0, 0.6, 1.2, 2.0)
#: Share of a reading's border cells allowed to read white (OpenCV's
#: ``maxErroneousBitsInBorderRate``).
_BORDER_ERRORS = 0.35
#: Gray levels between a reading's border and its light cells below which it reads nothing.
_MIN_CONTRAST = 10.0


def checks_misreads(family: Family) -> bool:
    """Whether :func:`finer_markers` checks a family's detections: the weak families with a
    plain layout (a one-cell black border inside the quad) that OpenCV draws.

    Parameters
    ----------
    family : Family

    Returns
    -------
    bool
    """
    plain = family.total_width - family.width_at_border == 2
    return _drawn(family) and plain and family.data_bits**2 <= MAX_CHECKED_BITS


def finer_markers(
    gray: GrayImage,
    detections: Sequence[Detection],
    families: Mapping[str, Family],
    also: Sequence[Family] = (),
) -> list[str | None]:
    """For each detection, the finer family whose marker explains its quad better than the
    detection's own code does.

    Parameters
    ----------
    gray : ndarray
        The image the detections came from.
    detections : sequence of Detection
        Corners in posekit's order and pixel convention.
    families : mapping
        Family name -> :class:`Family`, for every detection's family (its code is drawn from
        the detection's id).
    also : sequence of Family
        Further families that may be the truth, such as the detector's own.

    Returns
    -------
    list of str or None
        Per detection, the finer family's name, or None when the detection stands (always
        None for families :func:`checks_misreads` leaves alone).
    """
    found: list[str | None] = [None] * len(detections)
    groups: dict[str, list[int]] = {}
    for i, detection in enumerate(detections):
        if checks_misreads(families[detection.family]):
            groups.setdefault(detection.family, []).append(i)
    for name, members in groups.items():
        family = families[name]
        quads = np.array([detections[i].corners for i in members], dtype=np.float64)
        proposals = _proposals(gray, quads, family, tuple(also))
        for k, candidates in proposals.items():
            canonical, side = _resampled(gray, quads[k])
            # posekit's corner 0 is the family's upright top-left.
            claimed = _marker_image(family, detections[members[k]].id, 0)
            own = max(_misfit(canonical, claimed, side), 1e-12)
            for candidate, marker_id, turn in candidates:
                # The reading turned ``turn`` times is the code as OpenCV draws it, which is
                # the upright marker turned ``opencv_turns`` times.
                image = _marker_image(candidate, marker_id, -turn - candidate.opencv_turns)
                if _misfit(canonical, image, side) <= FINER_FIT * own:
                    found[members[k]] = candidate.name
                    break
    return found


def _proposals(
    gray: GrayImage, quads: npt.NDArray[np.float64], family: Family, also: tuple[Family, ...]
) -> dict[int, list[tuple[Family, int, int]]]:
    """Per quad index, the (finer family, its id, turns) of each finer grid on which the quad
    reads within :data:`PROPOSAL_BITS` of the grid's bits of a finer family's code."""
    homographies = square_homographies(quads)
    proposals: dict[int, list[tuple[Family, int, int]]] = {}
    for size, (finer, offsets, codes) in _tables(family, also).items():
        bits, readable = _read_bits(gray, homographies, size)
        # (quad and turn, code): the codes' axis last and contiguous is three times faster.
        apart = np.bitwise_count(np.bitwise_xor(_turns(bits).reshape(-1, 1), codes[None, :]))
        nearest = apart.argmin(axis=1)
        distances = apart[np.arange(len(apart)), nearest].reshape(len(quads), 4)
        turns = distances.argmin(axis=1)
        distance = distances[np.arange(len(quads)), turns]
        for k in np.flatnonzero(readable & (distance <= size * size * PROPOSAL_BITS)):
            turn = int(turns[k])
            code = int(nearest[4 * k + turn])
            which = int(np.searchsorted(offsets, code, side="right")) - 1
            proposals.setdefault(int(k), []).append(
                (finer[which], code - int(offsets[which]), turn)
            )
    return proposals


def _drawn(family: Family) -> bool:
    """Whether OpenCV draws the family's markers (the classic layouts, not AprilTag 3's)."""
    return (family.opencv is not None or family.dictionary is not None) and (
        not family.reversed_border
    )


@lru_cache(maxsize=64)
def _tables(
    family: Family, also: tuple[Family, ...]
) -> dict[int, tuple[tuple[Family, ...], npt.NDArray[np.int64], npt.NDArray[np.uint64]]]:
    """Per grid size finer than the family's: the finer families, where each one's codes
    start, and all their codes (:func:`_codes`) in one array."""
    finer: dict[int, list[Family]] = {}
    for candidate in (*(FAMILIES[name] for name in FINER_FAMILIES), *also):
        size = candidate.data_bits
        if size > family.data_bits and _drawn(candidate) and candidate not in finer.get(size, []):
            finer.setdefault(size, []).append(candidate)
    tables = {}
    for size, families in sorted(finer.items()):
        codes = [_codes(f) for f in families]
        offsets = np.cumsum([0] + [len(c) for c in codes[:-1]]).astype(np.int64)
        tables[size] = (tuple(families), offsets, np.concatenate(codes))
    return tables


@lru_cache(maxsize=64)
def _dictionary(family: Family) -> Any:
    return opencv_dictionary(family)


def _patch(
    gray: GrayImage, corners: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float64]]:
    """The image around the quad, in float32, and the corners in its coordinates."""
    low = np.maximum(np.floor(corners.min(axis=0)).astype(int) - 2, 0)
    high = np.minimum(np.ceil(corners.max(axis=0)).astype(int) + 3, gray.shape[1::-1])
    patch = np.asarray(gray[low[1] : high[1], low[0] : high[0]], dtype=np.float32)
    return patch, corners - low


def _resampled(
    gray: GrayImage, corners: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.float64], float]:
    """The quad on the canonical square (``_canonical``) and its mean side (px)."""
    patch, local = _patch(gray, corners)
    side = float(np.linalg.norm(np.roll(local, -1, axis=0) - local, axis=1).mean())
    return _canonical(patch, local), side


@lru_cache(maxsize=16)
def _cell_centres(size: int) -> npt.NDArray[np.float64]:
    """The centres of a grid of ``size`` data cells and its border on the unit square, row
    by row: (cells, 3) homogeneous."""
    centres = (np.arange(size + 2) + 0.5) / (size + 2)
    u, v = np.meshgrid(centres, centres)
    return np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)


def _read_bits(
    gray: GrayImage, homographies: npt.NDArray[np.float64], size: int
) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.bool_]]:
    """Quads (the unit square's homographies onto them) read on a grid of ``size`` data
    cells inside a one-cell border: each cell's centre against the threshold halfway
    between the border's median gray and the data cells' 90th percentile. Also whether
    each reading holds: a black border (OpenCV's ``maxErroneousBitsInBorderRate``) and
    some contrast."""
    n = size + 2
    count = len(homographies)
    mapped = np.matmul(homographies[:, None], _cell_centres(size)[None, :, :, None])[..., 0]
    xy = (mapped[:, :, :2] / mapped[:, :, 2:]).astype(np.float32).reshape(-1, 1, 2)
    values = cv2.remap(
        np.ascontiguousarray(gray),
        np.ascontiguousarray(xy[:, :, 0]),
        np.ascontiguousarray(xy[:, :, 1]),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    cells = np.asarray(values, dtype=np.float64).reshape(count, n, n)
    border = np.concatenate(
        [cells[:, 0], cells[:, -1], cells[:, 1:-1, 0], cells[:, 1:-1, -1]], axis=1
    )
    data = cells[:, 1:-1, 1:-1].reshape(count, -1)
    black = np.median(border, axis=1)
    light = np.percentile(data, 90, axis=1)
    threshold = (black + light) / 2.0
    readable = (light - black >= _MIN_CONTRAST) & (
        np.mean(border > threshold[:, None], axis=1) <= _BORDER_ERRORS
    )
    bits = (data > threshold[:, None]).astype(np.uint8).reshape(count, size, size)
    return bits, readable


def _turns(bits: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint64]:
    """Readings ``(quads, size, size)`` in their four turns (``np.rot90``), each as one
    integer (:func:`_weights`): ``(quads, 4)``."""
    count, size = len(bits), bits.shape[1]
    turned = np.stack([np.rot90(bits, k, axes=(1, 2)) for k in range(4)], axis=1)
    integers: npt.NDArray[np.uint64] = turned.reshape(count, 4, size * size).astype(
        np.uint64
    ) @ _weights(size)
    return integers


@lru_cache(maxsize=8)
def _weights(size: int) -> npt.NDArray[np.uint64]:
    """Cells read row by row to one integer, the first cell the most significant bit."""
    return np.array([1 << (size * size - 1 - i) for i in range(size * size)], dtype=np.uint64)


@lru_cache(maxsize=64)
def _codes(family: Family) -> npt.NDArray[np.uint64]:
    """Each code of the family as drawn, as an integer (:func:`_weights`). OpenCV packs a
    code's cells row by row, eight to a byte, the last byte's cells in its low bits; its
    ``bytesList`` holds each code's four turns one after the other (the array's shape,
    ``(codes, bytes, 4)``, is not its layout)."""
    size = family.data_bits
    full, rest = divmod(size * size, 8)
    listed = np.asarray(_dictionary(family).bytesList)
    packed = listed.reshape(len(listed), 4, -1)[:, 0, :]  # each code as drawn
    bits = np.unpackbits(packed[:, :full], axis=1)
    if rest:
        last = np.unpackbits(packed[:, full : full + 1], axis=1)[:, 8 - rest :]
        bits = np.concatenate([bits, last], axis=1)
    codes: npt.NDArray[np.uint64] = bits.astype(np.uint64) @ _weights(size)
    return codes


def _canonical(
    patch: npt.NDArray[np.float32], corners: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    """The quad resampled onto a square of ``_CANONICAL`` pixels, corner 0 top-left."""
    # Pixel centres on integers: the square's edges at -0.5 and _CANONICAL - 0.5.
    to_unit = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, _CANONICAL]]) / _CANONICAL
    to_square = np.linalg.inv(square_homographies(corners[None])[0] @ to_unit)
    warped = cv2.warpPerspective(
        patch,
        to_square,
        (_CANONICAL, _CANONICAL),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return np.asarray(warped, dtype=np.float64)


@lru_cache(maxsize=256)
def _marker_image_cached(family: Family, marker_id: int, turns: int) -> bytes:
    pad = (family.total_width - family.width_at_border) // 2
    cells = printed_cells(family, marker_id)
    assert cells is not None  # checks_misreads and _drawn admit drawn families only
    square = cells[pad : cells.shape[0] - pad, pad : cells.shape[1] - pad]
    block = np.ones((_CANONICAL, _CANONICAL), dtype=np.float32)
    drawn = np.kron(square.astype(np.float32) * np.float32(255.0), block)
    image = cv2.resize(drawn, (_CANONICAL, _CANONICAL), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(np.rot90(image, turns), dtype=np.float64).tobytes()


def _marker_image(family: Family, marker_id: int, turns: int) -> npt.NDArray[np.float64]:
    """The marker upright (``printed_cells``, black border to black border) on the canonical
    square, turned ``turns`` quarter turns (``np.rot90``)."""
    flat = np.frombuffer(_marker_image_cached(family, int(marker_id), turns % 4), dtype=np.float64)
    return flat.reshape(_CANONICAL, _CANONICAL)


def _misfit(
    canonical: npt.NDArray[np.float64], image: npt.NDArray[np.float64], side_px: float
) -> float:
    """The least residual of the canonical quad against a marker's image blurred by any of
    ``_BLURS_PX``, its gray levels fitted (a gain of at least 0, and an offset)."""
    target = canonical.ravel()
    target = target - target.mean()
    best = np.inf
    scale = _CANONICAL / max(side_px, 1e-9)
    for sigma_px in _BLURS_PX:
        sigma = sigma_px * scale
        blurred = cv2.GaussianBlur(image, (0, 0), sigma) if sigma > 0.05 else image
        model = blurred.ravel() - blurred.mean()
        power, along = float(model @ model), float(model @ target)
        # A negative gain would fit the marker's negative: the residual is then the target's.
        gain = max(along, 0.0) / power if power > 0 else 0.0
        best = min(best, float(target @ target) - gain * along)
    return best


def unprinted(
    gray: GrayImage,
    detections: Sequence[Detection],
    families: Mapping[str, Family],
) -> list[bool]:
    """For each detection, whether its pixels are unlike its marker as printed: where the
    marker's image is flat white, the quad is not (``MAX_WHITE_SHARE``), or it holds no paper
    lighter than the ink.

    The quad is resampled onto the canonical square, as in :func:`finer_markers`, and
    compared with its own marker's image (``_paper_share``); a quad that fails is judged
    again on corners fitted to its sides (``posekit.refine.refine_quads``), and refused only
    if it fails again or its sides cannot be fitted. Only the families :func:`checks_misreads`
    checks are judged; others are never refused. A quad too blurred to show flat paper
    (``_MIN_FLAT_SHARE``) stands.

    Parameters
    ----------
    gray : ndarray
        The image the detections came from.
    detections : sequence of Detection
        Corners in posekit's order and pixel convention.
    families : mapping
        Family name -> :class:`Family`, for every detection's family.

    Returns
    -------
    list of bool
        Per detection, True where it is refused.
    """
    suspects: list[int] = []
    for i, detection in enumerate(detections):
        family = families[detection.family]
        if checks_misreads(family) and _unflat(gray, detection.corners, family, detection.id):
            suspects.append(i)
    refused = [False] * len(detections)
    if not suspects:
        return refused
    # A backend's corners can be a pixel off on a small marker, which puts the edges of its
    # cells where the image is flat: a suspect is judged again on corners fitted to its sides.
    fits = refine_quads(
        gray,
        np.array([detections[i].corners for i in suspects], dtype=np.float64),
        [families[detections[i].family].width_at_border for i in suspects],
    )
    for i, fit in zip(suspects, fits, strict=True):
        detection = detections[i]
        family = families[detection.family]
        refused[i] = not fit.ok or _unflat(gray, fit.corners, family, detection.id)
    return refused


def _unflat(gray: GrayImage, corners: npt.ArrayLike, family: Family, marker_id: int) -> bool:
    """Whether the quad's paper is further from flat than ``MAX_WHITE_SHARE``."""
    canonical, side = _resampled(gray, np.asarray(corners, dtype=np.float64))
    image = _marker_image(family, marker_id, 0)
    return bool(_paper_share(canonical, image, side) > MAX_WHITE_SHARE)


@lru_cache(maxsize=1)
def _plane_terms() -> npt.NDArray[np.float64]:
    """(3, N): 1, x and y across the canonical square (-1 to 1)."""
    axis = np.linspace(-1.0, 1.0, _CANONICAL)
    y, x = np.meshgrid(axis, axis, indexing="ij")
    return np.stack([np.ones(x.size), x.ravel(), y.ravel()])


def _paper_share(
    canonical: npt.NDArray[np.float64], image: npt.NDArray[np.float64], side_px: float
) -> float:
    """The residual RMS where the marker's image is flat white, over the fitted contrast.

    The image is blurred by whichever of ``_BLURS_PX`` fits best, under a black level and a
    contrast that each vary linearly across the quad (light falls unevenly). Flat white is
    where the blurred image is at least ``_FLAT_WHITE`` of white. NaN when under
    ``_MIN_FLAT_SHARE`` of the square is; infinite when the contrast is not positive."""
    target = canonical.ravel()
    plane = _plane_terms()
    scale = _CANONICAL / max(side_px, 1e-9)
    blurred = [
        cv2.GaussianBlur(image, (0, 0), sigma * scale) if sigma * scale > 0.05 else image
        for sigma in _BLURS_PX
    ]
    whites = np.stack([b.ravel() for b in blurred]) / 255.0  # (blurs, N), 0 ink to 1 paper
    # Every blur's least squares at once: (blurs, 6, N) terms, their normal equations.
    terms = np.concatenate(
        [np.broadcast_to(plane, (len(whites), *plane.shape)), plane * whites[:, None]], axis=1
    )
    along = terms @ target
    gram = terms @ terms.transpose(0, 2, 1) + 1e-9 * np.eye(6)
    coefficients = np.linalg.solve(gram, along[:, :, None])[:, :, 0]
    costs = float(target @ target) - np.einsum("bi,bi->b", coefficients, along)
    best = int(np.argmin(costs))
    white = whites[best]
    residual = target - coefficients[best] @ terms[best]
    contrast = float(coefficients[best, 3])
    flat = white >= _FLAT_WHITE
    if flat.mean() < _MIN_FLAT_SHARE:
        return float("nan")
    if contrast <= 0.0:
        return float("inf")
    return float(np.sqrt(np.mean(residual[flat] ** 2)) / contrast)
