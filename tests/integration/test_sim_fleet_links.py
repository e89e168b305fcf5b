"""The sim fleet's one thread for physics and links (:func:`sim_robot.fleet.serve_fleet`) on real
loopback UDP sockets, in process: every robot answered on its own socket with its own key, a
forged frame refused and counted, the physics ticking meanwhile, a silent robot stopped by its
watchdog once."""

from __future__ import annotations

import select
import socket
import threading
import time

import pytest

from adp_service.config import decode_config
from adp_service.runtime import Counters, EventLog, RejectLog
from robot_bridge.links.udp.codec import Command, decode_reply, encode_command
from robot_bridge.links.udp.robot import RobotEnd
from sim_robot.fleet import FleetPhysics, FleetRobots, _Deadline, serve_fleet

N = 3
KEYS = [bytes([65 + i]) * 32 for i in range(N)]


@pytest.fixture(params=["timerfd", "epoll timeout"])
def fleet(request, monkeypatch):
    if request.param != "timerfd":
        monkeypatch.setattr(_Deadline, "open", classmethod(lambda cls: None))
    text = '[fleet]\nframes = "on"\n'
    for i in range(N):
        text += (
            f'[[robots]]\nid = "r{i}"\noffset = [{2.0 * i}, 0.0]\n'
            f'link = {{ kind = "udp", host = "127.0.0.1", port = {41000 + i} }}\n'
            "[robots.limits]\nwheel_max = 10.0\n"
        )
    cfg = decode_config(text)
    robots = FleetRobots(cfg, cfg.robots)
    log = EventLog(None, "sim", echo=False)
    counters = Counters()
    ends = [
        RobotEnd(r.id, k, 0.5, v, f"udp/r{i}", log, counters, RejectLog(log, counters))
        for i, (r, k, v) in enumerate(zip(cfg.robots, KEYS, robots.views))
    ]
    physics = FleetPhysics(robots, 500.0, ends)
    socks = []
    for _ in range(N):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    tx.settimeout(2.0)
    halt = threading.Event()
    th = threading.Thread(target=serve_fleet, args=(ends, socks, physics, halt), daemon=True)
    th.start()
    yield robots, ends, physics, socks, tx
    halt.set()
    th.join(timeout=5)
    assert not th.is_alive(), "serve_fleet did not end on halt"
    for s in (*socks, tx):
        s.close()


def _send(tx, socks, i, seq, key=None, **kw):
    now = time.time()
    c = Command(f"r{i}", seq, now, now - 0.002, kw.pop("wl", 4.0), kw.pop("wr", 6.0), **kw)
    tx.sendto(encode_command(c, key or KEYS[i]), socks[i].getsockname())


def test_each_robot_is_answered_driven_and_stopped_by_its_own_watchdog(fleet):
    robots, ends, physics, socks, tx = fleet
    t0 = time.monotonic()
    _send(tx, socks, 0, 10, wl=4.0, wr=6.0)
    _send(tx, socks, 1, 10, wl=20.0, wr=-1.0)  # left wheel over the 10 rad/s limit
    _send(tx, socks, 2, 10, key=KEYS[0])  # signed under another robot's key: forged
    got = {}
    for _ in range(2):
        data, addr = tx.recvfrom(2048)
        port = addr[1]
        i = [s.getsockname()[1] for s in socks].index(port)
        got[i] = decode_reply(data, KEYS[i], f"r{i}")
    assert sorted(got) == [0, 1] and all(r.seq == 10 for r in got.values())
    assert not any(r.stopped or r.watchdog for r in got.values())
    tx.settimeout(0.3)
    with pytest.raises(TimeoutError):
        tx.recvfrom(2048)  # none for the forged frame
    assert robots.base.wheels.tolist() == [[4.0, 6.0], [10.0, -1.0], [0.0, 0.0]]
    assert ends[2].gate.summary()["rejected_by_reason"] == {"bad_tag": 1}
    assert [e.gate.accepted for e in ends] == [1, 1, 0]
    # stop on command: the reply says stopped, the wheels are zero
    _send(tx, socks, 1, 11, stop=True)
    tx.settimeout(2.0)
    assert decode_reply(tx.recvfrom(2048)[0], KEYS[1], "r1").stopped
    assert robots.base.wheels[1].tolist() == [0.0, 0.0]
    # silence: robot 0 stops itself once, after its 0.5 s timeout
    deadline = time.monotonic() + 10.0
    while ends[0].gate.watchdog_stops == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert ends[0].gate.watchdog_stops == 1 and robots.base.wheels[0].tolist() == [0.0, 0.0]
    time.sleep(0.2)
    assert ends[0].gate.watchdog_stops == 1
    # the physics ticked meanwhile: robot 0 drove at (4, 6) rad/s until its watchdog tripped,
    # at least its 0.5 s timeout after its one frame
    elapsed = time.monotonic() - t0
    assert physics.ticks >= 0.3 * 500 * elapsed  # generous: a loaded host
    driven = robots.base.pos[0] / [4.0, 6.0]  # s, per wheel
    assert driven[0] == pytest.approx(driven[1], rel=1e-9)
    assert 0.5 - 0.01 <= driven[0] <= elapsed
    assert robots.base.pos[2].tolist() == [0.0, 0.0]  # the forged frame moved nothing


def test_the_deadline_timer_is_readable_from_its_deadline_on_until_rearmed():
    timer = _Deadline.open()
    if timer is None:
        pytest.skip("no timerfd here")
    ep = select.epoll()
    try:
        ep.register(timer.fd, select.EPOLLIN)
        t = time.monotonic() + 0.05
        timer.arm(t)
        assert ep.poll(0) == []  # not before its deadline
        assert ep.poll(5.0) != [] and time.monotonic() >= t - 1e-6
        assert ep.poll(0) != []  # stays readable ...
        timer.arm(time.monotonic() + 10.0)
        assert ep.poll(0) == []  # ... until armed again
    finally:
        ep.close()
        timer.close()
