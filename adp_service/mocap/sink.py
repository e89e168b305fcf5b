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
robot's poses from 1, stamps them with the send time and publishes them.
Thread-safe: the ROS 2 source calls it from Zenoh's callback threads.
"""

from __future__ import annotations

import threading
import time
from collections import defaultdict, deque
from collections.abc import Callable

import numpy as np

from adp_service.messages import SCHEMA_VERSION, Pose, encode

from .frames import FloorPose

__all__ = ["PoseSink", "MAX_SKEW"]

MAX_SKEW = 1.0
"""A capture time further than this from the host's clock is refused, s."""

_AGE_SAMPLES = 20000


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
    put : callable
        ``put(robot_id, payload)`` publishes an encoded Pose on the robot's pose key.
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
        put: Callable[[str, bytes], None],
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

    def publish(self, key: str, robot: str, pose: FloorPose, capture_time: float) -> bool:
        """Publish one pose (x, y m; theta rad) captured at ``capture_time`` (Unix s); False if
        refused."""
        now = self._clock()
        if not (abs(capture_time - now) <= self.max_skew):
            self.reject(
                key,
                "clock",
                f"capture time {capture_time:.6f} is {capture_time - now:+.3f} s from this "
                f"host's clock (limit ±{self.max_skew:g} s): are the clocks synchronised?",
                robot,
                packet=False,
            )
            return False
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
            return False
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
        if found and self._due(("found", robot)):
            self._rejects.log.log("tracking", f"{r.name}: tracked, publishing poses", robot=robot)
        return True

    def stats(self) -> dict:
        """Counters and per-robot figures for ``mocap-stats.json``."""
        with self._lock:
            robots = {}
            for r in self._robots.values():
                a = np.asarray(r.ages, dtype=float)
                robots[r.id] = {
                    "body": r.body,
                    "published": r.published,
                    "untracked_skipped": r.untracked,
                    "rejected": dict(r.rejected),
                    "last_capture_time": r.last_capture,
                    "capture_to_publish_ms": {
                        "n": int(a.size),
                        "p50": float(np.percentile(a, 50)) if a.size else None,
                        "p99": float(np.percentile(a, 99)) if a.size else None,
                        "max": float(a.max()) if a.size else None,
                    },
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
