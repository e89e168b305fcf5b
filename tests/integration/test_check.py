"""``robot-bridge check`` against real robot ends on loopback: healthy links report in a few lines
and exit 0; a closed port, a missing device, a wrong key or a missing subscriber is one line and
exit 2.  Nothing moves."""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
from pathlib import Path

import pytest

from .labkit import (
    LINK_TESTS,
    ROBOT,
    events_of,
    free_ports,
    link_config,
    run_module,
    start_kobuki_emulator,
    start_ros2_peer,
    wait_started,
    write_config,
)


def check(config: Path, *extra: str) -> subprocess.CompletedProcess:
    return run_module("robot_bridge", "check", "--config", str(config), *extra, timeout=60)


def udp_config(tmp_path: Path, port: int | None = None) -> Path:
    port = port or free_ports(1, socket.SOCK_DGRAM)[0]
    return link_config(tmp_path, f'{{ kind = "udp", host = "127.0.0.1", port = {port} }}')


def keyed_run_dir(tmp_path: Path, name: str = "run") -> Path:
    run = tmp_path / name
    (run / "keys").mkdir(parents=True)
    (run / "keys" / f"{ROBOT}.key").write_text(os.urandom(32).hex())
    return run


def test_udp_check_against_the_sim_robot_reports_and_moves_nothing(tmp_path, nodes):
    config = udp_config(tmp_path)
    run = keyed_run_dir(tmp_path)
    nodes.start("sim", config, run_dir=run)
    wait_started(run, "the sim's start")
    r = check(config, "--run-dir", str(run))
    assert r.returncode == 0, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    assert re.match(
        rf"{ROBOT}: udp 127\.0\.0\.1:\d+: reachable, 5/5 replies, rtt p50 [\d.]+ ms "
        rf"\(max [\d.]+ ms\), auth ok$",
        lines[0],
    ), lines
    assert lines[1].startswith(f"{ROBOT}: odometry x=0.000 m y=0.000 m theta=0.000 rad")
    assert "stopped" in lines[1]
    assert lines[-1] == "check: 1 robot(s) healthy" and r.stderr == ""
    # a key that differs: the agent ignores the frames, check says what that may mean
    other = keyed_run_dir(tmp_path, "other")
    r = check(config, "--run-dir", str(other), "--time", "0.5")
    assert r.returncode == 2 and r.stdout == "" and r.stderr.count("\n") == 1
    assert "no reply in 0.5 s" in r.stderr and "key" in r.stderr
    assert nodes.stop("sim") == 0
    sim = json.loads((run / "sim-stats.json").read_text())["robots"][ROBOT]
    assert sim["frames_accepted"] == 5 and sim["rejected_by_reason"] == {"bad_tag": 5}
    assert sim["final_pose"] == {"x": 0.0, "y": 0.0, "theta": 0.0}


def test_udp_check_on_a_closed_port_is_one_line(tmp_path):
    config = udp_config(tmp_path)
    r = check(config, "--run-dir", str(keyed_run_dir(tmp_path)))
    assert r.returncode == 2 and r.stdout == "", r.stdout
    assert r.stderr.count("\n") == 1 and r.stderr.endswith(
        "nothing listens there (connection refused)\n"
    ), r.stderr


def test_udp_check_without_a_key_is_one_line(tmp_path):
    r = check(udp_config(tmp_path))
    assert r.returncode == 2 and r.stderr.count("\n") == 1
    assert r.stderr.startswith(f"robot-bridge check: error: robot {ROBOT}: no key")


def test_kobuki_check_over_tcp_reads_feedback_and_sends_only_zero_speed(tmp_path, nodes):
    (port,) = free_ports(1)
    config = link_config(tmp_path, f'{{ kind = "kobuki", tcp = "127.0.0.1:{port}" }}')
    start_kobuki_emulator(nodes, port, "--x0", "0", "0", "0", "--stats", str(tmp_path / "emu.json"))
    r = check(config)
    assert r.returncode == 0, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    assert re.match(
        rf"{ROBOT}: kobuki tcp 127\.0\.0\.1:{port}: reachable, feedback (4\d|5\d) Hz "
        r"\(period p50 (19|20|21)\.\d ms, max [\d.]+ ms\), \d+ lost, 0 refused, "
        r"zero speed sent$",
        lines[0],
    ), lines
    assert lines[1] == (
        f"{ROBOT}: battery 16.7 V, charger 0, no bumper, cliff, wheel-drop or overcurrent flag"
    )
    assert lines[2].startswith(f"{ROBOT}: encoders ") and lines[-1] == "check: 1 robot(s) healthy"
    assert nodes.stop("emulator") == 0
    emu = json.loads((tmp_path / "emu.json").read_text())
    assert emu["commands"] >= 5 and emu["last_command"] == {"speed_mm_s": 0, "radius_mm": 0}
    assert emu["final_pose"] == {"x": 0.0, "y": 0.0, "theta": 0.0}


def test_kobuki_check_on_a_pty_device(tmp_path, nodes):
    nodes.spawn("emulator", "sim_robot.kobuki_emulator", "--pty")
    nodes.wait_output("emulator", "pty /dev/")
    device = nodes.output("emulator").split("pty ", 1)[1].split()[0]
    config = write_config(
        tmp_path, link=f'{{ kind = "kobuki", device = "{device}" }}', **LINK_TESTS
    )
    r = check(config)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"{ROBOT}: kobuki serial {device}: reachable" in r.stdout, r.stdout + r.stderr


@pytest.mark.parametrize(
    "link,needle",
    [
        (
            '{ kind = "kobuki", tcp = "127.0.0.1:PORT" }',
            ": cannot open the Kobuki on tcp 127.0.0.1:PORT: Connection refused",
        ),
        (
            '{ kind = "kobuki", device = "/dev/nonexistent-kobuki" }',
            ": cannot open the Kobuki on serial /dev/nonexistent-kobuki: No such file or directory",
        ),
    ],
)
def test_kobuki_check_faults_are_one_line(tmp_path, link, needle):
    (port,) = free_ports(1)
    r = check(write_config(tmp_path, link=link.replace("PORT", str(port)), **LINK_TESTS))
    assert (
        r.returncode == 2
        and r.stdout == ""
        and r.stderr == f"{ROBOT}{needle.replace('PORT', str(port))}\n"
    )


def test_kobuki_check_of_a_silent_port_says_no_feedback(tmp_path):
    srv = socket.create_server(
        ("127.0.0.1", 0)
    )  # accepts, never speaks: a bridge with the base off
    try:
        port = srv.getsockname()[1]
        link = f'{{ kind = "kobuki", tcp = "127.0.0.1:{port}" }}'
        r = check(write_config(tmp_path, link=link, **LINK_TESTS), "--time", "0.5")
    finally:
        srv.close()
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no feedback in 0.5 s" in r.stderr, (
        r.stderr
    )


def test_ros2_check_needs_a_subscriber_and_reports_odometry(tmp_path, nodes):
    config = link_config(tmp_path, '{ kind = "ros2", namespace = "/bot1" }')
    r = check(config, "--time", "0.5")
    assert (
        r.returncode == 2
        and r.stderr.count("\n") == 1
        and "nothing subscribes to the command key" in r.stderr
    )
    start_ros2_peer(nodes, config, "--stats", str(tmp_path / "p.json"))
    r = check(config)
    assert r.returncode == 0, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    assert lines[0] == f"{ROBOT}: ros2 bot1/cmd_vel: a subscriber is there (nothing published)"
    assert re.match(
        rf"{ROBOT}: odometry on bot1/odom: \d+ samples \((4\d|5\d) Hz\), x=0.000 m", lines[1]
    ), lines
    assert nodes.stop("peer") == 0
    assert json.loads((tmp_path / "p.json").read_text())["twists"] == 0


def test_ros2_check_against_the_sim_base_on_domain_2_is_healthy(tmp_path, nodes):
    link = '{ kind = "ros2", namespace = "/bot1", key_style = "rmw_zenoh", domain_id = 2 }'
    config = link_config(tmp_path, link)
    start_ros2_peer(nodes, config)
    r = check(config)
    assert r.returncode == 0, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    # the keys of rmw_zenoh's design.md on domain 2, written by hand
    assert lines[0] == (
        f"{ROBOT}: ros2 2/bot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/"
        "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a: "
        "a subscriber is there (nothing published)"
    )
    assert re.match(
        rf"{ROBOT}: odometry on 2/bot1/odom/nav_msgs::msg::dds_::Odometry_/\*: "
        r"\d+ samples \((4\d|5\d) Hz\), x=0.000 m",
        lines[1],
    ), lines
    assert lines[-1] == "check: 1 robot(s) healthy" and r.stderr == ""
    assert nodes.stop("peer") == 0


def test_the_sim_robot_stands_in_for_kobuki_and_ros2_robots(tmp_path, nodes):
    """The sim robot runs the Kobuki emulator for a kobuki robot on link.tcp and the ROS-2-like peer
    for a ros2 robot, each with its mocap feed; check sees both healthy."""
    (kport,) = free_ports(1)
    two = (
        f'[[robots]]\nid = "kb"\nlink = {{ kind = "kobuki", tcp = "127.0.0.1:{kport}" }}\n'
        f'[[robots]]\nid = "r2"\nlink = {{ kind = "ros2", namespace = "/r2" }}\n'
    )
    config = write_config(tmp_path, prefix="kit", robots=(), name="two.toml", extra=two)
    run = nodes.run_dir
    nodes.start("sim", config)
    wait_started(run, "the sim's start")
    start = next(e for e in events_of(run) if e["kind"] == "start")["text"]
    assert f"kb as kobuki emulator on tcp 127.0.0.1:{kport}" in start
    assert "r2 as ros2 peer on r2/cmd_vel" in start
    r = check(config)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.splitlines()[-1] == "check: 2 robot(s) healthy", r.stdout + r.stderr
    assert nodes.stop("sim") == 0, nodes.output("sim")
    sim = json.loads((run / "sim-stats.json").read_text())["robots"]
    assert sim["kb"]["commands"] >= 5 and sim["kb"]["poses_captured"] > 100
    assert sim["r2"]["twists"] == 0 and sim["r2"]["odom_sent"] > 50
