"""The paper's trigonometry-free orientation: a, b, d, f, g, h and mixed multiplication.

Kuan Peng, *Computing orientation with complex multiplication but without trigonometric
function* (2022); equation numbers below are the paper's. Frames, the pole choice and the
quaternion order are written once in ``docs/conventions.md``.

A body's orientation in a ground frame is fixed by two points given in the ground frame:
its *nose* ``D`` (the direction the body points, its ``e_x``) and its *side* ``S`` (a point
that fixes the roll about the nose; its component across the nose gives ``e_y``). From
their coordinates alone::

    r_xy = sqrt(x^2 + y^2), |D| = sqrt(x^2 + y^2 + z^2)                    (34, 57)
    a = x / r_xy, b = y / r_xy, d = r_xy / |D|, f = z / |D|                 (44, 57)
    d_x = (a d, b d, f), d_y = (-b, a, 0), d_z = (-a f, -b f, d)            (45)
    g = S.d_y / |S_yz|, h = S.d_z / |S_yz|                                  (58)
    e_x = d_x, e_y = g d_y + h d_z, e_z = -h d_y + g d_z                    (59)

``R = [e_x e_y e_z]`` maps body coordinates to ground coordinates; it equals
``Rz(theta) Ry(-phi) Rx(psi)`` with ``a + b i = exp(i theta)``, ``d + f i = exp(i phi)`` and
``g + h i = exp(i psi)`` (eq. 56).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from posekit.errors import InvalidInputError
from posekit.validation import (
    MATRIX_TOLERANCE,
    FloatArray,
    as_float_array,
    check_finite,
    check_rotation,
    check_trailing_shape,
    where_text,
)

__all__ = ["MATRIX_TOLERANCE", "Orientation", "angle_between", "mixed_product"]

#: ``|S_yz| <= PARALLEL_TOLERANCE * |S|`` means the side point does not fix the roll.
PARALLEL_TOLERANCE = 1e-9

#: ``r_xy <= POLE_TOLERANCE * |D|`` means the nose is on the pole (along ``g_z``).
POLE_TOLERANCE = float(np.finfo(np.float64).eps)

_UNIT_TOLERANCE = 1e-6


def mixed_product(
    u: npt.ArrayLike, e1: npt.ArrayLike, e2: npt.ArrayLike, c: npt.ArrayLike
) -> FloatArray:
    """Multiply a 3D vector lying in the plane ``(e1, e2)`` by a complex number (Definition 1).

    Parameters
    ----------
    u : array_like, shape (..., 3)
        Vectors in the plane spanned by ``e1`` and ``e2``; ``u = a e1 + b e2``. A component of
        ``u`` off the plane is ignored.
    e1, e2 : array_like, shape (..., 3)
        Orthonormal basis of the plane; ``e1`` plays the real axis, ``e2`` the imaginary axis.
    c : array_like of complex, shape (...)
        The complex numbers ``c = c_re + c_im i``.

    Returns
    -------
    ndarray, shape (..., 3)
        ``Re(u c) e1 + Im(u c) e2`` with ``u = a + b i`` (eq. 13). For ``|c| = 1`` this is ``u``
        rotated by ``arg c`` in the plane, from ``e1`` towards ``e2``.

    Examples
    --------
    >>> import numpy as np
    >>> mixed_product([1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], 1j)
    array([0., 1., 0.])
    """
    u_arr = check_trailing_shape(as_float_array(u, "u"), "u", (3,))
    e1_arr = check_trailing_shape(as_float_array(e1, "e1"), "e1", (3,))
    e2_arr = check_trailing_shape(as_float_array(e2, "e2"), "e2", (3,))
    try:
        c_arr = np.asarray(c, dtype=np.complex128)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(
            f"Expected c to be complex numbers, got {type(c).__name__}."
        ) from exc
    a = np.einsum("...i,...i->...", u_arr, e1_arr)
    b = np.einsum("...i,...i->...", u_arr, e2_arr)
    uv = (a + 1j * b) * c_arr
    result: FloatArray = uv.real[..., None] * e1_arr + uv.imag[..., None] * e2_arr
    return result


def angle_between(r1: npt.ArrayLike, r2: npt.ArrayLike) -> FloatArray:
    """Rotation angle in radians between rotation matrices, exact down to 1e-16 rad.

    Uses the chordal formula ``2 asin(|R1 - R2|_F / sqrt(8))``; the usual
    ``arccos((trace(R1^T R2) - 1) / 2)`` cannot resolve angles below about 1e-8 rad.

    Parameters
    ----------
    r1, r2 : array_like, shape (..., 3, 3)

    Returns
    -------
    ndarray, shape (...)
    """
    m1 = np.asarray(r1, dtype=np.float64)
    m2 = np.asarray(r2, dtype=np.float64)
    chord = np.sqrt(((m1 - m2) ** 2).sum(axis=(-2, -1))) / np.sqrt(8.0)
    result: FloatArray = 2.0 * np.arcsin(np.minimum(chord, 1.0))
    return result


#: Poses per block in the batch kernels: small enough for the temporaries to stay in cache.
_BLOCK = 8192


def _blocks(n: int) -> Iterator[slice]:
    for start in range(0, n, _BLOCK):
        yield slice(start, min(start + _BLOCK, n))


def _abdfgh_from_points(nose: FloatArray, side: FloatArray) -> FloatArray:
    """a, b, d, f, g, h, component first (shape ``(6, ...)``), from nose and side arrays.

    The work runs block by block over the flattened batch, vectorised within a block, so that
    the temporaries stay in cache; no Python code runs per pose. Raises for non-finite input,
    a zero-length nose or a side point parallel to the nose, naming the first bad index.
    """
    shape = np.broadcast_shapes(nose.shape, side.shape)[:-1]
    nose_flat = np.broadcast_to(nose, shape + (3,)).reshape(-1, 3)
    side_flat = np.broadcast_to(side, shape + (3,)).reshape(-1, 3)
    n = nose_flat.shape[0]
    out = np.empty((6, n))
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for block in _blocks(n):
            problem = _frame_block(
                nose_flat[block].T.copy(), side_flat[block].T.copy(), out[:, block]
            )
            if problem is not None:
                message, mask = problem
                full = np.zeros(n, dtype=bool)
                full[block] = mask
                raise InvalidInputError(message.format(where=where_text(full.reshape(shape))))
    return out.reshape((6,) + shape)


def _frame_single(nose: FloatArray, side: FloatArray) -> FloatArray | None:
    """``_frame_block`` for one pose in Python floats (the same operations in the same order,
    so the same numbers), about 20x faster than the array path for a single pose.

    Returns None where the array path must decide: the pole, or input it would refuse.
    """
    x, y, z = nose.tolist()
    sx, sy, sz = side.tolist()
    r2 = x * x + y * y
    r_xy = math.sqrt(r2)
    norm = math.sqrt(r2 + z * z)
    if not (r_xy > POLE_TOLERANCE * norm and math.isfinite(norm)):
        return None
    a, b, d, f = x / r_xy, y / r_xy, r_xy / norm, z / norm
    s_dy = sy * a - sx * b
    s_dz = sz * d - (sx * a + sy * b) * f
    s_yz2 = s_dy * s_dy + s_dz * s_dz
    tolerance = (sx * sx + sy * sy + sz * sz) * (PARALLEL_TOLERANCE * PARALLEL_TOLERANCE)
    if not (s_yz2 > tolerance and math.isfinite(s_yz2)):
        return None
    s_yz = math.sqrt(s_yz2)
    return np.array([a, b, d, f, s_dy / s_yz, s_dz / s_yz])


def _frame_block(
    nose: FloatArray, side: FloatArray, out: FloatArray
) -> tuple[str, npt.NDArray[np.bool_]] | None:
    """Fill ``out`` (6, n) with a..h from ``nose`` and ``side`` (3, n, contiguous rows).

    Returns ``None``, or a message template and the mask of the offending poses.
    """
    x, y, z = nose
    sx, sy, sz = side
    a, b, d, f, g, h = out
    r2 = x * x
    r2 += y * y
    r_xy = np.sqrt(r2)
    r2 += z * z
    norm = np.sqrt(r2)
    np.divide(x, r_xy, out=a)
    np.divide(y, r_xy, out=b)
    np.divide(r_xy, norm, out=d)
    np.divide(z, norm, out=f)
    pole = r_xy <= POLE_TOLERANCE * norm
    if pole.any():
        # A zero nose and (0, 0, inf) sit on the pole and would pass the checks below.
        zero = ~(norm > 0.0)
        if zero.any():
            return "Expected nose to be a non-zero vector, got a zero-length vector{where}.", zero
        infinite = ~np.isfinite(norm)
        if infinite.any():
            return "Expected nose to be finite, got NaN or inf{where}.", infinite
        # Docs: conventions.md, "The pole". On the pole theta is free; choose it so that
        # d_y points along the side point's horizontal part, which makes psi = 0.
        s_xy = np.sqrt(sx[pole] ** 2 + sy[pole] ** 2)
        a[pole] = sy[pole] / s_xy
        b[pole] = -sx[pole] / s_xy
        d[pole] = 0.0
        f[pole] = np.sign(z[pole])
    # S . d_y and S . d_z (eq. 39), then g and h (eq. 58).
    s_dy = sy * a
    s_dy -= sx * b
    s_dz = sx * a
    s_dz += sy * b
    s_dz *= f
    np.subtract(sz * d, s_dz, out=s_dz)
    s_yz2 = s_dy * s_dy
    s_yz2 += s_dz * s_dz
    s_yz = np.sqrt(s_yz2)
    np.divide(s_dy, s_yz, out=g)
    np.divide(s_dz, s_yz, out=h)
    s_norm2 = sx * sx
    s_norm2 += sy * sy
    s_norm2 += sz * sz
    s_norm2 *= PARALLEL_TOLERANCE * PARALLEL_TOLERANCE
    # NaN compares false: non-finite input lands here too and is told apart below.
    parallel = ~(s_yz2 > s_norm2)
    if not parallel.any():
        return None
    for name, points in (("nose", nose), ("side", side)):
        bad = np.asarray(~np.isfinite(points).all(0))
        if bad.any():
            return f"Expected {name} to be finite, got NaN or inf{{where}}.", bad
    return (
        "Expected side to have a component across nose, got a side point parallel to "
        "nose (or zero){where}.",
        parallel,
    )


def _matrix_block(p: FloatArray, out: FloatArray) -> None:
    """Fill ``out`` (3, 3, n) with ``[e_x e_y e_z]`` from a..h ``p`` (6, n) (eq. 45, 59)."""
    a, b, d, f, g, h = p
    af = a * f
    bf = b * f
    # e_x = d_x = (a d, b d, f)
    np.multiply(a, d, out=out[0, 0])
    np.multiply(b, d, out=out[1, 0])
    out[2, 0] = f
    # e_y = d_y . (g + h i) = g d_y + h d_z, with d_y = (-b, a, 0) and d_z = (-a f, -b f, d)
    t = g * b
    t += h * af
    np.negative(t, out=out[0, 1])
    np.multiply(g, a, out=out[1, 1])
    out[1, 1] -= h * bf
    np.multiply(h, d, out=out[2, 1])
    # e_z = e_y . i = -h d_y + g d_z
    np.multiply(h, b, out=out[0, 2])
    out[0, 2] -= g * af
    t = h * a
    t += g * bf
    np.negative(t, out=out[1, 2])
    np.multiply(g, d, out=out[2, 2])


def _matrix_from_abdfgh(p: FloatArray) -> FloatArray:
    """Rotation matrices ``(..., 3, 3)`` from component-first a..h ``p`` (6, ...)."""
    if p.shape == (6,):  # one pose: ``_matrix_block``'s operations on Python floats
        a, b, d, f, g, h = p.tolist()
        af, bf = a * f, b * f
        return np.array(
            [
                [a * d, -(g * b + h * af), h * b - g * af],
                [b * d, g * a - h * bf, -(h * a + g * bf)],
                [f, h * d, g * d],
            ]
        )
    shape = p.shape[1:]
    flat = p.reshape(6, -1)
    n = flat.shape[1]
    out = np.empty((n, 3, 3))
    scratch = np.empty((3, 3, min(n, _BLOCK)))
    for block in _blocks(n):
        width = block.stop - block.start
        _matrix_block(flat[:, block], scratch[:, :, :width])
        out[block] = scratch[:, :, :width].transpose(2, 0, 1)
    return out.reshape(shape + (3, 3))


def _abdfgh_from_matrix(matrix: FloatArray) -> FloatArray:
    """Component-first a..h of rotation matrices: nose ``e_x`` (column 0), side ``e_y``."""
    return _abdfgh_from_points(matrix[..., :, 0], matrix[..., :, 1])


def _check_vectors(value: npt.ArrayLike, name: str, size: int) -> FloatArray:
    return check_finite(check_trailing_shape(as_float_array(value, name), name, (size,)), name, 1)


class Orientation:
    """One orientation or a batch, stored as the paper's numbers a, b, d, f, g, h.

    ``(a, b)``, ``(d, f)`` and ``(g, h)`` are the unit complex numbers ``exp(i theta)``,
    ``exp(i phi)`` and ``exp(i psi)``: heading about ``g_z``, elevation of the nose above the
    ``(g_x, g_y)`` plane, and roll about the nose. ``d >= 0`` always (phi in [-90, 90] deg).
    The rotation maps body coordinates to ground coordinates.

    Build one with :meth:`from_points`, :meth:`from_angles`, :meth:`from_abdfgh`,
    :meth:`from_matrix`, :meth:`from_quat` or :meth:`from_rotvec`; do not call the class.

    **Convention**: ``R = [e_x e_y e_z] = Rz(theta) Ry(-phi) Rx(psi)``, i.e.
    ``scipy.spatial.transform.Rotation.from_euler("ZYX", [theta, -phi, psi])``. On the pole
    (nose along ``+-g_z``) theta is chosen so that psi = 0. See ``docs/conventions.md``.

    Examples
    --------
    >>> o = Orientation.from_points(nose=[1.0, 1.0, 0.0], side=[0.0, 0.0, 1.0])
    >>> o.as_angles(degrees=True).round(6)
    array([45.,  0., 90.])
    >>> o.apply([1.0, 0.0, 0.0]).round(6)
    array([0.707107, 0.707107, 0.      ])
    """

    __slots__ = ("_p",)
    #: a..h component first, shape ``(6, *batch)``: each number is one contiguous row.
    _p: FloatArray

    def __init__(self, components: FloatArray, *, _private: bool = False) -> None:
        if not _private:
            raise TypeError(
                "Orientation is built with a from_* constructor, e.g. Orientation.from_points."
            )
        self._p = components

    # Constructors ---------------------------------------------------------------------------

    @classmethod
    def from_points(cls, nose: npt.ArrayLike, side: npt.ArrayLike) -> Orientation:
        """Orientation from the ground coordinates of a nose point and a side point.

        Parameters
        ----------
        nose : array_like, shape (..., 3)
            ``D``: the body's direction ``e_x`` is ``D / |D|`` (eq. 32).
        side : array_like, shape (..., 3)
            ``S``: its component across ``D`` fixes ``e_y`` (eq. 40). Broadcasts with ``nose``.

        Returns
        -------
        Orientation

        Raises
        ------
        InvalidInputError
            A wrong shape, NaN or inf, a zero-length nose, or a side point parallel to the nose
            (``|S_yz| <= 1e-9 |S|``); the message names the first offending index.
        """
        nose_arr = check_trailing_shape(as_float_array(nose, "nose"), "nose", (3,))
        side_arr = check_trailing_shape(as_float_array(side, "side"), "side", (3,))
        if nose_arr.shape == side_arr.shape == (3,):
            single = _frame_single(nose_arr, side_arr)
            if single is not None:
                return cls(single, _private=True)
        try:
            np.broadcast_shapes(nose_arr.shape, side_arr.shape)
        except ValueError as exc:
            raise InvalidInputError(
                f"Expected nose and side to broadcast, got shapes {nose_arr.shape} and "
                f"{side_arr.shape}."
            ) from exc
        return cls(_abdfgh_from_points(nose_arr, side_arr), _private=True)

    @classmethod
    def from_angles(
        cls,
        theta: npt.ArrayLike,
        phi: npt.ArrayLike,
        psi: npt.ArrayLike,
        *,
        degrees: bool = False,
    ) -> Orientation:
        """Orientation from heading theta, elevation phi and roll psi (case 1, eq. 56).

        An elevation outside [-90, 90] degrees is folded back (theta + 180, 180 - phi,
        psi + 180 give the same rotation) so that ``d >= 0``.

        Parameters
        ----------
        theta, phi, psi : array_like
            Heading, elevation and roll; they broadcast together.
        degrees : bool
            The angles are in degrees rather than radians.

        Returns
        -------
        Orientation
        """
        names = ("theta", "phi", "psi")
        arrays = [
            check_finite(as_float_array(v, n), n, 0)
            for v, n in zip((theta, phi, psi), names, strict=True)
        ]
        try:
            t, p, s = np.broadcast_arrays(*arrays)
        except ValueError as exc:
            raise InvalidInputError(
                f"Expected theta, phi and psi to broadcast, got shapes {[a.shape for a in arrays]}."
            ) from exc
        if degrees:
            t, p, s = np.deg2rad(t), np.deg2rad(p), np.deg2rad(s)
        out = np.stack([np.cos(t), np.sin(t), np.cos(p), np.sin(p), np.cos(s), np.sin(s)])
        flip = out[2] < 0.0
        for row in (0, 1, 2, 4, 5):
            out[row] = np.where(flip, -out[row], out[row])
        return cls(out, _private=True)

    @classmethod
    def from_abdfgh(cls, p: npt.ArrayLike) -> Orientation:
        """Orientation from the numbers ``(a, b, d, f, g, h)``, shape ``(..., 6)``.

        Each pair must be a unit complex number within 1e-6 and ``d >= 0``; the pairs are
        renormalised.

        Parameters
        ----------
        p : array_like, shape (..., 6)

        Returns
        -------
        Orientation

        Raises
        ------
        InvalidInputError
            If a pair is not a unit pair within 1e-6 or ``d < 0``.
        """
        arr = _check_vectors(p, "abdfgh", 6)
        pairs = arr.reshape(arr.shape[:-1] + (3, 2))
        norms = np.sqrt((pairs**2).sum(-1))
        bad = (np.abs(norms - 1.0) > _UNIT_TOLERANCE).any(-1)
        if bad.any():
            raise InvalidInputError(
                "Expected (a, b), (d, f) and (g, h) to be unit pairs within "
                f"{_UNIT_TOLERANCE:g}, got norms {norms[bad][0].round(9).tolist()}"
                f"{where_text(np.asarray(bad))}."
            )
        bad = arr[..., 2] < -_UNIT_TOLERANCE
        if bad.any():
            raise InvalidInputError(
                "Expected d = cos(phi) >= 0 (phi in [-90, 90] degrees), got "
                f"d = {arr[..., 2][bad].flat[0]:.6g}{where_text(np.asarray(bad))}."
            )
        out = (pairs / norms[..., None]).reshape(arr.shape)
        out[..., 2] = np.maximum(out[..., 2], 0.0)
        return cls(np.ascontiguousarray(np.moveaxis(out, -1, 0)), _private=True)

    @classmethod
    def from_matrix(cls, matrix: npt.ArrayLike) -> Orientation:
        """Orientation from rotation matrices, shape ``(..., 3, 3)`` (body to ground).

        Parameters
        ----------
        matrix : array_like, shape (..., 3, 3)

        Returns
        -------
        Orientation

        Raises
        ------
        InvalidInputError
            If a matrix is not orthonormal within :data:`MATRIX_TOLERANCE` or has
            ``det != 1``; the message names the first offending index.
        """
        arr = check_rotation(as_float_array(matrix, "matrix"), "matrix")
        return cls(_abdfgh_from_matrix(arr), _private=True)

    @classmethod
    def from_quat(cls, quat: npt.ArrayLike, *, scalar_first: bool = False) -> Orientation:
        """Orientation from quaternions ``(x, y, z, w)``, or ``(w, x, y, z)`` with
        ``scalar_first=True``; shape ``(..., 4)``. Quaternions are normalised.

        Parameters
        ----------
        quat : array_like, shape (..., 4)
        scalar_first : bool
            The scalar part comes first, ``(w, x, y, z)``.

        Returns
        -------
        Orientation

        Raises
        ------
        InvalidInputError
            For a zero quaternion, a wrong shape, NaN or inf.
        """
        arr = _check_vectors(quat, "quat", 4)
        bad = ~(np.sqrt((arr**2).sum(-1)) > 1e-12)
        if bad.any():
            raise InvalidInputError(
                f"Expected quat to be non-zero, got a zero quaternion{where_text(bad)}."
            )
        matrix = Rotation.from_quat(arr.reshape(-1, 4), scalar_first=scalar_first).as_matrix()
        return cls(_abdfgh_from_matrix(matrix.reshape(arr.shape[:-1] + (3, 3))), _private=True)

    @classmethod
    def from_rotvec(cls, rotvec: npt.ArrayLike, *, degrees: bool = False) -> Orientation:
        """Orientation from rotation vectors (axis times angle), shape ``(..., 3)``.

        Parameters
        ----------
        rotvec : array_like, shape (..., 3)
        degrees : bool
            The vectors' lengths are in degrees rather than radians.

        Returns
        -------
        Orientation
        """
        arr = _check_vectors(rotvec, "rotvec", 3)
        matrix = Rotation.from_rotvec(arr.reshape(-1, 3), degrees=degrees).as_matrix()
        return cls(_abdfgh_from_matrix(matrix.reshape(arr.shape[:-1] + (3, 3))), _private=True)

    @classmethod
    def identity(cls, num: int | None = None) -> Orientation:
        """The identity orientation, or ``num`` of them.

        Parameters
        ----------
        num : int, optional
            How many; one (a single orientation) by default.

        Returns
        -------
        Orientation
        """
        shape: tuple[int, ...] = () if num is None else (num,)
        out = np.zeros((6,) + shape)
        out[[0, 2, 4]] = 1.0
        return cls(out, _private=True)

    @classmethod
    def random(cls, num: int | None = None, *, rng: Any = None) -> Orientation:
        """Uniformly distributed random orientations (seeded by ``rng``, as numpy's).

        Parameters
        ----------
        num : int, optional
            How many; one (a single orientation) by default.
        rng : int or numpy.random.Generator, optional
            The seed or generator.

        Returns
        -------
        Orientation
        """
        generator = np.random.default_rng(rng)
        quat = generator.standard_normal((1 if num is None else num, 4))
        result = cls.from_quat(quat)
        return result[0] if num is None else result

    # Readers --------------------------------------------------------------------------------

    @property
    def abdfgh(self) -> FloatArray:
        """The numbers ``(a, b, d, f, g, h)``, shape ``(..., 6)`` (a new array)."""
        if self._p.ndim == 1:
            single: FloatArray = self._p.copy()
            return single
        return np.ascontiguousarray(np.moveaxis(self._p, 0, -1))

    @property
    def single(self) -> bool:
        """Whether this holds one orientation rather than a batch."""
        return self._p.ndim == 1

    @property
    def shape(self) -> tuple[int, ...]:
        """Batch shape: ``()`` for a single orientation."""
        return tuple(self._p.shape[1:])

    def as_matrix(self) -> FloatArray:
        """Rotation matrices ``[e_x e_y e_z]`` (eq. 45, 59), shape ``(..., 3, 3)``.

        Column ``j`` is the body axis ``e_j`` in ground coordinates, so ``R @ p_body`` is the
        point in the ground frame.

        Returns
        -------
        ndarray, shape (..., 3, 3)
        """
        return _matrix_from_abdfgh(self._p)

    def as_direction_frame(self) -> FloatArray:
        """The direction frame ``[d_x d_y d_z]`` (eq. 45), shape ``(..., 3, 3)``: the body
        before its roll.

        Returns
        -------
        ndarray, shape (..., 3, 3)
        """
        a, b, d, f = self._p[:4]
        zero = np.zeros_like(a)
        columns = [
            np.stack([a * d, b * d, f], -1),
            np.stack([-b, a, zero], -1),
            np.stack([-a * f, -b * f, d], -1),
        ]
        return np.stack(columns, -1)

    def as_angles(self, *, degrees: bool = False) -> FloatArray:
        """Heading theta, elevation phi and roll psi, shape ``(..., 3)``.

        theta and psi lie in (-180, 180], phi in [-90, 90] degrees.

        Parameters
        ----------
        degrees : bool
            Degrees rather than radians.

        Returns
        -------
        ndarray, shape (..., 3)
            ``(theta, phi, psi)``.
        """
        # (b, f, h) against (a, d, g): theta, phi, psi in one call
        angles = np.arctan2(self._p[1::2], self._p[0::2])
        if angles.ndim > 1:
            angles = np.moveaxis(angles, 0, -1)
        return np.rad2deg(angles) if degrees else angles

    def as_flight_angles(self, *, degrees: bool = False) -> FloatArray:
        """Pitch, roll and yaw ``(phi, psi, -theta)`` (paper section 5b), shape ``(..., 3)``.

        Parameters
        ----------
        degrees : bool
            Degrees rather than radians.

        Returns
        -------
        ndarray, shape (..., 3)
        """
        angles = self.as_angles(degrees=degrees)
        return np.stack([angles[..., 1], angles[..., 2], -angles[..., 0]], -1)

    def as_quat(self, *, scalar_first: bool = False, canonical: bool = True) -> FloatArray:
        """Unit quaternions ``(x, y, z, w)``, or ``(w, x, y, z)`` with ``scalar_first=True``.

        With ``canonical=True`` (the default) the scalar part is ``>= 0``.

        Parameters
        ----------
        scalar_first : bool
            Put the scalar part first.
        canonical : bool
            Choose the sign that makes the scalar part non-negative.

        Returns
        -------
        ndarray, shape (..., 4)
        """
        rot = Rotation.from_matrix(self.as_matrix().reshape(-1, 3, 3))
        quat = rot.as_quat(canonical=canonical, scalar_first=scalar_first)
        result: FloatArray = quat.reshape(self.shape + (4,))
        return result

    def as_rotvec(self, *, degrees: bool = False) -> FloatArray:
        """Rotation vectors (axis times angle, angle in [0, 180] degrees), shape ``(..., 3)``.

        Parameters
        ----------
        degrees : bool
            Lengths in degrees rather than radians.

        Returns
        -------
        ndarray, shape (..., 3)
        """
        rot = Rotation.from_matrix(self.as_matrix().reshape(-1, 3, 3))
        result: FloatArray = rot.as_rotvec(degrees=degrees).reshape(self.shape + (3,))
        return result

    def as_rotation(self) -> Rotation:
        """The same orientation as a ``scipy.spatial.transform.Rotation``.

        Returns
        -------
        scipy.spatial.transform.Rotation
        """
        return Rotation.from_matrix(self.as_matrix())

    def magnitude(self, *, degrees: bool = False) -> FloatArray:
        """Rotation angle of each orientation, resolved down to 1e-16 rad.

        Parameters
        ----------
        degrees : bool
            Degrees rather than radians.

        Returns
        -------
        ndarray or float
            Of the batch shape.
        """
        angle = angle_between(self.as_matrix(), np.eye(3))
        return np.rad2deg(angle) if degrees else angle

    def angle_to(self, other: Orientation, *, degrees: bool = False) -> FloatArray:
        """Angle of the rotation between ``self`` and ``other`` (chordal, exact for tiny angles).

        Parameters
        ----------
        other : Orientation
            Broadcasts with ``self``.
        degrees : bool
            Degrees rather than radians.

        Returns
        -------
        ndarray or float
        """
        angle = angle_between(self.as_matrix(), other.as_matrix())
        return np.rad2deg(angle) if degrees else angle

    # Operations -----------------------------------------------------------------------------

    def apply(self, points: npt.ArrayLike, *, inverse: bool = False) -> FloatArray:
        """Body coordinates to ground coordinates: ``x e_x + y e_y + z e_z`` (steps 12-13).

        Parameters
        ----------
        points : array_like, shape (..., 3)
            For a single orientation any number of points; for a batch, points broadcast
            against the batch shape.
        inverse : bool
            Map ground coordinates to body coordinates instead.

        Returns
        -------
        ndarray, shape (..., 3)
        """
        pts = check_trailing_shape(as_float_array(points, "points"), "points", (3,))
        matrix = self.as_matrix()
        if self.single:
            result: FloatArray = pts @ (matrix if inverse else matrix.T)
            return result
        if inverse:
            matrix = np.swapaxes(matrix, -1, -2)
        batch: FloatArray = np.matmul(matrix, pts[..., None])[..., 0]
        return batch

    def inv(self) -> Orientation:
        """The inverse orientation (ground to body).

        Returns
        -------
        Orientation
        """
        return Orientation(
            _abdfgh_from_matrix(np.swapaxes(self.as_matrix(), -1, -2)), _private=True
        )

    def __mul__(self, other: Orientation) -> Orientation:
        """Composition: ``(o1 * o2).apply(p) == o1.apply(o2.apply(p))``."""
        if not isinstance(other, Orientation):
            return NotImplemented
        return Orientation(
            _abdfgh_from_matrix(np.matmul(self.as_matrix(), other.as_matrix())), _private=True
        )

    def approx_equal(self, other: Orientation, atol: float = 1e-12) -> npt.NDArray[np.bool_]:
        """Whether the rotations agree to within ``atol`` radians.

        Parameters
        ----------
        other : Orientation
        atol : float
            Largest angle between them, radians.

        Returns
        -------
        ndarray of bool
            Of the batch shape.
        """
        return np.asarray(self.angle_to(other) <= atol)

    # Container protocol ---------------------------------------------------------------------

    def __len__(self) -> int:
        if self.single:
            raise TypeError("A single Orientation has no len().")
        return int(self._p.shape[1])

    def __getitem__(self, index: Any) -> Orientation:
        if self.single:
            raise TypeError("A single Orientation is not subscriptable.")
        key = index if isinstance(index, tuple) else (index,)
        return Orientation(np.ascontiguousarray(self._p[(slice(None),) + key]), _private=True)

    def __iter__(self) -> Iterator[Orientation]:
        if self.single:
            raise TypeError("A single Orientation is not iterable.")
        for i in range(len(self)):
            yield self[i]

    def __repr__(self) -> str:
        if self.single:
            theta, phi, psi = self.as_angles(degrees=True)
            numbers = ", ".join(f"{v:.6g}" for v in self._p)
            return (
                f"Orientation(abdfgh=[{numbers}], "
                f"theta={theta:.4f}, phi={phi:.4f}, psi={psi:.4f} deg)"
            )
        if self._p[0].size == 0:
            return f"Orientation(batch shape {self.shape}, empty)"
        first = self._p.reshape(6, -1)[:, 0].round(6).tolist()
        return f"Orientation(batch shape {self.shape}, first abdfgh={first})"

    def __reduce__(self) -> tuple[Any, ...]:
        return (_restore, (self._p,))


def _restore(components: FloatArray) -> Orientation:
    """Unpickle an Orientation bit for bit."""
    return Orientation(np.asarray(components, dtype=np.float64), _private=True)
