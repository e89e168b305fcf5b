"""The fleet bridge's shared UDP socket on real loopback sockets, in process: every reply matched
to its robot's link by address, counted ``ok`` once per link and batch (the counts exact), a
forged one and one from an unknown address refused and counted, the newest valid reply kept
for the odometry."""

from __future__ import annotations

import socket
import time

import pytest

from adp_service.config import RobotConfig, UdpLinkConfig
from adp_service.runtime import Counters, EventLog, RejectLog
from robot_bridge.links.base import Frame
from robot_bridge.links.udp.codec import Reply, decode_command, encode_reply
from robot_bridge.links.udp.host import SharedSocket, UdpLink

N = 3
KEYS = [bytes([97 + i]) * 32 for i in range(N)]


@pytest.fixture
def fleet():
    log = EventLog(None, "bridge", echo=False)
    counters = Counters()
    rejects = RejectLog(log, counters)
    shared = SharedSocket(rejects)
    ends, links = [], []
    for i in range(N):
        end = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        end.bind(("127.0.0.1", 0))
        end.settimeout(2.0)
        robot = RobotConfig(
            id=f"r{i}", link=UdpLinkConfig(host="127.0.0.1", port=end.getsockname()[1])
        )
        links.append(UdpLink(robot, KEYS[i], 0.25, rejects, shared))
        ends.append(end)
    yield shared, links, ends, counters
    shared.close()
    for e in ends:
        e.close()


def _frame(w: float) -> Frame:
    return Frame(w, -w, 0.1, 0.2, time.time() - 0.002, False, False)


def _drain_until(shared, n: int) -> int:
    got, deadline = 0, time.monotonic() + 5.0
    while got < n and time.monotonic() < deadline:
        got += shared.poll(0.05)
    return got


def test_replies_are_matched_counted_and_the_newest_kept(fleet):
    shared, links, ends, counters = fleet
    for rnd in range(3):  # three frames to each robot; each robot answers every one
        for link in links:
            link.send(_frame(1.0 + rnd))
    for i, end in enumerate(ends):
        for rnd in range(3):
            data, addr = end.recvfrom(2048)
            cmd = decode_command(data, KEYS[i], f"r{i}")
            rep = Reply(f"r{i}", cmd.seq, time.time(), 10.0 * i + rnd, 0.5, 0.25, 1.0, 2.0)
            end.sendto(encode_reply(rep, KEYS[i]), addr)
    # robot 0 also sends a reply signed with another robot's key; a stranger sends one too
    forged = encode_reply(Reply("r0", links[0].seq.last, time.time(), 9, 9, 9, 9, 9), KEYS[1])
    ends[0].sendto(forged, links[0].sock.getsockname())
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.sendto(b"x" * 128, links[0].sock.getsockname())
    stranger.close()
    assert _drain_until(shared, 3 * N + 2) == 3 * N + 2
    snap = counters.snapshot()
    for i, link in enumerate(links):
        m = link.meter.snapshot()
        assert (m["sent"], m["acked"], m["pending"]) == (3, 3, 0)
        assert snap[link.key]["received"] == 3 + (i == 0)  # the forged one received, rejected
        assert m["rtt_ms_max"] is not None and 0.0 <= m["rtt_ms_max"] < 5000.0
        odo = link.odometry()
        assert odo["x"] == 10.0 * i + 2 and (odo["y"], odo["theta"]) == (0.5, 0.25)
        assert link.odom.seq == link.seq.last
    assert snap[links[0].key]["rejected_by_reason"] == {"bad_tag": 1}
    assert links[0].meter.snapshot()["rejected_by_reason"] == {"bad_tag": 1}
    assert snap["udp/shared"]["rejected_by_reason"] == {"unknown_sender": 1}


def test_a_link_before_any_reply_has_no_odometry(fleet):
    shared, links, _, _ = fleet
    assert links[0].odometry() is None and links[0].odom is None
    assert shared.drain() == 0


def test_a_reply_read_late_is_timed_at_its_arrival(fleet):
    """The RTT runs to the kernel's receive timestamp of the reply, not to its reading."""
    shared, links, ends, _ = fleet
    t0 = time.monotonic()
    links[0].send(_frame(1.0))
    data, addr = ends[0].recvfrom(2048)
    cmd = decode_command(data, KEYS[0], "r0")
    ends[0].sendto(encode_reply(Reply("r0", cmd.seq, time.time(), 0, 0, 0, 0, 0), KEYS[0]), addr)
    answered = time.monotonic() - t0
    time.sleep(0.5)
    assert _drain_until(shared, 1) == 1
    rtt = links[0].meter.rtt_last
    assert rtt is not None and 0.0 <= rtt < answered + 0.25  # read 0.5 s after it came


def test_a_drain_told_to_stop_leaves_the_rest_for_the_next(fleet):
    """drain(go_on): asked after each datagram; what it leaves is read by the next drain, every
    reply matched and counted once."""
    shared, links, ends, counters = fleet
    for link in links:
        link.send(_frame(1.0))
    for i, end in enumerate(ends):
        data, addr = end.recvfrom(2048)
        cmd = decode_command(data, KEYS[i], f"r{i}")
        end.sendto(encode_reply(Reply(f"r{i}", cmd.seq, time.time(), 0, 0, 0, 0, 0), KEYS[i]), addr)
    time.sleep(0.2)
    asked = []
    assert shared.drain(lambda: asked.append(1) and False) == 1 and len(asked) == 1
    assert _drain_until(shared, N - 1) == N - 1
    snap = counters.snapshot()
    assert [link.meter.acked for link in links] == [1] * N
    assert [snap[link.key]["received"] for link in links] == [1] * N
