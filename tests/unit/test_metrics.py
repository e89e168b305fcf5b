"""Performance indexes on cases with closed-form answers."""

import math

import numpy as np
import pytest

from adp_service.core import (
    PAPER_PERIODS,
    Backstepping,
    BCGains,
    CostAccumulator,
    FeedForward,
    PiecewiseReference,
    Segment,
    paper_exp_reference,
    paper_sim_reference,
    period_integral,
    settle_time,
    simulate_continuous,
    simulate_sampled,
)

PI = math.pi


# --------------------------------------------------------------------------- period_integral


def test_period_integral_of_a_known_cumulative_function():
    t = np.linspace(0.0, 10.0, 101)
    C = t**2  # the cumulative integral of 2t
    assert period_integral(t, C, (2.0, 5.0)) == pytest.approx(25.0 - 4.0, abs=1e-12)
    assert period_integral(t, C, (0.0, 10.0)) == pytest.approx(100.0, abs=1e-12)
    # Clipped to the span of t.
    assert period_integral(t, C, (-5.0, 3.0)) == pytest.approx(9.0, abs=1e-12)
    assert period_integral(t, C, (8.0, 20.0)) == pytest.approx(100.0 - 64.0, abs=1e-12)
    # Empty and reversed periods are zero.
    assert period_integral(t, C, (12.0, 20.0)) == 0.0
    assert period_integral(t, C, (5.0, 2.0)) == 0.0
    # Between samples: linear interpolation of C, exact for a linear C ...
    assert period_integral(t, 3.0 * t, (2.05, 7.33)) == pytest.approx(3.0 * 5.28, abs=1e-12)
    # ... and within the chord error h^2/4 * max|C''| / 2 per end for t^2 (h = 0.1, C'' = 2).
    assert period_integral(t, C, (2.05, 5.0)) == pytest.approx(
        25.0 - 2.05**2, abs=0.1**2 / 4 * 1.001
    )


def test_period_integral_on_paper_periods_of_a_uniform_grid():
    t = np.linspace(0.0, 60.0, 6001)
    C = 0.5 * t  # a constant rate of 0.5 per second
    for name, (a, b) in PAPER_PERIODS.items():
        assert period_integral(t, C, (a, b)) == pytest.approx(0.5 * (b - a), rel=1e-12), name


# --------------------------------------------------------------------------- settle_time


def test_settle_time_hand_made_signals():
    t = 3.0 + 0.5 * np.arange(8)  # t0 = 3.0, not 0
    assert settle_time(t, [1, 1, 0.5, 0.01, 0.2, 0.01, 0.01, 0.01], 0.05) == t[5]
    assert settle_time(t, [1, 1, 0.5, 0.01, 0.2, 0.01, 0.01, 0.3], 0.05) is None  # never settles
    assert settle_time(t, [0.01] * 8, 0.05) == 3.0  # below from the start: t0
    assert settle_time(t, [1.0] * 7 + [0.0], 0.05) == t[7]  # settles on the last sample
    assert (
        settle_time(t, [0.01, 0.05, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01], 0.05) == t[2]
    )  # equal is not below
    assert (
        settle_time(t, [0.01, math.nan, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01], 0.05) == t[2]
    )  # NaN is not below
    # Default threshold 0.05.
    assert settle_time(t, [0.06, 0.04, 0.04, 0.04, 0.04, 0.04, 0.04, 0.04]) == t[1]


# --------------------------------------------------------------------------- CostAccumulator


def test_cost_accumulator_constant_inputs():
    R, Q = (2.0, 3.0), (10.0, 20.0, 30.0)
    v, w, z = 0.3, -0.4, (0.1, -0.2, 0.05)
    acc = CostAccumulator(R, Q)
    acc.add(0.0, v, w, z)  # the first sample: nothing elapsed yet
    n, dt = 500, 0.02
    for _ in range(n):
        acc.add(dt, v, w, z)
    T = n * dt
    rate_c = 2.0 * 0.09 + 3.0 * 0.16
    rate_e = 10.0 * 0.01 + 20.0 * 0.04 + 30.0 * 0.0025
    assert acc.Jc == pytest.approx(rate_c * T, rel=1e-12)
    assert acc.Je == pytest.approx(rate_e * T, rel=1e-12)


def test_cost_accumulator_uneven_steps_linear_error_rate():
    """Each call accounts for the interval that just ended: the command held over it and
    the trapezoid of z^T Q z between its two ends.  With z_x = sqrt(t), Q = (1, ., .)
    the error rate is t and the trapezoid is exact: J_e = T^2 / 2.
    """
    times = [0.0, 0.1, 0.15, 0.4, 0.41, 1.0, 1.7, 2.0]
    acc = CostAccumulator((1.0, 1.0), (1.0, 5.0, 5.0))
    acc.add(0.0, 0.0, 0.0, (0.0, 0.0, 0.0))
    want_c = 0.0
    for i in range(1, len(times)):
        dt = times[i] - times[i - 1]
        v = 0.1 * i
        acc.add(dt, v, 0.0, (math.sqrt(times[i]), 0.0, 0.0))
        want_c += v * v * dt
    assert acc.Je == pytest.approx(2.0**2 / 2, rel=1e-12)
    assert acc.Jc == pytest.approx(want_c, rel=1e-12)


@pytest.mark.parametrize("dt", [-0.01, math.nan, math.inf])
def test_cost_accumulator_rejects_bad_dt(dt):
    acc = CostAccumulator((2.0, 2.0), (10.0, 10.0, 10.0))
    with pytest.raises(ValueError):
        acc.add(dt, 0.1, 0.1, (0.0, 0.0, 0.0))
    assert (acc.Jc, acc.Je) == (0.0, 0.0)


# --------------------------------------------------------------------------- indexes of whole runs


def test_sampled_bc_with_zero_error_costs_the_reference_input_only():
    """BC from the reference's own start on the 0.75 m circle: z stays 0, so u = (v_r, w_r)
    and J_c = (R0 v_r^2 + R1 w_r^2) T per period, J_e = 0.  Custom R, Q check they are used.
    """
    R, Q = (1.0, 3.0), (2.0, 4.0, 6.0)
    res = simulate_sampled(
        Backstepping(BCGains()), paper_exp_reference(), (1.5, 0.0, PI / 2), 60.0, 100.0, R=R, Q=Q
    )
    assert not res.diverged
    assert np.max(res.err_norm) < 1e-9
    idx = res.indexes()
    for name, (a, b) in PAPER_PERIODS.items():
        Jc, Je = idx[name]
        assert Jc == pytest.approx((1.0 * 0.09 + 3.0 * 0.16) * (b - a), rel=1e-9), name
        assert abs(Je) < 1e-15, name
    assert res.Jc[-1] == pytest.approx((1.0 * 0.09 + 3.0 * 0.16) * 60.0, rel=1e-9)


@pytest.mark.parametrize("dx, dy", [(0.2, 0.0), (0.0, -0.3), (-0.1, 0.25)])
def test_sampled_constant_error_on_a_straight_line(dx, dy):
    """Feed-forward only on a straight reference with the robot displaced by (dx, dy) in
    the reference frame, same heading: (4) gives z' = 0, so z = (dx, dy, 0) for ever and
    J_e = (Q0 dx^2 + Q1 dy^2) T, J_c = R0 v_r^2 T."""
    line = PiecewiseReference((0.0, 0.0, 0.3), [Segment(20.0, 0.3, 0.0)])
    c, s = math.cos(0.3), math.sin(0.3)
    x0 = (-(c * dx - s * dy), -(s * dx + c * dy), 0.3)
    res = simulate_sampled(FeedForward(), line, x0, 20.0, 50.0, R=(2.0, 5.0), Q=(10.0, 7.0, 1.0))
    np.testing.assert_allclose(res.z, np.tile([dx, dy, 0.0], (res.t.size, 1)), atol=1e-12)
    assert res.Je[-1] == pytest.approx((10.0 * dx * dx + 7.0 * dy * dy) * 20.0, rel=1e-9)
    assert res.Jc[-1] == pytest.approx(2.0 * 0.09 * 20.0, rel=1e-9)
    for name, (a, b) in {"0-10": (0.0, 10.0), "10-20": (10.0, 20.0)}.items():
        Jc, Je = res.indexes({name: (a, b)})[name]
        assert Je == pytest.approx((10.0 * dx * dx + 7.0 * dy * dy) * (b - a), rel=1e-9)


def test_continuous_bc_with_zero_error_on_both_paper_references():
    """Continuous BC from each reference's own start.  Paper-sim turns at 0.2 rad/s for
    15 s of each period (15 < t <= 30 and 30 < t <= 5pi+15 plus 5pi+30 < t <= 60):
    J_c = 2 (0.09 * 30 + 0.04 * 15) = 6.6 per period.  Paper-exp: 2 (0.09 + 0.16) 30 = 15."""
    bc = Backstepping(BCGains())
    for ref, x0, want in [
        (paper_sim_reference(), (-2.0, -1.5, 0.0), 6.6),
        (paper_exp_reference(), (1.5, 0.0, PI / 2), 15.0),
    ]:
        res = simulate_continuous(bc, ref, x0, 60.0)
        assert np.max(res.err_norm) < 1e-9
        for name, (Jc, Je) in res.indexes().items():
            assert Jc == pytest.approx(want, rel=1e-9), name
            assert abs(Je) < 1e-15, name
