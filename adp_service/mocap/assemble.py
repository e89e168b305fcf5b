"""One PoseFrame per capture from the poses a source admitted: the columns, no I/O, no clock.

A motion-capture system captures every body at once; the fleet controller takes one
:class:`~adp_service.messages.PoseFrame` per capture.  :class:`FrameAssembler` holds, for a fixed
list of robots (the config's, in its order), the latest admitted pose of each body and whether
it is new since the last frame, and :meth:`~FrameAssembler.take` turns that into the columns of
the next frame:

* NatNet (one datagram holds every body): the source updates the bodies of one NatNet frame,
  then takes the frame with that frame's capture time and number.  A body the frame does not
  bring (untracked, refused, or missing) is ``valid = false``.
* ROS 2 (one topic per body): samples update their body as they arrive; a frame is taken,
  with no capture time given, as soon as every body has a new pose (:meth:`complete`), or by
  a timer once the first new pose has waited a capture period (a body lost or late).  The
  frame's capture time is then the newest capture time among the poses new since the last
  frame (one stamped far ahead of the frames' clock while others are not is left out:
  :meth:`~FrameAssembler.take`); a body with no new pose, or whose new pose is more than
  ``pose_timeout`` older than that, is ``valid = false``.  No frame is taken when no pose is
  new, or when the newest is not after the last frame's capture time (the new poses then wait
  for the next frame): the controller refuses a frame not after the last one.

An invalid body keeps the coordinates of its last admitted pose (0, 0, 0 before any), as the
sim's frames keep their last valid ones.  The order and clock checks of each pose stay the sink's
(:class:`~adp_service.mocap.sink.PoseSink`): the assembler only sees admitted poses.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

__all__ = ["FrameAssembler", "FrameColumns"]


class FrameColumns(NamedTuple):
    """The columns of one PoseFrame: ``frame`` number, ``capture_time`` (Unix s), and per robot
    id its ``x``, ``y`` (m), ``theta`` (rad) and ``valid`` flag (lists, one entry per id)."""

    frame: int
    capture_time: float
    ids: list[str]
    x: list[float]
    y: list[float]
    theta: list[float]
    valid: list[bool]


class FrameAssembler:
    """The latest pose of every robot, and the next frame of them.  Not thread-safe.

    Parameters
    ----------
    ids : sequence of str
        The robots, in the order of the frame's columns.
    pose_timeout : float
        A new pose this much (s) older than the frame's capture time is sent ``valid = false``.
    """

    def __init__(self, ids: Sequence[str], pose_timeout: float):
        if not pose_timeout > 0:
            raise ValueError(f"pose_timeout must be > 0 s, got {pose_timeout!r}")
        self.ids = list(ids)
        if len(set(self.ids)) != len(self.ids):
            raise ValueError(f"robot ids must be unique, got {self.ids}")
        self.pose_timeout = float(pose_timeout)
        self._pos = {r: i for i, r in enumerate(self.ids)}
        n = len(self.ids)
        self._xyt = np.zeros((3, n))  # last pose of each body, m, m, rad
        self._stamp = np.full(n, np.nan)  # its capture time, Unix s
        self._fresh = np.zeros(n, bool)  # a pose arrived since the last frame
        self.last_capture: float | None = None
        self.frames = 0  # frames taken
        self.empty = 0  # takes with no new pose
        self.held = 0  # takes whose capture time was not after the last frame's
        self.stale = 0  # new poses sent invalid: older than pose_timeout at the frame's time
        self.ahead = 0  # new poses dropped: ahead of the frames' clock (see take)
        self._last_now = 0.0  # the caller's clock at the last frame taken
        self.valid = np.zeros(n, np.int64)  # per robot: frames it was valid in

    def update(self, robot: str, x: float, y: float, theta: float, capture_time: float) -> None:
        """The newest admitted pose of ``robot`` (x, y m; theta rad), captured at
        ``capture_time`` (Unix s).  Raises KeyError for a robot not in ``ids``."""
        i = self._pos[robot]
        self._xyt[:, i] = (x, y, theta)
        self._stamp[i] = capture_time
        self._fresh[i] = True

    def complete(self) -> bool:
        """Every robot has a new pose since the last frame: the capture is all in."""
        return bool(self._fresh.all())

    def pending(self) -> bool:
        """Some robot has a new pose since the last frame."""
        return bool(self._fresh.any())

    def take(
        self, capture_time: float | None = None, frame: int | None = None, now: float = 0.0
    ) -> FrameColumns | None:
        """The next frame, or None.

        Parameters
        ----------
        capture_time : float, optional
            The frame's capture time (Unix s): the NatNet frame's.  None: the newest capture
            time among the new poses (ROS 2), leaving out a pose ahead of the others.
        frame : int, optional
            The frame number (NatNet's own); default one more than the frames taken.
        now : float
            The caller's clock (s, any origin) when capture_time is None: how far the frames'
            clock has moved since the last frame.

        Returns
        -------
        FrameColumns or None
            None when no pose is new (``capture_time`` None) or the capture time is not after
            the last frame's.  With ``capture_time`` given the new poses are used up either
            way (they belong to that capture); without, they wait for the next take.

        Notes
        -----
        Without ``capture_time``, a new pose stamped more than ``pose_timeout`` after the last
        frame's capture time moved on by the time elapsed since (``now``) is *ahead*: one
        body's glitched stamp would otherwise become the frame's time and hold back every later
        frame until the other bodies' stamps pass it.  It is sent invalid and dropped (counted
        ``ahead``), unless every new pose is ahead: then the source's clock moved, and the
        frame follows it.
        """
        fresh = self._fresh
        if capture_time is None:
            if not fresh.any():
                self.empty += 1
                return None
            if self.last_capture is not None:
                ahead = fresh & (
                    self._stamp > self.last_capture + (now - self._last_now) + self.pose_timeout
                )
                if ahead.any() and (fresh & ~ahead).any():
                    self.ahead += int(ahead.sum())
                    fresh &= ~ahead
            cap = float(self._stamp[fresh].max())
        else:
            cap = float(capture_time)
        if self.last_capture is not None and not cap > self.last_capture:
            self.held += 1
            if capture_time is not None:
                fresh[:] = False
            return None
        self._last_now = now
        valid = fresh.copy()
        old = valid & (cap - self._stamp > self.pose_timeout)
        if old.any():
            self.stale += int(old.sum())
            valid &= ~old
        fresh[:] = False
        self.last_capture = cap
        self.frames += 1
        self.valid += valid
        x, y, t = self._xyt
        return FrameColumns(
            self.frames if frame is None else int(frame),
            cap,
            self.ids,
            x.tolist(),
            y.tolist(),
            t.tolist(),
            valid.tolist(),
        )

    def stats(self) -> dict:
        """Counters for ``mocap-stats.json``."""
        names = ("frames", "empty_ticks", "held", "stale_bodies", "ahead_bodies")
        out: dict = dict(zip(names, (self.frames, self.empty, self.held, self.stale, self.ahead)))
        out["valid"] = dict(zip(self.ids, self.valid.tolist()))
        return out
