"""``robot-bridge agent`` as the robot's onboard program: the bridge's UDP link in, a Kobuki (the
emulator, over TCP) or the simulated base out; real processes on loopback, this test as the
controller."""

from __future__ import annotations

import json
import os
import socket
import threading
import time

import pytest

from adp_service.config import load_config
from adp_service.transport import open_session

from .labkit import (
    ROBOT,
    Driver,
    events_of,
    free_ports,
    link_config,
    rate,
    run_module,
    start_kobuki_emulator,
    wait_for,
    wait_started,
)


def agent_config(tmp_path, base: str, emu_port: int | None = None, extra_agent: str = ""):
    (udp,) = free_ports(1, socket.SOCK_DGRAM)
    key = tmp_path / "qbot1.key"
    key.write_text(os.urandom(32).hex())
    where = f'tcp = "127.0.0.1:{emu_port}"' if emu_port else ""
    agent = (
        f'[agent]\nrobot = "{ROBOT}"\nlisten = "127.0.0.1"\nbase = "{base}"\n'
        f"{where}\ncmd_timeout = 0.4\n{extra_agent}"
    )
    link = f'{{ kind = "udp", host = "127.0.0.1", port = {udp}, key_file = "{key}" }}'
    return link_config(tmp_path, link, extra=agent), udp


@pytest.fixture
def robot(tmp_path, nodes):
    """The emulated Kobuki (publishing the true pose) and the agent driving it."""
    (emu_port,) = free_ports(1)
    config, udp = agent_config(tmp_path, "kobuki", emu_port)
    start_kobuki_emulator(
        nodes, emu_port, "--config", str(config), "--stats", str(tmp_path / "emulator.json")
    )
    agent_dir = tmp_path / "agent"
    nodes.start("agent", config, run_dir=agent_dir)
    wait_started(agent_dir, "the agent's start")
    return config, agent_dir, nodes


def test_agent_drives_the_kobuki_replies_with_encoder_odometry_and_stops_on_its_watchdog(
    robot, tmp_path
):
    config, agent_dir, nodes = robot
    cfg = load_config(config)
    bridge_dir = tmp_path / "bridge"
    nodes.start("bridge", config, run_dir=bridge_dir)
    with open_session(cfg, "controller") as session:
        ctl = Driver(cfg, session)
        ctl.wait_replies("poses and agent replies")
        ctl.wait_still()
        t0, t1 = ctl.drive(0.2, 0.5, 1.2)
        mid = ctl.poses_between(t0 + 0.3, t1)
        assert rate(mid, lambda p: p.theta) == pytest.approx(0.5, rel=0.03)
        still = ctl.latest()
        ctl.wait_still()

        # the replies carry the Kobuki's encoder odometry (start pose 0, 0, 0: the same frame as the
        # poses). Compare once two LinkStats in a row carry the same odometry: a LinkStats published
        # while the base was still finishing the turn (5 Hz stats) can be 0.01 rad short, the
        # tolerance itself.
        def odometry_settled():
            last = ctl.links[-2:]
            return (
                len(last) == 2
                and last[-1].stamp > still.capture_time + 0.3
                and (last[0].odom_x, last[0].odom_y, last[0].odom_theta)
                == (last[1].odom_x, last[1].odom_y, last[1].odom_theta)
            )

        wait_for(odometry_settled, 5, "LinkStats with settled odometry")
        link = ctl.links[-1]
        end = ctl.latest()
        assert (link.odom_x, link.odom_y, link.odom_theta) == pytest.approx(
            (end.x, end.y, end.theta), abs=0.01
        )
        assert link.acked > 20 and link.loss < 0.05 and link.rtt_ms_p50 > 0
        # SIGKILL the bridge mid-drive: no stop frames; only the agent's own watchdog (0.4 s) can
        # stop the base, since the base itself (like a real Kobuki) keeps its last command
        driver = threading.Thread(target=ctl.drive, args=(0.2, 0.0, 1.0))
        driver.start()
        time.sleep(0.4)
        nodes.procs["bridge"].kill()
        t_kill = time.time()
        nodes.procs["bridge"].wait(5)
        driver.join()
        assert ctl.stop_time(t_kill) - t_kill <= 0.4 + 0.15
    assert nodes.stop("agent") == 0, nodes.output("agent")
    stats = json.loads((agent_dir / "agent-stats.json").read_text())
    r = stats["robots"][ROBOT]
    assert r["frames_accepted"] > 50 and r["frames_rejected"] == 0 and r["watchdog_stops"] == 1
    assert r["base"] == "kobuki" and r["feedback"]["acked"] > 100 and r["feedback"]["rejected"] == 0
    assert (
        r["sensors"]["battery_v"] == pytest.approx(16.7) and r["latency_ms"]["n"] == 0
    )  # no pose_time sent
    assert ("agent", "watchdog") in {(e["node"], e["kind"]) for e in events_of(agent_dir)}
    assert nodes.stop("emulator") == 0
    emu = json.loads((tmp_path / "emulator.json").read_text())
    assert emu["last_command"] == {"speed_mm_s": 0, "radius_mm": 0} and emu["rejected"] == 0


def test_agent_with_the_simulated_base_answers_the_bridge(tmp_path, nodes):
    config, _ = agent_config(tmp_path, "sim")
    cfg = load_config(config)
    nodes.start("sim_agent", config, run_dir=tmp_path / "agent", name="agent")
    wait_started(tmp_path / "agent", "the agent's start")
    nodes.start("bridge", config, run_dir=tmp_path / "bridge")
    with open_session(cfg, "controller") as session:
        ctl = Driver(cfg, session)
        ctl.wait_replies("agent replies", poses=False)
        ctl.drive(0.3, 0.0, 1.0)
        wait_for(lambda: ctl.links[-1].odom_x > 0.25, 5, "the simulated base's odometry")
    assert nodes.stop("bridge") == 0 and nodes.stop("agent") == 0, nodes.output("agent")
    r = json.loads((tmp_path / "agent" / "agent-stats.json").read_text())["robots"][ROBOT]
    assert r["frames_accepted"] > 20 and r["final_odometry"]["x"] > 0.25 and "sim_time" in r


def test_a_frame_held_back_past_the_watchdog_is_refused_and_the_wheels_stay_stopped(
    tmp_path, nodes
):
    """Issue 11 item 6, over real UDP: the test is the relay that holds a command 0.8 s, past the
    agent's 0.4 s watchdog; the agent refuses it (stale_time) and the base does not move again."""
    from robot_bridge.links.udp.codec import Command, decode_reply, encode_command
    from robot_bridge.links.udp.keys import load_key

    config, udp = agent_config(tmp_path, "sim")
    cfg = load_config(config)
    key = load_key(cfg.robots[0].link.key_file)
    wl, wr = cfg.robots[0].drive.to_wheels(0.3, 0.0)
    nodes.start("sim_agent", config, run_dir=tmp_path / "agent", name="agent")
    wait_started(tmp_path / "agent", "the agent's start")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(0.3)

        def send(seq, sent, stop=False):
            sock.sendto(
                encode_command(
                    Command(
                        ROBOT, seq, sent, 0.0, 0.0 if stop else wl, 0.0 if stop else wr, stop=stop
                    ),
                    key,
                ),
                ("127.0.0.1", udp),
            )
            try:
                return decode_reply(sock.recv(2048), key, ROBOT)
            except TimeoutError:
                return None

        t0 = time.time()
        assert send(1, t0) is not None  # drive at 0.3 m/s
        held = t0  # the second frame, sent now, reaches the robot 0.8 s later
        time.sleep(0.8)  # the watchdog stops the base after 0.4 s
        assert send(2, held) is None  # refused: no reply
        time.sleep(0.3)  # had it been accepted, the base would be driving now
        stopped = send(3, time.time(), stop=True)
    assert stopped is not None and stopped.x == pytest.approx(0.3 * 0.4, abs=0.02), stopped
    assert nodes.stop("agent") == 0, nodes.output("agent")
    r = json.loads((tmp_path / "agent" / "agent-stats.json").read_text())["robots"][ROBOT]
    assert r["rejected_by_reason"] == {"stale_time": 1} and r["frames_accepted"] == 2
    assert r["watchdog_stops"] == 1
    assert r["final_odometry"]["x"] == pytest.approx(stopped.x, abs=1e-9)


@pytest.mark.parametrize(
    "agent,needle",
    [
        ("", "agent.robot is not set"),
        ('[agent]\nrobot = "qbot1"\nbase = "kobuki"\n', "needs exactly one of agent.device"),
        (
            '[agent]\nrobot = "qbot1"\nbase = "kobuki"\ndevice = "/dev/nonexistent-kobuki"\n',
            (
                "robot qbot1: cannot open the Kobuki on serial /dev/nonexistent-kobuki: "
                "No such file or directory"
            ),
        ),
    ],
)
def test_agent_config_faults_are_one_line_exit_2(tmp_path, agent, needle):
    key = tmp_path / "k.key"
    key.write_text(os.urandom(16).hex())
    port = free_ports(1, socket.SOCK_DGRAM)[0]
    link = f'{{ kind = "udp", port = {port}, key_file = "{key}" }}'
    config = link_config(tmp_path, link, extra=agent)  # the start pose plays no part here
    r = run_module(
        "robot_bridge", "agent", "--config", str(config), "--run-dir", str(tmp_path / "a")
    )
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.startswith("robot-bridge agent: error: ") and needle in r.stderr, r.stderr


def test_agent_port_in_use_exits_2(tmp_path):
    config, udp = agent_config(tmp_path, "sim")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", udp))
        r = run_module("sim_robot.agent", "--config", str(config), "--run-dir", str(tmp_path / "a"))
    assert r.returncode == 2 and r.stderr.startswith(
        f"python -m sim_robot.agent: error: robot {ROBOT}: cannot bind UDP"
    ), r.stderr


@pytest.mark.parametrize(
    "module,base,needle",
    [
        (("robot_bridge", "agent"), "sim", "simulated base's agent is python -m sim_robot.agent"),
        (("sim_robot.agent",), "kobuki", "a Kobuki is robot-bridge agent's"),
    ],
)
def test_each_agent_refuses_the_other_base_in_one_line(tmp_path, module, base, needle):
    config, _ = agent_config(tmp_path, base, emu_port=1 if base == "kobuki" else None)
    r = run_module(*module, "--config", str(config), "--run-dir", str(tmp_path / "a"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and needle in r.stderr, r.stderr
    assert "`$.agent.base`" in r.stderr and not (tmp_path / "a" / "agent-stats.json").exists()
