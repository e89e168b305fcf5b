"""The Rerun mirror: every message of the lab, logged to a Rerun recording.

The mirror is its own process, so Rerun's cost never lands on the
controller.  It subscribes to ``{prefix}/**`` and to the liveliness of
``{prefix}/alive/**``; its Zenoh callback only hands each sample's payload
to one worker thread through a queue bounded in samples and bytes; when the
queue is full the sample is dropped and counted, never waited for.  The
worker decodes (:func:`messages.decode`), checks, gathers rows and sends each
entity's rows with ``send_columns`` (every :data:`FLUSH_INTERVAL` seconds the
entities that have :data:`ENTITY_ROWS` rows or whose rows have waited
:data:`ENTITY_AGE`: few, large chunks, each costing CPU, file and an index
entry), on the messages' own clocks:

* ``stamp`` (timestamp): every message's send time;
* ``capture_time`` (timestamp): Pose.capture_time, on the pose entities;
* ``trajectory_time`` (duration): Reference.t and ControllerState.t.

Liveliness tokens appearing and vanishing become text-log lines
("bridge joined", "controller left") stamped with the mirror's clock.  A
payload that is not a valid message, a message on the wrong key, or one
stamped (a pose: captured) outside the recorder's time window
(:func:`messages.check_times`, back the larger of ``max_pose_age`` and
:data:`MAX_LAG`, ahead 0.5 s: reasons ``stale`` and ``future``, so nothing
lands far away on the timelines, while a message the mirror itself received
late is still recorded) is
counted by reason (on its own key for the lab's robots and nodes and the
first :data:`MAX_KEYS` other keys, then all other keys together under
``(other keys)``; messages of more than :data:`MAX_EXTRA` robots or nodes
beyond the config's are refused as ``too_many``, so a flood of new keys
grows neither memory nor files) and logged as a text-log warning (the first
:data:`REJECT_WARNINGS_PER_KEY` per key and :data:`REJECT_WARNINGS` in all
in detail); the mirror never stops
for one.  The mirror's own events (started, rejects, stopped) go to
``{run_dir}/events.jsonl`` and out on ``{prefix}/events/mirror``; its
subscriber takes remote samples only, so it never mirrors itself.

Modes (``[mirror] mode``): ``record`` writes ``{run_dir}/{path}``;
``live`` also serves a second stream, with the same recording id, over gRPC
on ``bind:grpc_port`` and a web viewer on ``web_port``, printing both URLs;
``off`` does nothing.  The file keeps every message; the viewer's stream
carries what a person can see: rows decimated per entity to
``live_rate_hz`` (30 Hz), each group of series (errors, weights, commands,
wheels, costs, round trips) as one entity of several instances (as in the
file), sent every
``live_flush_interval`` (0.5 s) as one chunk per entity, and the entities
nobody reads to the half second (histories, a robot's second tab, the
fleet's plots: :func:`dashboard.live_slow`) every :data:`LIVE_SLOW_FACTOR`
flushes.  Per-robot plots go live only for the robots with panels
(``mirror.panels``), and a robot seen in pose frames is drawn by the
fleet's entities, not its own.  The web viewer ingests some 10 ms of chunks
per frame, so the number of chunks a second, not of rows, decides whether it
keeps up (docs/realtime.md).

A fleet's ``PoseFrame`` (``{prefix}/mocap/frame``) and ``CommandFrame``
(``{prefix}/bridges/{bridge}/cmd``) are logged as one row each, an instance
per robot, on the ``fleet`` entities of :mod:`adp_service.dashboard`: the
cost per frame does not grow with the entities, and the mirror stays a
process of its own at nice 10, off the control path.  ``mirror-stats.json`` says how
many rows went live, how many were left out, and the mirror's part of the
viewer's lag (a row's stamp to its hand-off to the gRPC server;
:mod:`adp_service.viewer` measures the whole lag from the browser).

On SIGINT/SIGTERM/SIGHUP the queue is drained, the recording flushed and
closed, then rewritten with its footer by ``rerun rrd optimize`` (so ``rerun
rrd verify`` accepts it; written while running, the footer's index would grow
the mirror by an entry per chunk for as long as it runs: :func:`_write_footer`)
and ``{run_dir}/mirror-stats.json`` written.  A killed mirror leaves the file
whole up to its last chunk, without a footer.  Entity paths: see
:mod:`adp_service.dashboard`.

Run it as ``python -m adp_service.mirror --config lab.toml --run-dir runs/x``.
"""

from __future__ import annotations

import math
import os
import queue
import socket
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from urllib.parse import quote

import numpy as np

from . import messages as m
from .config import Config
from .dashboard import (
    APP_ID,
    HEADING_LENGTH,
    LIVE_GROUPS,
    LIVE_WINDOW_S,
    TIMELINE_CAPTURE,
    TIMELINE_STAMP,
    TIMELINE_TRAJECTORY,
    FleetPaths,
    RobotPaths,
    fleet_cmd_styles,
    fleet_reference_styles,
    fleet_styles,
    lab_blueprint,
    live_series_styles,
    live_slow,
    log_path,
    panel_robots,
    series_styles,
    world_styles,
)
from .keys import Keys, robot_of
from .runtime import Counters, EventLog, Node, run_cli

__all__ = [
    "MirrorError",
    "check_key",
    "QUEUE_SIZE",
    "FLUSH_INTERVAL",
    "REJECT_WARNINGS_PER_KEY",
    "REJECT_WARNINGS",
    "MAX_KEYS",
    "MAX_EXTRA",
    "STATS_FILE",
    "run_mirror",
    "main",
]

QUEUE_SIZE = 20_000
"""Samples waiting for the worker before new ones are dropped (some 45 s of one robot's traffic)."""
QUEUE_BYTES = 16 * 1024 * 1024
"""Payload bytes waiting for the worker before new samples are dropped: a fleet's frames are
large, so the count alone would let the backlog of a mirror starved of CPU grow to hundreds
of MB."""
DRAIN_BUDGET = 15.0
"""Seconds the worker may take at the end to log what is still queued; the rest is counted as
dropped, so the recording is always closed (its footer written) well inside the launcher's
stop timeout for the mirror (:data:`adp_service.launcher.STOP_TIMEOUTS`)."""
DRAIN_INTERVAL = 0.02  # s between worker passes over the queue
MAX_LAG = 5.0
"""Seconds a message may be stamped before the mirror's callback sees it and still be recorded
(at least the controller's ``max_pose_age``); older and future ones are refused."""
FLUSH_INTERVAL = 5.0
"""Seconds between the worker's sends to the recording: of each entity that is due
(:data:`ENTITY_ROWS`, :data:`ENTITY_AGE`), one chunk.

Each chunk costs bytes in the file and CPU in the mirror, and the viewer and the footer's index
an entry, so a fleet's many entities want few, large chunks (the README's fleet section has
the figures).  A clean or signalled exit sends what is gathered.  The live stream has its own,
short, ``live_flush_interval``."""
FLUSH_ROWS = 400_000
"""Rows gathered that send all of the recording's chunks before :data:`FLUSH_INTERVAL` is up
(a 100-robot lab holds some 50 000, in a few MB: :class:`_Rows`)."""
ENTITY_ROWS = 600
"""Rows of one entity that send its chunk to the file at the next flush (5 s of a 120 Hz
stream: a fleet's frames, a robot's poses and commands).  The rows wait in memory until then
(:class:`_Rows`): at 100 robots a fleet's frames are some 8 KB a capture, so 15 s chunks held
up to 14 MB and swung the mirror's memory by 10 MiB on that period (``bench/mirror_file.py``:
the RSS after the first minute 148 MiB at 1800 rows, 131 at 600)."""
ENTITY_AGE = 60.0
"""Seconds (on the ``stamp`` timeline) an entity's first gathered row may lag the newest row
gathered before its chunk goes to the file anyway.

At 100 robots, one chunk per entity every :data:`FLUSH_INTERVAL` was 360 chunks/s: 0.14 CPU s
per lab second and 64 MB of file a minute, against 0.04 and 34 at 14 chunks/s.  A robot's
low-rate series (its ControllerState, Reference and LinkStats come a few times a second at
that size) therefore wait for :data:`ENTITY_ROWS` rows or this age, whichever comes first;
text logs go every flush.  The file's entities start staggered (:class:`_Columns`), so the
rows held stay level from the first minute on.  A clean or signalled end sends everything; a
killed mirror loses up to this much of the low-rate series (the events are in
``events.jsonl`` too) and up to :data:`ENTITY_ROWS` rows and a flush interval of the others
(10 s at 120 Hz)."""
CLOSE_FLUSH = 10.0
"""Seconds each stream may take to flush when the recording is closed."""
SYNC_INTERVAL = 1.0
"""Seconds between waits for the recording's file writer to catch up (:meth:`_Mirror._sync`)."""
SYNC_TIMEOUT = 5.0
"""Seconds the worker waits for it at most each time."""
LIVE_SLOW_FACTOR = 4
"""The live stream's histories and the panels not drawn at first (:func:`dashboard.live_slow`)
are sent every this many ``live_flush_interval``: fewer chunks for the web viewer to take in."""
REJECT_WARNINGS_PER_KEY = 20
"""Rejects logged in detail per key; later ones are only counted."""
REJECT_WARNINGS = 400
"""Rejects logged in detail per run, all keys together; later ones are only counted."""
MAX_KEYS = 64
"""Keys counted on their own besides the lab's own (its robots' and nodes');
the rest under one counter."""
MAX_EXTRA = 8
"""Robots (and nodes) not in the config the mirror still records;
messages of further ones are refused."""
NODES = ("controller", "bridge", "sim", "mirror", "mocap", "launcher")
STATS_FILE = "mirror-stats.json"
NODE = "mirror"

_LEAF_TYPES = {
    "pose": m.Pose,
    "reference": m.Reference,
    "wheels/cmd": m.WheelCommand,
    "state": m.ControllerState,
    "link": m.LinkStats,
}
_FRAMES = (m.PoseFrame, m.CommandFrame)
_TIMESTAMP_TIMELINES = frozenset({TIMELINE_STAMP, TIMELINE_CAPTURE})
_TEXT_KEY = "(text log)"
"""Counter key of the mirror's own text-log lines (presence, reject warnings)."""
_LEVELS = {"debug": "DEBUG", "info": "INFO", "warn": "WARN", "error": "ERROR"}


class MirrorError(RuntimeError):
    """The mirror could not set up its recording (file, gRPC or web port)."""


# --- checking samples -------------------------------------------------------------------------


def check_key(keys: Keys, key: str, msg) -> None:
    """Reject a message whose type or robot does not match the key it came on.

    Parameters
    ----------
    keys : Keys
        The key layout of the lab's prefix.
    key : str
        The key expression the sample arrived on.
    msg : Message
        The decoded message.  Keys outside the layout of :mod:`adp_service.keys`
        accept any message.

    Raises
    ------
    MessageRejected
        ``reason`` is ``key`` (wrong type for the key), ``robot`` (robot id
        differs from the key's; a CommandFrame: bridge), ``node`` (event node
        differs from the key's) or ``frame`` (a frame's columns differ in length,
        :func:`messages.check_frame`).
    """
    if key == keys.pose_frame:
        if type(msg) is not m.PoseFrame:
            raise m.MessageRejected("key", f"{type(msg).__name__} on {key}, expected PoseFrame")
    bridges = f"{keys.prefix}/bridges/"
    if key.startswith(bridges) and key.endswith("/cmd"):
        bridge = key[len(bridges) : -len("/cmd")]
        if type(msg) is not m.CommandFrame:
            raise m.MessageRejected("key", f"{type(msg).__name__} on {key}, expected CommandFrame")
        if msg.robot != bridge:
            raise m.MessageRejected("robot", f"bridge {msg.robot!r} on the key of {bridge!r}")
    if isinstance(msg, _FRAMES):
        m.check_frame(msg)
    split = robot_of(key, keys.prefix)
    if split is not None:
        robot, leaf = split
        want = _LEAF_TYPES.get(leaf)
        if want is not None and type(msg) is not want:
            raise m.MessageRejected(
                "key", f"{type(msg).__name__} on {key}, expected {want.__name__}"
            )
        if msg.robot != robot:
            raise m.MessageRejected("robot", f"robot id {msg.robot!r} on the key of {robot!r}")
        return
    head = keys.event("")
    if key.startswith(head):
        if not isinstance(msg, m.Event):
            raise m.MessageRejected("key", f"{type(msg).__name__} on {key}, expected Event")
        if msg.node != key[len(head) :]:
            raise m.MessageRejected("node", f"node {msg.node!r} on the key of {key[len(head) :]!r}")


# --- rows for send_columns --------------------------------------------------------------------

_WIDTH = {"scalar": 1, "point": 2, "arrow": 4, "scalars": 1, "points": 2, "arrows": 4}
"""Floats per instance of each row kind (text rows have none)."""
_MULTI = frozenset({"scalars", "points", "arrows"})
"""The kinds whose rows hold several instances each (a group of series, a fleet's frame)."""
_FIRST_ROWS = 16
"""Rows an entity's buffers hold at first; they double as they fill."""
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


class _Rows:
    """One entity's rows gathered until they are sent: numpy buffers, not Python objects.

    A row's times (one float per timeline) and its floats go into arrays that double as they
    fill (a multi-instance row's instance count into a third), so a hundred thousand rows
    held for :data:`ENTITY_AGE` are a few large blocks, given back whole when sent, rather
    than millions of small tuples and floats scattered over the heap.  Text rows keep their
    (text, level) pairs in a list.  ``share`` (0 to 1] scales the entity's rows and age limits
    (:meth:`_Columns.flush_due`): an entity's first chunk is cut short by its own share so that
    entities started together do not all fill and go out together.
    """

    __slots__ = ("kind", "width", "times", "n", "vals", "nv", "lens", "text", "share")

    def __init__(self, kind: str, n_times: int, share: float = 1.0):
        self.kind = kind
        self.width = _WIDTH.get(kind, 0)
        self.times = np.empty((n_times, _FIRST_ROWS))
        self.n = 0
        self.vals = np.empty(_FIRST_ROWS * max(self.width, 1))
        self.nv = 0
        self.lens = np.empty(_FIRST_ROWS, dtype=np.int64) if kind in _MULTI else None
        self.text: list | None = [] if kind == "text" else None
        self.share = share

    def add(self, times, value) -> None:
        n = self.n
        if n == self.times.shape[1]:
            self.times = _grown(self.times, 2 * n)
            if self.lens is not None:
                self.lens = _grown(self.lens, 2 * n)
        self.times[:, n] = times
        self.n = n + 1
        if self.text is not None:
            self.text.append(value)
            return
        if self.lens is None:
            k, v = self.width, value
        else:
            v = np.asarray(value, dtype=np.float64).reshape(-1)
            k = v.size
            self.lens[n] = k // self.width
        nv = self.nv
        if nv + k > self.vals.size:
            self.vals = _grown(self.vals, max(2 * self.vals.size, nv + k))
        if k == 1 and self.lens is None:  # a scalar
            self.vals[nv] = v
        else:
            self.vals[nv : nv + k] = v
        self.nv = nv + k

    def stamp(self, at: int) -> np.ndarray:
        """The times of timeline ``at`` (its place among the entity's timelines), row by row."""
        return self.times[at, : self.n]

    def columns(self, rr):
        """The rows as ``send_columns`` takes them."""
        if self.text is not None:
            return rr.TextLog.columns(
                text=[t for t, _ in self.text], level=[lv for _, lv in self.text]
            )
        v = self.vals[: self.nv]
        kind = self.kind
        if kind in ("scalar", "scalars"):
            cols = rr.Scalars.columns(scalars=v)
        elif kind in ("point", "points"):
            cols = rr.Points2D.columns(positions=v.reshape(-1, 2))
        elif kind in ("arrow", "arrows"):
            a = v.reshape(-1, 4)
            cols = rr.Arrows2D.columns(origins=a[:, :2], vectors=a[:, 2:])
        else:
            raise ValueError(f"unknown row kind {kind!r}")
        return cols if self.lens is None else cols.partition(self.lens[: self.n])


def _grown(a: np.ndarray, size: int) -> np.ndarray:
    """``a`` copied into a buffer of ``size`` along its last axis."""
    b = np.empty((*a.shape[:-1], size), dtype=a.dtype)
    b[..., : a.shape[-1]] = a
    return b


class _Columns:
    """Rows gathered per entity until the next flush, then sent with ``send_columns``.

    An entity always gets the same timelines, so one group is keyed by
    (entity path, archetype, timeline names).  With ``stagger`` (the file's), each entity's
    first chunk is cut short by a share of its own (spread evenly, in the order entities first
    come), so the entities of a fleet started together go out spread over
    :data:`ENTITY_AGE` rather than all in the same flush: the rows held, and the memory they
    take, stay level instead of rising and falling by tens of MiB on that period.
    """

    def __init__(self, rate_hz: float | None = None, stagger: bool = False):
        self._groups: dict[tuple, _Rows] = {}
        self.pending = 0
        self._gap = 1.0 / rate_hz if rate_hz else 0.0
        self._next: dict[str, float] = {}  # per entity: the stamp from which the next row passes
        self._stagger = stagger
        self._started: set[str] = set()  # entities whose first chunk has begun
        self.skipped = 0  # rows left out by the decimation
        self.sent = 0
        self.oldest: float | None = None  # stamp of the oldest row waiting (s)
        self.newest = -math.inf  # stamp of the newest row gathered (s): the age rule's clock

    def add(self, path: str, kind: str, times: dict[str, float], value) -> None:
        """Gather one row: ``kind`` is scalar, point, arrow or text; ``times`` maps timeline to s.

        With a rate, a row of an entity comes less than 1/rate after the last one kept (on
        the ``stamp`` timeline) is left out; text rows are always kept.
        """
        stamp = times.get(TIMELINE_STAMP)
        if self._gap and kind != "text" and stamp is not None:
            nxt = self._next.get(path)
            if nxt is not None and stamp < nxt:
                self.skipped += 1
                return
            # keep to the grid (120 Hz in, 30 Hz out, not 24), restart it after a gap
            restart = nxt is None or stamp - nxt >= self._gap
            self._next[path] = stamp + self._gap if restart else nxt + self._gap
        if stamp is not None:
            if self.oldest is None or stamp < self.oldest:
                self.oldest = stamp
            if stamp > self.newest:
                self.newest = stamp
        gkey = (path, kind, tuple(times))
        group = self._groups.get(gkey)
        if group is None:
            share = 1.0
            if self._stagger and path not in self._started:
                self._started.add(path)
                share = 1.0 - (len(self._started) * _GOLDEN) % 1.0  # in (0, 1]
            group = self._groups[gkey] = _Rows(kind, len(times), share)
        group.add(tuple(times.values()), value)
        self.pending += 1

    def flush(self, rec, keep=None) -> float | None:
        """Send every gathered group (with ``keep``, those whose path it does not keep) and
        forget it; the oldest stamp sent (s), or None."""
        return self._send(rec, None if keep is None else lambda k, g: keep(k[0]))

    def flush_due(self, rec, rows: int | None = None, age: float | None = None) -> float | None:
        """Send the groups of at least ``rows`` rows (:data:`ENTITY_ROWS`), those whose first
        row is ``age`` s (:data:`ENTITY_AGE`) older than the newest row gathered (``stamp``) and
        every text log; keep the rest gathering.  An entity's first chunk (with ``stagger``)
        goes at its share of ``rows`` and ``age``.  The oldest stamp sent (s), or None."""
        rows = ENTITY_ROWS if rows is None else rows
        age = ENTITY_AGE if age is None else age
        newest = self.newest

        def hold(gkey, g: _Rows) -> bool:
            if g.kind == "text" or g.n >= rows * g.share:
                return False
            at = _stamp_at(gkey)
            return at is not None and g.times[at, 0] > newest - age * g.share

        return self._send(rec, hold)

    def _send(self, rec, hold=None) -> float | None:
        """Send and forget every group but those ``hold(key, group)`` keeps."""
        import rerun as rr

        groups = self._groups
        if hold is None:
            self._groups = {}
        else:
            self._groups = {k: g for k, g in groups.items() if hold(k, g)}
            groups = {k: g for k, g in groups.items() if k not in self._groups}
        n = sum(g.n for g in groups.values())
        self.sent, self.pending = self.sent + n, self.pending - n
        sent_oldest = _oldest(groups)
        self.oldest = _oldest(self._groups)
        for (path, _, names), g in groups.items():
            indexes = [_time_column(rr, t, g.times[j, : g.n]) for j, t in enumerate(names)]
            rec.send_columns(path, indexes=indexes, columns=g.columns(rr))
        return sent_oldest


def _stamp_at(gkey: tuple) -> int | None:
    """Where the ``stamp`` timeline is among a group's timelines (None: it has none)."""
    names = gkey[2]
    return names.index(TIMELINE_STAMP) if TIMELINE_STAMP in names else None


def _oldest(groups: dict) -> float | None:
    stamps = []
    for gkey, g in groups.items():
        at = _stamp_at(gkey)
        if at is not None and g.n:
            stamps.append(float(g.stamp(at).min()))
    return min(stamps) if stamps else None


def _time_column(rr, timeline: str, values: np.ndarray):
    if timeline in _TIMESTAMP_TIMELINES:
        return rr.TimeColumn(timeline, timestamp=values)
    return rr.TimeColumn(timeline, duration=values)


def _pct(a, q) -> float | None:
    v = float(np.nanpercentile(a, q)) if np.isfinite(a).any() else None
    return None if v is None else round(v, 3)


# --- messages to rows -------------------------------------------------------------------------


class _Logger:
    """Turns queue items into rows, logs static styling once per entity, counts what it logged."""

    def __init__(
        self,
        rec,
        robots: list[str],
        live=None,
        live_rate_hz: float = 30.0,
        panels: list[str] | None = None,
    ):
        self.rec = rec
        self.cols = _Columns(stagger=True)
        self.live = live  # the viewer's stream (live mode): decimated per entity, its own flushes
        self.live_cols = _Columns(live_rate_hz) if live is not None else None
        self.live_lag_ms: list[float] = []  # per live send: now - the oldest row's stamp
        self.logged: dict[str, int] = defaultdict(int)
        self._index = {r: i for i, r in enumerate(robots)}
        self._styled: set[str] = set()
        self._weights: dict[str, int] = {}
        # live: per-robot plots only for the robots with panels; a robot seen in pose frames is
        # drawn by the fleet's entities, not its own
        self._panels = set(panel_robots(robots, panels))
        self._framed: set[str] = set()
        self._frame_ids: tuple[str, ...] | None = None
        self._frame_at = np.zeros(0, dtype=np.intp)  # the frame's bodies' places in _index
        self._ref_ids: tuple[str, ...] | None = None
        self._ref_has = np.zeros(0, dtype=bool)  # which of the frame's bodies have a reference
        # each robot's newest reference x, y by its place in _index (NaN: none yet)
        self._ref_xy = np.full((max(len(robots), 1) + 16, 2), np.nan)
        self._fleet = FleetPaths()
        self._cmd_ids: dict[str, tuple[str, ...]] = {}  # per bridge
        # the method that logs each type of message (any other type is not logged)
        self._log_by_type: dict[type, Callable] = {
            m.Pose: self._pose,
            m.Reference: self._reference,
            m.WheelCommand: self._cmd,
            m.ControllerState: self._state,
            m.LinkStats: self._link,
            m.Event: self._event,
            m.PoseFrame: self._pose_frame,
            m.CommandFrame: self._cmd_frame,
        }

    def add(self, item: tuple) -> None:
        """Add one queue item: ("msg", key, message, t), ("text", path, (text, level), t)."""
        what, key, payload, t_recv = item
        if what == "text":
            self._row(key, "text", {TIMELINE_STAMP: t_recv}, payload)
            return
        self._message(payload)
        self.logged[key] += 1

    def _row(self, path: str, kind: str, times: dict[str, float], value, live=True) -> None:
        self.cols.add(path, kind, times, value)
        if live and self.live_cols is not None:
            self.live_cols.add(path, kind, times, value)

    def _live_world(self, robot: str) -> bool:
        return robot not in self._framed

    def _live_plots(self, robot: str) -> bool:
        return robot in self._panels

    def _static(self, path: str, arch, live: bool = True) -> None:
        self.rec.log(path, arch, static=True)
        if live and self.live is not None:
            self.live.log(path, arch, static=True)

    def _series_styles(self, robot: str, n_weights: int, which) -> None:
        """Series styles, the same in the file and live: one per group (:data:`LIVE_GROUPS`,
        a name and colour per instance) and one per ungrouped series (loss, latency)."""
        grouped = tuple(RobotPaths(robot).group(g) + "/" for g in LIVE_GROUPS)
        for path, arch in series_styles(robot, n_weights):
            if which(path) and not path.startswith(grouped):
                self._static(path, arch)
        for path, arch in live_series_styles(robot, n_weights):
            if which(path):
                self._static(path, arch)

    def _group(self, robot: str, group: str, times: dict[str, float], values) -> None:
        """A group of series (:data:`LIVE_GROUPS`): one entity of an instance per series,
        ``/plots/{robot}/{group}``, in the file and live: a chunk per group and flush, not one
        per series."""
        path, row = RobotPaths(robot).group(group), tuple(values)
        self.cols.add(path, "scalars", times, row)
        if self.live_cols is not None and self._live_plots(robot):
            self.live_cols.add(path, "scalars", times, row)

    def flush(self) -> None:
        """Send every row gathered for the file (the end of a run, a full buffer)."""
        self.cols.flush(self.rec)

    def flush_due(self) -> None:
        """Send the file's entities that are due (:meth:`_Columns.flush_due`)."""
        self.cols.flush_due(self.rec)

    def flush_live(self, slow: bool = True) -> None:
        """Send the live stream's gathered rows (one chunk per entity), noting how late they go;
        without ``slow``, only those of the entities drawn now (:func:`dashboard.live_slow`:
        histories and other tabs wait for the next slow flush)."""
        lc = self.live_cols
        if lc is None or not lc.pending:
            return
        oldest = lc.flush(self.live, None if slow else live_slow)
        if oldest is not None and not slow and len(self.live_lag_ms) < 100_000:
            self.live_lag_ms.append(1000.0 * (time.time() - oldest))

    def live_stats(self) -> dict | None:
        """Rows sent to and left out of the live stream, and the mirror's part of its lag (ms)."""
        lc = self.live_cols
        if lc is None:
            return None
        lags = np.asarray(self.live_lag_ms or [np.nan])
        return {
            "rows_sent": lc.sent,
            "rows_decimated": lc.skipped,
            "sends": len(self.live_lag_ms),
            "send_lag_ms": {"p50": _pct(lags, 50), "p99": _pct(lags, 99), "max": _pct(lags, 100)},
        }

    # styling

    def _style(self, robot: str, n_weights: int = 0) -> RobotPaths:
        if robot not in self._styled:
            self._styled.add(robot)
            index = self._index.setdefault(robot, len(self._index))
            for path, arch in world_styles(robot, index):
                self._static(path, arch)
            self._series_styles(robot, 0, lambda path: True)
        if n_weights > self._weights.get(robot, 0):
            self._series_styles(robot, n_weights, lambda path: "/weights" in path)
            self._weights[robot] = n_weights
        return RobotPaths(robot)

    # one method per message type

    def _message(self, msg) -> None:
        log = self._log_by_type.get(type(msg))
        if log is not None:
            log(msg)

    def _pose(self, msg: m.Pose) -> None:
        p = self._style(msg.robot)
        times = {TIMELINE_STAMP: msg.stamp, TIMELINE_CAPTURE: msg.capture_time}
        xy = (msg.x, msg.y)
        live = self._live_world(msg.robot)
        self._row(p.robot_point, "point", times, xy, live)
        self._row(p.trail, "point", times, xy, live)
        heading = (HEADING_LENGTH * np.cos(msg.theta), HEADING_LENGTH * np.sin(msg.theta))
        self._row(p.heading, "arrow", times, (*xy, *heading), live)

    def _reference(self, msg: m.Reference) -> None:
        p = self._style(msg.robot)
        times = {TIMELINE_STAMP: msg.stamp, TIMELINE_TRAJECTORY: msg.t}
        live = self._live_world(msg.robot)
        self._row(p.reference, "point", times, (msg.x, msg.y), live)
        self._row(p.reference_path, "point", times, (msg.x, msg.y), live)
        i = self._indexes((msg.robot,))[0]
        if i >= len(self._ref_xy):
            grown = np.full((2 * i + 1, 2), np.nan)
            grown[: len(self._ref_xy)] = self._ref_xy
            self._ref_xy = grown
        self._ref_xy[i] = (msg.x, msg.y)

    def _indexes(self, ids) -> list[int]:
        return [self._index.setdefault(r, len(self._index)) for r in ids]

    def _pose_frame(self, msg: m.PoseFrame) -> None:
        """A capture of every body: one row of an instance per valid body on each fleet entity,
        and, live, one of each framed robot's newest reference (the file has each robot's
        references as they came, ``/world/{robot}/reference``: a copy of them at the frame
        rate would be the largest part of the file and of its index)."""
        f = self._fleet
        x, y, th = (np.array(c, dtype=np.float64) for c in (msg.x, msg.y, msg.theta))
        if all(msg.valid):
            ids = tuple(msg.ids)
        else:
            keep = np.flatnonzero(np.array(msg.valid, dtype=bool))
            ids = tuple(msg.ids[i] for i in keep.tolist())
            x, y, th = x[keep], y[keep], th[keep]
        if not ids:
            return
        if ids != self._frame_ids:  # labels and colours follow the frame's bodies
            self._frame_ids = ids
            self._framed.update(ids)
            at = self._indexes(ids)
            self._frame_at = np.array(at, dtype=np.intp)
            self._ref_ids = None  # the references' styles follow the bodies too
            for path, arch in fleet_styles(ids, at):
                self._static(path, arch)
        times = {TIMELINE_STAMP: msg.stamp, TIMELINE_CAPTURE: msg.capture_time}
        xy = np.stack((x, y), axis=1)
        self._row(f.robots, "points", times, xy)
        self._row(f.trail, "points", times, xy)
        arrows = np.stack((x, y, HEADING_LENGTH * np.cos(th), HEADING_LENGTH * np.sin(th)), 1)
        self._row(f.heading, "arrows", times, arrows)
        lc = self.live_cols
        if lc is None:  # the file has each robot's own references (the samples themselves)
            return
        rxy = self._ref_xy[self._frame_at]
        has = ~np.isnan(rxy[:, 0])
        if not has.any():
            return
        if not np.array_equal(has, self._ref_has) or self._ref_ids is None:
            self._ref_has = has
            self._ref_ids = tuple(ids[i] for i in np.flatnonzero(has).tolist())
            for path, arch in fleet_reference_styles(self._frame_at[has].tolist()):
                self.live.log(path, arch, static=True)
        if not has.all():
            rxy = rxy[has]
        lc.add(f.reference, "points", times, rxy)
        lc.add(f.reference_path, "points", times, rxy)

    def _cmd_frame(self, msg: m.CommandFrame) -> None:
        """One bridge's commands: v and w a row of an instance per robot, the frame's latency
        and how many robots were told to stop."""
        f, bridge, ids = self._fleet, msg.robot, tuple(msg.ids)
        if self._cmd_ids.get(bridge) != ids:
            self._cmd_ids[bridge] = ids
            for path, arch in fleet_cmd_styles(bridge, ids, self._indexes(ids)):
                self._static(path, arch)
        times = {TIMELINE_STAMP: msg.stamp}
        if ids:  # arrays: a row of a hundred floats waits up to ENTITY_ROWS frames
            self._row(f.cmd(0, bridge), "scalars", times, np.array(msg.v, dtype=np.float64))
            self._row(f.cmd(1, bridge), "scalars", times, np.array(msg.w, dtype=np.float64))
        if msg.pose_time > 0:
            self._row(f.latency(bridge), "scalar", times, 1000.0 * (msg.stamp - msg.pose_time))
        self._row(f.stopped(bridge), "scalar", times, float(sum(msg.stop)))

    def _cmd(self, msg: m.WheelCommand) -> None:
        p = self._style(msg.robot)
        times = {TIMELINE_STAMP: msg.stamp}
        self._group(msg.robot, "cmd", times, (msg.v, msg.w))
        self._group(msg.robot, "wheels", times, (msg.w_left, msg.w_right))
        if msg.pose_time > 0:
            latency = 1000.0 * (msg.stamp - msg.pose_time)
            self._row(p.latency_pose_to_cmd, "scalar", times, latency, self._live_plots(msg.robot))

    def _state(self, msg: m.ControllerState) -> None:
        p = self._style(msg.robot, len(msg.W))
        times = {TIMELINE_STAMP: msg.stamp, TIMELINE_TRAJECTORY: msg.t}
        self._group(msg.robot, "error", times, msg.z)
        if len(msg.W):
            self._group(msg.robot, "weights", times, msg.W)
        self._group(msg.robot, "cost", times, (msg.Jc, msg.Je))
        self._row(
            p.latency_controller, "scalar", times, msg.latency_ms, self._live_plots(msg.robot)
        )

    def _link(self, msg: m.LinkStats) -> None:
        p = self._style(msg.robot)
        times = {TIMELINE_STAMP: msg.stamp}
        rtt = (msg.rtt_ms_last, msg.rtt_ms_p50, msg.rtt_ms_p99)
        self._group(msg.robot, "link/rtt_ms", times, rtt)
        self._row(p.loss, "scalar", times, msg.loss, self._live_plots(msg.robot))

    def _event(self, msg: m.Event) -> None:
        text = f"{msg.robot}: [{msg.kind}] {msg.text}"
        self._row(
            log_path(msg.node), "text", {TIMELINE_STAMP: msg.stamp}, (text, _LEVELS[msg.level])
        )


# --- the mirror -------------------------------------------------------------------------------


class _Mirror:
    """Zenoh callbacks, the bounded queue, the worker thread and the counters."""

    def __init__(
        self, cfg: Config, rec, events: EventLog, counters: Counters | None = None, live=None
    ):
        self.keys = Keys(cfg.prefix)
        # The controller's window looks back max_pose_age; a recorder must not drop real messages
        # that its own callback queue delivers late under load (seen: 2.4 s behind while the host
        # ran a test suite), so it looks back at least MAX_LAG.
        self.max_age = max(cfg.controller.max_pose_age, MAX_LAG)
        self.rec = rec
        self.live = live
        self.events = events
        self.counters = counters if counters is not None else Counters(max_keys=MAX_KEYS)
        k = self.keys
        leaves = (k.pose, k.cmd, k.reference, k.state, k.link)
        self.counters.reserve(
            [
                *(f(r.id) for r in cfg.robots for f in leaves),
                *(k.event(n) for n in NODES),
                k.pose_frame,
                _TEXT_KEY,
            ]
        )
        self._robots = {r.id for r in cfg.robots}  # recorded, with up to MAX_EXTRA others
        self._nodes = set(NODES)
        self._robot_cap = len(self._robots) + MAX_EXTRA
        self._node_cap = len(self._nodes) + MAX_EXTRA
        self._warnings = 0
        self.logger = _Logger(
            rec, [r.id for r in cfg.robots], live, cfg.mirror.live_rate_hz, cfg.mirror.panels
        )
        self.live_flush_interval = cfg.mirror.live_flush_interval
        self.queue: queue.Queue = queue.Queue(maxsize=QUEUE_SIZE)
        self._in_bytes = 0  # payload bytes queued by on_sample, and taken by the worker
        self._out_bytes = 0
        self.queue_peak = (0, 0)  # the most payload bytes and samples ever waiting
        self._trim = _heap_trimmer()
        self.trim_s = 0.0  # time spent giving freed heap back (s)
        self.footer_s: float | None = None  # time the file's footer took at the end (s)
        self.presence: dict[str, str] = {}
        self.worker_errors = 0
        self.sync_timeouts = 0
        self._reject_warnings: dict[str, int] = defaultdict(int)
        self._drop_warned = False
        self._closing = threading.Event()
        self._drain_until = math.inf
        self._worker = threading.Thread(target=self._run_worker, name="rerun-mirror", daemon=True)

    # Zenoh side: fast, never blocks

    def on_sample(self, sample) -> None:
        """Enqueue one sample's key, payload and arrival time (Zenoh callback).

        Nothing else happens here: Zenoh hands samples to this callback through an unbounded
        queue of its own, so a callback that decoded on a host short of CPU (the mirror runs
        at nice 10 beside a real-time control path) let that queue grow without bound.  The
        worker decodes and checks; the arrival time it judges staleness by is taken here.
        """
        import zenoh

        if sample.kind == zenoh.SampleKind.DELETE:
            return
        payload = sample.payload.to_bytes()
        key = str(sample.key_expr)
        if self._in_bytes - self._out_bytes + len(payload) > QUEUE_BYTES:
            self.counters.ok(key)  # received (as every sample is), and dropped
            self._dropped(key)
            return
        self._in_bytes += len(payload)  # written by this callback's thread only
        waiting = self._in_bytes - self._out_bytes
        if waiting > self.queue_peak[0]:
            self.queue_peak = (waiting, self.queue.qsize() + 1)
        self._put(("raw", key, payload, time.time()), key)

    def _intake(self, key: str, payload: bytes, now: float) -> None:
        """Decode and check one sample against its key (worker side); queue it for logging."""
        self._out_bytes += len(payload)  # written by the worker only
        try:
            msg = m.decode(payload)
            check_key(self.keys, key, msg)
            m.check_times(msg, now, self.max_age)
            self._check_owner(msg)
        except m.MessageRejected as e:
            self.counters.reject(key, e.reason)
            self._warn_reject(key, e, now)
            return
        self.counters.ok(key)
        self._add(("msg", self.counters.fold(key), msg, now))

    def _check_owner(self, msg) -> None:
        """Refuse a message of one robot (an event: one node) too many: entities stay bounded.

        A frame's source (the mocap, the bridge) counts as a node, and its bodies as robots: a
        frame that would bring in more robots than the cap leaves is refused whole."""
        if isinstance(msg, _FRAMES):
            self._check_name(self._nodes, msg.robot, "node", self._node_cap)
            new = {r for r in msg.ids if r not in self._robots}
            if new and len(self._robots) + len(new) > self._robot_cap:
                raise m.MessageRejected(
                    "too_many",
                    f"{len(new)} new robots in a frame: already {len(self._robots)} recorded",
                )
            self._robots.update(new)
            return
        if isinstance(msg, m.Event):
            known, name, what, cap = self._nodes, msg.node, "node", self._node_cap
        else:
            known, name, what, cap = self._robots, msg.robot, "robot", self._robot_cap
        self._check_name(known, name, what, cap)

    @staticmethod
    def _check_name(known: set, name: str, what: str, cap: int) -> None:
        if name in known:
            return
        if len(known) >= cap:
            raise m.MessageRejected(
                "too_many", f"{what} {name!r}: already {len(known)} {what}s recorded"
            )
        known.add(name)

    def on_liveliness(self, sample) -> None:
        """A token appeared or vanished: a text-log line (Zenoh callback)."""
        import zenoh

        key, head = str(sample.key_expr), self.keys.alive("")
        node = key[len(head) :] if key.startswith(head) else key
        if node == NODE or (node not in self.presence and len(self.presence) >= MAX_KEYS):
            return  # presence of at most MAX_KEYS names is kept
        joined = sample.kind == zenoh.SampleKind.PUT
        self.presence[node] = "alive" if joined else "gone"
        text = f"{node} {'joined' if joined else 'left'}"
        self._put(
            ("text", log_path("presence"), (text, "INFO" if joined else "WARN"), time.time()),
            _TEXT_KEY,
        )

    def _put(self, item: tuple, key: str) -> None:
        try:
            self.queue.put_nowait(item)
        except queue.Full:
            if item[0] == "raw":
                self.counters.ok(key)
            self._dropped(key)

    def _dropped(self, key: str) -> None:
        self.counters.drop(key)
        if not self._drop_warned:
            self._drop_warned = True
            self.events.log(
                "dropped",
                f"Rerun queue full ({QUEUE_SIZE} samples or {QUEUE_BYTES >> 20} MiB): "
                "dropping samples",
                level="warn",
            )

    def _warn_reject(self, key: str, err: m.MessageRejected, now: float) -> None:
        folded = self.counters.fold(key)
        n = self._reject_warnings[folded] = self._reject_warnings[folded] + 1
        if n > REJECT_WARNINGS_PER_KEY + 1 or self._warnings > REJECT_WARNINGS:
            return
        self._warnings += 1
        if self._warnings > REJECT_WARNINGS:
            text = f"more than {REJECT_WARNINGS} rejects logged: further ones are only counted"
            self.logger_text(text, "WARN", now)
            self.events.log("reject", text, level="warn", key=folded, reason=err.reason)
            return
        if n <= REJECT_WARNINGS_PER_KEY:
            text = f"rejected {err.reason} on {key}: {err.detail}"
        else:
            text = (
                f"more than {REJECT_WARNINGS_PER_KEY} rejects on {folded}: "
                "further ones are only counted"
            )
        self.logger_text(text, "WARN", now)
        self.events.log("reject", text[:512], level="warn", key=folded, reason=err.reason)

    def logger_text(self, text: str, level: str = "INFO", t: float | None = None) -> None:
        """Queue one line of the mirror's own text log (``/log/mirror``), stamped ``t`` (default
        now)."""
        self._put(
            ("text", log_path(NODE), (text, level), time.time() if t is None else t), _TEXT_KEY
        )

    # worker side: the only thread that logs to Rerun while running

    def start(self) -> None:
        self._worker.start()

    def stop(self, timeout: float = DRAIN_BUDGET + 5.0) -> None:
        """Let the worker drain the queue (for at most :data:`DRAIN_BUDGET` s) and wait for it;
        anything still queued then, or enqueued later, counts as dropped."""
        self._drain_until = time.monotonic() + DRAIN_BUDGET
        self._closing.set()
        self._worker.join(timeout)
        self._drop_queued()

    def _drop_queued(self) -> None:
        while True:
            try:
                what, key, payload, _ = self.queue.get_nowait()
            except queue.Empty:
                return
            if what == "raw":
                self._out_bytes += len(payload)
                self.counters.ok(key)
            self.counters.drop(_TEXT_KEY if what == "text" else key)

    def _run_worker(self) -> None:
        # Wake up every DRAIN_INTERVAL and take everything queued, rather than
        # waking on every sample: fewer thread switches on a busy 2-core host.
        next_flush = time.monotonic() + FLUSH_INTERVAL
        next_sync = time.monotonic() + SYNC_INTERVAL
        next_live = time.monotonic() + self.live_flush_interval
        next_slow = time.monotonic() + LIVE_SLOW_FACTOR * self.live_flush_interval
        while True:
            closing = self._closing.wait(DRAIN_INTERVAL)
            while True:
                try:
                    item = self.queue.get_nowait()
                except queue.Empty:
                    break
                if item[0] == "raw":
                    self._intake(*item[1:])
                else:
                    self._add(item)
                if self.logger.cols.pending >= FLUSH_ROWS:
                    self._flush()
                if closing and time.monotonic() > self._drain_until:
                    self._drop_queued()  # out of time: close the recording with what it has
                    break
            if time.monotonic() >= next_flush:
                self._flush(due=True)
                self._give_back()
                next_flush = time.monotonic() + FLUSH_INTERVAL
            if time.monotonic() >= next_sync:
                self._sync()
                next_sync = time.monotonic() + SYNC_INTERVAL
            if time.monotonic() >= next_slow:
                self._flush(live=True)
                next_slow = time.monotonic() + LIVE_SLOW_FACTOR * self.live_flush_interval
                next_live = time.monotonic() + self.live_flush_interval
            elif time.monotonic() >= next_live:
                self._flush(live=True, slow=False)
                next_live = time.monotonic() + self.live_flush_interval
            if closing and self.queue.empty():
                self._flush()
                self._flush(live=True)
                return

    def _add(self, item: tuple) -> None:
        try:
            self.logger.add(item)
        except Exception as e:  # a logging bug must not stop the mirror
            self._worker_error(e)

    def _flush(self, live: bool = False, slow: bool = True, due: bool = False) -> None:
        """Send the live stream's rows (``live``; without ``slow`` only those drawn now), the
        file's entities that are due (``due``, :data:`ENTITY_AGE`) or all of the file's."""
        try:
            if live:
                self.logger.flush_live(slow)
            elif due:
                self.logger.flush_due()
            else:
                self.logger.flush()
        except Exception as e:
            self._worker_error(e)

    def _give_back(self) -> None:
        """Return the freed heap to the system (glibc's ``malloc_trim``; elsewhere nothing).

        Payloads, a backlog in the queue (or Zenoh's own, ahead of the callback, on a host
        short of CPU) and the columns of a flush come and go in large blocks; glibc keeps what
        is freed, so the resident memory of a mirror that once fell behind would stay at that
        high-water mark and climb with the next one."""
        if self._trim is not None:
            t = time.perf_counter()
            self._trim(0)
            self.trim_s += time.perf_counter() - t

    def _sync(self) -> None:
        """Wait (at most :data:`SYNC_TIMEOUT` s) until what was sent has reached the file.

        The SDK hands chunks to its file writer through an unbounded queue, which a mirror
        short of CPU could fill faster than the writer empties it.  Waiting here holds the
        backlog to about a second of rows; meanwhile samples wait in the bounded queue, and
        what does not fit is dropped and counted."""
        try:
            self.rec.flush(timeout_sec=SYNC_TIMEOUT)
        except Exception as e:  # a timeout: the writer is slower still; go on, try again later
            self.sync_timeouts += 1
            self._log_first(
                self.sync_timeouts,
                "slow_recording",
                f"the recording's writer did not catch up in {SYNC_TIMEOUT:g} s: {e}",
                "warn",
            )

    def _worker_error(self, e: Exception) -> None:
        self.worker_errors += 1
        self._log_first(
            self.worker_errors, "worker_error", f"Rerun logging failed: {type(e).__name__}: {e}"
        )

    def _log_first(self, count: int, kind: str, text: str, level: str = "error") -> None:
        """An event for the first of a kind of trouble (``count`` 1); the rest are counted."""
        if count == 1:
            self.events.log(kind, text[:512], level=level)

    # summary

    def stats(self, cfg: Config, path: Path, recording_id: str) -> dict:
        """What was received, rejected, dropped and logged, per key and in total."""
        keys = self.counters.snapshot()
        for k, n in self.logger.logged.items():
            keys.setdefault(
                k, {"received": 0, "rejected": 0, "rejected_by_reason": {}, "dropped": 0}
            )["logged"] = n
        for v in keys.values():
            v.setdefault("logged", 0)
        totals = {
            f: sum(v[f] for v in keys.values())
            for f in ("received", "rejected", "dropped", "logged")
        }
        return {
            "mode": cfg.mirror.mode,
            "recording": str(path),
            "recording_id": recording_id,
            "live": self.logger.live_stats(),
            "totals": totals,
            "worker_errors": self.worker_errors,
            "sync_timeouts": self.sync_timeouts,
            "queue_peak": {"bytes": self.queue_peak[0], "samples": self.queue_peak[1]},
            "heap_trim_s": round(self.trim_s, 3),
            "footer_s": self.footer_s,
            "presence": dict(self.presence),
            "keys": keys,
        }


MMAP_THRESHOLD = 256 * 1024
"""Bytes from which glibc gives a block its own mapping (:func:`_fix_mmap_threshold`)."""


def _fix_mmap_threshold() -> bool:
    """Keep glibc's mmap threshold at :data:`MMAP_THRESHOLD` (``mallopt``); False elsewhere.

    glibc raises the threshold to the size of each mapped block freed, up to 32 MiB, so the
    mirror's large column buffers (a fleet entity's 5 s of rows: a few MiB) would come from
    the heap after the first flush, and the heap fragments; blocks with their own mapping go
    back to the system whole when freed.  Called before the mirror starts any thread."""
    import ctypes

    mallopt = _libc("mallopt", [ctypes.c_int, ctypes.c_int])
    return mallopt is not None and mallopt(-3, MMAP_THRESHOLD) == 1  # M_MMAP_THRESHOLD


def _heap_trimmer():
    """glibc's ``malloc_trim`` (ctypes), or None on another C library."""
    import ctypes

    return _libc("malloc_trim", [ctypes.c_size_t])


def _libc(name: str, argtypes: list):
    """The C library's function ``name`` (ctypes, returning an int), or None without it."""
    import ctypes
    import ctypes.util

    try:
        fn = getattr(ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6"), name)
    except (OSError, AttributeError):
        return None
    fn.argtypes, fn.restype = argtypes, ctypes.c_int
    return fn


# --- recording sinks --------------------------------------------------------------------------


def _check_port_free(host: str, port: int, what: str) -> None:
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as e:
            raise MirrorError(f"cannot serve the {what} on {host}:{port}: {e.strerror}") from None


def _public_host(bind: str) -> str:
    """The host to put in URLs: the bind address, or this machine's name when bound to all."""
    return socket.gethostname() if bind in ("0.0.0.0", "::", "") else bind


def _open_recording(cfg: Config, run_dir: Path, path: Path):
    """The file's RecordingStream and, in live mode, the viewer's, with their sinks and
    blueprint; returns (rec, live or None, lines to print).

    Both streams carry the same recording id: the file gets every message, the viewer's
    stream rows decimated per entity to ``live_rate_hz`` and sent every ``live_flush_interval``.
    """
    rr = _import_rerun()
    rid = run_dir.resolve().name
    rec = rr.RecordingStream(APP_ID, recording_id=rid)
    live = rr.RecordingStream(APP_ID, recording_id=rid) if cfg.mirror.mode == "live" else None
    lines = [f"mirror: recording {path}"]
    try:
        rec.save(path, write_footer=False)  # the footer is written at the end: _write_footer
        if live is not None:
            lines += _live_sinks(live, cfg.mirror)
        ids = [r.id for r in cfg.robots]
        rec.send_blueprint(lab_blueprint(ids, cfg.mirror.panels))
        if live is not None:  # the viewer draws a bounded history; the file keeps the whole run
            live.send_blueprint(lab_blueprint(ids, cfg.mirror.panels, LIVE_WINDOW_S))
        for stream in (rec, live) if live is not None else (rec,):
            stream.flush(timeout_sec=10.0)  # surfaces a gRPC server that failed to listen
    except MirrorError:
        _disconnect(rec, live)
        raise
    except RuntimeError as e:  # rerun raises RuntimeError for files, ports and servers alike
        _disconnect(rec, live)
        raise MirrorError(f"cannot start the recording: {e}") from None
    return rec, live, lines


def _import_rerun():
    """``rerun``, imported (if this process has not yet) with its file sink's warning about a
    file opened without its footer turned off: the mirror writes it at the end
    (:func:`_write_footer`).  ``RUST_LOG`` is read once, at the import, and put back after."""
    if "rerun" not in sys.modules:
        old = os.environ.get("RUST_LOG")
        os.environ["RUST_LOG"] = f"{old or 'warn'},re_log_encoding::rrd::file_sink=error"
        try:
            import rerun  # noqa: F401
        finally:
            if old is None:
                del os.environ["RUST_LOG"]
            else:
                os.environ["RUST_LOG"] = old
    import rerun as rr

    return rr


def _disconnect(*streams) -> None:
    for s in streams:
        if s is not None:
            s.disconnect()


def _live_sinks(rec, mc) -> list[str]:
    """Serve the viewer's stream over gRPC and the web viewer; the URL lines."""
    import rerun as rr

    _check_port_free(mc.bind, mc.grpc_port, "gRPC stream")
    _check_port_free(
        "0.0.0.0", mc.web_port, "web viewer"
    )  # rerun 0.41 binds the viewer to all interfaces
    # the server replays its backlog to a viewer that connects: bounded (an hour's backlog is
    # never caught up with by a viewer taking in one chunk a frame)
    limit = f"{mc.live_backlog_kib}KiB"
    rec.set_sinks(rr.GrpcServerSink(mc.bind, mc.grpc_port, server_memory_limit=limit))
    host = _public_host(mc.bind)
    uri = f"rerun+http://{host}:{mc.grpc_port}/proxy"
    rr.serve_web_viewer(web_port=mc.web_port, open_browser=False, connect_to=uri)
    return [
        f"mirror: grpc {uri} (native viewer: rerun --connect {uri})",
        f"mirror: web viewer http://{host}:{mc.web_port}/?url={quote(uri, safe='')}",
    ]


def _close_recording(rec, mirror: _Mirror, path: Path | None = None) -> None:
    """Drain the worker, flush and close the sinks, then give the file at ``path`` its footer
    (:func:`_write_footer`)."""
    mirror.stop()
    for stream in (rec, mirror.live) if mirror.live is not None else (rec,):
        try:
            stream.flush(timeout_sec=CLOSE_FLUSH)
        except RuntimeError:  # a gRPC viewer gone mid-flush must not cost the file
            pass
        stream.disconnect()
    if path is not None:
        t = time.monotonic()
        why = _write_footer(path)
        took = time.monotonic() - t
        if why is None:
            mirror.footer_s = round(took, 3)
        else:
            mirror.events.log(
                "no_footer",
                f"{path} is complete but has no footer ({why}): `rerun rrd optimize {path.name} "
                f"-o out.rrd` writes one",
                level="warn",
            )


FOOTER_TIMEOUT = 15.0
"""Seconds the footer may take at the end (some 2 s for a 100-robot lab's 10 minutes, 330 MB):
with :data:`DRAIN_BUDGET` and :data:`CLOSE_FLUSH`, within the launcher's stop timeout."""


def _write_footer(path: Path) -> str | None:
    """Rewrite the closed recording at ``path`` with its footer; None, or why not (the file is
    then left as it was: whole, without a footer).

    The file sink is opened without its footer because Rerun keeps the footer's index, an
    entry of 1.4 to 3 KB per chunk, in memory until the end: at 100 robots that grew the mirror
    by 1 to 2 MiB a minute for as long as it ran.  ``rerun rrd optimize`` (Rerun's own CLI,
    beside this Python) reads the file back, compacts its chunks and writes it with the footer
    that ``rerun rrd verify`` and random access want, into ``{path}.part``, which then replaces
    the file: a mirror killed meanwhile leaves the recording as it was.  It runs in a process
    of its own, after the mirror's work is done (some 550 MB for a 330 MB file)."""
    import shutil
    import subprocess

    cli = Path(sys.executable).with_name("rerun")
    exe = str(cli) if cli.exists() else shutil.which("rerun")
    if exe is None:
        return "no rerun command found"
    part = path.with_name(path.name + ".part")
    env = {**os.environ, "CI": os.environ.get("CI", "1")}  # Rerun sends no analytics under CI
    try:
        r = subprocess.run(
            [exe, "rrd", "optimize", str(path), "-o", str(part)],
            capture_output=True,
            text=True,
            timeout=FOOTER_TIMEOUT,
            env=env,
        )
    except subprocess.TimeoutExpired:
        part.unlink(missing_ok=True)
        return f"rerun rrd optimize took more than {FOOTER_TIMEOUT:g} s"
    except OSError as e:
        return f"cannot run rerun rrd optimize: {e.strerror}"
    if r.returncode != 0 or not part.exists():
        part.unlink(missing_ok=True)
        tail = (r.stderr or r.stdout).strip().splitlines()[-1:] or [f"exit {r.returncode}"]
        return f"rerun rrd optimize failed: {tail[0][:300]}"
    os.replace(part, path)
    return None


# --- the node ---------------------------------------------------------------------------------


def run_mirror(cfg: Config, run_dir: Path, stop: threading.Event) -> int:
    """Mirror the lab's messages to Rerun until ``stop`` is set.

    Parameters
    ----------
    cfg : Config
        The lab config; ``cfg.mirror`` picks the mode, file and ports.
    run_dir : Path
        The run's folder: the recording (id = the folder's name), the event
        log and ``mirror-stats.json`` go here.
    stop : threading.Event
        Set it (SIGINT, SIGTERM, SIGHUP) to drain, close the recording and return.

    Returns
    -------
    int
        0 once the recording is complete and the stats written.

    Raises
    ------
    TransportError
        The Zenoh session cannot be opened.
    MirrorError
        The recording's file, gRPC port or web port cannot be used.
    """
    run_dir = Path(run_dir)
    if cfg.mirror.mode == "off":
        print("mirror: mode off, nothing to record", flush=True)
        return 0
    path = run_dir / cfg.mirror.path
    _fix_mmap_threshold()
    for folder in (run_dir, path.parent):
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise MirrorError(f"cannot create {folder}: {e.strerror}") from None
    with Node(NODE, cfg, run_dir, stop) as node:
        node.open_session(token=False)  # the token follows the subscribers (_serve)
        rec, live, lines = _open_recording(cfg, run_dir, path)
        mirror = _Mirror(cfg, rec, node.log, node.counters, live)
        try:
            _serve(node, mirror, lines)
        finally:
            _close_recording(rec, mirror, path)
            _finish(node, path, mirror)
    return 0


def _finish(node: Node, path: Path, mirror: _Mirror) -> None:
    """Write ``mirror-stats.json`` and say what was recorded."""
    stats = node.write_stats(**mirror.stats(node.cfg, path, node.run_dir.resolve().name))
    t = stats["totals"]
    node.log.log(
        "stopped",
        f"recorded {path}: logged {t['logged']}, rejected {t['rejected']}, dropped {t['dropped']}",
    )


def _serve(node: Node, mirror: _Mirror, lines: list[str]) -> None:
    """Declare the subscribers and the mirror's token, announce, and wait for ``node.stop``."""
    import zenoh

    session, keys = node.session, node.keys

    mirror.start()
    # on_sample runs on Zenoh's default (indirect) callback thread, not its network thread, so a
    # slow mirror never pushes back on the controller's publishers (a direct callback, tried, halved
    # the intake and stalled a BLOCK publisher).  ``drop`` is called once that thread is done.
    undeclared = threading.Event()
    handler = zenoh.handlers.Callback(mirror.on_sample, undeclared.set)
    sub = session.declare_subscriber(keys.all, handler, allowed_origin=zenoh.Locality.REMOTE)
    alive = session.liveliness().declare_subscriber(
        keys.all_alive, mirror.on_liveliness, history=True
    )
    token = session.liveliness().declare_token(keys.alive(NODE))
    try:
        mirror.events.log("started", "; ".join(lines))
        mirror.logger_text(
            f"mirror started: {'; '.join(line.removeprefix('mirror: ') for line in lines)}"
        )
        for line in lines:
            print(line, flush=True)
        node.wait()
    finally:
        alive.undeclare()
        sub.undeclare()
        undeclared.wait(
            5.0
        )  # Zenoh calls drop once its callback thread is done: nothing enqueues after
        token.undeclare()


def main(argv: list[str] | None = None) -> int:
    """``python -m adp_service.mirror --config FILE --run-dir DIR``; exit 0, or 2 on a setup
    error."""
    try:
        # Off the control path in CPU too: on a busy host the controller, bridge
        # and sim robot win the cores and the mirror's queue absorbs the delay.
        os.nice(10)
    except OSError:
        pass
    return run_cli(
        "adp-service mirror",
        NODE,
        "Mirror the lab's messages to Rerun.",
        run_mirror,
        argv,
        errors=(MirrorError,),
        run_dir_required=True,
    )


if __name__ == "__main__":
    sys.exit(main())
