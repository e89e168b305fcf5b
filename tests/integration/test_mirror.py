"""The Rerun mirror as a real process on loopback, fed by a real Zenoh session.

Each test starts ``python -m adp_service.mirror`` on free ports, publishes
from this process as the "controller" node, stops the mirror with SIGTERM
and reads back the ``.rrd`` with ``rerun.chunk.RrdReader`` and
``rerun rrd verify``.  Every subprocess is started by the ``nodes`` fixture,
which ends it.
"""

from __future__ import annotations

import collections
import contextlib
import json
import math
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

from adp_service import messages as m
from adp_service.config import load_config
from adp_service.keys import Keys
from adp_service.mirror import check_key
from adp_service.transport import open_session

from .. import samples
from .labkit import NODES, Nodes, child_env, free_ports, write_config

rerun_chunk = pytest.importorskip("rerun.chunk")
zenoh = pytest.importorskip("zenoh")

ROBOT = "qbot1"
START_TIMEOUT = 30.0
EXIT_TIMEOUT = 30.0


# --- helpers ----------------------------------------------------------------------------------


def mirror_config(tmp_path: Path, mode: str = "record") -> Path:
    """The lab config for the mirror alone: its gRPC and web ports free too."""
    zp = free_ports(6)
    return write_config(
        tmp_path,
        prefix="adp",
        law=None,
        link="",
        endpoints={n: f"tcp/127.0.0.1:{p}" for n, p in zip(NODES, zp)},
        mirror={
            "mode": mode,
            "path": "recording.rrd",
            "bind": "127.0.0.1",
            "grpc_port": zp[4],
            "web_port": zp[5],
        },
    )


def rerun_cli() -> str:
    exe = Path(sys.executable).with_name("rerun")
    found = str(exe) if exe.exists() else shutil.which("rerun")
    if not found:
        pytest.skip("the rerun CLI is not installed")
    return found


class Mirror:
    """A mirror process started by the harness, its stdout and stderr apart."""

    def __init__(self, nodes: Nodes, config: Path, run_dir: Path):
        self.nodes = nodes
        self.proc = nodes.start("mirror", config, run_dir=run_dir, split=True, timeout=EXIT_TIMEOUT)

    @property
    def lines(self) -> list[str]:
        return self.nodes.output("mirror", "stdout").splitlines()

    def stderr(self) -> str:
        return self.nodes.output("mirror")

    def wait_line(self, prefix: str, timeout: float = START_TIMEOUT) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in self.lines:
                if line.startswith(prefix):
                    return line
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"no {prefix!r} line; stdout {self.lines}, rc {self.proc.poll()}")

    def terminate(self) -> tuple[int, str]:
        """SIGTERM, wait, return (exit code, stderr)."""
        return self.nodes.stop("mirror"), self.stderr()


@pytest.fixture
def spawn(nodes):
    """Start mirrors; the ``nodes`` fixture ends any still running at the end of the test."""
    return lambda config, run_dir: Mirror(nodes, config, run_dir)


def wait_mirror_alive(session, keys: Keys, timeout: float = START_TIMEOUT) -> None:
    """Block until the mirror's liveliness token is visible (its subscribers are declared before
    it)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if any(r.ok for r in session.liveliness().get(keys.alive("mirror"), timeout=1.0)):
            time.sleep(0.3)  # let the subscriber declarations settle on this side too
            return
        time.sleep(0.1)
    raise AssertionError("the mirror's liveliness token never appeared")


@contextlib.contextmanager
def as_controller(config: Path):
    """``(cfg, keys, session)``: a session on ``config`` as the controller node, once the mirror
    started on it is alive."""
    cfg = load_config(config)
    keys = Keys(cfg.prefix)
    with open_session(cfg, "controller") as session:
        wait_mirror_alive(session, keys)
        yield cfg, keys, session


def publisher(session, key: str):
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)


def pose(i: int, t0: float, x: float | None = None) -> m.Pose:
    st = t0 + 0.01 * i
    x = math.cos(0.1 * i) if x is None else x
    return samples.pose(
        st, ROBOT, i, x=x, y=math.sin(0.1 * i), theta=0.1 * i, capture_time=st - 0.002
    )


def state(i: int, t0: float) -> m.ControllerState:
    return samples.controller_state(
        t0 + 0.02 * i,
        ROBOT,
        i,
        t=0.02 * i,
        z=(0.1 * i, -0.2, 0.3),
        u=(0.2, 0.1),
        W=[1.0 + i, 2.0, 3.0, 4.0, 5.0, 6.0 - i],
        Jc=0.5 * i,
        Je=0.25 * i,
        latency_ms=0.4,
    )


def cmd(i: int, t0: float) -> m.WheelCommand:
    st = t0 + 0.01 * i
    pose_time = st - 0.005 if i % 2 == 0 else 0.0
    return samples.command(
        st, ROBOT, i, w_left=1.0 + i, w_right=2.0, v=0.3, w=0.1 * i, pose_time=pose_time
    )


def event(i: int, t0: float) -> m.Event:
    return samples.event(t0 + 0.1 * i, ROBOT, i, kind="test", text=f"event {i}")


class RejectWatch:
    """Counts the mirror's own reject events on ``{prefix}/events/mirror``."""

    def __init__(self, session, keys: Keys):
        self.n = 0
        self._sub = session.declare_subscriber(keys.event("mirror"), self._on)

    def _on(self, sample) -> None:
        if m.decode(sample.payload.to_bytes()).kind == "reject":
            self.n += 1

    def wait(self, n: int, timeout: float = 15.0) -> None:
        deadline = time.monotonic() + timeout
        while self.n < n and time.monotonic() < deadline:
            time.sleep(0.05)
        assert self.n >= n, f"saw {self.n} reject events, expected {n}"


def read_rows(path: Path) -> collections.Counter:
    rows: collections.Counter = collections.Counter()
    for ch in rerun_chunk.RrdReader(path).stream():
        rows[ch.entity_path] += 0 if ch.is_static else ch.num_rows
    return +rows


def texts(path: Path, entity: str) -> list[tuple[str, str]]:
    out = []
    for ch in rerun_chunk.RrdReader(path).stream():
        if ch.entity_path == entity and not ch.is_static:
            rb = ch.to_record_batch()
            lv = (
                rb.column("TextLog:level").to_pylist()
                if "TextLog:level" in rb.schema.names
                else [None] * rb.num_rows
            )
            out += [
                (t[0], lvl[0] if lvl else None)
                for t, lvl in zip(rb.column("TextLog:text").to_pylist(), lv)
            ]
    return out


def columns(path: Path, entity: str, names: list[str]) -> list[tuple]:
    """Rows of an entity across its chunks, sorted by ``stamp``; timeline values as int ns."""
    rows = []
    for ch in rerun_chunk.RrdReader(path).stream():
        if ch.entity_path == entity and not ch.is_static:
            rb = ch.to_record_batch()
            cols = [
                rb.column(n).cast("int64").to_pylist()
                if n in ch.timeline_names
                else rb.column(n).to_pylist()
                for n in ["stamp", *names]
            ]
            rows += list(zip(*cols))
    return [r[1:] for r in sorted(rows)]


def verify(path: Path) -> None:
    r = subprocess.run(
        [rerun_cli(), "rrd", "verify", str(path)],
        capture_output=True,
        text=True,
        env=child_env(),
        timeout=60,
    )
    assert r.returncode == 0, r.stderr


GARBAGE = [b"\xc1", b"hello world", m.encode(["pose", 1, ROBOT])]


def publish_known(session, keys: Keys, t0: float, counts: dict[str, int]) -> None:
    """Publish counts['pose'] poses etc., then garbage, a NaN pose and a command on the pose key."""
    pubs = {
        k: publisher(session, key)
        for k, key in (
            ("pose", keys.pose(ROBOT)),
            ("state", keys.state(ROBOT)),
            ("cmd", keys.cmd(ROBOT)),
            ("event", keys.event("controller")),
        )
    }
    make = {"pose": pose, "state": state, "cmd": cmd, "event": event}
    try:
        for kind, n in counts.items():
            for i in range(n):
                pubs[kind].put(m.encode(make[kind](i, t0)))
        for junk in GARBAGE:
            pubs["pose"].put(junk)
        pubs["pose"].put(m.encode(pose(999, t0, x=float("nan"))))  # encodes, but must not decode
        pubs["pose"].put(m.encode(cmd(0, t0)))  # a valid message on the wrong key
    finally:
        for p in pubs.values():
            p.undeclare()


# --- pure checks ------------------------------------------------------------------------------


def test_check_key_accepts_and_rejects():
    keys, t0 = Keys("adp"), 1.7e9
    check_key(keys, keys.pose(ROBOT), pose(0, t0))
    check_key(keys, keys.event("controller"), event(0, t0))
    check_key(keys, "adp/somewhere/else", pose(0, t0))
    for key, msg, reason in [
        (keys.pose(ROBOT), cmd(0, t0), "key"),
        (keys.pose("other"), pose(0, t0), "robot"),
        (keys.event("bridge"), event(0, t0), "node"),
        (keys.event("bridge"), pose(0, t0), "key"),
    ]:
        with pytest.raises(m.MessageRejected) as e:
            check_key(keys, key, msg)
        assert e.value.reason == reason


# --- record mode ------------------------------------------------------------------------------


COUNTS = {"pose": 60, "state": 25, "cmd": 40, "event": 5}
N_REJECTS = len(GARBAGE) + 2


def test_record_mode_logs_every_message_on_its_own_clock(tmp_path, spawn):
    config = mirror_config(tmp_path)
    run_dir = tmp_path / "runs" / "run-0001"
    mirror = spawn(config, run_dir)
    with as_controller(config) as (cfg, keys, session):
        watch = RejectWatch(session, keys)
        token = session.liveliness().declare_token(keys.alive("controller"))
        time.sleep(0.3)
        t0 = time.time() - 0.3  # within the time window the mirror applies (5 s back)
        publish_known(session, keys, t0, COUNTS)
        watch.wait(N_REJECTS)
        token.undeclare()
        time.sleep(0.3)
        rc, err = mirror.terminate()
    assert rc == 0, err
    assert mirror.lines[0] == f"mirror: recording {run_dir / 'recording.rrd'}"

    rrd = run_dir / "recording.rrd"
    verify(rrd)
    rd = rerun_chunk.RrdReader(rrd)
    assert [r.recording_id for r in rd.recordings()] == ["run-0001"]
    assert len(rd.blueprints()) == 1

    rows = read_rows(rrd)
    w, p = "/world/qbot1", "/plots/qbot1"
    expected = {
        f"{w}/robot": 60,
        f"{w}/trail": 60,
        f"{w}/heading": 60,
        f"{p}/error": 25,  # a group of series: one entity, an instance per series
        f"{p}/weights": 25,
        f"{p}/cost": 25,
        f"{p}/latency/controller_ms": 25,
        f"{p}/cmd": 40,
        f"{p}/wheels": 40,
        f"{p}/latency/pose_to_cmd_ms": 20,
        "/log/controller": 5,
    }
    for entity, n in expected.items():
        assert rows[entity] == n, entity

    # the samples' own clocks: stamp, capture_time, trajectory_time
    (stamp, capture, xy), *_ = columns(
        rrd, f"{w}/robot", ["stamp", "capture_time", "Points2D:positions"]
    )
    assert abs(stamp - t0 * 1e9) < 1000 and abs(capture - (t0 - 0.002) * 1e9) < 1000
    assert xy[0] == pytest.approx((1.0, 0.0))
    traj, z = columns(rrd, f"{p}/error", ["trajectory_time", "Scalars:scalars"])[4]
    assert abs(traj - 0.08e9) <= 1 and len(z) == 3 and z[0] == pytest.approx(0.4)
    (w,) = columns(rrd, f"{p}/weights", ["Scalars:scalars"])[3]
    assert len(w) == 6 and w[5] == pytest.approx(3.0)
    assert not any(e.startswith((f"{p}/error/", f"{p}/weights/")) for e in rows)

    warnings = texts(rrd, "/log/mirror")
    rejects = [t for t, lvl in warnings if t.startswith("rejected")]
    assert len(rejects) == N_REJECTS and all(
        lvl == "WARN" for t, lvl in warnings if t.startswith("rejected")
    )
    assert any("rejected malformed" in t for t in rejects)
    assert any("rejected invalid" in t and "$[5]" in t for t in rejects)  # the NaN x, located
    assert any("rejected key" in t for t in rejects)
    presence = [t for t, _ in texts(rrd, "/log/presence")]
    assert "controller joined" in presence and "controller left" in presence

    stats = json.loads((run_dir / "mirror-stats.json").read_text())
    pk = stats["keys"][keys.pose(ROBOT)]
    assert pk["rejected"] == N_REJECTS and pk["logged"] == 60 and pk["received"] == 60 + N_REJECTS
    assert pk["rejected_by_reason"].get("key") == 1
    assert stats["keys"][keys.state(ROBOT)]["logged"] == 25
    assert stats["keys"][keys.cmd(ROBOT)]["logged"] == 40
    assert stats["keys"][keys.event("controller")]["logged"] == 5
    assert stats["totals"]["dropped"] == 0 and stats["worker_errors"] == 0
    assert stats["recording_id"] == "run-0001"

    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
    assert [e["kind"] for e in events].count("reject") == N_REJECTS
    assert events[-1]["kind"] == "stopped"


def _frames(t0: float, i: int, ids: list[str], valid=None):
    t = t0 + 0.01 * i
    n = len(ids)
    pose_frame = m.PoseFrame(
        schema=1, robot="sim", seq=i, stamp=t, frame=i, capture_time=t - 0.001, ids=ids,
        x=[float(k) for k in range(n)], y=[0.01 * i] * n, theta=[0.0] * n,
        valid=valid or [True] * n,
    )  # fmt: skip
    cmd_frame = m.CommandFrame(
        schema=1, robot="bridge", seq=i, stamp=t + 0.001, pose_frame=i, pose_time=t - 0.001,
        ids=ids, w_left=[0.0] * n, w_right=[0.0] * n, v=[0.1 * k for k in range(n)],
        w=[0.0] * n, stop=[False] * n,
    )  # fmt: skip
    return pose_frame, cmd_frame


def test_frames_are_recorded_one_row_each_and_bad_ones_refused(tmp_path, spawn):
    """A fleet's PoseFrame and CommandFrame: one row of every robot per frame in the .rrd; a
    frame on the wrong key, of unequal columns or bringing in too many robots is refused."""
    config = mirror_config(tmp_path)
    run_dir = tmp_path / "runs" / "run-frames"
    mirror = spawn(config, run_dir)
    ids = [ROBOT, "qbot2", "qbot3", "qbot4", "qbot5"]
    with as_controller(config) as (cfg, keys, session):
        watch = RejectWatch(session, keys)
        pf, cf = publisher(session, keys.pose_frame), publisher(session, keys.bridge_cmd("bridge"))
        t0 = time.time() - 0.3
        for i in range(30):
            p, c = _frames(t0, i, ids)
            pf.put(m.encode(p))
            cf.put(m.encode(c))
        p, c = _frames(t0, 30, ids)
        bad = [
            (keys.pose_frame, m.encode(c)),  # a CommandFrame on the frame key
            (keys.bridge_cmd("other"), m.encode(c)),  # bridge differs from the key's
            (keys.pose_frame, m.encode(msgspec_replace(p, x=p.x[:3]))),  # columns of 3 and 5
            (keys.pose_frame, m.encode(_frames(t0, 31, [f"x{k}" for k in range(20)])[0])),
        ]
        for key, data in bad:
            session.put(key, data)
        watch.wait(len(bad))
        time.sleep(0.3)
        rc, err = mirror.terminate()
    assert rc == 0, err
    rrd = run_dir / "recording.rrd"
    verify(rrd)
    rows = read_rows(rrd)
    for entity in ("robots", "trail", "heading"):
        assert rows[f"/world/fleet/{entity}"] == 30, entity
    assert rows["/plots/fleet/v/bridge"] == 30 and rows["/plots/fleet/latency_ms/bridge"] == 30
    (xy,) = columns(rrd, "/world/fleet/robots", ["Points2D:positions"])[3]
    assert len(xy) == 5 and xy[4] == pytest.approx((4.0, 0.03))
    (v,) = columns(rrd, "/plots/fleet/v/bridge", ["Scalars:scalars"])[0]
    assert v == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])
    stats = json.loads((run_dir / "mirror-stats.json").read_text())
    fk = stats["keys"][keys.pose_frame]
    assert fk["logged"] == 30 and fk["rejected"] == 3
    assert fk["rejected_by_reason"] == {"key": 1, "frame": 1, "too_many": 1}
    assert sum(v["rejected_by_reason"].get("robot", 0) for v in stats["keys"].values()) == 1


def msgspec_replace(msg, **changes):
    import msgspec

    return msgspec.structs.replace(msg, **changes)


def test_sigterm_mid_stream_leaves_a_complete_recording(tmp_path, spawn):
    config = mirror_config(tmp_path)
    run_dir = tmp_path / "runs" / "mid"
    mirror = spawn(config, run_dir)
    stop = threading.Event()
    sent = [0]
    with as_controller(config) as (cfg, keys, session):
        pub = publisher(session, keys.pose(ROBOT))

        def stream():
            while not stop.is_set():
                pub.put(m.encode(pose(sent[0], time.time() - 0.01 * sent[0])))  # stamped now
                sent[0] += 1
                if sent[0] % 20 == 0:
                    time.sleep(0.002)

        th = threading.Thread(target=stream)
        th.start()
        try:
            time.sleep(1.5)
            rc, err = mirror.terminate()  # while the stream is still flowing
        finally:
            stop.set()
            th.join(10)
            pub.undeclare()
    assert rc == 0, err
    rrd = run_dir / "recording.rrd"
    verify(rrd)
    stats = json.loads((run_dir / "mirror-stats.json").read_text())
    logged = stats["keys"][keys.pose(ROBOT)]["logged"]
    assert logged > 200
    assert read_rows(rrd)["/world/qbot1/robot"] == logged
    assert stats["totals"]["rejected"] == 0


# --- live mode --------------------------------------------------------------------------------


def test_live_mode_serves_viewer_and_grpc_and_still_records(tmp_path, spawn, nodes):
    config = mirror_config(tmp_path, mode="live")
    cfg = load_config(config)
    keys = Keys(cfg.prefix)
    run_dir = tmp_path / "runs" / "live"
    mirror = spawn(config, run_dir)
    web = mirror.wait_line("mirror: web viewer ").split()[-1]
    grpc = mirror.wait_line("mirror: grpc ").split()[2]
    assert web.startswith(f"http://127.0.0.1:{cfg.mirror.web_port}/?url=rerun%2Bhttp")
    assert grpc == f"rerun+http://127.0.0.1:{cfg.mirror.grpc_port}/proxy"
    with urllib.request.urlopen(web, timeout=10) as r:
        assert r.status == 200

    # a gRPC client: downloads everything the server holds until the mirror closes it
    dl_dir = tmp_path / "dl"
    dl = nodes.popen("download", [rerun_cli(), "download", grpc, "-o", str(dl_dir)], split=True)
    with open_session(cfg, "controller") as session:
        wait_mirror_alive(session, keys)
        watch = RejectWatch(session, keys)
        time.sleep(0.5)
        publish_known(session, keys, time.time(), {"pose": 30, "state": 10})
        watch.wait(N_REJECTS)
        rc, err = mirror.terminate()
    assert rc == 0, err
    dl.wait(timeout=30)
    dl_err = nodes.output("download")
    rrd = run_dir / "recording.rrd"
    verify(rrd)
    rows = read_rows(rrd)
    assert rows["/world/qbot1/robot"] == 30 and rows["/plots/qbot1/error"] == 10
    assert dl.returncode == 0, dl_err
    streamed = dl_dir / "output.rrd"
    verify(streamed)
    # the viewer's stream: every text row; the rest decimated per entity to live_rate_hz (the
    # poses were published within a few ms: a few rows each), the series groups one entity each
    # as in the file
    live = read_rows(streamed)
    for entity, n in rows.items():
        if entity.startswith("/log/"):
            assert live[entity] == n, entity
        else:
            assert 1 <= live[entity] <= n, entity
    assert live["/world/qbot1/robot"] < 30
    assert set(live) == set(rows)
    assert {f"/plots/qbot1/{g}" for g in ("error", "weights", "cost")} <= set(live)
    err = next(
        c
        for c in rerun_chunk.RrdReader(streamed).stream()
        if c.entity_path == "/plots/qbot1/error" and not c.is_static
    )
    values = err.to_record_batch().column("Scalars:scalars").to_pylist()
    assert [len(v) for v in values] == [3] * err.num_rows
    stats = json.loads((run_dir / "mirror-stats.json").read_text())["live"]
    assert stats["rows_sent"] == sum(live.values()) and stats["rows_decimated"] > 0
    assert stats["send_lag_ms"]["max"] is not None


def test_busy_grpc_port_is_a_clear_error(tmp_path, spawn):
    config = mirror_config(tmp_path, mode="live")
    cfg = load_config(config)
    with socket.socket() as s:
        s.bind(("127.0.0.1", cfg.mirror.grpc_port))
        s.listen()
        mirror = spawn(config, tmp_path / "runs" / "busy")
        rc = mirror.proc.wait(timeout=EXIT_TIMEOUT)
        err = mirror.stderr()
    assert rc == 2
    assert err.startswith("adp-service mirror: error: cannot serve the gRPC stream on 127.0.0.1:")
    assert len(err.strip().splitlines()) == 1


def test_bad_config_is_one_line_and_exit_2(tmp_path, spawn):
    bad = tmp_path / "bad.toml"
    bad.write_text('[mirror]\nmode = "loud"\n')
    mirror = spawn(bad, tmp_path / "runs" / "bad")
    rc = mirror.proc.wait(timeout=EXIT_TIMEOUT)
    err = mirror.stderr()
    assert rc == 2
    assert err.startswith("adp-service mirror: error: ") and "$.mirror.mode" in err
    assert len(err.strip().splitlines()) == 1


def test_unwritable_recording_path_is_a_clear_error(tmp_path, spawn):
    config = mirror_config(tmp_path)
    text = config.read_text().replace('path = "recording.rrd"', 'path = "blocked/recording.rrd"')
    config.write_text(text)
    run_dir = tmp_path / "runs" / "blocked"
    (run_dir).mkdir(parents=True)
    (run_dir / "blocked").write_text("a file where the folder should be")
    mirror = spawn(config, run_dir)
    rc = mirror.proc.wait(timeout=EXIT_TIMEOUT)
    err = mirror.stderr()
    assert rc == 2, err
    assert err.startswith("adp-service mirror: error: ") and len(err.strip().splitlines()) == 1


def test_messages_wrong_only_in_time_are_refused_counted_and_never_recorded(tmp_path, spawn):
    """The recorder's window (5 s back, at least max_pose_age; 0.5 s ahead) on every message's
    stamp and a pose's capture time: far-past and future ones are counted as stale/future, one the
    mirror gets 2 s late (past the controller's 1 s) is still recorded, and the recording's
    timelines hold only times within the window of when they were sent."""
    config = write_config(tmp_path)
    run_dir = tmp_path / "runs" / "run-time"
    mirror = spawn(config, run_dir)
    with as_controller(config) as (cfg, keys, session):
        pubs = {
            k: publisher(session, key)
            for k, key in (
                ("pose", keys.pose(ROBOT)),
                ("cmd", keys.cmd(ROBOT)),
                ("event", keys.event("controller")),
            )
        }
        t_first = time.time()
        sent = collections.Counter()

        def put(kind, msg, why=None):
            pubs[kind].put(m.encode(msg))
            sent[(kind, why)] += 1

        for i in range(10):
            now = time.time()
            put("pose", pose(i, now - 0.01 * i))  # fine: stamped now
            # late, as a busy host's callback queue delivers it: recorded, not refused
            put("pose", m.Pose(**{**msgspec_fields(pose(i, now)), "stamp": now - 2.0}))
            put(
                "pose",
                m.Pose(**{**msgspec_fields(pose(i, now)), "stamp": now - 3600.0 * (i + 1)}),
                "stale",
            )
            put(
                "pose",
                m.Pose(**{**msgspec_fields(pose(i, now)), "stamp": now + 2.0 + 86400.0 * i}),
                "future",
            )
            put(
                "pose",
                m.Pose(**{**msgspec_fields(pose(i, now)), "capture_time": now - 30.0}),
                "stale",
            )
            put(
                "cmd",
                m.WheelCommand(**{**msgspec_fields(cmd(i, now)), "stamp": now + 5.0}),
                "future",
            )
            put(
                "event",
                m.Event(**{**msgspec_fields(event(0, now)), "stamp": now - 7200.0}),
                "stale",
            )
            put("event", event(0, now))
            time.sleep(0.01)
        t_last = time.time()
        time.sleep(1.0)
        rc, err = mirror.terminate()
    assert rc == 0, err
    stats = json.loads((run_dir / "mirror-stats.json").read_text())["keys"]
    for kind, key in (
        ("pose", keys.pose(ROBOT)),
        ("cmd", keys.cmd(ROBOT)),
        ("event", keys.event("controller")),
    ):
        want = {why: n for (k, why), n in sent.items() if k == kind and why}
        assert stats[key]["rejected_by_reason"] == want, (key, stats[key])
        assert stats[key]["logged"] == sent[(kind, None)], (key, stats[key])
    rrd = run_dir / "recording.rrd"
    verify(rrd)
    lo, hi = (t_first - 5.0) * 1e9, (t_last + 0.5) * 1e9  # 5 s back: docs/protocol.md
    n_rows = 0
    for ch in rerun_chunk.RrdReader(rrd).stream():
        if ch.is_static:
            continue
        rb = ch.to_record_batch()
        for tl in ("stamp", "capture_time"):
            if tl in ch.timeline_names:
                ts = [v for v in rb.column(tl).cast("int64").to_pylist() if v is not None]
                assert all(lo <= v <= hi for v in ts), (ch.entity_path, tl, min(ts), max(ts))
                n_rows += len(ts)
    assert read_rows(rrd)[f"/world/{ROBOT}/robot"] == 20
    assert n_rows > 0


def msgspec_fields(msg) -> dict:
    """A message's fields as a dict (to build one with a field changed)."""
    return {f: getattr(msg, f) for f in msg.__struct_fields__}
