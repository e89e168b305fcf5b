"""The benchmark of truth for the critic: linearisation, Riccati solution, W*, the HJB critic."""

import math

import msgspec
import numpy as np
import pytest

from adp_service.core import (
    NUMPY,
    SCALAR,
    ADPFixedTime,
    ADPGains,
    batch_step,
    control_step,
    make_law,
)
from adp_service.core.geometry import A_matrix, B_matrix, basis, basis_jacobian
from adp_service.core.laws import Probe
from adp_service.core.lqr import (
    NotStabilisable,
    critic_input,
    error_dynamics,
    hjb_residual,
    linearise,
    lqr_benchmark,
    relative_hjb_residual,
)
from adp_service.core.scenarios import ParamsError, apply_params, get_scenario

from ..samples import ASYM

REFS = [(0.3, 0.0), (0.3, 0.4), (0.3, 0.2), (-0.2, 0.5), (0.0, 0.4)]


@pytest.mark.parametrize("v_r, w_r", REFS)
def test_linearisation_is_the_jacobian_of_the_nonlinear_error_dynamics(v_r, w_r):
    A, B = linearise(v_r, w_r)
    h = 1e-6
    z0, u0 = np.zeros(3), np.zeros(2)
    for j in range(3):
        dz = np.eye(3)[j] * h
        col = (error_dynamics(z0 + dz, u0, v_r, w_r) - error_dynamics(z0 - dz, u0, v_r, w_r)) / (
            2 * h
        )
        assert col == pytest.approx(A[:, j], abs=1e-9), j
    for j in range(2):
        du = np.eye(2)[j] * h
        col = (error_dynamics(z0, u0 + du, v_r, w_r) - error_dynamics(z0, u0 - du, v_r, w_r)) / (
            2 * h
        )
        assert col == pytest.approx(B[:, j], abs=1e-9), j
    # error_dynamics is (5) as geometry.py transcribes it, away from zero too
    rng = np.random.default_rng(1)
    for _ in range(5):
        z, u = rng.normal(size=3), rng.normal(size=2)
        want = A_matrix(z, v_r, w_r) + B_matrix(z) @ u
        assert error_dynamics(z, u, v_r, w_r) == pytest.approx(want, rel=1e-14, abs=1e-14)


def _riccati_ode(A, B, Q, R, dt=0.01, t_max=300.0):
    """Integrate dP/dtau = A^T P + P A - P B R^-1 B^T P + Q from P = 0 (RK4) to a steady state."""
    Ri = np.linalg.inv(R)

    def f(P):
        return A.T @ P + P @ A - P @ B @ Ri @ B.T @ P + Q

    P = np.zeros_like(Q)
    for _ in range(int(t_max / dt)):
        k1 = f(P)
        k2 = f(P + 0.5 * dt * k1)
        k3 = f(P + 0.5 * dt * k2)
        k4 = f(P + dt * k3)
        step = dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        P = P + step
        if np.max(np.abs(step)) < 1e-14:
            break
    return P


@pytest.mark.parametrize("v_r, w_r", REFS[:3])
def test_lqr_solution_is_the_riccati_odes_steady_state(v_r, w_r):
    s = lqr_benchmark(v_r, w_r, (10.0, 10.0, 10.0), (2.0, 2.0))
    P = _riccati_ode(s.A, s.B, s.Q, s.R)
    assert s.P == pytest.approx(P, rel=1e-8, abs=1e-8)
    K = np.linalg.solve(s.R, s.B.T @ P)
    assert s.K == pytest.approx(K, rel=1e-8, abs=1e-8)
    assert np.all(np.linalg.eigvals(s.A - s.B @ s.K).real < 0)
    ric = s.A.T @ s.P + s.P @ s.A - s.P @ s.B @ np.linalg.solve(s.R, s.B.T @ s.P) + s.Q
    assert np.max(np.abs(ric)) < 1e-9
    assert np.all(np.linalg.eigvalsh(s.P) > 0)


def test_w_star_is_z_P_z_in_the_critic_basis():
    s = lqr_benchmark(0.3, 0.4)
    rng = np.random.default_rng(2)
    for z in rng.normal(size=(10, 3)):
        assert basis(z) @ s.W_star == pytest.approx(z @ s.P @ z, rel=1e-12)


def test_the_straight_line_pair_is_controllable_and_a_standing_reference_is_not():
    A, B = linearise(0.3, 0.0)
    C = np.hstack([B, A @ B, A @ A @ B])
    assert np.linalg.matrix_rank(C) == 3  # A B brings z_y in through v_r z_theta
    assert np.linalg.matrix_rank(B) == 2  # B alone cannot
    with pytest.raises(NotStabilisable, match="z_y"):
        lqr_benchmark(0.0, 0.0)
    lqr_benchmark(0.0, 0.4)  # turning on the spot: w_r z_x reaches z_y


def test_the_critic_input_of_w_star_is_the_lqr_feedback_near_zero():
    s = lqr_benchmark(0.3, 0.0)
    for z in (np.array([1e-5, -2e-5, 3e-5]), np.array([-3e-5, 1e-5, 1e-5])):
        u = critic_input(z, s.W_star, (2.0, 2.0))
        assert u == pytest.approx(-s.K @ z, rel=1e-3, abs=1e-10)


def test_the_hjb_residual_of_w_star_vanishes_faster_than_the_cost():
    s = lqr_benchmark(0.3, 0.4)
    Q, R = (10.0, 10.0, 10.0), (2.0, 2.0)
    r1 = relative_hjb_residual(s.W_star, 0.3, 0.4, Q, R, 0.01)
    r2 = relative_hjb_residual(s.W_star, 0.3, 0.4, Q, R, 0.001)
    assert r2 < 0.2 * r1 and r2 < 0.01  # residual O(|z|^3) against a cost O(|z|^2)
    assert relative_hjb_residual(np.zeros(6), 0.3, 0.4, Q, R) == pytest.approx(1.0)
    assert relative_hjb_residual(0.5 * s.W_star, 0.3, 0.4, Q, R, 0.001) > 0.1


# ---------------------------------------------------------------------- the HJB critic in the law

HJB = msgspec.structs.replace(ASYM, critic="hjb", critic_rate=7.0, critic_nu=0.3)


def _hjb_oracle(g, z, v_r, w_r, W):
    """The "hjb" update with literal matrices: u_hat (16), sigma = dphi (A + B u_hat), e, dW."""
    z, W = np.asarray(z, float), np.asarray(W, float)
    Ri = np.diag(1 / np.asarray(g.R))
    B = B_matrix(z)
    dphi = basis_jacobian(z)
    u = -0.5 * Ri @ B.T @ dphi.T @ W
    sigma = dphi @ (A_matrix(z, v_r, w_r) + B @ u)
    e = sigma @ W + z @ np.diag(g.Q) @ z + u @ np.diag(g.R) @ u
    return -g.critic_rate * sigma * e / (g.critic_nu + sigma @ sigma) ** 2


def test_hjb_critic_is_the_matrix_formula_scalar_and_batched():
    law = ADPFixedTime(HJB)
    paper = ADPFixedTime(msgspec.structs.replace(HJB, critic="paper"))
    rng = np.random.default_rng(3)
    for _ in range(20):
        z, W = rng.normal(0, 0.5, 3), rng.normal(0, 2.0, 6)
        out = law(*z, 0.3, 0.2, tuple(W))
        assert out.dW == pytest.approx(_hjb_oracle(HJB, z, 0.3, 0.2, W), rel=1e-10, abs=1e-14)
        # the critic changes the weights' update only: the command is the paper's (18)
        ref = paper(*z, 0.3, 0.2, tuple(W))
        assert (out.v, out.w) == (ref.v, ref.w)
        arr = law(*(np.array([c]) for c in z), 0.3, 0.2, W[:, None], ops=NUMPY)
        assert [float(d[0]) for d in arr.dW] == pytest.approx(list(out.dW), rel=1e-12, abs=1e-15)


def test_hjb_gradient_from_zero_weights_pushes_w5_negative():
    # Why the faithful gradient law cannot find W* from zero on a line: at W = 0 the residual is
    # e = z^T Q z > 0 and sigma_5 = z_theta v_r sin z_theta >= 0, so W_5 (= 2 P_23, +8.94 at W*)
    # can only fall; W_1, W_3, W_6 do not move at all (sigma_1 = sigma_3 = sigma_6 = 0).
    # It holds whatever is applied (probe, robust term): sigma and e use the critic's own
    # greedy input u_hat(W), zero at W = 0; and only at and near W = 0.
    law = ADPFixedTime(msgspec.structs.replace(get_scenario("paper-exp").adp, critic="hjb"))
    rng = np.random.default_rng(4)
    for z in rng.normal(0, 0.05, (50, 3)):
        dW = law(*z, 0.3, 0.0, (0.0,) * 6).dW
        assert dW[4] <= 0.0
        assert dW[0] == dW[2] == dW[5] == 0.0
    assert lqr_benchmark(0.3, 0.0).W_star[4] > 8


def test_hjb_residual_function_is_the_laws_residual():
    # lqr.hjb_residual and the law compute e independently; dW = -a sigma e / (nu + |sigma|^2)^2.
    g = HJB
    rng = np.random.default_rng(5)
    for _ in range(10):
        z, W = rng.normal(0, 0.3, 3), rng.normal(0, 2.0, 6)
        u = critic_input(z, W, g.R)
        sigma = basis_jacobian(z) @ (A_matrix(z, 0.3, 0.2) + B_matrix(z) @ u)
        e = hjb_residual(W, z, 0.3, 0.2, g.Q, g.R)
        want = -g.critic_rate * sigma * e / (g.critic_nu + sigma @ sigma) ** 2
        dW = ADPFixedTime(g)(*z, 0.3, 0.2, tuple(W)).dW
        assert dW == pytest.approx(want, rel=1e-10, abs=1e-15)


# --------------------------------------------------------------------------- probing


def test_probe_is_a_sum_of_sinusoids_switched_off_after_its_time():
    p = Probe((0.1, 0.2), (1.0, 3.0), (2.0,), 5.0)
    t = 0.7
    assert p(t) == pytest.approx((0.1 * (math.sin(0.7) + math.sin(2.1)), 0.2 * math.sin(1.4)))
    assert p(5.0) == (0.0, 0.0) and p(9.0) == (0.0, 0.0)
    assert Probe.from_gains(ADPGains()) is None


def test_the_step_adds_the_probe_only_when_it_knows_the_time():
    g = msgspec.structs.replace(HJB, probe_amp=(0.05, 0.1), probe_until=10.0)
    law = make_law("adp_fxt", g, None)
    plain = make_law("adp_fxt", msgspec.structs.replace(g, probe_amp=(0.0, 0.0)), None)
    pose, ref, W = (0.1, -0.2, 0.3), (0.5, 0.1, 0.0, 0.3, 0.2), (0.1, -0.2, 0.3, 0.4, -0.5, 0.6)
    base = control_step(plain, pose, ref, W, 0.01)
    assert control_step(law, pose, ref, W, 0.01)[:3] == base[:3]  # no time: no probe
    dv, dw = law.probe(2.5)
    s = control_step(law, pose, ref, W, 0.01, t=2.5)
    assert (s.v, s.w) == pytest.approx((base.v + dv, base.w + dw), rel=1e-15) and s.W == base.W
    assert control_step(law, pose, ref, W, 0.01, t=12.0)[:3] == base[:3]  # switched off
    P = np.array(pose)[:, None].repeat(3, axis=1)
    Rf = np.array(ref)[:, None].repeat(3, axis=1)
    v, w, Wn, _ = batch_step(law, P, Rf, np.array(W)[:, None].repeat(3, axis=1), 0.01, t=2.5)
    assert v == pytest.approx([s.v] * 3, rel=1e-12) and w == pytest.approx([s.w] * 3, rel=1e-12)
    assert make_law("bc", g, get_scenario("paper-exp").bc).probe is None


def test_critic_and_probe_come_from_an_adp_gains_file():
    sc = apply_params(
        get_scenario("paper-exp"),
        '[adp]\ncritic = "hjb"\ncritic_rate = 50.0\nprobe_amp = [0.02, 0.04]\nprobe_until = 20.0\n',
    )
    assert (sc.adp.critic, sc.adp.critic_rate, sc.adp.probe_amp, sc.adp.probe_until) == (
        "hjb",
        50.0,
        (0.02, 0.04),
        20.0,
    )
    assert sc.adp.lam == get_scenario("paper-exp").adp.lam
    law = make_law("adp_fxt", sc.adp, sc.bc)
    assert law.probe is not None and law.probe.until == 20.0
    with pytest.raises(ParamsError, match=r"\$\.adp\.critic"):
        apply_params(get_scenario("paper-exp"), '[adp]\ncritic = "bellman"\n')
    with pytest.raises(ParamsError, match=r"\$\.adp\.probe_amp"):
        apply_params(get_scenario("paper-exp"), "[adp]\nprobe_amp = [-0.1, 0.0]\n")
    assert ADPGains().critic == "paper" and SCALAR is not None


def test_hjb_vi_critic_is_value_iteration_along_the_basis():
    g = msgspec.structs.replace(HJB, critic="hjb_vi", vi_rate=3.0, vi_nu=1e-9)
    law = ADPFixedTime(g)
    rng = np.random.default_rng(6)
    for _ in range(10):
        z, W = rng.normal(0, 0.3, 3), rng.normal(0, 2.0, 6)
        e = hjb_residual(W, z, 0.3, 0.2, g.Q, g.R)
        phi = basis(z)
        want = g.vi_rate * phi * e / (g.vi_nu + phi @ phi)
        assert law(*z, 0.3, 0.2, tuple(W)).dW == pytest.approx(want, rel=1e-10, abs=1e-15)
        arr = law(*(np.array([c]) for c in z), 0.3, 0.2, W[:, None], ops=NUMPY)
        assert [float(d[0]) for d in arr.dW] == pytest.approx(want, rel=1e-10, abs=1e-15)


def test_hjb_vi_mean_flow_near_zero_is_the_riccati_ode():
    # For a linear error e = z^T Ric(P) z, the update averaged over isotropic directions moves
    # the weights along Ric(P) in the basis: from W = 0 it climbs towards W*, never away.
    s = lqr_benchmark(0.3, 0.0)
    g = msgspec.structs.replace(get_scenario("paper-exp").adp, critic="hjb_vi")
    law = ADPFixedTime(g)
    rng = np.random.default_rng(7)
    Z = rng.normal(size=(4000, 3)) * 1e-4
    mean = np.mean([law(*z, 0.3, 0.0, (0.0,) * 6).dW for z in Z], axis=0)
    assert mean[0] > 0 and mean[1] > 0 and mean[2] > 0  # W = 0: Ric = Q > 0 on the diagonal
    assert np.dot(mean, s.W_star) > 0


# --------------------------------------------------------------------------- ls_vi


def test_ls_vi_carries_its_moments_and_is_the_same_scalar_and_batched():
    g = msgspec.structs.replace(get_scenario("paper-exp").adp, critic="ls_vi")
    law = make_law("adp_fxt", g, None)
    assert law.n_weights == 33 and law.initial_weights() == (0.0,) * 33
    assert make_law("adp_fxt_nh", g, None).n_weights == 33
    rng = np.random.default_rng(8)
    W = np.r_[rng.normal(0, 2.0, 6), np.zeros(27)]
    # moments of a few states, so the solve has a non-trivial matrix
    for z in rng.normal(0, 0.02, (40, 3)):
        W = W + 0.01 * np.array(law(*z, 0.3, 0.2, tuple(W)).dW)
    z = rng.normal(0, 0.02, 3)
    out = law(*z, 0.3, 0.2, tuple(W))
    arr = law(*(np.array([c]) for c in z), 0.3, 0.2, W[:, None], ops=NUMPY)
    assert [float(d[0]) for d in arr.dW] == pytest.approx(list(out.dW), rel=1e-9, abs=1e-15)
    # the command is the paper's (18) with u_hat of the six critic weights
    paper = make_law("adp_fxt", msgspec.structs.replace(g, critic="paper"), None)
    ref = paper(*z, 0.3, 0.2, tuple(W[:6]))
    assert (out.v, out.w) == (ref.v, ref.w)
    # the weights' rate is a (M + delta I)^-1 c, the ridge relative to trace M
    iu = np.triu_indices(6)
    M = np.zeros((6, 6))
    M[iu] = W[6:27]
    M = M + np.triu(M, 1).T
    pp = np.sum(basis(z) ** 2)
    gate = pp / (g.ls_nu + pp)
    want = g.ls_rate * gate * np.linalg.solve(M + g.ls_reg * np.trace(M) * np.eye(6), W[27:])
    assert out.dW[:6] == pytest.approx(want, rel=1e-8)
    P = np.array([[0.0], [0.0], [0.0]])
    Rf = np.array([[z[0]], [z[1]], [-z[2]], [0.3], [0.2]])
    _, _, Wn, _ = batch_step(law, P, Rf, W[:, None], 0.01)
    assert Wn.shape == (33, 1)


def test_ls_vi_with_probing_learns_w_star_and_the_lqr_cost_on_the_line():
    # The target, against the Riccati solution: from W = 0, with probing, 60 s at
    # 100 Hz, the six weights within 5 % of W* and the frozen greedy policy within 5 % of
    # the LQR cost from the same starts.
    from adp_service import study as sd

    sc = get_scenario("paper-exp")
    st = sd.run_critic(sc, "line", starts=2, radius=0.02, runs=("ls_vi_probe",), seed=1)
    assert st.gains["ls_vi_probe"].critic == "ls_vi" and not st.diverged["ls_vi_probe"].any()
    s = lqr_benchmark(0.3, 0.0, sc.adp.Q, sc.adp.R)
    W = st.W["ls_vi_probe"][:, -1]
    rel = np.linalg.norm(W - s.W_star, axis=1) / np.linalg.norm(s.W_star)
    assert np.all(rel < 0.05), rel
    from adp_service.core.lqr import policy_cost

    for z0, w in zip(st.z0, W):
        lqr = policy_cost("lqr", z0, 0.3, 0.0, sc.adp.Q, sc.adp.R, K=s.K)
        got = policy_cost("critic", z0, 0.3, 0.0, sc.adp.Q, sc.adp.R, W=w)
        assert lqr <= got < 1.05 * lqr
