"""The bridge for a fleet: one CommandFrame in, a frame out to every robot, on one socket.

With frames on (:meth:`adp_service.config.Config.use_frames`) the bridge serves every robot of
its config from ``{prefix}/bridges/{bridge.name}/cmd``.  Every robot keeps its own
:class:`~robot_bridge.channel.RobotChannel` (limits, rate cap, keepalives, command timeout,
link meter and LinkStats, as today); what changes is who runs them:

* :meth:`FleetBridge.on_frame`, the subscriber's callback, judges each CommandFrame whole
  (decodes, :func:`~adp_service.messages.check_frame`, addressed to this bridge, not stale),
  then each entry for its robot (:meth:`RobotChannel.fenced`, :meth:`RobotChannel.admit`) and
  hands the entries on at once: a ``udp`` robot's to the fleet's sender, a Kobuki's or ROS 2
  robot's to its own channel's mailbox (those keep their two threads);
* :meth:`FleetBridge.send_loop`, one thread, sends the newest target of every ``udp`` robot
  through its channel (a target replaced unsent is counted dropped under the key it came on;
  a robot within its rate cap is sent when the cap allows);
* :meth:`FleetBridge.service`, one thread, reads every reply from the one shared socket
  (:class:`~robot_bridge.links.udp.host.SharedSocket`), runs every ``udp`` channel's timers
  (command timeout, keepalive, lost frames) every ``tick`` s, and publishes LinkStats per robot
  within a total budget (:data:`STATS_BUDGET_HZ`).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from adp_service.core.ops import NUMPY
from adp_service.core.plant import saturate
from adp_service.frames import CommandFrameDecoder
from adp_service.messages import MessageRejected, check_header

from .channel import RobotChannel, Target, send_stops

__all__ = ["FleetBridge", "STATS_BUDGET_HZ"]

_new = tuple.__new__  # a NamedTuple without its generated __new__ (faster, the same object)

STATS_BUDGET_HZ = 50.0
"""LinkStats messages per second from one bridge, all robots together: with many robots each
one's rate is cut to fit (``bridge.stats_rate_hz`` is the most any robot gets)."""

_TICK = 0.005  # s between two passes over the udp channels' timers
_SCAN_MAX = 0.1  # s: the longest between two passes over the channels' timers
_EXPIRE = 0.05  # s between two counts of the frames lost (unanswered within reply_timeout)
_DROP_NOTES = 20  # drops described in the summary (the first ones)
_RESUMES_PER_TICK = 8  # resume events logged per pass: ~70 us each (file and Zenoh), under the GIL
_YIELD_MAX = 0.02  # s the service thread waits, at most, for a batch to go out
HANDOFF_WAIT = 0.002
"""s the intake waits, at most, for the sender to take the entries it handed on (while a sender
runs): two CommandFrames that come together (held on the way) are then both sent, where without
the wait the intake, holding the GIL from one frame's hand-off through the next frame's decoding,
replaced the first before the sender could take it."""


class FleetBridge:
    """Every robot of one bridge, fed by CommandFrames.

    Parameters
    ----------
    name : str
        The bridge's name: a CommandFrame must carry it in its header.
    frame_key : str
        The CommandFrame key (counters, rejects).
    channels : list of RobotChannel
        Every robot's channel.
    shared : robot_bridge.links.udp.host.SharedSocket
        The socket of the channels whose link is on it (the ``udp`` robots).
    counters, rejects, log
        The node's.
    cmd_timeout : float
        Oldest CommandFrame accepted (by its stamp), s.
    stats_rate_hz : float
        The most LinkStats per robot per second.
    """

    def __init__(
        self,
        name: str,
        frame_key: str,
        channels: list[RobotChannel],
        shared,
        counters,
        rejects,
        log,
        cmd_timeout: float,
        stats_rate_hz: float,
    ):
        self.name = name
        self.frame_key = frame_key
        self.channels = list(channels)
        self.by_id = {ch.id: i for i, ch in enumerate(self.channels)}
        self.decode = CommandFrameDecoder()
        self._ids_cache: tuple[list[str], list[int | None]] | None = None
        # each robot's drive, for its entries' body velocities in one array call (from_wheels)
        self._radius = np.array([ch.robot.drive.wheel_radius for ch in self.channels], float)
        self._track = np.array([ch.robot.drive.track_width for ch in self.channels], float)
        self.shared = shared
        self.served = [getattr(ch.link, "shared", None) is shared for ch in self.channels]
        self.udp = [ch for ch, s in zip(self.channels, self.served) if s]
        # each robot's group for send_batch: robots with the same limits and geometry and no
        # acceleration limit are limited in one array call (None: on its own, by its channel)
        self._group: list[tuple | None] = [
            None
            if ch.robot.limits.a_max is not None or ch.robot.limits.alpha_max is not None
            else (ch.robot.limits, ch.robot.drive)
            for ch in self.channels
        ]
        for lim, drive in {g for g in self._group if g is not None}:
            # once before the first frame: numpy's first calls cost a millisecond, and the
            # first frame of a fleet must not hold the sender while the next ones come
            saturate(np.zeros(2), np.zeros(2), lim, drive, ops=NUMPY)
        self.counters, self.rejects, self.log = counters, rejects, log
        self.cmd_timeout = cmd_timeout
        lock = threading.Lock()
        self._cond = threading.Condition(lock)  # the sender waits on it for targets
        self._taken = threading.Condition(lock)  # the intake waits on it for the sender
        self._sending = False  # a send_loop runs
        # set while no batch is going out: the service thread reads and ticks only then, so
        # that it does not take the GIL from the sender between two of its sendto calls
        # (the replies keep their kernel arrival times, so reading them later changes no RTT)
        self._quiet = threading.Event()
        self._quiet.set()
        self._pending: dict[int, tuple[Target, str]] = {}
        self._offered: float | None = None  # monotonic time of the oldest offer not yet taken
        self.sender_wait_max = 0.0  # s, the longest an offer waited for the sender
        self.drop_notes: list[dict] = []  # the first drops: when, and how long the target waited
        self._resumed: list[RobotChannel] = []  # resumes for the service thread to log
        self._last_age: float | None = None  # s, the last offer's message age on arrival
        self._closed = False
        self.frames = 0  # CommandFrames accepted
        self.entries = 0  # their entries admitted
        self.dropped_unsent = 0  # entries replaced before the sender took them
        self.dropped_capped = 0  # entries replaced while held by the rate cap
        n = max(1, len(self.udp))
        self.stats_period = max(1.0 / stats_rate_hz, n / STATS_BUDGET_HZ)
        t0 = time.monotonic()
        self._next_expire = t0
        self._scan_at = t0  # monotonic s: the next pass over the channels' timers
        self._next_stats = [t0 + self.stats_period * (k + 1) / n for k in range(len(self.udp))]

    # intake -----------------------------------------------------------------

    def on_frame(self, sample) -> None:
        """Subscriber callback on the CommandFrame key."""
        self.take_frame(sample.payload.to_bytes())

    def take_frame(self, payload: bytes) -> int:
        """Judge one CommandFrame and hand its admitted entries on; how many were admitted.

        A frame that does not decode, whose columns disagree, that is for another bridge, or
        stamped more than ``cmd_timeout`` ago (or 0.5 s ahead) is rejected whole, counted under
        the frame key.  An entry for a robot this bridge does not serve is counted
        ``unknown_robot`` (once per frame); an entry its robot's fence refuses is left out.
        """
        now = time.time()
        key = self.frame_key
        try:
            cols = self.decode.columns(payload)  # decode_as + check_frame's verdicts, on arrays
            msg = cols.head
            check_header(msg, self.name, now, max_age=self.cmd_timeout)
        except MessageRejected as e:
            self.rejects.reject(key, e.reason, e.detail)
            return 0
        self.counters.ok(key)
        out: list[tuple[int, Target]] = []
        unknown = []
        resumed: list[RobotChannel] = []  # logged by the service thread (tick)
        mono = time.monotonic()
        where = self._where(cols.ids)
        vs, ws = self._velocities(where, cols.w_left, cols.w_right)
        stops, owner, epoch, pose_time = msg.stop, msg.owner, msg.epoch, msg.pose_time
        channels, served = self.channels, self.served
        for j, i in enumerate(where):
            if i is None:
                unknown.append(cols.ids[j])
                continue
            ch = channels[i]
            stop = stops[j]
            if not ch.admit_entry(owner, epoch, key, stop, now, mono, resumed):
                continue  # fenced
            # RobotChannel.target_of, its from_wheels done for every entry at once
            target = _new(
                Target, (0.0, 0.0, pose_time, True) if stop else (vs[j], ws[j], pose_time, False)
            )
            if served[i]:
                out.append((i, target))
            else:
                ch.mailbox.offer(target)
        if unknown:
            self.rejects.reject(
                key,
                "unknown_robot",
                f"{len(unknown)} entries for robots this bridge does not serve: "
                + ", ".join(unknown[:3])
                + (", ..." if len(unknown) > 3 else ""),
            )
        self.offer(out, key, now - msg.stamp)
        with self._cond:
            self.frames += 1
            self.entries += len(out)
            self._resumed += resumed  # logged by the service thread: a fleet's first frame has
            # a resume per robot, and the next frames must not wait behind their logging
            if out and self._sending:  # let the sender take them before the next frame comes
                self._taken.wait_for(lambda: not self._pending or self._closed, HANDOFF_WAIT)
        return len(out)

    def _where(self, ids: list[str]) -> list[int | None]:
        """Each id's channel index (None: not served here); the last frame's answer while the
        decoder hands out the same ids list."""
        c = self._ids_cache
        if c is not None and c[0] is ids:
            return c[1]
        where = [self.by_id.get(r) for r in ids]
        self._ids_cache = (ids, where)
        return where

    def _velocities(self, where, w_left: np.ndarray, w_right: np.ndarray):
        """Body velocities (v, w) of every entry from its wheel speeds, as each robot's
        ``drive.from_wheels`` gives them (the same operations, element by element); lists."""
        known = [0 if i is None else i for i in where]
        r, tw = self._radius[known], self._track[known]
        return (0.5 * r * (w_right + w_left)).tolist(), (r * (w_right - w_left) / tw).tolist()

    def offer(self, targets: list[tuple[int, Target]], key: str, age: float | None = None) -> None:
        """Hand targets (channel index, target) to the sender; each replaces that robot's unsent
        one, which is counted dropped under the key it came on (unless both are stops: the
        controller's repeated stops at its end lose nothing).  ``age``: how old the message
        they came in was on arrival (s), for the description of a drop."""
        if not targets:
            return
        dropped: dict[str, int] = {}
        now = time.monotonic()
        gap = None  # pose time of a replacement minus that of the target it replaced, s
        with self._cond:
            for i, t in targets:
                old = self._pending.get(i)
                if old is not None and not (old[0].stop and t.stop):  # a stop for a stop: none lost
                    dropped[old[1]] = dropped.get(old[1], 0) + 1
                    self.dropped_unsent += 1
                    if gap is None:
                        gap = t.pose_time - old[0].pose_time
                self._pending[i] = (t, key)
            if self._offered is None:
                self._offered = now
            elif dropped and len(self.drop_notes) < _DROP_NOTES:
                self.drop_notes.append(
                    {
                        "kind": "unsent",
                        "frame": self.frames,
                        "entries": sum(dropped.values()),
                        "waited_ms": round((now - self._offered) * 1e3, 3),
                        "age_ms": None if age is None else round(age * 1e3, 3),
                        "replaced_age_ms": None
                        if self._last_age is None
                        else round(self._last_age * 1e3, 3),
                        "pose_gap_ms": None if gap is None else round(gap * 1e3, 3),
                    }
                )
            self._last_age = age
            self._cond.notify()
        for k, n in dropped.items():
            self.counters.drop(k, n)

    def on_command(self, i: int):
        """A per-robot WheelCommand subscriber's callback for ``udp`` channel ``i``."""
        ch = self.channels[i]

        def put(sample) -> None:
            idle = not ch.active
            target = ch.accept(sample.payload.to_bytes())
            if idle and ch.active:
                self._scan_at = 0.0  # its command timeout starts: the next pass looks at it
            if target is not None:
                self.offer([(i, target)], ch.cmd_key)

        return put

    def close(self) -> None:
        """Wake the sender: it returns."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
            self._taken.notify_all()

    # sending ----------------------------------------------------------------

    def send_loop(self) -> None:
        """Thread body: send each ``udp`` robot's newest target, within its rate cap, until
        :meth:`close`."""
        deferred: dict[int, tuple[Target, str, float]] = {}  # within the rate cap: until when
        with self._cond:
            self._sending = True
        try:
            self._send_until_closed(deferred)
        finally:
            with self._cond:
                self._sending = False
                self._taken.notify_all()

    def _send_until_closed(self, deferred: dict[int, tuple[Target, str, float]]) -> None:
        while True:
            with self._cond:
                while not self._pending and not self._closed:
                    wait = None
                    if deferred:
                        wait = min(d[2] for d in deferred.values()) - time.monotonic()
                        if wait <= 0:
                            break
                    self._cond.wait(wait)
                if self._closed:
                    return
                batch, self._pending = self._pending, {}
                self._quiet.clear()
                self._taken.notify_all()
                now = time.monotonic()
                if self._offered is not None:
                    self.sender_wait_max = max(self.sender_wait_max, now - self._offered)
                    self._offered = None
            go: list[tuple[int, Target]] = []
            capped = 0
            for i, (target, key) in batch.items():
                ch = self.channels[i]
                old = deferred.pop(i, None)
                if old is not None:
                    self.counters.drop(old[1])
                    capped += 1
                ready = ch.last_send + ch.min_interval
                if target.stop or ready <= now:
                    go.append((i, target))
                else:
                    deferred[i] = (target, key, ready)
            if capped:
                with self._cond:
                    self.dropped_capped += capped
                    if len(self.drop_notes) < _DROP_NOTES:
                        self.drop_notes.append(
                            {"kind": "capped", "frame": self.frames, "entries": capped}
                        )
            if deferred:
                now = time.monotonic()
                go += [
                    (i, deferred.pop(i)[0]) for i in [i for i, d in deferred.items() if d[2] <= now]
                ]
            if go:
                self._quiet.clear()  # a deferred one's time came: a batch without a new frame
            try:
                self.send_batch(go)
            finally:
                self._quiet.set()

    def send_batch(self, go: list[tuple[int, Target]]) -> None:
        """Send each (channel index, target): the robots with the same limits and geometry
        and no acceleration limit limited in one array call
        (:func:`~adp_service.core.plant.saturate` with ``ops=NUMPY``, element for element
        the scalar call), then one frame each."""
        groups: dict[tuple, list[tuple[int, Target]]] = {}
        channels, group_of = self.channels, self._group
        for i, t in go:
            g = group_of[i]
            if t.stop or g is None:
                channels[i].send(t)
            elif g in groups:
                groups[g].append((i, t))
            else:
                groups[g] = [(i, t)]
        for (lim, drive), items in groups.items():
            v = np.array([t.v for _, t in items])
            w = np.array([t.w for _, t in items])
            sat = saturate(v, w, lim, drive, ops=NUMPY)
            cols = [
                c.tolist()
                if isinstance(c, np.ndarray) and c.shape == v.shape
                else np.broadcast_to(np.asarray(c), v.shape).tolist()
                for c in sat
            ]
            for (i, t), limited in zip(items, zip(*cols)):
                channels[i].send(t, limited=limited)

    # timers, replies, stats -------------------------------------------------

    def service(self, stopping: threading.Event) -> None:
        """Thread body, every :data:`_TICK` s until ``stopping``: the replies queued on the
        shared socket (in one batch, each matched at its kernel arrival time), the ``udp``
        channels' timers, LinkStats within the budget.  Batches, not a wake-up per reply: a
        hundred robots answer 12 000 times a second.

        Neither while the sender puts a batch on the wire: the pass waits for it (at most
        :data:`_YIELD_MAX` s) and a drain stops when one starts, so that the sender, not this
        thread, holds the GIL from one robot's sendto to the next (the last robot of a frame
        waited behind the replies of the first ones)."""
        next_tick = time.monotonic()
        quiet = self._quiet
        while not stopping.is_set():
            free = quiet.wait(_YIELD_MAX)  # False: one batch for 20 ms; read and tick anyway
            self.shared.drain(quiet.is_set if free else None)
            if time.monotonic() >= next_tick:
                if free and not quiet.is_set():  # a batch started: the drain may have stopped
                    quiet.wait(_YIELD_MAX)
                    self.shared.drain()  # every reply queued, before the timers count losses
                now = time.monotonic()
                self.tick(now)
                next_tick = max(next_tick + _TICK, now)
            stopping.wait(max(next_tick - time.monotonic(), 0.0))

    def tick(self, now: float) -> None:
        """One pass at monotonic ``now`` (s): the ``udp`` channels whose keepalive or command
        timeout is due (:meth:`RobotChannel.due`), the frames lost every :data:`_EXPIRE` s, the
        LinkStats due; the resumes the intake left to log."""
        if self._resumed:  # a few a pass: a fleet's hundred at once held the GIL for 7 ms
            self._scan_at = now  # robots gone active: their command timeouts start
            with self._cond:
                resumed = self._resumed[:_RESUMES_PER_TICK]
                del self._resumed[:_RESUMES_PER_TICK]
            for ch in resumed:
                ch.log_resume()
        if now >= self._scan_at:  # not every channel every pass: only once one may be due
            soonest = now + _SCAN_MAX
            for ch in self.udp:
                if ch.due(now):
                    ch.tick(now)
                due = ch.due_after(now)
                if due < soonest:
                    soonest = due
            self._scan_at = soonest
        if now >= self._next_expire:
            for ch in self.udp:
                ch.link.expire(now)
            self._next_expire = now + _EXPIRE
        for k, ch in enumerate(self.udp):
            if now >= self._next_stats[k]:
                ch.publish_stats()
                self._next_stats[k] = max(self._next_stats[k] + self.stats_period, now)

    def send_stops(self, n: int = 3, spacing: float = 0.02, listen: float = 0.1) -> None:
        """:meth:`RobotChannel.send_stops` for every ``udp`` robot at once: ``n`` rounds of stop
        frames ``spacing`` s apart, then the replies for ``listen`` s."""
        send_stops(self.udp, self.shared.poll, n, spacing, listen)

    def summary(self) -> dict:
        """``{"frames", "entries", "dropped_unsent", "dropped_capped", "stats_period_s",
        "udp_robots", "sender_wait_ms_max", "drops"}``.

        ``sender_wait_ms_max``: the longest an offer waited for the sender to take it.
        ``drops``: the first drops, each with its ``kind`` (``unsent``: replaced before the
        sender took it; ``capped``: replaced while held by the rate cap), the accepted frames'
        count then and the entries dropped.  An ``unsent`` one also has ``waited_ms`` (how long
        the replaced targets had waited: about a capture period when the sender was late, far
        less when two frames came together), ``age_ms`` and ``replaced_age_ms`` (the replacing
        message's age on arrival, by its stamp, and that of the one before it: the replaced
        one's large when the two were held on the way or in the intake, both small when they
        were sent together) and ``pose_gap_ms`` (its pose time minus the replaced target's).
        """
        with self._cond:
            return {
                "frames": self.frames,
                "entries": self.entries,
                "dropped_unsent": self.dropped_unsent,
                "dropped_capped": self.dropped_capped,
                "stats_period_s": round(self.stats_period, 4),
                "udp_robots": len(self.udp),
                "sender_wait_ms_max": round(self.sender_wait_max * 1e3, 3),
                "drops": list(self.drop_notes),
            }
