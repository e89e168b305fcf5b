"""Poses from ROS 2 PoseStamped samples on Zenoh keys (zenoh-bridge-ros2dds), to Pose messages.

One subscriber per robot on ``mocap.topic`` with ``{body}`` replaced by the
robot's ``mocap_body`` (default its id), leading and trailing slashes
removed: the key zenoh-bridge-ros2dds gives the ROS 2 topic.  Each sample
is decoded (:func:`~adp_service.mocap.ros2_pose.decode_pose_stamped`),
projected on the floor with the configured up axis (z by default: ROS
REP 103) and published with ``header.stamp`` as the capture time.  A
PoseStamped has no tracking flag: when the tracker loses a body, its
driver stops publishing and the controller's ``pose_timeout`` stops the
robot.  The callbacks run in Zenoh's threads; the sink is thread-safe.

With frames on (``cfg.use_frames()``) every admitted pose also goes to a
:class:`~adp_service.mocap.sink.FrameSink`: a PoseFrame goes out as soon as
every robot has a new pose, or, for a capture some robot missed, once its
first pose has waited a period of ``mocap.frame_rate_hz`` (default
``controller.rate_hz``): the latest pose of every robot, ``valid = false``
for a robot with no new pose since the last frame or one more than
``controller.pose_timeout`` older than the frame
(:class:`~adp_service.mocap.assemble.FrameAssembler`).
"""

from __future__ import annotations

import re
import threading
import time

from adp_service.config import ConfigError, RobotConfig
from adp_service.transport import undeclare_all

from .frames import Rejected, UpAxis, floor_pose
from .ros2_pose import decode_pose_stamped

__all__ = ["Ros2Source", "topic_keys"]

_BAD_KEY = re.compile(r"[*$?#\s]|//")


def topic_keys(template: str, robots: list[RobotConfig]) -> dict[str, str]:
    """Robot id -> the Zenoh key of its PoseStamped topic.

    Raises
    ------
    ConfigError
        A key is empty or not a plain Zenoh key, or two robots share one
        (a template without ``{body}`` and more than one robot).
    """
    keys: dict[str, str] = {}
    for r in robots:
        body = r.mocap_body if r.mocap_body is not None else r.id
        key = template.replace("{body}", body).strip("/")
        if not key or _BAD_KEY.search(key) or "{" in key or "}" in key:
            raise ConfigError(
                f"mocap.topic {template!r} gives the key {key!r} for robot {r.id}: not a plain "
                "Zenoh key (no '//', '*', '$', '?', '#', spaces or braces other than {body})"
            )
        if key in keys.values():
            other = next(k for k, v in keys.items() if v == key)
            raise ConfigError(
                f"robots {other!r} and {r.id!r} share the mocap key {key!r}: put {{body}} in "
                "mocap.topic or give them different mocap_body"
            )
        keys[r.id] = key
    return keys


class Ros2Source:
    """Subscribe to every robot's PoseStamped key and publish its poses.

    Parameters
    ----------
    session : zenoh.Session
        The node's session.
    template : str
        ``mocap.topic``.
    robots : list of RobotConfig
        The robots to track.
    up : {"y", "z"}
        The up axis of the published poses.
    sink : PoseSink
        Where poses and rejects go.
    frames : FrameSink, optional
        With frames on: every admitted pose goes there too, and :meth:`run_frames` publishes
        one PoseFrame per period.
    """

    def __init__(
        self, session, template: str, robots: list[RobotConfig], up: UpAxis, sink, frames=None
    ):
        self.keys = topic_keys(template, robots)
        self.session = session
        self.up = up
        self.sink = sink
        self.frames = frames
        self.labels = {r.id: (r.mocap_body if r.mocap_body is not None else r.id) for r in robots}
        self._subs = []

    def start(self) -> None:
        """Declare the subscribers (samples are handled as they arrive, in Zenoh's threads)."""
        for robot, key in self.keys.items():
            self._subs.append(
                self.session.declare_subscriber(
                    key, lambda s, r=robot, k=key: self._on_sample(s, r, k)
                )
            )

    def stop(self) -> None:
        undeclare_all(*self._subs)
        self._subs.clear()

    def _on_sample(self, sample, robot: str, key: str) -> None:
        try:
            p = decode_pose_stamped(sample.payload.to_bytes())
        except Rejected as e:
            self.sink.reject(key, e.reason, f"{self.labels[robot]}: {e.detail}", robot)
            return
        self.sink.frame(key)
        try:
            pose = floor_pose(p.position, p.orientation, self.up)
        except Rejected as e:
            self.sink.reject(
                key, e.reason, f"{self.labels[robot]}: {e.detail}", robot, packet=False
            )
            return
        if self.sink.publish(key, robot, pose, p.stamp) and self.frames is not None:
            self.frames.update(robot, pose, p.stamp, eager=True)

    def run_frames(self, rate_hz: float, stop: threading.Event) -> None:
        """Thread body until ``stop``: the frames of captures that did not complete.

        A frame goes out from the callback that brings the last body of a capture
        (:meth:`FrameSink.update` with ``eager``); this thread, every half period of
        ``rate_hz``, sends the poses that have waited a whole period for bodies that did not
        come (lost or late), so one silent topic does not hold back the others.  (A timer
        alone, at the rate of the feed, beat against it: some 10 % of captures were merged
        into the next tick, and bodies still in flight were sent invalid.)  Eager frames come at
        most every half period: a feed faster than ``rate_hz`` gets at most twice that rate."""
        period = 1.0 / rate_hz
        tick = period / 2
        self.frames.min_gap = tick  # at most twice the expected rate from a faster feed
        nxt = time.monotonic() + tick
        while not stop.is_set():
            delay = nxt - time.monotonic()
            if delay > 0 and stop.wait(delay):
                return
            self.frames.emit_overdue(period)
            nxt += tick
            if nxt <= time.monotonic():
                nxt = time.monotonic() + period

    def stats(self) -> dict:
        return {"keys": dict(self.keys), "up_axis": self.up}
