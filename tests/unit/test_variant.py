"""The faithful law stalls on a lateral offset; the named variant corrects it and keeps its
promises."""

import math

import numpy as np
import pytest

from adp_service.core import (
    LAW_NAMES,
    Limits,
    NHGains,
    PiecewiseReference,
    Segment,
    get_scenario,
    make_law,
    simulate_sampled,
)

STRAIGHT = PiecewiseReference((0.0, 0.0, 0.0), [Segment(60.0, 0.3, 0.0)])


def start_with_error(sc, z: tuple[float, float, float]) -> tuple[float, float, float]:
    """The robot pose whose tracking error to the scenario's reference at t = 0 is ``z``."""
    zx, zy, zt = z
    r0 = sc.make_reference().sample(0.0)
    th = r0.theta - zt
    return (
        r0.x - (math.cos(th) * zx - math.sin(th) * zy),
        r0.y - (math.sin(th) * zx + math.cos(th) * zy),
        th,
    )


def saturated_run(sc, law, x0, horizon: float):
    """``law`` on the scenario's reference from ``x0`` at 100 Hz, saturated to the base's limits."""
    return simulate_sampled(
        law, sc.make_reference(), x0, horizon, 100.0, R=sc.adp.R, Q=sc.adp.Q, limits=Limits()
    )


@pytest.mark.parametrize("name", ["adp_uub", "adp_fxt"])
@pytest.mark.parametrize("scn", ["paper-sim", "paper-exp"])
def test_faithful_adp_laws_never_correct_a_lateral_offset(name, scn):
    sc = get_scenario(scn)
    r = simulate_sampled(make_law(name, sc.adp, sc.bc), STRAIGHT, (0.0, -0.2, 0.0), 30.0, 100.0)
    assert r.settle_time() is None
    # Exactly feed-forward, up to round-off of the positions (x reaches 9 m).
    assert r.z[-1] == pytest.approx([0.0, 0.2, 0.0], abs=1e-9)
    assert r.u[:-1, 0] == pytest.approx(0.3, abs=1e-9) and r.u[:-1, 1] == pytest.approx(
        0.0, abs=1e-9
    )


@pytest.mark.parametrize("name", ["bc", "adp_fxt_nh"])
def test_bc_and_the_variant_correct_it(name):
    sc = get_scenario("paper-sim")
    r = simulate_sampled(
        make_law(name, sc.adp, sc.bc), STRAIGHT, (0.0, -0.2, 0.0), 30.0, 100.0, limits=Limits()
    )
    assert r.settle_time() is not None and r.err_norm[-1] < 1e-3


def test_variant_is_the_faithful_law_bounded_in_w_plus_the_completion():
    sc = get_scenario("paper-exp")
    faithful = make_law("adp_fxt", sc.adp, sc.bc)
    nh = NHGains()
    variant = make_law("adp_fxt_nh", sc.adp, sc.bc, nh)
    W = (0.1, -0.2, 0.3, 0.05, 0.0, -0.1)
    for z in ((0.1, 0.3, -0.2), (-0.4, 0.2, 1.0), (-0.05, 0.99, 1.4)):
        for v_r, w_r in ((0.0, 0.4), (0.3, 0.4), (0.3, 0.0)):
            a, b = faithful(*z, v_r, w_r, W), variant(*z, v_r, w_r, W)
            assert b.v == pytest.approx(a.v + nh.kx * z[0]) and b.dW == a.dW
            bounded = nh.w_bound * math.tanh((a.w - w_r) / nh.w_bound)
            lateral = nh.ktheta * math.tanh(nh.ky * z[1] / nh.ktheta)
            assert b.w - w_r - bounded == pytest.approx(
                v_r * (lateral + nh.ktheta * math.sin(z[2]))
            )
    # Near the path both bounds are the identity to third order: variant = faithful + Kanayama's
    # terms.
    a, b = faithful(0.001, 0.0002, 0.001, 0.3, 0.0, W), variant(0.001, 0.0002, 0.001, 0.3, 0.0, W)
    assert b.w - a.w == pytest.approx(
        0.3 * (nh.ky * 0.0002 + nh.ktheta * math.sin(0.001)), rel=1e-4
    )
    assert b.v - a.v == pytest.approx(nh.kx * 0.001)


def test_bounding_the_faithful_turn_removes_the_backwards_run():
    """The start that took the first design 8.7 s: the faithful w_o's sign (that of z_x = -0.05)
    turned the robot away, to z_theta = pi, where it reversed for 5 s.  Bounded, it settles in
    under 5 s. (The first design's lateral term was linear, 8 z_y; the 3 tanh(8 z_y / 3) here is
    smaller far from the path, and the unbounded faithful turn still takes the robot round on its
    own.)"""
    sc = get_scenario("paper-sim")
    zx, zy, zt = -0.05, 0.99, 1.40
    x0 = start_with_error(sc, (zx, zy, zt))
    runs = {}
    first = NHGains(
        kx=0.0, ky=8.0, ktheta=3.0, w_bound=1e12
    )  # the first design: no kx, w_o unbounded
    for label, nh in (("bounded", NHGains()), ("unbounded", first)):
        r = saturated_run(sc, make_law("adp_fxt_nh", sc.adp, sc.bc, nh), x0, 30.0)
        assert r.z[0] == pytest.approx([zx, zy, zt], abs=1e-9)
        runs[label] = r
    unb = runs["unbounded"]
    k0 = int(0.5 / 0.01)
    assert unb.settle_time() is not None and unb.settle_time() > 8.0
    assert (
        np.min(np.abs(np.abs(unb.z[k0 : 4 * k0, 2]) - math.pi)) < 0.1
    )  # the heading error reaches pi
    assert (unb.u[k0 : 5 * k0, 0] < 0).all()  # and it drives backwards
    assert runs["bounded"].settle_time() < 5.0
    assert (runs["bounded"].u[:, 1] != unb.u[:, 1]).any()


@pytest.mark.parametrize("scn", ["paper-sim", "paper-exp"])
def test_variant_error_cost_no_worse_than_faithful_on_the_nominal_run(scn):
    sc = get_scenario(scn)
    je = {}
    for name in ("adp_fxt", "adp_fxt_nh"):
        r = saturated_run(sc, make_law(name, sc.adp, sc.bc), sc.x0, 60.0)
        je[name] = sum(j for _, j in r.indexes().values())
    assert je["adp_fxt_nh"] <= je["adp_fxt"]


def test_variant_is_not_one_of_the_paper_laws():
    assert (
        "adp_fxt_nh" not in LAW_NAMES
        and make_law("adp_fxt", get_scenario("paper-sim").adp, None).name == "adp_fxt"
    )


def test_bounded_lateral_term_keeps_the_robot_from_turning_around():
    """paper-exp start found by the worst-case search: with a lateral term linear in z_y (ky = 100)
    no heading balances it beyond |z_y| = ktheta/ky = 0.2 m, and that design turned to z_theta = pi
    and reversed (6.8 s).  Bounded by ktheta tanh, the heading error stays well short of pi."""
    sc = get_scenario("paper-exp")
    zx, zy, zt = -0.186, -0.914, 0.814
    x0 = start_with_error(sc, (zx, zy, zt))
    r = saturated_run(sc, make_law("adp_fxt_nh", sc.adp, sc.bc), x0, 30.0)
    assert np.max(np.abs(r.z[:, 2])) < 2.0
    assert r.settle_time() < 4.0
