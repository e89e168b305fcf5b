"""The loop closed through each motion-capture source, with every process real, on loopback.

The sim robot is the plant, but under the prefix ``truth``: its own poses
go to ``truth/robots/qbot1/pose``, which nothing on the real prefix reads.
An emulator follows them and presents them as the real source would (the
NatNet emulator as Motive rigid-body frames, Y up, multicast; the ROS 2
emulator as PoseStamped CDR on the zenoh-bridge-ros2dds key, Z up).  The
mocap node turns them back into poses on ``e2e/robots/qbot1/pose``, and the
controller and the bridge close the loop on the real prefix, driving the
sim robot over its UDP link.  While it runs, the test injects malformed
packets into the source and checks that each was refused and counted.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from .labkit import end, free_ports

DURATION = 15.0


def write_configs(tmp: Path, mocap: str, nodes=("controller", "bridge", "sim", "mirror")) -> tuple[Path, Path, list[str]]:
    """(real config, truth config, Zenoh endpoints): one mesh, two prefixes, one robot link.

    Peers link only to the endpoints they are given, and forward nothing: a
    publisher that listens nowhere (the ROS 2 emulator, like a
    zenoh-bridge-ros2dds that only connects) reaches the mocap node only if
    the mocap node has an endpoint of its own (``nodes`` with ``mocap``).
    """
    tcp = free_ports(len(nodes), socket.SOCK_STREAM)
    (link,) = free_ports(1, socket.SOCK_DGRAM)
    eps = [f"tcp/127.0.0.1:{p}" for p in tcp]
    table = ", ".join(f'{n} = "{ep}"' for n, ep in zip(nodes, eps))
    key = tmp / "qbot1.key"
    key.write_text(os.urandom(32).hex() + "\n")
    robot = (f'[[robots]]\nid = "qbot1"\n'
             f'link = {{ kind = "udp", host = "127.0.0.1", port = {link}, key_file = "{key}" }}\n')
    common = f'run_dir = "{tmp / "runs"}"\n[zenoh]\nmode = "peer"\nendpoints = {{ {table} }}\n[mirror]\nmode = "off"\n'
    real = tmp / "lab.toml"
    real.write_text(f'prefix = "e2e"\n{common}[controller]\nlaw = "adp_fxt"\nrate_check = false\n[sim]\nenabled = false\n{mocap}\n{robot}')
    truth = tmp / "truth.toml"
    truth.write_text(f'prefix = "truth"\n{common}[sim]\nenabled = true\n{robot}')
    return real, truth, eps


class Procs:
    """Child processes of one test, each in its own session; all ended on close."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs = {}

    def start(self, name: str, *argv: str) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "wb")
        self.logs[name] = log
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        p = subprocess.Popen([sys.executable, "-m", *argv], stdout=log, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, env=env, start_new_session=True)
        self.procs[name] = p
        return p

    def output(self, name: str) -> str:
        self.logs[name].flush()
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def stop(self, name: str, timeout: float = 10.0) -> int:
        return end(self.procs[name], timeout)

    def close(self) -> None:
        for name in reversed(list(self.procs)):
            self.stop(name)
        for log in self.logs.values():
            log.close()


def zenoh_peer(endpoints: list[str]):
    import zenoh

    return zenoh.open(zenoh.Config.from_json5(json.dumps({
        "mode": "peer", "scouting": {"multicast": {"enabled": False}},
        "listen": {"endpoints": []}, "connect": {"endpoints": endpoints}})))


def run_loop(tmp: Path, kind: str, emulator: str, inject) -> tuple[dict, dict]:
    """Start the plant, the emulator, the mocap node, the bridge and the controller; inject; return stats."""
    if kind == "natnet":
        cmd, data = free_ports(1, socket.SOCK_DGRAM)[0], free_ports(1, socket.SOCK_DGRAM)[0]
        mocap = (f'[mocap]\nkind = "natnet"\nserver = "127.0.0.1"\nlocal = "127.0.0.1"\n'
                 f'multicast = "239.255.42.99"\ncommand_port = {cmd}\ndata_port = {data}\n')
        real, truth, eps = write_configs(tmp, mocap)
    else:
        mocap = '[mocap]\nkind = "ros2"\ntopic = "vrpn_client_node/{body}/pose"\n'
        real, truth, eps = write_configs(tmp, mocap, ("controller", "bridge", "sim", "mirror", "mocap"))
    run = tmp / "run"
    run.mkdir()
    procs = Procs(tmp)
    try:
        procs.start("sim", "sim_robot", "--config", str(truth), "--run-dir", str(run))
        procs.start("emulator", f"sim_robot.{emulator}", "--config", str(real), "--follow", "truth")
        procs.start("mocap", "adp_service.mocap", "--config", str(real), "--run-dir", str(run))
        procs.start("bridge", "robot_bridge", "--config", str(real), "--run-dir", str(run))
        ctl = procs.start("controller", "adp_service.controller", "--config", str(real), "--run-dir", str(run),
                          "--duration", str(DURATION))
        time.sleep(4.0)  # started, tracking
        injected = inject(real, eps)
        assert ctl.wait(DURATION + 30) == 0, procs.output("controller")
        names = ("bridge", "mocap", "emulator", "sim")
        for name in names:  # all at once: each stops its own part within a second
            procs.procs[name].send_signal(signal.SIGTERM)
        codes = {name: procs.stop(name) for name in names}
        # the plant and the bridge have tests of their own; this one answers for the mocap pieces
        assert codes["mocap"] == 0 and codes["emulator"] == 0, (codes, procs.output("mocap"), procs.output("emulator"))
    finally:
        procs.close()
    ctl_stats = json.loads((run / "controller-stats.json").read_text())
    mocap_stats = json.loads((run / "mocap-stats.json").read_text())
    mocap_stats["_injected"] = injected
    return ctl_stats, mocap_stats


def assert_rejects(mocap: dict) -> None:
    """Every injected packet refused with its reason; at most a stray out-of-order pose besides."""
    injected, rejected = mocap["_injected"], mocap["rejected"]
    assert {k: rejected.get(k, 0) for k in injected} == injected, rejected
    others = {k: v for k, v in rejected.items() if k not in injected}
    assert set(others) <= {"order"} and sum(others.values()) <= 3, rejected


def _frame_header(n: int) -> bytes:
    return struct.pack("<HH", 7, n)


def bad_natnet() -> list[tuple[bytes, str]]:
    """Malformed NAT_FRAMEOFDATA datagrams (NatNet 4.1) and the reason each must be refused with."""
    body = struct.pack("<i", 1) + struct.pack("<ii", 0, 0) * 2 + struct.pack("<ii", 5000, 0)  # 5000 rigid bodies
    return [
        (b"\x07\x00", "truncated"),                                      # no header
        (_frame_header(400) + bytes(20), "size"),                        # header longer than the datagram
        (_frame_header(len(body)) + body, "count"),                      # absurd rigid-body count
        (_frame_header(12) + struct.pack("<iii", 9, 1, 0), "truncated"),  # cut inside the marker sets
    ]


def test_loop_closes_through_natnet_multicast(tmp_path):
    def inject(real, eps):
        from adp_service.config import load_config

        m = load_config(real).mocap
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
        s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        counts: dict[str, int] = {}
        try:
            for _ in range(3):
                for data, reason in bad_natnet():
                    s.sendto(data, (m.multicast, m.data_port))
                    counts[reason] = counts.get(reason, 0) + 1
                time.sleep(0.2)
        finally:
            s.close()
        return counts

    ctl, mocap = run_loop(tmp_path, "natnet", "natnet_emulator", inject)
    r = ctl["robots"]["qbot1"]
    assert r["settle_s"] is not None and r["final_err"] < 0.05, r
    assert mocap["kind"] == "natnet" and mocap["up_axis"] == "y"
    assert_rejects(mocap)
    assert mocap["bodies_published"] > 100 * DURATION and mocap["untracked_skipped"] == 0
    src = mocap["source"]
    assert src["natnet_version"] == "4.1.0.0" and src["time_mode"] == "mid_exposure" and src["clock_resets"] == 0
    assert src["rigid_bodies"] == {"1": "qbot1"}
    assert 0 < mocap["robots"]["qbot1"]["capture_to_publish_ms"]["p50"] < 20


def test_loop_closes_through_ros2_posestamped(tmp_path):
    def inject(real, eps):
        from adp_service.mocap.ros2_pose import encode_pose_stamped

        good = encode_pose_stamped(time.time(), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        bad = [(good[:40], "truncated"), (good[:3], "truncated"), (b"\x00\x07\x00\x00" + good[4:], "encoding")]
        counts: dict[str, int] = {}
        with zenoh_peer(eps[-1:]) as z:  # the mocap node's endpoint
            time.sleep(1.0)  # let the declarations reach the mocap node
            for _ in range(3):
                for data, reason in bad:
                    z.put("vrpn_client_node/qbot1/pose", data)
                    counts[reason] = counts.get(reason, 0) + 1
                time.sleep(0.2)
            time.sleep(0.5)
        return counts

    ctl, mocap = run_loop(tmp_path, "ros2", "ros2_pose_emulator", inject)
    r = ctl["robots"]["qbot1"]
    assert r["settle_s"] is not None and r["final_err"] < 0.05, r
    assert mocap["kind"] == "ros2" and mocap["up_axis"] == "z"
    assert_rejects(mocap)
    assert mocap["bodies_published"] > 100 * DURATION
    assert mocap["counters"]["vrpn_client_node/qbot1/pose"]["rejected"] == sum(mocap["_injected"].values())
