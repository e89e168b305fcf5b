"""Judge a pose's capture time against its source's own recent stream.

A motion-capture source stamps each pose with its capture time on its own
clock.  Between that clock and the controller's monotonic clock lies an
offset that is constant for one source (up to drift), minus the delivery
latency: ``offset = capture_time - t_receive``.  :class:`CaptureStreams`
keeps the offsets of the last :data:`WINDOW` seconds of poses for one robot
(at most :data:`MAX_SAMPLES`) and splits them into *streams*: sorted, a gap
wider than the tolerance (a few frames) starts a new stream.  A late pose
only lowers its offset, and the late poses of one source fill the range
below its freshest ones densely, so one source is one stream even under
load; a pose whose capture time runs ahead of its source's clock (a forged
or glitched stamp) stands apart.

:meth:`CaptureStreams.judge` adds the pose's offset and returns a
:class:`Verdict`:

* ``main``: the pose is not ahead of the largest *live* stream (one with a
  pose in the last :data:`GONE` seconds): take it.  Late poses lie below
  the stream and are left to the caller's age limit; a pose more than the
  tolerance above it is an outlier.  A source whose clock steps
  becomes a new stream, which takes over once the old one is gone;
* ``conflict``: two streams each hold at least :data:`CONFLICT_SHARE` of the
  window (and :data:`MIN_SAMPLES` poses), both live and each received over
  at least half of :data:`GONE` (a backlog that a stall delivers at once is
  not a source): two sources claim the robot and
  nothing tells which is true, so the caller stops the robot until one is
  left;
* ``last_in_main``: whether the last taken pose is still in the largest
  stream; when it is not (it was an outlier taken while the window was
  filling), the caller may take a pose captured before it.

No clock, I/O or logging here: the caller passes the receive time.
"""

from __future__ import annotations

from collections import deque
from typing import NamedTuple

import numpy as np

__all__ = ["CaptureStreams", "Verdict", "WINDOW", "GONE", "MAX_SAMPLES", "MIN_SAMPLES", "CONFLICT_SHARE",
           "TOLERANCE_FRAMES"]

WINDOW = 1.0
"""Seconds of receive time over which a robot's poses are judged."""
GONE = 0.5
"""Seconds without a pose after which a stream no longer counts (a source that stopped or stepped)."""
MAX_SAMPLES = 512
"""Offsets kept per robot at most (a flood keeps only the newest)."""
MIN_SAMPLES = 5
"""Poses in the window before anything is refused as an outlier."""
CONFLICT_SHARE = 0.25
"""Share of the window a second stream needs to count as a second source."""
TOLERANCE_FRAMES = 4
"""Gap between streams, in frames of the nominal pose rate."""


class Verdict(NamedTuple):
    main: bool
    """Not ahead of the largest live stream: take it."""
    conflict: bool
    last_in_main: bool
    ahead_s: float
    """How far (s) the pose's offset lies above the largest stream's freshest one (<= 0 inside it)."""


class CaptureStreams:
    """The recent capture-time offsets of one robot's poses, split into streams.

    Parameters
    ----------
    tolerance : float
        Seconds: offsets further apart than this belong to different streams
        (a few frames: 4 / 120 Hz = 33 ms by default in the controller).
    window : float
        Seconds of receive time kept.
    """

    def __init__(self, tolerance: float, window: float = WINDOW, max_samples: int = MAX_SAMPLES,
                 gone: float = GONE):
        if not tolerance > 0.0:
            raise ValueError(f"tolerance must be > 0 s, got {tolerance}")
        self.tolerance = tolerance
        self.window = window
        self.gone = gone
        self._rx: deque[float] = deque(maxlen=max_samples)
        self._off: deque[float] = deque(maxlen=max_samples)
        self.last_taken: float | None = None  # offset of the last pose the caller took

    def __len__(self) -> int:
        return len(self._off)

    def judge(self, capture_time: float, t_receive: float) -> Verdict:
        """Add one pose (capture time on the source's clock, receive time on ours, s) and judge it."""
        while self._rx and self._rx[0] < t_receive - self.window:
            self._rx.popleft()
            self._off.popleft()
        off = capture_time - t_receive
        self._rx.append(t_receive)
        self._off.append(off)
        n = len(self._off)
        if n < MIN_SAMPLES:
            return Verdict(True, False, True, 0.0)
        offs = np.fromiter(self._off, float, n)
        order = np.argsort(offs, kind="stable")
        s = offs[order]
        newest = np.fromiter(self._rx, float, n)[order]
        cuts = np.flatnonzero(np.diff(s) > self.tolerance) + 1
        starts = np.concatenate(([0], cuts))
        ends = np.concatenate((cuts, [n]))
        sizes = ends - starts
        last_rx = np.maximum.reduceat(newest, starts)
        live = last_rx >= t_receive - self.gone  # the new pose's own stream is live
        big = int(np.argmax(np.where(live, sizes, -1)))
        lo, hi = s[starts[big]], s[ends[big] - 1]
        need = max(MIN_SAMPLES, CONFLICT_SHARE * n)
        # a source sends over time; a backlog delivered at once (a stall) spans no time
        spread = last_rx - np.minimum.reduceat(newest, starts) >= 0.5 * self.gone
        conflict = int(np.count_nonzero(live & spread & (sizes >= need))) >= 2
        last = self.last_taken
        last_in = last is None or lo - self.tolerance <= last <= hi + self.tolerance
        # Below the stream is late (the latency's side, judged by the age limit); above it is ahead of
        # the source's own clock: an outlier.
        return Verdict(bool(off <= hi), conflict, bool(last_in), float(off - hi))

    def taken(self, capture_time: float, t_receive: float) -> None:
        """The caller took this pose (it is the new reference for ``last_in_main``)."""
        self.last_taken = capture_time - t_receive
