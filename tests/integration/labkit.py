"""Helpers for end-to-end tests: a config on free loopback ports, the launcher as a real process,
and a Zenoh peer in the test that watches poses and injects messages."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

NODES = ("controller", "bridge", "sim", "mirror")


def free_ports(n: int, kind: int = socket.SOCK_STREAM) -> list[int]:
    """``n`` distinct free ports on 127.0.0.1 (bound to port 0 together, then released)."""
    socks = [socket.socket(socket.AF_INET, kind) for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def end(p: subprocess.Popen, timeout: float = 10.0) -> int:
    """SIGTERM ``p`` and wait; SIGKILL its process group after ``timeout`` s.  Its exit code."""
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            return p.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            return p.wait(5)
    return p.returncode


def wait_for(pred, timeout: float, what: str, step: float = 0.05):
    """Poll ``pred`` every ``step`` s until it returns something true (returned); fail the test after ``timeout``."""
    import pytest

    end_t = time.time() + timeout
    while time.time() < end_t:
        v = pred()
        if v:
            return v
        time.sleep(step)
    pytest.fail(f"{what} not within {timeout} s")


def write_config(tmp: Path, extra: str = "", law: str = "adp_fxt", robots=("qbot1",), mirror: str = "record",
                 controller: str = "") -> Path:
    """A lab config on fresh loopback ports under ``tmp``; ``extra`` is appended verbatim, ``controller``
    (lines of ``key = value``) goes into the ``[controller]`` table."""
    tcp = free_ports(4, socket.SOCK_STREAM)
    udp = free_ports(len(robots), socket.SOCK_DGRAM)
    eps = ", ".join(f'{n} = "tcp/127.0.0.1:{p}"' for n, p in zip(NODES, tcp))
    robot_tables = "".join(
        f'\n[[robots]]\nid = "{r}"\nlink = {{ kind = "udp", host = "127.0.0.1", port = {p} }}\n' for r, p in zip(robots, udp)
    )
    path = tmp / "lab.toml"
    path.write_text(
        f'prefix = "e2e"\nrun_dir = "{tmp / "runs"}"\n'
        f'[zenoh]\nmode = "peer"\nendpoints = {{ {eps} }}\n'
        f'[controller]\nlaw = "{law}"\n{controller}\n'
        f'[mirror]\nmode = "{mirror}"\n'
        f"{extra}\n{robot_tables}"
    )
    return path


def endpoints(config: Path) -> list[str]:
    from adp_service.config import load_config

    return list(load_config(config).zenoh.endpoints.values())


class Lab:
    """``adp-service --config ...`` as a real process; stopped (SIGTERM, then SIGKILL) on close."""

    def __init__(self, config: Path, run_dir: Path, duration: float, summary: Path | None = None):
        self.run_dir = run_dir
        self.summary_path = summary or run_dir.parent / "summary.json"
        self.log = open(run_dir.parent / "launcher.out", "wb")
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "CI": os.environ.get("CI", "1")}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "adp_service.cli", "--config", str(config), "--duration", str(duration),
             "--run-dir", str(run_dir), "--summary-json", str(self.summary_path)],
            stdout=self.log, stderr=subprocess.STDOUT, env=env, start_new_session=True,
        )

    def wait(self, timeout: float) -> int:
        return self.proc.wait(timeout)

    def output(self) -> str:
        if not self.log.closed:
            self.log.flush()
        return (self.run_dir.parent / "launcher.out").read_text(errors="replace")

    def summary(self) -> dict:
        return json.loads(self.summary_path.read_text())

    def events(self) -> list[dict]:
        p = self.run_dir / "events.jsonl"
        return [json.loads(ln) for ln in p.read_text().splitlines()] if p.exists() else []

    def pid_of(self, node: str, timeout: float = 10.0) -> int:
        """The pid of the newest ``node`` process the launcher started (from its event log)."""
        end = time.time() + timeout
        while time.time() < end:
            pids = [e["text"] for e in self.events() if e["node"] == "launcher" and e["kind"] == "start"
                    and e.get("node_name") == node]
            if pids:
                return int(pids[-1].split("pid ")[1].rstrip(")"))
            time.sleep(0.1)
        raise TimeoutError(f"no {node} started")

    def close(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        else:
            try:  # children of a launcher that died must not outlive the test
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self.log.close()


class Watcher:
    """A Zenoh peer in the test process: records poses and states, and can publish anything."""

    def __init__(self, config: Path, prefix: str = "e2e", retry_ms: int | None = None):
        import zenoh

        self.zenoh = zenoh
        connect = {"endpoints": endpoints(config)}
        if retry_ms is not None:  # retry a node that is not up yet (or restarted) this often, not Zenoh's 1-4 s
            connect["retry"] = {"period_init_ms": retry_ms, "period_max_ms": 2 * retry_ms, "period_increase_factor": 1.5}
        conf = zenoh.Config.from_json5(json.dumps({
            "mode": "peer", "scouting": {"multicast": {"enabled": False}},
            "listen": {"endpoints": []}, "connect": connect,
        }))
        self.session = zenoh.open(conf)
        self.prefix = prefix
        self.poses: list[tuple[float, float, float, float]] = []  # (capture wall time, x, y, theta)
        self.lock = threading.Lock()
        self.session.declare_subscriber(f"{prefix}/robots/*/pose", self._on_pose)

    def _on_pose(self, sample):
        from adp_service.messages import MessageRejected, Pose, decode_as

        try:
            p = decode_as(Pose, sample.payload.to_bytes())
        except MessageRejected:
            return
        with self.lock:
            self.poses.append((p.capture_time, p.x, p.y, p.theta))

    def wait_for_node(self, node: str, timeout: float = 20.0) -> None:
        """Until this peer is connected to ``node`` (its liveliness token is visible here)."""
        end = time.time() + timeout
        while time.time() < end:
            replies = list(self.session.liveliness().get(f"{self.prefix}/alive/{node}", timeout=1.0))
            if any(r.ok is not None for r in replies):
                return
            time.sleep(0.2)
        raise TimeoutError(f"{node} not reachable in {timeout} s")

    def put(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload)

    def wait_for_poses(self, n: int, timeout: float) -> None:
        end = time.time() + timeout
        while time.time() < end:
            with self.lock:
                if len(self.poses) >= n:
                    return
            time.sleep(0.05)
        raise TimeoutError(f"fewer than {n} poses in {timeout} s")

    def speed_after(self, t0: float) -> list[tuple[float, float]]:
        """(time, speed m/s) from the pose stream after wall time ``t0``, differentiated over 50 ms."""
        with self.lock:
            ps = [p for p in self.poses if p[0] >= t0 - 0.1]
        out = []
        j = 0
        for i, p in enumerate(ps):
            while j < i and p[0] - ps[j][0] > 0.05:
                j += 1
            if j < i and p[0] - ps[j][0] > 0.02:
                q = ps[j]
                out.append((p[0], ((p[1] - q[1]) ** 2 + (p[2] - q[2]) ** 2) ** 0.5 / (p[0] - q[0])))
        return out

    def close(self) -> None:
        self.session.close()


# --- additions for the fault-injection and fuzz suites (test_faults.py, test_fuzz.py) ---------------


def report(name: str, **figures) -> dict:
    """Print one measured figure set as ``RELIABILITY {json}`` (see it with ``pytest -s``) and, when the
    environment names a file in ``ADP_RELIABILITY_JSON``, append it there as one JSON line."""
    rec = {"test": name, **figures}
    line = json.dumps(rec, default=str, sort_keys=True)
    print(f"RELIABILITY {line}", flush=True)
    out = os.environ.get("ADP_RELIABILITY_JSON")
    if out:
        with open(out, "a") as f:
            f.write(line + "\n")
    return rec


def write_key(run_dir: Path, robot: str = "qbot1") -> bytes:
    """A fresh HMAC link key in ``{run_dir}/keys/{robot}.key``, as the launcher writes it; returns the key."""
    import secrets

    (run_dir / "keys").mkdir(parents=True, exist_ok=True)
    key = secrets.token_hex(32)
    path = run_dir / "keys" / f"{robot}.key"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key + "\n")
    return bytes.fromhex(key)


def read_key(run_dir: Path, robot: str = "qbot1") -> bytes:
    """The link key the launcher wrote for ``robot`` in this run."""
    return bytes.fromhex((run_dir / "keys" / f"{robot}.key").read_text().strip())


def read_json(path: Path, timeout: float = 0.0) -> dict:
    """A JSON file, waiting up to ``timeout`` s for it to appear."""
    end = time.time() + timeout
    while True:
        try:
            return json.loads(Path(path).read_text())
        except (OSError, ValueError):
            if time.time() >= end:
                raise
            time.sleep(0.1)


def events_of(run_dir: Path) -> list[dict]:
    """Every line of ``{run_dir}/events.jsonl``, parsed (a bad line raises)."""
    p = Path(run_dir) / "events.jsonl"
    return [json.loads(ln) for ln in p.read_text().splitlines()] if p.exists() else []


def first_still(speeds: list[tuple[float, float]], below: float = 0.01, hold: int = 12) -> float | None:
    """The first time from which the speed (``Watcher.speed_after``) stays below ``below`` m/s for ``hold`` samples."""
    for i, (t, _) in enumerate(speeds):
        window = speeds[i:i + hold]
        if len(window) == hold and all(v < below for _, v in window):
            return t
    return None


def speeds(track: list[tuple[float, float, float]], t0: float = 0.0, span: float = 0.05) -> list[tuple[float, float]]:
    """(time, speed m/s) from (capture time, x, y) samples after ``t0``, differentiated over ``span`` s
    (the method of :meth:`Watcher.speed_after`, for one robot's track)."""
    ps = [p for p in track if p[0] >= t0 - 2 * span]
    out, j = [], 0
    for i, p in enumerate(ps):
        while j < i and p[0] - ps[j][0] > span:
            j += 1
        if j < i and p[0] - ps[j][0] > 0.4 * span:
            q = ps[j]
            if p[0] >= t0:
                out.append((p[0], ((p[1] - q[1]) ** 2 + (p[2] - q[2]) ** 2) ** 0.5 / (p[0] - q[0])))
    return out


def stopped_at(track: list[tuple[float, float, float]], t0: float, tol: float = 0.001, hold: float = 0.2) -> float | None:
    """When the robot came to rest after ``t0``: the capture time of the first pose (after ``t0``) from which every
    pose of the next ``hold`` s stays within ``tol`` m of it; None if it never rests.

    The sim robot stops dead (no deceleration), so this is the stop to within one mocap period."""
    ps = [p for p in track if p[0] >= t0]
    for i, p in enumerate(ps):
        window = [q for q in ps[i:] if q[0] <= p[0] + hold]
        if window[-1][0] - p[0] >= 0.9 * hold and all(math.hypot(q[1] - p[1], q[2] - p[2]) < tol for q in window):
            return p[0]
    return None


def text_rows(rrd: Path, entity: str) -> list[str]:
    """The text of every TextLog row logged to ``entity`` in a recording."""
    from rerun.chunk import RrdReader

    out = []
    for ch in RrdReader(rrd).stream():
        if ch.entity_path != entity or ch.is_static:
            continue
        rb = ch.to_record_batch()
        col = next(c for c in rb.schema.names if c.endswith(":text"))
        out += [v[0] if isinstance(v, list) else v for v in rb.column(col).to_pylist()]
    return out


class Recorder:
    """Messages of one type on one key expression, recorded by a Zenoh callback as (receive wall time, message)."""

    def __init__(self, session, key: str, cls):
        from adp_service.messages import decode_as

        self.items: list = []
        self.lock = threading.Lock()
        self._decode = lambda b: decode_as(cls, b)
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample):
        from adp_service.messages import MessageRejected

        rx = time.time()
        try:
            msg = self._decode(sample.payload.to_bytes())
        except MessageRejected:
            return
        with self.lock:
            self.items.append((rx, msg))

    def since(self, t0: float) -> list:
        with self.lock:
            return [(t, m) for t, m in self.items if t >= t0]

    def all(self) -> list:
        with self.lock:
            return list(self.items)

    def track(self, t0: float = 0.0) -> list[tuple[float, float, float]]:
        """For a Pose recorder: (capture time, x, y) of every pose captured after ``t0``."""
        with self.lock:
            return [(m.capture_time, m.x, m.y) for _, m in self.items if m.capture_time >= t0]


def record(watcher: "Watcher", key: str, cls) -> Recorder:
    """Record every ``cls`` message on ``key`` seen by the watcher's session (see :class:`Recorder`)."""
    return Recorder(watcher.session, key, cls)


def query_state(watcher: "Watcher", key: str, timeout: float = 2.0) -> list:
    """``get`` the controller's state queryable; the decoded ControllerState replies (errors skipped)."""
    from adp_service.messages import ControllerState, decode_as

    out = []
    for r in watcher.session.get(key, timeout=timeout):
        if r.ok is not None:
            out.append((str(r.ok.key_expr), decode_as(ControllerState, r.ok.payload.to_bytes())))
    return out


class Nodes:
    """Lab nodes started by the test itself, without the launcher: each node its own process (and
    process group), with its own config if need be, all sharing one run folder.

    ``close()`` stops what is still running (SIGTERM in the launcher's order, then SIGKILL), so a
    fixture's ``finally`` leaves nothing behind.
    """

    MODULES = {"controller": "adp_service.controller", "bridge": "robot_bridge", "sim": "sim_robot",
               "mirror": "adp_service.mirror"}
    ORDER = ("controller", "bridge", "sim", "mirror")

    def __init__(self, run_dir: Path):
        self.run_dir = run_dir
        run_dir.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, node: str, config: Path, *extra: str) -> subprocess.Popen:
        err = open(self.run_dir / f"{node}.stderr.log", "ab")
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "CI": os.environ.get("CI", "1")}
        try:
            p = subprocess.Popen([sys.executable, "-m", self.MODULES[node], "--config", str(config),
                                  "--run-dir", str(self.run_dir), *extra],
                                 stdout=err, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                 start_new_session=True)
        finally:
            err.close()
        self.procs[node] = p
        return p

    def stop(self, node: str, timeout: float = 10.0) -> int:
        """SIGTERM ``node`` and wait; its exit code (after SIGKILL if it would not stop)."""
        return end(self.procs[node], timeout)

    def close(self) -> dict[str, int]:
        codes = {}
        for n in self.ORDER:
            if n in self.procs:
                p = self.procs[n]
                try:
                    os.killpg(p.pid, signal.SIGCONT)  # a node the test froze must be able to exit
                except ProcessLookupError:
                    pass
                codes[n] = self.stop(n)
        return codes
