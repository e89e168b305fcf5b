"""The benchmark of truth for the critic: the linearised error system, its LQR solution, W*.

The critic's basis (14) is exactly quadratic, so near the reference, where the
error system (5) is linear, the optimal value of the cost (9) is ``z^T P z``
with P the stabilising solution of the algebraic Riccati equation, and the
weights a critic should learn are::

    W* = (P11, P22, P33, 2 P12, 2 P23, 2 P13)      (the basis order of docs/paper.md, (14))

Linearised about ``z = 0, u_o = 0`` for constant ``v_r, w_r``::

    z' = A z + B u_o,  A = [[0, w_r, 0], [-w_r, 0, v_r], [0, 0, 0]],  B = [[-1, 0], [0, 0], [0, -1]]

(the feed-forward ``u_f = (v_r cos z_theta, w_r)`` is already inside (5)).
B cannot push z_y: the lateral error is reachable only through the drift,
``v_r z_theta`` or ``-w_r z_x``.  The pair is controllable for every
reference that moves (``v_r != 0`` or ``w_r != 0``: on a straight segment
``A B`` supplies the z_y column); for a reference standing still
(``v_r = w_r = 0``) the lateral mode is an uncontrollable eigenvalue at 0,
the pair is not stabilisable and :func:`lqr_benchmark` raises
:class:`NotStabilisable`.

Also here: the Hamilton-Jacobi-Bellman residual of a set of critic weights
on the nonlinear error system, and the cost of the policy a critic implies.
Pure computation, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from .geometry import ZLike, basis_jacobian
from .ops import FloatArray

__all__ = [
    "NotStabilisable",
    "LQRSolution",
    "linearise",
    "error_dynamics",
    "lqr_benchmark",
    "w_star",
    "critic_input",
    "hjb_residual",
    "relative_hjb_residual",
    "residual_states",
    "policy_cost",
]


class NotStabilisable(ValueError):
    """The linearised pair (A, B) has an unstable or marginal mode no input reaches."""


class LQRSolution(NamedTuple):
    """The LQR problem of the linearised error system and its solution.

    Attributes
    ----------
    v_r, w_r : float
        The reference velocities it was linearised for, m/s and rad/s.
    A : array (3, 3)
        Jacobian of the drift ``A(z)`` of (5) at z = 0, 1/s.
    B : array (3, 2)
        ``B(0)``.
    Q : array (3, 3)
        Error weight of the cost (9).
    R : array (2, 2)
        Input weight of the cost (9).
    P : array (3, 3)
        Stabilising solution of ``A^T P + P A - P B R^-1 B^T P + Q = 0``.
    K : array (2, 3)
        Optimal gain, ``u_o = -K z`` with ``K = R^-1 B^T P``.
    W_star : array (6,)
        ``(P11, P22, P33, 2 P12, 2 P23, 2 P13)``: the critic weights of ``z^T P z``.
    poles : array (3,) of complex
        Eigenvalues of ``A - B K``, 1/s.
    """

    v_r: float
    w_r: float
    A: FloatArray
    B: FloatArray
    Q: FloatArray
    R: FloatArray
    P: FloatArray
    K: FloatArray
    W_star: FloatArray
    poles: np.ndarray


def error_dynamics(z: ZLike, u_o: ZLike, v_r: float, w_r: float) -> FloatArray:
    """The nonlinear error dynamics (5) of docs/paper.md: ``z' = A(z) + B(z) u_o``, a 3-vector."""
    zx, zy, zt = z
    vo, wo = u_o
    return np.array([w_r * zy - vo + zy * wo, v_r * math.sin(zt) - w_r * zx - zx * wo, -wo])


def linearise(v_r: float, w_r: float) -> tuple[FloatArray, FloatArray]:
    """``(A, B)``: the Jacobians of (5) in z and in u_o at ``z = 0, u_o = 0``."""
    A = np.array([[0.0, w_r, 0.0], [-w_r, 0.0, v_r], [0.0, 0.0, 0.0]])
    B = np.array([[-1.0, 0.0], [0.0, 0.0], [0.0, -1.0]])
    return A, B


def w_star(P: FloatArray) -> FloatArray:
    """Critic weights of ``z^T P z`` in the basis order of (14).

    ``(P11, P22, P33, 2 P12, 2 P23, 2 P13)``.
    """
    return np.array([P[0, 0], P[1, 1], P[2, 2], 2 * P[0, 1], 2 * P[1, 2], 2 * P[0, 2]])


def _uncontrollable_modes(A: FloatArray, B: FloatArray) -> list[complex]:
    """Eigenvalues of A with ``rank [A - s I, B] < n`` (the PBH test)."""
    n = A.shape[0]
    out = []
    for s in np.linalg.eigvals(A):
        M = np.hstack([A - s * np.eye(n), B])
        if np.linalg.matrix_rank(M, tol=1e-9) < n:
            out.append(complex(s))
    return out


def lqr_benchmark(
    v_r: float, w_r: float, Q: Sequence[float] = (10.0, 10.0, 10.0), R: Sequence[float] = (2.0, 2.0)
) -> LQRSolution:
    """Solve the LQR problem of the error system linearised for constant ``v_r, w_r``.

    ``Q`` and ``R`` are the diagonals of the cost (9) (the paper's: 10 I_3 and
    2 I_2).  Raises :class:`NotStabilisable` when a mode with Re(s) >= 0
    cannot be reached by u_o (a reference standing still).
    """
    from scipy.linalg import solve_continuous_are

    A, B = linearise(v_r, w_r)
    bad = [s for s in _uncontrollable_modes(A, B) if s.real >= -1e-12]
    if bad:
        modes = ", ".join(f"{s.real:g}" for s in bad)
        raise NotStabilisable(
            f"the error system linearised for v_r={v_r:g} m/s, w_r={w_r:g} rad/s has the "
            f"uncontrollable mode(s) {modes}: B cannot reach z_y and the drift that would "
            "(v_r z_theta, w_r z_x) is zero; no LQR solution exists"
        )
    Qm, Rm = np.diag(np.asarray(Q, float)), np.diag(np.asarray(R, float))
    P = np.asarray(solve_continuous_are(A, B, Qm, Rm), float)
    P = 0.5 * (P + P.T)
    K = np.linalg.solve(Rm, B.T @ P)
    return LQRSolution(
        float(v_r), float(w_r), A, B, Qm, Rm, P, K, w_star(P), np.linalg.eigvals(A - B @ K)
    )


def critic_input(z: ZLike, W: ZLike, R: ZLike) -> FloatArray:
    """The critic's greedy input (16), ``u_hat = -1/2 R^-1 B(z)^T dphi(z)^T W`` (2-vector)."""
    zx, zy, _ = z
    B = np.array([[-1.0, zy], [0.0, -zx], [0.0, -1.0]])
    g = basis_jacobian(z).T @ np.asarray(W, float)
    out: FloatArray = -0.5 * (B.T @ g) / np.asarray(R, float)
    return out


def hjb_residual(
    W: ZLike, z: ZLike, v_r: float, w_r: float, Q: Sequence[float], R: Sequence[float]
) -> float:
    """HJB residual of the critic ``phi^T W`` at z on the nonlinear system (5).

    ``e = dphi(z) (A(z) + B(z) u_hat)  . W + z^T Q z + u_hat^T R u_hat`` with
    ``u_hat`` the critic's greedy input: zero for the optimal value function.
    """
    u = critic_input(z, W, R)
    zdot = error_dynamics(z, u, v_r, w_r)
    sigma = basis_jacobian(z) @ zdot
    zq = float(np.dot(np.asarray(Q, float), np.square(z)))
    return float(sigma @ np.asarray(W, float)) + zq + float(np.dot(np.asarray(R, float), u * u))


def residual_states(radius: float = 0.05) -> FloatArray:
    """26 error states on the cube's faces, edges and corners scaled to ``radius`` (m, m, rad)."""
    pts = [np.array(p, float) for p in np.ndindex(3, 3, 3) if p != (1, 1, 1)]
    d = np.array([p - 1.0 for p in pts])
    out: FloatArray = radius * d / np.linalg.norm(d, axis=1)[:, None]
    return out


def relative_hjb_residual(
    W: Sequence[float],
    v_r: float,
    w_r: float,
    Q: Sequence[float],
    R: Sequence[float],
    radius: float = 0.05,
) -> float:
    """RMS HJB residual over :func:`residual_states` relative to the RMS of ``z^T Q z`` there.

    1 for ``W = 0`` (the residual is then the cost rate itself); small, and
    shrinking with ``radius``, for the weights of the optimal value function.
    """
    Z = residual_states(radius)
    e = np.array([hjb_residual(W, z, v_r, w_r, Q, R) for z in Z])
    q = np.array([float(np.dot(np.asarray(Q, float), z * z)) for z in Z])
    return float(np.sqrt(np.mean(e * e)) / np.sqrt(np.mean(q * q)))


def policy_cost(
    policy: str,
    z0: Sequence[float],
    v_r: float,
    w_r: float,
    Q: Sequence[float],
    R: Sequence[float],
    *,
    W: Sequence[float] | None = None,
    K: FloatArray | None = None,
    horizon: float = 30.0,
) -> float:
    """Cost (9) over ``horizon`` s of a frozen policy on the nonlinear error system (5) from ``z0``.

    ``policy="critic"``: ``u_o = u_hat(z; W)`` (16), the input the weights W
    imply; ``policy="lqr"``: ``u_o = -K z``.  No saturation, constant
    ``v_r, w_r``; integrated with LSODA (rtol 1e-9).
    """
    from scipy.integrate import solve_ivp

    Qa, Ra = np.asarray(Q, float), np.asarray(R, float)
    if policy == "critic":
        if W is None:
            raise ValueError("policy 'critic' needs W")
        Wa = np.asarray(W, float)

        def u_of(z: FloatArray) -> FloatArray:
            return critic_input(z, Wa, Ra)
    elif policy == "lqr":
        if K is None:
            raise ValueError("policy 'lqr' needs K")
        Ka = K

        def u_of(z: FloatArray) -> FloatArray:
            out: FloatArray = -(Ka @ z)
            return out
    else:
        raise ValueError(f"unknown policy {policy!r}; expected 'critic' or 'lqr'")

    def rhs(t: float, s: FloatArray) -> FloatArray:
        z = s[:3]
        u = u_of(z)
        out = np.empty(4)
        out[:3] = error_dynamics(z, u, v_r, w_r)
        out[3] = float(Qa @ (z * z) + Ra @ (u * u))
        return out

    sol = solve_ivp(
        rhs,
        (0.0, horizon),
        np.r_[np.asarray(z0, float), 0.0],
        method="LSODA",
        rtol=1e-9,
        atol=1e-12,
    )
    if sol.status < 0 or not np.all(np.isfinite(sol.y[:, -1])):
        return math.inf
    return float(sol.y[3, -1])
