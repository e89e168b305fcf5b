"""Typed, validated gains of the three control laws.

The structs are frozen msgspec Structs: decode them from TOML or convert them
from dicts with :func:`msgspec.convert` and every bound is checked, with the
error naming the field (``Expected `float` > 0.0 - at `$.adp.lam[2]```).
The paper's gains are diagonal matrices; they are given here as their
diagonals, and positive definiteness is positivity of every entry.
"""

from __future__ import annotations

import sys
from typing import Annotated, Literal

import msgspec

__all__ = [
    "Positive",
    "NonNegative",
    "Finite",
    "Diag2",
    "Diag3",
    "Diag6",
    "ADPGains",
    "BCGains",
    "NHGains",
]

_BIG = 1e12
Finite = Annotated[float, msgspec.Meta(ge=-sys.float_info.max, le=sys.float_info.max)]
"""A float that rejects NaN and infinities."""
Positive = Annotated[float, msgspec.Meta(gt=0.0, le=_BIG)]
"""A strictly positive, finite float (a diagonal entry of a positive definite matrix)."""
NonNegative = Annotated[float, msgspec.Meta(ge=0.0, le=_BIG)]
"""A finite float >= 0 (a gain that 0 switches off)."""
Diag2 = tuple[Positive, Positive]
Diag3 = tuple[Positive, Positive, Positive]
Diag6 = tuple[Positive, Positive, Positive, Positive, Positive, Positive]
OddInt = Annotated[int, msgspec.Meta(ge=1, le=999)]


class ADPGains(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Gains shared by the ADP fixed-time law (17)-(18) and ADP-UUB (32)-(33).

    Attributes
    ----------
    R : (float, float)
        Diagonal of the input weight R (2 x 2; the paper's "2 I_3" is a misprint).
        Used by the law (16) and by the control cost index J_c.
    Q : (float, float, float)
        Diagonal of the error weight Q; used only by the error cost index J_e
        (the law itself never sees Q).
    Gamma : six floats
        Diagonal of the critic learning rate Gamma.
    k1, k2 : float
        Leakage and cubic damping of the weight update (k2 unused by ADP-UUB).
    lam, mu, alpha, beta : three floats each
        Diagonals of the robust, linear, fractional-power and cubic gains of (18).
        ADP-UUB uses lam, mu and alpha (on z, not z^(p/q)); beta only the fixed-time law.
    rho : float
        Width of the tanh term, same units as z.
    p, q : int
        Odd positive integers with p < q; the fractional power is p/q.
    cube : "norm" or "elementwise"
        The k2 term of (17): ``W W^T W = |W|^2 W`` as printed ("norm", default)
        or ``W_i^3`` as the appendix's proof manipulates it ("elementwise").
    W0 : six floats
        Initial critic weights.
    critic : "paper", "hjb", "hjb_vi" or "ls_vi"
        The critic's tuning law: the paper's (17) / (32) ("paper", default), or
        normalised gradient descent on the HJB residual in the manner of
        Vamvoudakis and Lewis (2010) ("hjb", not the paper's):
        ``W' = -a sigma e / (nu + sigma^T sigma)^2`` with ``sigma = dphi (A + B u_hat)``
        and ``e = sigma^T W + z^T Q z + u_hat^T R u_hat`` (Gamma, k1, k2 unused);
        or ("hjb_vi", a named improvement on "hjb") value iteration on the
        same residual, ``W' = a phi e / (nu + phi^T phi)`` with ``a = vi_rate``,
        ``nu = vi_nu``: near z = 0 this is the Riccati differential equation
        seen through the basis, which climbs from W = 0 to the stabilising
        solution (while the probing keeps every direction excited);
        or ("ls_vi", a second named improvement) least-squares value
        iteration: the same residual fitted over the recent states, so that
        ``W'`` is the Riccati differential equation itself (ls_* below).
    critic_rate : float
        ``a`` of the "hjb" critic, 1/s.
    critic_nu : float
        ``nu`` of its normaliser (Vamvoudakis and Lewis: 1).
    vi_rate, vi_nu : float
        ``a`` (1/s) and ``nu`` of the "hjb_vi" critic.
    ls_rate, ls_forget, ls_nu, ls_reg : float
        The "ls_vi" critic (least-squares value iteration, a named
        improvement, see ``laws._ADP._ls_update``): its rate ``a`` (1/s), the
        forgetting rate ``f`` of its data moments (1/s), the normaliser ``nu``
        (below ``|phi|^2 ~ nu`` it stops learning: ``|z|`` of about 2e-3 for
        1e-11) and the relative ridge of its solve.  With it the law carries
        33 weights: the six critic weights, then the moments (zero at start).
    probe_amp : (float, float)
        Amplitude of each sinusoid of the probing signal added to v (m/s) and
        w (rad/s) for persistent excitation; (0, 0), the default, is no probing.
        Applied by the core step when it is given the time (the simulators).
    probe_freqs_v, probe_freqs_w : four floats each
        Angular frequencies of the four probing sinusoids on v and on w, rad/s.
    probe_until : float
        The probing stops at this time, s.
    """

    R: Diag2 = (2.0, 2.0)
    Q: Diag3 = (10.0, 10.0, 10.0)
    Gamma: Diag6 = (2.0,) * 6
    k1: Positive = 0.1
    k2: Positive = 0.1
    lam: Diag3 = (1.0, 1.0, 0.4)
    mu: Diag3 = (1.0, 1.0, 0.4)
    alpha: Diag3 = (1.0, 1.0, 0.4)
    beta: Diag3 = (1e5, 1e5, 1.0)
    rho: Positive = 10.0
    p: OddInt = 17
    q: OddInt = 19
    cube: Literal["norm", "elementwise"] = "norm"
    W0: tuple[Finite, Finite, Finite, Finite, Finite, Finite] = (0.0,) * 6
    critic: Literal["paper", "hjb", "hjb_vi", "ls_vi"] = "paper"
    critic_rate: Positive = 100.0
    critic_nu: Positive = 1.0
    vi_rate: Positive = 1.0
    vi_nu: Positive = 1e-12
    ls_rate: Positive = 0.5
    ls_forget: Positive = 5.0
    ls_nu: Positive = 1e-11
    ls_reg: Positive = 1e-2
    probe_amp: tuple[NonNegative, NonNegative] = (0.0, 0.0)
    probe_freqs_v: tuple[Positive, Positive, Positive, Positive] = (1.0, 2.3, 4.1, 7.3)
    probe_freqs_w: tuple[Positive, Positive, Positive, Positive] = (1.3, 3.1, 5.3, 8.9)
    probe_until: NonNegative = 40.0

    def __post_init__(self) -> None:
        if self.p % 2 == 0 or self.q % 2 == 0:
            raise ValueError(f"p and q must be positive odd integers, got p={self.p}, q={self.q}")
        if not self.p < self.q:
            raise ValueError(f"p must be smaller than q, got p={self.p}, q={self.q}")


class BCGains(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Gains of the backstepping baseline (31); all positive, dimensionless (xi1 in 1/s)."""

    xi1: Positive = 3.0
    xi2: Positive = 8.0
    xi3: Positive = 8.0


class NHGains(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Gains of the variant ``adp_fxt_nh`` (docs/variant.md).

    Attributes
    ----------
    kx : float
        Along-track injection into v: ``kx z_x`` (1/s), Kanayama's ``-kx z_x^2``; 0 switches it off.
    ky : float
        Lateral-error injection into w, ``v_r ktheta tanh(ky z_y / ktheta)``:
        ``ky v_r z_y`` near the path (1/m^2), at most ``ktheta v_r`` far from
        it, so the heading that balances it stays within pi/2 of the path's.
    ktheta : float
        Heading injection into w: ``ktheta v_r sin(z_theta)`` (1/m).  The
        default ``2 sqrt(ky)`` damps the lateral mode on a straight segment
        critically (``s^2 + v_r ktheta s + v_r^2 ky``).
    w_bound : float
        Bound, rad/s, on the faithful law's angular feedback, applied as
        ``w_bound tanh(w_o / w_bound)``: exact near the path, and far from it
        it leaves the nonholonomic terms the authority over the turn
        direction.  About the base's largest turn rate.
    """

    kx: NonNegative = 2.0
    ky: Positive = 100.0
    ktheta: Positive = 20.0
    w_bound: Positive = 3.0
