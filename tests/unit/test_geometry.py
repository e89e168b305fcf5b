"""Tracking error (3), B(z) and its pseudo-inverse, the critic basis (14), sroot and wrap_angle.

Expected values come from closed forms, numpy.linalg.pinv, finite differences
or invariants, never from running the code under test.
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from adp_service.core import (
    B_matrix,
    B_pinv,
    basis,
    basis_jacobian,
    sroot,
    tracking_error,
    wrap_angle,
)

PI = math.pi
SEEDS = [0, 1, 2]


def _random_z(rng, n):
    z = rng.uniform(-3.0, 3.0, size=(n, 3))
    z[:, 2] = rng.uniform(-PI, PI, size=n)
    return z


# --------------------------------------------------------------------------- B, B^+


@pytest.mark.parametrize("seed", SEEDS)
def test_pinv_is_left_inverse_and_matches_numpy(seed):
    rng = np.random.default_rng(seed)
    for z in _random_z(rng, 200):
        B, Bp = B_matrix(z), B_pinv(z)
        assert B.shape == (3, 2) and Bp.shape == (2, 3)
        np.testing.assert_allclose(Bp @ B, np.eye(2), atol=1e-12, err_msg=f"seed={seed} z={z}")
        np.testing.assert_allclose(Bp, np.linalg.pinv(B), atol=1e-12, err_msg=f"seed={seed} z={z}")


@pytest.mark.parametrize("seed", SEEDS)
def test_pinv_satisfies_the_four_penrose_conditions(seed):
    rng = np.random.default_rng(seed)
    for z in _random_z(rng, 50):
        B, Bp = B_matrix(z), B_pinv(z)
        np.testing.assert_allclose(B @ Bp @ B, B, atol=1e-12)
        np.testing.assert_allclose(Bp @ B @ Bp, Bp, atol=1e-12)
        np.testing.assert_allclose((B @ Bp).T, B @ Bp, atol=1e-12)
        np.testing.assert_allclose((Bp @ B).T, Bp @ B, atol=1e-12)


@pytest.mark.parametrize("seed", SEEDS)
def test_B_Bpinv_is_a_rank_two_projection_not_the_identity(seed):
    """B B^+ = I - n n^T / |n|^2 with n = (0, 1, -z_x), the null space of B^T.

    Why it matters: the paper's Theorem 1 treats B B^+ as I_3, so that
    -B B^+ h cancels the whole robust term h.  A 3 x 2 B has rank 2, and the
    component of h along n (for z_x = 0 that is the pure lateral direction
    e_y, the unicycle's non-holonomic direction) is annihilated by B^+ and
    never reaches the input.  See test_laws.py::test_pure_lateral_offset_*.
    """
    rng = np.random.default_rng(seed)
    for z in _random_z(rng, 50):
        P = B_matrix(z) @ B_pinv(z)
        n = np.array([0.0, 1.0, -z[0]])
        np.testing.assert_allclose(P, np.eye(3) - np.outer(n, n) / (n @ n), atol=1e-12)
        np.testing.assert_allclose(P @ P, P, atol=1e-12)
        assert np.linalg.matrix_rank(P) == 2
        assert np.linalg.norm(P - np.eye(3)) > 0.5  # one whole unit direction missing
        np.testing.assert_allclose(P @ n, 0.0, atol=1e-12)


def test_pinv_kills_the_lateral_direction_when_zx_is_zero():
    for zy in (-1.0, 0.1, 2.0):
        z = (0.0, zy, 0.3)
        np.testing.assert_array_equal(B_pinv(z) @ np.array([0.0, 1.0, 0.0]), [0.0, 0.0])


# --------------------------------------------------------------------------- basis


def test_basis_by_hand():
    z = (2.0, -3.0, 0.5)
    np.testing.assert_array_equal(basis(z), [4.0, 9.0, 0.25, -6.0, -1.5, 1.0])


@pytest.mark.parametrize("seed", SEEDS)
def test_basis_jacobian_matches_central_differences(seed):
    rng = np.random.default_rng(seed)
    h = 1e-5
    for z in _random_z(rng, 30):
        J = basis_jacobian(z)
        assert J.shape == (6, 3)
        fd = np.empty((6, 3))
        for j in range(3):
            dz = np.zeros(3)
            dz[j] = h
            fd[:, j] = (basis(z + dz) - basis(z - dz)) / (2 * h)
        # phi is quadratic, so the central difference is exact up to rounding.
        np.testing.assert_allclose(J, fd, atol=1e-8, err_msg=f"seed={seed} z={z}")


# --------------------------------------------------------------------------- tracking error


def test_tracking_error_by_hand():
    # Robot at the origin facing +y; reference 1 m ahead (+y) and 2 m to its right (+x).
    z = tracking_error(0.0, 0.0, PI / 2, 2.0, 1.0, PI / 2 + 0.25)
    assert z.x == pytest.approx(1.0, abs=1e-15)
    assert z.y == pytest.approx(-2.0, abs=1e-15)
    assert z.theta == pytest.approx(0.25, abs=1e-15)


def test_tracking_error_wraps_heading():
    z = tracking_error(0.0, 0.0, -3.0, 0.0, 0.0, 3.0)  # th_r - th = 6 rad
    assert z.theta == pytest.approx(6.0 - 2 * PI, abs=1e-12)


def test_tracking_error_arrays_equal_scalars():
    rng = np.random.default_rng(7)
    a = rng.uniform(-5, 5, size=(6, 40))
    za = tracking_error(*a)
    for k in range(a.shape[1]):
        zs = tracking_error(*(float(c) for c in a[:, k]))
        np.testing.assert_allclose([za[0][k], za[1][k], za[2][k]], zs, atol=1e-12)


_coord = st.floats(-100.0, 100.0, allow_nan=False, allow_infinity=False)
_angle = st.floats(-20.0, 20.0, allow_nan=False, allow_infinity=False)
_pose = st.tuples(_coord, _coord, _angle)


@settings(max_examples=300, deadline=None)
@given(robot=_pose, ref=_pose, phi=_angle, shift=st.tuples(_coord, _coord))
def test_tracking_error_invariant_to_common_rigid_motion(robot, ref, phi, shift):
    (x, y, th), (xr, yr, thr), (tx, ty) = robot, ref, shift
    c, s = math.cos(phi), math.sin(phi)

    def move(px, py, pth):
        return c * px - s * py + tx, s * px + c * py + ty, pth + phi

    z0 = tracking_error(x, y, th, xr, yr, thr)
    z1 = tracking_error(*move(x, y, th), *move(xr, yr, thr))
    scale = 1.0 + abs(x) + abs(y) + abs(xr) + abs(yr) + abs(tx) + abs(ty)
    assert z1.x == pytest.approx(z0.x, abs=1e-12 * scale)
    assert z1.y == pytest.approx(z0.y, abs=1e-12 * scale)
    # Headings compared on the circle (pi and -pi are the same angle).
    assert abs(math.remainder(z1.theta - z0.theta, 2 * PI)) < 1e-11
    # And |z_xy| is the Euclidean distance, an independent invariant.
    assert math.hypot(z0.x, z0.y) == pytest.approx(math.hypot(xr - x, yr - y), abs=1e-12 * scale)


# --------------------------------------------------------------------------- sroot


def test_sroot_zero_and_sign():
    assert sroot(0.0, 17, 19) == 0.0
    assert sroot(-0.0, 17, 19) == 0.0
    assert sroot(-8, 1, 3) == -2
    assert sroot(8.0, 1, 3) == 2.0
    assert sroot(-1.0, 17, 19) == -1.0
    for x in (0.3, 2.0, 1e5):
        assert sroot(-x, 17, 19) == -sroot(x, 17, 19)


def test_sroot_against_closed_forms():
    for x in (-27.0, -0.125, -1e-9, 1e-9, 0.5, 64.0):
        assert sroot(x, 1, 3) == pytest.approx(float(np.cbrt(x)), rel=1e-14)
        assert sroot(x, 3, 5) == pytest.approx(
            math.copysign(math.exp(0.6 * math.log(abs(x))), x), rel=1e-14
        )
    # p/q = 17/19 round trip: (x^(17/19))^(19/17) = x.
    for x in (-3.0, -1e-4, 2e-3, 7.0):
        y = sroot(x, 17, 19)
        assert math.copysign(abs(y) ** (19 / 17), y) == pytest.approx(x, rel=1e-13)


def test_sroot_tiny_values_stay_finite_and_signed():
    for x in (1e-300, 5e-324):
        y = sroot(x, 17, 19)
        assert 0.0 < y < 1e-200  # x^(17/19) of a tiny x: tiny, but not flushed to zero
        assert sroot(-x, 17, 19) == -y
    # |x|^(17/19) > |x| for |x| < 1: the fractional term dominates near zero.
    assert sroot(1e-8, 17, 19) > 1e-8


def test_sroot_arrays_equal_scalars():
    x = np.array([-8.0, -1e-12, -0.0, 0.0, 1e-12, 0.7, 8.0])
    ya = sroot(x, 1, 3)
    assert isinstance(ya, np.ndarray)
    np.testing.assert_allclose(ya, [sroot(float(v), 1, 3) for v in x], rtol=1e-15, atol=0)
    np.testing.assert_allclose(ya, np.cbrt(x), rtol=1e-14, atol=0)


# --------------------------------------------------------------------------- wrap_angle


@pytest.mark.parametrize(
    "a, expected",
    [
        (0.0, 0.0),
        (-1.0, -1.0),
        (1.0, 1.0),
        (-3.0, -3.0),
        (PI, PI),
        (-PI, PI),  # the half-open interval (-pi, pi]: -pi maps to pi
        (2 * PI, 0.0),
        (-2 * PI, 0.0),
        (PI / 2 + 2 * PI, PI / 2),
        (-PI / 2 - 4 * PI, -PI / 2),
    ],
)
def test_wrap_angle_values(a, expected):
    assert wrap_angle(a) == pytest.approx(expected, abs=1e-12)
    assert float(wrap_angle(np.array([a]))[0]) == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("a", [3 * PI, -3 * PI, 101 * PI, -101 * PI])
def test_wrap_angle_odd_multiples_of_pi(a):
    # float(3*pi) is not exactly 3 pi, so the answer is pi or just above -pi;
    # either way it is within rounding of pi on the circle and in (-pi, pi].
    r = wrap_angle(a)
    assert -PI < r <= PI
    assert abs(r) == pytest.approx(PI, abs=1e-12)


def test_wrap_angle_large_multiples():
    for k in (10, 1000, 10**6, -(10**6)):
        a = 0.3 + 2 * PI * k
        # representing a costs |a| * 2^-53; allow a few of those.
        assert wrap_angle(a) == pytest.approx(0.3, abs=8 * abs(a) * 2.0**-53 + 1e-15)


def test_wrap_angle_tiny_values_are_kept():
    """A value already in (-pi, pi] should come back unchanged.

    FAILS on the current core: ``pi - (pi - a) % 2pi`` rounds every
    |a| < ulp(pi)/2 (about 2.2e-16) to 0.0 and perturbs small angles by up
    to ulp(pi) = 4.4e-16 (geometry.py, wrap_angle).
    """
    for a in (1e-20, -1e-20, 1e-300, -1e-300, 5e-324):
        assert wrap_angle(a) == a, a
        assert float(wrap_angle(np.array([a]))[0]) == a, a


def test_wrap_angle_result_never_leaves_half_open_interval():
    """The docstring promises (-pi, pi]; the float just above pi must not map to -pi.

    FAILS on the current core: for a = nextafter(pi, inf), (pi - a) % 2pi is
    2pi - 4.4e-16, which rounds to 2pi, so the result is pi - 2pi = -pi.
    """
    just_above = math.nextafter(PI, math.inf)
    for a in (just_above, just_above + 2 * PI, -PI + 0.0):
        r = wrap_angle(a)
        assert -PI < r <= PI, (a, r)
    r = wrap_angle(np.array([just_above]))
    assert np.all((r > -PI) & (r <= PI)), r


@settings(max_examples=300, deadline=None)
@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_wrap_angle_is_a_multiple_of_two_pi_away(a):
    r = wrap_angle(a)
    assert -PI - 1e-15 <= r <= PI
    k = (a - r) / (2 * PI)
    assert abs(k - round(k)) < 1e-9
    assert math.cos(r) == pytest.approx(math.cos(a), abs=1e-11)
    assert math.sin(r) == pytest.approx(math.sin(a), abs=1e-11)


def test_wrap_angle_arrays_equal_scalars_and_nonfinite_stays_nonfinite():
    a = np.array([-10.0, -PI, -1.0, 0.0, 2.0, PI, 7.5, 1e3])
    np.testing.assert_allclose(wrap_angle(a), [wrap_angle(float(v)) for v in a], atol=1e-15)
    assert math.isnan(wrap_angle(math.nan))
    assert not math.isfinite(wrap_angle(math.inf))
    assert not math.isfinite(wrap_angle(-math.inf))
    with np.errstate(invalid="ignore"):
        assert not np.isfinite(wrap_angle(np.array([np.inf, np.nan]))).any()
