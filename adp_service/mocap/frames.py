"""What every pose source shares: the floor plane, the heading, and the checks on a body pose.

A motion-capture system reports a rigid body as a 3-D position and a unit
quaternion in its own world frame.  The controller wants a planar pose on
the floor: ``x``, ``y`` (m) and the heading ``theta`` (rad, counter-clockwise
from +x seen from above).  Which world axis points up is a property of the
source:

``y`` (OptiTrack Motive's default, right-handed, +Y up)
    floor axes ``x = X``, ``y = -Z`` (so that ``x × y = +Y``: the floor frame
    is right-handed seen from above), heading = rotation about +Y.
``z`` (Motive with "Up Axis: Z", and ROS REP 103)
    floor axes ``x = X``, ``y = Y``, heading = rotation about +Z.

The heading is the direction of the body's local +x axis projected on the
floor: create the rigid body in Motive with the robot facing the world +X
axis (or align its pivot that way), so that heading 0 is "facing +X".

:func:`floor_pose` does the projection and rejects what a ground robot
cannot be: a zero or far-from-unit quaternion, a body tilted more than 60°
(its +x axis nearly vertical, so the heading is meaningless), non-finite
numbers, or coordinates beyond the message bounds.  :func:`body_quaternion`
and :func:`world_position` are the inverse, for emulators and tests.
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

__all__ = [
    "UpAxis",
    "UP_AXES",
    "Rejected",
    "FloorPose",
    "floor_pose",
    "body_quaternion",
    "world_position",
    "resolve_up_axis",
    "MAX_COORD",
    "MIN_LEVEL",
]

UpAxis = Literal["y", "z"]
UP_AXES: tuple[str, ...] = ("y", "z")

MAX_COORD = 1e4
"""Largest coordinate a Pose message accepts, m (messages.Coord)."""

MIN_LEVEL = 0.5
"""Smallest floor-plane length of the body's unit +x axis: cos(60°).  Below it
the body is tilted more than 60° and its heading is not trusted."""

_QUAT_TOL = 0.1  # |q|² must be within 1 ± this (Motive sends unit quaternions as float32)


class Rejected(ValueError):
    """A sample that cannot become a Pose; ``reason`` is a short category for the counters."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class FloorPose(NamedTuple):
    """A pose on the floor: x, y in metres, theta in radians in (-pi, pi]."""

    x: float
    y: float
    theta: float


def resolve_up_axis(setting: str, kind: str) -> UpAxis:
    """The up axis for a source: ``setting`` ``y`` or ``z``, or ``auto``.

    ``auto`` is ``y`` for NatNet (Motive's default) and ``z`` for ROS 2
    (REP 103).

    Raises
    ------
    ValueError
        ``setting`` is none of ``auto``, ``y``, ``z``.
    """
    if setting == "auto":
        return "z" if kind == "ros2" else "y"
    if setting not in UP_AXES:
        raise ValueError(f"up axis must be auto, y or z, got {setting!r}")
    return setting  # type: ignore[return-value]


def floor_pose(
    pos: tuple[float, float, float], quat: tuple[float, float, float, float], up: UpAxis
) -> FloorPose:
    """Project a 3-D body pose on the floor.

    Parameters
    ----------
    pos : (X, Y, Z)
        Body position in the source's world frame, metres.
    quat : (qx, qy, qz, qw)
        Body orientation, a unit quaternion (scalar last, as NatNet and ROS send it).
    up : {"y", "z"}
        The source's up axis (see the module docstring).

    Returns
    -------
    FloorPose
        x, y (m) and theta (rad, counter-clockwise from +x seen from above).

    Raises
    ------
    Rejected
        ``nonfinite`` (NaN or infinity), ``range`` (a coordinate beyond
        ±10 km), ``quaternion`` (|q|² not within 1 ± 0.1), ``tilt`` (the
        body's +x axis more than 60° out of the floor plane).
    """
    X, Y, Z = pos
    qx, qy, qz, qw = quat
    if not all(math.isfinite(v) for v in (X, Y, Z, qx, qy, qz, qw)):
        raise Rejected("nonfinite", f"position {pos} or orientation {quat} is not finite")
    n2 = qx * qx + qy * qy + qz * qz + qw * qw
    if abs(n2 - 1.0) > _QUAT_TOL:
        raise Rejected(
            "quaternion", f"orientation {quat} is not a unit quaternion (|q|² = {n2:.3g})"
        )
    # The body's +x axis in the world frame: first column of the rotation matrix
    # (homogeneous of degree 2 in q, so divided by |q|² it is exact for any norm).
    fx = (qw * qw + qx * qx - qy * qy - qz * qz) / n2
    fy = 2.0 * (qx * qy + qw * qz) / n2
    fz = 2.0 * (qx * qz - qw * qy) / n2
    if up == "y":
        x, y, hx, hy = X, -Z, fx, -fz
    elif up == "z":
        x, y, hx, hy = X, Y, fx, fy
    else:
        raise ValueError(f"up axis must be y or z, got {up!r}")
    if abs(x) > MAX_COORD or abs(y) > MAX_COORD:
        raise Rejected("range", f"floor position ({x:.6g}, {y:.6g}) m is beyond ±{MAX_COORD:g} m")
    level = math.hypot(hx, hy)
    if level < MIN_LEVEL:
        tilt = math.degrees(math.acos(min(1.0, level)))
        raise Rejected(
            "tilt", f"body tilted {tilt:.0f}° out of the floor plane (limit 60°): heading undefined"
        )
    return FloorPose(float(x), float(y), math.atan2(hy, hx))


def body_quaternion(theta: float, up: UpAxis) -> tuple[float, float, float, float]:
    """The quaternion (qx, qy, qz, qw) of a level body with heading ``theta`` (rad) about the up
    axis."""
    s, c = math.sin(theta / 2.0), math.cos(theta / 2.0)
    if up == "y":
        return (0.0, s, 0.0, c)
    if up == "z":
        return (0.0, 0.0, s, c)
    raise ValueError(f"up axis must be y or z, got {up!r}")


def world_position(
    x: float, y: float, up: UpAxis, height: float = 0.0
) -> tuple[float, float, float]:
    """The world position (X, Y, Z) of floor point (x, y) m at ``height`` m above the floor."""
    if up == "y":
        return (x, height, -y)
    if up == "z":
        return (x, y, height)
    raise ValueError(f"up axis must be y or z, got {up!r}")
