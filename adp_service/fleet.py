"""The controller on pose frames: every robot of one capture stepped together.

When ``cfg.use_frames()`` the controller node (:class:`~adp_service.controller.Controller`)
takes its poses from :class:`~adp_service.messages.PoseFrame` on ``{prefix}/mocap/frame`` and
answers each frame with one :class:`~adp_service.messages.CommandFrame` on
``{prefix}/bridges/{bridge.name}/cmd``.  Two layers:

* :class:`FleetLoop`: the per-robot state of the whole fleet in numpy arrays (critic weights,
  trajectory clocks, cost integrals, stale timers, last commands, modes, the running summary
  figures) and the step of one frame over every robot in it with
  :func:`~adp_service.core.step.batch_step`.  Pure bookkeeping, no I/O: the same decisions,
  robot by robot, as :class:`~adp_service.controller.RobotLoop` (a test holds the commands
  equal to 1e-12).
* :class:`FleetNode`: the node's side: decode and check the frame, step it, publish the
  CommandFrame, a budget of ControllerState / Reference messages, events, the stale-pose
  watchdog, checkpoints in a worker thread, the summary.

Robots stay independent.  A robot absent from a frame or sent with ``valid`` false is not
stepped (an invalid body is a reject counted for that robot); its own timer makes it stale
after ``pose_timeout``: stop, weights frozen, trajectory clock paused, as for one robot.  A
robot that finished its trajectory gets stop commands.  Robots stale, finished, or never seen
(reported ``absent`` once the first frame is ``pose_timeout`` old) are sent ``stop`` in every
CommandFrame.  Whole-frame checks (decode, columns, stamps, order, the capture stream of
:mod:`adp_service.pose_streams`) refuse a frame and change nothing; two sources of frames
stop every robot that was tracking.

Memory is fixed by the number of robots: no per-frame history is kept (the summary figures are
kept running, latencies in a fixed histogram per robot).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from typing import TYPE_CHECKING, NamedTuple

import msgspec
import numpy as np

from .controller import SETTLE_THRESHOLD, ControlLoop
from .core import hold_sample, saturate
from .core.fused import fused_step, saturate_batch
from .core.metrics import PAPER_PERIODS, RunningSummary
from .core.ops import NUMPY
from .core.reference import RefSample, Trajectory
from .core.step import batch_step
from .frames import F8, CheckedHeader, ColumnsDecoder, array_head
from .latency import LatencyStats
from .messages import (
    MAX_FUTURE,
    SCHEMA_VERSION,
    MessageRejected,
    Seq,
    Stamp,
    WheelCommand,
    encode,
)

if TYPE_CHECKING:
    from .config import Config, RobotConfig
    from .controller import Controller, RobotLoop

__all__ = [
    "MODES",
    "IDLE",
    "TRACKING",
    "STALE",
    "DONE",
    "FrameOut",
    "FleetLoop",
    "CommandFrameEncoder",
    "LatencyHistogram",
    "FleetNode",
    "STATE_BUDGET_HZ",
]

MODES = ("idle", "tracking", "stale", "done")
IDLE, TRACKING, STALE, DONE = range(4)
STATE_BUDGET_HZ = 240.0
"""ControllerState (and Reference) messages per second for the whole fleet: each robot gets
``min(state_rate_hz, STATE_BUDGET_HZ / robots)`` of them."""
_NAN = math.nan
_NO_ROBOTS = np.zeros(0, np.intp)


class _FrameIn(CheckedHeader, tag="pose_frame"):
    """PoseFrame's layout with the per-body checks left to :class:`FrameDecoder` (vectorised,
    and the ids only when they change): msgspec's per-id pattern check is the costly part of
    a large frame."""

    frame: Seq
    capture_time: Stamp
    ids: msgspec.Raw  # decoded only when the bytes differ from the last frame's
    x: msgspec.Raw  # float64 columns read straight into arrays (_floats)
    y: msgspec.Raw
    theta: msgspec.Raw
    valid: msgspec.Raw  # a bool array in one go (frames.flag_column)


_frame_decoder = msgspec.msgpack.Decoder(_FrameIn)


class _CmdOut(
    msgspec.Struct, array_like=True, frozen=True, gc=False, tag_field="type", tag="cmd_frame"
):
    """CommandFrame's layout with the columns packed beforehand (:class:`CommandFrameEncoder`):
    the same bytes as ``encode(CommandFrame(...))``, a test holds them equal."""

    schema: int
    robot: str
    seq: int
    stamp: float
    pose_frame: int
    pose_time: float
    ids: msgspec.Raw
    w_left: msgspec.Raw
    w_right: msgspec.Raw
    v: msgspec.Raw
    w: msgspec.Raw
    stop: msgspec.Raw
    owner: str = ""
    epoch: int = 0


_cmd_encoder = msgspec.msgpack.Encoder()


class CommandFrameEncoder:
    """CommandFrame bytes from arrays, for one sender (not shared between threads): the four
    float columns packed in one buffer kept from frame to frame (their array headers and tags
    written once, the values written in place, handed to msgspec as views of it), the ids and
    the stop flags encoded once for as long as the caller hands the same list object."""

    def __init__(self) -> None:
        self._n = -1
        self._cols: list[msgspec.Raw] = []  # each column's msgpack array: a view of _buf
        self._vals: list[np.ndarray] = []  # the float64 values inside them (big-endian)
        self._lists: dict[int, tuple[list, msgspec.Raw]] = {}  # slot -> (list, its encoding)

    def _layout(self, n: int) -> None:
        head = array_head(n)
        k = len(head) + 9 * n  # one column's bytes: header, then (0xcb, value) per item
        buf = np.empty(4 * k, np.uint8)
        view = memoryview(buf)
        self._cols, self._vals = [], []
        for c in range(4):
            col = buf[c * k : (c + 1) * k]
            col[: len(head)] = np.frombuffer(head, np.uint8)
            items = col[len(head) :].view(F8)
            items["tag"] = 0xCB
            self._vals.append(items["value"])
            self._cols.append(msgspec.Raw(view[c * k : (c + 1) * k]))
        self._n = n

    def _raw_list(self, slot: int, items: list) -> msgspec.Raw:
        hit = self._lists.get(slot)
        if hit is not None and hit[0] is items:
            return hit[1]
        raw = msgspec.Raw(_cmd_encoder.encode(items))
        self._lists[slot] = (items, raw)
        return raw

    def __call__(
        self,
        robot: str,
        seq: int,
        stamp: float,
        pose_frame: int,
        pose_time: float,
        ids: list[str],
        cols: Sequence[np.ndarray],
        stop: list[bool],
    ) -> bytes:
        """A CommandFrame's bytes (``cols``: w_left, w_right, v, w, arrays as long as ``ids``);
        ``ids`` and ``stop`` must not change while they are handed again."""
        n = len(ids)
        if n != self._n:
            self._layout(n)
        for vals, c in zip(self._vals, cols):
            vals[:] = c
        wl, wr, v, w = self._cols
        return _cmd_encoder.encode(
            _CmdOut(
                SCHEMA_VERSION,
                robot,
                seq,
                stamp,
                pose_frame,
                pose_time,
                self._raw_list(0, ids),
                wl,
                wr,
                v,
                w,
                self._raw_list(1, stop),
            )
        )


def encode_command_frame(*frame) -> bytes:
    """A CommandFrame's bytes from arrays, the arguments of :meth:`CommandFrameEncoder.__call__`
    (robot, seq, stamp, pose_frame, pose_time, ids, cols, stop); one frame, no state kept (a
    sender of many keeps a :class:`CommandFrameEncoder`)."""
    return CommandFrameEncoder()(*frame)


_COORD_MAX = 1e4  # messages.Coord and Angle: |value| <= 1e4


class FrameIn(NamedTuple):
    """A decoded, checked PoseFrame: its header fields and its columns as arrays."""

    robot: str
    stamp: float
    frame: int
    capture_time: float
    ids: list[str]
    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    valid: np.ndarray


class FrameDecoder:
    """Decode a PoseFrame payload and check it exactly as ``decode_as(PoseFrame, ...)`` and
    :func:`~adp_service.messages.check_frame` do (reasons ``malformed``, ``invalid``,
    ``schema``, ``frame``), faster: coordinates checked as arrays, ids (pattern, duplicates)
    only when the list differs from the last frame's."""

    def __init__(self):
        self._check = ColumnsDecoder(_frame_decoder, ("x", "y", "theta"), _COORD_MAX, "valid")

    def __call__(self, payload: bytes) -> FrameIn:
        f, ids, (x, y, theta), valid = self._check(payload)
        return FrameIn(f.robot, f.stamp, f.frame, f.capture_time, ids, x, y, theta, valid)


class FrameOut(NamedTuple):
    """The commands of one frame: robot indices and their columns (arrays of one length).

    ``resumed``: robots whose poses came back after they went stale; ``conflict``: two frame
    sources were seen and the robots in ``idx`` were stopped."""

    idx: np.ndarray
    v: np.ndarray
    w: np.ndarray
    w_left: np.ndarray
    w_right: np.ndarray
    stop: np.ndarray
    resumed: np.ndarray
    conflict: bool = False


def _empty_out() -> FrameOut:
    e = np.zeros(0)
    i = np.zeros(0, dtype=np.intp)
    return FrameOut(i, e, e, e, e, np.zeros(0, bool), i)


class LatencyHistogram:
    """Latencies (ms) per robot in fixed log bins (100 a decade from 1 us to 100 s): the
    percentiles to within 2.3 %, the count and the maximum exact; memory fixed.  A latency of
    every robot at once (a full frame, the common case) goes into one shared row of bins, a
    count and a maximum (``every_*``) that each robot's figures add to its own: three scalars
    per frame, not a row of N counters (``counts`` is (bins, robots): the frames that had only
    some of the robots)."""

    LO = 1e-3
    PER_DECADE = 100
    BINS = 800

    def __init__(self, n: int):
        self.counts = np.zeros((self.BINS, n), dtype=np.int64)
        self.n = np.zeros(n, dtype=np.int64)
        self.max = np.full(n, -np.inf)
        self.every_counts = np.zeros(self.BINS, dtype=np.int64)  # latencies of every robot
        self.every_n = 0
        self.every_max = -math.inf

    def add(self, idx: np.ndarray, ms: float) -> None:
        """One latency ``ms`` for each robot in ``idx`` (unique indices)."""
        b = int(
            min(
                max(math.floor(math.log10(max(ms, 1e-12) / self.LO) * self.PER_DECADE), 0),
                self.BINS - 1,
            )
        )
        if idx.size == self.n.size:  # every robot (indices are unique): the shared row
            self.every_counts[b] += 1
            self.every_n += 1
            if ms > self.every_max:
                self.every_max = ms
            return
        self.counts[b, idx] += 1
        self.n[idx] += 1
        self.max[idx] = np.maximum(self.max[idx], ms)

    @classmethod
    def _summary(cls, counts: np.ndarray, n: int, mx: float) -> dict:
        if n == 0:
            return {"p50": None, "p99": None, "max": None, "n": 0}
        cum = np.cumsum(counts)

        def pct(q: float) -> float:
            b = int(np.searchsorted(cum, q / 100.0 * n, side="left"))
            return min(cls.LO * 10 ** ((b + 0.5) / cls.PER_DECADE), mx)

        return {"p50": pct(50), "p99": pct(99), "max": float(mx), "n": int(n)}

    def robot(self, i: int) -> dict:
        """Robot ``i``'s ``{p50, p99, max, n}``."""
        return self._summary(
            self.counts[:, i] + self.every_counts,
            int(self.n[i]) + self.every_n,
            max(float(self.max[i]), self.every_max),
        )

    def pooled(self) -> dict:
        """Every robot's latencies together: ``{p50, p99, max, n}``."""
        robots = self.n.size
        n = int(self.n.sum()) + self.every_n * robots
        mx = max(float(self.max.max()), self.every_max) if n else 0.0
        return self._summary(self.counts.sum(axis=1) + self.every_counts * robots, n, mx)


class FleetLoop(ControlLoop):
    """The control loops of every robot in the config, held in arrays; no I/O.

    :meth:`on_frame` takes one frame's columns (robot indices from :meth:`index`),
    :meth:`check_stale` is the watchdog, :meth:`hold` the stop; :meth:`export` writes one
    robot's state into its :class:`~adp_service.controller.RobotLoop` (off the hot path: for
    its state message, a query, checkpoints and the summary).
    """

    def __init__(
        self,
        robots: Sequence[RobotConfig],
        law,
        reference: Trajectory,
        duration: float,
        cfg: Config,
        R: Sequence[float],
        Q: Sequence[float],
        W0: np.ndarray | None = None,
    ):
        super().__init__(law, reference, duration, cfg)
        n = len(robots)
        self.ids = [r.id for r in robots]
        self.pos = {r: i for i, r in enumerate(self.ids)}
        self.n = n
        self.R, self.Q = tuple(R), tuple(Q)
        self.off = np.array([r.offset for r in robots], float).reshape(n, 2).T.copy()
        # robots with the same limits and geometry saturate together
        classes: dict[tuple, int] = {}
        self.cls = np.array([classes.setdefault((r.limits, r.drive), len(classes)) for r in robots])
        self.classes = list(classes)
        self.one_class = len(self.classes) == 1
        nw = law.n_weights
        if W0 is None:
            w0 = np.asarray(law.initial_weights(), float)
            W0 = np.repeat(w0[:, None], n, axis=1) if nw else np.zeros((0, n))
        self.W = np.array(W0, float).reshape(nw, n)
        self.mode = np.zeros(n, np.int8)
        self.t_start = np.full(n, _NAN)
        self.paused = np.zeros(n)
        self.stale_since = np.full(n, _NAN)
        self.last_capture = np.full(n, _NAN)
        self.last_rx = np.full(n, _NAN)
        self.last_v = np.zeros(n)
        self.last_w = np.zeros(n)
        self.last_z = np.zeros((3, n))
        self.ref = np.zeros((5, n))  # the reference of the last step
        self.t = np.zeros(n)
        self.seq = np.zeros(n, np.int64)  # commands sent per robot
        self.Jc = np.zeros(n)
        self.Je = np.zeros(n)
        self.last_e = np.full(n, _NAN)
        self.stale_events = np.zeros(n, np.int64)
        self.conflicts = np.zeros(n, np.int64)
        self.rejected = np.zeros(n, np.int64)  # invalid bodies and refused frames, per robot
        self.seen = np.zeros(n, bool)
        self.absent = np.zeros(n, bool)  # reported absent: never in a frame
        # the running summary (RunningSummary's fields, one column per robot)
        self.periods = dict(PAPER_PERIODS)
        self.bounds = sorted({b for p in self.periods.values() for b in p})
        self.m_n = np.zeros(n, np.int64)
        self.m_first = np.full((3, n), _NAN)
        self.m_prev = np.full((3, n), _NAN)
        self.m_err = np.full(n, _NAN)
        self.m_at = np.zeros((len(self.bounds), 2, n))
        self.m_have = np.zeros((len(self.bounds), n), bool)
        self.m_never_above = np.ones(n, bool)
        self.m_pending = np.zeros(n, bool)
        self.m_settle = np.full(n, _NAN)
        self.last_frame_capture: float | None = None
        self.first_frame_rx: float | None = None
        self._ids_cache: tuple[list[str], np.ndarray, list[str]] | None = None
        self._ident: np.ndarray | None = None
        # every robot tracking, none stale or new: full frames take the short way (_steady_frame)
        self._steady = False
        self._no_stop = np.zeros(n, bool)
        self._pending: tuple | None = None  # the last step's accounting, until finish()
        self._fused = fused_step(law)  # batch_step's arithmetic in fewer numpy calls, or None

    # --- frames in ------------------------------------------------------------------------

    def index(self, ids: list[str]) -> tuple[np.ndarray, list[str]]:
        """Each id's robot index (-1: not a robot of the config) and the unknown ids; the last
        frame's answer is reused when its ids are the same list."""
        c = self._ids_cache
        if c is not None and (c[0] is ids or c[0] == ids):
            return c[1], c[2]
        pos = self.pos
        idx = np.array([pos.get(i, -1) for i in ids], dtype=np.intp)
        unknown = [i for i in ids if i not in pos]
        self._ids_cache = (ids, idx, unknown)  # the decoder hands the same list while it lasts
        if idx.size == self.n and (idx == np.arange(self.n)).all():
            self._ident = idx  # the config's robots in its order
        return idx, unknown

    def on_frame(
        self,
        capture_time: float,
        idx: np.ndarray,
        x: np.ndarray,
        y: np.ndarray,
        theta: np.ndarray,
        valid: np.ndarray,
        now: float,
        defer: bool = False,
    ) -> FrameOut:
        """Step every robot of one frame (``idx`` robot indices, -1 for an unknown id; columns
        of the same length; ``now`` monotonic s).  ``defer``: leave the accounting (and the fused
        step's weight update: ``W`` is the weights the commands were made with until then) to
        the caller's :meth:`finish`, once the commands are published.

        Raises :class:`MessageRejected` (nothing changes) for a frame not after the last one
        (``order``) or ahead of the frames' capture stream (``outlier``).  Two frame sources
        stop every tracking robot (``FrameOut.conflict``).
        """
        self.finish()  # a deferred accounting not done yet
        out = self._frame(capture_time, idx, x, y, theta, valid, now)
        if not defer:
            self.finish()
        return out

    def _frame(self, capture_time, idx, x, y, theta, valid, now) -> FrameOut:
        cap = capture_time
        verdict = self.streams.judge(cap, now)
        last = self.last_frame_capture
        known = idx >= 0
        if last is not None and cap <= last and verdict.last_ok:
            self.rejected[idx[known]] += 1
            raise MessageRejected("order", f"capture time {cap:.6f} not after the last one")
        if verdict.conflict:
            tr = np.flatnonzero(self.mode == TRACKING)
            self.hold(tr, now)
            self.conflicts[tr] += 1
            z = np.zeros(tr.size)
            return FrameOut(tr, z, z, z, z, np.ones(tr.size, bool), tr[:0], True)
        if not verdict.take:
            self.rejected[idx[known]] += 1
            raise MessageRejected(
                "outlier", f"capture time {verdict.ahead_s:+.3f} s ahead of the frames' stream"
            )
        self.streams.taken(cap, now)
        self.last_frame_capture = cap
        if self.first_frame_rx is None:
            self.first_frame_rx = now
        # every robot of the config, in its order: slices, not gathers (the common frame)
        full = idx.size == self.n and idx is self._ident
        if full and self._steady and valid.all():
            out = self._steady_frame(cap, idx, x, y, theta, now)
            if out is not None:
                return out
        ok = known & valid
        if not ok.all():
            self.rejected[idx[known & ~valid]] += 1
            sel = np.flatnonzero(ok)
            idx, x, y, theta = idx[sel], x[sel], y[sel], theta[sel]
            full = False
        self.seen[idx] = True
        mode = self.mode[idx]
        lc = self.last_capture[idx]
        # the last pose taken was an outlier (taken while the window filled): go on from here
        back = lc >= cap
        if back.any():
            self._steady = False
            b = idx[back & np.isnan(self.stale_since[idx])]
            self.stale_since[b] = now
        done = mode == DONE
        if done.any():
            d = idx[done]
            self.last_capture[d] = cap
            self.last_rx[d] = now
            live = ~done
            idx, x, y, theta, lc = idx[live], x[live], y[live], theta[live], lc[live]
            mode = mode[live]
            full = False
        else:
            d = idx[:0]
        I = slice(None) if full else idx  # noqa: E741 - the robots' index, as in the arrays
        # trajectory clocks
        ts = self.t_start[I]
        first = np.isnan(ts)
        if first.any():
            ts = np.where(first, cap, ts)
            self.t_start[I] = ts
            dt = np.where(first, self.nominal_dt, cap - lc)
        else:
            dt = cap - lc
        ss = self.stale_since[I]
        resumed = ~np.isnan(ss)
        paused = self.paused[I]
        any_resumed = bool(resumed.any())
        if any_resumed:
            paused = np.where(resumed, paused + (cap - lc), paused)
            self.paused[I] = paused
            self.stale_since[idx[resumed]] = _NAN
            dt = np.where(resumed, self.nominal_dt, dt)
        was_stale = idx[mode == STALE]
        self.last_capture[I] = cap
        self.last_rx[I] = now
        t = cap - ts - paused
        self.t[I] = t
        fin = t > self.duration
        if fin.any():
            self._steady = False
            f = idx[fin]
            self.mode[f] = DONE
            run = ~fin
            idx, x, y, theta, dt, t, resumed = (a[run] for a in (idx, x, y, theta, dt, t, resumed))
            I = idx  # noqa: E741
        else:
            f = idx[:0]
        n_tr = idx.size
        if n_tr:
            v, w, wl, wr = self._step(I, idx, x, y, theta, dt, t, resumed, any_resumed)
        else:
            v = w = wl = wr = np.zeros(0)
        # done and finished robots get stops, the others their commands
        stops = np.concatenate((d, f)) if d.size or f.size else d
        if stops.size:
            zs = np.zeros(stops.size)
            out_idx = np.concatenate((idx, stops))
            v, w, wl, wr = (np.concatenate((a, zs)) for a in (v, w, wl, wr))
            stop = np.concatenate((np.zeros(n_tr, bool), np.ones(stops.size, bool)))
        else:
            out_idx, stop = idx, np.zeros(n_tr, bool)
        self.seq[out_idx] += 1
        if full and not self._steady:
            self._steady = bool(
                (self.mode == TRACKING).all()
                and np.isnan(self.stale_since).all()
                and (self.m_n > 0).all()
            )
        return FrameOut(out_idx, v, w, wl, wr, stop, was_stale)

    def _steady_frame(self, cap, idx, x, y, theta, now) -> FrameOut | None:
        """:meth:`on_frame` when every robot is in the frame, valid and tracking with nothing
        pending (no first pose, no resume, none finished): the same step without the checks
        that cannot apply; None (nothing changed) when a robot would finish its trajectory."""
        t = cap - self.t_start - self.paused
        if t.max() > self.duration:
            self._steady = False
            return None
        dt = cap - self.last_capture
        self.last_capture[:] = cap
        self.last_rx[:] = now
        self.t[:] = t
        I = slice(None)  # noqa: E741
        v, w, wl, wr = self._step(I, idx, x, y, theta, dt, t, None, False)
        self.seq += 1
        return FrameOut(idx, v, w, wl, wr, self._no_stop, idx[:0])

    def _step(self, I, idx, x, y, theta, dt, t, resumed, any_resumed):  # noqa: E741
        """The law, the limits, the costs and the summary figures for the tracking robots
        (``I``: their index into the arrays, a slice for all of them in order)."""
        if not self._steady:
            self.mode[I] = TRACKING
        t0, t1 = t.min(), t.max()
        if t0 == t1:  # one trajectory clock for all (robots that started together)
            r = hold_sample(self.reference, float(t0))
            ref = [r.x + self.off[0, I], r.y + self.off[1, I], r.theta, r.v, r.w]
        else:  # robots on different trajectory clocks: one sample per clock
            u, inv = np.unique(t, return_inverse=True)
            s = np.array([hold_sample(self.reference, float(ti)) for ti in u])[inv].T
            ref = [s[0] + self.off[0, I], s[1] + self.off[1, I], s[2], s[3], s[4]]
        W = self.W[:, I]
        if self._fused is not None:  # the weights' update waits until the commands are out
            v, w, z = self._fused.command(x, y, theta, ref, W)
            learn = W
        else:
            v, w, W_new, z = batch_step(self.law, (x, y, theta), ref, W, dt)
            self.W[:, I] = W_new
            learn = None
        pv, pw = self.last_v[I].copy(), self.last_w[I].copy()
        if self.one_class:
            v, w, wl, wr = self._saturate(0, v, w, pv, pw, dt)
        else:
            wl, wr = np.empty_like(v), np.empty_like(v)
            v, w = v.copy(), w.copy()
            cls = self.cls[I]
            for c in np.unique(cls):
                m = cls == c
                v[m], w[m], wl[m], wr[m] = self._saturate(int(c), v[m], w[m], pv[m], pw[m], dt[m])
        self.last_v[I], self.last_w[I] = v, w
        # the accounting (and the fused step's weight update) waits until the commands are out
        self._pending = (I, idx, t, dt, z, ref, pv, pw, resumed, any_resumed, learn)
        return v, w, wl, wr

    def finish(self) -> None:
        """The accounting of the last frame stepped: the fused step's weight update, costs over
        the interval that just ended (under the command held over it; not on resume), error,
        reference, summary figures.
        :meth:`on_frame` calls it itself unless asked to ``defer`` it past the publication."""
        if self._pending is None:
            return
        I, idx, t, dt, z, ref, pv, pw, resumed, any_resumed, learn = self._pending  # noqa: E741
        self._pending = None
        fused = self._fused
        if learn is not None and fused is not None:  # the weights the commands were made with
            whole = isinstance(I, slice)  # a view of self.W: updated in place
            W_new = fused.weights(z, learn, dt, inplace=whole)
            if not whole:
                self.W[:, I] = W_new
        Q, R = self.Q, self.R
        zx, zy, zt = z
        e = Q[0] * zx * zx + Q[1] * zy * zy + Q[2] * zt * zt
        Jc, Je, le = self.Jc[I], self.Je[I], self.last_e[I]
        jc_new = Jc + (R[0] * pv * pv + R[1] * pw * pw) * dt
        je_new = Je + 0.5 * (le + e) * dt
        has = ~np.isnan(le)
        if any_resumed:
            add = ~resumed
            Jc = np.where(add, jc_new, Jc)
            Je = np.where(add & has, je_new, Je)
            e = np.where(add, e, le)
        else:
            Jc = jc_new
            Je = je_new if has.all() else np.where(has, je_new, Je)
        self.Jc[I], self.Je[I] = Jc, Je
        self.last_e[I] = e
        self.last_z[:, I] = z
        for row, val in enumerate(ref):
            self.ref[row, I] = val
        self._metrics(I, idx, t, Jc, Je, np.sqrt(zx * zx + zy * zy + zt * zt))

    def _saturate(self, c, v, w, pv, pw, dt):
        limits, drive = self.classes[c]
        if limits.a_max is None and limits.alpha_max is None:  # no rate limit: dt unused
            return saturate_batch(v, w, limits, drive)
        out = [np.empty_like(v) for _ in range(4)]
        for d in np.unique(dt):  # rate limits need one dt per call
            m = dt == d
            s = saturate(v[m], w[m], limits, drive, (pv[m], pw[m]), float(d), ops=NUMPY)
            for o, a in zip(out, (s.v, s.w, s.w_left, s.w_right)):
                o[m] = a
        return tuple(out)

    def _metrics(self, I, idx, t, jc, je, err):  # noqa: E741
        """RunningSummary.add for each robot in ``idx``, in its order of operations."""
        n0 = self.m_n[I]
        if self._steady:  # every robot has its first sample
            has = True
        else:
            new = n0 == 0
            if new.any():
                self.m_first[:, idx[new]] = np.stack((t[new], jc[new], je[new]))
            has = ~new
        prev = self.m_prev[:, I]
        if self.bounds and np.any(has):
            lo, hi = np.nanmin(prev[0]), t.max()
            for j, b in enumerate(self.bounds):
                if not lo <= b < hi:  # no robot crosses this boundary in this frame
                    continue
                cond = has & ~self.m_have[j, I] & (prev[0] <= b) & (b < t)
                if cond.any():
                    sel = idx[cond]
                    p0, p1, p2 = prev[0, cond], prev[1, cond], prev[2, cond]
                    dtt, db = t[cond] - p0, b - p0
                    self.m_at[j, 0, sel] = (jc[cond] - p1) / dtt * db + p1
                    self.m_at[j, 1, sel] = (je[cond] - p2) / dtt * db + p2
                    self.m_have[j, sel] = True
        self.m_prev[0, I], self.m_prev[1, I], self.m_prev[2, I] = t, jc, je
        self.m_err[I] = err
        self.m_n[I] = n0 + 1
        above = ~(err < SETTLE_THRESHOLD)
        pend = self.m_pending[I].copy()
        if above.any():
            a = idx[above]
            self.m_never_above[a] = False
            self.m_pending[a] = True
        fell = ~above & pend
        if fell.any():
            f = idx[fell]
            self.m_pending[f] = False
            self.m_settle[f] = t[fell]

    # --- the watchdog -------------------------------------------------------------------------

    def check_stale(self, now: float) -> np.ndarray:
        """Robots whose pose just went stale (``now`` monotonic s): held; their indices."""
        late = (self.mode == TRACKING) & (now - self.last_rx > self.pose_timeout)
        if not late.any():
            return np.zeros(0, np.intp)
        i = np.flatnonzero(late)
        self.stale_events[i] += 1
        self.hold(i, now)
        return i

    def check_absent(self, now: float) -> np.ndarray:
        """Robots never seen in a frame ``pose_timeout`` after the first one: marked absent
        (reported once); their indices."""
        if self.first_frame_rx is None or now - self.first_frame_rx <= self.pose_timeout:
            return np.zeros(0, np.intp)
        new = ~self.seen & ~self.absent
        if not new.any():
            return np.zeros(0, np.intp)
        self.absent |= new
        return np.flatnonzero(new)

    def hold(self, idx: np.ndarray, now: float) -> None:
        """Stop these robots: mode stale, weights frozen, trajectory clock paused."""
        self._steady = False
        self.mode[idx] = STALE
        self.stale_since[idx] = now
        self.last_v[idx] = 0.0
        self.last_w[idx] = 0.0

    def held(self) -> np.ndarray:
        """Robots to send ``stop`` in every frame: stale, or absent and never seen since."""
        return np.flatnonzero((self.mode == STALE) | (self.absent & ~self.seen))

    def all_done(self) -> bool:
        """No robot tracking or stale, and at least one finished (absent robots do not hold
        the run)."""
        m = self.mode
        return bool((m == DONE).any() and not ((m == TRACKING) | (m == STALE)).any())

    # --- the cold side ------------------------------------------------------------------------

    def export(self, i: int, loop: RobotLoop) -> None:
        """Write robot ``i``'s state into ``loop`` (its RobotLoop: state message, summary)."""
        loop.W = tuple(self.W[:, i].tolist())
        loop.mode = MODES[int(self.mode[i])]
        loop.t = float(self.t[i])
        loop.seq = int(self.seq[i])
        loop.last_cmd = (float(self.last_v[i]), float(self.last_w[i]))
        loop.last_z = tuple(self.last_z[:, i].tolist())
        loop.ref = RefSample(*self.ref[:, i].tolist())
        loop.cost.Jc, loop.cost.Je = float(self.Jc[i]), float(self.Je[i])
        loop.cost._last_e = None if math.isnan(self.last_e[i]) else float(self.last_e[i])
        loop.stale_events = int(self.stale_events[i])
        loop.conflicts = int(self.conflicts[i])
        loop.last_capture = _opt(self.last_capture[i])
        loop.last_rx = _opt(self.last_rx[i])
        loop.t_start = _opt(self.t_start[i])
        loop.stale_since = _opt(self.stale_since[i])
        loop.paused = float(self.paused[i])
        self._export_metrics(i, loop.metrics)

    def _export_metrics(self, i: int, m: RunningSummary) -> None:
        m.n = int(self.m_n[i])
        m._first = None if m.n == 0 else tuple(self.m_first[:, i].tolist())
        m._prev = None if m.n == 0 else tuple(self.m_prev[:, i].tolist())
        m._err = float(self.m_err[i])
        m._at = {
            b: (float(self.m_at[j, 0, i]), float(self.m_at[j, 1, i]))
            for j, b in enumerate(self.bounds)
            if self.m_have[j, i]
        }
        m._never_above = bool(self.m_never_above[i])
        m._pending = bool(self.m_pending[i])
        m._settle = _opt(self.m_settle[i])


def _check_times(f: FrameIn, now: float, max_age: float) -> None:
    """messages.check_times for a frame: stamp and capture time within the window."""
    for what, t in (("stamped", f.stamp), ("captured", f.capture_time)):
        if t > now + MAX_FUTURE:
            raise MessageRejected("future", f"{what} {t - now:.3f} s in the future")
        if t < now - max_age:
            raise MessageRejected("stale", f"{what} {now - t:.3f} s ago (limit {max_age} s)")


def _opt(v) -> float | None:
    return None if math.isnan(v) else float(v)


class FleetNode:
    """The controller node's frame path: around a :class:`FleetLoop`, the I/O of the fleet.

    Driven by the :class:`~adp_service.controller.Controller` (its law, reference, loops,
    node shell and clocks): :meth:`open` declares the keys, :meth:`intake` takes one frame
    payload, :meth:`tick` is the watchdog, :meth:`stop_all` the way out, :meth:`summary_into`
    adds the fleet's figures to the stats.  One lock guards the arrays (the frame callback, the
    wait loop, the state queryable and the checkpoint worker).
    """

    def __init__(self, ctl: Controller):
        cfg = ctl.cfg
        self.ctl = ctl
        self.cfg = cfg
        robots = cfg.robots
        adp, _ = cfg.gains()
        self.fleet = FleetLoop(robots, ctl.law, ctl.reference, ctl.duration, cfg, adp.R, adp.Q)
        self.lock = threading.Lock()
        self.latency = LatencyHistogram(self.fleet.n)
        self.frames_ms = LatencyStats(quartiles=False)
        self.frames = 0  # frames stepped
        self.frame_gaps = 0  # frame numbers never seen (lost before us, or skipped)
        self._last_frame_no: int | None = None
        self.ids_arr = np.array(self.fleet.ids, dtype=object)
        self._no_stops = [False] * self.fleet.n
        n = self.fleet.n
        per = max(1.0 / cfg.controller.state_rate_hz, n / STATE_BUDGET_HZ)
        self.state_period = per
        self.state_per_frame = max(1, math.ceil(STATE_BUDGET_HZ / cfg.controller.rate_hz))
        self.last_state = np.full(n, -np.inf)
        self.per_robot = cfg.per_robot_keys()
        self.decode = FrameDecoder()
        self.encode = CommandFrameEncoder()  # used under self.lock only
        self.session = None
        self.cmd_pub = None
        self.robot_cmd_pubs: list = []
        self._seq = 0
        self._key = ""

    # --- set-up -------------------------------------------------------------------------------

    def load_weights(self) -> None:
        """Take each robot's starting weights from its RobotLoop (resumed from a checkpoint)."""
        f = self.fleet
        if f.W.shape[0]:
            f.W[:, :] = np.array([self.ctl.loops[r].W for r in f.ids], float).T

    def open(self, session) -> list:
        """Declare the CommandFrame publisher (and per-robot command keys when they are on) and
        the frame subscriber; returns the handles to undeclare."""
        import zenoh

        keys = self.ctl.node.keys
        self.session = session
        self._key = keys.pose_frame
        self.cmd_pub = session.declare_publisher(
            keys.bridge_cmd(self.cfg.bridge.name),
            priority=zenoh.Priority.REAL_TIME,
            express=True,
            congestion_control=zenoh.CongestionControl.DROP,
        )
        if self.per_robot:
            self.robot_cmd_pubs = [
                session.declare_publisher(
                    keys.cmd(r),
                    priority=zenoh.Priority.REAL_TIME,
                    express=True,
                    congestion_control=zenoh.CongestionControl.DROP,
                )
                for r in self.fleet.ids
            ]
        self.ctl.node.counters.reserve([self._key])
        self.load_weights()
        sub = session.declare_subscriber(self._key, lambda s: self.intake(s.payload.to_bytes()))
        return [sub, self.cmd_pub, *self.robot_cmd_pubs]

    # --- frames in, commands out ---------------------------------------------------------------

    def intake(self, payload: bytes) -> None:
        """One PoseFrame payload: step and publish, or count and log why it was refused."""
        ctl = self.ctl
        rx, now = ctl.wall(), ctl.mono()
        key = self._key
        try:
            f = self.decode(payload)
            _check_times(f, rx, ctl.cfg.controller.max_pose_age)
            fleet = self.fleet
            valid = f.valid
            with self.lock:
                idx, unknown = fleet.index(f.ids)
                out = fleet.on_frame(f.capture_time, idx, f.x, f.y, f.theta, valid, now, True)
                try:
                    self._publish(out, f.frame, f.capture_time, rx)
                    lat = (ctl.mono() - now) * 1e3
                finally:
                    fleet.finish()  # the accounting, once the commands are out
                if out.idx.size:
                    self.latency.add(out.idx, lat)
                self.frames_ms.add(lat)
                self._count_gap(f.frame)
                self.frames += 1
                if not out.conflict:
                    self._states(out.idx, now, rx, lat)
                done = not fleet._steady and fleet.all_done()  # steady: every robot tracking
            if out.conflict:
                ctl.node.rejects.reject(key, "conflict", "two frame sources: robots stopped")
                self._event(
                    "two_streams",
                    "two pose frame sources: stopped, weights frozen, until one is left",
                    out.idx,
                )
                return
            if out.resumed.size:
                self._event("resume", "poses are back: tracking resumes", out.resumed, "info")
            if unknown:
                ctl.node.rejects.note(
                    "reject", key, "robot", f"ids not in the config: {', '.join(unknown[:5])}"
                )
            if not valid.all():
                ctl.node.rejects.note("reject", key, "invalid", "bodies sent invalid")
            if done:
                ctl.done.set()
            ctl.node.counters.ok(key)
        except MessageRejected as e:
            ctl.node.rejects.reject(key, e.reason, e.detail)

    def _count_gap(self, frame: int) -> None:
        last = self._last_frame_no
        if last is not None and frame > last + 1:
            self.frame_gaps += frame - last - 1
        self._last_frame_no = frame if last is None or frame > last else last

    def _publish(self, out: FrameOut, frame: int, pose_time: float, stamp: float) -> None:
        """The CommandFrame: the frame's commands, and stop for every held robot."""
        fleet = self.fleet
        # steady: every robot tracking and seen, none held (the common frame: no array pass)
        held = _NO_ROBOTS if fleet._steady else fleet.held()
        if held.size:
            held = held[~np.isin(held, out.idx)]
        idx = out.idx
        if held.size:
            z = np.zeros(held.size)
            idx = np.concatenate((idx, held))
            cols = [np.concatenate((a, z)) for a in (out.w_left, out.w_right, out.v, out.w)]
            stop = np.concatenate((out.stop, np.ones(held.size, bool)))
        else:
            cols = [out.w_left, out.w_right, out.v, out.w]
            stop = out.stop
        self._put_frame(idx, cols, stop, frame, pose_time, stamp)
        if self.per_robot:
            self._put_robot_cmds(out, pose_time, stamp)

    def _put_frame(self, idx, cols, stop, frame, pose_time, stamp) -> None:
        self._seq += 1
        wl, wr, v, w = cols
        f = self.fleet
        if idx is f._ident:  # every robot in the config's order, none held: the lists at hand
            ids = f.ids
            stops = self._no_stops if not stop.any() else stop.tolist()
        else:
            ids, stops = self.ids_arr[idx].tolist(), stop.tolist()
        payload = self.encode(
            self.cfg.bridge.name, self._seq, stamp, frame, pose_time, ids, (wl, wr, v, w), stops
        )
        assert self.cmd_pub is not None
        self.cmd_pub.put(payload)

    def _put_robot_cmds(self, out: FrameOut, pose_time: float, stamp: float) -> None:
        ids, seq = self.fleet.ids, self.fleet.seq
        for k, i in enumerate(out.idx.tolist()):
            self.robot_cmd_pubs[i].put(
                encode(
                    WheelCommand(
                        schema=SCHEMA_VERSION,
                        robot=ids[i],
                        seq=int(seq[i]),
                        stamp=stamp,
                        w_left=float(out.w_left[k]),
                        w_right=float(out.w_right[k]),
                        v=float(out.v[k]),
                        w=float(out.w[k]),
                        stop=bool(out.stop[k]),
                        pose_time=pose_time,
                    )
                )
            )

    def _states(self, idx: np.ndarray, now: float, stamp: float, lat: float) -> None:
        """ControllerState and Reference of the few robots due, within the fleet's budget."""
        if not idx.size:
            return
        due = idx[now - self.last_state[idx] >= self.state_period]
        if not due.size:
            return
        due = due[: self.state_per_frame]
        self.last_state[due] = now
        ctl, keys, session = self.ctl, self.ctl.node.keys, self.session
        assert session is not None
        for i in due.tolist():
            r = self.fleet.ids[i]
            loop = ctl.loops[r]
            self.fleet.export(i, loop)
            session.put(keys.state(r), encode(ctl.state_msg(loop, lat)))
            if loop.mode == "tracking":
                session.put(keys.reference(r), ctl.reference_msg(loop, stamp))

    def _event(self, kind: str, text: str, idx: np.ndarray, level: str = "warn") -> None:
        """One event per robot for a few robots; one event naming them all for many."""
        ids = self.ids_arr[idx].tolist()
        log = self.ctl.log
        if len(ids) <= 10:
            for r in ids:
                log.log(kind, text, level=level, robot=r)
        else:
            log.log(kind, f"{len(ids)} robots: {text}", level=level, robots=ids)

    # --- the wait loop's period, the way out ---------------------------------------------------

    def tick(self) -> None:
        """The stale-pose watchdog and the absent robots: stops sent at once, events logged."""
        now = self.ctl.mono()
        with self.lock:
            stale = self.fleet.check_stale(now)
            absent = self.fleet.check_absent(now)
            gone = np.concatenate((stale, absent))
            if gone.size:
                z = np.zeros(gone.size)
                self._put_frame(
                    gone, [z, z, z, z], np.ones(gone.size, bool), 0, 0.0, self.ctl.wall()
                )
                ages = now - self.fleet.last_rx[stale]
        if stale.size:
            self._event(
                "stale_pose",
                f"no pose for {float(np.min(ages)):.3f} s: robot stopped, weights frozen",
                stale,
            )
        if absent.size:
            self._event(
                "absent",
                f"not in any pose frame {self.fleet.pose_timeout:g} s after the first one: stopped",
                absent,
            )

    def stop_all(self, times: int = 3) -> None:
        """Every robot done, and ``times`` CommandFrames of stops for all of them."""
        with self.lock:
            f = self.fleet
            f.mode[:] = DONE
            f._steady = False
            f.last_v[:] = 0.0
            f.last_w[:] = 0.0
            idx = np.arange(f.n)
            z = np.zeros(f.n)
            for _ in range(times):
                self._put_frame(idx, [z, z, z, z], np.ones(f.n, bool), 0, 0.0, self.ctl.wall())

    def sync(self, robot: str | None = None) -> None:
        """Write the arrays into the RobotLoops (one robot, or all): for queries, checkpoints
        and the summary."""
        f = self.fleet
        with self.lock:
            if robot is not None:
                f.export(f.pos[robot], self.ctl.loops[robot])
                return
            for i, r in enumerate(f.ids):
                f.export(i, self.ctl.loops[r])

    def save_checkpoints(self, halt: threading.Event, interval: float) -> None:
        """The checkpoint worker: every ``interval`` s, every robot's weights in one file (one
        write, two fsyncs: a file per robot was 1000 writes and 2000 fsyncs every interval, half
        the controller's CPU at N = 1000); the writes stay off the frame path."""
        ctl, f = self.ctl, self.fleet
        if not ctl.law.n_weights:
            return
        while not halt.wait(interval):
            with self.lock:  # copies only: the lists are made once the frames may go on
                W, t = f.W.T.copy(), f.t.copy()
            ctl.save_fleet_checkpoint(f.ids, W.ravel().tolist(), t.tolist())  # robot by robot

    def summary_into(self, robots: dict) -> dict:
        """Add the fleet's figures to the controller's summary ``robots`` (per robot: latency,
        rejects, absent); returns the fleet-wide ones."""
        f = self.fleet
        for i, r in enumerate(f.ids):
            s = robots[r]
            s["latency_ms"] = self.latency.robot(i)
            s["rejected"] = int(f.rejected[i])
            s["absent"] = bool(f.absent[i] and not f.seen[i])
        return {
            "frames": self.frames,
            "frame_gaps": self.frame_gaps,
            "frame_latency_ms": self.frames_ms.summary(),
            "latency_ms": self.latency.pooled(),
        }
