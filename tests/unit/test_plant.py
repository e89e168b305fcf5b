"""Exact zero-order-hold unicycle step, differential-drive mapping, saturation."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from adp_service.core import DiffDrive, Limits, saturate, unicycle_step

PI = math.pi


def _arc_closed_form(x, y, th, v, w, dt):
    """(1) integrated by hand with v, w constant; the straight line when w = 0."""
    if w == 0.0:
        return x + v * dt * math.cos(th), y + v * dt * math.sin(th), th
    return (
        x + v / w * (math.sin(th + w * dt) - math.sin(th)),
        y - v / w * (math.cos(th + w * dt) - math.cos(th)),
        th + w * dt,
    )


def test_straight_line():
    x, y, th = unicycle_step(1.0, 2.0, PI / 6, 0.5, 0.0, 4.0)
    assert x == pytest.approx(1.0 + 2.0 * math.cos(PI / 6), abs=1e-14)
    assert y == pytest.approx(2.0 + 2.0 * math.sin(PI / 6), abs=1e-14)
    assert th == PI / 6


def test_full_circle_returns_to_start():
    # v = 0.3 m/s, w = 0.4 rad/s: one lap is 2 pi / 0.4 s, in one step and in many.
    T = 2 * PI / 0.4
    x, y, th = unicycle_step(1.5, 0.0, PI / 2, 0.3, 0.4, T)
    assert (x, y) == pytest.approx((1.5, 0.0), abs=1e-12)
    assert th == pytest.approx(PI / 2 + 2 * PI, abs=1e-12)
    s = (1.5, 0.0, PI / 2)
    for _ in range(1000):
        s = unicycle_step(*s, 0.3, 0.4, T / 1000)
    assert s[:2] == pytest.approx((1.5, 0.0), abs=1e-11)
    # Half a lap: the diametrically opposite point, 2 v/w away.
    x, y, _ = unicycle_step(1.5, 0.0, PI / 2, 0.3, 0.4, T / 2)
    assert (x, y) == pytest.approx((1.5 - 2 * 0.75, 0.0), abs=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_two_half_steps_equal_one_full_step(seed):
    rng = np.random.default_rng(seed)
    for _ in range(100):
        s0 = tuple(rng.uniform(-3, 3, 3))
        v, w, dt = rng.uniform(-1, 1), rng.uniform(-4, 4), rng.uniform(0.0, 2.0)
        one = unicycle_step(*s0, v, w, dt)
        two = unicycle_step(*unicycle_step(*s0, v, w, dt / 2), v, w, dt / 2)
        np.testing.assert_allclose(one, two, atol=1e-12, err_msg=f"seed={seed}")
        np.testing.assert_allclose(
            one, _arc_closed_form(*s0, v, w, dt), atol=1e-12, err_msg=f"seed={seed}"
        )


@pytest.mark.parametrize(
    "v, w, dt", [(0.3, 0.0, 2.0), (0.3, 0.4, 3.0), (-0.5, 2.5, 1.0), (0.7, -3.1, 0.7)]
)
def test_matches_solve_ivp_with_constant_inputs(v, w, dt):
    s0 = (0.2, -0.4, 1.1)

    def rhs(_t, s):
        return [v * math.cos(s[2]), v * math.sin(s[2]), w]

    sol = solve_ivp(rhs, (0.0, dt), s0, method="DOP853", rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(unicycle_step(*s0, v, w, dt), sol.y[:, -1], atol=1e-10)


def _arc_series(x, y, th, v, w, dt, terms=12):
    """x(t) = x0 + v sum_n w^n t^(n+1)/(n+1)! cos(th + n pi/2) (and sin): no cancellation for small
    w."""
    cx = [
        w**n * dt ** (n + 1) / math.factorial(n + 1) * math.cos(th + n * PI / 2)
        for n in range(terms)
    ]
    sy = [
        w**n * dt ** (n + 1) / math.factorial(n + 1) * math.sin(th + n * PI / 2)
        for n in range(terms)
    ]
    return x + v * math.fsum(cx), y + v * math.fsum(sy), th + w * dt


def test_small_turn_rate_branch_is_continuous():
    # _sinc switches to its series at |w dt / 2| = 1e-4; both sides must match the arc.
    for half in (1e-12, 1e-9, 0.5e-4, 0.99e-4, 1.01e-4, 2e-4, 1e-2):
        dt = 0.5
        w = 2 * half / dt
        for wi in (w, -w):
            got = unicycle_step(0.0, 0.0, 0.7, 1.0, wi, dt)
            np.testing.assert_allclose(
                got, _arc_series(0.0, 0.0, 0.7, 1.0, wi, dt), atol=2e-16, rtol=0
            )


def test_arrays_equal_scalars_including_zero_turn_rate():
    rng = np.random.default_rng(3)
    x, y, th = rng.uniform(-2, 2, (3, 20))
    v = rng.uniform(-1, 1, 20)
    w = rng.uniform(-3, 3, 20)
    w[:4] = 0.0
    w[4] = 1e-6
    out = unicycle_step(x, y, th, v, w, 0.1)
    for k in range(20):
        np.testing.assert_allclose(
            [o[k] for o in out],
            unicycle_step(float(x[k]), float(y[k]), float(th[k]), float(v[k]), float(w[k]), 0.1),
            atol=1e-14,
        )


# --------------------------------------------------------------------------- DiffDrive


def test_diffdrive_by_hand_and_round_trip():
    d = DiffDrive(track_width=0.23, wheel_radius=0.035)
    assert d.to_wheels(0.35, 0.0) == pytest.approx((10.0, 10.0), rel=1e-15)
    wl, wr = d.to_wheels(0.0, 2.0)  # spin in place: wheels opposite, |w b/2 / r|
    assert (wl, wr) == pytest.approx((-2.0 * 0.115 / 0.035, 2.0 * 0.115 / 0.035), rel=1e-15)
    rng = np.random.default_rng(0)
    for v, w in rng.uniform(-2, 2, (50, 2)):
        assert d.from_wheels(*d.to_wheels(v, w)) == pytest.approx((v, w), rel=1e-13, abs=1e-15)
        wl, wr = rng.uniform(-20, 20, 2)
        assert d.to_wheels(*d.from_wheels(wl, wr)) == pytest.approx((wl, wr), rel=1e-13, abs=1e-13)


# --------------------------------------------------------------------------- saturate

NO_WHEEL = Limits(v_max=0.7, w_max=PI, wheel_max=None)
DRIVE = DiffDrive()


def test_saturate_passes_a_feasible_command_untouched():
    s = saturate(0.2, 0.5, Limits(), DRIVE)
    assert (s.v, s.w, s.clipped) == (0.2, 0.5, False)
    assert (s.w_left, s.w_right) == pytest.approx(DRIVE.to_wheels(0.2, 0.5))


@pytest.mark.parametrize(
    "v, w, want",
    [
        (2.0, 0.0, (0.7, 0.0)),
        (-2.0, 0.0, (-0.7, 0.0)),
        (0.1, 10.0, (0.1, PI)),
        (0.1, -10.0, (0.1, -PI)),
    ],
)
def test_saturate_value_clip(v, w, want):
    s = saturate(v, w, NO_WHEEL, DRIVE)
    assert (s.v, s.w) == want
    assert s.clipped


def test_saturate_wheel_clip_keeps_curvature():
    v, w = 0.6, 3.0  # wheels (0.6 -+ 0.345)/0.035 = 7.29, 27.0 rad/s: the right wheel is over 20
    s = saturate(v, w, Limits(), DRIVE)
    assert s.clipped
    assert max(abs(s.w_left), abs(s.w_right)) == pytest.approx(20.0, rel=1e-12)
    assert s.w / s.v == pytest.approx(w / v, rel=1e-12)
    assert s.v == pytest.approx(0.6 * 20.0 / 27.0, rel=1e-12)
    assert (s.w_left, s.w_right) == pytest.approx(DRIVE.to_wheels(s.v, s.w), rel=1e-12)


def test_saturate_acceleration_limits():
    lim = Limits(a_max=1.0, alpha_max=4.0, wheel_max=None)
    s = saturate(0.5, 2.0, lim, DRIVE, prev=(0.1, -1.0), dt=0.02)
    assert s.v == pytest.approx(0.1 + 1.0 * 0.02, rel=1e-15)
    assert s.w == pytest.approx(-1.0 + 4.0 * 0.02, rel=1e-15)
    assert s.clipped
    # Decelerating is limited too, and a small change passes.
    s = saturate(-0.5, -1.0, lim, DRIVE, prev=(0.3, -1.0), dt=0.1)
    assert s.v == pytest.approx(0.2, rel=1e-14) and s.w == -1.0
    s = saturate(0.305, -1.01, lim, DRIVE, prev=(0.3, -1.0), dt=0.1)
    assert (s.v, s.w, s.clipped) == (0.305, -1.01, False)
    # Without prev/dt no acceleration limit applies.
    s = saturate(0.5, 2.0, lim, DRIVE)
    assert (s.v, s.w) == (0.5, 2.0)


@pytest.mark.parametrize(
    "v, w", [(math.nan, 0.1), (0.1, math.nan), (math.inf, 0.0), (0.0, -math.inf)]
)
def test_saturate_nonfinite_becomes_stop(v, w):
    s = saturate(v, w, Limits(), DRIVE, prev=(0.3, 0.2), dt=0.01)
    assert tuple(s) == (0.0, 0.0, 0.0, 0.0, True)


def test_saturate_keep_arc_scales_both_down_together():
    # Kobuki driver's limiter: one factor for v and w, so the arc w / v is kept.
    s = saturate(1.4, 1.0, NO_WHEEL, DRIVE, keep_arc=True)
    assert s.clipped and s.v == pytest.approx(0.7) and s.w == pytest.approx(0.5)
    s = saturate(0.1, -2 * PI, NO_WHEEL, DRIVE, keep_arc=True)
    assert s.clipped and s.w == pytest.approx(-PI) and s.v == pytest.approx(0.05)
    s = saturate(2.8, 4 * PI, NO_WHEEL, DRIVE, keep_arc=True)  # w is the tighter limit: 1/4
    assert (s.v, s.w) == pytest.approx((0.7, PI)) and s.clipped
    s = saturate(0.3, 1.0, NO_WHEEL, DRIVE, keep_arc=True)
    assert (s.v, s.w, s.clipped) == (0.3, 1.0, False)
    s = saturate(math.nan, 0.0, NO_WHEEL, DRIVE, keep_arc=True)
    assert tuple(s) == (0.0, 0.0, 0.0, 0.0, True)


@pytest.mark.parametrize("keep_arc", [False, True])
@pytest.mark.parametrize(
    "lim", [Limits(), NO_WHEEL, Limits(a_max=1.0, alpha_max=4.0), Limits(a_max=0.5, wheel_max=None)]
)
def test_saturate_on_arrays_is_the_scalar_element_wise(lim, keep_arc):
    from adp_service.core.ops import NUMPY

    rng = np.random.default_rng(3)
    v = rng.uniform(-2, 2, 400) * rng.choice([0.1, 1.0, 10.0], 400)
    w = rng.uniform(-8, 8, 400) * rng.choice([0.1, 1.0, 10.0], 400)
    v[:4] = (math.nan, math.inf, 0.2, -math.inf)
    w[:4] = (0.1, 0.0, math.nan, 0.3)
    prev = (rng.uniform(-0.7, 0.7, 400), rng.uniform(-3, 3, 400))
    prev[0][200:], prev[1][200:] = v[200:], w[200:]  # no change asked: no acceleration limit bites
    a = saturate(v, w, lim, DRIVE, prev, 0.01, keep_arc=keep_arc, ops=NUMPY)
    for k in range(400):
        pk = (float(prev[0][k]), float(prev[1][k]))
        s = saturate(float(v[k]), float(w[k]), lim, DRIVE, pk, 0.01, keep_arc=keep_arc)
        assert tuple(s) == (a.v[k], a.w[k], a.w_left[k], a.w_right[k], a.clipped[k]), k
    assert a.clipped[:4].all() and not a.v[:4].any()
    assert 0 < a.clipped.sum() < 400  # the sample has commands inside and outside the limits
