"""The laws transcribed literally with numpy matrices, equation by equation.

This is the readable version and the test oracle for :mod:`.laws`: each line
is one of the paper's formulas, with the matrices built in full.  It is about
ten times slower than the hand-expanded scalar code on these tiny matrices,
which ``bench/control_step.py`` prints as its baseline.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from .gains import ADPGains, BCGains
from .geometry import B_matrix, B_pinv, basis_jacobian
from .ops import FloatArray

__all__ = ["adp_matrix", "bc_matrix"]


def adp_matrix(
    gains: ADPGains, z: ArrayLike, v_r: float, w_r: float, W: ArrayLike, *, fixed_time: bool = True
) -> tuple[FloatArray, FloatArray]:
    """ADP fixed-time (17)-(18), or ADP-UUB (32)-(33) with ``fixed_time=False``.

    Returns ``(u, dW)``: the full input [v, w] and the weight derivative, as arrays.
    """
    z = np.asarray(z, dtype=float)
    W = np.asarray(W, dtype=float)
    R_inv = np.diag(1.0 / np.asarray(gains.R))
    lam, mu, alpha, beta = (np.diag(g) for g in (gains.lam, gains.mu, gains.alpha, gains.beta))
    Gamma = np.diag(gains.Gamma)
    B = B_matrix(z)
    dphi = basis_jacobian(z)  # l x 3
    u_hat = -0.5 * R_inv @ B.T @ dphi.T @ W  # (16)
    if fixed_time:
        zpq = np.sign(z) * np.abs(z) ** (gains.p / gains.q)
        h = lam @ np.tanh(z / gains.rho) + mu @ z + alpha @ zpq + beta @ z**3  # (18)
    else:
        h = lam @ np.tanh(z / gains.rho) + mu @ z + alpha @ z  # (33)
    u_o = u_hat - B_pinv(z) @ h
    u_f = np.array([v_r * np.cos(z[2]), w_r])
    learn = 0.5 * dphi @ B @ R_inv @ B.T @ z
    if not fixed_time:
        dW = Gamma @ (learn - gains.k1 * W)  # (32)
    elif gains.cube == "norm":
        dW = Gamma @ (learn - gains.k1 * W - gains.k2 * W * (W @ W))  # (17) as printed
    else:
        dW = Gamma @ (learn - gains.k1 * W - gains.k2 * W**3)  # (17) element-wise
    return u_f + u_o, dW


def bc_matrix(gains: BCGains, z: Sequence[float], v_r: float, w_r: float) -> FloatArray:
    """Backstepping (31), returning the input [v, w] as an array."""
    zx, zy, zt = z
    return np.array(
        [
            gains.xi1 * zx + v_r * np.cos(zt),
            w_r + gains.xi2 * v_r * zy + gains.xi3 * v_r * np.sin(zt),
        ]
    )
