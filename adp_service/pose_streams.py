"""Judge a pose's capture time against its source's own recent stream.

A motion-capture source stamps each pose with its capture time on its own
clock.  Between that clock and the controller's monotonic clock lies an
offset that is constant for one source (up to drift), minus the delivery
latency: ``offset = capture_time - t_receive``.  Latency only ever lowers
the offset, so the highest offset the source has shown, its *envelope*, is
its clock's offset at the least latency seen.  :class:`CaptureStreams` keeps
that envelope for one robot and judges every pose against it:

* a pose more than the tolerance (a few frames) **above** the envelope claims
  a capture time ahead of its source's own clock: an outlier, refused, and
  it changes nothing (a forged or glitched stamp);
* a pose below it is late (the latency's side) and left to the caller's age
  limit, so a stall or a backlog never refuses the true source;
* when outliers make up :data:`CONFLICT_SHARE` of the poses of the last
  :data:`GONE` seconds (at least :data:`MIN_SAMPLES`, received over at least
  half of that time) while the source is live, two sources claim the robot and
  nothing tells which is true: every pose's verdict says ``conflict``, and
  the caller stops the robot and takes none until the outliers fall below
  that share.

The envelope is learned from the largest stream of the window (offsets
sorted, a gap wider than the tolerance starts a new stream) once
:data:`MIN_SAMPLES` poses are in it, and learned again when no pose was taken
for :data:`GONE` seconds without a conflict (the source stopped, restarted or
its clock stepped back); a stream lying *ahead* of the old envelope takes over
only after :data:`AHEAD_GONE` seconds with no pose taken, so a stall of the
true source does not hand the robot to a forger whose poses run ahead.
Before it is learned every pose is taken; ``last_ok`` in the verdict tells the
caller whether the last pose taken still fits the envelope, so a pose
captured before an outlier taken then is not refused as out of order.

No clock, I/O or logging here: the caller passes the receive time.
"""

from __future__ import annotations

from collections import deque
from typing import NamedTuple

import numpy as np

__all__ = [
    "CaptureStreams",
    "Verdict",
    "WINDOW",
    "GONE",
    "AHEAD_GONE",
    "MAX_SAMPLES",
    "MIN_SAMPLES",
    "CONFLICT_SHARE",
    "TOLERANCE_FRAMES",
]

WINDOW = 1.0
"""Seconds of receive time over which a robot's poses are judged."""
GONE = 0.5
"""Seconds with no pose taken after which the envelope is learned again."""
AHEAD_GONE = 3.0
"""Seconds with no pose taken before a stream *ahead* of the envelope may replace it."""
MAX_SAMPLES = 512
"""Poses kept per robot at most (a flood keeps only the newest)."""
MIN_SAMPLES = 5
"""Poses in the window before anything is refused as an outlier."""
CONFLICT_SHARE = 0.25
"""Share of the window the outliers need to count as a second source."""
TOLERANCE_FRAMES = 4
"""How far above the envelope a pose may lie, in frames of the nominal pose rate."""


class Verdict(NamedTuple):
    take: bool
    """Not ahead of the source's envelope: the caller may take it."""
    conflict: bool
    """Two sources claim the robot: stop it."""
    last_ok: bool
    """The last pose taken fits the envelope (False: an outlier taken before it was learned)."""
    ahead_s: float
    """How far (s) the pose lies above the envelope (<= 0: not ahead)."""


class CaptureStreams:
    """The capture-time envelope of one robot's pose source and the recent outliers.

    Parameters
    ----------
    tolerance : float
        Seconds a pose may lie above the envelope (a few frames: 4 / 120 Hz
        = 33 ms in the controller); also the gap that separates streams.
    window, gone, max_samples
        See :data:`WINDOW`, :data:`GONE`, :data:`MAX_SAMPLES`.
    """

    def __init__(
        self,
        tolerance: float,
        window: float = WINDOW,
        gone: float = GONE,
        max_samples: int = MAX_SAMPLES,
    ):
        if not tolerance > 0.0:
            raise ValueError(f"tolerance must be > 0 s, got {tolerance}")
        self.tolerance = tolerance
        self.window = window
        self.gone = gone
        self._rx: deque[float] = deque(maxlen=max_samples)
        self._off: deque[float] = deque(maxlen=max_samples)
        self._ahead: deque[bool] = deque(maxlen=max_samples)
        self.envelope: float | None = None
        self.last_taken: float | None = None  # offset of the last pose the caller took
        self._last_taken_rx = -np.inf
        self._last_inside_rx = -np.inf  # last pose not ahead of the envelope: the source is live

    def __len__(self) -> int:
        return len(self._off)

    def judge(self, capture_time: float, t_receive: float) -> Verdict:
        """Add one pose (capture time on the source's clock, receive time on ours, s); judge it."""
        while self._rx and self._rx[0] < t_receive - self.window:
            self._rx.popleft()
            self._off.popleft()
            self._ahead.popleft()
        off = capture_time - t_receive
        self._rx.append(t_receive)
        self._off.append(off)
        self._ahead.append(False)
        env = self.envelope
        if env is None or self._relearn(t_receive):
            new = self._learn(t_receive)
            if new is None and env is None:  # too few poses, nothing learned yet: take it
                return Verdict(True, False, True, 0.0)
            # A stream ahead of the source's clock replaces it only once nothing was taken for
            # AHEAD_GONE s: a stall of the true source does not hand the robot to a forger.
            if new is not None and (
                env is None
                or new <= env + self.tolerance
                or t_receive - self._last_taken_rx > AHEAD_GONE
            ):
                env = self.envelope = new
                self._ahead = deque(
                    (o - env > self.tolerance for o in self._off), maxlen=self._ahead.maxlen
                )
        ahead = off - env
        is_out = ahead > self.tolerance
        self._ahead[-1] = is_out
        if not is_out:
            self._last_inside_rx = t_receive
        last = self.last_taken
        last_ok = last is None or last <= env + self.tolerance
        return Verdict(not is_out, self._conflict(t_receive), last_ok, float(ahead))

    def taken(self, capture_time: float, t_receive: float) -> None:
        """The caller took this pose: it may raise the envelope."""
        off = capture_time - t_receive
        self.last_taken = off
        self._last_taken_rx = t_receive
        if self.envelope is not None and off > self.envelope:
            self.envelope = off

    def _relearn(self, t_receive: float) -> bool:
        """No pose taken for ``gone`` s (the source stopped, or its clock stepped), no conflict."""
        return t_receive - self._last_taken_rx > self.gone and not self._conflict(t_receive)

    def _learn(self, t_receive: float) -> float | None:
        """The top of the largest stream received in the last ``gone`` s; None with too few."""
        rx = np.fromiter(self._rx, float, len(self._rx))
        offs = np.fromiter(self._off, float, len(self._off))[rx >= t_receive - self.gone]
        if offs.size < MIN_SAMPLES:
            return None
        s = np.sort(offs)
        cuts = np.flatnonzero(np.diff(s) > self.tolerance) + 1
        starts = np.concatenate(([0], cuts))
        ends = np.concatenate((cuts, [s.size]))
        big = int(np.argmax(ends - starts))
        return float(s[ends[big] - 1])

    def _conflict(self, t_receive: float) -> bool:
        if (
            t_receive - self._last_inside_rx > self.gone
        ):  # the true source is not live: nothing to conflict with
            return False
        if self._ahead.count(True) < MIN_SAMPLES:  # too few outliers in the whole deque: the
            return False  # common case, without the arrays (k below counts a subset of them)
        rx = np.fromiter(self._rx, float, len(self._rx))
        recent = rx >= t_receive - self.gone  # a source that stopped is no claim
        ahead = np.fromiter(self._ahead, bool, len(self._ahead)) & recent
        k = int(np.count_nonzero(ahead))
        if k < max(MIN_SAMPLES, CONFLICT_SHARE * int(np.count_nonzero(recent))):
            return False
        rx = rx[ahead]
        return bool(rx[-1] - rx[0] >= 0.5 * self.gone)
