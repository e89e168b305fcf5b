"""The integration tests' kit: one process harness (:class:`Nodes`), one config writer
(:func:`write_config`), the test's own Zenoh peers (:class:`Watcher`, :class:`Driver`) and the
helpers around them (free ports, waiting, ending a process).  ``conftest.py`` exposes the harness
as the ``nodes`` fixture; every integration module takes what it needs from here, never from
another test module.
"""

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
ROBOT = "qbot1"
LIMITS = "{ v_max = 0.7, w_max = 3.14159, wheel_max = 20.0 }"  # the base's limits in the link tests
# write_config's options for the link tests (kobuki, ros2, agent, check: the test as controller)
LINK_TESTS = dict(
    prefix="kit",
    bridge="cmd_timeout = 0.5\nstats_rate_hz = 5.0",
    sim="mocap_rate_hz = 120.0\ncmd_timeout = 0.5",
    limits=LIMITS,
)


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


def free_udp_run(n: int, tries: int = 100) -> int:
    """The first of ``n`` consecutive free UDP ports on 127.0.0.1 (a ``[fleet]`` link's
    ``port + i - 1``)."""
    import random

    for _ in range(tries):
        base = random.randrange(20000, 60000 - n)
        socks: list[socket.socket] = []
        try:
            for p in range(base, base + n):
                socks.append(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
                socks[-1].bind(("127.0.0.1", p))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no run of {n} free UDP ports")


def end(
    p: subprocess.Popen, timeout: float = 10.0, group: bool = False, signalled: bool = False
) -> int:
    """SIGTERM ``p`` (its whole process group if ``group``; not again if ``signalled``: a node
    may not survive a second one while it shuts down) and wait; SIGKILL its process group after
    ``timeout`` s.  Its exit code."""
    if p.poll() is None:
        if group and not signalled:
            os.killpg(p.pid, signal.SIGTERM)
        elif not signalled:
            p.send_signal(signal.SIGTERM)
        try:
            return p.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            return p.wait(5)
    return p.returncode


def wait_for(pred, timeout: float, what: str, step: float = 0.05):
    """Poll ``pred`` every ``step`` s until it returns something true (returned); fail the test
    after ``timeout``."""
    import pytest

    end_t = time.time() + timeout
    while time.time() < end_t:
        v = pred()
        if v:
            return v
        time.sleep(step)
    pytest.fail(f"{what} not within {timeout} s")


def _toml(v) -> str:
    """A TOML value: bool, number, string, list or inline table."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml(x)}" for k, x in v.items()) + " }"
    return "[" + ", ".join(_toml(x) for x in v) + "]"


def _table(body) -> str:
    """A table's body: ``key = value`` lines as given, or from a dict."""
    if isinstance(body, dict):
        return "".join(f"{k} = {_toml(v)}\n" for k, v in body.items())
    return f"{body}\n"


def write_config(
    tmp: Path,
    extra: str = "",
    law: str | None = "adp_fxt",
    robots=("qbot1",),
    mirror: str | dict | None = "record",
    controller: str | dict = "",
    *,
    prefix: str = "e2e",
    nodes=NODES,
    endpoints: dict[str, str] | None = None,
    zenoh: dict | None = None,
    bridge: str | dict = "",
    sim: str | dict = "",
    link: str | None = None,
    x0: str = "",
    limits: str = "",
    name: str = "lab.toml",
    frames: str | None = None,
) -> Path:
    """A lab config ``{tmp}/{name}`` on fresh loopback ports; returns its path.

    Zenoh: peers, one TCP endpoint per name in ``nodes`` (or the given ``endpoints``, to share
    another config's mesh); ``zenoh`` adds or overrides keys of that table.  Tables:
    ``[controller]`` (``law``, then ``controller``), ``[bridge]``, ``[sim]``, ``[mirror]``
    (``mirror``: its mode, or the whole table), each body given as ``key = value`` lines or a
    dict, and written only when it has something (``law=None``, ``mirror=None``: none).
    ``extra`` is appended verbatim, before the robots.  One ``[[robots]]`` table per id in
    ``robots``: its ``x0`` and ``limits`` lines if given, and ``link``: the inline table given,
    none if ``""``, or by default a UDP link to 127.0.0.1 on a free port of its own.
    ``frames``: ``fleet.frames``; by default ``"off"`` for several ``robots`` when ``extra`` has no
    ``[fleet]`` table (these tests watch the per-robot keys, which ``"auto"`` turns off for more
    than one robot), else the config's default.
    """
    if endpoints is None:
        tcp = free_ports(len(nodes), socket.SOCK_STREAM)
        endpoints = {n: f"tcp/127.0.0.1:{p}" for n, p in zip(nodes, tcp)}
    udp = free_ports(len(robots), socket.SOCK_DGRAM) if link is None else [None] * len(robots)
    z = {"mode": "peer", "endpoints": endpoints, **(zenoh or {})}
    ctl = (f'law = "{law}"\n' if law is not None else "") + _table(controller).strip("\n")
    if isinstance(mirror, str):
        mirror = {"mode": mirror}
    tables = [
        ("zenoh", z),
        ("controller", ctl),
        ("bridge", bridge),
        ("sim", sim),
        ("mirror", mirror or ""),
    ]
    text = f'prefix = "{prefix}"\nrun_dir = "{tmp / "runs"}"\n'
    for t, body in tables:
        body = _table(body).strip("\n")
        if body:
            text += f"[{t}]\n{body}\n"
    if frames is None and len(robots) > 1 and "[fleet]" not in extra:
        frames = "off"
    text += f"{extra}\n" + (f'[fleet]\nframes = "{frames}"\n' if frames is not None else "")
    for r, port in zip(robots, udp):
        ln = link if port is None else f'{{ kind = "udp", host = "127.0.0.1", port = {port} }}'
        text += (
            f'\n[[robots]]\nid = "{r}"\n'
            + (f"{x0}\n" if x0 else "")
            + (f"link = {ln}\n" if ln else "")
            + (f"limits = {limits}\n" if limits else "")
        )
    path = tmp / name
    path.write_text(text)
    return path


def endpoints(config: Path) -> list[str]:
    from adp_service.config import load_config

    return list(load_config(config).zenoh.endpoints.values())


class Lab:
    """``adp-service --config ...`` as a real process, started by the harness ``nodes`` (its own if
    none is given) under the name ``launcher``; stopped on close with SIGTERM to its process group
    (the launcher and the nodes it started), then SIGKILL."""

    def __init__(
        self,
        config: Path,
        run_dir: Path,
        duration: float,
        summary: Path | None = None,
        nodes: Nodes | None = None,
    ):
        self.run_dir = run_dir
        self.summary_path = summary or run_dir.parent / "summary.json"
        self.nodes = nodes if nodes is not None else Nodes(run_dir, logs=run_dir.parent)
        self._own = nodes is None
        self.proc = self.nodes.spawn(
            "launcher",
            "adp_service.cli",
            "--config",
            str(config),
            "--duration",
            str(duration),
            "--run-dir",
            str(run_dir),
            "--summary-json",
            str(self.summary_path),
            group=True,
            timeout=15.0,
        )

    def wait(self, timeout: float) -> int:
        return self.proc.wait(timeout)

    def output(self) -> str:
        return self.nodes.output("launcher")

    def summary(self) -> dict:
        return json.loads(self.summary_path.read_text())

    def events(self) -> list[dict]:
        p = self.run_dir / "events.jsonl"
        return [json.loads(ln) for ln in p.read_text().splitlines()] if p.exists() else []

    def pid_of(self, node: str, timeout: float = 10.0) -> int:
        """The pid of the newest ``node`` process the launcher started (from its event log)."""
        end = time.time() + timeout
        while time.time() < end:
            pids = [
                e["text"]
                for e in self.events()
                if e["node"] == "launcher" and e["kind"] == "start" and e.get("node_name") == node
            ]
            if pids:
                return int(pids[-1].split("pid ")[1].rstrip(")"))
            time.sleep(0.1)
        raise TimeoutError(f"no {node} started")

    def close(self) -> None:
        if self._own:
            self.nodes.close()
        else:
            self.nodes.stop("launcher")


def open_peer(connect: list[str], retry_ms: int | None = None):
    """A Zenoh peer session of the test's own that listens nowhere and links to ``connect`` only
    (multicast scouting off); with ``retry_ms``, it retries a node that is not up yet (or
    restarted) this often, not Zenoh's 1-4 s."""
    import zenoh

    conn: dict = {"endpoints": list(connect)}
    if retry_ms is not None:
        conn["retry"] = {
            "period_init_ms": retry_ms,
            "period_max_ms": 2 * retry_ms,
            "period_increase_factor": 1.5,
        }
    return zenoh.open(
        zenoh.Config.from_json5(
            json.dumps(
                {
                    "mode": "peer",
                    "scouting": {"multicast": {"enabled": False}},
                    "listen": {"endpoints": []},
                    "connect": conn,
                    # as the lab's nodes have it (adp_service.transport)
                    "transport": {"shared_memory": {"enabled": False}},
                }
            )
        )
    )


class Watcher:
    """A Zenoh peer in the test process: records poses and states, and can publish anything."""

    def __init__(
        self,
        config: Path,
        prefix: str = "e2e",
        retry_ms: int | None = None,
        connect: list[str] | None = None,
        session=None,
    ):
        """``session``: one of the test's own (a client of a secure router) instead of a peer."""
        import zenoh

        self.zenoh = zenoh
        if session is None:
            session = open_peer(endpoints(config) if connect is None else connect, retry_ms)
        self.session = session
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
            replies = list(
                self.session.liveliness().get(f"{self.prefix}/alive/{node}", timeout=1.0)
            )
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
        """(time, speed m/s) from the pose stream after wall time ``t0``, differentiated
        over 50 ms."""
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


# --- additions for the fault-injection and fuzz suites (test_faults.py, test_fuzz.py) -------------


def launch_watched(tmp: Path, duration: float, **config) -> tuple[Path, Lab, Watcher]:
    """The lab launched for ``duration`` s on ``write_config(tmp, **config)`` with run dir
    ``tmp/run``, and a :class:`Watcher` on it retrying every 100 ms: ``(run dir, lab, watcher)``.
    The caller closes both, the watcher first."""
    run = tmp / "run"
    run.mkdir(parents=True)
    cfg = write_config(tmp, **config)
    lab = Lab(cfg, run, duration=duration)
    return run, lab, Watcher(cfg, retry_ms=100)


def report(name: str, **figures) -> dict:
    """Print one measured figure set as ``RELIABILITY {json}`` (see it with ``pytest -s``) and, when
    the environment names a file in ``ADP_RELIABILITY_JSON``, append it there as one JSON line."""
    rec = {"test": name, **figures}
    line = json.dumps(rec, default=str, sort_keys=True)
    print(f"RELIABILITY {line}", flush=True)
    out = os.environ.get("ADP_RELIABILITY_JSON")
    if out:
        with open(out, "a") as f:
            f.write(line + "\n")
    return rec


def write_key(run_dir: Path, robot: str = "qbot1") -> bytes:
    """A fresh HMAC link key in ``{run_dir}/keys/{robot}.key``, as the launcher writes it; returns
    the key."""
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


def first_still(
    speeds: list[tuple[float, float]], below: float = 0.01, hold: int = 12
) -> float | None:
    """The first time from which the speed (``Watcher.speed_after``) stays below ``below`` m/s for
    ``hold`` samples."""
    for i, (t, _) in enumerate(speeds):
        window = speeds[i : i + hold]
        if len(window) == hold and all(v < below for _, v in window):
            return t
    return None


def speeds(
    track: list[tuple[float, float, float]], t0: float = 0.0, span: float = 0.05
) -> list[tuple[float, float]]:
    """(time, speed m/s) from (capture time, x, y) samples after ``t0``, differentiated over
    ``span`` s (the method of :meth:`Watcher.speed_after`, for one robot's track)."""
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


def stopped_at(
    track: list[tuple[float, float, float]], t0: float, tol: float = 0.001, hold: float = 0.2
) -> float | None:
    """When the robot came to rest after ``t0``: the capture time of the first pose (after ``t0``)
    from which every pose of the next ``hold`` s stays within ``tol`` m of it; None if it never
    rests.

    The sim robot stops dead (no deceleration), so this is the stop to within one mocap period."""
    ps = [p for p in track if p[0] >= t0]
    for i, p in enumerate(ps):
        window = [q for q in ps[i:] if q[0] <= p[0] + hold]
        if window[-1][0] - p[0] >= 0.9 * hold and all(
            math.hypot(q[1] - p[1], q[2] - p[2]) < tol for q in window
        ):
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
    """Messages of one type on one key expression, recorded by a Zenoh callback as (receive wall
    time, message)."""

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


def record(watcher: Watcher, key: str, cls) -> Recorder:
    """Record every ``cls`` message on ``key`` seen by the watcher's session (see
    :class:`Recorder`)."""
    return Recorder(watcher.session, key, cls)


def query_state(watcher: Watcher, key: str, timeout: float = 2.0) -> list:
    """``get`` the controller's state queryable; the decoded ControllerState replies (errors
    skipped)."""
    from adp_service.messages import ControllerState, decode_as

    out = []
    for r in watcher.session.get(key, timeout=timeout):
        if r.ok is not None:
            out.append((str(r.ok.key_expr), decode_as(ControllerState, r.ok.payload.to_bytes())))
    return out


def child_env() -> dict:
    """The environment of every process a test starts: unbuffered output, no Rerun analytics
    (``CI``), and no ``RERUN`` switch inherited from the shell."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "CI": os.environ.get("CI", "1")}
    env.pop("RERUN", None)
    return env


def run_module(module: str, *args: str, timeout: float = 30.0, **kw) -> subprocess.CompletedProcess:
    """``python -m module *args`` run to its end (killed after ``timeout`` s), its output as text:
    for a command that exits by itself (an error, a check)."""
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=child_env(),
        **kw,
    )


class Nodes:
    """The one process harness: every process a test starts, each ``python -m ...`` in its own
    process group, its stdout and stderr in ``{logs}/{name}.stderr.log`` (``logs``: the run folder
    unless given); lab nodes by name (:meth:`start`), anything else by module (:meth:`spawn`).

    :meth:`close` (or leaving ``with``, or the ``nodes`` fixture's teardown) ends what is still
    running: SIGCONT first (a node the test froze must be able to exit), then SIGTERM, the lab's
    nodes in the launcher's order and the others newest first, SIGKILL to the process group of any
    that would not stop, and SIGKILL to every process group left behind, so nothing outlives the
    test.
    """

    MODULES = {
        "controller": ("adp_service.controller",),
        "bridge": ("robot_bridge",),
        "sim": ("sim_robot",),
        "mirror": ("adp_service.mirror",),
        "mocap": ("adp_service.mocap",),
        "agent": ("robot_bridge", "agent"),
        "sim_agent": ("sim_robot.agent",),
    }
    ORDER = ("controller", "bridge", "sim", "mirror")

    def __init__(self, run_dir: Path, logs: Path | None = None):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.logs = Path(logs) if logs is not None else self.run_dir
        self.logs.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}
        self._how: dict[str, tuple[bool, float]] = {}  # name -> (SIGTERM the group, timeout s)
        self._all: list[subprocess.Popen] = []  # every process started, restarted ones too

    def __enter__(self) -> Nodes:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def log(self, name: str, stream: str = "stderr") -> Path:
        return self.logs / f"{name}.{stream}.log"

    def spawn(self, name: str, module: str, *args: str, **how) -> subprocess.Popen:
        """``python -m module *args`` as ``name``: see :meth:`popen`."""
        return self.popen(name, [sys.executable, "-m", module, *args], **how)

    def popen(
        self,
        name: str,
        argv: list[str],
        split: bool = False,
        group: bool = False,
        timeout: float = 10.0,
        cwd: Path | None = None,
    ) -> subprocess.Popen:
        """``argv`` as ``name`` (a name started again is the new process).  ``split``: stdout to
        ``{name}.stdout.log``, stderr alone in ``{name}.stderr.log``; ``group``, ``timeout``: how
        :meth:`stop` ends it (SIGTERM to the whole group, SIGKILL after ``timeout`` s)."""
        err = open(self.log(name), "ab")
        out = open(self.log(name, "stdout"), "ab") if split else err
        try:
            p = subprocess.Popen(
                argv,
                stdout=out,
                stderr=err if split else subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=child_env(),
                cwd=cwd,
                start_new_session=True,
            )
        finally:
            err.close()
            out.close()
        self.procs[name] = p
        self._how[name] = (group, timeout)
        self._all.append(p)
        return p

    def start(
        self,
        node: str,
        config: Path,
        *extra: str,
        run_dir: Path | None = None,
        name: str | None = None,
        **how,
    ) -> subprocess.Popen:
        """Lab node ``node`` (a key of :attr:`MODULES`) with ``--config config --run-dir run_dir``
        (the harness's run folder unless given), then ``extra``."""
        module, *sub = self.MODULES[node]
        return self.spawn(
            name or node,
            module,
            *sub,
            "--config",
            str(config),
            "--run-dir",
            str(run_dir or self.run_dir),
            *extra,
            **how,
        )

    def output(self, name: str, stream: str = "stderr") -> str:
        """What ``name`` wrote so far (stdout and stderr, or one of them if started ``split``)."""
        p = self.log(name, stream)
        return p.read_text(errors="replace") if p.exists() else ""

    def wait_output(
        self, name: str, text: str, timeout: float = 15.0, stream: str = "stderr"
    ) -> str:
        """Until ``name`` has written ``text``; fails the test if it exits first or after
        ``timeout`` s.  The output so far."""
        import pytest

        deadline = time.time() + timeout
        while time.time() < deadline:
            out = self.output(name, stream)
            if text in out:
                return out
            p = self.procs[name]
            assert p.poll() is None, f"{name} exited {p.returncode}: {self.output(name)}"
            time.sleep(0.05)
        pytest.fail(f"{name} did not print {text!r} in {timeout} s: {self.output(name)}")

    def stop(self, name: str, timeout: float | None = None, signalled: bool = False) -> int:
        """SIGTERM ``name`` (unless ``signalled`` already) and wait; its exit code (after SIGKILL
        if it would not stop)."""
        group, t = self._how[name]
        return end(
            self.procs[name], t if timeout is None else timeout, group=group, signalled=signalled
        )

    def stop_all(self, names, timeout: float | None = None) -> dict[str, int]:
        """SIGTERM to all of ``names`` at once, then wait for each as :meth:`stop` does; their
        exit codes."""
        for n in names:
            if self.procs[n].poll() is None:
                self.procs[n].send_signal(signal.SIGTERM)
        return {n: self.stop(n, timeout, signalled=True) for n in names}

    def close(self) -> dict[str, int]:
        for p in self._all:
            _killpg(p, signal.SIGCONT)
        lab = [n for n in self.ORDER if n in self.procs]
        codes = {n: self.stop(n) for n in lab + [n for n in reversed(self.procs) if n not in lab]}
        for p in self._all:  # restarted ones, and children of any that died
            if p.poll() is None:
                end(p)
            _killpg(p, signal.SIGKILL)
        return codes


def _killpg(p: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(p.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def run_controller(nodes: Nodes, config: Path, duration: float = 15.0) -> dict:
    """The real controller for ``duration`` s of trajectory; its controller-stats.json."""
    p = nodes.start("controller", config, "--duration", str(duration))
    rc = p.wait(duration + 40)
    assert rc == 0, nodes.output("controller")
    return json.loads((nodes.run_dir / "controller-stats.json").read_text())


def link_config(tmp: Path, link: str, **kw) -> Path:
    """A link test's config: :data:`LINK_TESTS`, the robot starting at the origin, ``link`` (an
    inline table) as its link; ``kw`` as for :func:`write_config`."""
    return write_config(tmp, link=link, x0="x0 = [0.0, 0.0, 0.0]", **LINK_TESTS, **kw)


def start_kobuki_emulator(nodes: Nodes, port: int, *args: str) -> None:
    """The Kobuki emulator as ``emulator``, a serial-over-TCP base on 127.0.0.1:``port`` (``args``:
    its other options); returns once it listens."""
    nodes.spawn("emulator", "sim_robot.kobuki_emulator", "--tcp", f"127.0.0.1:{port}", *args)
    nodes.wait_output("emulator", "listening on tcp")


def start_ros2_peer(nodes: Nodes, config: Path, *args: str) -> str:
    """The ROS 2 stand-in (``sim_robot.ros2_peer``) as ``peer`` on ``config``; returns its output
    once it has printed its start line (its keys)."""
    nodes.spawn("peer", "sim_robot.ros2_peer", "--config", str(config), *args)
    return nodes.wait_output("peer", f"ros2-peer: {ROBOT} on")


def wait_started(run_dir: Path, what: str, timeout: float = 20.0) -> None:
    """Until a node has logged its ``start`` event in ``{run_dir}/events.jsonl``."""
    wait_for(lambda: any(e["kind"] == "start" for e in events_of(run_dir)), timeout, what)


def settle_through_the_bridge(nodes: Nodes, config: Path) -> dict:
    """The bridge started on ``config`` (its robot's stand-in already up), then the real controller
    for 15 s of trajectory: asserts the robot settled (settle < 12 s, final error < 5 cm) and
    returns the bridge's link stats."""
    run_dir = nodes.run_dir
    nodes.start("bridge", config)
    wait_started(run_dir, "the bridge's start")
    stats = run_controller(nodes, config, 15.0)
    assert nodes.stop("bridge") == 0, nodes.output("bridge")
    s = stats["robots"][ROBOT]
    assert s["settle_s"] is not None and s["settle_s"] < 12, s
    assert s["final_err"] < 0.05
    return json.loads((run_dir / "bridge-stats.json").read_text())["robots"][ROBOT]["link"]


def rate(samples, value):
    """Least-squares slope of value(pose) over capture time."""
    t = [p.capture_time for p in samples]
    y = [value(p) for p in samples]
    tm, ym = sum(t) / len(t), sum(y) / len(y)
    return sum((a - tm) * (b - ym) for a, b in zip(t, y)) / sum((a - tm) ** 2 for a in t)


class Driver:
    """The test as the controller, on a session opened as the controller node: publishes
    WheelCommands for the config's first robot; records its poses and LinkStats and every node's
    events (``bad``: anything on those keys that would not decode).

    ``pose_time``: each command names the newest pose (as the controller's do), else 0.
    """

    def __init__(self, cfg, session, pose_time: bool = False):
        from adp_service.keys import Keys

        self.cfg, self.session, self.pose_time = cfg, session, pose_time
        self.keys = Keys(cfg.prefix)
        self.robot = cfg.robots[0]
        self.lock = threading.Lock()
        self.poses: list = []
        self.links: list = []
        self.events: list = []
        self.bad: list[str] = []
        self.seq = 0
        session.declare_subscriber(self.keys.pose(self.robot.id), self._on)
        session.declare_subscriber(self.keys.link(self.robot.id), self._on)
        session.declare_subscriber(self.keys.event("*"), self._on)
        self.pub = session.declare_publisher(self.keys.cmd(self.robot.id))

    def _on(self, sample):
        from adp_service.messages import Event, LinkStats, Pose, decode

        try:
            msg = decode(sample.payload.to_bytes())
        except Exception as e:  # every message on our keys must decode
            with self.lock:
                self.bad.append(f"{sample.key_expr}: {e}")
            return
        with self.lock:
            {Pose: self.poses, LinkStats: self.links, Event: self.events}[type(msg)].append(msg)

    def latest(self):
        with self.lock:
            return self.poses[-1] if self.poses else None

    def poses_between(self, t0: float, t1: float = math.inf) -> list:
        with self.lock:
            return [p for p in self.poses if t0 <= p.capture_time <= t1]

    def drive(self, v: float, w: float, duration: float, rate: float = 50.0) -> tuple[float, float]:
        """Publish (v, w) as wheel commands for ``duration`` s; (first, last) publish wall times."""
        from adp_service.messages import encode

        from .. import samples

        wl, wr = self.robot.drive.to_wheels(v, w)
        first = time.time()
        while True:
            now = time.time()
            p = self.latest() if self.pose_time else None
            self.seq += 1
            pose_time = p.capture_time if p else 0.0
            cmd = samples.command(
                now, self.robot.id, self.seq, w_left=wl, w_right=wr, v=v, w=w, pose_time=pose_time
            )
            self.pub.put(encode(cmd))
            if now >= first + duration:
                return first, now
            time.sleep(1.0 / rate)

    def wait_replies(self, what: str, poses: bool = True, timeout: float = 20.0) -> None:
        """Until a LinkStats counts a reply from the robot (and, with ``poses``, a pose came)."""
        wait_for(
            lambda: (self.latest() or not poses) and any(m.acked > 0 for m in self.links),
            timeout,
            what,
        )

    def wait_still(self, timeout: float = 3.0):
        """Until the robot has not moved for 0.2 s; the latest pose."""
        import pytest

        deadline = time.time() + timeout
        while time.time() < deadline:
            time.sleep(0.05)
            recent = self.poses_between(time.time() - 0.2)
            first = (recent[0].x, recent[0].y, recent[0].theta) if recent else None
            if len(recent) > 10 and all((p.x, p.y, p.theta) == first for p in recent):
                return recent[-1]
        pytest.fail("robot did not come to rest")

    def stop_time(self, t_last: float) -> float:
        """Capture time of the first pose after ``t_last`` from which the robot never moved
        again."""
        still = self.wait_still()
        return next(
            p.capture_time
            for p in self.poses_between(t_last)
            if (p.x, p.y, p.theta) == (still.x, still.y, still.theta)
        )
