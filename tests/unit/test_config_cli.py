"""Bad configs through the real ``adp-service`` command: one line, exit 2, the field named,
nothing made."""

import socket
import subprocess
import sys
from pathlib import Path

import pytest

from ..integration.labkit import free_ports


def run_lab(tmp_path: Path, toml: str) -> subprocess.CompletedProcess:
    """Run ``adp-service --config`` on ``toml`` (with run_dir under tmp_path) in a subprocess.

    Unless ``toml`` sets ``[zenoh]``, the nodes get free loopback ports: a config that gets past
    its own check must not meet the embedded default's fixed ports taken by another run."""
    cfg = tmp_path / "lab.toml"
    if "[zenoh]" not in toml:
        ports = free_ports(4)
        eps = ", ".join(
            f'{n} = "tcp/127.0.0.1:{p}"'
            for n, p in zip(("controller", "bridge", "sim", "mirror"), ports)
        )
        toml += f"[zenoh]\nendpoints = {{ {eps} }}\n"
    cfg.write_text(f'run_dir = "{tmp_path / "runs"}"\n' + toml)
    argv = [sys.executable, "-m", "adp_service.cli", "--config", str(cfg), "--duration", "1"]
    return subprocess.run(argv, capture_output=True, text=True, timeout=60, cwd=tmp_path)


def assert_one_line(r: subprocess.CompletedProcess, tmp_path: Path, *needles: str) -> str:
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and lines[0].startswith("adp-service: error:"), r.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])
    assert not (tmp_path / "runs").exists(), "a refused config must change nothing"
    return lines[0]


@pytest.mark.parametrize(
    "field, value",
    [
        ("endpoints", '{ controller = "tcp/127.0.0.1:99999" }'),
        ("connect", '["tls/localhost:99999"]'),
    ],
)
def test_endpoint_port_out_of_range(tmp_path, field, value):
    r = run_lab(tmp_path, f"[zenoh]\n{field} = {value}\n")
    assert_one_line(r, tmp_path, f"{field}: port 99999", "1..65535", "$.zenoh")


def test_link_tcp_port_out_of_range(tmp_path):
    r = run_lab(
        tmp_path, '[[robots]]\nid = "k1"\nlink = { kind = "kobuki", tcp = "127.0.0.1:70000" }\n'
    )
    assert_one_line(r, tmp_path, "tcp: port 70000", "$.robots[0].link")


def test_trajectory_csv_not_utf8(tmp_path):
    csv = tmp_path / "path.csv"
    csv.write_bytes(b"t,x,y\n0,0,0\n1,\xff\xfe,0\n")
    r = run_lab(tmp_path, f'[controller]\ntrajectory = "csv"\ntrajectory_file = "{csv}"\n')
    assert_one_line(r, tmp_path, "trajectory_file", "not UTF-8")


def test_launcher_port_check_is_one_line_whatever_the_port():

    from adp_service.launcher import LaunchError, _check_port_free

    with pytest.raises(LaunchError, match="port 99999 is not in 1..65535"):
        _check_port_free("127.0.0.1", 99999, socket.SOCK_STREAM, "zenoh endpoint of controller")


# Item 5 of issue 11: legal but absurd values are refused with the field named.
ABSURD = [
    ("[controller]\nrate_hz = 1e-300\n", "$.controller.rate_hz"),
    ("[controller]\nrate_hz = 1e6\n", "$.controller.rate_hz"),
    ("[controller]\npose_timeout = 1e-9\n", "$.controller.pose_timeout"),
    ("[controller]\nmax_pose_age = 1e9\n", "$.controller.max_pose_age"),
    ("[controller]\ncheckpoint_interval = 1e-6\n", "$.controller.checkpoint_interval"),
    ("[controller]\nduration = 1e12\n", "$.controller.duration"),
    ("[sim]\nphysics_rate_hz = 1e6\n", "$.sim.physics_rate_hz"),
    ("[sim]\nmocap_rate_hz = 1e-3\n", "$.sim.mocap_rate_hz"),
    ("[sim]\ncmd_timeout = 1e-9\n", "$.sim.cmd_timeout"),
    ("[sim]\nlatency = 100.0\n", "$.sim.latency"),
    ("[sim]\nnoise = [1e300, 0, 0]\n", "$.sim.noise[0]"),
    ("[sim]\ndisturbance = [0, 1e300]\n", "$.sim.disturbance[1]"),
    ("[bridge]\ncmd_timeout = 1e-9\n", "$.bridge.cmd_timeout"),
    ("[bridge]\nsend_rate_hz = 1e9\n", "$.bridge.send_rate_hz"),
    ("[bridge]\nreply_timeout = 1e9\n", "$.bridge.reply_timeout"),
    ("[bridge]\nkeepalive_hz = 1e-300\n", "$.bridge.keepalive_hz"),
    ("[agent]\ncmd_timeout = 1e-9\n", "$.agent.cmd_timeout"),
    ('[[robots]]\nid = "r1"\nx0 = [1e300, 0.0, 0.0]\n', "$.robots[0].x0[0]"),
    ('[[robots]]\nid = "r1"\nx0 = [0.0, 0.0, 1e300]\n', "$.robots[0].x0[2]"),
]


@pytest.mark.parametrize("toml, where", ABSURD, ids=[w for _, w in ABSURD])
def test_absurd_values_refused(tmp_path, toml, where):
    assert_one_line(run_lab(tmp_path, toml), tmp_path, where)


@pytest.mark.parametrize(
    "rows, needle",
    [
        ("0,0,0\n1,1e300,0\n", "line 3: x = 1e+300"),
        ("0,0,0\n1,0,-5000\n", "line 3: y = -5000"),
        ("0,0,0\n1e12,1,0\n", "line 3: t = 1e+12"),
        ("0,0,0\n0.000001,1,0\n", "line 3: the path needs v"),
    ],
    ids=["x", "y", "t", "derived-v"],
)
def test_absurd_trajectory_csv_refused(tmp_path, rows, needle):
    csv = tmp_path / "path.csv"
    csv.write_text("t,x,y\n" + rows)
    r = run_lab(tmp_path, f'[controller]\ntrajectory = "csv"\ntrajectory_file = "{csv}"\n')
    assert_one_line(r, tmp_path, "trajectory_file", needle)


# Issue 12 item 3, config part: a link has the fields of its kind only.
@pytest.mark.parametrize(
    "link, needle",
    [
        (
            '{ kind = "udp", device = "/dev/ttyUSB0" }',
            "`device` is a field of a kobuki link, not of a udp link",
        ),
        (
            '{ port = 9101, topic = "cmd_vel" }',
            "`topic` is a field of a ros2 link, not of a udp link",
        ),
        (
            '{ kind = "ros2", host = "10.0.0.1" }',
            "`host` is a field of a udp link, not of a ros2 link",
        ),
        (
            '{ kind = "kobuki", tcp = "127.0.0.1:9200", key_file = "k" }',
            "`key_file` is a field of a udp link",
        ),
        ('{ kind = "serial" }', "$.robots[0].link.kind"),
    ],
    ids=["udp-device", "default-udp-topic", "ros2-host", "kobuki-key_file", "unknown-kind"],
)
def test_link_field_of_another_kind_refused(tmp_path, link, needle):
    r = run_lab(tmp_path, f'[[robots]]\nid = "r1"\nlink = {link}\n')
    assert_one_line(r, tmp_path, needle, "$.robots[0].link")


def test_open_peer_endpoint_needs_the_explicit_field(tmp_path):
    r = run_lab(tmp_path, '[zenoh]\nendpoints = { controller = "tcp/0.0.0.0:7447" }\n')
    assert_one_line(
        r, tmp_path, "controller listens on tcp/0.0.0.0:7447", "open_peer = true", "$.zenoh"
    )
