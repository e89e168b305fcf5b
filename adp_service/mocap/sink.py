"""Where every pose source delivers: ordering and clock checks, Pose publication, counters.

A source calls :meth:`PoseSink.frame` once per frame (NatNet) or sample
(ROS 2) it decoded (or :meth:`~PoseSink.reject` with ``packet=True`` for one
it could not decode), then for each body of a robot either
:meth:`~PoseSink.publish`, :meth:`~PoseSink.untracked` or
:meth:`~PoseSink.reject`; bodies that belong to no robot go to
:meth:`~PoseSink.unmatched`, packets that do not decode to
:meth:`~PoseSink.reject` without a robot.  The sink refuses a capture time
not after the robot's previous one (``order``: the controller would refuse
it too) or more than ``max_skew`` seconds away from this host's clock
(``clock``: the source's clock is not synchronised with ours), numbers each
robot's poses from 1, stamps them with the send time and publishes them
(with the per-robot keys on).  With frames on, the source also hands every
pose the sink admitted to a :class:`FrameSink`, which publishes one
PoseFrame per capture (:mod:`~adp_service.mocap.assemble`).  Thread-safe:
the ROS 2 source calls them from Zenoh's callback threads.
"""

from __future__ import annotations

import math
import threading
import time
from collections import defaultdict, deque
from collections.abc import Callable

import numpy as np

from adp_service.messages import SCHEMA_VERSION, Pose, PoseFrame, encode

from .assemble import FrameAssembler
from .frames import FloorPose

__all__ = ["PoseSink", "FrameSink", "MAX_SKEW"]

MAX_SKEW = 1.0
"""A capture time further than this from the host's clock is refused, s."""

_AGE_SAMPLES = 20000


def _age_figures(ages) -> dict:
    """n, p50, p99 and max of capture-to-publish ages, ms (None without any)."""
    a = np.asarray(ages, dtype=float)
    return {
        "n": int(a.size),
        "p50": float(np.percentile(a, 50)) if a.size else None,
        "p99": float(np.percentile(a, 99)) if a.size else None,
        "max": float(a.max()) if a.size else None,
    }


class _Robot:
    def __init__(self, rid: str, body: str):
        self.id = rid
        self.body = body
        self.seq = 0
        self.last_capture: float | None = None
        self.published = 0
        self.untracked = 0
        self.rejected: dict[str, int] = defaultdict(int)
        self.ages: deque[float] = deque(maxlen=_AGE_SAMPLES)
        self.tracking: bool | None = None
        self.name = rid if body == rid else f"{rid} ({body})"


class PoseSink:
    """Publish poses for a set of robots.

    Parameters
    ----------
    bodies : dict
        Robot id -> the body name or ID it is tracked as (for the stats).
    put : callable or None
        ``put(robot_id, payload)`` publishes an encoded Pose on the robot's pose key; None when
        the per-robot keys are off (poses are then only admitted, for the frames).
    rejects : RejectLog
        Counts every reject by key and reason and writes throttled ``reject`` events.
    clock : callable
        Unix time, s (``time.time``; tests pass their own).
    max_skew : float
        Refuse capture times further than this from ``clock()``, s.
    event_interval : float
        At most one "tracking lost" and one "tracked" event per robot per this many seconds.
    """

    def __init__(
        self,
        bodies: dict[str, str],
        put: Callable[[str, bytes], None] | None,
        rejects,
        clock=time.time,
        max_skew: float = MAX_SKEW,
        event_interval: float = 1.0,
    ):
        self._robots = {rid: _Robot(rid, body) for rid, body in bodies.items()}
        self._put = put
        self._rejects = rejects
        self._clock = clock
        self.max_skew = max_skew
        self._lock = threading.Lock()
        self.frames = 0
        self.unmatched_bodies = 0
        self.rejected: dict[str, int] = defaultdict(int)
        self._said: dict[tuple, float] = {}
        self.event_interval = event_interval

    def _due(self, what: tuple) -> bool:
        """At most one tracking event of a kind per robot per ``event_interval`` (a flickering body
        must not flood)."""
        now = time.monotonic()
        with self._lock:
            if now - self._said.get(what, -1e9) < self.event_interval:
                return False
            self._said[what] = now
            return True

    def frame(self, key: str) -> None:
        """Count one decoded frame or sample arriving on ``key``."""
        self._rejects.counters.ok(key)
        with self._lock:
            self.frames += 1

    def unmatched(self, n: int = 1) -> None:
        """Count bodies that belong to no configured robot."""
        with self._lock:
            self.unmatched_bodies += n

    def reject(
        self, key: str, reason: str, detail: str, robot: str = "", packet: bool = True
    ) -> None:
        """Count a refused packet (``packet``) or body pose of a decoded frame, by ``reason``; maybe
        log it.

        Packets are also counted per key in the node's Counters (received and
        rejected); body poses only here, so a frame is received once.
        """
        with self._lock:
            self.rejected[reason] += 1
            if robot in self._robots:
                self._robots[robot].rejected[reason] += 1
        if packet:
            self._rejects.reject(key, reason, detail, robot=robot)
        else:
            self._rejects.note("reject", key, reason, detail, robot=robot)

    def untracked(self, key: str, robot: str) -> None:
        """The robot's body is in the frame but not tracked: skip it (and say so once per loss)."""
        with self._lock:
            r = self._robots[robot]
            r.untracked += 1
            lost = r.tracking is not False
            r.tracking = False
        if lost and self._due(("lost", robot)):
            self._rejects.log.log(
                "tracking",
                f"{r.name}: tracking lost; poses withheld until it is back",
                level="warn",
                robot=robot,
            )

    def in_window(self, capture_time: float, now: float | None = None) -> bool:
        """Whether ``capture_time`` (Unix s) is within ``max_skew`` of this host's clock (or of
        ``now``)."""
        return abs(capture_time - (self._clock() if now is None else now)) <= self.max_skew

    def admit(self, key: str, robot: str, capture_time: float) -> int | None:
        """Judge a pose of ``robot`` captured at ``capture_time`` (Unix s): its sequence number,
        or None when it is refused (``clock``, ``order``: counted and maybe logged here)."""
        now = self._clock()
        if not self.in_window(capture_time, now):
            self.reject(
                key,
                "clock",
                f"capture time {capture_time:.6f} is {capture_time - now:+.3f} s from this "
                f"host's clock (limit ±{self.max_skew:g} s): are the clocks synchronised?",
                robot,
                packet=False,
            )
            return None
        with self._lock:
            r = self._robots[robot]
            if r.last_capture is not None and capture_time <= r.last_capture:
                order = (
                    f"capture time {capture_time:.6f} not after the last one ({r.last_capture:.6f})"
                )
            else:
                order = None
                r.last_capture = capture_time
                r.seq += 1
                seq = r.seq
                found = r.tracking is not True
                r.tracking = True
        if order is not None:
            self.reject(key, "order", order, robot, packet=False)
            return None
        if found and self._due(("found", robot)):
            self._rejects.log.log("tracking", f"{r.name}: tracked, publishing poses", robot=robot)
        return seq

    def publish(self, key: str, robot: str, pose: FloorPose, capture_time: float) -> bool:
        """Publish one pose (x, y m; theta rad) captured at ``capture_time`` (Unix s); False if
        refused (:meth:`admit`).  Without a ``put`` (no per-robot keys) the pose is only
        admitted."""
        seq = self.admit(key, robot, capture_time)
        if seq is None:
            return False
        if self._put is None:
            return True
        r = self._robots[robot]
        stamp = self._clock()
        self._put(
            robot,
            encode(
                Pose(
                    schema=SCHEMA_VERSION,
                    robot=robot,
                    seq=seq,
                    stamp=stamp,
                    x=pose.x,
                    y=pose.y,
                    theta=pose.theta,
                    capture_time=capture_time,
                )
            ),
        )
        with self._lock:
            r.published += 1
            r.ages.append((stamp - capture_time) * 1e3)
        return True

    def stats(self) -> dict:
        """Counters and per-robot figures for ``mocap-stats.json``."""
        with self._lock:
            robots = {}
            for r in self._robots.values():
                robots[r.id] = {
                    "body": r.body,
                    "published": r.published,
                    "untracked_skipped": r.untracked,
                    "rejected": dict(r.rejected),
                    "last_capture_time": r.last_capture,
                    "capture_to_publish_ms": _age_figures(r.ages),
                }
            return {
                "frames": self.frames,
                "bodies_published": sum(r.published for r in self._robots.values()),
                "untracked_skipped": sum(r.untracked for r in self._robots.values()),
                "unmatched_bodies": self.unmatched_bodies,
                "rejected": dict(self.rejected),
                "rejected_total": sum(self.rejected.values()),
                "robots": robots,
            }


class FrameSink:
    """Publish one PoseFrame per capture on ``{prefix}/mocap/frame``.  Thread-safe.

    The source hands each pose :meth:`PoseSink.admit` took to :meth:`update` and calls
    :meth:`emit` once per capture (NatNet: after each frame, with its capture time and number;
    ROS 2: from a timer at the capture rate, without).  The columns come from a
    :class:`~adp_service.mocap.assemble.FrameAssembler` over every robot of the config.

    Parameters
    ----------
    ids : list of str
        The robots, in the config's order.
    pose_timeout : float
        ``controller.pose_timeout``, s (see :class:`FrameAssembler`).
    put : callable
        ``put(payload)`` publishes an encoded PoseFrame.
    source : str
        The frames' ``robot`` header field: who sends them.
    clock : callable
        Unix time, s.
    """

    def __init__(
        self,
        ids: list[str],
        pose_timeout: float,
        put: Callable[[bytes], None],
        source: str = "mocap",
        clock=time.time,
    ):
        self._asm = FrameAssembler(ids, pose_timeout)
        self._put = put
        self._source = source
        self._clock = clock
        self._lock = threading.Lock()
        self.published = 0
        self._ages: deque[float] = deque(maxlen=_AGE_SAMPLES)
        self._since = 0.0  # clock when the first pose since the last frame came
        self._last_emit = -math.inf  # clock when the last frame went out
        self.min_gap = 0.0
        """s: an eager frame comes at least this long after the last one (a feed faster than
        expected is held to 1 / min_gap frames a second; the poses then wait for
        :meth:`emit_overdue`)."""

    def update(self, robot: str, pose: FloorPose, capture_time: float, eager: bool = False) -> bool:
        """An admitted pose of ``robot`` (x, y m; theta rad) captured at ``capture_time``
        (Unix s).  With ``eager`` (one sample per body: ROS 2), the frame is published as soon
        as every body has a new pose; True when this update published one."""
        with self._lock:
            now = self._clock()
            if not self._asm.pending():
                self._since = now
            self._asm.update(robot, pose.x, pose.y, pose.theta, capture_time)
            complete = eager and self._asm.complete() and now - self._last_emit >= self.min_gap
        return self.emit() if complete else False

    def emit_overdue(self, period: float) -> bool:
        """Publish the frame of the poses waiting if the first of them came ``period`` s ago or
        more (a body lost or late: the others are not held back); False otherwise."""
        with self._lock:
            due = self._asm.pending() and self._clock() - self._since >= period
        return self.emit() if due else False

    def emit(self, capture_time: float | None = None, frame: int | None = None) -> bool:
        """Take the next frame and publish it; False when there is none
        (:meth:`FrameAssembler.take`)."""
        with self._lock:
            cols = self._asm.take(
                capture_time, frame if frame is None or frame >= 0 else None, self._clock()
            )
            if cols is None:
                return False
            self.published += 1
            seq = self.published
            self._last_emit = self._clock()
        stamp = self._clock()
        # FrameColumns holds PoseFrame's fields after the header, in its order
        self._put(encode(PoseFrame(SCHEMA_VERSION, self._source, seq, stamp, *cols)))
        with self._lock:
            self._ages.append((stamp - cols.capture_time) * 1e3)
        return True

    def stats(self) -> dict:
        """``frames_out`` of ``mocap-stats.json``: frames published, ticks without one, bodies
        sent stale or dropped as ahead, valid entries per robot, capture-to-publish age."""
        with self._lock:
            out = self._asm.stats()
            out["published"] = out.pop("frames")
            out["capture_to_publish_ms"] = _age_figures(self._ages)
        return out
