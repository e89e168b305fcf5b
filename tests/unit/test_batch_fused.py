"""The fused ADP batch step (core.fused) against the generic batch_step: the same floats."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from adp_service.core import (
    ADPUUB,
    NUMPY,
    ADPFixedTime,
    ADPGains,
    Backstepping,
    BCGains,
    DiffDrive,
    Limits,
    make_law,
    saturate,
)
from adp_service.core.fused import FusedADP, fused_step, saturate_batch
from adp_service.core.scenarios import get_scenario
from adp_service.core.step import batch_step

ASYM = ADPGains(
    W0=(0.3, -0.2, 0.5, 0.1, -0.4, 0.25),
    lam=(0.4, 0.6, 0.8),
    mu=(1.1, 0.9, 1.3),
    alpha=(0.7, 0.5, 0.9),
    beta=(0.2, 0.3, 0.4),
)
LAWS = {
    "adp_fxt": ADPFixedTime(ASYM),
    "adp_fxt_elem": ADPFixedTime(msgspec.structs.replace(ASYM, cube="elementwise")),
    "adp_fxt_paper": ADPFixedTime(get_scenario("paper-sim").adp),
    "adp_uub": ADPUUB(ASYM),
}


def _case(seed: int, n: int, scalar_ref: bool, wide: bool):
    rng = np.random.default_rng(seed)
    span = 7.0 if wide else 1.0  # wide: headings out of (-pi, pi], the wrap taken
    pose = [rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(-span, span, n)]
    if scalar_ref:  # one trajectory clock: the heading and velocities shared (the fleet's case)
        ref = [pose[0] + rng.uniform(-1, 1, n), pose[1] + rng.uniform(-1, 1, n), 0.3, 0.4, -0.2]
    else:
        ref = [
            pose[0] + rng.uniform(-1, 1, n),
            pose[1] + rng.uniform(-1, 1, n),
            rng.uniform(-span, span, n),
            rng.uniform(0, 0.7, n),
            rng.uniform(-1, 1, n),
        ]
    W = rng.uniform(-1, 1, size=(6, n))
    dt = 1 / 120 + rng.uniform(-1e-3, 1e-3, n)
    return pose, ref, W, dt


@pytest.mark.parametrize("name", list(LAWS))
@pytest.mark.parametrize("scalar_ref", [True, False])
@pytest.mark.parametrize("wide", [True, False])
@pytest.mark.parametrize("seed, n", [(0, 257), (1, 1000), (2, 1), (3, 4)])
def test_fused_step_gives_batch_steps_floats(name, scalar_ref, wide, seed, n):
    law = LAWS[name]
    pose, ref, W, dt = _case(seed, n, scalar_ref, wide)
    want = batch_step(law, pose, ref, W, dt)
    kern = fused_step(law)
    assert isinstance(kern, FusedADP)
    got = kern(*pose, ref, W.copy(), dt)
    for g, e, what in zip(got, want, ("v", "w", "W", "z")):
        assert g.shape == e.shape, what
        # the same operations in the same order: equal floats (the 1e-12 of the brief, and more)
        np.testing.assert_array_max_ulp(g, e, maxulp=0)
        assert np.array_equal(g, e), (name, what)
    # a scalar dt (one interval for all) too
    want = batch_step(law, pose, ref, W, 0.01)
    got = kern(*pose, ref, W.copy(), 0.01)
    assert all(np.array_equal(g, e) for g, e in zip(got, want))


def test_inplace_updates_the_weights_given_and_nothing_else():
    law = LAWS["adp_fxt"]
    pose, ref, W, dt = _case(5, 40, True, False)
    kept = [a.copy() for a in pose], W.copy()
    want = batch_step(law, pose, ref, W, dt)
    Wv = W.copy()
    got = fused_step(law)(*pose, ref, Wv, dt, inplace=True)
    assert got[2] is Wv and np.array_equal(Wv, want[2])
    assert all(np.array_equal(a, b) for a, b in zip(pose, kept[0]))
    out = fused_step(law)(*pose, ref, W, dt)
    assert np.array_equal(W, kept[1]) and out[2] is not W  # not in place: W untouched


def test_non_finite_poses_give_what_batch_step_gives():
    law = LAWS["adp_fxt"]
    pose, ref, W, dt = _case(2, 16, True, False)
    pose[2][3] = math.nan
    pose[0][5] = math.inf
    with np.errstate(all="ignore"):
        want = batch_step(law, pose, ref, W, dt)
        got = fused_step(law)(*pose, ref, W.copy(), dt)
    for g, e in zip(got, want):
        assert np.array_equal(g, e, equal_nan=True)


def test_laws_without_a_fused_step():
    assert fused_step(Backstepping(BCGains())) is None
    hjb = ADPFixedTime(msgspec.structs.replace(ASYM, critic="hjb"))
    assert fused_step(hjb) is None
    with pytest.raises(ValueError):
        FusedADP(hjb)
    nh = make_law("adp_fxt_nh", ASYM, BCGains(), None)
    assert fused_step(nh) is None


@pytest.mark.parametrize(
    "limits",
    [
        Limits(),
        Limits(v_max=0.3, w_max=1.0, wheel_max=5.0),
        Limits(v_max=2.0, w_max=6.0, wheel_max=None),
    ],
)
@pytest.mark.parametrize("seed", [0, 1])
def test_saturate_batch_gives_saturates_floats(limits, seed):
    rng = np.random.default_rng(seed)
    v, w = rng.uniform(-3, 3, 300), rng.uniform(-10, 10, 300)
    v[:20], w[:20] = 0.01 * v[:20], 0.01 * w[:20]  # some inside every limit
    drive = DiffDrive()
    s = saturate(v, w, limits, drive, ops=NUMPY)
    got = saturate_batch(v, w, limits, drive)
    for g, e in zip(got, (s.v, s.w, s.w_left, s.w_right)):
        assert np.array_equal(g, e)
    assert (np.abs(got[0]) < np.abs(v)).any()  # the limits did cut


def test_saturate_batch_stops_non_finite_commands_as_saturate_does():
    v, w = np.array([0.1, np.nan, 0.2, 1e308]), np.array([0.1, 0.0, np.inf, 1e308])
    s = saturate(v, w, Limits(), DiffDrive(), ops=NUMPY)
    got = saturate_batch(v, w, Limits(), DiffDrive())
    for g, e in zip(got, (s.v, s.w, s.w_left, s.w_right)):
        assert np.array_equal(g, e)
    assert got[0][1] == 0.0 and got[1][2] == 0.0
