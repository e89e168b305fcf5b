"""Bad configs through the real ``adp-service`` command: one line, exit 2, the field named, nothing made."""

import subprocess
import sys
from pathlib import Path

import pytest


def run_lab(tmp_path: Path, toml: str) -> subprocess.CompletedProcess:
    """Run ``adp-service --config`` on ``toml`` (with run_dir under tmp_path) in a subprocess."""
    cfg = tmp_path / "lab.toml"
    cfg.write_text(f'run_dir = "{tmp_path / "runs"}"\n' + toml)
    return subprocess.run([sys.executable, "-m", "adp_service.cli", "--config", str(cfg), "--duration", "1"],
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)


def assert_one_line(r: subprocess.CompletedProcess, tmp_path: Path, *needles: str) -> str:
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and lines[0].startswith("adp-service: error:"), r.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])
    assert not (tmp_path / "runs").exists(), "a refused config must change nothing"
    return lines[0]


@pytest.mark.parametrize("field, value", [("endpoints", '{ controller = "tcp/127.0.0.1:99999" }'),
                                          ("connect", '["tls/localhost:99999"]')])
def test_endpoint_port_out_of_range(tmp_path, field, value):
    r = run_lab(tmp_path, f"[zenoh]\n{field} = {value}\n")
    assert_one_line(r, tmp_path, f"{field}: port 99999", "1..65535", "$.zenoh")


def test_link_tcp_port_out_of_range(tmp_path):
    r = run_lab(tmp_path, '[[robots]]\nid = "k1"\nlink = { kind = "kobuki", tcp = "127.0.0.1:70000" }\n')
    assert_one_line(r, tmp_path, "tcp: port 70000", "$.robots[0].link")


def test_trajectory_csv_not_utf8(tmp_path):
    csv = tmp_path / "path.csv"
    csv.write_bytes(b"t,x,y\n0,0,0\n1,\xff\xfe,0\n")
    r = run_lab(tmp_path, f'[controller]\ntrajectory = "csv"\ntrajectory_file = "{csv}"\n')
    assert_one_line(r, tmp_path, "trajectory_file", "not UTF-8")


def test_launcher_port_check_is_one_line_whatever_the_port():
    import socket

    from adp_service.launcher import LaunchError, _check_port_free

    with pytest.raises(LaunchError, match="port 99999 is not in 1..65535"):
        _check_port_free("127.0.0.1", 99999, socket.SOCK_STREAM, "zenoh endpoint of controller")
