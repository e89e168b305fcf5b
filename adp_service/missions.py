"""Missions, pure: the per-robot state machine, request validation and trajectories that start
where the robot is.  No I/O, no clock: the controller (:mod:`adp_service.service`) feeds it.

* :class:`MissionMachine` is one robot's mission state (``idle``, ``following``, ``paused``,
  ``done``, ``failed``) and the only place its transitions are decided; a request that does not
  apply raises :class:`MissionRefused` and changes nothing.
* :func:`plan_follow` turns a :class:`~adp_service.messages.MissionFollow` request into a
  :class:`Plan` (the reference to track from mission time 0, its length, the lead-in within it),
  or refuses it naming what is wrong (a CSV row, a waypoint, a field).
* :func:`route` drives from a pose through points in straight legs, turning in place between
  them; the lead-in is a route to the trajectory's start, and so is a waypoint mission.
  :class:`Moved` is a trajectory moved rigidly, :class:`Chained` a lead-in followed by a
  trajectory from a time offset (or by a hold at the lead-in's end).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

from .core import DiffDrive, Limits, named_trajectory, wrap_angle
from .core import reference as traj
from .messages import MISSION_STATES, MissionFollow

__all__ = [
    "MISSION_STATES",
    "MissionRefused",
    "MissionMachine",
    "Plan",
    "NAMED",
    "named_trajectory",
    "plan_follow",
    "route",
    "check_reference_limits",
    "check_profile_limits",
    "Moved",
    "Chained",
    "LEAD_SPEED",
    "LEAD_TURN",
]

LEAD_SPEED = 0.2
"""m/s of a lead-in's straight leg (at most half the robot's v_max)."""
LEAD_TURN = 1.0
"""rad/s of a lead-in's or a waypoint route's turn in place (at most half the robot's w_max)."""
MIN_LEG = 0.005
"""m: a lead-in or waypoint leg shorter than this is not driven (the robot is there already)."""
MIN_TURN = 1e-3
"""rad: a turn smaller than this is not made."""
MAX_START_AHEAD = 3600.0
"""s: how far ahead ``start_at`` may lie."""

NAMED: dict[str, float] = {"paper-sim": 60.0, "paper-exp": 60.0, "figure-eight": 40.0}
"""The named trajectories a mission may ask for, and each one's own length (s)."""


class MissionRefused(ValueError):
    """A request that cannot be carried out; nothing changed.

    ``reason`` is a short code for counters and clients (``busy``, ``no_mission``,
    ``not_paused``, ``bad_trajectory``, ``bad_request``, ``no_pose``; the service adds
    ``no_link``, ``shutting_down``, ``not_owned``); the message is one line.
    """

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


# --- the state machine ---------------------------------------------------------------------------

_TRANSITIONS: dict[tuple[str, str], str] = {
    ("idle", "follow"): "following",
    ("done", "follow"): "following",
    ("failed", "follow"): "following",
    ("following", "pause"): "paused",
    ("paused", "resume"): "following",
    ("following", "stop"): "done",
    ("paused", "stop"): "done",
    ("following", "complete"): "done",
    ("following", "fail"): "failed",
    ("paused", "fail"): "failed",
}
"""(state, event) -> next state; any other pair is refused."""

_REFUSALS = {
    "pause": ("no_mission", "no mission is following (state {state})"),
    "resume": ("not_paused", "no mission is paused (state {state})"),
    "stop": ("no_mission", "no mission is running (state {state})"),
    "follow": ("busy", "mission {mission!r} is {state}: set replace to take over"),
}


class MissionMachine:
    """One robot's mission state: ``state``, the ``mission`` it is about and ``why`` it ended.

    Each method applies one event and returns ``(old, new)`` state for the event log; an event
    the state does not allow raises :class:`MissionRefused` and changes nothing.  ``follow``
    with ``replace`` takes over a running or paused mission (the caller ends it as ``replaced``
    first).
    """

    def __init__(self) -> None:
        self.state = "idle"
        self.mission = ""
        self.why = ""

    @property
    def active(self) -> bool:
        """A mission is following or paused."""
        return self.state in ("following", "paused")

    def check(self, event: str, replace: bool = False) -> None:
        """Raise :class:`MissionRefused` unless ``event`` may happen now (nothing changes)."""
        if event == "follow" and replace and self.active:
            return
        if (self.state, event) not in _TRANSITIONS:
            reason, text = _REFUSALS.get(event, ("bad_request", "{event} not allowed in {state}"))
            raise MissionRefused(
                reason, text.format(state=self.state, mission=self.mission, event=event)
            )

    def _go(self, event: str, why: str = "", replace: bool = False) -> tuple[str, str]:
        self.check(event, replace)
        old = self.state
        self.state = "following" if event == "follow" else _TRANSITIONS[(old, event)]
        self.why = why
        return old, self.state

    def follow(self, mission: str, replace: bool = False) -> tuple[str, str]:
        old = self._go("follow", replace=replace)
        self.mission = mission
        return old

    def pause(self) -> tuple[str, str]:
        return self._go("pause")

    def resume(self) -> tuple[str, str]:
        return self._go("resume")

    def stop(self) -> tuple[str, str]:
        return self._go("stop", "stopped")

    def complete(self) -> tuple[str, str]:
        return self._go("complete", "completed")

    def fail(self, why: str) -> tuple[str, str]:
        return self._go("fail", why)


# --- trajectories that start where the robot is ---------------------------------------------------


class Moved:
    """``reference`` moved rigidly so that its pose at ``t0`` lands on ``pose`` (x m, y m, theta
    rad): every point rotated about the reference's point at ``t0`` by the heading difference,
    then translated.  Velocities are unchanged."""

    def __init__(self, reference: traj.Trajectory, t0: float, pose: Sequence[float]):
        self.reference = reference
        self.breakpoints = reference.breakpoints
        r0 = reference.sample(t0)
        self._r0 = (r0.x, r0.y)
        self._to = (float(pose[0]), float(pose[1]))
        self._dth = float(pose[2]) - r0.theta
        self._c, self._s = math.cos(self._dth), math.sin(self._dth)

    def sample(self, t: float) -> traj.RefSample:
        r = self.reference.sample(t)
        dx, dy = r.x - self._r0[0], r.y - self._r0[1]
        return traj.RefSample(
            self._to[0] + self._c * dx - self._s * dy,
            self._to[1] + self._s * dx + self._c * dy,
            r.theta + self._dth,
            r.v,
            r.w,
        )


class Chained:
    """``lead`` for ``t < t_lead``, then ``then`` from its time ``offset`` on (``then`` None: hold
    still at the lead's end pose).  ``lead`` None (``t_lead`` 0): ``then`` from ``offset``."""

    def __init__(
        self,
        lead: traj.Trajectory | None,
        t_lead: float,
        then: traj.Trajectory | None,
        offset: float = 0.0,
    ):
        self.lead, self.t_lead, self.then, self.offset = lead, t_lead, then, offset
        bps: list[float] = list(lead.breakpoints) if lead is not None else []
        if lead is not None:
            bps.append(t_lead)
        if then is not None:
            bps += [b - offset + t_lead for b in then.breakpoints if b > offset]
        self.breakpoints = tuple(bps)
        self._end = lead.sample(t_lead) if lead is not None else None

    def sample(self, t: float) -> traj.RefSample:
        if self.lead is not None and t < self.t_lead:
            return self.lead.sample(t)
        if self.then is None:
            e = self._end
            assert e is not None
            return traj.RefSample(e.x, e.y, e.theta, 0.0, 0.0)
        return self.then.sample(t - self.t_lead + self.offset)


def route(
    pose: Sequence[float],
    points: Sequence[Sequence[float]],
    turn: float,
    end_heading: float | None = None,
) -> tuple[traj.PiecewiseReference | None, float]:
    """From ``pose`` (x, y, theta) through ``points`` ((x m, y m, speed m/s) each): for each leg a
    turn in place at ``turn`` rad/s to face the point, then a straight drive at its speed; last,
    a turn to ``end_heading`` (rad) if given.  Legs shorter than :data:`MIN_LEG` are skipped.

    Returns the route (None when there is nothing to drive) and its length, s.
    """
    x, y, th = (float(c) for c in pose)
    segs: list[traj.Segment] = []
    t = 0.0

    def turn_to(heading: float) -> None:
        nonlocal t, th
        d = float(wrap_angle(heading - th))
        if abs(d) > MIN_TURN:
            t += abs(d) / turn
            segs.append(traj.Segment(t, 0.0, math.copysign(turn, d)))
            th += d

    for px, py, v in points:
        d = math.hypot(px - x, py - y)
        if d < MIN_LEG:
            continue
        turn_to(math.atan2(py - y, px - x))
        t += d / v
        segs.append(traj.Segment(t, float(v), 0.0))
        x, y = float(px), float(py)
    if end_heading is not None:
        turn_to(end_heading)
    if not segs:
        return None, 0.0
    return traj.PiecewiseReference(pose, segs), t


# --- validation ---------------------------------------------------------------------------------


def _wheels_ok(v: float, w: float, limits: Limits, drive: DiffDrive) -> float | None:
    """The wheel speed (rad/s) ``(v, w)`` needs when it is above ``limits.wheel_max``, else None."""
    if limits.wheel_max is None:
        return None
    wl, wr = drive.to_wheels(v, w)
    peak = max(abs(wl), abs(wr))
    return peak if peak > limits.wheel_max * (1 + 1e-9) else None


def _over(v: float, w: float, limits: Limits, drive: DiffDrive) -> str | None:
    """What of the robot's limits ``(v, w)`` is above, in words, or None."""
    tol = 1 + 1e-9
    if abs(v) > limits.v_max * tol:
        return f"v = {v:g} m/s is above the robot's v_max {limits.v_max:g} m/s"
    if abs(w) > limits.w_max * tol:
        return f"w = {w:g} rad/s is above the robot's w_max {limits.w_max:g} rad/s"
    peak = _wheels_ok(v, w, limits, drive)
    if peak is not None:
        return (
            f"(v, w) = ({v:g}, {w:g}) needs {peak:.3g} rad/s at a wheel, above the robot's "
            f"wheel_max {limits.wheel_max:g} rad/s"
        )
    return None


def check_profile_limits(profile: traj.ProfileReference, limits: Limits, drive: DiffDrive) -> None:
    """Refuse (``bad_trajectory``) a profile with a row whose v or w is above the robot's limits,
    naming the row's line."""
    for line, v, w in zip(profile.lines, profile.v, profile.w):
        why = _over(float(v), float(w), limits, drive)
        if why:
            raise MissionRefused("bad_trajectory", f"csv line {line}: {why}")


def check_reference_limits(
    reference: traj.Trajectory,
    t0: float,
    t1: float,
    limits: Limits,
    drive: DiffDrive,
    step: float = 0.05,
) -> None:
    """Refuse (``bad_trajectory``) a reference that asks for more than the robot's limits
    anywhere in [t0, t1] (sampled every ``step`` s), naming the first such time."""
    n = max(1, int(math.ceil((t1 - t0) / step)))
    for k in range(n + 1):
        t = min(t0 + k * step, t1)
        r = reference.sample(t)
        why = _over(r.v, r.w, limits, drive)
        if why:
            raise MissionRefused("bad_trajectory", f"at trajectory time {t:.2f} s: {why}")


class Plan(NamedTuple):
    """What a follow request asks for, checked: ``reference`` to track from mission time 0,
    ``length`` (s) of the mission, ``lead_in`` (s) of it before the trajectory proper, and
    ``source`` in words (for the event log)."""

    reference: traj.Trajectory
    length: float
    lead_in: float
    source: str


def plan_follow(
    req: MissionFollow,
    pose: Sequence[float] | None,
    limits: Limits,
    drive: DiffDrive,
    laws: Sequence[str],
    now: float,
) -> Plan:
    """Check a follow request whole and build its :class:`Plan`, or raise :class:`MissionRefused`.

    ``pose`` is the robot's last pose (x, y, theta; None: none yet), ``limits`` and ``drive``
    the robot's, ``laws`` the laws a mission may ask for (the configured one first), ``now`` Unix
    s (for
    ``start_at``).  A CSV with a bad row is refused naming its line; a waypoint by its index.
    """
    given = [n for n, v in (("trajectory", req.trajectory), ("csv", req.csv)) if v]
    if req.waypoints:
        given.append("waypoints")
    if len(given) != 1:
        raise MissionRefused(
            "bad_request",
            "name exactly one of trajectory, csv, waypoints"
            + (f" (got {', '.join(given)})" if given else ""),
        )
    if req.law and req.law not in laws:
        raise MissionRefused(
            "bad_request", f"law {req.law!r} is not served here (served: {', '.join(laws)})"
        )
    if req.start_at > now + MAX_START_AHEAD:
        raise MissionRefused(
            "bad_request", f"start_at is {req.start_at - now:.0f} s ahead (at most 3600 s)"
        )
    if pose is None:
        raise MissionRefused("no_pose", "no pose of this robot yet: cannot start from where it is")
    lead_v = min(LEAD_SPEED, 0.5 * limits.v_max)
    turn = min(LEAD_TURN, 0.5 * limits.w_max)
    if req.waypoints:
        for i, (_, _, v) in enumerate(req.waypoints):
            if not v > 0:
                raise MissionRefused("bad_trajectory", f"waypoint {i}: speed {v:g} m/s is not > 0")
            why = _over(v, 0.0, limits, drive)
            if why:
                raise MissionRefused("bad_trajectory", f"waypoint {i}: {why}")
        if req.t_offset:
            raise MissionRefused("bad_request", "t_offset does not apply to waypoints")
        lead, t_route = route(pose, req.waypoints, turn)
        if lead is None:
            raise MissionRefused("bad_trajectory", "the waypoints are all where the robot is")
        length = req.duration or t_route
        return Plan(Chained(lead, t_route, None), length, 0.0, f"{len(req.waypoints)} waypoint(s)")
    if req.csv:
        try:
            ref: traj.Trajectory = traj.parse_profile_csv(req.csv)
        except traj.ProfileError as e:
            raise MissionRefused("bad_trajectory", f"csv {e}") from None
        assert isinstance(ref, traj.ProfileReference)
        check_profile_limits(ref, limits, drive)
        own = float(ref.t[-1])
        source = f"csv profile ({len(ref.t)} rows, {own:g} s)"
    else:
        ref = named_trajectory(req.trajectory)
        own = NAMED[req.trajectory]
        source = req.trajectory
    end = req.duration + req.t_offset if req.duration else own
    if req.t_offset >= end:
        raise MissionRefused(
            "bad_request", f"t_offset {req.t_offset:g} s is not before the end ({end:g} s)"
        )
    if not req.csv:
        check_reference_limits(ref, req.t_offset, end, limits, drive)
    r0 = ref.sample(req.t_offset)
    if req.start == "here":
        return Plan(
            Chained(None, 0.0, Moved(ref, req.t_offset, pose), req.t_offset),
            end - req.t_offset,
            0.0,
            source + ", moved to start here",
        )
    lead = None
    t_lead = 0.0
    if req.start == "lead_in":
        lead, t_lead = route(pose, [(r0.x, r0.y, lead_v)], turn, end_heading=r0.theta)
    return Plan(
        Chained(lead, t_lead, ref, req.t_offset),
        t_lead + end - req.t_offset,
        t_lead,
        source + (f", lead-in {t_lead:.2f} s" if lead is not None else ""),
    )
