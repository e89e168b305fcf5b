"""The three tracking laws behind one small interface.

A law is a frozen object built from its gains.  Calling it is a pure function
of the tracking error, the reference velocities and the critic weights::

    out = law(zx, zy, zt, v_r, w_r, W)        # -> LawOutput(v, w, dW)

``v, w`` is the full input u = u_f + u_o (m/s, rad/s) and ``dW`` the time
derivative of the critic weights (empty for backstepping).  Integrating the
weights, saturating the input and timing the loop are the caller's business
(see :mod:`adp_service.core.step`).

The arithmetic is written out by hand from the paper's matrices, with no
numpy in the scalar path, so that one control step costs a few microseconds
in CPython.  The same code runs element-wise on numpy arrays (``ops=NUMPY``),
which is the batch step over many robots.  :mod:`adp_service.core.matrix_form`
transcribes the same laws with literal matrices; the tests hold the two equal.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Protocol

from .gains import ADPGains, BCGains, NHGains
from .ops import NUMPY, SCALAR, Num, Ops, Weights

__all__ = [
    "Probe",
    "LawOutput",
    "Ops",
    "SCALAR",
    "NUMPY",
    "Law",
    "ADPFixedTime",
    "ADPUUB",
    "Backstepping",
    "FeedForward",
    "ADPFixedTimeNH",
    "LAW_NAMES",
    "VARIANT",
    "make_law",
]


class LawOutput(NamedTuple):
    """What a law returns: full input and weight derivative.

    Attributes
    ----------
    v : float or array
        Linear velocity command, m/s.
    w : float or array
        Angular velocity command, rad/s.
    dW : tuple
        Time derivative of each critic weight, 1/s (empty for laws without a critic).
    """

    v: Num
    w: Num
    dW: tuple[Num, ...]


_new = tuple.__new__  # builds a NamedTuple without its generated __new__ (faster, same object)


class Probe:
    """A probing signal for persistent excitation: sums of sinusoids added to v and w.

    ``probe(t) = (a_v sum_k sin(f_k t), a_w sum_k sin(g_k t))`` for ``t < until``
    (s), zero after; amplitudes in m/s and rad/s, frequencies in rad/s.  Pure.
    """

    __slots__ = ("amp", "freqs_v", "freqs_w", "until")

    def __init__(
        self,
        amp: tuple[float, float],
        freqs_v: tuple[float, ...],
        freqs_w: tuple[float, ...],
        until: float,
    ) -> None:
        self.amp, self.freqs_v, self.freqs_w, self.until = amp, freqs_v, freqs_w, until

    @classmethod
    def from_gains(cls, g: ADPGains) -> Probe | None:
        """The probe the gains ask for, or None when both amplitudes are zero."""
        if g.probe_amp[0] == 0.0 and g.probe_amp[1] == 0.0:
            return None
        return cls(g.probe_amp, g.probe_freqs_v, g.probe_freqs_w, g.probe_until)

    def __call__(self, t: float) -> tuple[float, float]:
        if not t < self.until:
            return 0.0, 0.0
        sin = math.sin
        return (
            self.amp[0] * sum([sin(f * t) for f in self.freqs_v]),
            self.amp[1] * sum([sin(f * t) for f in self.freqs_w]),
        )

    def __repr__(self) -> str:
        return f"Probe({self.amp!r}, {self.freqs_v!r}, {self.freqs_w!r}, {self.until!r})"


class Law(Protocol):
    """The common interface of every tracking law."""

    name: str
    n_weights: int
    probe: Probe | None
    """Probing signal the step adds to the command when it knows the time (None: none)."""

    def initial_weights(self) -> tuple[float, ...]:
        """Initial critic weights (empty for laws without a critic)."""
        ...

    def __call__(
        self, zx: Num, zy: Num, zt: Num, v_r: Num, w_r: Num, W: Weights, ops: Ops = SCALAR
    ) -> LawOutput:
        """Input and weight derivative for error z, reference velocities and weights W."""
        ...


class _ADP:
    """Shared body of (16)-(18) and (32)-(33); ``fixed_time`` selects the variant."""

    n_weights = 6
    fixed_time: bool
    name: str

    def __init__(self, gains: ADPGains) -> None:
        self.gains = gains
        self._ir1 = 1.0 / gains.R[0]
        self._ir2 = 1.0 / gains.R[1]
        self._lam = gains.lam
        self._mu = gains.mu
        self._alpha = gains.alpha
        self._beta = gains.beta
        self._irho = 1.0 / gains.rho
        self._e = gains.p / gains.q
        self._G = gains.Gamma
        self._k1 = gains.k1
        self._k2 = gains.k2
        self._norm_cube = gains.cube == "norm"
        self._hjb = gains.critic != "paper"
        self._vi = gains.critic == "hjb_vi"
        self._ls = gains.critic == "ls_vi"
        self.n_weights = 6 + LS_STATE if self._ls else 6
        self._ls_rate, self._ls_forget = gains.ls_rate, gains.ls_forget
        self._ls_nu, self._ls_reg = gains.ls_nu, gains.ls_reg
        self._a = gains.vi_rate if self._vi else gains.critic_rate
        self._nu = gains.vi_nu if self._vi else gains.critic_nu
        self._Q = gains.Q
        self._R = gains.R
        self.probe = Probe.from_gains(gains)

    def initial_weights(self) -> tuple[float, ...]:
        """W0, and for the "ls_vi" critic its data moments after it, zero."""
        return tuple(self.gains.W0) + (0.0,) * (self.n_weights - 6)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.gains!r})"

    def __call__(
        self, zx: Num, zy: Num, zt: Num, v_r: Num, w_r: Num, W: Weights, ops: Ops = SCALAR
    ) -> LawOutput:
        W0, W1, W2, W3, W4, W5 = W[:6]
        ir1, ir2 = self._ir1, self._ir2
        # Critic gradient g = nabla phi^T W (3-vector), then u_hat = -1/2 R^-1 B^T g  (16).
        gx = 2.0 * zx * W0 + zy * W3 + zt * W5
        gy = 2.0 * zy * W1 + zx * W3 + zt * W4
        gt = 2.0 * zt * W2 + zy * W4 + zx * W5
        v_hat = 0.5 * ir1 * gx  # B^T g = (-gx, zy gx - zx gy - gt)
        w_hat = -0.5 * ir2 * (zy * gx - zx * gy - gt)
        # Robust term h = lam tanh(z/rho) + mu z + (alpha z^(p/q) + beta z^3 | alpha z).
        lam, mu, al, irho = self._lam, self._mu, self._alpha, self._irho
        tanh = ops.tanh
        if self.fixed_time:
            sr, e, be = ops.sroot, self._e, self._beta
            h0 = lam[0] * tanh(zx * irho) + mu[0] * zx + al[0] * sr(zx, e) + be[0] * zx * zx * zx
            h1 = lam[1] * tanh(zy * irho) + mu[1] * zy + al[1] * sr(zy, e) + be[1] * zy * zy * zy
            h2 = lam[2] * tanh(zt * irho) + mu[2] * zt + al[2] * sr(zt, e) + be[2] * zt * zt * zt
        else:
            h0 = lam[0] * tanh(zx * irho) + (mu[0] + al[0]) * zx
            h1 = lam[1] * tanh(zy * irho) + (mu[1] + al[1]) * zy
            h2 = lam[2] * tanh(zt * irho) + (mu[2] + al[2]) * zt
        # u_o = u_hat - B^+ h with the closed-form B^+ (see geometry.B_pinv).
        d = 1.0 / (1.0 + zx * zx)
        v = v_r * ops.cos(zt) + v_hat + h0 + (zx * zy * h1 + zy * h2) * d
        w = w_r + w_hat + (zx * h1 + h2) * d
        if self._hjb:
            dW_hjb = self._hjb_update(zx, zy, zt, v_r, w_r, W, v_hat, w_hat, ops)
            return _new(LawOutput, (v, w, dW_hjb))
        # Weight update: s = B R^-1 B^T z = (zx/r1 - zy zt/r2, zx zt/r2, zt/r2), e = dphi s.
        s0 = zx * ir1 - zy * zt * ir2
        s1 = zx * zt * ir2
        s2 = zt * ir2
        G, k1, k2 = self._G, self._k1, self._k2
        e0 = zx * s0
        e1 = zy * s1
        e2 = zt * s2  # the factor 2 of 2 z_i cancels the 1/2 of (17)
        e3 = 0.5 * (zy * s0 + zx * s1)
        e4 = 0.5 * (zt * s1 + zy * s2)
        e5 = 0.5 * (zt * s0 + zx * s2)
        if not self.fixed_time or self._norm_cube:
            # (32): G (e - k1 W); (17) as printed, W W^T W = |W|^2 W: G (e - (k1 + k2 |W|^2) W)
            c = (
                k1 + k2 * (W0 * W0 + W1 * W1 + W2 * W2 + W3 * W3 + W4 * W4 + W5 * W5)
                if self.fixed_time
                else k1
            )
            dW = (
                G[0] * (e0 - c * W0),
                G[1] * (e1 - c * W1),
                G[2] * (e2 - c * W2),
                G[3] * (e3 - c * W3),
                G[4] * (e4 - c * W4),
                G[5] * (e5 - c * W5),
            )
        else:  # (17) as the appendix uses it: element-wise W_i^3
            dW = (
                G[0] * (e0 - (k1 + k2 * W0 * W0) * W0),
                G[1] * (e1 - (k1 + k2 * W1 * W1) * W1),
                G[2] * (e2 - (k1 + k2 * W2 * W2) * W2),
                G[3] * (e3 - (k1 + k2 * W3 * W3) * W3),
                G[4] * (e4 - (k1 + k2 * W4 * W4) * W4),
                G[5] * (e5 - (k1 + k2 * W5 * W5) * W5),
            )
        return _new(LawOutput, (v, w, dW))

    def _hjb_update(
        self,
        zx: Num,
        zy: Num,
        zt: Num,
        v_r: Num,
        w_r: Num,
        W: Weights,
        v_hat: Num,
        w_hat: Num,
        ops: Ops,
    ) -> tuple[Num, ...]:
        """Critic "hjb": normalised gradient descent on the HJB residual (Vamvoudakis-Lewis 2010).

        With the critic's greedy input u_hat = (v_hat, w_hat) of (16), the
        error system (5) moves at ``zdot = A(z) + B(z) u_hat``; ``sigma = dphi
        zdot`` and the HJB residual ``e = sigma^T W + z^T Q z + u_hat^T R u_hat``
        (zero for the optimal value).  ``W' = -a sigma e / (nu + sigma^T sigma)^2``
        is the gradient of ``e^2 / 2`` (u_hat minimises the Hamiltonian, so
        ``de/dW = sigma``), normalised.  It does not see the input applied,
        which only chooses the states the critic learns from: at W = 0 on a
        line ``sigma_5 e = v_r z_theta sin(z_theta) z^T Q z >= 0`` whatever
        the probe, so W5 starts downhill (README, "Why it falls short").
        """
        W0, W1, W2, W3, W4, W5 = W[:6]
        dx = w_r * zy - v_hat + zy * w_hat
        dy = v_r * ops.sin(zt) - w_r * zx - zx * w_hat
        dt = -w_hat
        s0 = 2.0 * zx * dx
        s1 = 2.0 * zy * dy
        s2 = 2.0 * zt * dt
        s3 = zy * dx + zx * dy
        s4 = zt * dy + zy * dt
        s5 = zt * dx + zx * dt
        Q, R = self._Q, self._R
        e = (
            s0 * W0
            + s1 * W1
            + s2 * W2
            + s3 * W3
            + s4 * W4
            + s5 * W5
            + Q[0] * zx * zx
            + Q[1] * zy * zy
            + Q[2] * zt * zt
            + R[0] * v_hat * v_hat
            + R[1] * w_hat * w_hat
        )
        if self._ls:
            return self._ls_update(zx, zy, zt, e, W)
        if self._vi:  # "hjb_vi": W' = a phi e / (nu + |phi|^2)
            p0, p1, p2, p3, p4, p5 = zx * zx, zy * zy, zt * zt, zx * zy, zy * zt, zx * zt
            c = self._a * e / (self._nu + p0 * p0 + p1 * p1 + p2 * p2 + p3 * p3 + p4 * p4 + p5 * p5)
            return (c * p0, c * p1, c * p2, c * p3, c * p4, c * p5)
        m = self._nu + s0 * s0 + s1 * s1 + s2 * s2 + s3 * s3 + s4 * s4 + s5 * s5
        c = -self._a * e / (m * m)
        return (c * s0, c * s1, c * s2, c * s3, c * s4, c * s5)

    def _ls_update(self, zx: Num, zy: Num, zt: Num, e: Num, W: Weights) -> tuple[Num, ...]:
        """Critic "ls_vi": least-squares value iteration on the HJB residual.

        ``W`` carries, after the six critic weights, the data moments of the
        recent states: ``M`` (the 21 entries i <= j of the 6 x 6 matrix) and
        ``c`` (6), exponentially forgotten averages (rate f) of the normalised
        ``phi phi^T / |phi|^2`` and ``phi e / |phi|^2``, all gated by
        ``g = |phi|^2 / (nu + |phi|^2)`` (learning, and forgetting, stop once
        the states are too small to say anything)::

            M' = f g (phi phi^T / |phi|^2 - M),   c' = f g (phi e / |phi|^2 - c),
            W' = a g (M + delta I)^-1 c,          delta = reg trace(M)

        ``(M + delta I)^-1 c`` is the least-squares fit, over the recent states,
        of the residual ``e(z) = z^T E z`` in the basis: the coefficients of
        ``E``.  Near z = 0, ``E`` is the Riccati operator ``A^T P + P A - P B
        R^-1 B^T P + Q`` at ``z^T P z = phi^T W``, so ``W' = a E`` is the Riccati
        differential equation in the basis (time scaled by a), which climbs
        from ``W = 0`` to the stabilising solution at the rate of the
        closed-loop LQR poles, whatever the states, once they excite all six
        directions (the probing).  No stabilising initial policy is needed,
        the policy applied only chooses the states, and the model (5) gives
        the residual (it is model-based, as are "hjb" and "hjb_vi").
        """
        p = (zx * zx, zy * zy, zt * zt, zx * zy, zy * zt, zx * zt)
        pp = p[0] * p[0] + p[1] * p[1] + p[2] * p[2] + p[3] * p[3] + p[4] * p[4] + p[5] * p[5]
        g = pp / (self._ls_nu + pp)  # 1 while the states excite, 0 once they are ~ sqrt(nu)
        fg = self._ls_forget * g
        inv = fg / (pp + 1e-300)
        dM = []
        k = 6
        for i in range(6):
            fpi = inv * p[i]
            for j in range(i, 6):
                dM.append(fpi * p[j] - fg * W[k])
                k += 1
        c = W[6 + _LS_TRI : 6 + LS_STATE]
        dc = [inv * p[i] * e - fg * c[i] for i in range(6)]
        x = _spd_solve(W[6 : 6 + _LS_TRI], c, self._ls_reg)
        a = self._ls_rate * g
        return tuple([a * xi for xi in x] + dM + dc)


_LS_TRI = 21
LS_STATE = _LS_TRI + 6
"""Entries the "ls_vi" critic carries after its six weights: ``M`` (i <= j) and ``c``."""


def _spd_solve(m: Any, c: Any, reg: float) -> list[Num]:
    """``(M + delta I)^-1 c`` for a symmetric M given by its 21 entries i <= j, row by row.

    ``delta = reg trace(M)`` (plus 1e-300 so that ``M = 0, c = 0`` gives 0).
    Gaussian elimination without pivoting, fine for a positive semidefinite
    M with the ridge; + - * / only, so it runs on floats and element-wise on
    arrays (one system per robot).
    """
    a: list[list[Num]] = [[0.0] * 6 for _ in range(6)]
    k = 0
    for i in range(6):
        for j in range(i, 6):
            a[i][j] = a[j][i] = m[k]
            k += 1
    delta = reg * (a[0][0] + a[1][1] + a[2][2] + a[3][3] + a[4][4] + a[5][5]) + 1e-300
    for i in range(6):
        a[i][i] = a[i][i] + delta
    b = [c[i] for i in range(6)]
    for k in range(6):
        piv = 1.0 / a[k][k]
        for i in range(k + 1, 6):
            lik = a[i][k] * piv
            row_i, row_k = a[i], a[k]
            for j in range(k + 1, 6):
                row_i[j] = row_i[j] - lik * row_k[j]
            b[i] = b[i] - lik * b[k]
    x: list[Num] = [0.0] * 6
    for i in range(5, -1, -1):
        acc = b[i]
        for j in range(i + 1, 6):
            acc = acc - a[i][j] * x[j]
        x[i] = acc / a[i][i]
    return x


class ADPFixedTime(_ADP):
    """The proposed ADP fixed-time law: update (17), input (18)."""

    name = "adp_fxt"
    fixed_time = True


class ADPUUB(_ADP):
    """The ADP-UUB baseline: update (32) (no k2 term), input (33) (alpha z, no beta)."""

    name = "adp_uub"
    fixed_time = False


class ADPFixedTimeNH:
    """Variant ``adp_fxt_nh``: the proposed law (17)-(18) with its turn bounded, plus a nonholonomic
    completion.

    Not the paper's law, and never used in its place.  Three things stop the
    faithful law on a saturated base (docs/variant.md derives each):

    * it applies its robust term through B^+, and ``B B^+`` projects out the
      direction n = (0, 1, -z_x) that B cannot reach, so a pure lateral
      offset gets no feedback at all;
    * its angular feedback ``w_o = (z_x h_y + h_theta) / (1 + z_x^2)`` carries
      ``beta z_y^3`` times a small ``z_x``: thousands of rad/s whose sign,
      after saturation, is the sign of that small ``z_x``;
    * (of the completion) a lateral term linear in ``z_y`` asks, beyond
      ``|z_y| = ktheta / ky``, for more turn than any heading balances, and
      the robot turns past the path to ``z_theta = pi`` and reverses.

    The variant keeps Kanayama's completion of ``V = (z_x^2 + z_y^2)/2 + (1 - cos z_theta)/ky``
    (it cancels the drift term ``z_y v_r sin z_theta`` that B^+ loses), with
    the lateral term bounded so the approach angle stays below pi/2, and
    bounds the faithful turn smoothly::

        v = v_faithful + kx z_x
        w = w_r + w_bound tanh(w_o / w_bound) + v_r ktheta (sin z_theta + tanh(ky z_y / ktheta))

    The critic, its update (17) and the fixed-time terms are unchanged.  Near
    the path both tanh are the identity to third order: the variant is the
    faithful law plus Kanayama's ``kx z_x`` and ``v_r (ky z_y + ktheta sin z_theta)``.
    """

    name = "adp_fxt_nh"
    n_weights = 6

    def __init__(self, gains: ADPGains, nh: NHGains | None = None) -> None:
        self.gains = gains
        self.nh = nh or NHGains()
        self._base = ADPFixedTime(gains)
        self.n_weights = self._base.n_weights
        self.probe = self._base.probe
        self._kx = self.nh.kx
        self._kt = self.nh.ktheta
        self._ky_kt = self.nh.ky / self.nh.ktheta
        self._c = self.nh.w_bound
        self._ic = 1.0 / self.nh.w_bound

    def initial_weights(self) -> tuple[float, ...]:
        return self._base.initial_weights()

    def __repr__(self) -> str:
        return f"ADPFixedTimeNH({self.gains!r}, {self.nh!r})"

    def __call__(
        self, zx: Num, zy: Num, zt: Num, v_r: Num, w_r: Num, W: Weights, ops: Ops = SCALAR
    ) -> LawOutput:
        v, w, dW = self._base(zx, zy, zt, v_r, w_r, W, ops)
        w_o = self._c * ops.tanh((w - w_r) * self._ic)
        nh = v_r * self._kt * (ops.sin(zt) + ops.tanh(self._ky_kt * zy))
        return _new(LawOutput, (v + self._kx * zx, w_r + w_o + nh, dW))


class Backstepping:
    """Kanayama-style backstepping baseline BC (31)."""

    name = "bc"
    n_weights = 0
    probe: Probe | None = None

    def __init__(self, gains: BCGains) -> None:
        self.gains = gains
        self._xi = (gains.xi1, gains.xi2, gains.xi3)

    def initial_weights(self) -> tuple[float, ...]:
        return ()

    def __repr__(self) -> str:
        return f"Backstepping({self.gains!r})"

    def __call__(
        self, zx: Num, zy: Num, zt: Num, v_r: Num, w_r: Num, W: Weights = (), ops: Ops = SCALAR
    ) -> LawOutput:
        xi1, xi2, xi3 = self._xi
        return _new(
            LawOutput,
            (
                xi1 * zx + v_r * ops.cos(zt),
                w_r + xi2 * v_r * zy + xi3 * v_r * ops.sin(zt),
                (),
            ),
        )


class FeedForward:
    """Feed-forward only, u = u_f = (v_r cos z_theta, w_r): the open-loop reference.

    Not a controller anyone should run; it keeps a robot that starts on the
    reference on it, and stalls from any other start, which makes it a
    useful known-bad case for tests and studies.
    """

    name = "feedforward"
    n_weights = 0
    probe: Probe | None = None

    def initial_weights(self) -> tuple[float, ...]:
        return ()

    def __call__(
        self, zx: Num, zy: Num, zt: Num, v_r: Num, w_r: Num, W: Weights = (), ops: Ops = SCALAR
    ) -> LawOutput:
        return _new(LawOutput, (v_r * ops.cos(zt), w_r + 0.0 * zt, ()))


LAW_NAMES = ("bc", "adp_uub", "adp_fxt")
"""The paper's three controllers, in the order its tables list them."""
VARIANT = "adp_fxt_nh"
"""The named variant of the proposed law (docs/variant.md)."""


def make_law(name: str, adp: ADPGains, bc: BCGains, nh: NHGains | None = None) -> Law:
    """Build a law by name: ``bc``, ``adp_uub``, ``adp_fxt``, ``adp_fxt_nh`` or ``feedforward``."""
    if name == "adp_fxt":
        return ADPFixedTime(adp)
    if name == VARIANT:
        return ADPFixedTimeNH(adp, nh)
    if name == "adp_uub":
        return ADPUUB(adp)
    if name == "bc":
        return Backstepping(bc)
    if name == "feedforward":
        return FeedForward()
    raise ValueError(
        f"unknown controller {name!r}; expected one of {', '.join(LAW_NAMES)}, {VARIANT}, "
        "feedforward"
    )
