"""The hand-expanded laws against the literal matrix transcription, and the batch path.

matrix_form.adp_matrix / bc_matrix build the paper's matrices in full
((16)-(18), (31)-(33)); laws.py expands them by hand.  Asymmetric gains are
used so that an index mix-up cannot hide behind equal diagonal entries.
"""

import math

import msgspec
import numpy as np
import pytest

from adp_service.core import (
    ADPUUB,
    NUMPY,
    SCALAR,
    ADPFixedTime,
    Backstepping,
    BCGains,
    FeedForward,
    batch_step,
    control_step,
    get_scenario,
    make_law,
    tracking_error,
)
from adp_service.core.matrix_form import adp_matrix, bc_matrix

from ..samples import ASYM

PI = math.pi

GAIN_SETS = {
    "asym": ASYM,
    "paper-sim": get_scenario("paper-sim").adp,
    "paper-exp": get_scenario("paper-exp").adp,
}
SEEDS = [0, 1, 2]


def _inputs(rng, n):
    for _ in range(n):
        z = (rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5), rng.uniform(-PI, PI))
        yield z, rng.uniform(-0.5, 1.0), rng.uniform(-1.0, 1.0), tuple(rng.uniform(-2.0, 2.0, 6))


def _close(a, b, what, rtol=1e-11):
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape, what
    if a.size == 0:
        return
    scale = 1.0 + np.max(np.abs(b))
    np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * scale, err_msg=what)


@pytest.mark.parametrize(
    "law_cls,fixed_time", [(ADPFixedTime, True), (ADPUUB, False)], ids=["fixed_time", "uub"]
)
@pytest.mark.parametrize("cube", ["norm", "elementwise"])
@pytest.mark.parametrize("gname", list(GAIN_SETS))
@pytest.mark.parametrize("seed", SEEDS)
def test_adp_law_equals_matrix_form(seed, gname, cube, law_cls, fixed_time):
    g = msgspec.structs.replace(GAIN_SETS[gname], cube=cube)
    law = law_cls(g)
    rng = np.random.default_rng(seed)
    for z, vr, wr, W in _inputs(rng, 60):
        out = law(*z, vr, wr, W)
        u, dW = adp_matrix(g, z, vr, wr, W, fixed_time=fixed_time)
        msg = f"seed={seed} gains={gname} cube={cube} z={z} vr={vr} wr={wr} W={W}"
        _close([out.v, out.w], u, msg)
        _close(out.dW, dW, msg)


def test_the_cube_option_changes_only_the_fixed_time_update():
    z, vr, wr, W = (0.2, -0.1, 0.3), 0.3, 0.1, (1.0, -2.0, 0.5, 0.0, 0.3, -0.7)
    norm, elem = (msgspec.structs.replace(ASYM, cube=c) for c in ("norm", "elementwise"))
    a, b = ADPFixedTime(norm)(*z, vr, wr, W), ADPFixedTime(elem)(*z, vr, wr, W)
    assert (a.v, a.w) == (b.v, b.w)
    # The k2 terms differ by Gamma_i k2 (W_i^3 - |W|^2 W_i), by hand:
    n2 = sum(x * x for x in W)
    for i in range(6):
        want = ASYM.Gamma[i] * ASYM.k2 * (W[i] ** 3 - n2 * W[i])
        assert a.dW[i] - b.dW[i] == pytest.approx(want, rel=1e-12, abs=1e-12)
    assert ADPUUB(norm)(*z, vr, wr, W) == ADPUUB(elem)(*z, vr, wr, W)


def test_adp_uub_ignores_beta_and_k2_and_fixed_time_uses_them():
    z, vr, wr, W = (0.2, -0.1, 0.3), 0.3, 0.1, (1.0, -2.0, 0.5, 0.0, 0.3, -0.7)
    other = msgspec.structs.replace(ASYM, beta=(99.0, 99.0, 99.0), k2=5.0)
    assert ADPUUB(ASYM)(*z, vr, wr, W) == ADPUUB(other)(*z, vr, wr, W)
    assert ADPFixedTime(ASYM)(*z, vr, wr, W) != ADPFixedTime(other)(*z, vr, wr, W)


@pytest.mark.parametrize("seed", SEEDS)
def test_backstepping_equals_matrix_form_and_31(seed):
    g = BCGains(xi1=1.3, xi2=2.7, xi3=5.1)
    law = Backstepping(g)
    rng = np.random.default_rng(seed)
    for z, vr, wr, _ in _inputs(rng, 60):
        out = law(*z, vr, wr, ())
        _close([out.v, out.w], bc_matrix(g, z, vr, wr), f"seed={seed} z={z}")
        # (31) written out once more, independently of both.
        assert out.v == pytest.approx(1.3 * z[0] + vr * math.cos(z[2]), rel=1e-14, abs=1e-15)
        assert out.w == pytest.approx(
            wr + 2.7 * vr * z[1] + 5.1 * vr * math.sin(z[2]), rel=1e-14, abs=1e-15
        )
        assert out.dW == ()


def test_feedforward_is_the_reference_input():
    ff = FeedForward()
    out = ff(0.4, -0.2, 0.5, 0.3, 0.2)
    assert out.v == pytest.approx(0.3 * math.cos(0.5), rel=1e-15)
    assert out.w == 0.2
    assert out.dW == ()


def test_zero_error_zero_weights_gives_feedforward_and_no_learning():
    for law in (ADPFixedTime(ASYM), ADPUUB(ASYM), Backstepping(BCGains())):
        out = law(0.0, 0.0, 0.0, 0.3, -0.4, (0.0,) * law.n_weights)
        assert (out.v, out.w) == (0.3, -0.4)
        assert all(d == 0.0 for d in out.dW)


def test_make_law_names():
    sc = get_scenario("paper-sim")
    assert isinstance(make_law("adp_fxt", sc.adp, sc.bc), ADPFixedTime)
    assert isinstance(make_law("adp_uub", sc.adp, sc.bc), ADPUUB)
    assert isinstance(make_law("bc", sc.adp, sc.bc), Backstepping)
    assert isinstance(make_law("feedforward", sc.adp, sc.bc), FeedForward)
    with pytest.raises(ValueError, match="adp_fxt"):
        make_law("adp", sc.adp, sc.bc)
    assert make_law("adp_fxt", sc.adp, sc.bc).initial_weights() == (0.0,) * 6


# --------------------------------------------------------------------------- batch vs scalar

_LAWS = {
    "adp_fxt": ADPFixedTime(ASYM),
    "adp_fxt_elem": ADPFixedTime(msgspec.structs.replace(ASYM, cube="elementwise")),
    "adp_fxt_paper": ADPFixedTime(get_scenario("paper-sim").adp),
    "adp_uub": ADPUUB(ASYM),
    "bc": Backstepping(BCGains()),
    "feedforward": FeedForward(),
}


@pytest.mark.parametrize("name", list(_LAWS))
@pytest.mark.parametrize("seed", [0, 1])
def test_batch_step_equals_control_step_robot_by_robot(name, seed):
    law = _LAWS[name]
    rng = np.random.default_rng(seed)
    N, dt = 64, 0.01
    pose = np.vstack([rng.uniform(-2, 2, N), rng.uniform(-2, 2, N), rng.uniform(-7, 7, N)])
    ref = np.vstack(
        [
            pose[0] + rng.uniform(-1, 1, N),
            pose[1] + rng.uniform(-1, 1, N),
            rng.uniform(-7, 7, N),
            rng.uniform(0, 0.7, N),
            rng.uniform(-1, 1, N),
        ]
    )
    W = rng.uniform(-1, 1, size=(law.n_weights, N))
    v, w, Wn, z = batch_step(law, pose, ref, W, dt)
    assert v.shape == w.shape == (N,) and z.shape == (3, N) and Wn.shape == W.shape
    for k in range(N):
        s = control_step(law, tuple(pose[:, k]), tuple(ref[:, k]), tuple(W[:, k]), dt)
        msg = f"seed={seed} law={name} robot={k}"
        _close([v[k], w[k]], [s.v, s.w], msg, rtol=1e-10)
        _close(Wn[:, k], s.W, msg, rtol=1e-10)
        # Headings: compare on the circle (pi vs -pi may differ by rounding of mod).
        _close(z[:2, k], s.z[:2], msg, rtol=1e-12)
        assert abs(math.remainder(z[2, k] - s.z[2], 2 * PI)) < 1e-12, msg


def test_numpy_ops_on_scalars_equal_scalar_ops():
    law = ADPFixedTime(ASYM)
    W = (0.1, -0.2, 0.3, 0.4, -0.5, 0.6)
    for z in [(0.1, -0.2, 0.3), (-0.7, 0.0, -2.0), (0.0, 0.0, 0.0)]:
        a = law(*z, 0.3, 0.2, W, ops=SCALAR)
        b = law(*(np.array([c]) for c in z), 0.3, 0.2, W, ops=NUMPY)
        _close(
            [a.v, a.w, *a.dW], [float(b.v[0]), float(b.w[0]), *(float(d[0]) for d in b.dW)], str(z)
        )


def test_control_step_integrates_weights_by_forward_euler_and_learn_flag():
    law = ADPFixedTime(ASYM)
    pose, ref, W, dt = (
        (0.1, -0.2, 0.3),
        (0.5, 0.1, 0.0, 0.3, 0.2),
        (0.1, -0.2, 0.3, 0.4, -0.5, 0.6),
        0.02,
    )
    z = tracking_error(*pose, *ref[:3])
    out = law(*z, ref[3], ref[4], W)
    s = control_step(law, pose, ref, W, dt)
    assert s.z == z
    assert (s.v, s.w) == (out.v, out.w)
    np.testing.assert_allclose(s.W, np.add(W, dt * np.asarray(out.dW)), rtol=1e-15)
    frozen = control_step(law, pose, ref, W, dt, learn=False)
    assert frozen.W == W and (frozen.v, frozen.w) == (s.v, s.w)


# ------------------------------------------------------------------------- the lateral-offset stall


@pytest.mark.parametrize("gname", list(GAIN_SETS))
@pytest.mark.parametrize("cls", [ADPFixedTime, ADPUUB])
@pytest.mark.parametrize("d", [-1.0, -0.05, 1e-3, 0.3, 2.0])
@pytest.mark.parametrize("v_r", [0.1, 0.3])
def test_pure_lateral_offset_gives_no_adp_feedback(cls, gname, d, v_r):
    """z = (0, d, 0), w_r = 0, W = 0: the ADP command is exactly the feed-forward.

    By hand: with W = 0, u_hat = 0; the robust term is h = (0, h_y, 0);
    -B^+ h = (z_x z_y h_y, z_x h_y)/(1 + z_x^2) = 0 because z_x = 0 (e_y is the
    null direction of B^T, see test_geometry); and the learning signal
    B R^-1 B^T z = (z_x/r1 - z_y z_t/r2, z_x z_t/r2, z_t/r2) vanishes with
    z_x = z_t = 0, so with W = 0 also dW = 0.  The error dynamics (4) then give z' = 0:
    the law stalls.
    """
    law = cls(GAIN_SETS[gname])
    out = law(0.0, d, 0.0, v_r, 0.0, (0.0,) * 6)
    assert out.v == v_r
    assert out.w == 0.0
    assert all(x == 0.0 for x in out.dW)
    # The same through control_step from poses: robot on the x axis, reference d to its left.
    s = control_step(law, (1.0, 2.0, 0.0), (1.0, 2.0 + d, 0.0, v_r, 0.0), (0.0,) * 6, 0.01)
    assert s.v == pytest.approx(v_r, abs=1e-15)
    assert s.w == pytest.approx(0.0, abs=1e-15)
    assert s.W == pytest.approx((0.0,) * 6, abs=1e-15)


@pytest.mark.parametrize("d", [-1.0, -0.05, 0.3, 2.0])
def test_pure_lateral_offset_is_corrected_by_backstepping(d):
    g = BCGains(xi1=3.0, xi2=8.0, xi3=8.0)
    out = Backstepping(g)(0.0, d, 0.0, 0.3, 0.0)
    assert out.w != 0.0
    assert out.w == pytest.approx(8.0 * 0.3 * d, rel=1e-15)  # xi2 v_r z_y, by (31)
    assert math.copysign(1.0, out.w) == math.copysign(1.0, d)  # turns towards the reference
