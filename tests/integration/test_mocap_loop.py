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
With three robots (frames on) the plant is the sim fleet, the NatNet emulator
turns each of its PoseFrames into one NatNet frame, and the fleet controller
steps on the mocap node's PoseFrames.
"""

from __future__ import annotations

import json
import os
import socket
import struct
import time
from pathlib import Path

from adp_service.config import load_config

from .labkit import NODES, Nodes, free_ports, free_udp_run, open_peer, write_config, write_key

DURATION = 15.0


def write_configs(tmp: Path, mocap: str, nodes=NODES) -> tuple[Path, Path, list[str]]:
    """(real config, truth config, Zenoh endpoints): one mesh, two prefixes, one robot link.

    Peers link only to the endpoints they are given, and forward nothing: a
    publisher that listens nowhere (the ROS 2 emulator, like a
    zenoh-bridge-ros2dds that only connects) reaches the mocap node only if
    the mocap node has an endpoint of its own (``nodes`` with ``mocap``).
    """
    (port,) = free_ports(1, socket.SOCK_DGRAM)
    key = tmp / "qbot1.key"
    key.write_text(os.urandom(32).hex() + "\n")
    link = f'{{ kind = "udp", host = "127.0.0.1", port = {port}, key_file = "{key}" }}'
    both = dict(mirror="off", link=link)  # the one robot link, no mirror
    real = write_config(
        tmp,
        extra=mocap,
        controller="rate_check = false",
        sim="enabled = false",
        nodes=nodes,
        **both,
    )
    eps = load_config(real).zenoh.endpoints
    truth = write_config(
        tmp,
        law=None,
        prefix="truth",
        sim="enabled = true",
        endpoints=eps,
        name="truth.toml",
        **both,
    )
    return real, truth, list(eps.values())


def run_loop(tmp: Path, kind: str, emulator: str, inject) -> tuple[dict, dict]:
    """Start the plant, the emulator, the mocap node, the bridge and the controller; inject; return
    stats."""
    if kind == "natnet":
        cmd, data = free_ports(1, socket.SOCK_DGRAM)[0], free_ports(1, socket.SOCK_DGRAM)[0]
        mocap = (
            f'[mocap]\nkind = "natnet"\nserver = "127.0.0.1"\nlocal = "127.0.0.1"\n'
            f'multicast = "239.255.42.99"\ncommand_port = {cmd}\ndata_port = {data}\n'
        )
        real, truth, eps = write_configs(tmp, mocap)
    else:
        mocap = '[mocap]\nkind = "ros2"\ntopic = "vrpn_client_node/{body}/pose"\n'
        real, truth, eps = write_configs(
            tmp, mocap, ("controller", "bridge", "sim", "mirror", "mocap")
        )
    with Nodes(tmp / "run", logs=tmp) as nodes:
        return run_lab(nodes, real, truth, emulator, lambda: inject(real, eps))


def run_lab(nodes: Nodes, real: Path, truth: Path, emulator: str, inject) -> tuple[dict, dict]:
    """In ``nodes``: the plant on ``truth``, the emulator following it, the mocap node, the bridge
    and the controller on ``real``; ``inject()`` while they track; the stats of the controller
    and of the mocap node (with ``_injected``: what ``inject`` returned)."""
    run = nodes.run_dir
    nodes.start("sim", truth)
    nodes.spawn("emulator", f"sim_robot.{emulator}", "--config", str(real), "--follow", "truth")
    nodes.start("mocap", real)
    nodes.start("bridge", real)
    ctl = nodes.start("controller", real, "--duration", str(DURATION))
    time.sleep(4.0)  # started, tracking
    injected = inject()
    assert ctl.wait(DURATION + 30) == 0, nodes.output("controller")
    # all at once: each stops its own part within a second
    codes = nodes.stop_all(("bridge", "mocap", "emulator", "sim"))
    # the plant and the bridge have tests of their own; this one answers for the mocap pieces
    assert codes["mocap"] == 0 and codes["emulator"] == 0, (
        codes,
        nodes.output("mocap"),
        nodes.output("emulator"),
    )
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


def assert_loop_closed(ctl: dict, mocap: dict, kind: str, up_axis: str) -> None:
    """The controller settled on the poses of a mocap node of ``kind`` (axes ``up_axis`` up), which
    refused every injected packet (:func:`assert_rejects`)."""
    r = ctl["robots"]["qbot1"]
    assert r["settle_s"] is not None and r["final_err"] < 0.05, r
    assert mocap["kind"] == kind and mocap["up_axis"] == up_axis
    assert_rejects(mocap)


def _frame_header(n: int) -> bytes:
    return struct.pack("<HH", 7, n)


def bad_natnet() -> list[tuple[bytes, str]]:
    """Malformed NAT_FRAMEOFDATA datagrams (NatNet 4.1) and the reason each must be refused with."""
    body = (
        struct.pack("<i", 1) + struct.pack("<ii", 0, 0) * 2 + struct.pack("<ii", 5000, 0)
    )  # 5000 rigid bodies
    return [
        (b"\x07\x00", "truncated"),  # no header
        (_frame_header(400) + bytes(20), "size"),  # header longer than the datagram
        (_frame_header(len(body)) + body, "count"),  # absurd rigid-body count
        (
            _frame_header(12) + struct.pack("<iii", 9, 1, 0),
            "truncated",
        ),  # cut inside the marker sets
    ]


def test_loop_closes_through_natnet_multicast(tmp_path):
    ctl, mocap = run_loop(
        tmp_path, "natnet", "natnet_emulator", lambda real, eps: multicast_garbage(real)
    )
    assert_loop_closed(ctl, mocap, "natnet", "y")
    assert mocap["bodies_published"] > 100 * DURATION and mocap["untracked_skipped"] == 0
    src = mocap["source"]
    assert (
        src["natnet_version"] == "4.1.0.0"
        and src["time_mode"] == "mid_exposure"
        and src["clock_resets"] == 0
    )
    assert src["rigid_bodies"] == {"1": "qbot1"}
    assert 0 < mocap["robots"]["qbot1"]["capture_to_publish_ms"]["p50"] < 20


def ros2_garbage(endpoint: str, key: str) -> dict[str, int]:
    """Undecodable PoseStamped samples, three times, on ``key`` through the mocap node's
    ``endpoint``; the count of each reason sent."""
    from adp_service.mocap.ros2_pose import encode_pose_stamped

    good = encode_pose_stamped(time.time(), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
    bad = [
        (good[:40], "truncated"),
        (good[:3], "truncated"),
        (b"\x00\x07\x00\x00" + good[4:], "encoding"),
    ]
    counts: dict[str, int] = {}
    with open_peer([endpoint]) as z:
        time.sleep(1.0)  # let the declarations reach the mocap node
        for _ in range(3):
            for data, reason in bad:
                z.put(key, data)
                counts[reason] = counts.get(reason, 0) + 1
            time.sleep(0.2)
        time.sleep(0.5)
    return counts


def test_loop_closes_through_ros2_posestamped(tmp_path):
    def inject(real, eps):
        return ros2_garbage(eps[-1], "vrpn_client_node/qbot1/pose")  # the mocap node's endpoint

    ctl, mocap = run_loop(tmp_path, "ros2", "ros2_pose_emulator", inject)
    assert_loop_closed(ctl, mocap, "ros2", "z")
    assert mocap["bodies_published"] > 100 * DURATION
    assert mocap["counters"]["vrpn_client_node/qbot1/pose"]["rejected"] == sum(
        mocap["_injected"].values()
    )


def multicast_garbage(real: Path) -> dict[str, int]:
    """:func:`bad_natnet`'s datagrams, three times, to the config's NatNet multicast group; the
    count of each reason sent."""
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


N_FLEET = 3
FLEET_NODES = NODES + ("mocap",)  # the mocap node listens too (the ROS 2 emulator only connects)


def fleet_configs(tmp: Path, nodes: Nodes, mocap: str) -> tuple[Path, Path]:
    """(real config, truth config) of a three-robot fleet (fleet.frames auto: on): the real one
    with ``mocap`` and no sim, the truth one with the sim fleet on the same links and mesh; the
    link keys written in the run folder."""
    port = free_udp_run(N_FLEET)
    fleet = (
        f"[fleet]\ncount = {N_FLEET}\nspacing = 3.0\n"
        f'link = {{ kind = "udp", host = "127.0.0.1", port = {port} }}\n'
        "limits = { v_max = 0.7, w_max = 3.14159, wheel_max = 20.0 }\n"
    )
    common = dict(robots=(), mirror="off", nodes=FLEET_NODES)
    real = write_config(
        tmp, extra=mocap + fleet, controller="rate_check = false", sim="enabled = false", **common
    )
    cfg = load_config(real)
    truth = write_config(
        tmp,
        extra=fleet,
        law=None,
        prefix="truth",
        sim="enabled = true",
        endpoints=cfg.zenoh.endpoints,
        name="truth.toml",
        **common,
    )
    assert cfg.use_frames() and not cfg.per_robot_keys() and len(cfg.robots) == N_FLEET
    for r in cfg.robots:
        write_key(nodes.run_dir, r.id)
    return real, truth


def assert_fleet_on_frames(real: Path, ctl: dict, mocap: dict) -> None:
    """Every robot of the fleet settled on the mocap node's frames, valid in nearly all of
    them; no per-robot Pose went out; the injected packets were refused."""
    cfg = load_config(real)
    for r in cfg.robots:  # each settles on its own offset trajectory, as one robot does
        s = ctl["robots"][r.id]
        assert s["settle_s"] is not None and s["final_err"] < 0.05, (r.id, s)
    assert ctl["frames"] > 50 * DURATION, ctl["frames"]
    assert_rejects(mocap)
    fo = mocap["frames_out"]
    assert fo["published"] > 50 * DURATION and mocap["bodies_published"] == 0
    assert all(fo["valid"][r.id] > 0.9 * fo["published"] for r in cfg.robots), fo


def test_fleet_controller_on_frames_through_natnet(tmp_path, nodes):
    """Three robots, frames on: the sim fleet under the prefix ``truth`` is the plant, the NatNet
    emulator presents each of its PoseFrames as one NatNet frame of three rigid bodies, and the
    mocap node turns each back into one PoseFrame on the real prefix; the fleet controller steps
    all three on it and the bridge drives them with CommandFrames.  Every robot settles; no
    per-robot Pose is published; bad packets are refused and counted."""
    cmd, data = free_ports(2, socket.SOCK_DGRAM)
    mocap = (
        f'[mocap]\nkind = "natnet"\nserver = "127.0.0.1"\nlocal = "127.0.0.1"\n'
        f'multicast = "239.255.42.99"\ncommand_port = {cmd}\ndata_port = {data}\n'
    )
    real, truth = fleet_configs(tmp_path, nodes, mocap)
    ctl, st = run_lab(nodes, real, truth, "natnet_emulator", lambda: multicast_garbage(real))
    assert_fleet_on_frames(real, ctl, st)
    assert st["kind"] == "natnet" and st["up_axis"] == "y"
    assert st["source"]["rigid_bodies"] == {"1": "bot001", "2": "bot002", "3": "bot003"}


def test_fleet_controller_on_frames_assembled_from_ros2_topics(tmp_path, nodes):
    """The same fleet through the ROS 2 source: the emulator publishes each body of the sim's
    PoseFrames on its own PoseStamped topic, and the mocap node assembles them back into frames
    at controller.rate_hz; every robot settles."""
    real, truth = fleet_configs(tmp_path, nodes, '[mocap]\nkind = "ros2"\n')
    ep = load_config(real).zenoh.endpoints["mocap"]
    key = "vrpn_client_node/bot002/pose"
    ctl, st = run_lab(nodes, real, truth, "ros2_pose_emulator", lambda: ros2_garbage(ep, key))
    assert_fleet_on_frames(real, ctl, st)
    assert st["kind"] == "ros2" and st["up_axis"] == "z"
    assert st["counters"][key]["rejected"] == sum(st["_injected"].values())
