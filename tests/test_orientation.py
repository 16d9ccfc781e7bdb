"""The paper's orientation against independent references: TRIAD, scipy's ZYX, the paper's steps."""

from __future__ import annotations

import pickle
from typing import Any

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.spatial.transform import Rotation

import posekit
from posekit import InvalidInputError, Orientation, angle_between, mixed_product

TOL = 1e-12


def triad(nose: np.ndarray, side: np.ndarray) -> np.ndarray:
    """Gram-Schmidt frame of (nose, side): the reference the paper's frame must equal."""
    ex = nose / np.linalg.norm(nose, axis=-1, keepdims=True)
    ey = side - (side * ex).sum(-1, keepdims=True) * ex
    ey /= np.linalg.norm(ey, axis=-1, keepdims=True)
    return np.stack([ex, ey, np.cross(ex, ey)], -1)


def zyx(theta: np.ndarray, phi: np.ndarray, psi: np.ndarray) -> np.ndarray:
    return Rotation.from_euler("ZYX", np.stack([theta, -phi, psi], -1)).as_matrix()


finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
vec3 = hnp.arrays(np.float64, 3, elements=finite)


def _angle(u: np.ndarray, v: np.ndarray) -> float:
    cross = np.linalg.norm(np.cross(u, v))
    return float(np.arctan2(cross, abs(np.dot(u, v))))


@settings(max_examples=400, deadline=None)
@given(nose=vec3, side=vec3)
def test_from_points_equals_triad_and_zyx(nose: np.ndarray, side: np.ndarray) -> None:
    assume(np.linalg.norm(nose) >= 1e-3 and np.linalg.norm(side) >= 1e-3)
    assume(_angle(nose, side) >= 1e-3)
    o = Orientation.from_points(nose, side)
    R = o.as_matrix()
    assert np.abs(R - triad(nose, side)).max() <= TOL
    theta, phi, psi = o.as_angles()
    assert np.abs(R - zyx(theta, phi, psi)).max() <= TOL
    assert o.abdfgh[2] >= 0.0


@settings(max_examples=300, deadline=None)
@given(
    theta=st.floats(-np.pi, np.pi),
    phi=st.floats(-np.pi / 2, np.pi / 2),
    psi=st.floats(-np.pi, np.pi),
)
def test_from_angles_equals_scipy_zyx(theta: float, phi: float, psi: float) -> None:
    R = Orientation.from_angles(theta, phi, psi).as_matrix()
    assert np.abs(R - zyx(np.array(theta), np.array(phi), np.array(psi))).max() <= TOL


@settings(max_examples=300, deadline=None)
@given(
    eps=st.one_of(st.just(0.0), st.floats(1e-300, 1e-9)),
    alpha=st.floats(-np.pi, np.pi),
    up=st.booleans(),
    side=vec3,
    scale=st.floats(1e-3, 1e3),
)
def test_near_pole_matches_triad(
    eps: float, alpha: float, up: bool, side: np.ndarray, scale: float
) -> None:
    nose = scale * np.array([eps * np.cos(alpha), eps * np.sin(alpha), 1.0 if up else -1.0])
    assume(np.hypot(side[0], side[1]) >= 1e-3 * max(1.0, abs(side[2])))
    o = Orientation.from_points(nose, side)
    assert np.abs(o.as_matrix() - triad(nose, side)).max() <= TOL


def test_on_the_pole_psi_is_zero_and_theta_follows_the_side() -> None:
    o = Orientation.from_points([0.0, 0.0, 2.0], [1.0, 1.0, 5.0])
    theta, phi, psi = o.as_angles(degrees=True)
    assert psi == 0.0
    assert phi == 90.0
    # e_y = d_y = (-b, a, 0) points along the side's horizontal part (1, 1)/sqrt(2).
    assert theta == pytest.approx(-45.0, abs=1e-12)
    np.testing.assert_allclose(o.as_matrix()[:, 1], [2**-0.5, 2**-0.5, 0.0], atol=1e-15)


@settings(max_examples=200, deadline=None)
@given(nose=vec3, perp=vec3, log_angle=st.floats(-6.0, -1.0), along=st.floats(-10.0, 10.0))
def test_near_parallel_side_matches_triad_to_conditioning(
    nose: np.ndarray, perp: np.ndarray, log_angle: float, along: float
) -> None:
    """A side point 1e-6..1e-1 rad off the nose: agreement limited only by conditioning."""
    assume(np.linalg.norm(nose) >= 1e-3)
    ex = nose / np.linalg.norm(nose)
    across = perp - perp.dot(ex) * ex
    assume(np.linalg.norm(across) >= 1e-3)
    across /= np.linalg.norm(across)
    angle = 10.0**log_angle
    side = (1.0 if along >= 0 else -1.0) * ex * max(abs(along), 1e-3)
    side = side + np.linalg.norm(side) * np.tan(angle) * across
    o = Orientation.from_points(nose, side)
    # Rounding in S.d_z is about eps |S| / |S_yz|: the frame is only defined that well.
    tolerance = max(TOL, 1e-14 / angle)
    assert np.abs(o.as_matrix() - triad(nose, side)).max() <= tolerance


def test_batch_of_a_million_agrees_with_triad() -> None:
    rng = np.random.default_rng(7)
    nose = rng.standard_normal((10**6, 3))
    side = rng.standard_normal((10**6, 3))
    R = Orientation.from_points(nose, side).as_matrix()
    well_posed = np.linalg.norm(np.cross(nose, side), axis=-1) > 1e-3 * np.linalg.norm(
        nose, axis=-1
    ) * np.linalg.norm(side, axis=-1)
    err = np.abs(R - triad(nose, side)).max(axis=(-2, -1))
    assert err[well_posed].max() <= TOL


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_round_trips_are_exact(seed: int) -> None:
    o = Orientation.random(8, rng=seed)
    R = o.as_matrix()
    paths = {
        "abdfgh": Orientation.from_abdfgh(o.abdfgh),
        "matrix": Orientation.from_matrix(R),
        "quat": Orientation.from_quat(o.as_quat()),
        "quat scalar first": Orientation.from_quat(o.as_quat(scalar_first=True), scalar_first=True),
        "rotvec": Orientation.from_rotvec(o.as_rotvec()),
        "angles": Orientation.from_angles(*np.moveaxis(o.as_angles(), -1, 0)),
        "degrees": Orientation.from_angles(
            *np.moveaxis(o.as_angles(degrees=True), -1, 0), degrees=True
        ),
    }
    for name, other in paths.items():
        assert np.abs(other.as_matrix() - R).max() <= TOL, name
        assert np.abs(other.abdfgh - o.abdfgh).max() <= 1e-9, name


def test_round_trips_at_the_pole_compare_matrices() -> None:
    R = Orientation.from_points([0.0, 0.0, -1.0], [0.3, -0.8, 0.1]).as_matrix()
    o = Orientation.from_matrix(R)
    for other in (
        Orientation.from_quat(o.as_quat()),
        Orientation.from_rotvec(o.as_rotvec()),
        Orientation.from_angles(*o.as_angles()),
    ):
        assert np.abs(other.as_matrix() - R).max() <= TOL


def test_elevation_beyond_ninety_degrees_folds_back_to_d_nonnegative() -> None:
    o = Orientation.from_angles(0.3, 2.0, -0.4)
    assert o.abdfgh[2] >= 0.0
    assert np.abs(o.as_matrix() - zyx(np.array(0.3), np.array(2.0), np.array(-0.4))).max() <= TOL


def test_flight_angles_are_pitch_roll_yaw() -> None:
    o = Orientation.from_angles(10.0, 20.0, 30.0, degrees=True)
    np.testing.assert_allclose(o.as_flight_angles(degrees=True), [20.0, 30.0, -10.0])


def test_as_matrix_follows_the_papers_steps_with_mixed_products() -> None:
    """Steps 2-11 of section 7c built literally with mixed_product give as_matrix()."""
    rng = np.random.default_rng(3)
    nose, side = rng.standard_normal((2, 50, 3))
    o = Orientation.from_points(nose, side)
    a, b, d, f, g, h = np.moveaxis(o.abdfgh, -1, 0)
    gx, gy, gz = np.eye(3)
    ones = np.ones_like(a)
    p = mixed_product(gx * ones[:, None], gx, gy, a + 1j * b)  # step 2
    d_y = mixed_product(p, gx, gy, 1j * ones)  # step 3
    plane_x = p
    d_x = mixed_product(p, plane_x, np.broadcast_to(gz, p.shape), d + 1j * f)  # step 4
    d_z = mixed_product(d_x, plane_x, np.broadcast_to(gz, p.shape), 1j * ones)  # step 5
    e_y = mixed_product(d_y, d_y, d_z, g + 1j * h)  # step 9
    e_z = mixed_product(e_y, d_y, d_z, 1j * ones)  # step 10
    R = np.stack([d_x, e_y, e_z], -1)
    assert np.abs(R - o.as_matrix()).max() <= TOL
    np.testing.assert_allclose(o.as_direction_frame(), np.stack([d_x, d_y, d_z], -1), atol=TOL)
    # Steps 12-13: body points to ground points.
    points = rng.standard_normal((50, 3))
    expected = points[:, :1] * d_x + points[:, 1:2] * e_y + points[:, 2:] * e_z
    assert np.abs(o.apply(points) - expected).max() <= TOL


def test_mixed_product_rotates_in_its_plane() -> None:
    e1 = np.array([0.0, 0.0, 1.0])
    e2 = np.array([1.0, 0.0, 0.0])
    u = 2.0 * e1 + 1.0 * e2
    out = mixed_product(u, e1, e2, np.exp(0.5j))
    uv = (2.0 + 1.0j) * np.exp(0.5j)
    np.testing.assert_allclose(out, uv.real * e1 + uv.imag * e2, atol=1e-15)
    np.testing.assert_allclose(mixed_product(e1, e1, e2, 1j), e2, atol=1e-15)


def test_composition_inverse_and_apply() -> None:
    o1 = Orientation.random(5, rng=1)
    o2 = Orientation.random(5, rng=2)
    assert np.abs((o1 * o2).as_matrix() - o1.as_matrix() @ o2.as_matrix()).max() <= TOL
    assert np.abs((o1 * o1.inv()).as_matrix() - np.eye(3)).max() <= TOL
    pts = np.random.default_rng(0).standard_normal((5, 3))
    assert np.abs(o1.apply(o1.apply(pts), inverse=True) - pts).max() <= TOL
    single = o1[2]
    many = np.random.default_rng(1).standard_normal((7, 3))
    assert np.abs(single.apply(many) - many @ single.as_matrix().T).max() <= TOL


def test_batch_protocol_and_repr() -> None:
    o = Orientation.random(4, rng=0)
    assert len(o) == 4
    assert o.shape == (4,)
    assert [x.single for x in o] == [True] * 4
    assert np.array_equal(o[1:3].abdfgh, o.abdfgh[1:3])
    assert "theta=" in repr(o[0]) and "batch shape (4,)" in repr(o)
    with pytest.raises(TypeError):
        len(o[0])
    restored = pickle.loads(pickle.dumps(o))
    assert np.array_equal(restored.as_matrix(), o.as_matrix())
    with pytest.raises(TypeError, match="from_"):
        Orientation(np.zeros(6))


def test_angle_between_resolves_tiny_angles() -> None:
    """arccos of the trace cannot resolve angles below about 1e-6 degrees; the chordal formula
    that angle_between uses can."""
    for angle in (1e-13, 1e-10, 1e-7):
        R = Rotation.from_rotvec([0.0, 0.0, angle]).as_matrix()
        assert angle_between(R, np.eye(3)) == pytest.approx(angle, rel=1e-3)
        trace_angle = np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
        if angle < 1e-8:
            assert trace_angle == 0.0 or abs(trace_angle - angle) > 0.5 * angle


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (
            lambda: Orientation.from_points(np.zeros((4, 2)), np.ones(3)),
            r"^Expected nose to have shape \(\.\.\., 3\), got \(4, 2\)\.$",
        ),
        (
            lambda: Orientation.from_points(np.ones(3), np.ones((2, 4))),
            r"^Expected side to have shape \(\.\.\., 3\), got \(2, 4\)\.$",
        ),
        (
            lambda: Orientation.from_points(np.ones((3, 3)), np.ones((2, 3))),
            r"^Expected nose and side to broadcast, got shapes \(3, 3\) and \(2, 3\)\.$",
        ),
        (
            lambda: Orientation.from_points([[1, 0, 0], [0, 0, 0], [0, 0, 0]], [0, 1, 0]),
            r"^Expected nose to be a non-zero vector, got a zero-length vector at index 1\.$",
        ),
        (
            lambda: Orientation.from_points([[1, 0, 0], [1, 2, 3]], [[0, 1, 0], [2, 4, 6]]),
            r"^Expected side to have a component across nose, got a side point parallel to "
            r"nose \(or zero\) at index 1\.$",
        ),
        (
            lambda: Orientation.from_points([[1, 0, 0], [0, 1, 0]], [[0, 1, 0], [0, 0, 0]]),
            r"at index 1\.$",
        ),
        (
            lambda: Orientation.from_points(np.array([[1, 0, 0], [1, np.nan, 0]]), [0, 0, 1]),
            r"^Expected nose to be finite, got NaN or inf at index 1\.$",
        ),
        (
            lambda: Orientation.from_points(
                [[1, 0, 0], [1, 1, 0]], np.array([[0, 0, 1], [0, np.inf, 1]])
            ),
            r"^Expected side to be finite, got NaN or inf at index 1\.$",
        ),
        (
            lambda: Orientation.from_points(
                np.ones((2, 2, 3)), [[[0, 0, 1]] * 2, [[0, 0, 1], [1, 1, 1]]]
            ),
            r"at index \(1, 1\)\.$",
        ),
        (
            lambda: Orientation.from_matrix([np.eye(3), np.diag([1.0, 1.0, 1.1])]),
            r"^Expected matrix to be orthonormal within 1e-06, got max \|R\^T R - I\| = 0\.21 "
            r"at index 1\.$",
        ),
        (
            lambda: Orientation.from_matrix([np.eye(3), np.eye(3), np.diag([1.0, 1.0, -1.0])]),
            r"^Expected matrix to have determinant 1 \(a rotation, not a reflection\), got -1 "
            r"at index 2\.$",
        ),
        (
            lambda: Orientation.from_matrix(np.eye(4)),
            r"^Expected matrix to have shape \(\.\.\., 3, 3\), got \(4, 4\)\.$",
        ),
        (
            lambda: Orientation.from_matrix([np.eye(3), np.full((3, 3), np.nan)]),
            r"^Expected matrix to be finite, got NaN or inf at index 1\.$",
        ),
        (
            lambda: Orientation.from_abdfgh([[1, 0, 1, 0, 1, 0], [1, 1, 1, 0, 1, 0]]),
            r"^Expected \(a, b\), \(d, f\) and \(g, h\) to be unit pairs within 1e-06, got norms "
            r"\[1\.414213562, 1\.0, 1\.0\] at index 1\.$",
        ),
        (
            lambda: Orientation.from_abdfgh([1, 0, -1, 0, 1, 0]),
            r"^Expected d = cos\(phi\) >= 0 \(phi in \[-90, 90\] degrees\), got d = -1\.$",
        ),
        (
            lambda: Orientation.from_quat([[0, 0, 0, 1], [0, 0, 0, 0]]),
            r"^Expected quat to be non-zero, got a zero quaternion at index 1\.$",
        ),
        (
            lambda: Orientation.from_rotvec([1.0, 2.0]),
            r"^Expected rotvec to have shape \(\.\.\., 3\), got \(2,\)\.$",
        ),
        (
            lambda: Orientation.from_angles([0.0, np.nan], 0.0, 0.0),
            r"^Expected theta to be finite, got NaN or inf at index 1\.$",
        ),
        (
            lambda: Orientation.from_points("nose", [0, 0, 1]),
            r"^Expected nose to be an array of numbers, got str\.$",
        ),
        (
            lambda: mixed_product([1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], 1j),
            r"^Expected u to have shape \(\.\.\., 3\), got \(2,\)\.$",
        ),
    ],
)
def test_bad_input_raises_value_error_naming_the_index(call: object, message: str) -> None:
    with pytest.raises(InvalidInputError, match=message) as info:
        call()  # type: ignore[operator]
    assert isinstance(info.value, ValueError)


def test_single_pose_path_gives_the_batch_kernels_numbers() -> None:
    """One nose/side pair takes a float fast path; it must give the array kernel's bits."""
    rng = np.random.default_rng(12)
    nose = rng.standard_normal((2000, 3)) * 10.0 ** rng.uniform(-3, 3, (2000, 1))
    side = rng.standard_normal((2000, 3))
    batch = Orientation.from_points(nose, side).abdfgh
    single = np.array(
        [Orientation.from_points(n, s).abdfgh for n, s in zip(nose, side, strict=True)]
    )
    assert np.array_equal(single, batch)
    # Where the fast path must hand over: the pole, a parallel side, bad input.
    pole = Orientation.from_points([0.0, 0.0, 2.0], [1.0, 1.0, 0.0])
    assert pole.abdfgh[4] == 1.0 and pole.abdfgh[5] == 0.0
    with pytest.raises(InvalidInputError, match="parallel"):
        Orientation.from_points([1.0, 2.0, 3.0], [2.0, 4.0, 6.0])
    with pytest.raises(InvalidInputError, match="finite"):
        Orientation.from_points([1.0, np.nan, 3.0], [0.0, 1.0, 0.0])


def test_single_orientation_readers_give_the_batch_path_numbers() -> None:
    """One orientation takes shortcuts (Python floats for the matrix, no axis moves); they
    must give the array path's numbers exactly, not merely close ones."""
    R = Rotation.random(500, random_state=7).as_matrix()
    batch = Orientation.from_points(R[:, :, 0], R[:, :, 1])
    for k in range(len(R)):
        one = Orientation.from_points(R[k, :, 0], R[k, :, 1])
        np.testing.assert_array_equal(one.as_matrix(), batch.as_matrix()[k])
        np.testing.assert_array_equal(one.as_angles(degrees=True), batch.as_angles(degrees=True)[k])
        np.testing.assert_array_equal(one.abdfgh, batch.abdfgh[k])


@pytest.mark.parametrize(
    ("R", "t", "message"),
    [
        (np.diag([1.0, 1.0, -1.0]), np.zeros(3), "determinant 1"),
        (2.0 * np.eye(3), np.zeros(3), "orthonormal"),
        (np.eye(3) + 1e-4, np.zeros(3), "orthonormal"),
        (np.eye(4), np.zeros(3), r"R to have shape"),
        (np.eye(3), np.zeros(2), r"t to have shape"),
        (np.eye(3), [0.0, np.nan, 0.0], "finite"),
        (np.stack([np.eye(3)] * 2), np.zeros(3), "one rotation"),
    ],
)
def test_a_transform_refuses_what_is_not_a_rigid_motion(R: Any, t: Any, message: str) -> None:
    """Transform(R, t) used to keep any 3x3 matrix (a reflection, a scale) as its rotation."""
    with pytest.raises(posekit.InvalidInputError, match=message):
        posekit.Transform(R, t)


def test_a_transform_keeps_a_rotation_within_the_tolerance_as_given() -> None:
    R = Rotation.from_rotvec([0.3, -0.2, 0.9]).as_matrix()
    nearly = R + 2e-7 * np.eye(3)  # a file's rounding: inside MATRIX_TOLERANCE
    np.testing.assert_array_equal(posekit.Transform(nearly, [1, 2, 3]).R, nearly)
    composed = posekit.Transform(R, [1, 2, 3]).inv() * posekit.Transform(R, [1, 2, 3])
    assert np.abs(composed.R - np.eye(3)).max() < 1e-15 and np.abs(composed.t).max() < 1e-15
