"""Loss and timing of one robot link, as the bridge sees it.

Pure bookkeeping: the caller passes monotonic times (s).

* :class:`LinkMeter` (the UDP link, which answers every frame): a frame is
  *acked* when a valid reply echoes its sequence number, *lost* when no reply
  came within ``reply_timeout``.  A valid reply whose sequence number this
  run never sent (a replayed reply from an earlier run, or from nowhere) is
  rejected as ``replay``; one for a frame already counted lost or already
  answered is *late* (counted, not rejected).
* :class:`FeedbackMeter` (links that stream feedback on their own instead of
  answering: the Kobuki's 50 Hz sensor packets, a ROS 2 odometry topic):
  *acked* counts feedback messages, *lost* the ones missing from the
  expected period, and the "RTT" fields hold the feedback period, since a
  round trip cannot be measured.

Both snapshots have the same keys, plus ``measure``: ``rtt`` or
``feedback_period``, saying what the ``rtt_ms_*`` fields hold.
"""

from __future__ import annotations

import math
import threading
from collections import defaultdict, deque

import numpy as np

from .links.base import LinkError

__all__ = ["LinkMeter", "FeedbackMeter", "MeterUnderLock"]


def _percentile(s: list[float], q: float) -> float:
    """``numpy.percentile(s, 100 * q)`` of the sorted values ``s`` (its default, linear
    method, the same operations in the same order: the same float), without its Python
    overhead (100 us a call on a slow host)."""
    n = len(s)
    v = (n - 1) * q
    if v >= n - 1:
        return s[-1]
    lo = math.floor(v)
    t = v - lo
    a, b = s[lo], s[lo + 1]
    d = b - a
    return b - d * (1 - t) if t >= 0.5 else a + d * t


class _Meter:
    """What both meters count alike: frames sent, messages acked, rejects by reason; and the
    snapshot they share."""

    def __init__(self) -> None:
        self.sent = 0
        self.acked = 0
        self.lost = 0
        self.rejected_by_reason: dict[str, int] = defaultdict(int)

    def on_reject(self, reason: str) -> None:
        """Count a reply (or feedback message) rejected for ``reason``."""
        self.rejected_by_reason[reason] += 1

    @property
    def rejected(self) -> int:
        """Replies (or feedback messages) rejected, all reasons."""
        return sum(self.rejected_by_reason.values())

    def _snapshot(
        self,
        measure: str,
        lost: int,
        late: int,
        pending: int,
        times: deque[float],
        last: float | None,
        peak: float,
        first_seq: int | None,
        last_seq: int | None,
    ) -> dict:
        """The snapshot's keys; ``rtt_ms_*`` from ``times`` (s), their ``last`` and ``peak``."""
        # one sort for both percentiles: a fleet's bridge snapshots 50 links a second
        r = np.sort(np.asarray(times) * 1e3).tolist()
        p50, p99 = (_percentile(r, 0.5), _percentile(r, 0.99)) if r else (None, None)

        def ms(v):
            return None if v is None else round(float(v), 4)

        return {
            "measure": measure,
            "sent": self.sent,
            "acked": self.acked,
            "lost": lost,
            "late": late,
            "pending": pending,
            "rejected": self.rejected,
            "rejected_by_reason": dict(self.rejected_by_reason),
            "loss": self.loss,
            "rtt_ms_last": ms(None if last is None else last * 1e3),
            "rtt_ms_p50": ms(p50),
            "rtt_ms_p99": ms(p99),
            "rtt_ms_max": ms(peak * 1e3 if r else None),
            "first_seq": first_seq,
            "last_seq": last_seq,
        }


class LinkMeter(_Meter):
    """Sent, acked, lost, late and rejected frames and RTT of one link.  Not thread-safe.

    Parameters
    ----------
    reply_timeout : float
        A frame unanswered this long (s) counts as lost.
    window : int
        RTT percentiles are over the last ``window`` replies.
    """

    def __init__(self, reply_timeout: float, window: int = 1000):
        super().__init__()
        self.reply_timeout = float(reply_timeout)
        self.late = 0
        self.rtt_last: float | None = None
        self.rtt_max = 0.0
        self._rtts: deque[float] = deque(maxlen=window)
        self._pending: dict[int, float] = {}  # seq -> monotonic send time, in send order
        self._first: int | None = None
        self._last: int | None = None

    def on_sent(self, seq: int, t: float) -> None:
        """Record frame ``seq`` sent at monotonic time ``t`` (s); sequence numbers must increase."""
        self.sent += 1
        self._pending[seq] = t
        if self._first is None:
            self._first = seq
        self._last = seq

    def on_reply(self, seq: int, t: float) -> float | None:
        """Match a valid reply echoing ``seq`` received at ``t`` (s).

        Returns
        -------
        float or None
            The round-trip time in seconds, or None for a late reply.

        Raises
        ------
        LinkError
            ``replay``: this run never sent ``seq``.
        """
        sent = self._pending.pop(seq, None)
        if sent is not None:
            rtt = max(0.0, t - sent)
            self.acked += 1
            self.rtt_last = rtt
            self.rtt_max = max(self.rtt_max, rtt)
            self._rtts.append(rtt)
            return rtt
        if self._first is not None and self._first <= seq <= self._last:
            self.late += 1
            return None
        raise LinkError("replay", f"reply echoes sequence {seq}, which this bridge run never sent")

    def expire(self, t: float) -> int:
        """Count frames unanswered for longer than ``reply_timeout`` at ``t`` (s) as lost; returns
        how many."""
        n = 0
        limit = t - self.reply_timeout
        while self._pending:
            seq, sent = next(iter(self._pending.items()))
            if sent > limit:
                break
            del self._pending[seq]
            n += 1
        self.lost += n
        return n

    @property
    def loss(self) -> float:
        """Fraction of resolved frames that were lost: lost / (acked + lost), 0 before any."""
        done = self.acked + self.lost
        return self.lost / done if done else 0.0

    def snapshot(self) -> dict:
        """Counts and RTT in milliseconds (``None`` before the first reply), JSON-ready."""
        return self._snapshot(
            "rtt",
            self.lost,
            self.late,
            len(self._pending),
            self._rtts,
            self.rtt_last,
            self.rtt_max,
            self._first,
            self._last,
        )


class FeedbackMeter(_Meter):
    """Frames sent, feedback seen and missed, and the feedback period of a streaming link.  Not
    thread-safe.

    Feedback is expected every ``period`` seconds.  With ``stamp`` (the
    sender's own clock) given, a gap of ``k`` periods between two messages
    counts ``k - 1`` lost; while nothing arrives at all, each period of
    silence counts one lost provisionally, settled by the next message.

    Parameters
    ----------
    period : float or None
        Expected feedback period, s (the Kobuki: 0.02); None when the rate is
        not known (a ROS 2 topic): nothing is then counted lost.
    stamp_modulus : int, optional
        The sender's stamps wrap at this many stamp units (the Kobuki's
        uint16 millisecond clock: 65536); None when they do not wrap.
    stamp_unit : float
        Seconds per stamp unit (Kobuki: 0.001).
    window : int
        Period percentiles are over the last ``window`` intervals.
    """

    def __init__(
        self,
        period: float,
        stamp_modulus: int | None = None,
        stamp_unit: float = 1.0,
        window: int = 1000,
    ):
        super().__init__()
        self.period = None if period is None else float(period)
        self.stamp_modulus = stamp_modulus
        self.stamp_unit = float(stamp_unit)
        self.period_last: float | None = None
        self.period_max = 0.0
        self._periods: deque[float] = deque(maxlen=window)
        self._last_stamp = None
        self._last_t: float | None = None
        self._silent = 0  # provisional lost count of the current silence

    def on_sent(self, t: float) -> None:
        """Record one frame sent at monotonic ``t`` (s)."""
        self.sent += 1

    def on_feedback(self, t: float, stamp=None) -> None:
        """Record one valid feedback message received at ``t`` (s), with the sender's ``stamp`` if
        it has one."""
        self.acked += 1
        if self._last_t is not None:
            gap = t - self._last_t
            gap_sender = gap
            wrap = None if self.stamp_modulus is None else self.stamp_modulus * self.stamp_unit
            if (
                stamp is not None
                and self._last_stamp is not None
                and (wrap is None or gap < 0.5 * wrap)
            ):
                d = stamp - self._last_stamp
                gap_sender = (d % self.stamp_modulus if self.stamp_modulus else d) * self.stamp_unit
            if self.period is not None:
                self.lost += max(0, round(gap_sender / self.period) - 1)
            self.period_last = gap
            self.period_max = max(self.period_max, gap)
            self._periods.append(gap)
        self._last_t, self._last_stamp = t, stamp
        self._silent = 0

    def expire(self, t: float) -> None:
        """Count the periods of silence up to ``t`` (s) as lost, provisionally."""
        if self._last_t is not None and self.period is not None:
            self._silent = max(0, int((t - self._last_t) / self.period + 1e-9) - 1)

    def silence(self, t: float) -> float | None:
        """Seconds since the last feedback at ``t``, or None before any."""
        return None if self._last_t is None else t - self._last_t

    @property
    def loss(self) -> float:
        """Fraction of expected feedback that was missed: lost / (acked + lost), 0 before any."""
        lost = self.lost + self._silent
        done = self.acked + lost
        return lost / done if done else 0.0

    def snapshot(self) -> dict:
        """The same keys as :meth:`LinkMeter.snapshot`; ``rtt_ms_*`` hold the feedback period
        (ms)."""
        return self._snapshot(
            "feedback_period",
            self.lost + self._silent,
            0,
            0,
            self._periods,
            self.period_last,
            self.period_max,
            None,
            None,
        )


class MeterUnderLock:
    """``expire`` and ``snapshot`` of an object's ``meter``, taken under its ``lock``: for the
    links and the Kobuki driver, whose meter a sending and a receiving thread share."""

    lock: threading.Lock
    meter: LinkMeter | FeedbackMeter

    def expire(self, now: float) -> None:
        """Count what should have come back by monotonic ``now`` (s) and did not (feedback:
        provisionally)."""
        with self.lock:
            self.meter.expire(now)

    def snapshot(self) -> dict:
        """The meter's counts and timing (ms), JSON-ready: :meth:`LinkMeter.snapshot`'s keys."""
        with self.lock:
            return self.meter.snapshot()
