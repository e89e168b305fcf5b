"""The minimum-reach-time yardstick finds the analytic optimum where there is one, and no law beats
it."""

import math

import numpy as np
import pytest

from adp_service.core import Limits, PiecewiseReference, Segment
from adp_service.core.min_time import guess_from_run, min_reach_time

STILL = PiecewiseReference((0.0, 0.0, 0.0), [Segment(60.0, 0.0, 0.0)])
MOVING = PiecewiseReference((0.0, 0.0, 0.0), [Segment(60.0, 0.3, 0.0)])
N = 40


def _const(T, v, w):
    return np.r_[T, np.full(N, v), np.full(N, w)]


def test_straight_ahead_at_full_speed():
    # 1 m behind a still target, facing it: drive at v_max until 0.05 m (less a 2 % margin on |z|^2)
    # is left.
    T = min_reach_time(STILL, (-1.0, 0.0, 0.0), [_const(3.0, 0.3, 0.0)])
    assert T == pytest.approx((1.0 - 0.05 * math.sqrt(0.98)) / 0.7, rel=2e-3)


def test_spin_in_place_at_the_turn_limit():
    T = min_reach_time(STILL, (0.0, 0.0, -1.0), [_const(1.0, 0.0, 1.0)])
    assert T == pytest.approx((1.0 - 0.05 * math.sqrt(0.98)) / math.pi, rel=2e-3)


def test_catching_a_moving_reference_closes_at_the_speed_difference():
    T = min_reach_time(MOVING, (-1.0, 0.0, 0.0), [_const(5.0, 0.5, 0.0)])
    assert T == pytest.approx((1.0 - 0.05 * math.sqrt(0.98)) / (0.7 - 0.3), rel=2e-3)


def test_wheel_limit_binds_when_turning_and_driving():
    """With no wheel limit the robot can turn at pi and drive at 0.7 together; with it, it
    cannot."""
    x0 = (
        -0.6,
        -0.6,
        0.0,
    )  # to the right and behind a still target, heading along x: must turn and drive
    g = [_const(2.0, 0.4, 1.0)]
    free = min_reach_time(STILL, x0, g, Limits(wheel_max=None))
    wheels = min_reach_time(STILL, x0, g, Limits())
    assert free is not None and wheels is not None and wheels > free


def test_guess_from_run_resamples_and_clips():
    t = np.arange(0.0, 2.0, 0.01)
    u = np.stack([np.full_like(t, 2.0), np.where(t < 1.0, -9.0, 0.5)], axis=1)
    g = guess_from_run(t, u, 2.0, 4)
    assert g[0] == 2.0
    assert list(g[1:5]) == [0.7] * 4  # v clipped to v_max
    assert list(g[5:]) == pytest.approx([-math.pi, -math.pi, 0.5, 0.5])
