"""A simulated differential-drive base: wheels in, true pose and odometry out.

Pure: no clock, no I/O.  Block description:

* **state**: true pose (x m, y m, theta rad, not wrapped); wheel-odometry pose
  (the same units, integrated from the encoders); wheel angles (rad).
* **inputs**: wheel speed commands (rad/s), clipped per wheel to
  ``wheel_max`` as a motor driver does.
* **parameters**: drive geometry, ``wheel_max`` (rad/s or None), ``slip``
  (fraction of wheel speed lost at the ground, [0, 1)), ``disturbance``
  (a constant extra body velocity: v m/s, w rad/s).

The encoders see the wheels turn at the commanded (clipped) speed, so the
odometry integrates the commanded speeds while the true pose integrates
``(1 - slip)`` times them plus the disturbance: under slip or a disturbance
the odometry drifts from the truth, as on a real base.  Both use the exact
zero-order-hold arc of :func:`adp_service.core.plant.unicycle_step`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import msgspec
import numpy as np

from adp_service.config import RobotConfig, SimConfig
from adp_service.core.plant import DiffDrive, unicycle_step

_EPS = float(np.finfo(float).eps)  # np.sinc's stand-in for a zero argument

__all__ = [
    "BaseParams",
    "BaseState",
    "clip_wheels",
    "base_step",
    "SimBase",
    "advance_to",
    "FleetBase",
    "final_summary",
]


class BaseParams(msgspec.Struct, frozen=True, kw_only=True):
    """Parameters of the simulated base (see the module docstring for units)."""

    drive: DiffDrive = msgspec.field(default_factory=DiffDrive)
    wheel_max: float | None = None
    slip: float = 0.0
    disturbance: tuple[float, float] = (0.0, 0.0)

    @classmethod
    def from_config(cls, robot: RobotConfig, sim: SimConfig) -> BaseParams:
        """The robot's geometry and wheel limit with the sim's slip and disturbance."""
        return cls(
            drive=robot.drive,
            wheel_max=robot.limits.wheel_max,
            slip=sim.slip,
            disturbance=tuple(sim.disturbance),
        )


class BaseState(NamedTuple):
    """State of the base.

    Attributes
    ----------
    x, y, theta : float
        True pose: m, m, rad (not wrapped).
    odom_x, odom_y, odom_theta : float
        Wheel-odometry pose: m, m, rad (not wrapped).
    pos_left, pos_right : float
        Accumulated wheel angles, rad.
    """

    x: float
    y: float
    theta: float
    odom_x: float
    odom_y: float
    odom_theta: float
    pos_left: float = 0.0
    pos_right: float = 0.0

    @classmethod
    def at(cls, x: float, y: float, theta: float) -> BaseState:
        """A base standing at (x m, y m, theta rad), odometry starting at the same pose."""
        return cls(x, y, theta, x, y, theta)


def clip_wheels(w_left: float, w_right: float, wheel_max: float | None) -> tuple[float, float]:
    """Clip each wheel speed (rad/s) to ``[-wheel_max, wheel_max]``; no limit when None."""
    if wheel_max is None:
        return w_left, w_right
    return max(-wheel_max, min(wheel_max, w_left)), max(-wheel_max, min(wheel_max, w_right))


def base_step(
    state: BaseState, w_left: float, w_right: float, params: BaseParams, dt: float
) -> BaseState:
    """Advance the base by ``dt`` seconds with wheel speeds held (rad/s, clipped here).

    Returns
    -------
    BaseState
        The state after the step.
    """
    wl, wr = clip_wheels(w_left, w_right, params.wheel_max)
    drive = params.drive
    vo, wo = drive.from_wheels(wl, wr)
    keep = 1.0 - params.slip
    v = keep * vo + params.disturbance[0]
    w = keep * wo + params.disturbance[1]
    x, y, th = unicycle_step(state.x, state.y, state.theta, v, w, dt)
    ox, oy, oth = unicycle_step(state.odom_x, state.odom_y, state.odom_theta, vo, wo, dt)
    return BaseState(x, y, th, ox, oy, oth, state.pos_left + wl * dt, state.pos_right + wr * dt)


def final_summary(state: BaseState, sim_time: float) -> dict:
    """``{"final_pose", "final_odometry", "sim_time"}`` of a base in ``state`` after
    ``sim_time`` simulated seconds, JSON-ready."""
    return {
        "final_pose": {"x": state.x, "y": state.y, "theta": state.theta},
        "final_odometry": {
            "x": state.odom_x,
            "y": state.odom_y,
            "theta": state.odom_theta,
            "pos_left": state.pos_left,
            "pos_right": state.pos_right,
        },
        "sim_time": sim_time,
    }


class SimBase:
    """A base with its wheel command: the mutable holder the sim node ticks.

    Not thread-safe; the node serialises access.

    Parameters
    ----------
    params : BaseParams
        Geometry, wheel limit, slip, disturbance.
    x0 : (float, float, float)
        Start pose, m, m, rad.
    """

    def __init__(self, params: BaseParams, x0: tuple[float, float, float]):
        self.params = params
        self.state = BaseState.at(*x0)
        self.wheels = (0.0, 0.0)  # commanded, after clipping, rad/s
        self.time = 0.0  # simulated seconds since start

    def set_wheels(self, w_left: float, w_right: float) -> None:
        """Command wheel speeds (rad/s), clipped to ``wheel_max``."""
        self.wheels = clip_wheels(w_left, w_right, self.params.wheel_max)

    def step(self, dt: float) -> BaseState:
        """Advance ``dt`` seconds; returns the new state."""
        self.state = base_step(self.state, *self.wheels, self.params, dt)
        self.time += dt
        return self.state

    def pose_ahead(self, dt: float) -> tuple[float, float, float]:
        """The true pose ``dt`` seconds after the last step, with the wheels held (m, m, rad)."""
        if dt <= 0.0:
            return self.state.x, self.state.y, self.state.theta
        s = base_step(self.state, *self.wheels, self.params, dt)
        return s.x, s.y, s.theta


def advance_to(
    base: SimBase, since: float, now: float, last_command: float | None, timeout: float | None
) -> tuple[float, bool]:
    """Step ``base`` from time ``since`` to ``now`` (s, one clock), then apply a command timeout as
    a base's firmware or driver does: wheels still turning more than ``timeout`` s after the last
    command (``last_command``, None before any; ``timeout`` None: no timeout) are stopped.

    Returns (the time the base state now stands for, whether the timeout stopped the wheels).
    """
    dt = now - since
    if dt > 0.0:
        base.step(dt)
        since = now
    stopped = (
        timeout is not None
        and last_command is not None
        and base.wheels != (0.0, 0.0)
        and now - last_command > timeout
    )
    if stopped:
        base.set_wheels(0.0, 0.0)
    return since, stopped


class FleetBase:
    """N bases stepped together: the arrays of :class:`SimBase`, one entry per robot.

    Pure (no clock, no I/O) and not thread-safe, like :class:`SimBase`; each
    robot behaves exactly as a :class:`SimBase` with the same parameters (the
    same exact-arc step, on numpy arrays over the robots).

    Parameters
    ----------
    params : list of BaseParams
        One per robot: geometry, wheel limit, slip, disturbance.
    x0 : list of (float, float, float)
        Start poses, m, m, rad.

    Attributes
    ----------
    x, y, theta : ndarray
        True poses (m, m, rad, not wrapped).
    odom : ndarray, shape (N, 3)
        Wheel-odometry poses.
    pos : ndarray, shape (N, 2)
        Accumulated wheel angles (left, right), rad.
    wheels : ndarray, shape (N, 2)
        Commanded wheel speeds after clipping, rad/s.
    time : float
        Simulated seconds since start.
    """

    def __init__(self, params: list[BaseParams], x0: list[tuple[float, float, float]]):
        if len(params) != len(x0):
            raise ValueError("FleetBase needs one start pose per robot")
        n = len(params)
        self.n = n
        self.params = list(params)
        p0 = np.asarray(x0, dtype=float).reshape(n, 3)
        # One buffer for everything a step moves: rows x, y, theta, the true poses in columns
        # 0..n-1 and the odometry in n..2n-1, then a row of the wheel angles (left and right of
        # robot 0, of robot 1, ...): a step is five array operations whatever N.
        self._state = np.zeros((4, 2 * n))
        self._state[:3, :n] = p0.T
        self._state[:3, n:] = p0.T
        self._pose = self._state[:3]
        self.pos = self._state[3].reshape(n, 2)  # a view of the buffer's last row
        self.wheels = np.zeros((n, 2))
        self.time = 0.0
        self._r = np.array([p.drive.wheel_radius for p in params], dtype=float)
        self._half_r = 0.5 * self._r  # the first product of 0.5 * r * (wr + wl)
        self._b = np.array([p.drive.track_width for p in params], dtype=float)
        self._wmax = [p.wheel_max for p in params]
        self._keep = np.array([1.0 - p.slip for p in params], dtype=float)
        self._dist = np.array([p.disturbance for p in params], dtype=float).reshape(n, 2)
        self._dist_v, self._dist_w = self._dist[:, 0].copy(), self._dist[:, 1].copy()
        self._vw: tuple | None = None  # the velocities, until the wheels change
        # their buffers and the views they are computed through, made once (the wheels are
        # written in place, never replaced): (v, w) over the true poses then the odometry, the
        # halves of each, the wheels by side and flat, and the step's increments by row
        v, w = np.empty(2 * n), np.empty(2 * n)
        self._vw_buf = (v, w, v[:n], v[n:], w[:n], w[n:])
        self._wl, self._wr, self._wflat = self.wheels[:, 0], self.wheels[:, 1], self.wheels.ravel()
        self._inc = np.empty((2, 2 * n))
        self._inc_rows = (self._inc[0], self._inc[1])
        self._arc: tuple | None = None  # (dt, a step's terms), until the wheels or dt change
        # the step's views and scratch, made once: (x, y), (theta, wheel angles), theta, and the
        # headings mid-step with their (cos, sin)
        self._xy, self._angles, self._heading = self._state[:2], self._state[2:], self._state[2]
        self._mid, self._trig = np.empty(2 * n), np.empty((2, 2 * n))
        self._packed: tuple[bytes, list[bool]] | None = None  # the odometry packed, until a step

    @property
    def x(self) -> np.ndarray:
        """True x of every robot, m (a view: read only)."""
        return self._pose[0, : self.n]

    @property
    def y(self) -> np.ndarray:
        """True y of every robot, m (a view: read only)."""
        return self._pose[1, : self.n]

    @property
    def theta(self) -> np.ndarray:
        """True heading of every robot, rad, not wrapped (a view: read only)."""
        return self._pose[2, : self.n]

    @property
    def odom(self) -> np.ndarray:
        """Wheel-odometry poses, shape (N, 3) (a view: read only)."""
        return self._pose[:, self.n :].T

    def set_wheels(self, i: int, w_left: float, w_right: float) -> None:
        """Command robot ``i``'s wheel speeds (rad/s), clipped to its ``wheel_max``
        (:func:`clip_wheels`, inline: once per command of every robot)."""
        m = self._wmax[i]
        if m is not None:  # max(-m, min(m, w)) as the two comparisons it makes, without the calls
            w_left = w_left if w_left < m else m
            w_left = w_left if w_left > -m else -m
            w_right = w_right if w_right < m else m
            w_right = w_right if w_right > -m else -m
        wheels = self.wheels
        wheels[i, 0] = w_left
        wheels[i, 1] = w_right
        self._vw = self._arc = None

    def odometry(self, i: int) -> tuple[float, float, float, float, float]:
        """Robot ``i``'s wheel odometry (x m, y m, theta rad) and wheel angles (left, right, rad),
        as floats: what its reply carries."""
        ox, oy, oth = self._pose[:, self.n + i].tolist()
        pl, pr = self.pos[i].tolist()
        return ox, oy, oth, pl, pr

    def odometry_packed(self, i: int) -> bytes | None:
        """:meth:`odometry` packed as a reply carries it
        (:data:`robot_bridge.links.udp.robot.ODOMETRY`: five big-endian doubles, 40 bytes), or
        None when one of them is not finite (for the caller's own checks).  Every robot's is
        packed at once, at the first call after a step: the odometry only moves at a step,
        while each robot's reply reads it several times a step."""
        if self._packed is None:
            n = self.n
            odo = np.empty((n, 5), dtype=">f8")
            odo[:, :3] = self._pose[:, n:].T
            odo[:, 3:] = self.pos
            self._packed = (odo.tobytes(), np.isfinite(odo).all(axis=1).tolist())
        raw, finite = self._packed
        return raw[40 * i : 40 * i + 40] if finite[i] else None

    def halt(self) -> None:
        """Zero every robot's wheels."""
        self.wheels[:] = 0.0
        self._vw = self._arc = None

    def _velocities(self) -> tuple[np.ndarray, np.ndarray]:
        """(v, w) over the true poses then the odometry (2N each; m/s, rad/s), kept while the
        wheels are: the odometry's ``vo = 0.5 r (wr + wl)``, ``wo = r (wr - wl) / b``, the true
        poses' ``keep vo + disturbance`` (the same operations in the same order as
        :func:`base_step`, written into the halves of one array)."""
        if self._vw is None:  # into the buffers made once: read under the lock, used at once
            wl, wr = self._wl, self._wr
            v, w, vt, vo, wt, wo = self._vw_buf
            np.multiply(self._half_r, wr + wl, out=vo)
            np.add(np.multiply(self._keep, vo, out=vt), self._dist_v, out=vt)
            np.divide(np.multiply(self._r, np.subtract(wr, wl, out=wo), out=wo), self._b, out=wo)
            np.add(np.multiply(self._keep, wo, out=wt), self._dist_w, out=wt)
            self._vw = (v, w)
        return self._vw

    def _terms(self, dt: float) -> tuple:
        """(ds, half, increments) of a step of ``dt`` s: the terms of
        :func:`~adp_service.core.plant.unicycle_step`, computed as it does, and the increments
        of the headings (``w dt``) and the wheel angles (``wheels dt``), in the layout of the
        state buffer's last two rows; kept while the wheels and ``dt`` are."""
        if self._arc is None or self._arc[0] != dt:
            v, w = self._velocities()
            half = 0.5 * w * dt
            # np.sinc(half / pi) as numpy computes it (sin(y) / y, y = pi x, x = 0 taken as eps),
            # without its per-call dtype look-ups
            y = math.pi * (half / math.pi)
            y = np.where(y, y, _EPS)
            ds = v * dt * (np.sin(y) / y)
            np.multiply(w, dt, out=self._inc_rows[0])
            np.multiply(self._wflat, dt, out=self._inc_rows[1])
            self._arc = (dt, ds, half, self._inc)
        return self._arc[1:]

    def step(self, dt: float) -> None:
        """Advance every robot ``dt`` seconds with its wheels held: each position by
        ``ds cos(mid)`` and ``ds sin(mid)`` (``mid`` the heading half a turn on), then each heading
        and wheel angle by its increment, in one array operation each."""
        ds, half, inc = self._terms(dt)
        mid, trig = self._mid, self._trig
        np.add(self._heading, half, out=mid)
        np.cos(mid, out=trig[0])
        np.sin(mid, out=trig[1])
        trig *= ds
        self._xy += trig
        self._angles += inc
        self.time += dt
        self._packed = None

    def pose_ahead(self, dt: float):
        """True poses ``dt`` seconds after the last step, the wheels held: arrays (x, y, theta)."""
        if dt <= 0.0:
            return self.x.copy(), self.y.copy(), self.theta.copy()
        v, w = self._velocities()
        n = self.n
        return unicycle_step(self.x, self.y, self.theta, v[:n], w[:n], dt)

    def state(self, i: int) -> BaseState:
        """Robot ``i``'s state as a :class:`BaseState`."""
        o, p = self.odom[i], self.pos[i]
        return BaseState(
            float(self.x[i]),
            float(self.y[i]),
            float(self.theta[i]),
            float(o[0]),
            float(o[1]),
            float(o[2]),
            float(p[0]),
            float(p[1]),
        )
