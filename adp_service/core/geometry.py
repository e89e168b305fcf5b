"""Tracking error, error dynamics and critic basis of the paper, in closed form.

Everything here is a pure function.  The scalar functions take and return
plain floats (the live loop's fast path); the ``*_matrix`` functions return
numpy arrays and transcribe the paper's matrices literally, for tests and for
readers checking the algebra against equations (3), (5), (14) and (18).

Units: positions in metres, angles in radians, velocities in m/s and rad/s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from .ops import FloatArray, Num

__all__ = [
    "TWO_PI",
    "Error",
    "wrap_angle",
    "sroot",
    "tracking_error",
    "A_matrix",
    "B_matrix",
    "B_pinv",
    "basis",
    "basis_jacobian",
]

TWO_PI = 2.0 * math.pi
ZLike = Sequence[float] | FloatArray
"""A tracking error (z_x, z_y, z_theta) as a sequence of floats or an array of 3."""


class Error(NamedTuple):
    """Tracking error (3) in the robot's body frame.

    Attributes
    ----------
    x, y : float
        Along-track and cross-track position error, metres.
    theta : float
        Heading error ``theta_r - theta`` wrapped to (-pi, pi], radians.
    """

    x: Num
    y: Num
    theta: Num


_new = tuple.__new__  # builds a NamedTuple without its generated __new__ (faster, same object)


def wrap_angle(a: Num) -> Num:
    """Wrap an angle (radians, float or array) to the half-open interval (-pi, pi].

    An angle already in range comes back unchanged (tiny values included);
    ``pi`` maps to ``pi`` and ``-pi`` to ``pi``, so the result is unique.
    Non-finite input gives a non-finite result.
    """
    if isinstance(a, np.ndarray):
        r = math.pi - np.mod(math.pi - a, TWO_PI)
        r = np.where(r <= -math.pi, r + TWO_PI, r)
        return np.where((a > -math.pi) & (a <= math.pi), a, r)
    if -math.pi < a <= math.pi:
        return a
    r = math.pi - (math.pi - a) % TWO_PI
    return r + TWO_PI if r <= -math.pi else r


def sroot(x: Num, p: int, q: int) -> Num:
    """Sign-preserving real power ``sign(x) |x|**(p/q)``.

    For odd positive p and q this is the real branch of ``x**(p/q)`` that the
    paper writes as ``z^(p/q)``; Python's ``(-8.0)**(1/3)`` would be complex.
    Works on floats and numpy arrays; ``sroot(0) == 0``.
    """
    e = p / q
    if isinstance(x, np.ndarray):
        return np.sign(x) * np.abs(x) ** e
    return math.copysign(abs(x) ** e, x) if x != 0.0 else 0.0


def tracking_error(x: Num, y: Num, theta: Num, x_r: Num, y_r: Num, theta_r: Num) -> Error:
    """Tracking error (3): the reference pose seen from the robot's body frame.

    Parameters
    ----------
    x, y, theta : float or array
        Robot pose: metres, metres, radians.
    x_r, y_r, theta_r : float or array
        Reference pose, same units.

    Returns
    -------
    Error
        ``(z_x, z_y, z_theta)`` with ``z_theta`` wrapped to (-pi, pi].
    """
    if type(theta) is float and type(theta_r) is float:  # the live loop's fast path
        c, s = math.cos(theta), math.sin(theta)
        dx, dy = x_r - x, y_r - y
        a = theta_r - theta
        if not -math.pi < a <= math.pi:
            a = wrap_angle(a)
        return _new(Error, (c * dx + s * dy, -s * dx + c * dy, a))
    if isinstance(theta, np.ndarray) or isinstance(theta_r, np.ndarray):
        c, s = np.cos(theta), np.sin(theta)
    else:
        c, s = math.cos(theta), math.sin(theta)
    dx, dy = x_r - x, y_r - y
    return Error(c * dx + s * dy, -s * dx + c * dy, wrap_angle(theta_r - theta))


def A_matrix(z: ZLike, v_r: float, w_r: float) -> FloatArray:
    """Drift term A(z) of the error system (5b), a 3-vector."""
    zx, zy, zt = z
    return np.array([w_r * zy, v_r * math.sin(zt) - w_r * zx, 0.0])


def B_matrix(z: ZLike) -> FloatArray:
    """Input matrix B(z) of the error system (5c), 3 x 2."""
    zx, zy, _ = z
    return np.array([[-1.0, zy], [0.0, -zx], [0.0, -1.0]])


def B_pinv(z: ZLike) -> FloatArray:
    """Closed-form Moore-Penrose pseudo-inverse of B(z), 2 x 3.

    ``B^+ = 1/(1+z_x^2) [[-(1+z_x^2), -z_x z_y, -z_y], [0, -z_x, -1]]``.
    B has full column rank for every z, so ``B^+ B = I_2`` always, while
    ``B B^+`` is a rank-2 projection (never the identity the proof assumes).
    """
    zx, zy, _ = z
    d = 1.0 + zx * zx
    return np.array([[-1.0, -zx * zy / d, -zy / d], [0.0, -zx / d, -1.0 / d]])


def basis(z: ZLike) -> FloatArray:
    """Critic basis phi(z) of (14), l = 6: [zx^2, zy^2, zt^2, zx zy, zy zt, zx zt]."""
    zx, zy, zt = z
    return np.array([zx * zx, zy * zy, zt * zt, zx * zy, zy * zt, zx * zt])


def basis_jacobian(z: ZLike) -> FloatArray:
    """Jacobian d phi / d z of the basis, 6 x 3 (its transpose is the paper's nabla phi^T)."""
    zx, zy, zt = z
    return np.array(
        [
            [2 * zx, 0.0, 0.0],
            [0.0, 2 * zy, 0.0],
            [0.0, 0.0, 2 * zt],
            [zy, zx, 0.0],
            [0.0, zt, zy],
            [zt, 0.0, zx],
        ]
    )
