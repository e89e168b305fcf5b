"""Unicycle plant (1), differential-drive wheel mapping and actuator limits.

All pure functions and frozen Structs.  Units: metres, radians, seconds;
wheel speeds in rad/s.
"""

from __future__ import annotations

import math
from typing import Annotated, NamedTuple

import msgspec
import numpy as np

from .gains import Positive
from .ops import SCALAR, Num, Ops

__all__ = [
    "Pose2D",
    "unicycle_step",
    "DiffDrive",
    "Limits",
    "Saturated",
    "saturate",
]


class Pose2D(NamedTuple):
    """Planar pose: x, y in metres, theta in radians (not wrapped); not the ``Pose`` message."""

    x: float
    y: float
    theta: float


def _sinc(a: Num) -> Num:
    if isinstance(a, np.ndarray):
        return np.sinc(a / math.pi)
    if abs(a) < 1e-4:
        return 1.0 - a * a / 6.0
    return math.sin(a) / a


def unicycle_step(x: Num, y: Num, theta: Num, v: Num, w: Num, dt: Num) -> tuple[Num, Num, Num]:
    """Exact zero-order-hold step of the unicycle (1) over ``dt`` seconds.

    With v and w held constant the robot moves on an arc:
    ``dx = v dt sinc(w dt / 2) cos(theta + w dt / 2)`` (and sin for dy), which
    is exact for every w including w = 0.  Works on floats and arrays.

    Returns
    -------
    (x, y, theta) after the step; theta is not wrapped.
    """
    half = 0.5 * w * dt
    ds = v * dt * _sinc(half)
    mid = theta + half
    if isinstance(mid, np.ndarray):
        return x + ds * np.cos(mid), y + ds * np.sin(mid), theta + w * dt
    return x + ds * math.cos(mid), y + ds * math.sin(mid), theta + w * dt


class DiffDrive(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Geometry of a differential-drive base.

    Attributes
    ----------
    track_width : float
        Distance between the wheel contact points, metres (b).
    wheel_radius : float
        Wheel radius, metres (r).

    The defaults are a Kobuki / Quanser QBot 3 base.
    """

    track_width: Positive = 0.230
    wheel_radius: Positive = 0.035

    def to_wheels(self, v: Num, w: Num) -> tuple[Num, Num]:
        """Wheel speeds (left, right) in rad/s for body velocities v (m/s), w (rad/s)."""
        half = 0.5 * w * self.track_width
        return (v - half) / self.wheel_radius, (v + half) / self.wheel_radius

    def from_wheels(self, w_left: Num, w_right: Num) -> tuple[Num, Num]:
        """Body velocities (v, w) for wheel speeds in rad/s."""
        r = self.wheel_radius
        return 0.5 * r * (w_right + w_left), r * (w_right - w_left) / self.track_width


class Limits(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Actuator limits of a base; ``None`` switches a limit off.

    Attributes
    ----------
    v_max : float
        Largest |v|, m/s (Kobuki: 0.7).
    w_max : float
        Largest |w|, rad/s (Kobuki: about pi).
    wheel_max : float or None
        Largest wheel speed, rad/s (0.7 m/s on 35 mm wheels is 20 rad/s).
    a_max : float or None
        Largest |dv/dt|, m/s^2.
    alpha_max : float or None
        Largest |dw/dt|, rad/s^2.
    """

    v_max: Positive = 0.7
    w_max: Positive = math.pi
    wheel_max: Annotated[float, msgspec.Meta(gt=0.0, le=1e6)] | None = 20.0
    a_max: Annotated[float, msgspec.Meta(gt=0.0, le=1e6)] | None = None
    alpha_max: Annotated[float, msgspec.Meta(gt=0.0, le=1e6)] | None = None


class Saturated(NamedTuple):
    """A limited command: body velocities, wheel speeds, and whether anything was cut.

    Floats from a scalar call, arrays of the input's shape from ``ops=NUMPY``.
    """

    v: Num
    w: Num
    w_left: Num
    w_right: Num
    clipped: Num


_new = tuple.__new__  # builds a NamedTuple without its generated __new__ (faster, same object)


def saturate(
    v: Num,
    w: Num,
    limits: Limits,
    drive: DiffDrive,
    prev: tuple[Num, Num] | None = None,
    dt: float | None = None,
    *,
    keep_arc: bool = False,
    ops: Ops = SCALAR,
) -> Saturated:
    """Limit a body-velocity command, in the order acceleration, value, wheel speed.

    The one limiter of the tree: the live loop, both simulators, the batch,
    the bridge's channel and the Kobuki driver all call it.

    Parameters
    ----------
    v, w : float, or arrays with ``ops=NUMPY``
        The command, m/s and rad/s.
    limits, drive : Limits, DiffDrive
        The base's limits and geometry (the wheel speeds are reported for ``drive``).
    prev : (v, w) or None
        The last command sent; with ``dt`` (seconds since it) the acceleration
        limits apply, otherwise they are skipped.
    keep_arc : bool
        False (default): ``v`` and ``w`` are clipped to ``v_max`` and
        ``w_max`` each on its own.  True: both are scaled down by one factor
        until both fit, which keeps the commanded curvature ``w / v``.
        Wheel-speed saturation always scales both wheels by one factor.
    ops : Ops
        :data:`~adp_service.core.ops.SCALAR` for floats,
        :data:`~adp_service.core.ops.NUMPY` for arrays (element-wise).

    A non-finite entry becomes a stop (0, 0), flagged as clipped, whatever
    ``prev`` was.
    """
    ok = ops.isfinite(v) & ops.isfinite(w)
    stop = None
    if ok is not True and not ops.all(ok):  # (``is True``: the scalar case, without a call)
        if ops is SCALAR:
            return _new(Saturated, (0.0, 0.0, 0.0, 0.0, True))
        stop = ops.where(ok, False, True)
        v = ops.where(ok, v, 0.0)
        w = ops.where(ok, w, 0.0)
    v0, w0 = v, w
    if prev is not None and dt is not None and dt > 0.0:
        if limits.a_max is not None:
            c = limits.a_max * dt
            v = prev[0] + ops.clip(v - prev[0], -c, c)
        if limits.alpha_max is not None:
            c = limits.alpha_max * dt
            w = prev[1] + ops.clip(w - prev[1], -c, c)
    vm, wm = limits.v_max, limits.w_max
    if keep_arc:
        av, aw = abs(v), abs(w)
        k = ops.where(av > vm, vm / ops.maximum(av, 1e-300), 1.0)
        over = aw > wm
        if ops.any(over):
            kw = wm / ops.maximum(aw, 1e-300)
            k = ops.where(over & (kw < k), kw, k)
        v, w = v * k, w * k
    else:
        v = ops.clip(v, -vm, vm)
        w = ops.clip(w, -wm, wm)
    half = 0.5 * w * drive.track_width
    ir = 1.0 / drive.wheel_radius
    wl, wr = (v - half) * ir, (v + half) * ir
    lim = limits.wheel_max
    if lim is not None:
        peak = ops.maximum(abs(wl), abs(wr))
        over = peak > lim
        if over is not False and ops.any(over):
            k = ops.where(over, lim / ops.maximum(peak, 1e-300), 1.0)
            wl, wr = wl * k, wr * k
            v, w = v * k, w * k
    clipped = (v != v0) | (w != w0)
    if stop is not None:
        v, w, wl, wr = (ops.where(stop, 0.0, a) for a in (v, w, wl, wr))
        clipped = clipped | stop
    return _new(Saturated, (v, w, wl, wr, clipped))
