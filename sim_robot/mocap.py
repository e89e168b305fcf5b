"""A simulated motion-capture feed: noisy, late, sometimes missing poses.

:class:`MocapModel` is the pure part: it captures the true pose at a given
wall time, adds Gaussian noise (``sim.noise``: x m, y m, theta rad standard
deviations), drops a capture with probability ``sim.dropout`` and holds
each capture until it is ``sim.latency`` seconds old.  Random draws come
from ``numpy.random.default_rng([sim.seed, robot_index])``, so a run is
reproducible per robot.  Headings are wrapped to (-pi, pi], as a
motion-capture system reports them.

:func:`run_capture` is the loop: captures at ``sim.mocap_rate_hz`` on
absolute deadlines and publishes each due capture as a
:class:`~adp_service.messages.Pose` whose ``capture_time`` is the wall time
of the capture and ``stamp`` the time of publication.  Sequence numbers
count captures, so a dropout shows as a gap.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from adp_service.config import Config, SimConfig
from adp_service.core.geometry import wrap_angle as wrap_pi
from adp_service.messages import SCHEMA_VERSION, Pose, encode

__all__ = ["Capture", "MocapModel", "MocapTrack", "run_capture", "truth_capture"]


class Capture(NamedTuple):
    """One capture: sequence number, wall time (Unix s), measured pose (m, m, rad), dropped or
    not."""

    seq: int
    time: float
    x: float
    y: float
    theta: float
    dropped: bool


class MocapModel:
    """Noise, dropout and latency of one tracked body.  Not thread-safe.

    Parameters
    ----------
    sim : SimConfig
        ``noise``, ``latency``, ``dropout`` and ``seed``.
    index : int
        The robot's index in the config: its own random stream.
    """

    def __init__(self, sim: SimConfig, index: int = 0):
        self.noise = np.asarray(sim.noise, dtype=float)
        self.latency = float(sim.latency)
        self.dropout = float(sim.dropout)
        self.rng = np.random.default_rng([sim.seed, index])
        self._held: deque[Capture] = deque()
        self._seq = 0
        self.captured = 0
        self.dropped = 0

    def capture(self, t: float, x: float, y: float, theta: float) -> Capture:
        """Capture the true pose (m, m, rad) at wall time ``t`` (Unix s) and hold it."""
        dx, dy, dth = (float(a) for a in self.rng.normal(0.0, 1.0, 3) * self.noise)
        drop = bool(self.rng.random() < self.dropout) if self.dropout > 0.0 else False
        cap = Capture(self._seq, t, x + dx, y + dy, wrap_pi(theta + dth), drop)
        self._seq += 1
        self.captured += 1
        self.dropped += drop
        self._held.append(cap)
        return cap

    def due(self, now: float) -> list[Capture]:
        """Pop the captures at least ``latency`` old at ``now`` (Unix s) that were not dropped."""
        out = []
        while self._held and self._held[0].time + self.latency <= now:
            cap = self._held.popleft()
            if not cap.dropped:
                out.append(cap)
        return out

    def next_due(self) -> float | None:
        """Wall time (Unix s) when the oldest held capture becomes due, or None."""
        return self._held[0].time + self.latency if self._held else None


class MocapTrack(NamedTuple):
    """One tracked robot: its id, a function giving its true pose now (m, m, rad), its model and
    publisher."""

    robot: str
    true_pose: Callable[[], tuple[float, float, float]]
    model: MocapModel
    publisher: object


def run_capture(tracks: list[MocapTrack], rate_hz: float, stop: threading.Event) -> None:
    """Thread body: capture every track at ``rate_hz`` and publish due captures, until ``stop``.

    Captures happen on absolute deadlines; a late loop skips the missed
    captures rather than bunching them.  Publication happens as soon as a
    capture is due, so the configured latency is kept to within the
    scheduler's wake-up delay.
    """
    period = 1.0 / rate_hz
    next_cap = time.monotonic()  # scheduling on the monotonic clock; stamps are wall time
    while not stop.is_set():
        mono = time.monotonic()
        if mono >= next_cap:
            now = time.time()
            for tr in tracks:
                tr.model.capture(now, *tr.true_pose())
            next_cap += period
            if next_cap <= mono:  # late by a whole period or more: skip, do not bunch
                next_cap = mono + period
        now = time.time()
        for tr in tracks:
            for cap in tr.model.due(now):
                msg = Pose(
                    schema=SCHEMA_VERSION,
                    robot=tr.robot,
                    seq=cap.seq,
                    stamp=time.time(),
                    x=cap.x,
                    y=cap.y,
                    theta=cap.theta,
                    capture_time=cap.time,
                )
                tr.publisher.put(encode(msg))
        delay = next_cap - time.monotonic()
        for tr in tracks:
            if (d := tr.model.next_due()) is not None:
                delay = min(delay, d - time.time())
        if delay > 0:
            stop.wait(min(delay, 0.1))


def truth_capture(
    session, cfg: Config, robot: str, true_pose: Callable[[], tuple[float, float, float]], stop
) -> tuple[threading.Thread, object]:
    """The sim's motion capture of one stand-in robot on ``session``: ``true_pose`` captured with
    the ``[sim]`` model (the first robot's noise stream) at ``sim.mocap_rate_hz`` and published on
    the robot's pose key, as ``sim`` (its liveliness token declared).

    Returns the capture thread, not started (it ends when ``stop`` is set), and the token, to be
    kept until the session closes.
    """
    import zenoh

    from adp_service.keys import Keys

    keys = Keys(cfg.prefix)
    pub = session.declare_publisher(
        keys.pose(robot), priority=zenoh.Priority.REAL_TIME, express=True
    )
    token = session.liveliness().declare_token(keys.alive("sim"))
    track = MocapTrack(robot, true_pose, MocapModel(cfg.sim, 0), pub)
    thread = threading.Thread(
        target=run_capture,
        args=([track], cfg.sim.mocap_rate_hz, stop),
        daemon=True,
        name="mocap",
    )
    return thread, token
