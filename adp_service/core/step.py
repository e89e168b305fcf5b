"""One control step: tracking error, law, weight update.  Scalar and batched.

This is the function the live controller node, the sampled simulator, the
studies and the benchmarks all call.  It holds no state: the weights go in
and the new weights come out.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from .geometry import Error, tracking_error
from .laws import NUMPY, Law
from .ops import FloatArray, Num

__all__ = ["StepResult", "control_step", "batch_step", "euler"]


def euler(W: tuple[float, ...], dW: tuple[float, ...], dt: float) -> tuple[float, ...]:
    """Forward-Euler step of the weights, ``W + dt dW`` (unrolled for the paper's six)."""
    if len(W) == 6:
        a, b, c, d, e, f = W
        da, db, dc, dd, de, df = dW
        return (a + dt * da, b + dt * db, c + dt * dc, d + dt * dd, e + dt * de, f + dt * df)
    return tuple([wi + dt * di for wi, di in zip(W, dW)])


class StepResult(NamedTuple):
    """Outcome of one control step.

    Attributes
    ----------
    v, w : float
        Unsaturated command, m/s and rad/s.
    W : tuple of float
        Critic weights after the step.
    z : Error
        Tracking error the command was computed from.
    """

    v: float
    w: float
    W: tuple[float, ...]
    z: Error


_new = tuple.__new__  # builds a NamedTuple without its generated __new__ (faster, same object)


def control_step(
    law: Law,
    pose: Sequence[float],
    ref: Sequence[float],
    W: tuple[float, ...],
    dt: float,
    learn: bool = True,
    t: float | None = None,
) -> StepResult:
    """Run ``law`` once for robot ``pose`` (x, y, theta) and reference ``ref``.

    Parameters
    ----------
    law : Law
        Any of the laws in :mod:`.laws`.
    pose : (float, float, float)
        Measured robot pose, m, m, rad.
    ref : RefSample or (x, y, theta, v, w)
        Reference pose and velocities at the same time.
    W : tuple of float
        Current critic weights (``()`` for laws without a critic).
    dt : float
        Seconds until the next step: the weights are integrated over it by
        forward Euler, at the controller's own rate.
    learn : bool
        False freezes the weights (used while a pose is stale).
    t : float or None
        Trajectory time, s: with it, the law's probing signal (if any) is
        added to the command; without it, no probing.
    """
    x, y, th = pose
    xr, yr, thr, v_r, w_r = ref
    z = tracking_error(x, y, th, xr, yr, thr)
    zx, zy, zt = z
    v, w, dW = law(zx, zy, zt, v_r, w_r, W)
    if t is not None:
        probe = law.probe
        if probe is not None:
            dv, dw = probe(t)
            v, w = v + dv, w + dw
    if learn and dW:
        W = euler(W, dW, dt)
    return _new(StepResult, (v, w, W, z))


def batch_step(
    law: Law,
    pose: Sequence[Num],
    ref: Sequence[Num],
    W: FloatArray,
    dt: float,
    t: float | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The same step for N robots at once.

    Parameters
    ----------
    pose : array (3, N), or three arrays (N,)
        Robot poses, rows x, y, theta.
    ref : array (5, N), or five rows (arrays (N,) or floats shared by all)
        References, rows x_r, y_r, theta_r, v_r, w_r.
    W : array (n_weights, N)
        Critic weights, one column per robot (shape (0, N) for BC).

    Returns
    -------
    (v, w, W_new, z) with v, w of shape (N,), W_new like W, z of shape (3, N).
    """
    z = tracking_error(pose[0], pose[1], pose[2], ref[0], ref[1], ref[2])
    v, w, dW = law(z[0], z[1], z[2], ref[3], ref[4], W, ops=NUMPY)
    if t is not None and law.probe is not None:  # one probing signal for every robot
        dv, dw = law.probe(t)
        v, w = v + dv, w + dw
    n = W.shape[1]
    v = np.broadcast_to(v, (n,))  # a law may return a scalar where its input was one
    w = np.broadcast_to(w, (n,))
    if dW:
        W = W + dt * np.stack([np.broadcast_to(d, (n,)) for d in dW])
    return v, w, W, np.stack(z)
