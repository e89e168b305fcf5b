"""Both simulators: invariants, convergence, agreement, solver stability, the ADP stall."""

import math

import numpy as np
import pytest

from adp_service.core import (
    ADPUUB,
    ADPFixedTime,
    Backstepping,
    BCGains,
    FeedForward,
    FigureEight,
    Limits,
    PiecewiseReference,
    Segment,
    get_scenario,
    make_law,
    paper_exp_reference,
    paper_sim_reference,
    simulate_continuous,
    simulate_sampled,
    tracking_error,
)

PI = math.pi
A = 5 * PI + 15  # first off-grid breakpoint of (34)


def _start_on(ref):
    s = ref.sample(0.0)
    return (s.x, s.y, s.theta)


def _law(scn, name):
    sc = get_scenario(scn)
    return make_law(name, sc.adp, sc.bc)


def _run(scn, name, mode, **kw):
    sc = get_scenario(scn)
    law = make_law(name, sc.adp, sc.bc)
    f = simulate_continuous if mode == "continuous" else simulate_sampled
    return f(law, sc.make_reference(), sc.x0, sc.duration, R=sc.adp.R, Q=sc.adp.Q, **kw)


@pytest.fixture(scope="module")
def bc_continuous():
    return {scn: _run(scn, "bc", "continuous") for scn in ("paper-sim", "paper-exp")}


# -------------------------------------------------------------------- feed-forward on the reference

REFS = {
    "paper-sim": paper_sim_reference,
    "paper-exp": paper_exp_reference,
    "figure-eight": FigureEight,
}


@pytest.mark.parametrize("name", list(REFS))
def test_feedforward_on_the_reference_stays_on_it_continuous(name):
    ref = REFS[name]()
    res = simulate_continuous(FeedForward(), ref, _start_on(ref), 60.0)
    assert not res.diverged and res.t[-1] == 60.0
    assert np.max(res.err_norm) < 1e-9
    # The reference the solver integrates from (2) is the closed-form one, to solver tolerance.
    closed = np.array([ref.sample(float(t))[:3] for t in res.t])
    assert np.max(np.hypot(*(res.ref[:, :2] - closed[:, :2]).T)) < 1e-6
    assert np.max(np.abs(np.remainder(res.ref[:, 2] - closed[:, 2] + PI, 2 * PI) - PI)) < 1e-6


def test_feedforward_on_the_reference_stays_on_it_sampled_circle():
    # Constant (v_r, w_r) and an exact ZOH plant step: the robot reproduces the reference.
    ref = paper_exp_reference()
    for rate in (50.0, 100.0):
        res = simulate_sampled(FeedForward(), ref, _start_on(ref), 60.0, rate)
        assert np.max(res.err_norm) < 1e-9, rate


def test_feedforward_on_the_reference_sampled_paper_sim_first_straight():
    ref = paper_sim_reference()
    res = simulate_sampled(FeedForward(), ref, _start_on(ref), 60.0, 100.0)
    assert np.max(res.err_norm[res.t <= 15.0]) < 1e-9


def test_feedforward_on_the_reference_sampled_paper_sim_across_an_on_grid_breakpoint():
    """t = 15 s is a tick at 100 Hz.  The command held over [15, 15.01) must use the
    velocities valid on that interval (w_r = 0.2), or the robot falls a whole tick
    behind: z_theta = 0.2 * 0.01 = 2e-3 rad for ever after (feed-forward has no feedback).
    Only the off-grid breakpoint 5 pi + 15 is unavoidable for a ZOH loop, so up to the
    tick before it z must stay 0.

    FAILS on the current core: simulate_sampled holds reference.sample(t_k), and
    PiecewiseReference.sample is left-continuous (bisect_left), so at t_k = 15 it
    returns the ending segment's w_r = 0 and holds it across the turn's first tick.
    """
    ref = paper_sim_reference()
    res = simulate_sampled(FeedForward(), ref, _start_on(ref), 60.0, 100.0)
    before = res.t < A
    assert np.max(res.err_norm[before]) < 1e-9, f"|z| reaches {np.max(res.err_norm[before]):.3g}"


def test_feedforward_sampled_figure_eight_drifts_at_first_order():
    """On a reference whose (v_r, w_r) vary, a ZOH loop without feedback cannot keep
    z = 0 (the held input is the left end-point value): the drift is O(dt), so halving
    the period halves it.  (This is why |z| < 1e-9 is checked on the continuous run.)"""
    ref = FigureEight()
    e = [
        np.max(simulate_sampled(FeedForward(), ref, _start_on(ref), 40.0, r).err_norm)
        for r in (100.0, 200.0)
    ]
    assert 1.9 < e[0] / e[1] < 2.1, e
    assert e[0] < 0.05


# --------------------------------------------------------------------------- BC converges


@pytest.mark.parametrize("scn", ["paper-sim", "paper-exp"])
def test_bc_converges_sampled_100hz(scn):
    res = _run(scn, "bc", "sampled", rate=100.0)
    assert not res.diverged
    assert res.settle_time() is not None
    assert res.err_norm[-1] < 1e-3


@pytest.mark.parametrize("scn", ["paper-sim", "paper-exp"])
def test_bc_converges_continuous(scn, bc_continuous):
    res = bc_continuous[scn]
    assert not res.diverged
    assert res.settle_time() is not None
    assert res.err_norm[-1] < 1e-3


@pytest.mark.parametrize("scn", ["paper-sim", "paper-exp"])
def test_continuous_and_sampled_agree_for_bc_at_1khz(scn, bc_continuous):
    cont = bc_continuous[scn].indexes()
    samp = _run(scn, "bc", "sampled", rate=1000.0).indexes()
    for period in cont:
        for what, a, b in zip(("Jc", "Je"), samp[period], cont[period]):
            # 0.5 % relative, or 1e-8 absolute where the index is near zero (Je once settled).
            assert abs(a - b) <= 5e-3 * abs(b) + 1e-8, (
                f"{scn} {period} {what}: sampled {a} continuous {b}"
            )


# --------------------------------------------------------------------------- solver stability


def _indexes_agree_to_3_figures(r1, r2, label):
    i1, i2 = r1.indexes(), r2.indexes()
    for period in i1:
        for what, a, b in zip(("Jc", "Je"), i1[period], i2[period]):
            assert abs(a - b) <= 5e-4 * abs(b) + 1e-9, f"{label} {period} {what}: {a} vs {b}"


@pytest.mark.parametrize("name", ["bc", "adp_uub", "adp_fxt"])
def test_continuous_indexes_stable_to_3_figures_paper_sim(name):
    """Default LSODA tolerances against Radau at rtol 1e-9, atol 1e-11.  paper-sim's
    adp_fxt (beta = 1e5 on z^3) is the stiff case the solver choice is about."""
    default = _run("paper-sim", name, "continuous")
    tight = _run("paper-sim", name, "continuous", method="Radau", rtol=1e-9, atol=1e-11)
    assert not default.diverged and not tight.diverged
    _indexes_agree_to_3_figures(default, tight, f"paper-sim {name}")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["bc", "adp_uub", "adp_fxt"])
def test_continuous_indexes_stable_to_3_figures_paper_exp(name):
    """paper-exp's adp_fxt chatters (it never settles, see the report), which costs Radau
    about 40 s and makes scipy's numerical Jacobian overflow (RuntimeWarning); it is
    checked against LSODA at rtol 1e-10, atol 1e-12 instead."""
    default = _run("paper-exp", name, "continuous")
    kw = (
        dict(rtol=1e-10, atol=1e-12)
        if name == "adp_fxt"
        else dict(method="Radau", rtol=1e-9, atol=1e-11)
    )
    tight = _run("paper-exp", name, "continuous", **kw)
    _indexes_agree_to_3_figures(default, tight, f"paper-exp {name}")


# --------------------------------------------------------------------- the ADP stall in closed loop


@pytest.mark.parametrize("scn", ["paper-sim", "paper-exp"])
@pytest.mark.parametrize("name", ["adp_fxt", "adp_uub"])
@pytest.mark.parametrize("d", [0.05, -0.5])
def test_adp_laws_stall_on_a_pure_lateral_offset(scn, name, d):
    """Straight reference, robot d to its side with the same heading: z = (0, d, 0) and
    the ADP laws give exactly the feed-forward (test_laws), so z stays put and
    J_e = Q1 d^2 T; BC closes the same gap."""
    line = PiecewiseReference((0.0, 0.0, 0.0), [Segment(20.0, 0.3, 0.0)])
    law = _law(scn, name)
    res = simulate_sampled(
        law, line, (0.0, -d, 0.0), 20.0, 100.0, Q=(10.0, 10.0, 10.0), limits=Limits()
    )
    np.testing.assert_allclose(res.z, np.tile([0.0, d, 0.0], (res.t.size, 1)), atol=1e-9)
    np.testing.assert_allclose(res.W, 0.0, atol=1e-9)
    assert res.Je[-1] == pytest.approx(10.0 * d * d * 20.0, rel=1e-9)
    bc = simulate_sampled(_law(scn, "bc"), line, (0.0, -d, 0.0), 20.0, 100.0, limits=Limits())
    assert bc.err_norm[-1] < 0.1 * abs(d)
    assert np.max(np.abs(bc.u[:, 1])) > 0.01


# --------------------------------------------------------------------------- sampled-loop mechanics


def test_unsaturated_adp_fxt_diverges_at_100hz_and_saturation_guards_it():
    res = _run("paper-sim", "adp_fxt", "sampled", rate=100.0)
    assert res.diverged
    assert res.settle_time() is None
    n = res.t.size
    assert n < 6001 and res.t[-1] < 60.0
    assert res.pose.shape == (n, 3) and res.z.shape == (n, 3) and res.u.shape == (n, 2)
    assert res.W.shape == (n, 6) and res.Jc.shape == res.Je.shape == (n,)
    sat = _run("paper-sim", "adp_fxt", "sampled", rate=100.0, limits=Limits())
    assert not sat.diverged and sat.t[-1] == 60.0
    assert sat.peak_v <= 0.7 and sat.peak_w <= PI


def test_sampled_result_layout_and_monotone_costs():
    res = _run("paper-exp", "adp_uub", "sampled", rate=50.0)
    n = int(round(60.0 * 50.0)) + 1
    assert res.t.shape == (n,) and res.mode == "sampled" and res.controller == "adp_uub"
    np.testing.assert_allclose(res.t, np.arange(n) / 50.0, atol=1e-12)
    assert res.W.shape == (n, 6) and np.all(res.W[0] == 0.0)
    assert np.all(np.diff(res.Jc) >= 0) and np.all(np.diff(res.Je) >= 0)
    assert res.Jc[0] == res.Je[0] == 0.0
    # The recorded z is (3) of the recorded poses.
    for k in (0, 1, 500, n - 1):
        np.testing.assert_allclose(res.z[k], tracking_error(*res.pose[k], *res.ref[k]), atol=1e-15)


def test_sampled_latency_uses_the_pose_from_whole_ticks_ago():
    law = Backstepping(BCGains(xi1=1.5, xi2=1.5, xi3=1.5))
    ref = paper_exp_reference()
    res = simulate_sampled(law, ref, (0.5, 0.0, PI / 2), 2.0, 100.0, latency=0.03)
    for k in (0, 2, 3, 50, 150):
        seen = res.pose[max(k - 3, 0)]
        z = tracking_error(*seen, *res.ref[k])
        r = ref.sample(k / 100.0)
        out = law(*z, r.v, r.w)
        np.testing.assert_allclose(res.u[k], (out.v, out.w), atol=1e-12, err_msg=f"k={k}")


def test_sampled_noise_is_seeded_and_only_on_the_measurement():
    law = Backstepping(BCGains(xi1=1.5, xi2=1.5, xi3=1.5))
    ref = paper_exp_reference()
    kw = dict(noise_std=(0.01, 0.01, 0.005))
    a = simulate_sampled(law, ref, (0.5, 0.0, PI / 2), 2.0, 100.0, seed=3, **kw)
    b = simulate_sampled(law, ref, (0.5, 0.0, PI / 2), 2.0, 100.0, seed=3, **kw)
    c = simulate_sampled(law, ref, (0.5, 0.0, PI / 2), 2.0, 100.0, seed=4, **kw)
    np.testing.assert_array_equal(a.pose, b.pose)
    assert not np.array_equal(a.pose, c.pose)
    # The recorded error is the true one, not the noisy measurement.
    np.testing.assert_allclose(a.z[7], tracking_error(*a.pose[7], *a.ref[7]), atol=1e-15)


def test_continuous_saturation_respects_limits():
    res = _run("paper-sim", "adp_fxt", "continuous", limits=Limits())
    assert not res.diverged
    assert res.peak_v <= 0.7 + 1e-12 and res.peak_w <= PI + 1e-12
    wl, wr = (
        np.abs(a) for a in (res.u[:, 0] - res.u[:, 1] * 0.115, res.u[:, 0] + res.u[:, 1] * 0.115)
    )
    assert np.max(np.maximum(wl, wr)) / 0.035 <= 20.0 + 1e-9


def test_simulators_reject_bad_arguments():
    with pytest.raises(ValueError):
        simulate_sampled(FeedForward(), paper_exp_reference(), (0, 0, 0), 1.0, rate=0.0)
    with pytest.raises(ValueError):
        simulate_sampled(FeedForward(), paper_exp_reference(), (0, 0, 0), -1.0)
    assert isinstance(_law("paper-sim", "adp_fxt"), ADPFixedTime)
    assert isinstance(_law("paper-sim", "adp_uub"), ADPUUB)


# --------------------------------------------------------------------------- batch = sampled

BATCH_CASES = [
    ("paper-exp", "bc", False),
    ("paper-exp", "adp_uub", True),
    ("paper-exp", "adp_fxt", True),
    ("paper-exp", "adp_fxt_nh", True),
    ("paper-sim", "adp_fxt", True),
    ("paper-sim", "bc", False),
]


@pytest.mark.parametrize("scn, name, sat", BATCH_CASES)
def test_simulate_batch_with_one_robot_is_simulate_sampled(scn, name, sat):
    # Every Monte Carlo figure comes from simulate_batch: it must be simulate_sampled, vectorised.
    from adp_service.core.batch import simulate_batch

    sc = get_scenario(scn)
    law = make_law(name, sc.adp, sc.bc, sc.nh)
    limits = Limits() if sat else None
    s = simulate_sampled(
        law, sc.make_reference(), sc.x0, sc.duration, R=sc.adp.R, Q=sc.adp.Q, limits=limits
    )
    b = simulate_batch(
        law,
        sc.make_reference(),
        np.array([sc.x0]),
        sc.duration,
        R=sc.adp.R,
        Q=sc.adp.Q,
        limits=limits,
        periods=sc.periods,
    )
    assert not s.diverged and not b.diverged[0]
    ix = s.indexes(sc.periods)
    tiny = 1e-12 * max(s.Jc[-1], s.Je[-1])  # a period's index is a difference of running sums
    for j, p in enumerate(sc.periods):
        assert b.Jc[0, j] == pytest.approx(ix[p][0], rel=1e-12, abs=tiny), p
        assert b.Je[0, j] == pytest.approx(ix[p][1], rel=1e-12, abs=tiny), p
    assert b.final_err[0] == pytest.approx(s.err_norm[-1], rel=1e-12, abs=1e-15)
    assert b.z0[0] == pytest.approx(s.err_norm[0], rel=1e-15)
    assert b.settle_s[0] == pytest.approx(s.settle_time(), abs=1e-9)


def test_simulate_batch_robots_are_independent():
    from adp_service.core.batch import simulate_batch

    sc = get_scenario("paper-exp")
    law = make_law("adp_fxt", sc.adp, sc.bc)
    x0 = np.array([sc.x0, (1.0, 0.4, 2.0), (0.2, -0.5, 0.3)])
    b = simulate_batch(
        law, sc.make_reference(), x0, 20.0, limits=Limits(), periods={"all": (0, 20)}
    )
    for i in range(3):
        s = simulate_sampled(law, sc.make_reference(), tuple(x0[i]), 20.0, limits=Limits())
        assert b.Je[i, 0] == pytest.approx(s.Je[-1], rel=1e-12), i
        assert b.final_err[i] == pytest.approx(s.err_norm[-1], rel=1e-12, abs=1e-15), i
