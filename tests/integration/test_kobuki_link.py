"""The bridge's kobuki link as real processes on loopback: the Kobuki emulator plays the base (its serial
protocol over TCP, as a ser2net bridge would carry it) and publishes the true pose; this test plays the
controller, then the real controller closes the loop.

The helpers at the top (config on free ports, processes ended by the test, a controller-side Zenoh peer)
serve the other link tests of this folder too.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from adp_service.config import load_config
from adp_service.keys import Keys
from adp_service.messages import SCHEMA_VERSION, LinkStats, Pose, WheelCommand, decode, encode
from adp_service.transport import open_session
from .labkit import end, free_ports, wait_for  # noqa: F401  (wait_for: also for test_agent, test_check, test_ros2_link)

ROBOT = "qbot1"
NODES = ("controller", "bridge", "sim", "mirror")


# helpers ------------------------------------------------------------------------------------------


def write_config(tmp: Path, link: str, extra: str = "", x0: str = "", name: str = "lab.toml") -> Path:
    """A config on fresh loopback ports with one robot whose ``link`` inline table is given."""
    eps = ", ".join(f'{n} = "tcp/127.0.0.1:{p}"' for n, p in zip(NODES, free_ports(4)))
    path = tmp / name
    path.write_text(
        f'prefix = "kit"\nrun_dir = "{tmp / "runs"}"\n'
        f'[zenoh]\nmode = "peer"\nendpoints = {{ {eps} }}\n'
        f'[bridge]\ncmd_timeout = 0.5\nstats_rate_hz = 5.0\n'
        f'[sim]\nmocap_rate_hz = 120.0\ncmd_timeout = 0.5\n'
        f'{extra}\n'
        f'[[robots]]\nid = "{ROBOT}"\n{x0}\nlink = {link}\n'
        f'limits = {{ v_max = 0.7, w_max = 3.14159, wheel_max = 20.0 }}\n'
    )
    return path


class Procs:
    """Processes started by a test, each logging to ``{dir}/{name}.out``; all ended by :meth:`close`."""

    def __init__(self, folder: Path):
        self.dir = folder
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, *argv: str) -> subprocess.Popen:
        out = open(self.dir / f"{name}.out", "wb")
        try:
            p = subprocess.Popen([sys.executable, *argv], stdout=out, stderr=subprocess.STDOUT,
                                 env={**os.environ, "PYTHONUNBUFFERED": "1"}, start_new_session=True)
        finally:
            out.close()
        self.procs[name] = p
        return p

    def output(self, name: str) -> str:
        p = self.dir / f"{name}.out"
        return p.read_text(errors="replace") if p.exists() else ""

    def wait_output(self, name: str, text: str, timeout: float = 15.0) -> None:
        end = time.time() + timeout
        while time.time() < end:
            if text in self.output(name):
                return
            p = self.procs[name]
            assert p.poll() is None, f"{name} exited {p.returncode}: {self.output(name)}"
            time.sleep(0.05)
        pytest.fail(f"{name} did not print {text!r} in {timeout} s: {self.output(name)}")

    def stop(self, name: str, timeout: float = 10.0) -> int:
        """SIGTERM, wait; SIGKILL after ``timeout`` s.  Returns the exit code."""
        return end(self.procs[name], timeout)

    def close(self) -> None:
        for name, p in self.procs.items():
            if p.poll() is None:
                self.stop(name)



def events(run_dir: Path) -> list[dict]:
    p = run_dir / "events.jsonl"
    return [json.loads(ln) for ln in p.read_text().splitlines()] if p.exists() else []


class Controller:
    """The test as the controller: publishes WheelCommands, records poses and LinkStats."""

    def __init__(self, cfg, session):
        self.cfg, self.session = cfg, session
        self.keys = Keys(cfg.prefix)
        self.robot = cfg.robots[0]
        self.lock = threading.Lock()
        self.poses: list[Pose] = []
        self.links: list[LinkStats] = []
        self.seq = 0
        session.declare_subscriber(self.keys.pose(ROBOT), self._on)
        session.declare_subscriber(self.keys.link(ROBOT), self._on)
        self.pub = session.declare_publisher(self.keys.cmd(ROBOT))

    def _on(self, sample):
        msg = decode(sample.payload.to_bytes())
        with self.lock:
            (self.poses if isinstance(msg, Pose) else self.links).append(msg)

    def latest(self) -> Pose | None:
        with self.lock:
            return self.poses[-1] if self.poses else None

    def poses_between(self, t0: float, t1: float = math.inf) -> list[Pose]:
        with self.lock:
            return [p for p in self.poses if t0 <= p.capture_time <= t1]

    def drive(self, v: float, w: float, duration: float, rate: float = 50.0) -> tuple[float, float]:
        wl, wr = self.robot.drive.to_wheels(v, w)
        first = time.time()
        while True:
            now = time.time()
            self.seq += 1
            self.pub.put(encode(WheelCommand(schema=SCHEMA_VERSION, robot=ROBOT, seq=self.seq, stamp=now, w_left=wl,
                                             w_right=wr, v=v, w=w, stop=False, pose_time=0.0)))
            if now >= first + duration:
                return first, now
            time.sleep(1.0 / rate)

    def wait_still(self, timeout: float = 3.0) -> Pose:
        end = time.time() + timeout
        while time.time() < end:
            time.sleep(0.05)
            recent = self.poses_between(time.time() - 0.2)
            if len(recent) > 10 and all((p.x, p.y, p.theta) == (recent[0].x, recent[0].y, recent[0].theta)
                                        for p in recent):
                return recent[-1]
        pytest.fail("robot did not come to rest")


def rate(samples, value):
    """Least-squares slope of value(pose) over capture time."""
    t = [p.capture_time for p in samples]
    y = [value(p) for p in samples]
    tm, ym = sum(t) / len(t), sum(y) / len(y)
    return sum((a - tm) * (b - ym) for a, b in zip(t, y)) / sum((a - tm) ** 2 for a in t)


def stop_time(ctl: Controller, t_last: float) -> float:
    """Capture time of the first pose after ``t_last`` from which the robot never moved again."""
    still = ctl.wait_still()
    return next(p.capture_time for p in ctl.poses_between(t_last)
                if (p.x, p.y, p.theta) == (still.x, still.y, still.theta))


def run_controller(procs: Procs, config: Path, run_dir: Path, duration: float = 15.0) -> dict:
    """The real controller for ``duration`` s of trajectory; returns its controller-stats.json."""
    p = procs.start("controller", "-m", "adp_service.controller", "--config", str(config), "--run-dir",
                    str(run_dir), "--duration", str(duration))
    rc = p.wait(duration + 40)
    assert rc == 0, procs.output("controller")
    return json.loads((run_dir / "controller-stats.json").read_text())


# tests --------------------------------------------------------------------------------------------

@pytest.fixture
def kobuki_lab(tmp_path):
    (emu_port,) = free_ports(1)
    config = write_config(tmp_path, f'{{ kind = "kobuki", tcp = "127.0.0.1:{emu_port}" }}', x0="x0 = [0.0, 0.0, 0.0]")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    procs = Procs(tmp_path)
    try:
        procs.start("emulator", "-m", "sim_robot.kobuki_emulator", "--tcp", f"127.0.0.1:{emu_port}", "--config",
                    str(config), "--corrupt-every", "25", "--stats", str(tmp_path / "emulator-stats.json"))
        procs.wait_output("emulator", "listening on tcp")
        yield config, run_dir, procs, emu_port
    finally:
        procs.close()


def test_bridge_drives_the_emulated_kobuki_stops_it_and_counts_bad_packets(kobuki_lab):
    config, run_dir, procs, emu_port = kobuki_lab
    cfg = load_config(config)
    procs.start("bridge", "-m", "robot_bridge", "--config", str(config), "--run-dir", str(run_dir))
    with open_session(cfg, "controller") as session:
        ctl = Controller(cfg, session)
        wait_for(lambda: ctl.latest() and ctl.links, 20, "poses from the emulator and LinkStats from the bridge")
        p0 = ctl.wait_still()
        assert (p0.x, p0.y, p0.theta) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
        t0, t1 = ctl.drive(0.2, 0.5, 1.2)
        mid = ctl.poses_between(t0 + 0.3, t1)
        assert len(mid) > 80
        assert math.hypot(rate(mid, lambda p: p.x), rate(mid, lambda p: p.y)) == pytest.approx(0.2, rel=0.03)
        assert rate(mid, lambda p: p.theta) == pytest.approx(0.5, rel=0.03)
        # no firmware watchdog in the emulator (the Kobuki documents none): only the bridge can stop it
        assert stop_time(ctl, t1) - t1 <= 0.5 + 0.15
        # far above the base's 0.7 m/s: clipped
        t0, t1 = ctl.drive(3.0, 0.0, 0.8)
        mid = ctl.poses_between(t0 + 0.3, t1)
        assert math.hypot(rate(mid, lambda p: p.x), rate(mid, lambda p: p.y)) == pytest.approx(0.7, rel=0.03)
        ctl.wait_still()
        with ctl.lock:
            link = ctl.links[-1]
        assert link.acked > 50 and link.rejected >= 1 and link.rtt_ms_p50 == pytest.approx(20.0, abs=3.0)
    assert procs.stop("bridge") == 0, procs.output("bridge")
    assert "Traceback" not in procs.output("bridge")
    stats = json.loads((run_dir / "bridge-stats.json").read_text())
    r = stats["robots"][ROBOT]
    assert r["kind"] == "kobuki" and r["address"] == f"kobuki tcp 127.0.0.1:{emu_port}"
    link = r["link"]
    assert link["measure"] == "feedback_period" and link["acked"] > 150 and link["sent"] > 50
    assert link["rejected_by_reason"].get("bad_checksum", 0) >= 5  # every 25th packet was corrupted
    assert link["loss"] < 0.1 and link["rtt_ms_p50"] == pytest.approx(20.0, abs=3.0)
    assert r["frames"]["stop_transitions"] >= 2 and r["frames"]["stop_frames"] >= 3 and r["frames"]["clipped"] > 5
    assert r["odometry"]["sensors"]["battery_v"] == pytest.approx(16.7) and r["odometry"]["stopped"] is True
    counters = stats["counters"][f"kobuki/tcp/127.0.0.1:{emu_port}"]
    assert counters["received"] == link["acked"] + link["rejected"]
    kinds = {(e["node"], e["kind"]) for e in events(run_dir)}
    assert {("bridge", "stop"), ("bridge", "resume"), ("bridge", "reject"), ("bridge", "shutdown")} <= kinds
    assert procs.stop("emulator") == 0
    emu = json.loads((kobuki_lab[2].dir / "emulator-stats.json").read_text())
    assert emu["last_command"] == {"speed_mm_s": 0, "radius_mm": 0} and emu["rejected"] == 0
    assert emu["refused"] == 0 and emu["clients"] == 1


@pytest.mark.parametrize("link,needle", [
    ('{ kind = "kobuki", tcp = "127.0.0.1:PORT" }', "Connection refused"),
    ('{ kind = "kobuki", device = "/dev/nonexistent-kobuki" }', "No such file or directory"),
])
def test_unreachable_kobuki_is_one_line_and_exit_2(tmp_path, link, needle):
    (port,) = free_ports(1)
    config = write_config(tmp_path, link.replace("PORT", str(port)))
    r = subprocess.run([sys.executable, "-m", "robot_bridge", "--config", str(config), "--run-dir",
                        str(tmp_path / "run")], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert r.stderr.startswith(f"robot-bridge: error: robot {ROBOT}: cannot open the Kobuki on ") and needle in r.stderr


def test_controller_settles_through_the_kobuki_link(tmp_path):
    (emu_port,) = free_ports(1)
    config = write_config(tmp_path, f'{{ kind = "kobuki", tcp = "127.0.0.1:{emu_port}" }}')
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    procs = Procs(tmp_path)
    try:
        procs.start("emulator", "-m", "sim_robot.kobuki_emulator", "--tcp", f"127.0.0.1:{emu_port}", "--config",
                    str(config))
        procs.wait_output("emulator", "listening on tcp")
        procs.start("bridge", "-m", "robot_bridge", "--config", str(config), "--run-dir", str(run_dir))
        wait_for(lambda: any(e["kind"] == "start" for e in events(run_dir)), 20, "the bridge's start")
        stats = run_controller(procs, config, run_dir, 15.0)
        assert procs.stop("bridge") == 0, procs.output("bridge")
    finally:
        procs.close()
    s = stats["robots"][ROBOT]
    assert s["settle_s"] is not None and s["settle_s"] < 12, s
    assert s["final_err"] < 0.05
    link = json.loads((run_dir / "bridge-stats.json").read_text())["robots"][ROBOT]["link"]
    assert link["acked"] > 500 and link["loss"] < 0.05
