"""Many closed loops at once: the sampled simulation vectorised over robots.

:func:`simulate_batch` runs N independent robots against the same reference
with :func:`~adp_service.core.step.batch_step`,
:func:`~adp_service.core.plant.saturate` on arrays and the exact unicycle
step, and keeps only what studies need per robot: settle time, cost indexes
per period, final error, divergence.  It is what the Monte
Carlo studies and the batch benchmark call.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .geometry import tracking_error
from .laws import Law
from .metrics import PAPER_PERIODS
from .ops import NUMPY
from .plant import DiffDrive, Limits, saturate, unicycle_step
from .reference import Trajectory, hold_sample
from .step import batch_step

__all__ = ["BatchResult", "simulate_batch"]


@dataclass
class BatchResult:
    """Per-robot outcome of a batch run.

    Attributes
    ----------
    settle_s : array (N,)
        First time after which |z| stayed below the threshold; NaN if it never did.
    Jc, Je : array (N, n_periods)
        Cost indexes per period.
    z0, final_err : array (N,)
        |z| at the start and at the end.
    diverged : array (N,) of bool
    """

    settle_s: np.ndarray
    Jc: np.ndarray
    Je: np.ndarray
    z0: np.ndarray
    final_err: np.ndarray
    diverged: np.ndarray
    periods: tuple[str, ...]


def simulate_batch(
    law: Law,
    reference: Trajectory,
    x0: ArrayLike,
    duration: float,
    rate: float = 100.0,
    *,
    R: Sequence[float] = (2.0, 2.0),
    Q: Sequence[float] = (10.0, 10.0, 10.0),
    limits: Limits | None = None,
    drive: DiffDrive | None = None,
    periods: Mapping[str, tuple[float, float]] = PAPER_PERIODS,
    threshold: float = 0.05,
) -> BatchResult:
    """Simulate ``x0.shape[0]`` robots (rows x, y, theta) in the sampled loop.

    Same conventions as :func:`~adp_service.core.sim.simulate_sampled`:
    zero-order hold at ``rate`` Hz, forward-Euler weights, exact plant, J_c
    exact under the hold and J_e by the trapezoid at the ticks.  A robot
    whose state leaves 1e6 is marked diverged and frozen.
    """
    x0 = np.asarray(x0, float)
    n = int(x0.shape[0])
    dt = 1.0 / rate
    steps = int(round(duration * rate))
    drive = drive or DiffDrive()
    x, y, th = x0[:, 0].copy(), x0[:, 1].copy(), x0[:, 2].copy()
    W0 = np.asarray(law.initial_weights(), float)
    W = np.repeat(W0[:, None], n, axis=1) if W0.size else np.zeros((0, n))
    prev = (np.zeros(n), np.zeros(n))
    per = tuple(periods)
    bounds = [periods[k] for k in per]
    Jc = np.zeros((n, len(per)))
    Je = np.zeros((n, len(per)))
    last_above = np.full(n, -math.inf)
    diverged = np.zeros(n, bool)
    last_e = None
    z0 = err = np.full(n, np.nan)
    for k in range(steps + 1):
        t = k * dt
        r = hold_sample(reference, t)
        last = k == steps
        if last:
            z = np.stack(tracking_error(x, y, th, r.x, r.y, r.theta))
        else:  # the step computes the error the costs need
            v, w, W_next, z = batch_step(law, (x, y, th), r, W, dt, t=t)
        err = np.sqrt(z[0] ** 2 + z[1] ** 2 + z[2] ** 2)
        if k == 0:
            z0 = err.copy()
        e = Q[0] * z[0] ** 2 + Q[1] * z[1] ** 2 + Q[2] * z[2] ** 2
        if last_e is not None:
            for j, (a, b) in enumerate(bounds):
                if a < t <= b + 1e-12:
                    Je[:, j] += 0.5 * (last_e + e) * dt
        last_e = e
        above = ~(err < threshold) | diverged
        last_above = np.where(above, t, last_above)
        if last:
            break
        if limits is not None:
            sat = saturate(v, w, limits, drive, prev, dt, ops=NUMPY)
            v, w = sat.v, sat.w
        W = W_next
        bad = ~(np.abs(v) < 1e6) | ~(np.abs(w) < 1e6)
        if W.size:
            bad |= ~np.all(np.abs(W) < 1e6, axis=0)
        diverged |= bad
        v = np.where(diverged, 0.0, v)
        w = np.where(diverged, 0.0, w)
        if W.size:
            W = np.where(diverged[None, :], 0.0, W)
        prev = (v, w)
        c = R[0] * v * v + R[1] * w * w
        for j, (a, b) in enumerate(bounds):
            if a <= t < b - 1e-12:
                Jc[:, j] += c * dt
        x, y, th = unicycle_step(x, y, th, v, w, dt)
    t_end = steps * dt
    settle = np.where(last_above >= t_end, np.nan, last_above + dt)
    settle = np.where(np.isinf(last_above), 0.0, settle)
    settle = np.where(diverged, np.nan, settle)
    return BatchResult(settle, Jc, Je, z0, np.where(diverged, np.nan, err), diverged, per)
