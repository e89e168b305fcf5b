"""Performance indexes: J_c and J_e over named periods, settle time, peaks.

``J_c = int u^T R u dt`` over the full input u = [v, w] and
``J_e = int z^T Q z dt``, as in Section IV-A of the paper.  The simulators
accumulate both integrals as they run; :func:`period_integral` reads a
cumulative integral over any period, and :class:`CostAccumulator` does the
same incrementally for the live loop.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .ops import FloatArray, Num

__all__ = [
    "PAPER_PERIODS",
    "control_cost_rate",
    "error_cost_rate",
    "period_integral",
    "settle_time",
    "CostAccumulator",
    "RunningSummary",
]

PAPER_PERIODS: Mapping[str, tuple[float, float]] = {"0-30s": (0.0, 30.0), "30-60s": (30.0, 60.0)}
"""The two periods of the paper's Tables I and II, seconds."""


def control_cost_rate(v: Num, w: Num, R: Sequence[float]) -> Num:
    """Integrand of J_c: u^T R u for diagonal R = (R[0], R[1])."""
    return R[0] * v * v + R[1] * w * w


def error_cost_rate(zx: Num, zy: Num, zt: Num, Q: Sequence[float]) -> Num:
    """Integrand of J_e: z^T Q z for diagonal Q."""
    return Q[0] * zx * zx + Q[1] * zy * zy + Q[2] * zt * zt


def period_integral(t: ArrayLike, cumulative: ArrayLike, period: tuple[float, float]) -> float:
    """Integral over ``period = (t0, t1)`` from a cumulative integral sampled at ``t``.

    Linear interpolation between samples; the period is clipped to the span
    of ``t``.
    """
    t = np.asarray(t, float)
    c = np.asarray(cumulative, float)
    t0, t1 = max(period[0], t[0]), min(period[1], t[-1])
    if t1 <= t0:
        return 0.0
    return float(np.interp(t1, t, c) - np.interp(t0, t, c))


def settle_time(
    t: Sequence[float] | FloatArray, err_norm: ArrayLike, threshold: float = 0.05
) -> float | None:
    """First time after which ``err_norm`` stays below ``threshold`` to the end.

    Returns ``None`` if the last sample is not below the threshold (never
    settled within the horizon) and ``t[0]`` if it never leaves.
    """
    e = np.asarray(err_norm, float)
    above = np.nonzero(~(e < threshold))[0]
    if above.size == 0:
        return float(t[0])
    last = above[-1]
    if last == e.size - 1:
        return None
    return float(t[last + 1])


class CostAccumulator:
    """Running J_c and J_e for a live loop with zero-order-hold inputs.

    ``add(dt, v, w, z)`` accounts for the interval that has just ended:
    ``dt`` seconds since the previous sample, during which the previous
    command (v, w) was held (exact under zero-order hold), and the trapezoid
    of z^T Q z between the previous error sample and ``z``, the error now.
    Note the contrast with :func:`~adp_service.core.step.control_step`,
    whose ``dt`` is the interval about to start.
    """

    __slots__ = ("R", "Q", "Jc", "Je", "_last_e")

    def __init__(self, R: Sequence[float], Q: Sequence[float]) -> None:
        self.R, self.Q = tuple(R), tuple(Q)
        self.Jc = 0.0
        self.Je = 0.0
        self._last_e: float | None = None

    def add(self, dt: float, v: float, w: float, z: Sequence[float]) -> None:
        """Account for ``dt`` seconds (must be finite and non-negative)."""
        if not (dt >= 0.0 and math.isfinite(dt)):
            raise ValueError(f"dt must be finite and non-negative, got {dt}")
        e = error_cost_rate(z[0], z[1], z[2], self.Q)
        self.Jc += control_cost_rate(v, w, self.R) * dt
        if self._last_e is not None:
            self.Je += 0.5 * (self._last_e + e) * dt
        self._last_e = e


class RunningSummary:
    """The live loop's summary figures, kept as it runs, with no history.

    ``add(t, Jc, Je, err)`` takes one step: trajectory time ``t`` (s,
    non-decreasing), the cumulative costs and the error norm (m).
    :meth:`summary` gives, for every period, exactly what
    :func:`period_integral` gives over the whole history (the same linear
    interpolation, done when the samples around a period boundary are seen),
    and exactly :func:`settle_time`: memory is constant whatever the length
    of the run.
    """

    def __init__(self, periods: Mapping[str, tuple[float, float]], threshold: float = 0.05):
        self.periods = dict(periods)
        self.threshold = threshold
        self.n = 0
        self._first: tuple[float, float, float] | None = None  # t, Jc, Je of the first sample
        self._prev: tuple[float, float, float] | None = None
        self._err = math.nan
        # cumulative (Jc, Je) at each boundary time, once the samples around it were seen
        self._at: dict[float, tuple[float, float]] = {}
        self._bounds = sorted({b for p in self.periods.values() for b in p})
        self._never_above = True
        self._pending = False  # the last sample was not below the threshold
        self._settle: float | None = None

    def add(self, t: float, jc: float, je: float, err: float) -> None:
        """Account for one step."""
        cur = (t, jc, je)
        if self._first is None:
            self._first = cur
        prev = self._prev
        if prev is not None:
            for b in self._bounds:
                if b not in self._at and prev[0] <= b < t:  # np.interp's segment for b
                    # in np.interp's order of operations, so the figures are the same to the bit
                    dt, db = t - prev[0], b - prev[0]
                    self._at[b] = (
                        (jc - prev[1]) / dt * db + prev[1],
                        (je - prev[2]) / dt * db + prev[2],
                    )
        self._prev = cur
        self._err = err
        self.n += 1
        if not err < self.threshold:
            self._never_above = False
            self._pending = True
        elif self._pending:
            self._pending = False
            self._settle = t

    def state(self) -> dict[str, object]:
        """Everything :meth:`restore` needs to go on from here, as plain values (a handover)."""
        return {
            "n": self.n,
            "first": self._first,
            "prev": self._prev,
            "err": None if math.isnan(self._err) else self._err,
            "at": [(b, jc, je) for b, (jc, je) in sorted(self._at.items())],
            "flags": (self._never_above, self._pending),
            "settle": self._settle,
        }

    def restore(self, state: Mapping[str, object]) -> None:
        """Go on from a :meth:`state` of a summary with the same periods and threshold."""
        self.n = int(state["n"])  # type: ignore[call-overload]
        self._first = _triple(state["first"])
        self._prev = _triple(state["prev"])
        err = state["err"]
        self._err = math.nan if err is None else float(err)  # type: ignore[arg-type]
        self._at = {float(b): (float(jc), float(je)) for b, jc, je in state["at"]}  # type: ignore[attr-defined]
        self._never_above, self._pending = (bool(f) for f in state["flags"])  # type: ignore[attr-defined]
        settle = state["settle"]
        self._settle = None if settle is None else float(settle)  # type: ignore[arg-type]

    def _value(self, b: float) -> tuple[float, float]:
        first, last = self._first, self._prev
        assert first is not None and last is not None  # summary() asks only after two samples
        if b <= first[0]:
            return first[1], first[2]
        if b >= last[0]:
            return last[1], last[2]
        return self._at[b]

    def summary(self) -> dict[str, object]:
        """``Jc``, ``Je`` (one per period), ``settle_s``, ``final_err``, ``t_end``, ``periods``."""
        k = len(self.periods)
        if self.n < 2:
            return {
                "Jc": [0.0] * k,
                "Je": [0.0] * k,
                "settle_s": None,
                "final_err": None,
                "t_end": 0.0,
                "periods": list(self.periods),
            }
        assert self._first is not None and self._prev is not None
        t_first, t_last = self._first[0], self._prev[0]
        jc, je = [], []
        for t0, t1 in self.periods.values():
            a, b = max(t0, t_first), min(t1, t_last)
            if b <= a:
                jc.append(0.0)
                je.append(0.0)
                continue
            va, vb = self._value(a), self._value(b)
            jc.append(float(vb[0] - va[0]))
            je.append(float(vb[1] - va[1]))
        if self._never_above:
            settle = float(t_first)
        elif self._pending:
            settle = None
        else:
            assert self._settle is not None  # set when the error last fell below the threshold
            settle = float(self._settle)
        return {
            "Jc": jc,
            "Je": je,
            "settle_s": settle,
            "final_err": float(self._err),
            "t_end": float(t_last),
            "periods": list(self.periods),
        }


def _triple(v: Any) -> tuple[float, float, float] | None:
    return None if v is None else (float(v[0]), float(v[1]), float(v[2]))
