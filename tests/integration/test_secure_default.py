"""The lab's secure default (issue 11 item 7): ``robot-bridge check`` says whether the secrets
exist; an open peer endpoint, opted into with ``zenoh.open_peer``, warns at start in the launcher
and in the node."""

from __future__ import annotations

import io
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from adp_service.config import load_config
from adp_service.transport import warn_open_peer

from .labkit import Lab, free_ports, write_config

ROOT = Path(__file__).resolve().parents[2]


def check(config: Path, cwd: Path) -> subprocess.CompletedProcess:
    argv = [sys.executable, "-m", "robot_bridge", "check", "--config", str(config), "--time", "0.3"]
    return subprocess.run(argv, capture_output=True, text=True, timeout=60, cwd=cwd)


def secure_config(tmp_path: Path, secrets: Path) -> Path:
    (udp,) = free_ports(1, socket.SOCK_DGRAM)
    key = tmp_path / "qbot1.key"
    key.write_text("ab" * 32)
    cfg = tmp_path / "secure.toml"
    cfg.write_text(
        f'[zenoh]\nmode = "client"\nconnect = ["tls/localhost:7446"]\n'
        f'config_file = "{secrets}/{{node}}.json5"\n[mirror]\nmode = "off"\n'
        f'[[robots]]\nid = "qbot1"\n'
        f'link = {{ host = "127.0.0.1", port = {udp}, key_file = "{key}" }}\n'
    )
    return cfg


def test_check_names_missing_secrets_and_the_command_that_makes_them(tmp_path):
    r = check(ROOT / "deploy" / "lab.toml", tmp_path)  # from a folder with no deploy/zenoh/secrets/
    assert r.returncode == 2
    first = r.stderr.splitlines()[0]
    assert first.startswith("zenoh: secrets missing: deploy/zenoh/secrets/mirror.json5, "), first
    assert "controller.json5" in first, first
    assert "make them with deploy/zenoh/mksecrets.sh" in first, first
    r = check(secure_config(tmp_path, tmp_path / "secrets"), tmp_path)
    assert r.returncode == 2 and "zenoh: secrets missing:" in r.stderr, r.stderr
    assert "sim.json5" in r.stderr, r.stderr


@pytest.mark.skipif(shutil.which("openssl") is None, reason="mksecrets.sh needs openssl")
def test_check_reports_secrets_made_by_mksecrets(tmp_path):
    secrets = tmp_path / "secrets"
    subprocess.run(
        ["bash", str(ROOT / "deploy" / "zenoh" / "mksecrets.sh"), "-d", str(secrets)],
        check=True,
        capture_output=True,
        timeout=60,
        cwd=ROOT,
    )
    cfg = secure_config(tmp_path, secrets)
    r = check(cfg, tmp_path)
    assert r.stdout.startswith(
        f"zenoh: secrets present: {secrets}/sim.json5, "
        f"{secrets}/bridge.json5, "
        f"{secrets}/controller.json5 and the files they name; router files "
        f"in "
        f"{secrets}: server.pem, server.key, users.txt"
    ), r.stdout
    assert "secrets" not in r.stderr  # the robot (nothing listens on its port) is the only fault
    assert r.returncode == 2 and "connection refused" in r.stderr
    (secrets / "ca.pem").unlink()  # a client file naming a CA that is gone
    r = check(cfg, tmp_path)
    assert r.returncode == 2 and "root_ca_certificate" in r.stderr, r.stderr
    assert "mksecrets.sh" in r.stderr, r.stderr


# An address no host has (TEST-NET-1, RFC 5737): not loopback, so the config calls an endpoint on it
# open, and nothing can bind it, so the run that warns ends at the controller's bind, having
# listened on nothing beyond loopback. On UDP, because the launcher's port check binds the TCP
# endpoints it is given before any node starts.
UNASSIGNED = "192.0.2.1"


def open_peer_config(tmp_path: Path) -> tuple[Path, str]:
    """A lab config whose controller listens on ``udp/{UNASSIGNED}:port`` with ``open_peer``."""
    cfg = write_config(tmp_path, mirror="off")
    text = cfg.read_text()
    port = text.split('controller = "tcp/127.0.0.1:')[1].split('"')[0]
    ep = f"udp/{UNASSIGNED}:{port}"
    cfg.write_text(
        text.replace('mode = "peer"\n', 'mode = "peer"\nopen_peer = true\n', 1).replace(
            f'controller = "tcp/127.0.0.1:{port}"', f'controller = "{ep}"'
        )
    )
    return cfg, ep


def test_the_open_peer_warning_names_only_the_endpoints_beyond_loopback(tmp_path):
    cfg = load_config(open_peer_config(tmp_path)[0])
    (ep,) = cfg.zenoh.open_endpoints().values()
    assert cfg.zenoh.open_endpoints() == {"controller": ep}
    out = io.StringIO()
    line = warn_open_peer(cfg, "controller", out)
    assert line == out.getvalue().rstrip("\n")
    assert line.startswith(f"controller: warning: zenoh listens on {ep} (open_peer = true)"), line
    assert warn_open_peer(cfg, "bridge", out) is None  # on loopback
    assert out.getvalue().count("warning") == 1


def test_open_peer_endpoint_warns_at_start(tmp_path):
    cfg, ep = open_peer_config(tmp_path)
    run = tmp_path / "run"
    lab = Lab(cfg, run, duration=1.0)
    try:
        code = lab.wait(60)
    finally:
        lab.close()
    out = lab.output()
    assert (
        f"adp-service: warning: controller listens on {ep} (zenoh.open_peer = true): "
        "anyone on that network can join"
    ) in out, out
    ctl = (run / "controller.stderr.log").read_text()
    assert f"controller: warning: zenoh listens on {ep}" in ctl, ctl
    # ... and then the bind fails: the address is on no interface, so nothing listened beyond
    # loopback (on a host that has it, this fails rather than passing after opening it).
    assert code == 2, out
    assert f"cannot open Zenoh session for controller (listen {ep})" in ctl, ctl
    assert "Cannot assign requested address" in ctl, ctl
    assert "warning" not in (run / "bridge.stderr.log").read_text()  # on loopback: no warning
    assert any(e["kind"] == "open_peer" and e["level"] == "warn" for e in lab.events())
