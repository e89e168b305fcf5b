"""``python -m adp_service.mocap`` as a real process against the NatNet emulator, on loopback.

The emulator runs in the test (unicast, NatNet 3.1) so the test decides
every frame: tracked, untracked, tilted, a body of no robot, garbage.  A
Zenoh peer in the test receives the poses.  Also: one-line errors with
exit code 2, and the ``--check`` mode against the emulator's own command.
"""

from __future__ import annotations

import json
import math
import socket
import time
from pathlib import Path

import pytest

from adp_service.messages import Pose, PoseFrame
from adp_service.mocap import natnet as nn
from adp_service.mocap.frames import body_quaternion, world_position
from sim_robot.natnet_emulator import NatNetEmulator

from .labkit import NODES, Watcher, free_ports, record, run_module, wait_for, write_config


def config(
    tmp: Path, mocap: str, robots: str = '[[robots]]\nid = "qbot1"\n', frames: str = "off"
) -> tuple[Path, str]:
    """A config whose mocap node listens on its own endpoint (returned), so the test's peer can
    reach it; ``frames``: ``fleet.frames`` (off: the per-robot keys these tests watch)."""
    names = NODES + ("mocap",)
    eps = {n: f"tcp/127.0.0.1:{p}" for n, p in zip(names, free_ports(5, socket.SOCK_STREAM))}
    path = write_config(
        tmp,
        prefix="mnode",
        law=None,
        mirror=None,
        endpoints=eps,
        sim="enabled = false",
        robots=(),
        extra=f"{mocap}\n{robots}",
        frames=frames,
    )
    return path, eps["mocap"]


def rb(rid, x, y, theta, tracked=True):
    return nn.RigidBody(
        rid, *world_position(x, y, "y", 0.08), *body_quaternion(theta, "y"), tracked=tracked
    )


def test_unicast_node_publishes_skips_and_refuses(tmp_path, nodes):
    (cmd,) = free_ports(1, socket.SOCK_DGRAM)
    with NatNetEmulator([(3, "qbot1"), (5, "wand")], command_port=cmd, version=(3, 1)) as emu:
        path, ep = config(
            tmp_path,
            f'[mocap]\nkind = "natnet"\nserver = "127.0.0.1"\nlocal = "127.0.0.1"\n'
            f'multicast = ""\ncommand_port = {cmd}\n',
            (
                '[[robots]]\nid = "qbot1"\n[[robots]]\nid = "qbot2"\nmocap_body = "9"\n'
                "link = { port = 9101 }\n"
            ),
        )
        run = nodes.run_dir
        nodes.start("mocap", path)
        w = Watcher(path, prefix="mnode", connect=[ep])
        poses = record(w, "mnode/robots/*/pose", Pose)
        try:
            wait_for(
                lambda: emu.clients and emu.stats["modeldef_requests"],
                20,
                "the node never connected",
            )
            w.wait_for_node("mocap", timeout=10)
            time.sleep(0.3)  # the model definitions are on their way back
            sent = []
            for i in range(100):
                cap = time.time() - 0.003  # captured 3 ms before it is sent
                emu.send_frame([rb(3, 0.5 + 0.001 * i, -0.25, 1.0), rb(5, 0, 0, 0)], cap)
                sent.append(cap)
                time.sleep(0.01)
            for _ in range(20):
                emu.send_frame([rb(3, 0, 0, 0, tracked=False)])
                time.sleep(0.005)
            tilted = (
                0.0,
                0.0,
                math.sin(math.radians(40)),
                math.cos(math.radians(40)),
            )  # nose 80° up
            for _ in range(10):
                emu.send_frame([nn.RigidBody(3, 0, 0, 0, *tilted)])
                time.sleep(0.005)
            emu.send_raw(struct_frame_cut())
            wait_for(lambda: emu.stats["keepalives"] > 5, 5, "no keep-alives")
            time.sleep(0.3)
            assert nodes.stop("mocap") == 0, nodes.output("mocap")
        finally:
            w.close()
            nodes.stop("mocap")
    got = [p for _, p in poses.all() if p.robot == "qbot1"]
    assert len(got) == 100, len(got)
    assert [p.seq for p in got] == list(range(1, 101))
    for i, (p, cap) in enumerate(zip(got, sent)):
        assert (p.x, p.y, p.theta) == pytest.approx((0.5 + 0.001 * i, -0.25, 1.0), abs=1e-5)
        assert abs(p.capture_time - cap) < 0.002, (
            i,
            p.capture_time - cap,
        )  # the host clock mapped back
        assert p.stamp >= p.capture_time
    st = json.loads((run / "mocap-stats.json").read_text())
    assert st["exit"] == "ok" and st["frames"] == 130
    assert (
        st["bodies_published"] == 100
        and st["untracked_skipped"] == 20
        and st["unmatched_bodies"] == 100
    )
    assert st["rejected"] == {"tilt": 10, "truncated": 1}
    assert st["robots"]["qbot2"]["published"] == 0
    src = st["source"]
    assert (
        src["natnet_version"] == "3.1.0.0"
        and src["mode"] == "unicast"
        and src["time_mode"] == "mid_exposure"
    )
    assert src["rigid_bodies"] == {"3": "qbot1", "5": "wand"} and src["keepalives_sent"] > 5
    events = [json.loads(ln) for ln in (run / "events.jsonl").read_text().splitlines()]
    texts = [e["text"] for e in events if e["node"] == "mocap"]
    assert any("qbot2 (rigid body 9)" in t and "mocap_body" in t for t in texts)
    assert any("tracking lost" in t for t in texts) and any("NatNet 3.1.0.0" in t for t in texts)


def test_multi_body_stream_gives_frames_whose_columns_are_the_poses(tmp_path, nodes):
    """Frames and per-robot keys both on: one PoseFrame per NatNet frame, its columns the same
    numbers as the per-body Poses; a lost body is invalid while the others stay valid; bad
    packets are refused and counted as on the per-body path."""
    (cmd,) = free_ports(1, socket.SOCK_DGRAM)
    ids = ("qbot1", "qbot2", "qbot3")
    bodies = [(1, "qbot1"), (2, "qbot2"), (3, "qbot3")]
    with NatNetEmulator(bodies, command_port=cmd, version=(3, 1)) as emu:
        path, ep = config(
            tmp_path,
            f'[mocap]\nkind = "natnet"\nserver = "127.0.0.1"\nlocal = "127.0.0.1"\n'
            f'multicast = ""\ncommand_port = {cmd}\n',
            "".join(
                f'[[robots]]\nid = "{r}"\nlink = {{ port = {9100 + i} }}\n'
                for i, r in enumerate(ids)
            ),
            frames="on",
        )
        path.write_text(path.read_text().replace("[fleet]\n", '[fleet]\nper_robot_keys = "on"\n'))
        run = nodes.run_dir
        nodes.start("mocap", path)
        w = Watcher(path, prefix="mnode", connect=[ep])
        poses = record(w, "mnode/robots/*/pose", Pose)
        frames = record(w, "mnode/mocap/frame", PoseFrame)
        try:
            wait_for(lambda: emu.clients, 20, "the node never connected")
            w.wait_for_node("mocap", timeout=10)
            time.sleep(0.3)
            for i in range(60):
                lost = 20 <= i < 30  # qbot2 untracked for 10 frames
                emu.send_frame(
                    [
                        rb(1, 0.5 + 0.001 * i, -0.25, 1.0),
                        rb(2, 1.5, 0.25 + 0.002 * i, -2.0, tracked=not lost),
                        rb(3, -0.5, 0.75, 0.5 + 0.01 * i),
                    ],
                    time.time() - 0.003,
                )
                time.sleep(0.01)
            emu.send_raw(struct_frame_cut())
            emu.send_raw(b"\x07\x00")
            time.sleep(0.5)
            assert nodes.stop("mocap") == 0, nodes.output("mocap")
        finally:
            w.close()
            nodes.stop("mocap")
    got = [f for _, f in frames.all()]
    assert len(got) == 60, len(got)
    assert [f.seq for f in got] == list(range(1, 61)) and all(f.robot == "mocap" for f in got)
    numbers = [f.frame for f in got]
    assert numbers == list(range(numbers[0], numbers[0] + 60))  # the NatNet frame numbers
    by_capture = {}
    for _, p in poses.all():
        by_capture.setdefault(p.capture_time, {})[p.robot] = p
    for i, f in enumerate(got):
        assert f.ids == list(ids)
        lost = 20 <= i < 30
        assert f.valid == [True, not lost, True], (i, f.valid)
        per_body = by_capture[f.capture_time]  # the same capture time as the per-body path
        assert set(per_body) == ({"qbot1", "qbot3"} if lost else set(ids))
        for j, r in enumerate(ids):
            if r in per_body:
                p = per_body[r]
                assert (f.x[j], f.y[j], f.theta[j]) == (p.x, p.y, p.theta)
        if lost:  # the last coordinates it had
            assert f.y[1] == pytest.approx(0.25 + 0.002 * 19, abs=1e-5)
    st = json.loads((run / "mocap-stats.json").read_text())
    assert st["frames"] == 60 and st["bodies_published"] == 170
    assert st["untracked_skipped"] == 10 and st["rejected"] == {"truncated": 2}
    fo = st["frames_out"]
    assert fo["published"] == 60 and fo["valid"] == {"qbot1": 60, "qbot2": 50, "qbot3": 60}
    assert st["counters"]["natnet/127.0.0.1:" + str(cmd)]["rejected"] == 2


def test_ros2_topics_are_assembled_into_frames_at_the_frame_rate(tmp_path, nodes):
    """One PoseStamped topic per body, frames only: PoseFrames at ``mocap.frame_rate_hz`` with
    the latest pose of each body; a body whose topic falls silent is invalid in every later frame
    while the others stay valid; undecodable samples are refused and counted per key."""
    from adp_service.mocap.ros2_pose import encode_pose_stamped
    from sim_robot.ros2_pose_emulator import Ros2Emulator

    ids = ("qbot1", "qbot2", "qbot3")
    path, ep = config(
        tmp_path,
        '[mocap]\nkind = "ros2"\ntopic = "vrpn_client_node/{body}/pose"\nframe_rate_hz = 50.0\n',
        "".join(
            f'[[robots]]\nid = "{r}"\nlink = {{ port = {9100 + i} }}\n' for i, r in enumerate(ids)
        ),
        frames="on",
    )
    run = nodes.run_dir
    nodes.start("mocap", path)
    w = Watcher(path, prefix="mnode", connect=[ep])
    frames = record(w, "mnode/mocap/frame", PoseFrame)
    poses = record(w, "mnode/robots/*/pose", Pose)
    keys = {r: f"vrpn_client_node/{r}/pose" for r in ids}
    t0 = time.time()
    silent_from = None
    try:
        w.wait_for_node("mocap", timeout=20)
        emu = Ros2Emulator(w.session, keys)
        time.sleep(1.0)  # the subscribers' declarations reach this peer
        start = time.time()
        while time.time() - start < 3.0:
            cap = time.time() - 0.002
            for j, r in enumerate(ids):
                if r == "qbot2" and cap - start > 1.5:
                    silent_from = silent_from or cap
                    continue
                # x tells the capture time back; y and theta which body it is
                emu.publish(r, 0.1 * (cap - t0), float(j), 0.1 * j, cap)
            time.sleep(0.01)
        good = encode_pose_stamped(time.time(), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        for _ in range(3):
            emu.put_raw("qbot1", good[:40])
        time.sleep(0.5)
        assert nodes.stop("mocap") == 0, nodes.output("mocap")
    finally:
        w.close()
        nodes.stop("mocap")
    assert not poses.all()  # per-robot keys off for three robots
    got = [f for _, f in frames.all()]
    # one frame per complete capture (the emulator's ~100 Hz, held to at most twice the 50 Hz
    # frame rate), then 50 Hz of overdue frames once qbot2 is silent: at least half of 50 Hz
    # under any load, never more than twice it
    assert 75 <= len(got) <= 3.5 * 2 * 50 + 5, len(got)
    caps = [f.capture_time for f in got]
    assert all(b > a for a, b in zip(caps, caps[1:]))
    after = 0
    for f in got:
        assert f.ids == list(ids)
        for j in range(3):
            if f.valid[j]:
                stamp = f.x[j] / 0.1 + t0  # the capture time of the pose it holds
                assert f.y[j] == float(j) and f.theta[j] == pytest.approx(0.1 * j)
                assert f.capture_time - 0.2 - 1e-3 <= stamp <= f.capture_time + 1e-3
        if f.capture_time > silent_from + 0.25:
            after += 1
            assert not f.valid[1], f  # nothing new from qbot2, or older than pose_timeout
    assert after >= 20, after
    later = [f for f in got if f.capture_time > silent_from + 0.25]
    assert sum(f.valid[0] and f.valid[2] for f in later) >= 0.5 * len(later)
    st = json.loads((run / "mocap-stats.json").read_text())
    fo = st["frames_out"]
    assert fo["published"] == len(got) and fo["valid"]["qbot2"] < fo["valid"]["qbot1"]
    assert st["rejected"] == {"truncated": 3}
    assert st["counters"][keys["qbot1"]]["rejected"] == 3
    assert st["source"]["keys"] == keys


def struct_frame_cut() -> bytes:
    good = nn.encode_frame(nn.Frame(1, (rb(3, 0, 0, 0),), 0.0), (3, 1))
    return good[:2] + (len(good) - 14).to_bytes(2, "little") + good[4:-10]


def run_node(*args, timeout=60):
    return run_module("adp_service.mocap", *args, timeout=timeout)


@pytest.mark.parametrize(
    "mocap, robots, needle",
    [
        ("", '[[robots]]\nid = "qbot1"\n', "mocap.kind is 'none'"),
        (
            '[mocap]\nkind = "natnet"\nmulticast = "10.1.2.3"\n',
            '[[robots]]\nid = "qbot1"\n',
            "not an IPv4 multicast group",
        ),
        (
            '[mocap]\nkind = "natnet"\nlocal = "192.0.2.1"\n',
            '[[robots]]\nid = "qbot1"\n',
            "cannot bind the NatNet command socket on 192.0.2.1",
        ),
        (
            '[mocap]\nkind = "natnet"\n',
            (
                '[[robots]]\nid = "a"\nmocap_body = "x"\n[[robots]]\nid = "b"\nmocap_body = "x"\n'
                "link = { port = 9101 }\n"
            ),
            "both track mocap body 'x'",
        ),
        (
            '[mocap]\nkind = "ros2"\ntopic = "mocap/pose"\n',
            '[[robots]]\nid = "a"\n[[robots]]\nid = "b"\nlink = { port = 9101 }\n',
            "share the mocap key",
        ),
    ],
)
def test_errors_are_one_line_exit_2(tmp_path, mocap, robots, needle):
    path, _ = config(tmp_path, mocap, robots)
    r = run_node("--config", str(path), "--run-dir", str(tmp_path / "run"))
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert lines[0].startswith("adp-service mocap: error:") and needle in lines[0], r.stderr


def test_missing_config_file(tmp_path):
    r = run_node("--config", str(tmp_path / "nope.toml"))
    assert (
        r.returncode == 2
        and r.stderr.strip()
        == f"adp-service mocap: error: config file not found: {tmp_path / 'nope.toml'}"
    )


def test_check_mode_against_the_emulator_command(tmp_path, nodes):
    cmd, data = free_ports(2, socket.SOCK_DGRAM)
    path, _ = config(
        tmp_path,
        f'[mocap]\nkind = "natnet"\nserver = "127.0.0.1"\nlocal = "127.0.0.1"\n'
        f'multicast = "239.255.42.99"\ncommand_port = {cmd}\ndata_port = {data}\n',
    )
    nodes.spawn("emulator", "sim_robot.natnet_emulator", "--config", str(path))
    nodes.wait_output("emulator", "natnet-emulator: NatNet 4.1", 20)
    r = run_node("--config", str(path), "--run-dir", str(tmp_path / "run"), "--check", "2")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "mocap check (natnet, 2 s)" in r.stdout and "qbot1 (qbot1):" in r.stdout
    assert "NO POSES" not in r.stdout
    assert nodes.stop("emulator") == 0, nodes.output("emulator")
    r = run_node("--config", str(path), "--run-dir", str(tmp_path / "run2"), "--check", "1")
    assert r.returncode == 1 and "NO POSES" in r.stdout and "server: no answer" in r.stdout, (
        r.stdout
    )
