"""The shortest time in which any controller within a base's limits can reach the reference.

A physical yardstick for settle times: no law can settle (|z| < tol and
staying there) before the robot first reaches |z| < tol, and this module
estimates the earliest such time by direct optimal control.  The robot's
commands are ``steps`` piecewise-constant (v, w) over a free horizon T, the
plant is the exact zero-order-hold unicycle, and the limits are those of
:class:`~adp_service.core.plant.Limits`: ``|v| <= v_max``, ``|w| <= w_max``
and, per wheel, ``|v| + |w| b / 2 <= wheel_max r``.  Acceleration limits are
not modelled (they could only make the time longer).

SLSQP minimises T from each starting guess (typically the trajectories of
real laws from the same start); the best feasible result is returned.  A
local method on a nonconvex problem, so the figure is an estimate from
above of the true minimum: the true minimum is at most this.  Pure
computation, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence

import numpy as np
from numpy.typing import ArrayLike

from .ops import FloatArray
from .plant import DiffDrive, Limits, unicycle_step
from .reference import Trajectory

__all__ = ["min_reach_time", "guess_from_run"]


def guess_from_run(
    t: np.ndarray, u: np.ndarray, T: float, steps: int, limits: Limits | None = None
) -> np.ndarray:
    """A starting point ``[T, v_0..v_{n-1}, w_0..w_{n-1}]`` from a run's inputs ``u`` at times ``t``
    over [0, T]."""
    limits = limits or Limits()
    ts = np.linspace(0.0, T, steps, endpoint=False)
    k = np.clip(np.searchsorted(t, ts, side="right") - 1, 0, len(u) - 1)
    p: FloatArray = np.r_[
        T,
        np.clip(u[k, 0], -limits.v_max, limits.v_max),
        np.clip(u[k, 1], -limits.w_max, limits.w_max),
    ]
    return p


def _final_error(
    P: FloatArray, x0: Sequence[float], ref_at: Callable[[FloatArray], FloatArray], steps: int
) -> FloatArray:
    """Tracking error at the horizon for each row of parameters P (m, 2 steps + 1): (m, 3)."""
    T = P[:, 0]
    v, w = P[:, 1 : steps + 1], P[:, steps + 1 :]
    dt = T / steps
    x = np.full(len(P), float(x0[0]))
    y = np.full(len(P), float(x0[1]))
    th = np.full(len(P), float(x0[2]))
    for i in range(steps):
        x, y, th = unicycle_step(x, y, th, v[:, i], w[:, i], dt)
    r = ref_at(T)
    dx, dy = r[:, 0] - x, r[:, 1] - y
    c, s = np.cos(th), np.sin(th)
    a = r[:, 2] - th
    return np.stack([c * dx + s * dy, -s * dx + c * dy, np.arctan2(np.sin(a), np.cos(a))], axis=1)


def min_reach_time(
    reference: Trajectory,
    x0: Sequence[float],
    guesses: Iterable[ArrayLike],
    limits: Limits | None = None,
    drive: DiffDrive | None = None,
    tol: float = 0.05,
    steps: int = 40,
    max_iter: int = 300,
) -> float | None:
    """Earliest T at which a robot starting at ``x0`` can have |z(T)| <= ``tol``; None if no guess
    converged.

    ``guesses`` are parameter vectors as made by :func:`guess_from_run`.
    """
    from scipy.optimize import minimize

    limits = limits or Limits()
    drive = drive or DiffDrive()

    def ref_at(T: FloatArray) -> FloatArray:
        out = np.empty((len(T), 3))
        for i, t in enumerate(T):
            s = reference.sample(float(t))
            out[i] = (s.x, s.y, s.theta)
        return out

    n = 2 * steps + 1
    h = 1e-6

    def g(p: FloatArray) -> float:
        # terminal constraint, >= 0 when inside the tolerance (with 2 % margin)
        z = _final_error(p[None, :], x0, ref_at, steps)[0]
        return 0.98 * tol * tol - float(z @ z)

    def g_jac(p: FloatArray) -> FloatArray:
        # forward differences, all 2 steps + 1 perturbations in one vectorised pass
        P = np.repeat(p[None, :], n + 1, axis=0)
        P[1:] += np.eye(n) * h
        z = _final_error(P, x0, ref_at, steps)
        f = -np.sum(z * z, axis=1)
        d: FloatArray = (f[1:] - f[0]) / h
        return d

    cons = [{"type": "ineq", "fun": g, "jac": g_jac}]
    if (
        limits.wheel_max is not None
    ):  # wheel_max r - (+-v +- w b/2) >= 0 for each step and sign pair
        rows = []
        for i in range(steps):
            for sv in (1.0, -1.0):
                for sw in (1.0, -1.0):
                    row = np.zeros(n)
                    row[1 + i], row[1 + steps + i] = -sv, -sw * 0.5 * drive.track_width
                    rows.append(row)
        A = np.array(rows)
        cap = limits.wheel_max * drive.wheel_radius
        cons.append({"type": "ineq", "fun": lambda p: cap + A @ p, "jac": lambda p: A})
    bounds = (
        [(0.02, None)]
        + [(-limits.v_max, limits.v_max)] * steps
        + [(-limits.w_max, limits.w_max)] * steps
    )
    obj_jac = np.r_[1.0, np.zeros(n - 1)]
    best = None
    for p0 in guesses:
        res = minimize(
            lambda p: p[0],
            np.asarray(p0, float),
            jac=lambda p: obj_jac,
            method="SLSQP",
            bounds=bounds,
            constraints=cons,
            options={"maxiter": max_iter, "ftol": 1e-7},
        )
        p = res.x
        z = _final_error(p[None, :], x0, ref_at, steps)[0]
        feasible = (
            float(z @ z) <= tol * tol * (1 + 1e-6)
            and np.all(np.abs(p[1 : steps + 1]) <= limits.v_max + 1e-9)
            and np.all(np.abs(p[steps + 1 :]) <= limits.w_max + 1e-9)
            and (limits.wheel_max is None or np.all(cap + A @ p >= -1e-9))
        )
        if feasible and math.isfinite(p[0]) and (best is None or p[0] < best):
            best = float(p[0])
    return best
