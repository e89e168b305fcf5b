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

from typing import NamedTuple

import msgspec

from adp_service.config import RobotConfig, SimConfig
from adp_service.core.plant import DiffDrive, unicycle_step

__all__ = ["BaseParams", "BaseState", "clip_wheels", "base_step", "SimBase", "advance_to"]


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
