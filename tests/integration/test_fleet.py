"""A fleet of 20 simulated robots as real processes: the sim fleet (one PoseFrame per capture)
and the bridge (one CommandFrame in, every robot on one UDP socket).  The first test plays the
controller itself; the second runs the real one.
"""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from adp_service.config import load_config
from adp_service.keys import Keys
from adp_service.messages import (
    SCHEMA_VERSION,
    CommandFrame,
    LinkStats,
    PoseFrame,
    decode_as,
    encode,
)
from adp_service.runtime import OTHER_KEYS

from .labkit import endpoints, free_udp_run, open_peer, wait_for, write_config, write_key

N = 20
CMD_TIMEOUT = 1.0  # bridge and sim: a test process starved for most of a second on a busy host
# must not stop the robots it drives


def fleet_config(tmp: Path, n: int = N, realtime: bool = True, **kw) -> Path:
    port = free_udp_run(n)
    fleet = (
        ("" if realtime else "[realtime]\nenabled = false\n")
        + f"[fleet]\ncount = {n}\nspacing = 3.0\n"
        f'link = {{ kind = "udp", host = "127.0.0.1", port = {port} }}\n'
        "limits = { v_max = 0.7, w_max = 3.14159, wheel_max = 20.0 }\n"
    )
    return write_config(
        tmp,
        extra=fleet,
        robots=(),
        prefix="fleet",
        bridge={"cmd_timeout": CMD_TIMEOUT, "stats_rate_hz": 2.0},
        sim=f"mocap_rate_hz = 120.0\nphysics_rate_hz = 500.0\ncmd_timeout = {CMD_TIMEOUT}",
        **kw,
    )


def udp_sockets(pid: int) -> int:
    """How many UDP sockets process ``pid`` holds (its socket inodes found in /proc/net/udp*)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    udp = set()
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        with open(table) as f:
            udp.update(line.split()[9] for line in f.readlines()[1:])
    return len(inodes & udp)


class FleetPeer:
    """The test's own Zenoh peer on the fleet: records PoseFrames and LinkStats, and can play the
    controller by answering each PoseFrame with a CommandFrame."""

    def __init__(self, config: Path):
        self.cfg = load_config(config)
        self.keys = Keys(self.cfg.prefix)
        self.session = open_peer(endpoints(config), retry_ms=100)
        self.lock = threading.Lock()
        self.frames: list[PoseFrame] = []
        self.links: list[tuple[float, LinkStats]] = []
        self.session.declare_subscriber(self.keys.pose_frame, self._on_frame)
        self.session.declare_subscriber(self.keys.link("*"), self._on_link)
        self.pub = self.session.declare_publisher(self.keys.bridge_cmd(self.cfg.bridge.name))
        self.seq = 0

    def _on_frame(self, sample):
        f = decode_as(PoseFrame, sample.payload.to_bytes())
        with self.lock:
            self.frames.append(f)

    def _on_link(self, sample):
        m = decode_as(LinkStats, sample.payload.to_bytes())
        with self.lock:
            self.links.append((time.time(), m))

    def latest(self) -> PoseFrame | None:
        with self.lock:
            return self.frames[-1] if self.frames else None

    def command(self, speeds: dict[str, float]) -> None:
        """One CommandFrame: robot id -> forward speed (m/s), answering the newest PoseFrame."""
        f = self.latest()
        drive = self.cfg.robots[0].drive
        ids = list(speeds)
        wheels = [drive.to_wheels(v, 0.0) for v in speeds.values()]
        self.seq += 1
        self.pub.put(
            encode(
                CommandFrame(
                    schema=SCHEMA_VERSION,
                    robot=self.cfg.bridge.name,
                    seq=self.seq,
                    stamp=time.time(),
                    pose_frame=f.frame if f else 0,
                    pose_time=f.capture_time if f else 0.0,
                    ids=ids,
                    w_left=[w[0] for w in wheels],
                    w_right=[w[1] for w in wheels],
                    v=list(speeds.values()),
                    w=[0.0] * len(ids),
                    stop=[False] * len(ids),
                )
            )
        )

    def track(self, rid: str, t0: float, t1: float = math.inf) -> list[tuple[float, float, float]]:
        """(capture time, x, y) of robot ``rid`` in every frame captured in [t0, t1] where it was
        valid."""
        with self.lock:
            frames = [f for f in self.frames if t0 <= f.capture_time <= t1]
        out = []
        for f in frames:
            i = f.ids.index(rid)
            if f.valid[i]:
                out.append((f.capture_time, f.x[i], f.y[i]))
        return out

    def close(self) -> None:
        self.session.close()


def speed(track) -> float:
    """Least-squares speed (m/s) over a straight track of (t, x, y)."""
    t = [p[0] for p in track]
    tm = sum(t) / len(t)
    den = sum((a - tm) ** 2 for a in t)
    vx = sum((a - tm) * p[1] for a, p in zip(t, track)) / den
    vy = sum((a - tm) * p[2] for a, p in zip(t, track)) / den
    return math.hypot(vx, vy)


def still_since(track, tol: float = 1e-6) -> float | None:
    """Capture time from which the robot never moved again (within ``tol`` m)."""
    if not track:
        return None
    last = track[-1]
    t = None
    for p in reversed(track):
        if math.hypot(p[1] - last[1], p[2] - last[2]) > tol:
            break
        t = p[0]
    return t


def start_fleet(nodes, config: Path) -> FleetPeer:
    cfg = load_config(config)
    for r in cfg.robots:
        write_key(nodes.run_dir, r.id)
    nodes.start("sim", config, timeout=10.0)
    wait_for(  # its stand-ins listening (a Kobuki emulator's TCP port) before the bridge looks
        lambda: any(e["kind"] == "start" and e["node"] == "sim" for e in _events(nodes)),
        30,
        "the sim's start",
    )
    nodes.start("bridge", config, timeout=10.0)
    peer = FleetPeer(config)
    wait_for(
        lambda: any(e["kind"] == "start" and e["node"] == "bridge" for e in _events(nodes)),
        30,
        "the bridge's start",
    )
    wait_for(lambda: peer.latest() is not None, 30, "a pose frame from the sim")
    return peer


def _events(nodes) -> list[dict]:
    p = nodes.run_dir / "events.jsonl"
    return [json.loads(ln) for ln in p.read_text().splitlines()] if p.exists() else []


def test_twenty_robots_on_one_socket_each_driven_and_one_left_out_stops(nodes, tmp_path):
    config = fleet_config(tmp_path)
    cfg = load_config(config)
    assert cfg.use_frames() and not cfg.per_robot_keys() and len(cfg.robots) == N
    peer = start_fleet(nodes, config)
    try:
        f = peer.latest()
        assert f.ids == [r.id for r in cfg.robots] and all(f.valid)
        for r in cfg.robots:  # each at the scenario's start moved by its own offset
            i = f.ids.index(r.id)
            assert (f.x[i], f.y[i]) == pytest.approx(cfg.x0(r)[:2], abs=1e-9)
        assert len({(round(x, 6), round(y, 6)) for x, y in zip(f.x, f.y)}) == N

        v = {r.id: 0.05 + 0.01 * k for k, r in enumerate(cfg.robots)}
        left_out = cfg.robots[7].id
        t0 = time.time()
        t_last = None
        while time.time() < t0 + 4.0:
            now = time.time()
            if now < t0 + 1.0:
                peer.command(v)
            else:
                if t_last is None:
                    t_last = now
                peer.command({k: s for k, s in v.items() if k != left_out})
            time.sleep(1 / 120)
        t_end = time.time()
        time.sleep(0.3)

        for r in cfg.robots:
            if r.id == left_out:
                continue
            tr = peer.track(r.id, t0 + 0.5, t_end - 0.05)
            assert len(tr) > 120, r.id  # 120 Hz over 3.45 s: a third at least, under load
            assert speed(tr) == pytest.approx(v[r.id], rel=0.1), r.id
        tr = peer.track(left_out, t0, t_end)
        assert speed(peer.track(left_out, t0 + 0.3, t0 + 0.95)) == pytest.approx(
            v[left_out], rel=0.1
        )
        stopped = still_since(tr)
        assert stopped is not None and stopped < t_end - 1.0
        # kept alive, then stopped by the bridge's command timeout
        assert CMD_TIMEOUT - 0.15 <= stopped - t_last <= CMD_TIMEOUT + 0.5

        bridge_pid = nodes.procs["bridge"].pid
        assert udp_sockets(bridge_pid) == 1
        with peer.lock:
            links = list(peer.links)
        seen = {m.robot for _, m in links}
        assert seen == set(v)  # every robot's LinkStats
        window = [m for t, m in links if t0 <= t <= t_end]
        assert len(window) <= 2.0 * N * (t_end - t0) + 2 * N  # at most stats_rate_hz each
        assert max(m.acked for _, m in links) > 100
    finally:
        peer.close()
    codes = nodes.stop_all(["bridge", "sim"])
    assert codes == {"bridge": 0, "sim": 0}, (nodes.output("bridge"), nodes.output("sim"))
    sim = json.loads((nodes.run_dir / "sim-stats.json").read_text())
    bridge = json.loads((nodes.run_dir / "bridge-stats.json").read_text())
    assert set(sim["robots"]) == set(v) and sim["frames"] > 150
    for rid, s in sim["robots"].items():
        assert s["frames_accepted"] > 100 and s["frames_rejected"] == 0, rid
        assert s["latency_ms"]["n"] > (30 if rid == left_out else 100), rid
        assert s["watchdog_stops"] == 0, rid  # the bridge's keepalives and stops reach them all
        assert s["poses_captured"] == sim["frames"]
    assert bridge["fleet"]["udp_robots"] == N and bridge["fleet"]["frames"] > 150
    assert bridge["robots"][left_out]["frames"]["stop_transitions"] == 1
    key = Keys(cfg.prefix).bridge_cmd(cfg.bridge.name)
    assert bridge["counters"][key]["rejected"] == 0


def test_every_robot_of_a_fleet_past_the_counters_key_limit_is_counted_on_its_own(nodes, tmp_path):
    """70 robots, more than a node's 64 keys counted on their own (Counters.max_keys): the sim
    and the bridge reserve every robot's link key, so none is lumped under the other keys."""
    n = 70
    config = fleet_config(tmp_path, n=n, realtime=False)
    cfg = load_config(config)
    peer = start_fleet(nodes, config)
    try:  # idle robots get the bridge's keepalives, 20 a second each, and answer them
        time.sleep(1.5)
    finally:
        peer.close()
    assert nodes.stop_all(["bridge", "sim"]) == {"bridge": 0, "sim": 0}
    sim = json.loads((nodes.run_dir / "sim-stats.json").read_text())["counters"]
    bridge = json.loads((nodes.run_dir / "bridge-stats.json").read_text())["counters"]
    link_keys = {f"udp/{r.link.host}:{r.link.port}" for r in cfg.robots}
    assert len(link_keys) == n
    for name, counters in (("sim", sim), ("bridge", bridge)):
        assert OTHER_KEYS not in counters, (name, counters.get(OTHER_KEYS))
        assert link_keys <= set(counters), (name, sorted(link_keys - set(counters))[:3])
        assert all(counters[k]["received"] > 0 for k in link_keys), name


class Truth:
    """The sim's own frames (the true poses), recorded by the test."""

    def __init__(self, session, key: str):
        self.lock = threading.Lock()
        self.frames: list[PoseFrame] = []
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample):
        f = decode_as(PoseFrame, sample.payload.to_bytes())
        with self.lock:
            self.frames.append(f)

    def track(self, rid: str, t0: float = 0.0, t1: float = math.inf):
        """(capture time, x, y) of robot ``rid`` in [t0, t1]."""
        with self.lock:
            frames = [f for f in self.frames if t0 <= f.capture_time <= t1]
        i = frames[0].ids.index(rid) if frames else 0
        return [(f.capture_time, f.x[i], f.y[i]) for f in frames]


def _relay_time(nodes, what: str) -> float:
    out = nodes.wait_output("relay", f"relay: {what} at ")
    return float(out.split(f"relay: {what} at ")[1].split()[0])


def test_twenty_robots_settle_under_the_real_controller_and_stale_or_absent_ones_stop_alone(
    nodes, tmp_path
):
    """sim -> (frames, through the test's relay) -> controller -> CommandFrames -> bridge ->
    one socket -> the sim's robot ends: every robot tracks its own offset trajectory and
    settles; the robot whose body the motion capture loses stops (stale pose) and the robot
    that is never in a frame stays stopped and is reported, and neither disturbs the others."""
    config = fleet_config(tmp_path)
    cfg = load_config(config)
    sim_config = tmp_path / "sim.toml"  # the same lab, the sim's frames on a prefix of their own
    sim_config.write_text(config.read_text().replace('prefix = "fleet"', 'prefix = "truth"', 1))
    for r in cfg.robots:
        write_key(nodes.run_dir, r.id)
    lost, absent = cfg.robots[4].id, cfg.robots[11].id
    eps = endpoints(config)
    session = open_peer(eps, retry_ms=100)
    try:
        truth = Truth(session, Keys("truth").pose_frame)
        relay = nodes.spawn(
            "relay",
            "tests.integration.frame_relay",
            "--connect",
            *eps,
            "--src",
            Keys("truth").pose_frame,
            "--dst",
            Keys(cfg.prefix).pose_frame,
            "--absent",
            absent,
            "--lost",
            lost,
        )
        nodes.wait_output("relay", "relay: up")
        nodes.start("sim", sim_config, timeout=10.0)
        nodes.start("bridge", config, timeout=10.0)
        wait_for(lambda: truth.frames, 30, "a pose frame from the sim")
        wait_for(
            lambda: any(e["kind"] == "start" and e["node"] == "bridge" for e in _events(nodes)),
            30,
            "the bridge's start",
        )
        ctl = nodes.start("controller", config, "--duration", "15")
        wait_for(
            lambda: any(e["kind"] == "start" and e["node"] == "controller" for e in _events(nodes)),
            30,
            "the controller's start",
        )
        time.sleep(3.0)  # tracking
        relay.send_signal(signal.SIGUSR1)
        t_lost = _relay_time(nodes, "lose")
        time.sleep(1.5)
        relay.send_signal(signal.SIGUSR2)
        t_back = _relay_time(nodes, "find")
        assert ctl.wait(90) == 0, nodes.output("controller")
        start = truth.frames[0]
    finally:
        session.close()
    codes = nodes.stop_all(["bridge", "sim", "relay"])
    assert codes == {"bridge": 0, "sim": 0, "relay": 0}, (
        nodes.output("bridge"),
        nodes.output("sim"),
    )
    stats = json.loads((nodes.run_dir / "controller-stats.json").read_text())["robots"]
    for r in cfg.robots:  # every robot but the absent one settles, the one lost for 1.5 s too
        s = stats[r.id]
        if r.id == absent:
            continue
        assert s["settle_s"] is not None and s["settle_s"] < 12, (r.id, s)
        assert s["final_err"] < 0.05, (r.id, s)
        assert s["stale_events"] == (1 if r.id == lost else 0), (r.id, s)

    def moved(rid: str, t0: float, t1: float) -> float:
        tr = truth.track(rid, t0, t1)
        return max(math.hypot(x - tr[0][1], y - tr[0][2]) for _, x, y in tr)

    # the lost robot: stopped by the controller within pose_timeout (+ the bridge, + load),
    # still while lost, moving again once found; the others kept tracking meanwhile
    rest = still_since(truth.track(lost, t_lost, t_back))
    timeout = cfg.controller.pose_timeout
    assert rest is not None and rest - t_lost < timeout + 0.3, rest - t_lost if rest else None
    assert moved(lost, t_back, t_back + 1.5) > 0.01
    for r in cfg.robots:
        if r.id not in (lost, absent):
            assert moved(r.id, rest, t_back) > 0.01, r.id
    # the absent robot never moved from its start and was reported
    i = start.ids.index(absent)
    tr = truth.track(absent)
    assert all(math.hypot(x - start.x[i], y - start.y[i]) < 1e-9 for _, x, y in tr)
    events = _events(nodes)
    assert any(e["kind"] == "absent" and e["robot"] == absent for e in events)
    assert any(e["kind"] == "stale_pose" and e["robot"] == lost for e in events)
    ctl_events = [e for e in events if e["node"] == "controller"]
    assert any(e["kind"] == "resume" and e["robot"] == lost for e in ctl_events)
    assert not any(
        e["kind"] in ("stale_pose", "absent") and e["robot"] not in (lost, absent)
        for e in ctl_events
    )


def test_a_kobuki_and_a_ros2_robot_beside_a_udp_one_are_driven_from_the_frames(nodes, tmp_path):
    """Frames on, three kinds of link in one lab: the sim stands in for each (a udp robot end, a
    Kobuki emulator on TCP, a ROS-2-like peer) and puts all three in its frames; the bridge
    drives each through its own link from the same CommandFrames."""
    from .labkit import free_ports

    (kport,) = free_ports(1)
    extra = (
        f'[[robots]]\nid = "k1"\nx0 = [3.0, 0.0, 0.0]\n'
        f'link = {{ kind = "kobuki", tcp = "127.0.0.1:{kport}" }}\n'
        "limits = { v_max = 0.7, w_max = 3.14159, wheel_max = 20.0 }\n"
        '[[robots]]\nid = "r1"\nx0 = [6.0, 0.0, 0.0]\n'
        'link = { kind = "ros2", namespace = "/r1" }\n'
        "limits = { v_max = 0.7, w_max = 3.14159, wheel_max = 20.0 }\n"
    )
    config = write_config(
        tmp_path,
        extra=extra,
        robots=("u1",),
        x0="x0 = [0.0, 0.0, 0.0]",
        prefix="fleet",
        bridge={"cmd_timeout": CMD_TIMEOUT, "stats_rate_hz": 2.0},
        sim="mocap_rate_hz = 120.0\nphysics_rate_hz = 500.0\ncmd_timeout = 0.5",
    )
    cfg = load_config(config)
    assert cfg.use_frames() and [r.link.kind for r in cfg.robots] == ["kobuki", "ros2", "udp"]
    peer = start_fleet(nodes, config)
    try:
        assert sorted(peer.latest().ids) == ["k1", "r1", "u1"]
        v = {"u1": 0.1, "k1": 0.15, "r1": 0.2}
        t0 = time.time()
        while time.time() < t0 + 2.5:
            peer.command(v)
            time.sleep(1 / 100)
        t_end = time.time()
        for rid, s in v.items():
            tr = peer.track(rid, t0 + 0.6, t_end - 0.05)
            assert len(tr) > 100, rid
            assert speed(tr) == pytest.approx(s, rel=0.1), rid
    finally:
        peer.close()
    codes = nodes.stop_all(["bridge", "sim"])
    assert codes == {"bridge": 0, "sim": 0}, (nodes.output("bridge"), nodes.output("sim"))
    bridge = json.loads((nodes.run_dir / "bridge-stats.json").read_text())
    assert bridge["fleet"]["udp_robots"] == 1
    assert {k: r["kind"] for k, r in bridge["robots"].items()} == {
        "u1": "udp",
        "k1": "kobuki",
        "r1": "ros2",
    }
    assert all(r["frames"]["commands"] > 50 for r in bridge["robots"].values())  # 100 Hz, loaded
