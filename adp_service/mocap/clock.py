"""From a motion-capture server's clock to Unix time, without synchronised clocks.

A NatNet frame carries times on the *server's* clock: the camera
mid-exposure and transmit instants in host ticks (``QueryPerformanceCounter``
on the Motive PC, ``HighResClockFrequency`` ticks per second, from the
server-info packet), or only the software timestamp (seconds since Motive
started).  This host cannot read that clock, but every frame says when it
left the server (``t_tx``, server seconds) and we see when it arrived
(``t_rx``, Unix seconds).  Each arrival gives a sample of the clock offset

    o = t_rx - t_tx = offset + d,   d >= 0 the frame's network and receive delay,

so the least-delayed frame gives the tightest bound.  :class:`ServerClock`
keeps the minimum of ``o`` over the arrivals of the last ``window`` seconds
(a sliding-window minimum: old minima expire, so a slow drift between the
two clocks, typically below 50 ppm = 0.5 ms per 10 s, is followed) and maps
a server time ``t`` to Unix time as ``t + offset``.

Assumptions: the minimum delay over a window is small (wired LAN, same
switch: well below 1 ms; loopback: about 50 µs); the two clocks tick at
the same rate within the window.  A sample more than ``reset_jump``
seconds above the current minimum means the server clock went backwards
(Motive restarted, its software timestamp starts again from 0): the window
restarts from that sample, and :attr:`resets` counts it.  A sample far
below the minimum needs no special case: it simply becomes the minimum.
"""

from __future__ import annotations

from collections import deque

__all__ = ["ServerClock"]


class ServerClock:
    """Offset between a server's clock and Unix time, from frame arrivals.  Not thread-safe.

    Parameters
    ----------
    window : float
        Length of the sliding window of arrivals, s.
    reset_jump : float
        A sample this much above the current minimum restarts the window, s.
    """

    def __init__(self, window: float = 10.0, reset_jump: float = 1.0):
        if not window > 0 or not reset_jump > 0:
            raise ValueError("window and reset_jump must be > 0")
        self.window = float(window)
        self.reset_jump = float(reset_jump)
        self._q: deque[tuple[float, float]] = deque()  # (t_rx, o), o increasing from the front
        self.samples = 0
        self.resets = 0

    def update(self, t_tx: float, t_rx: float) -> None:
        """Add one arrival: ``t_tx`` when the frame left the server (server s), ``t_rx`` when it
        arrived (Unix s)."""
        o = t_rx - t_tx
        q = self._q
        if q and o > q[0][1] + self.reset_jump:
            q.clear()
            self.resets += 1
        while q and q[-1][1] >= o:
            q.pop()
        q.append((t_rx, o))
        while q[0][0] < t_rx - self.window:
            q.popleft()
        self.samples += 1

    @property
    def ready(self) -> bool:
        """Whether at least one arrival has been seen."""
        return bool(self._q)

    @property
    def offset(self) -> float:
        """Current estimate of Unix time minus server time, s (raises if not :attr:`ready`)."""
        if not self._q:
            raise RuntimeError("no arrival seen yet")
        return self._q[0][1]

    def to_unix(self, t_server: float) -> float:
        """Unix time (s) of the server time ``t_server`` (s)."""
        return t_server + self.offset
