"""What every node process shares: the node shell, stop signals, the event log, counters.

* :class:`Node` is the shell every node runs in (bridge, sim robot, agent,
  motion capture, mirror, controller): counters, event and reject logs,
  Zenoh session, liveliness token, worker threads, the wait loop, ordered
  shutdown and the stats file.  :func:`run_cli` is the command-line entry
  that starts one: ``--config``/``--run-dir``, the stop signals, the
  launcher watch, one-line errors with exit code 2.
* :func:`stop_on_signals` turns SIGINT, SIGTERM and SIGHUP into a
  :class:`Stop` event so the node's loop can stop the robot and flush
  before it exits 0; :func:`watch_parent` sets it too when the launcher
  that started the node dies, however it died.
* :class:`EventLog` appends one JSON object per line to
  ``{run_dir}/events.jsonl`` (every process of a run appends to the same
  file; each line is written with one ``write`` on an O_APPEND descriptor and
  flushed, so nothing is lost on a signal) and, when given a publisher
  callback, also publishes the event as an :class:`~adp_service.messages.Event`.
* :class:`Counters` counts received, rejected (by reason) and dropped
  messages per key for the summary.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import signal
import sys
import threading
import time
import traceback
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

from .messages import SCHEMA_VERSION, Event, encode

__all__ = [
    "stop_on_signals",
    "EventLog",
    "Counters",
    "OTHER_KEYS",
    "write_json_atomic",
    "NO_ROBOT",
    "event_publisher",
    "RejectLog",
    "spawn",
    "Stop",
    "STOP_SIGNALS",
    "PARENT_FD_ENV",
    "watch_parent",
    "new_run_dir",
    "run_cli",
    "Node",
]

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
"""Signals that stop a node or the launcher cleanly (robots stopped, stats written, exit 0)."""

PARENT_FD_ENV = "ADP_PARENT_FD"
"""Environment variable naming the read end of the launcher's lifeline pipe in a node
(see :func:`watch_parent`)."""


class Stop(threading.Event):
    """A stop request: a ``threading.Event`` that also says why (``why``: ``"SIGTERM"``,
    ``"launcher gone"``...).

    The first reason given wins; ``set()`` without one keeps ``why`` None.
    """

    def __init__(self):
        super().__init__()
        self.why: str | None = None

    def set(self, why: str | None = None) -> None:  # noqa: A003 - threading.Event's name
        if why is not None and self.why is None:
            self.why = why
        super().set()


def stop_on_signals(stop: Stop | None = None) -> Stop:
    """A :class:`Stop` set by SIGINT, SIGTERM or SIGHUP (installed in the main thread).

    A repeated signal sets it again and does nothing else: the node finishes
    its ordered shutdown (a second Ctrl-C does not cut it short).
    """
    ev = stop if stop is not None else Stop()

    def _handler(signum, frame):
        ev.set(signal.Signals(signum).name)

    for s in STOP_SIGNALS:
        signal.signal(s, _handler)
    return ev


def watch_parent(stop: Stop, fd: int | None = None) -> threading.Thread | None:
    """Set ``stop`` (why ``"launcher gone"``) when the launcher that started this process dies.

    The launcher holds the write end of a pipe and gives each node the read
    end (its number in :data:`PARENT_FD_ENV`, or ``fd``).  Nothing is ever
    written: when the launcher exits, by any means including SIGKILL, the
    kernel closes the write end and the read here returns end-of-file.  A
    pipe rather than ``prctl(PR_SET_PDEATHSIG)``: it fires on the death of
    the launcher process, not of the thread that forked; it has no window
    between fork and ``prctl`` in which the death is missed; it is not
    Linux-only; and it cannot fire for a parent that is not the launcher (a
    node started by hand or by a test has no pipe and is not watched).

    The variable is removed from the environment, so that a process the node
    starts does not watch a descriptor it does not have.  Returns the
    watching thread, or None when there is no pipe to watch.
    """
    if fd is None:
        raw = os.environ.pop(PARENT_FD_ENV, None)
        if not raw:
            return None
        try:
            fd = int(raw)
        except ValueError:
            return None

    def run():
        try:
            while os.read(fd, 64):
                pass
        except OSError:
            pass
        stop.set("launcher gone")

    t = threading.Thread(target=run, name="launcher-watch", daemon=True)
    t.start()
    return t


class EventLog:
    """JSON-lines event log of one node; thread-safe.

    ``log(kind, text, level="info", robot="", **fields)`` writes
    ``{"t": unix_s, "node": ..., "level": ..., "kind": ..., "robot": ..., "text": ..., **fields}``.
    ``publish`` (optional) is called with the same arguments to mirror the event on Zenoh.
    Also prints warnings and errors to stderr, one line each.
    """

    def __init__(
        self,
        run_dir: str | Path | None,
        node: str,
        publish: Callable | None = None,
        echo: bool = True,
    ):
        self.node = node
        self.publish = publish
        self.echo = echo
        self._lock = threading.Lock()
        self._fd = None
        if run_dir is not None:
            Path(run_dir).mkdir(parents=True, exist_ok=True)
            self._fd = os.open(
                Path(run_dir) / "events.jsonl", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644
            )

    def log(self, kind: str, text: str, level: str = "info", robot: str = "", **fields) -> None:
        rec = {
            "t": time.time(),
            "node": self.node,
            "level": level,
            "kind": kind,
            "robot": robot,
            "text": text,
        }
        rec.update(fields)
        line = (json.dumps(rec, default=str) + "\n").encode()
        with self._lock:
            if self._fd is not None:
                os.write(self._fd, line)
        if self.echo and level in ("warn", "error"):
            print(
                f"{self.node}: {level}: {robot + ': ' if robot else ''}{text}",
                file=sys.stderr,
                flush=True,
            )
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
        """The key a message on ``key`` is counted and throttled under: itself or OTHER_KEYS."""
        with self._lock:
            return self._fold(key)

    def _fold(self, key: str) -> str:
        if key in self._reserved or key in self._own:
            return key
        if len(self._own) < self.max_keys:
            self._own.add(key)
            return key
        return OTHER_KEYS

    def ok(self, key: str, n: int = 1) -> None:
        """Count ``n`` messages received on ``key`` and accepted."""
        with self._lock:
            self.received[self._fold(key)] += n

    def ok_each(self, counts: dict[str, int]) -> None:
        """:meth:`ok` of ``n`` messages on each ``key`` of ``counts``, in its order, in one hold
        of the lock (a fleet's bridge counts a hundred links' replies at once)."""
        with self._lock:
            received, fold = self.received, self._fold
            for key, n in counts.items():
                received[fold(key)] += n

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
    """An :class:`~adp_service.runtime.EventLog` ``publish`` callback putting Event messages on
    ``key``.

    Kind and text are cut to the message's bounds (32 and 512 characters).
    """
    pub = session.declare_publisher(key)
    seq = itertools.count()

    def publish(kind: str, text: str, level: str, robot: str) -> None:
        ev = Event(
            schema=SCHEMA_VERSION,
            robot=robot or NO_ROBOT,
            seq=next(seq),
            stamp=time.time(),
            node=node,
            level=level,
            kind=kind[:32],
            text=text[:512],
        )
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

    def note(
        self,
        kind: str,
        key: str,
        reason: str,
        detail: str,
        robot: str = "",
        interval: float | None = None,
    ) -> None:
        """Log a ``kind`` event (level ``warn``) about ``key``, throttled per (key, reason); counts
        nothing.

        Keys are throttled as :meth:`Counters.fold` folds them: past its ``max_keys``, all together.

        ``interval`` (s) overrides the log's own for this note.
        """
        now = time.monotonic()
        k = (self.counters.fold(key), reason)  # bounded as the counters are: a flood shares one
        gap = self.interval if interval is None else interval
        with self._lock:
            if now - self._last.get(k, -1e9) < gap:
                self._quiet[k] = self._quiet.get(k, 0) + 1
                return
            self._last[k] = now
            quiet = self._quiet.pop(k, 0)
        more = f" (+{quiet} more not logged)" if quiet else ""
        self.log.log(kind, f"{key}: {detail}{more}", level="warn", robot=robot, reason=reason)


def spawn(
    name: str, target: Callable, log: EventLog, fault: threading.Event, stop: threading.Event, *args
) -> threading.Thread:
    """Start a daemon thread running ``target(*args)``.

    An exception escaping ``target`` is logged as an ``error`` event with its
    traceback, sets ``fault`` and ``stop``: the node then stops the robots
    and exits 1 instead of running on half-dead.
    """

    def run():
        try:
            target(*args)
        except BaseException as e:  # noqa: BLE001 - a worker must never die silently
            log.log(
                "fault",
                f"thread {name} failed: {type(e).__name__}: {e}",
                level="error",
                traceback=traceback.format_exc(),
            )
            fault.set()
            stop.set()

    t = threading.Thread(target=run, name=name, daemon=True)
    t.start()
    return t


def new_run_dir(base: str | Path, node: str) -> Path:
    """Create and return a fresh ``{base}/{YYYYmmdd-HHMMSS}-{node}[-n]`` folder."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for n in itertools.count():
        p = Path(base) / (f"{stamp}-{node}" + (f"-{n}" if n else ""))
        try:
            p.mkdir(parents=True, exist_ok=False)
            return p
        except FileExistsError:
            continue
    raise AssertionError("unreachable")


def run_cli(
    prog: str,
    node: str,
    description: str,
    runner: Callable[..., int],
    argv: list[str] | None,
    *,
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
    errors: tuple[type[BaseException], ...] = (),
    run_dir_required: bool = False,
    named: bool = False,
) -> int:
    """The command-line entry of a node: parse, install the stops, run, map errors to exit 2.

    Parses ``--config`` and ``--run-dir`` (plus what ``add_arguments`` adds),
    installs :func:`stop_on_signals` and :func:`watch_parent`, and calls
    ``runner(cfg, run_dir, stop, **extra)``, where ``extra`` holds the added
    arguments by their ``dest``.  ConfigError, TransportError, OSError and
    ``errors`` become one line on stderr (``{prog}: error: ...``) and exit
    code 2.  Returns the runner's exit code; when the launcher died, exits
    with it at once (``os._exit``) once the runner has returned.

    ``--node NAME`` names the process (the launcher passes it to every node, so that a process
    list says which node is which): a ``named`` node (a controller, one of several) gets it as
    ``runner(..., node=NAME)``; any other must be given its own name (else exit 2).
    """
    from .config import ConfigError, load_config
    from .transport import TransportError

    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument(
        "--config",
        metavar="FILE",
        help="config TOML (default: the embedded simulated-lab config, deploy/sim.toml)",
    )
    if run_dir_required:
        p.add_argument("--run-dir", metavar="DIR", required=True, help="folder of this run")
    else:
        p.add_argument(
            "--run-dir",
            metavar="DIR",
            help="run folder for keys/, events.jsonl and the stats file "
            f"(default: a new {{run_dir}}/<time>-{node} folder, run_dir from the "
            "config; "
            "it holds no keys, so each robot then needs robots.link.key_file)",
        )
    p.add_argument(
        "--robots", type=int, metavar="N", help="overrides fleet.count (the config needs [fleet])"
    )
    p.add_argument(
        "--node",
        metavar="NAME",
        help=f"this node's name (default {node})"
        + ("; one of the config's controllers" if named else ""),
    )
    if add_arguments is not None:
        add_arguments(p)
    args = p.parse_args(argv)
    if not named and args.node not in (None, node):
        print(f"{prog}: error: --node {args.node}: this node is named {node}", file=sys.stderr)
        return 2
    extra = {
        k: v for k, v in vars(args).items() if k not in ("config", "run_dir", "robots", "node")
    }
    if named:
        extra["node"] = args.node
    import zenoh

    zenoh.init_log_from_env_or("error")
    sys.setswitchinterval(5e-4)  # keep the GIL hand-off short: latency of the blocking threads
    stop = stop_on_signals()
    watch_parent(stop)
    try:
        cfg = load_config(args.config, robots=args.robots)
        run_dir = Path(args.run_dir) if args.run_dir else new_run_dir(cfg.run_dir, node)
        from . import realtime

        sched = realtime.start(cfg, node, run_dir)  # before the session: Zenoh's threads inherit it
        try:
            code = runner(cfg, run_dir, stop, **extra)
        finally:
            sched.finish()
    except (ConfigError, TransportError, OSError, *errors) as e:
        print(f"{prog}: error: {e}", file=sys.stderr, flush=True)
        return 2
    finally:
        # Stopped and written: a late signal must not kill the process during Python's teardown
        # (which puts back the default action of every signal with a Python handler, not SIG_IGN).
        for s in STOP_SIGNALS:
            signal.signal(s, signal.SIG_IGN)
    if getattr(stop, "why", None) == "launcher gone":
        # Everything is written (stats, fsynced events, the recording closed) and nobody waits for
        # this process: skip the interpreter's teardown (0.2-0.6 s with rerun and numpy loaded,
        # more on a loaded host), so that no node outlives its launcher by more than a moment.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


class Node:
    """The shell of one node process: what every node repeats, so its body does only its own work.

    Use it as a context manager around the node's body::

        def run_bridge(cfg, run_dir, stop) -> int:
            with Node("bridge", cfg, run_dir, stop) as node:
                links = ...                           # open what can fail first (one line, exit 2)
                node.on_close(link.close)             # undone in reverse order on the way out
                session = node.open_session()         # Zenoh, events mirrored, token alive/bridge
                node.spawn("link-qbot1", channel.service, node.halt)
                node.log.log("start", "bridge up: ...")
                try:
                    node.wait()                       # SIGINT/SIGTERM/SIGHUP, launcher gone, fault
                finally:
                    node.join()                       # halt set, workers joined
                    ...stop the robots...
                node.write_stats(robots=...)          # {run_dir}/bridge-stats.json
            return node.exit_code                     # 0, or 1 after a worker fault

    Attributes
    ----------
    name : str
        The node's name: its liveliness token ``{prefix}/alive/{name}``,
        event key ``{prefix}/events/{name}``, Zenoh credentials and stats file.
    cfg, run_dir, stop
        The config, the run folder (created) and the :class:`Stop` event
        (from :func:`run_cli`, or any ``threading.Event``).
    keys : Keys
        The lab's key names for ``cfg.prefix``.
    counters : Counters
        Received, rejected and dropped messages per key.
    log : EventLog
        ``{run_dir}/events.jsonl``, and ``{prefix}/events/{name}`` once the session is open.
    rejects : RejectLog
        Counts rejects in ``counters`` and logs them throttled.
    fault : threading.Event
        Set when a worker thread failed (:meth:`spawn`); the node then exits 1.
    halt : threading.Event
        Set by :meth:`join` (and on close): worker threads return when they see it.
    session
        The Zenoh session after :meth:`open_session`, else None.
    started : float
        Unix time the node started (s).

    Shutdown order, whatever happens in the body (each step once, in
    reverse order of set-up): the body's ``finally`` (stop the robots),
    then the liveliness token, the event mirror, the Zenoh session, what
    was given to :meth:`on_close` (links, sockets), and last the event log
    (fsynced).  Nothing recorded before is lost on a clean or signalled exit.
    """

    def __init__(self, name: str, cfg, run_dir: str | Path, stop: threading.Event):
        from .keys import Keys

        self.name = name
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.stop = stop
        self.keys = Keys(cfg.prefix)
        self.counters = Counters()
        self.log = EventLog(self.run_dir, name)
        self.rejects = RejectLog(self.log, self.counters)
        self.fault = threading.Event()
        self.halt = threading.Event()
        self.session = None
        self.started = time.time()
        self.threads: list[threading.Thread] = []
        self._stack = contextlib.ExitStack()
        self._stack.callback(self.log.close)

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def on_close(self, fn: Callable, *args) -> None:
        """Call ``fn(*args)`` on the way out, before what was registered earlier."""
        self._stack.callback(fn, *args)

    def enter(self, cm):
        """Enter the context manager ``cm`` now; exit it on the way out (as :meth:`on_close`)."""
        return self._stack.enter_context(cm)

    def open_session(self, token: bool = True):
        """Open the node's Zenoh session, mirror its events on it, and declare its liveliness token.

        Raises TransportError (exit 2 through :func:`run_cli`) when the session cannot be opened.
        """
        from .transport import open_session

        self.session = self.enter(open_session(self.cfg, self.name))
        self.log.publish = event_publisher(self.session, self.keys.event(self.name), self.name)
        self.on_close(self._unpublish)
        if token:
            tok = self.session.liveliness().declare_token(self.keys.alive(self.name))
            self.on_close(_undeclare, tok)
        return self.session

    def _unpublish(self) -> None:
        self.log.publish = None  # the session closes next

    def spawn(self, name: str, target: Callable, *args) -> threading.Thread:
        """Start a worker thread running ``target(*args)``; an exception sets ``fault`` and
        ``stop``."""
        t = spawn(name, target, self.log, self.fault, self.stop, *args)
        self.threads.append(t)
        return t

    def wait(
        self,
        period: float = 0.2,
        until: Callable[[], bool] | None = None,
        every: Callable[[], None] | None = None,
    ) -> str:
        """Block until ``stop`` is set or ``until()`` is true, calling ``every()`` every ``period``.

        Returns why it returned (``stop.why``, ``"stop"`` without one, or ``"until"``) and logs
        a ``stopping`` event naming it.
        """
        from .realtime import settled

        settled()  # set up: what that allocated leaves the collector's reach too
        while not self.stop.wait(period):
            if every is not None:
                every()
            if until is not None and until():
                why = "until"
                break
        else:
            why = getattr(self.stop, "why", None) or ("fault" if self.fault.is_set() else "stop")
        if why != "until":
            self.log.log("stopping", f"{self.name} stopping: {why}", why=why)
        return why

    def join(self, timeout: float = 2.0) -> None:
        """Set ``halt`` and wait up to ``timeout`` s for each worker thread."""
        self.halt.set()
        for t in self.threads:
            t.join(timeout=timeout)

    @property
    def stats_file(self) -> str:
        return f"{self.name}-stats.json"

    def write_stats(self, **fields) -> dict:
        """Write ``{run_dir}/{name}-stats.json`` atomically: node, times, exit, counters,
        ``fields``."""
        stats = {
            "node": self.name,
            "started": self.started,
            "stopped": time.time(),
            "exit": "fault" if self.fault.is_set() else "ok",
            "counters": self.counters.snapshot(),
        }
        stats.update(fields)
        write_json_atomic(self.run_dir / self.stats_file, stats)
        return stats

    @property
    def exit_code(self) -> int:
        """0 after a clean stop, 1 if a worker thread failed."""
        return 1 if self.fault.is_set() else 0

    def close(self) -> None:
        """Undo the set-up in reverse order (token, event mirror, session, on_close calls, log)."""
        self.halt.set()
        self._stack.close()


def _undeclare(handle) -> None:
    try:
        handle.undeclare()
    except Exception:  # a closing session: nothing left to undeclare
        pass
