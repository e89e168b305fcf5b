"""Reference trajectories: the paper's two, a figure-eight, and a CSV profile.

Each reference answers ``sample(t)`` with the reference pose and the
velocities that drive it, in closed form, so that every simulator and the live
node see exactly the same reference at any time.  ``breakpoints`` lists the
times where v_r or w_r jump, for ODE solvers that must not step across them.
"""

from __future__ import annotations

import bisect
import csv
import io
import math
from collections.abc import Callable, Sequence
from typing import NamedTuple, Protocol

import numpy as np
from numpy.typing import ArrayLike

from .plant import unicycle_step

__all__ = [
    "TRAJECTORIES",
    "named_trajectory",
    "RefSample",
    "Trajectory",
    "Segment",
    "PiecewiseReference",
    "FigureEight",
    "ProfileReference",
    "ProfileError",
    "paper_sim_reference",
    "paper_exp_reference",
    "parse_profile_csv",
    "hold_sample",
    "ShiftedReference",
    "shifted",
]


class RefSample(NamedTuple):
    """Reference pose (m, m, rad) and velocities (m/s, rad/s) at one time."""

    x: float
    y: float
    theta: float
    v: float
    w: float


_new = tuple.__new__  # builds a NamedTuple without its generated __new__ (faster, same object)


class Trajectory(Protocol):
    """What every reference trajectory offers (not the ``Reference`` message, one sample of it).

    ``sample(t)`` at a jump of the velocities returns the value before the
    jump (0 <= t <= 15 has w_r = 0 in (34)); a loop that holds the reference
    velocities over [t, t + dt) should ask for :func:`hold_sample` instead.
    """

    breakpoints: tuple[float, ...]

    def sample(self, t: float) -> RefSample:
        """Reference at time t (seconds since the start)."""
        ...


class Segment(NamedTuple):
    """Constant velocities (v m/s, w rad/s) held until ``t_end`` seconds."""

    t_end: float
    v: float
    w: float


class PiecewiseReference:
    """A unicycle driven by piecewise-constant (v_r, w_r), integrated exactly.

    After the last segment the last velocities are held.
    """

    def __init__(self, x0: Sequence[float], segments: Sequence[Segment]):
        if not segments:
            raise ValueError("a piecewise reference needs at least one segment")
        ends = [s.t_end for s in segments]
        if any(b <= a for a, b in zip([0.0] + ends, ends)):
            raise ValueError("segment end times must be positive and increasing")
        self.segments = tuple(Segment(*s) for s in segments)
        self.breakpoints = tuple(ends[:-1])
        x, y, th = (float(c) for c in x0)
        starts: list[tuple[float, float, float]] = [(x, y, th)]
        t0 = 0.0
        for s in self.segments[:-1]:
            starts.append(unicycle_step(*starts[-1], s.v, s.w, s.t_end - t0))
            t0 = s.t_end
        self._starts = starts
        self._t0 = [0.0] + ends[:-1]
        self._ends = ends
        self._i = 0  # segment of the last call: the next one is usually the same

    def sample(self, t: float) -> RefSample:
        i = self._i
        last = len(self._ends) - 1
        if (i > 0 and t <= self._t0[i]) or (i < last and t > self._ends[i]):
            i = min(max(bisect.bisect_left(self._t0, t) - 1, 0), last)
            self._i = i
        s = self.segments[i]
        x0, y0, th0 = self._starts[i]
        tau = t - self._t0[i]
        half = 0.5 * s.w * tau
        ds = s.v * tau * (math.sin(half) / half if abs(half) > 1e-4 else 1.0 - half * half / 6.0)
        mid = th0 + half
        return _new(
            RefSample, (x0 + ds * math.cos(mid), y0 + ds * math.sin(mid), th0 + s.w * tau, s.v, s.w)
        )


def hold_sample(reference: Trajectory, t: float) -> RefSample:
    """The reference to hold over [t, t + dt): pose at t, velocities just after t.

    Identical to ``sample(t)`` except at a jump of the velocities, where it
    gives the velocities of the interval that starts at t.
    """
    r = reference.sample(t)
    for b in reference.breakpoints:
        if abs(t - b) < 1e-9:  # tick times like 1500 * 0.01 may miss b by an ulp either way
            after = reference.sample(b + 1e-9)
            return RefSample(r.x, r.y, r.theta, after.v, after.w)
    return r


def paper_sim_reference() -> PiecewiseReference:
    """Section IV-A: x_r(0) = (-2, -1.5, 0), v_r = 0.3 m/s, w_r from (34)."""
    a, b = 5 * math.pi + 15, 5 * math.pi + 30
    return PiecewiseReference(
        (-2.0, -1.5, 0.0),
        [
            Segment(15.0, 0.3, 0.0),
            Segment(a, 0.3, 0.2),
            Segment(b, 0.3, 0.0),
            Segment(60.0, 0.3, 0.2),
        ],
    )


def paper_exp_reference() -> PiecewiseReference:
    """Section IV-B: x_r(0) = (1.5, 0, pi/2), v_r = 0.3 m/s, w_r = 0.4 rad/s (a 0.75 m circle)."""
    return PiecewiseReference((1.5, 0.0, math.pi / 2), [Segment(60.0, 0.3, 0.4)])


class FigureEight:
    """Lemniscate of Gerono: x = cx + a sin(W t), y = cy + (a/2) sin(2 W t).

    ``a`` is the half-width in metres, ``period`` the lap time in seconds.
    The speed never vanishes, so the heading and w_r are defined everywhere.
    """

    breakpoints: tuple[float, ...] = ()

    def __init__(
        self, a: float = 1.0, period: float = 40.0, center: tuple[float, float] = (0.0, 0.0)
    ):
        if not (a > 0 and period > 0):
            raise ValueError("figure-eight size and period must be positive")
        self.a, self.period, self.center = a, period, center
        self._W = 2 * math.pi / period

    def sample(self, t: float) -> RefSample:
        a, W = self.a, self._W
        s1, c1 = math.sin(W * t), math.cos(W * t)
        s2, c2 = math.sin(2 * W * t), math.cos(2 * W * t)
        xd, yd = a * W * c1, a * W * c2
        xdd, ydd = -a * W * W * s1, -2 * a * W * W * s2
        v2 = xd * xd + yd * yd
        return RefSample(
            self.center[0] + a * s1,
            self.center[1] + 0.5 * a * s2,
            math.atan2(yd, xd),
            math.sqrt(v2),
            (xd * ydd - yd * xdd) / v2,
        )


class ProfileError(ValueError):
    """A waypoint profile that cannot be used; the message names the line."""


class ProfileReference:
    """A time-stamped waypoint/velocity profile, linearly interpolated.

    Before the first stamp the first row holds; after the last the robot is
    asked to stand still at the last pose.  Heading is interpolated on the
    unwrapped angle.  ``lines`` (optional) is the line of the source file each row came from,
    for messages that name a row (:func:`parse_profile_csv` sets it).
    """

    breakpoints: tuple[float, ...] = ()

    def __init__(
        self,
        t: ArrayLike,
        x: ArrayLike,
        y: ArrayLike,
        theta: ArrayLike,
        v: ArrayLike,
        w: ArrayLike,
        lines: Sequence[int] | None = None,
    ) -> None:
        self.t = np.asarray(t, float)
        self.lines = tuple(lines) if lines is not None else tuple(range(1, len(self.t) + 1))
        th = np.unwrap(np.asarray(theta, float))
        self._cols = [np.asarray(c, float) for c in (x, y, th, v, w)]
        self.v, self.w = self._cols[3], self._cols[4]  # per row, m/s and rad/s

    def sample(self, t: float) -> RefSample:
        if t >= self.t[-1]:
            c = self._cols
            return RefSample(c[0][-1], c[1][-1], c[2][-1], 0.0, 0.0)
        return RefSample(*(float(np.interp(t, self.t, c)) for c in self._cols))


PROFILE_BOUNDS = {"t": 86400.0, "x": 1000.0, "y": 1000.0, "theta": 1000.0, "v": 10.0, "w": 100.0}
"""Largest magnitude of each profile column a lab robot can follow: s, m, m, rad, m/s, rad/s."""
_UNITS = {"t": "s", "x": "m", "y": "m", "theta": "rad", "v": "m/s", "w": "rad/s"}


def parse_profile_csv(text: str) -> ProfileReference:
    """Parse a CSV profile with header ``t,x,y`` and optional ``theta,v,w`` columns.

    Times in seconds, strictly increasing; positions in metres; theta in rad;
    v in m/s; w in rad/s.  Missing columns are derived from the path by
    finite differences.  Every value is bounded by :data:`PROFILE_BOUNDS`.
    Raises :class:`ProfileError` naming the bad line (and column).
    """
    reader = csv.reader(io.StringIO(text))
    numbered = [(reader.line_num, r) for r in reader]  # line numbers of the file, comments included
    numbered = [
        (n, r)
        for n, r in numbered
        if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")
    ]
    if not numbered:
        raise ProfileError("profile is empty")
    header = [h.strip() for h in numbered[0][1]]
    for need in ("t", "x", "y"):
        if need not in header:
            raise ProfileError(f"profile header must name columns t, x, y (got {','.join(header)})")
    unknown = set(header) - {"t", "x", "y", "theta", "v", "w"}
    if unknown:
        raise ProfileError(f"profile header has unknown column(s): {', '.join(sorted(unknown))}")
    data = []
    line_of = []
    for n, r in numbered[1:]:
        if len(r) != len(header):
            raise ProfileError(f"line {n}: expected {len(header)} values, got {len(r)}")
        try:
            vals = [float(c) for c in r]
        except ValueError:
            raise ProfileError(f"line {n}: not a number in {','.join(r)}") from None
        if not all(math.isfinite(c) for c in vals):
            raise ProfileError(f"line {n}: non-finite value")
        for h, c in zip(header, vals):
            if abs(c) > PROFILE_BOUNDS[h]:
                raise ProfileError(
                    f"line {n}: {h} = {c:g} is beyond ±{PROFILE_BOUNDS[h]:g} {_UNITS[h]}"
                )
        data.append(vals)
        line_of.append(n)
    if len(data) < 2:
        raise ProfileError("profile needs at least two rows")
    a = np.array(data)
    col = {h: a[:, i] for i, h in enumerate(header)}
    t = col["t"]
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        raise ProfileError(f"line {line_of[bad[0] + 1]}: time stamps must be strictly increasing")
    x, y = col["x"], col["y"]
    dt = np.diff(t)
    dx, dy = np.diff(x) / dt, np.diff(y) / dt
    if "theta" in col:
        theta = col["theta"]
    else:
        seg = np.arctan2(dy, dx)
        theta = np.append(seg, seg[-1])
    v = col["v"] if "v" in col else np.append(np.hypot(dx, dy), 0.0)
    if "w" in col:
        w = col["w"]
    else:
        w = np.append(np.diff(np.unwrap(theta)) / dt, 0.0)
    # v and w derived from the path when not given: the rows must be followable
    for h, series in (("v", v), ("w", w)):
        fast = np.nonzero(np.abs(series) > PROFILE_BOUNDS[h])[0]
        if fast.size:
            i = min(int(fast[0]) + 1, len(line_of) - 1)
            raise ProfileError(
                f"line {line_of[i]}: the path needs {h} = {series[fast[0]]:g} "
                f"{_UNITS[h]}, beyond ±{PROFILE_BOUNDS[h]:g} {_UNITS[h]}"
            )
    return ProfileReference(t, x, y, theta, v, w, lines=line_of)


class ShiftedReference:
    """Another reference moved by ``(dx, dy)`` metres: a fleet robot's own copy of the trajectory.

    Same breakpoints and velocities; x and y plus the offset, heading unchanged.
    """

    def __init__(self, reference: Trajectory, dx: float, dy: float):
        self.reference, self.dx, self.dy = reference, float(dx), float(dy)
        self.breakpoints = reference.breakpoints

    def sample(self, t: float) -> RefSample:
        r = self.reference.sample(t)
        return _new(RefSample, (r.x + self.dx, r.y + self.dy, r.theta, r.v, r.w))


def shifted(reference: Trajectory, offset: Sequence[float]) -> Trajectory:
    """``reference`` moved by ``offset`` (m, m); the reference itself when the offset is zero."""
    dx, dy = offset
    return reference if dx == 0.0 and dy == 0.0 else ShiftedReference(reference, dx, dy)


TRAJECTORIES: dict[str, Callable[[], Trajectory]] = {
    "paper-sim": paper_sim_reference,
    "paper-exp": paper_exp_reference,
    "figure-eight": FigureEight,
}
"""The trajectories known by name (``controller.trajectory``, ``ctl follow``)."""


def named_trajectory(name: str) -> Trajectory:
    """A new trajectory of :data:`TRAJECTORIES` by name; KeyError for another name."""
    return TRAJECTORIES[name]()
