"""A frame replayer: a fleet of exact unicycles that publishes PoseFrames and obeys CommandFrames.

For the benchmarks and the end-to-end tests of the controller on frames: no sim, no bridge,
the controller alone between a motion-capture stand-in and the robots.  :class:`FrameDriver`
publishes one :class:`~adp_service.messages.PoseFrame` per period on ``{prefix}/mocap/frame``
(a real Zenoh publisher in this process), integrates every robot with the exact unicycle step
(:func:`~adp_service.core.plant.unicycle_step`) under the last command the controller sent
for it (zero after a stop), and measures, frame by frame, the time from its ``put`` of a frame
to its receipt of the CommandFrame that answers it.  ``per_robot=True`` drives today's
per-robot keys instead (one Pose per robot on ``{prefix}/robots/{id}/pose``, WheelCommands
back), for the ratio against it.

Which robots a frame holds, and which are sent invalid, are the caller's choice
(``absent(k, id)``, ``invalid(k, id)`` of frame number ``k``).  Nothing here is used by the
lab's nodes.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from typing import TypeVar

import numpy as np

from .core.plant import unicycle_step
from .frames import CommandFrameDecoder, encode_pose_frame
from .keys import Keys
from .messages import (
    SCHEMA_VERSION,
    MessageRejected,
    Pose,
    WheelCommand,
    decode_as,
    encode,
)

__all__ = ["FrameDriver", "DriverStats"]

_M = TypeVar("_M")

_RING = 4096  # frames whose send time is kept (about 34 s at 120 Hz)


class DriverStats:
    """What a run of the driver measured.

    ``latency_ms``: frame put to command receipt, one value per frame answered (the first
    answer; per robot for the per-robot keys); ``sent``, ``answered``: frames; ``late``: periods
    the driver itself started more than one period late (its own overrun, not the
    controller's); ``commands``, ``stops``: per robot id, commands and stop commands received.
    """

    def __init__(self, ids: Sequence[str]):
        self.ids = list(ids)
        self.latency_ms: list[float] = []
        self.sent = 0
        self.answered = 0
        self.late = 0
        self.n_commands = np.zeros(len(self.ids), np.int64)  # per robot, in the ids' order
        self.n_stops = np.zeros(len(self.ids), np.int64)

    @property
    def commands(self) -> dict[str, int]:
        """Commands received, per robot id."""
        return dict(zip(self.ids, self.n_commands.tolist()))

    @property
    def stops(self) -> dict[str, int]:
        """Stop commands received, per robot id."""
        return dict(zip(self.ids, self.n_stops.tolist()))

    def summary(self) -> dict:
        a = np.asarray(self.latency_ms)
        pct = (lambda q: float(np.percentile(a, q))) if a.size else (lambda q: None)
        return {
            "sent": self.sent,
            "answered": self.answered,
            "skipped": self.sent - self.answered,
            "late": self.late,
            "p50": pct(50),
            "p99": pct(99),
            "max": float(a.max()) if a.size else None,
            "n": int(a.size),
        }


class FrameDriver:
    """``robots`` (id, start pose) driven over ``session`` at ``rate_hz``; see the module.

    Call :meth:`run` (blocking, ``seconds`` long or until ``stop``) or :meth:`start` (a
    thread); :attr:`stats` holds the figures, :attr:`pose` the robots' true poses (rows x, y,
    theta).
    """

    def __init__(
        self,
        session,
        prefix: str,
        robots: Sequence[tuple[str, Sequence[float]]],
        rate_hz: float = 120.0,
        bridge: str = "bridge",
        per_robot: bool = False,
        absent: Callable[[int, str], bool] | None = None,
        invalid: Callable[[int, str], bool] | None = None,
        source: str = "replay",
    ):
        import zenoh

        self.session = session
        self.keys = Keys(prefix)
        self.ids = [r for r, _ in robots]
        self.pos = {r: i for i, r in enumerate(self.ids)}
        self.pose = np.array([list(p) for _, p in robots], float).reshape(len(self.ids), 3).T
        self.cmd = np.zeros((2, len(self.ids)))
        self.period = 1.0 / rate_hz
        self.per_robot = per_robot
        self.absent = absent
        self.invalid = invalid
        self.source = source
        self.stats = DriverStats(self.ids)
        self._lock = threading.Lock()
        self._sent_at = np.full(_RING, np.nan)  # perf_counter of frame k's put, at k % _RING
        self._answered = np.zeros(_RING, bool)
        self._sent_robot = np.full((_RING, len(self.ids)), np.nan)
        self._cap_tick: dict[float, int] = {}
        self._ids_cache: tuple[list[str], np.ndarray] | None = None
        self._decode = CommandFrameDecoder()
        self._all_valid = [True] * len(self.ids)
        # BLOCK, as a motion-capture source that must not lose a frame to its own queue
        rt = dict(
            priority=zenoh.Priority.REAL_TIME,
            express=True,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        self._subs = []
        if per_robot:
            self._pubs = [session.declare_publisher(self.keys.pose(r), **rt) for r in self.ids]
            self._subs.append(
                session.declare_subscriber(self.keys.robot("*", "wheels/cmd"), self._on_cmd)
            )
        else:
            self._pub = session.declare_publisher(self.keys.pose_frame, **rt)
            self._subs.append(
                session.declare_subscriber(self.keys.bridge_cmd(bridge), self._on_frame)
            )
        self._thread: threading.Thread | None = None
        self.frame = 0  # the last frame number sent
        self._counted_from = 1  # answers to earlier frames are not counted (a warm-up's)

    # --- commands in ----------------------------------------------------------------------

    def _index(self, ids: list[str]) -> np.ndarray:
        c = self._ids_cache
        if c is not None and (c[0] is ids or c[0] == ids):  # the decoder keeps the same list
            return c[1]
        idx = np.array([self.pos.get(i, -1) for i in ids], dtype=np.intp)
        self._ids_cache = (ids, idx)
        return idx

    @staticmethod
    def _decoded(kind: type[_M], sample) -> _M | None:
        """The sample's ``kind`` of message; None for one the schema rejects (not counted)."""
        try:
            return decode_as(kind, sample.payload.to_bytes())
        except MessageRejected:
            return None

    def _on_frame(self, sample) -> None:
        """A CommandFrame: its latency (the first answer to a frame), the robots' commands.
        Decoded on arrays (:class:`~adp_service.frames.CommandFrameDecoder`): this callback
        shares the GIL with the thread that publishes the frames, so the replayer's own cost
        stays well under the controller's."""
        t_rx = time.perf_counter()
        try:
            f = self._decode.columns(sample.payload.to_bytes())
        except MessageRejected:
            return
        idx = self._index(f.ids)
        known = idx >= 0
        stop = np.array(f.head.stop, bool)
        v = np.where(stop, 0.0, f.v)
        w = np.where(stop, 0.0, f.w)
        with self._lock:
            k = f.head.pose_frame
            if (
                k >= self._counted_from
                and not self._answered[k % _RING]
                and not np.isnan(self._sent_at[k % _RING])
            ):
                self._answered[k % _RING] = True
                self.stats.answered += 1
                self.stats.latency_ms.append((t_rx - self._sent_at[k % _RING]) * 1e3)
            i = idx[known]  # unique: a frame naming a robot twice is refused
            self.cmd[0, i] = v[known]
            self.cmd[1, i] = w[known]
            self.stats.n_commands[i] += 1
            self.stats.n_stops[i] += stop[known]

    def _on_cmd(self, sample) -> None:
        t_rx = time.perf_counter()
        c = self._decoded(WheelCommand, sample)
        if c is None:
            return
        i = self.pos.get(c.robot)
        if i is None:
            return
        with self._lock:
            self.cmd[:, i] = (0.0, 0.0) if c.stop else (c.v, c.w)
            self.stats.n_commands[i] += 1
            self.stats.n_stops[i] += c.stop
            k = self._cap_tick.get(c.pose_time)
            if k is not None and k >= self._counted_from:
                t0 = self._sent_robot[k % _RING, i]
                if not np.isnan(t0):
                    self._sent_robot[k % _RING, i] = np.nan
                    self.stats.latency_ms.append((t_rx - t0) * 1e3)
                    if not self._answered[k % _RING]:
                        self._answered[k % _RING] = True
                        self.stats.answered += 1

    # --- frames out -----------------------------------------------------------------------

    def _frame(self, k: int, dt: float) -> None:
        with self._lock:
            x, y, th = unicycle_step(
                self.pose[0], self.pose[1], self.pose[2], self.cmd[0], self.cmd[1], dt
            )
            self.pose[0], self.pose[1], self.pose[2] = x, y, th
        ids = self.ids
        keep = (
            np.array([not self.absent(k, r) for r in ids], bool)
            if self.absent is not None
            else None
        )
        valid = (
            np.array([not self.invalid(k, r) for r in ids], bool)
            if self.invalid is not None
            else None
        )
        now = time.time()
        if self.per_robot:
            self._per_robot(k, now, keep, valid)
            return
        # the columns packed by numpy, the ids and flags as lists: the bytes of encode(PoseFrame)
        if keep is not None:
            sel = np.flatnonzero(keep)
            fid = [ids[i] for i in sel]
            x, y, th = self.pose[0, sel], self.pose[1, sel], self.pose[2, sel]
            ok = valid[sel].tolist() if valid is not None else self._all_valid[: sel.size]
        else:
            fid, (x, y, th) = ids, self.pose
            ok = valid.tolist() if valid is not None else self._all_valid
        payload = encode_pose_frame(self.source, k, now, k, now, fid, x, y, th, ok)
        with self._lock:
            self._sent_at[k % _RING] = time.perf_counter()
            self._answered[k % _RING] = False
            self.stats.sent += 1
        self._pub.put(payload)

    def _per_robot(self, k: int, now: float, keep, valid) -> None:
        with self._lock:
            self._cap_tick[now] = k
            if len(self._cap_tick) > _RING:
                self._cap_tick.pop(next(iter(self._cap_tick)))
            self._answered[k % _RING] = False
            self._sent_robot[k % _RING, :] = np.nan
            self.stats.sent += 1
        for i, r in enumerate(self.ids):
            if (keep is not None and not keep[i]) or (valid is not None and not valid[i]):
                continue
            payload = encode(
                Pose(
                    schema=SCHEMA_VERSION,
                    robot=r,
                    seq=k,
                    stamp=now,
                    x=float(self.pose[0, i]),
                    y=float(self.pose[1, i]),
                    theta=float(self.pose[2, i]),
                    capture_time=now,
                )
            )
            self._sent_robot[k % _RING, i] = time.perf_counter()
            self._pubs[i].put(payload)

    def run(self, seconds: float, stop: threading.Event | None = None) -> DriverStats:
        """Publish for ``seconds`` (or until ``stop``), one frame per period on an absolute
        schedule; a period started more than one period late counts in ``stats.late``."""
        stop = stop or threading.Event()
        t0 = time.perf_counter()
        last = t0
        k0 = k = self.frame  # frame numbers go on from the last run
        while not stop.is_set():
            k += 1
            self.frame = k
            due = t0 + (k - k0) * self.period
            now = time.perf_counter()
            if due - now > 0:
                time.sleep(due - now)
            elif now - due > self.period:
                self.stats.late += 1
            now = time.perf_counter()
            if now - t0 > seconds:
                break
            self._frame(k, now - last)
            last = now
        return self.stats

    def start(self, seconds: float, stop: threading.Event | None = None) -> threading.Thread:
        """:meth:`run` in a thread (joined by the caller)."""
        self._thread = threading.Thread(
            target=self.run, args=(seconds, stop), name="frame-driver", daemon=True
        )
        self._thread.start()
        return self._thread

    def reset_stats(self) -> DriverStats:
        """Start the figures afresh (after a warm-up); the old ones are returned."""
        with self._lock:
            old, self.stats = self.stats, DriverStats(self.ids)
            self._counted_from = self.frame + 1
        return old

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
