"""What every node process shares: stop signals, the event log, counters.

* :func:`stop_on_signals` turns SIGINT and SIGTERM into a ``threading.Event``
  so the node's loop can stop the robot and flush before it exits 0.
* :class:`EventLog` appends one JSON object per line to
  ``{run_dir}/events.jsonl`` (every process of a run appends to the same
  file; each line is written with one ``write`` on an O_APPEND descriptor and
  flushed, so nothing is lost on a signal) and, when given a publisher
  callback, also publishes the event as an :class:`~adp_service.messages.Event`.
* :class:`Counters` counts received, rejected (by reason) and dropped
  messages per key for the summary.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import sys
import threading
import time
import traceback
from collections import defaultdict
from pathlib import Path
from typing import Callable

from .messages import SCHEMA_VERSION, Event, encode

__all__ = ["stop_on_signals", "EventLog", "Counters", "OTHER_KEYS", "write_json_atomic", "NO_ROBOT",
           "event_publisher", "RejectLog", "spawn"]


def stop_on_signals() -> threading.Event:
    """An Event set by SIGINT or SIGTERM (installed in the main thread)."""
    ev = threading.Event()

    def _handler(signum, frame):
        ev.set()

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)
    return ev


class EventLog:
    """JSON-lines event log of one node; thread-safe.

    ``log(kind, text, level="info", robot="", **fields)`` writes
    ``{"t": unix_s, "node": ..., "level": ..., "kind": ..., "robot": ..., "text": ..., **fields}``.
    ``publish`` (optional) is called with the same arguments to mirror the event on Zenoh.
    Also prints warnings and errors to stderr, one line each.
    """

    def __init__(self, run_dir: str | Path | None, node: str, publish: Callable | None = None, echo: bool = True):
        self.node = node
        self.publish = publish
        self.echo = echo
        self._lock = threading.Lock()
        self._fd = None
        if run_dir is not None:
            Path(run_dir).mkdir(parents=True, exist_ok=True)
            self._fd = os.open(Path(run_dir) / "events.jsonl", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)

    def log(self, kind: str, text: str, level: str = "info", robot: str = "", **fields) -> None:
        rec = {"t": time.time(), "node": self.node, "level": level, "kind": kind, "robot": robot, "text": text}
        rec.update(fields)
        line = (json.dumps(rec, default=str) + "\n").encode()
        with self._lock:
            if self._fd is not None:
                os.write(self._fd, line)
        if self.echo and level in ("warn", "error"):
            print(f"{self.node}: {level}: {robot + ': ' if robot else ''}{text}", file=sys.stderr, flush=True)
        if self.publish is not None:
            try:
                self.publish(kind=kind, text=text, level=level, robot=robot)
            except Exception:  # a closed session must not stop the node from logging
                pass

    def close(self) -> None:
        with self._lock:
            if self._fd is not None:
                os.fsync(self._fd)
                os.close(self._fd)
                self._fd = None


OTHER_KEYS = "(other keys)"
"""The counter of every key past :attr:`Counters.max_keys`."""


class Counters:
    """Per-key message counters: received, rejected by reason, dropped.

    At most ``max_keys`` keys are counted on their own, besides those passed
    to :meth:`reserve` (the keys a node expects); messages on any further key
    are counted together under :data:`OTHER_KEYS`, so a flood of new keys
    cannot grow a node's memory or its stats file.  Reasons are short
    category names from a fixed set.
    """

    def __init__(self, max_keys: int = 64):
        self._lock = threading.Lock()
        self.max_keys = max_keys
        self._reserved: set[str] = set()
        self._own: set[str] = set()
        self.received: dict[str, int] = defaultdict(int)
        self.rejected: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
        self.dropped: dict[str, int] = defaultdict(int)

    def reserve(self, keys) -> None:
        """Count these keys on their own whatever else arrives."""
        with self._lock:
            self._reserved.update(keys)

    def fold(self, key: str) -> str:
        """The key a message on ``key`` is counted (and throttled) under: itself, or :data:`OTHER_KEYS`."""
        with self._lock:
            return self._fold(key)

    def _fold(self, key: str) -> str:
        if key in self._reserved or key in self._own:
            return key
        if len(self._own) < self.max_keys:
            self._own.add(key)
            return key
        return OTHER_KEYS

    def ok(self, key: str) -> None:
        with self._lock:
            self.received[self._fold(key)] += 1

    def reject(self, key: str, reason: str) -> None:
        with self._lock:
            key = self._fold(key)
            self.received[key] += 1
            self.rejected[key][reason] += 1

    def drop(self, key: str, n: int = 1) -> None:
        with self._lock:
            self.dropped[self._fold(key)] += n

    def snapshot(self) -> dict:
        with self._lock:
            keys = sorted(set(self.received) | set(self.rejected) | set(self.dropped))
            return {
                k: {
                    "received": self.received.get(k, 0),
                    "rejected": sum(self.rejected[k].values()) if k in self.rejected else 0,
                    "rejected_by_reason": dict(self.rejected[k]) if k in self.rejected else {},
                    "dropped": self.dropped.get(k, 0),
                }
                for k in keys
            }


def write_json_atomic(path: str | Path, obj) -> None:
    """Write JSON to ``path`` atomically: temp file, fsync, rename."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2, default=str)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


NO_ROBOT = "-"
"""Robot id put in the header of an event about the node rather than one robot
(the Event header requires a non-empty id)."""


def event_publisher(session, key: str, node: str) -> Callable:
    """An :class:`~adp_service.runtime.EventLog` ``publish`` callback putting Event messages on ``key``.

    Kind and text are cut to the message's bounds (32 and 512 characters).
    """
    pub = session.declare_publisher(key)
    seq = itertools.count()

    def publish(kind: str, text: str, level: str, robot: str) -> None:
        ev = Event(schema=SCHEMA_VERSION, robot=robot or NO_ROBOT, seq=next(seq), stamp=time.time(),
                   node=node, level=level, kind=kind[:32], text=text[:512])
        pub.put(encode(ev))

    return publish


class RejectLog:
    """Count rejects in :class:`~adp_service.runtime.Counters`; log them throttled.

    Parameters
    ----------
    log : EventLog
        Where ``reject`` events go (level ``warn``).
    counters : Counters
        Every reject is counted here under its key and reason.
    interval : float
        At most one event per (key, reason) per ``interval`` seconds; the
        event says how many were not logged since the last one.
    """

    def __init__(self, log: EventLog, counters: Counters, interval: float = 1.0):
        self.log = log
        self.counters = counters
        self.interval = interval
        self._lock = threading.Lock()
        self._last: dict[tuple[str, str], float] = {}
        self._quiet: dict[tuple[str, str], int] = {}

    def reject(self, key: str, reason: str, detail: str, robot: str = "") -> None:
        """Count one reject of a message on ``key`` and maybe log it as a ``reject`` event."""
        self.counters.reject(key, reason)
        self.note("reject", key, reason, detail, robot)

    def note(self, kind: str, key: str, reason: str, detail: str, robot: str = "",
             interval: float | None = None) -> None:
        """Log a ``kind`` event (level ``warn``) about ``key``, throttled per (key, reason); counts nothing.

        Keys are throttled as :meth:`Counters.fold` folds them: past its ``max_keys``, all together.

        ``interval`` (s) overrides the log's own for this note.
        """
        now = time.monotonic()
        k = (self.counters.fold(key), reason)  # bounded as the counters are: a flood of keys shares one
        gap = self.interval if interval is None else interval
        with self._lock:
            if now - self._last.get(k, -1e9) < gap:
                self._quiet[k] = self._quiet.get(k, 0) + 1
                return
            self._last[k] = now
            quiet = self._quiet.pop(k, 0)
        more = f" (+{quiet} more not logged)" if quiet else ""
        self.log.log(kind, f"{key}: {detail}{more}", level="warn", robot=robot, reason=reason)


def spawn(name: str, target: Callable, log: EventLog, fault: threading.Event, stop: threading.Event,
          *args) -> threading.Thread:
    """Start a daemon thread running ``target(*args)``.

    An exception escaping ``target`` is logged as an ``error`` event with its
    traceback, sets ``fault`` and ``stop``: the node then stops the robots
    and exits 1 instead of running on half-dead.
    """

    def run():
        try:
            target(*args)
        except BaseException as e:  # noqa: BLE001 - a worker must never die silently
            log.log("fault", f"thread {name} failed: {type(e).__name__}: {e}", level="error",
                    traceback=traceback.format_exc())
            fault.set()
            stop.set()

    t = threading.Thread(target=run, name=name, daemon=True)
    t.start()
    return t
