"""The bridge and the sim robot as real processes on loopback; this test plays the controller.

One pair of processes serves the module's tests, which run in file order:
drive, stop, forged frames, then SIGTERM (which checks the stats files
the earlier tests fed).
"""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest

from adp_service.config import load_config
from adp_service.messages import encode
from adp_service.transport import open_session
from robot_bridge.links.udp.codec import Command, encode_command

from .. import samples
from .labkit import LIMITS, ROBOT, Driver, Nodes, rate, run_module, write_config

CMD_TIMEOUT = 0.5
# write_config's options for this module's lab
LAB = dict(
    prefix="itest",
    x0="x0 = [0.0, 0.0, 0.0]",
    limits=LIMITS,
    bridge={
        "cmd_timeout": CMD_TIMEOUT,
        "send_rate_hz": 100.0,
        "keepalive_hz": 20.0,
        "stats_rate_hz": 5.0,
    },
    sim="mocap_rate_hz = 120.0\nphysics_rate_hz = 500.0\ncmd_timeout = 0.5",
)


class Bench(Driver):
    """The controller's view (commands name the newest pose) over the module's processes, and what
    the earlier tests leave for the last one to check in the stats files."""

    def __init__(self, cfg, session, nodes: Nodes, config: Path):
        super().__init__(cfg, session, pose_time=True)
        self.nodes, self.config, self.run_dir = nodes, config, nodes.run_dir
        self.forged = 0
        self.bad_commands = 0
        self.restarted = False


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("lab")
    config = write_config(tmp, **LAB)
    cfg = load_config(config)
    run_dir = tmp / "run"
    (run_dir / "keys").mkdir(parents=True)
    (run_dir / "keys" / f"{ROBOT}.key").write_text(os.urandom(32).hex())
    with Nodes(run_dir) as nodes:
        nodes.start("sim", config, timeout=5.0)
        nodes.start("bridge", config, timeout=5.0)
        with open_session(cfg, "controller") as session:
            lab = Bench(cfg, session, nodes, config)
            end = time.time() + 15.0
            alive = set()
            while time.time() < end and not (
                alive >= {"bridge", "sim"} and lab.latest() and lab.links
            ):
                for name, p in nodes.procs.items():
                    assert p.poll() is None, f"{name} exited {p.returncode}: {nodes.output(name)}"
                alive = {
                    str(r.ok.key_expr).rsplit("/", 1)[-1]
                    for r in session.liveliness().get(lab.keys.all_alive, timeout=1.0)
                    if r.ok
                }
                time.sleep(0.1)
            assert alive >= {"bridge", "sim"}, f"liveliness tokens seen: {alive}"
            assert lab.latest() is not None, "no pose from the sim robot"
            yield lab


def test_robot_moves_as_commanded(lab):
    p0 = lab.wait_still()
    assert (p0.x, p0.y, p0.theta) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    t0, t1 = lab.drive(0.2, 0.5, 1.2)
    mid = lab.poses_between(t0 + 0.3, t1)
    assert len(mid) > 80  # 120 Hz
    speed = math.hypot(rate(mid, lambda p: p.x), rate(mid, lambda p: p.y))
    assert speed == pytest.approx(0.2, rel=0.03)
    assert rate(mid, lambda p: p.theta) == pytest.approx(0.5, rel=0.03)
    end = lab.wait_still()
    assert end.x > 0.1 and end.y > 0.0 and 0.3 < end.theta < 1.0  # a left arc from heading +x
    with lab.lock:
        seqs = [p.seq for p in lab.poses]
        stats = lab.links[-1]
    assert seqs == sorted(seqs)
    assert (
        stats.acked > 0
        and stats.sent >= stats.acked
        and stats.loss < 0.05
        and stats.rtt_ms_p50 > 0.0
    )
    assert not lab.bad


def test_robot_stops_within_cmd_timeout(lab):
    lab.wait_still()
    with lab.lock:
        n_events = len(lab.events)
    _, t_last = lab.drive(0.2, 0.0, 0.6)
    still = lab.wait_still()
    after = lab.poses_between(t_last)
    # the first pose from which the robot never moved again
    t_stop = next(
        p.capture_time for p in after if (p.x, p.y, p.theta) == (still.x, still.y, still.theta)
    )
    assert t_stop - t_last <= CMD_TIMEOUT + 0.1
    assert (
        t_stop - t_last >= CMD_TIMEOUT - 0.1
    )  # kept alive by keepalives until the bridge's timeout
    time.sleep(0.1)
    with lab.lock:
        kinds = [(e.node, e.kind) for e in lab.events[n_events:]]
    assert ("bridge", "stop") in kinds and ("bridge", "resume") in kinds


def test_forged_frames_do_not_move_the_robot(lab):
    before = lab.wait_still()
    wrong_key = os.urandom(32)
    now = time.time()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for i in range(20):
            frame = encode_command(Command(ROBOT, 2**63 + i, now, 0.0, 15.0, 15.0), wrong_key)
            s.sendto(frame, (lab.robot.link.host, lab.robot.link.port))
        lab.forged = 20
        time.sleep(0.4)
    after = lab.latest()
    assert (after.x, after.y, after.theta) == (before.x, before.y, before.theta)
    assert after.capture_time > before.capture_time + 0.3


def test_robot_stops_itself_when_the_bridge_dies_and_a_new_bridge_is_accepted(lab):
    lab.wait_still()
    driver = threading.Thread(target=lab.drive, args=(0.2, 0.0, 1.5))
    driver.start()
    try:
        time.sleep(0.4)
        lab.nodes.procs["bridge"].kill()  # no stop frames: only the robot's watchdog can stop it
        t_kill = time.time()
        lab.nodes.procs["bridge"].wait(5.0)
    finally:
        driver.join()
    still = lab.wait_still()
    t_stop = next(
        p.capture_time
        for p in lab.poses_between(t_kill)
        if (p.x, p.y, p.theta) == (still.x, still.y, still.theta)
    )
    assert t_stop - t_kill <= lab.cfg.sim.cmd_timeout + 0.1

    lab.nodes.start("bridge", lab.config, timeout=5.0)
    t_start = time.time()
    end = t_start + 15.0
    while time.time() < end:
        with lab.lock:
            if any(m.stamp > t_start and m.acked > 0 for m in lab.links):
                break
        time.sleep(0.1)
    else:
        pytest.fail("the restarted bridge got no reply from the robot")
    lab.drive(0.2, 0.0, 0.5)
    moved = lab.wait_still()
    assert moved.x - still.x > 0.1  # the new run's sequence numbers are above the old run's
    lab.restarted = True


def test_bad_commands_are_rejected_and_fast_ones_clipped(lab):
    before = lab.wait_still()
    now = time.time()
    good = dict(w_left=10.0, w_right=10.0, v=0.35)
    bad = [
        b"\xc1",
        encode(samples.command(now, "qbot2", **good)),
        encode(samples.command(now - 2, ROBOT, **good)),
        encode(samples.command(now, ROBOT, **{**good, "w_left": math.nan})),
        encode(samples.pose(now, ROBOT, x=0, y=0, theta=0)),
    ]
    for payload in bad:
        lab.pub.put(payload)
        time.sleep(0.05)
    time.sleep(0.3)
    after = lab.latest()
    assert (after.x, after.y, after.theta) == (before.x, before.y, before.theta)
    t0, t1 = lab.drive(
        3.0, 0.0, 0.8
    )  # far above v_max = 0.7 m/s and wheel_max = 20 rad/s (0.7 m/s)
    mid = lab.poses_between(t0 + 0.3, t1)
    assert math.hypot(rate(mid, lambda p: p.x), rate(mid, lambda p: p.y)) == pytest.approx(
        0.7, rel=0.03
    )
    lab.wait_still()
    lab.bad_commands = len(bad)


def test_sigterm_stops_both_and_writes_stats(lab):
    codes = lab.nodes.stop_all(("bridge", "sim"))
    logs = {name: lab.nodes.output(name) for name in lab.nodes.procs}
    assert codes == {"bridge": 0, "sim": 0}, logs
    assert not any("Traceback" in text for text in logs.values()), logs
    assert not lab.bad

    sim = json.loads((lab.run_dir / "sim-stats.json").read_text())["robots"][ROBOT]
    assert sim["frames_accepted"] > 100
    assert sim["rejected_by_reason"].get("bad_tag", 0) >= lab.forged
    # the bridge's keepalives fed the robot's watchdog throughout, except once: the killed bridge
    assert sim["watchdog_stops"] == (1 if lab.restarted else 0)
    assert "replay" not in sim["rejected_by_reason"]
    lat = sim["latency_ms"]
    assert lat["n"] > 50 and 0.0 < lat["p50"] <= lat["p99"] <= lat["max"]
    assert (
        lat["p50"] < 50.0
    )  # ~5 ms idle: half a mocap period plus transit; the tail depends on machine load
    assert set(sim["final_pose"]) == {"x", "y", "theta"} and sim["last_command_time"] is not None
    link_key = f"udp/{lab.robot.link.host}:{lab.robot.link.port}"
    sim_counts = json.loads((lab.run_dir / "sim-stats.json").read_text())["counters"][link_key]
    assert sim_counts["received"] == sim["frames_accepted"] + sim["frames_rejected"]

    bridge = json.loads((lab.run_dir / "bridge-stats.json").read_text())
    link, frames = bridge["robots"][ROBOT]["link"], bridge["robots"][ROBOT]["frames"]
    assert (
        link["sent"] > 100
        and link["acked"] > 100
        and link["loss"] < 0.05
        and link["rtt_ms_p50"] > 0.0
    )
    assert (
        frames["commands"] > 20 and frames["stop_transitions"] >= 1 and frames["stop_frames"] >= 3
    )
    assert bridge["robots"][ROBOT]["odometry"]["stopped"] is True
    assert bridge["counters"][lab.keys.cmd(ROBOT)]["rejected"] == lab.bad_commands
    if lab.bad_commands:
        assert bridge["counters"][lab.keys.cmd(ROBOT)]["rejected_by_reason"] == {
            "malformed": 1,
            "robot": 1,
            "stale": 1,
            "invalid": 2,
        }
        assert frames["clipped"] > 10
    events = [json.loads(line) for line in (lab.run_dir / "events.jsonl").read_text().splitlines()]
    assert {("bridge", "shutdown"), ("sim", "shutdown"), ("sim", "reject")} <= {
        (e["node"], e["kind"]) for e in events
    }


# command-line errors: one line, exit 2 -------------------------------------


def run_cli(module: str, *args: str) -> subprocess.CompletedProcess:
    return run_module(module, *args, timeout=20)


@pytest.mark.parametrize(
    "module,prog", [("robot_bridge", "robot-bridge"), ("sim_robot", "sim-robot")]
)
def test_missing_config_and_key_exit_2(tmp_path, module, prog):
    r = run_cli(module, "--config", str(tmp_path / "nope.toml"), "--run-dir", str(tmp_path))
    assert (
        r.returncode == 2
        and r.stderr.strip() == f"{prog}: error: config file not found: {tmp_path / 'nope.toml'}"
    )
    config = write_config(tmp_path, **LAB)
    r = run_cli(module, "--config", str(config), "--run-dir", str(tmp_path / "run"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert (
        r.stderr.count("\n") == 1
        and f"{prog}: error: robot {ROBOT}: link key file not found" in r.stderr
    )


def test_sim_link_port_in_use_exits_2(tmp_path):
    config = write_config(tmp_path, **LAB)
    cfg = load_config(config)
    (tmp_path / "keys").mkdir()
    (tmp_path / "keys" / f"{ROBOT}.key").write_text(os.urandom(16).hex())
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", cfg.robots[0].link.port))
        r = run_cli("sim_robot", "--config", str(config), "--run-dir", str(tmp_path))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.startswith(f"sim-robot: error: robot {ROBOT}: cannot bind UDP 127.0.0.1:")


@pytest.mark.parametrize("module", ["robot_bridge", "sim_robot"])
def test_help(module):
    r = run_cli(module, "--help")
    assert r.returncode == 0 and "--config FILE" in r.stdout and "--run-dir DIR" in r.stdout
