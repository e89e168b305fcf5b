"""The sim's fleet pieces without a network: the array base against one SimBase per robot, the
frame mocap model, the fleet's watchdogs."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from adp_service.config import SimConfig
from adp_service.core.plant import DiffDrive
from sim_robot.base import BaseParams, FleetBase, SimBase
from sim_robot.mocap import FrameMocapModel, MocapModel, frame_message


def _params():
    return [
        BaseParams(),
        BaseParams(wheel_max=5.0, slip=0.1),
        BaseParams(drive=DiffDrive(track_width=0.4, wheel_radius=0.05), disturbance=(0.02, -0.1)),
        BaseParams(wheel_max=None, slip=0.3, disturbance=(-0.05, 0.2)),
    ]


def test_fleet_base_steps_each_robot_as_its_own_sim_base():
    params = _params()
    x0 = [(0.0, 0.0, 0.0), (1.0, -2.0, 0.5), (-3.0, 4.0, -2.9), (10.0, 10.0, 7.0)]
    fleet = FleetBase(params, x0)
    bases = [SimBase(p, x) for p, x in zip(params, x0)]
    rng = np.random.default_rng(7)
    for k in range(400):
        if k % 50 == 0:
            for i, b in enumerate(bases):
                wl, wr = rng.uniform(-25, 25, 2)
                if k == 100 and i == 2:
                    wl = wr = 3.0  # straight ahead: w = 0 exactly
                b.set_wheels(wl, wr)
                fleet.set_wheels(i, wl, wr)
        dt = 0.002 if k % 7 else 0.013
        fleet.step(dt)
        for b in bases:
            b.step(dt)
    for i, b in enumerate(bases):
        assert fleet.state(i) == pytest.approx(tuple(b.state), abs=1e-12)
        assert fleet.odometry(i) == tuple(fleet.state(i))[3:]  # what a reply carries
        ahead = tuple(float(a[i]) for a in fleet.pose_ahead(0.004))
        assert ahead == pytest.approx(b.pose_ahead(0.004), abs=1e-12)
    assert fleet.time == pytest.approx(bases[0].time, abs=1e-12)
    fleet.halt()
    before = [fleet.state(i)[:3] for i in range(4)]
    fleet.step(0.1)
    after = [fleet.state(i)[:3] for i in range(4)]
    assert after[:2] == before[:2]  # halted: still, slip or not
    assert after[2] != before[2] and after[3] != before[3]  # the disturbance still pushes


class _Reference:
    """main's FleetBase arithmetic at 784d6a3, verbatim (one array per quantity, the terms
    recomputed after any wheel change): what the state buffer's step must match bit for bit."""

    def __init__(self, params, x0):
        n = self.n = len(params)
        p0 = np.asarray(x0, dtype=float).reshape(n, 3)
        self.pose = np.concatenate([p0.T, p0.T], axis=1)
        self.pos = np.zeros((n, 2))
        self.wheels = np.zeros((n, 2))
        self.r = np.array([p.drive.wheel_radius for p in params], dtype=float)
        self.b = np.array([p.drive.track_width for p in params], dtype=float)
        self.wmax = [p.wheel_max for p in params]
        self.keep = np.array([1.0 - p.slip for p in params], dtype=float)
        self.dist = np.array([p.disturbance for p in params], dtype=float).reshape(n, 2)

    def set_wheels(self, i, wl, wr):
        m = self.wmax[i]
        if m is not None:
            wl, wr = max(-m, min(m, wl)), max(-m, min(m, wr))
        self.wheels[i] = (wl, wr)

    def velocities(self):
        wl, wr = self.wheels[:, 0], self.wheels[:, 1]
        vo = 0.5 * self.r * (wr + wl)
        wo = self.r * (wr - wl) / self.b
        return (
            np.concatenate([self.keep * vo + self.dist[:, 0], vo]),
            np.concatenate([self.keep * wo + self.dist[:, 1], wo]),
        )

    def step(self, dt):
        v, w = self.velocities()
        half = 0.5 * w * dt
        ds = v * dt * np.sinc(half / math.pi)
        p = self.pose
        mid = p[2] + half
        p[0] += ds * np.cos(mid)
        p[1] += ds * np.sin(mid)
        p[2] += w * dt
        self.pos += self.wheels * dt

    def pose_ahead(self, dt):
        from adp_service.core.plant import unicycle_step

        v, w = self.velocities()
        n = self.n
        return unicycle_step(self.pose[0, :n], self.pose[1, :n], self.pose[2, :n], v[:n], w[:n], dt)


def test_fleet_base_steps_bit_for_bit_as_main_did():
    import struct

    rng = np.random.default_rng(11)
    n = 37
    params = [_params()[i % 4] for i in range(n)]
    x0 = [tuple(a) for a in rng.uniform(-5, 5, (n, 3))]
    x0[0] = (-0.0, 0.0, -0.0)  # signed zeros kept as they were
    fleet, ref = FleetBase(params, x0), _Reference(params, x0)
    for k in range(3000):
        for i in rng.choice(n, int(rng.integers(0, 8)), replace=False):  # some robots, each tick
            wl, wr = rng.uniform(-30, 30, 2)
            if rng.random() < 0.1:
                wl = wr = float(rng.choice([0.0, -0.0, 3.0]))  # still, or straight: w = 0
            fleet.set_wheels(int(i), wl, wr)
            ref.set_wheels(int(i), wl, wr)
        if k % 500 == 250:
            fleet.halt()
            ref.wheels[:] = 0.0
        dt = 0.002 if k % 11 else float(rng.choice([0.013, 0.002 * 7]))
        fleet.step(dt)
        ref.step(dt)
        if k % 97 == 0:
            assert fleet.pos.tobytes() == ref.pos.tobytes()
            assert fleet.odom.tobytes() == ref.pose[:, n:].T.tobytes()
            ahead = fleet.pose_ahead(0.003)
            assert all(a.tobytes() == b.tobytes() for a, b in zip(ahead, ref.pose_ahead(0.003)))
            for i in range(n):
                assert fleet.odometry_packed(i) == struct.pack("!5d", *fleet.odometry(i))
    assert fleet._pose.tobytes() == ref.pose.tobytes() and fleet.pos.tobytes() == ref.pos.tobytes()
    assert fleet.wheels.tobytes() == ref.wheels.tobytes()
    fleet._state[0, 3] = math.nan  # a non-finite odometry is not packed: the reply raises
    fleet._state[1, n + 4] = math.inf
    fleet.step(0.0)
    assert fleet.odometry_packed(3) is not None and fleet.odometry_packed(4) is None


def test_fleet_base_clips_each_wheel_to_its_own_limit():
    fleet = FleetBase(_params(), [(0.0, 0.0, 0.0)] * 4)
    for i in range(4):
        fleet.set_wheels(i, 100.0, -100.0)
    assert fleet.wheels.tolist() == [[100.0, -100.0], [5.0, -5.0], [100.0, -100.0], [100.0, -100.0]]


def test_fleet_base_clips_as_clip_wheels_does_at_the_edges():
    from sim_robot.base import clip_wheels

    fleet = FleetBase(_params(), [(0.0, 0.0, 0.0)] * 4)
    edges = [0.0, -0.0, 5.0, -5.0, 5.0000001, -7.5, 2.5, math.inf, -math.inf, math.nan]
    for i in (1, 3):  # a 5 rad/s limit, none
        for wl in edges:
            for wr in edges:
                fleet.set_wheels(i, wl, wr)
                want = np.array(clip_wheels(wl, wr, fleet._wmax[i]), dtype=float)
                assert fleet.wheels[i].tobytes() == want.tobytes()  # signed zeros and nan too


def test_frame_model_noise_dropout_and_latency():
    sim = SimConfig(noise=(0.01, 0.02, 0.03), dropout=0.3, latency=0.05, seed=3)
    n = 200
    model = FrameMocapModel(sim, n)
    truth = np.linspace(-1, 1, n)
    caps = [model.capture(100.0 + 0.01 * k, truth, -truth, 0.5 * truth) for k in range(300)]
    assert [c.frame for c in caps] == list(range(300))
    valid = np.array([c.valid for c in caps])
    assert 0.25 < 1 - valid.mean() < 0.35  # dropout 0.3
    assert (model.dropped == (~valid).sum(0)).all() and (model.captured == 300).all()
    seen = [(c.x - truth)[c.valid] for c in caps]
    dx = np.concatenate(seen)
    assert np.std(dx) == pytest.approx(0.01, rel=0.1)
    # a lost body keeps the coordinates of its last valid capture
    i = int(np.flatnonzero(~caps[10].valid)[0])
    last = max(k for k in range(10) if caps[k].valid[i]) if caps[0].valid[i] else None
    if last is not None:
        assert caps[10].x[i] == caps[last].x[i]
    # held until latency old, in order
    assert model.due(100.0 + 0.049) == []
    out = model.due(100.0 + 0.0501 + 0.01)
    assert [c.frame for c in out] == [0, 1]
    assert model.next_due() == pytest.approx(100.02 + 0.05)


def test_frame_model_without_noise_is_the_truth_wrapped():
    model = FrameMocapModel(SimConfig(), 3)
    cap = model.capture(5.0, np.array([1.0, 2.0, 3.0]), np.zeros(3), np.array([0.0, 4.0, -4.0]))
    assert cap.x.tolist() == [1.0, 2.0, 3.0] and cap.valid.all()
    assert cap.theta.tolist() == pytest.approx([0.0, 4.0 - 2 * math.pi, -4.0 + 2 * math.pi])
    msg = frame_message(cap, ["a", "b", "c"])
    assert msg.ids == ["a", "b", "c"] and msg.frame == 0 and msg.capture_time == 5.0
    assert msg.valid == [True, True, True] and msg.x == [1.0, 2.0, 3.0]


def test_frame_model_noise_matches_the_per_robot_model_in_size():
    """Both models draw N(0, noise) per body and axis: same spread, whichever stream."""
    sim = SimConfig(noise=(0.05, 0.05, 0.0))
    per = MocapModel(sim, 0)
    xs = [per.capture(0.0, 0.0, 0.0, 0.0).x for _ in range(4000)]
    fm = FrameMocapModel(sim, 4000)
    fx = fm.capture(0.0, np.zeros(4000), np.zeros(4000), np.zeros(4000)).x
    assert np.std(xs) == pytest.approx(np.std(fx), rel=0.1)


class _Gate:
    def __init__(self, timeout):
        self.cmd_timeout = timeout
        self.lock = threading.Lock()
        self.self_stopped = True
        self.last_valid_mono = None
        self.trips = 0

    def accept(self, mono):
        with self.lock:
            self.self_stopped = False
            self.last_valid_mono = mono

    def watchdog(self, mono):
        with self.lock:
            if self.self_stopped or mono - self.last_valid_mono <= self.cmd_timeout:
                return False
            self.self_stopped = True
            self.trips += 1
            return True

    def watchdog_since(self, mono, last):
        with self.lock:
            if self.self_stopped or mono - last <= self.cmd_timeout:
                return False
            self.self_stopped = True
            self.trips += 1
            return True


class _End:
    def __init__(self, i, timeout):
        self.id = f"r{i}"
        self.gate = _Gate(timeout)
        self.halted = 0

    def watchdog(self, mono):
        if self.gate.watchdog(mono):
            self.halted += 1
            return True
        return False


def test_fleet_watchdogs_trip_once_per_silent_robot_only():
    from sim_robot.fleet import FleetPhysics

    class _Fleet:
        ids = ["r0", "r1", "r2"]

    ends = [_End(i, 0.5) for i in range(3)]
    ph = FleetPhysics(_Fleet(), 500.0, ends)
    ends[2].gate.accept(9.0)  # the first frame comes just before a stall: not judged on it
    ph.arrived(2, 9.0)
    assert ph.check_watchdogs(9.1, 300) == [] and ends[2].gate.trips == 0
    ends[2].gate.self_stopped = True  # (and back to never commanded)
    ph.armed[2] = False
    for i in range(2):  # r2 not commanded
        ends[i].gate.accept(10.0)
        ph.arrived(i, 10.0)
    ph.check_watchdogs(10.4, 1)
    assert [e.halted for e in ends] == [0, 0, 0]
    ends[1].gate.accept(10.45)
    ph.arrived(1, 10.45)
    ph.check_watchdogs(10.6, 1)
    assert [e.halted for e in ends] == [1, 0, 0]
    ph.check_watchdogs(10.7, 1)  # once, not every tick
    assert [e.halted for e in ends] == [1, 0, 0] and not ph.armed[0] and ph.armed[1]
    ph.check_watchdogs(11.0, 1)
    assert [e.halted for e in ends] == [1, 1, 0]
    assert [e.gate.trips for e in ends] == [1, 1, 0]
    ends[0].gate.accept(12.0)  # commanded again: armed again
    ph.arrived(0, 12.0)
    ph._seen = ph.last_valid.copy()
    # a stall: judged on what was seen before it, even if a frame came meanwhile
    ends[0].gate.accept(12.7)
    ph.arrived(0, 12.7)
    assert ph.check_watchdogs(12.8, 300) == [0]


def test_the_fleet_answer_is_the_robot_end_answer(monkeypatch):
    """A fleet robot's answer (:meth:`sim_robot.fleet._Answer.handler`) against the plain robot
    end in front of a view of the same fleet: the same reply bytes, wheels, counts, watchdog feed
    and rejects."""
    import robot_bridge.links.udp.robot as robot
    from adp_service.config import decode_config
    from adp_service.runtime import Counters, EventLog, RejectLog
    from robot_bridge.links.udp.codec import Command, encode_command
    from sim_robot.fleet import FleetPhysics, FleetRobots, _Answer

    text = '[fleet]\nframes = "on"\n' + "".join(
        f'[[robots]]\nid = "bot{i}"\noffset = [{i}.0, 0.0]\n'
        f'link = {{ kind = "udp", host = "127.0.0.1", port = {41000 + i} }}\n'
        for i in range(3)
    )
    cfg = decode_config(text)
    key = bytes(range(32))
    sent: list[tuple[str, bytes]] = []

    class _Sock:
        def __init__(self, name):
            self.name = name

        def sendto(self, data, addr):
            sent.append((self.name, data))

    def lab():
        fleet = FleetRobots(cfg, cfg.robots)
        log = EventLog(None, "sim", echo=False)
        counters = Counters()
        ends = [
            robot.RobotEnd(r.id, key, 0.5, v, f"udp/{i}", log, counters, RejectLog(log, counters))
            for i, (r, v) in enumerate(zip(cfg.robots, fleet.views))
        ]
        return fleet, ends, FleetPhysics(fleet, 500.0, ends), counters

    monkeypatch.setattr(robot.time, "time", lambda: 1_700_000_000.25)
    a, b = lab(), lab()
    handlers = [_Answer(a[0], a[2]).handler(i, e, _Sock("fleet")) for i, e in enumerate(a[1])]
    for k in range(12):
        i = k % 3
        cmd = Command(f"bot{i}", 10 + k, 1_700_000_000.0, 1_699_999_999.99, 1.0 + k, -2.0, k == 7)
        data = encode_command(cmd, key)
        if k == 5:
            data = data[:-1] + b"\0"  # a bad tag: refused by both, counted
        if k == 9:
            data = encode_command(cmd._replace(seq=3), key)  # a replay
        handlers[i](data, ("127.0.0.1", 9))
        mono = b[1][i].answer(_Sock("end"), data, ("127.0.0.1", 9))
        if mono is not None:
            b[2].arrived(i, mono)
        for f in (a, b):
            f[0].base.step(0.002)
    assert [d for n, d in sent if n == "fleet"] == [d for n, d in sent if n == "end"]
    assert len(sent) == 2 * 10
    assert a[0].base.wheels.tobytes() == b[0].base.wheels.tobytes()
    assert a[0].base._state.tobytes() == b[0].base._state.tobytes()
    assert [e.gate.summary() for e in a[1]] == [e.gate.summary() for e in b[1]]
    assert a[3].received == b[3].received and a[3].rejected == b[3].rejected
    assert a[2].armed.tolist() == b[2].armed.tolist() == [True] * 3
