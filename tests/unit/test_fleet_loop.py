"""The fleet's batched loop against the per-robot loop, robot by robot, and its bounds."""

from __future__ import annotations

import gc
import math
import sys

import numpy as np
import pytest

from adp_service.config import decode_config
from adp_service.controller import Controller, RobotLoop, make_reference
from adp_service.core import make_law, unicycle_step
from adp_service.core.reference import shifted
from adp_service.fleet import DONE, STALE, TRACKING, FleetLoop, LatencyHistogram
from adp_service.messages import MessageRejected, Pose

CONFIG = """
[controller]
duration = 4.0
pose_timeout = 0.2
[[robots]]
id = "odd"
x0 = [1.2, 0.3, 1.0]
link = { port = 9000 }
limits = { v_max = 0.3, w_max = 1.0, a_max = 2.0, alpha_max = 8.0 }
[fleet]
count = 5
spacing = 2.0
link = { port = 9100 }
"""


def _pair(text=CONFIG, law="adp_fxt"):
    cfg = decode_config(text)
    adp, bc = cfg.gains()
    lw = make_law(law, adp, bc, cfg.controller.nh)
    ref = make_reference(cfg)
    loops = [
        RobotLoop(r, lw, shifted(ref, r.offset), cfg.duration(), cfg, adp.R, adp.Q)
        for r in cfg.robots
    ]
    fleet = FleetLoop(cfg.robots, lw, ref, cfg.duration(), cfg, adp.R, adp.Q)
    return cfg, loops, fleet


def _absent(k, i):
    return (i == 2 and 100 <= k < 150) or (i == 4 and k < 60)


def _invalid(k, i):
    return i == 3 and k % 7 == 3


def _run(cfg, loops, fleet, frames=700, seed=3, absent=_absent, invalid=_invalid):
    """Drive both with the same frames: each robot moved by the commands (exact unicycle);
    robot 2 absent for 0.4 s (stale, then back), robot 3 invalid now and then, robot 4 joining
    late, jittered capture times.  Yields (frame k, per-robot commands, batched commands)."""
    rng = np.random.default_rng(seed)
    n = len(loops)
    pose = np.array([cfg.x0(r) for r in cfg.robots], float)
    cmd = np.zeros((n, 2))
    cap, now = 1.7e9, 100.0
    for k in range(frames):
        step = 1 / 120 + rng.uniform(-1e-3, 1e-3)
        for i in range(n):
            pose[i] = unicycle_step(*pose[i], cmd[i, 0], cmd[i, 1], step)
        cap += step
        now += step
        present = np.array([not absent(k, i) for i in range(n)])
        valid = np.array([not invalid(k, i) for i in range(n)])
        ids = [i for i in range(n) if present[i]]
        noise = rng.normal(0, 1e-3, (n, 3))
        meas = pose + noise
        # per-robot path
        per = {}
        for i in ids:
            if not valid[i]:
                continue
            lp = loops[i]
            p = Pose(
                schema=1,
                robot=lp.robot.id,
                seq=k,
                stamp=cap,
                x=meas[i, 0],
                y=meas[i, 1],
                theta=meas[i, 2],
                capture_time=cap,
            )
            per[i] = lp.on_pose(p, now)
        # batched path
        idx, _ = fleet.index([loops[i].robot.id for i in ids])
        out = fleet.on_frame(cap, idx, meas[idx, 0], meas[idx, 1], meas[idx, 2], valid[idx], now)
        got = {int(i): tuple(c[j] for c in out[1:6]) for j, i in enumerate(out.idx)}
        for i, c in got.items():
            cmd[i] = (0.0, 0.0) if c[4] else (c[0], c[1])
        yield k, per, got
        # the watchdog, a few ms after each frame, on both
        tick = now + 0.004
        a = sorted(i for i, lp in enumerate(loops) if lp.check_stale(tick))
        b = sorted(fleet.check_stale(tick).tolist())
        assert a == b, (k, a, b)


def test_batched_commands_equal_the_per_robot_ones_to_1e_12():
    cfg, loops, fleet = _pair()
    worst, stale_seen, done_seen = 0.0, False, False
    for k, per, got in _run(cfg, loops, fleet):
        assert sorted(per) == sorted(got), k
        for i, c in per.items():
            b = got[i]
            assert c[4] == b[4], (k, i)
            worst = max(worst, *(abs(x - y) for x, y in zip(c[:4], b[:4])))
        stale_seen |= bool((fleet.mode == STALE).any())
        done_seen |= bool((fleet.mode == DONE).any())
    assert worst <= 1e-12, worst
    assert stale_seen and done_seen  # the run went through both
    for i, lp in enumerate(loops):
        assert lp.mode == ("idle", "tracking", "stale", "done")[int(fleet.mode[i])]
        assert lp.W == pytest.approx(tuple(fleet.W[:, i]), abs=1e-12)
        assert lp.stale_events == fleet.stale_events[i]
    assert fleet.stale_events[2] == 1 and fleet.stale_events.sum() == 1
    assert fleet.rejected[3] == sum(1 for k in range(700) if k % 7 == 3)


def test_the_exported_summary_matches_the_per_robot_one():
    cfg, loops, fleet = _pair()
    for _ in _run(cfg, loops, fleet, frames=400):
        pass
    for i, lp in enumerate(loops):
        other = RobotLoop(lp.robot, lp.law, lp.reference, lp.duration, cfg, (2.0, 2.0), (1, 1, 1))
        fleet.export(i, other)
        a, b = lp.summary(), other.summary()
        assert a.keys() == b.keys()
        for key in a:
            if isinstance(a[key], list):
                assert a[key] == pytest.approx(b[key], abs=1e-9), key
            elif isinstance(a[key], float):
                assert a[key] == pytest.approx(b[key], abs=1e-9), key
            else:
                assert a[key] == b[key], key


def test_a_robot_missing_or_invalid_does_not_disturb_the_others():
    never = lambda k, i: False  # noqa: E731
    base = [got for _, _, got in _run(*_pair(), frames=300, absent=never, invalid=never)]
    cfg, loops, fleet = _pair()
    gone = lambda k, i: i == 1 and k >= 50  # noqa: E731
    bad = lambda k, i: i == 3  # noqa: E731
    for k, _, got in _run(cfg, loops, fleet, frames=300, absent=gone, invalid=bad):
        for i in (0, 2, 4, 5):
            assert got[i] == base[k][i], (k, i)  # the very same command, to the bit
        assert 3 not in got and (1 not in got) == (k >= 50)
    assert fleet.mode[1] == STALE and fleet.stale_events[1] == 1
    assert fleet.mode[3] == 0 and fleet.rejected[3] == 300  # never stepped: idle
    assert (fleet.mode[[0, 2, 4, 5]] == TRACKING).all()


def test_old_and_ahead_frames_are_refused_and_change_nothing():
    cfg, loops, fleet = _pair()
    idx = np.arange(6, dtype=np.intp)
    xs = np.array([cfg.x0(r) for r in cfg.robots]).T
    ok = np.ones(6, bool)
    fleet.on_frame(1000.0, idx, xs[0], xs[1], xs[2], ok, 5.0)
    W, t = fleet.W.copy(), fleet.t.copy()
    with pytest.raises(MessageRejected) as e:
        fleet.on_frame(1000.0, idx, xs[0], xs[1], xs[2], ok, 5.01)
    assert e.value.reason == "order"
    assert (fleet.W == W).all() and (fleet.t == t).all()
    assert (fleet.rejected == 1).all()


def test_unknown_ids_are_left_out():
    cfg, loops, fleet = _pair()
    idx, unknown = fleet.index(["bot001", "ghost", "odd"])
    assert idx.tolist() == [1, -1, 0] and unknown == ["ghost"]
    assert fleet.index(["bot001", "ghost", "odd"])[0] is idx  # the same ids: cached
    out = fleet.on_frame(10.0, idx, np.zeros(3), np.zeros(3), np.zeros(3), np.ones(3, bool), 1.0)
    assert sorted(out.idx.tolist()) == [0, 1]


def test_memory_is_flat_over_a_long_run():
    """An hour at 120 Hz would be 432 000 frames: the state must not grow with them."""
    text = "[controller]\nduration = 86400.0\n[fleet]\ncount = 50\n"
    cfg = decode_config(text)
    adp, bc = cfg.gains()
    law = make_law("adp_fxt", adp, bc, cfg.controller.nh)
    fleet = FleetLoop(cfg.robots, law, make_reference(cfg), 86400.0, cfg, adp.R, adp.Q)
    hist = LatencyHistogram(fleet.n)
    idx = fleet.index([r.id for r in cfg.robots])[0]
    xs = np.array([cfg.x0(r) for r in cfg.robots]).T
    ok = np.ones(fleet.n, bool)

    def frames(k0, k1):
        for k in range(k0, k1):
            fleet.on_frame(1000.0 + k / 120, idx, xs[0], xs[1], xs[2], ok, 5.0 + k / 120)
            hist.add(idx, 0.3 + (k % 10) * 0.01)

    frames(0, 400)  # past the capture stream's window (1 s)
    gc.collect()
    a = sys.getallocatedblocks()
    frames(400, 2400)
    gc.collect()
    b = sys.getallocatedblocks()
    assert b - a < 200, (a, b)  # 2 000 more frames (17 s), no more Python objects
    assert fleet.m_n[0] == 2400 and fleet.W.shape == (6, 50)
    s = hist.robot(0)
    assert s["n"] == 2400 and s["max"] == pytest.approx(0.39)
    assert s["p50"] == pytest.approx(0.34, rel=0.03)


def test_latency_histogram_percentiles_and_pooling():
    h = LatencyHistogram(3)
    for ms in np.linspace(0.1, 10.0, 1000):
        h.add(np.array([0, 1]), float(ms))
    h.add(np.array([2]), 50.0)
    r0 = h.robot(0)
    assert r0["n"] == 1000 and r0["max"] == 10.0
    assert r0["p50"] == pytest.approx(np.percentile(np.linspace(0.1, 10, 1000), 50), rel=0.03)
    assert r0["p99"] == pytest.approx(np.percentile(np.linspace(0.1, 10, 1000), 99), rel=0.03)
    pooled = h.pooled()
    assert pooled["n"] == 2001 and pooled["max"] == 50.0
    assert h.robot(2)["p99"] == pytest.approx(50.0, rel=0.03)
    assert LatencyHistogram(1).robot(0) == {"p50": None, "p99": None, "max": None, "n": 0}
    assert math.isfinite(pooled["p50"])


def test_latency_histogram_full_frames_in_the_shared_row_give_the_same_figures():
    rng = np.random.default_rng(7)
    h = LatencyHistogram(4)
    per_robot = LatencyHistogram(5)  # a robot never in a frame: every add takes the robot path
    for k in range(500):
        ms = float(rng.lognormal(0.0, 1.0))
        idx = np.arange(4) if k % 3 else np.flatnonzero(rng.random(4) < 0.5)
        h.add(idx, ms)
        per_robot.add(idx, ms)
    assert h.every_n > 0 and h.n.sum() > 0
    for i in range(4):
        assert h.robot(i) == per_robot.robot(i), i
    assert h.pooled() == per_robot.pooled()


def test_the_controller_uses_frames_for_a_fleet(tmp_path):
    import threading

    one = Controller(decode_config(""), tmp_path / "a", threading.Event())
    many = Controller(decode_config("[fleet]\ncount = 3\n"), tmp_path / "b", threading.Event())
    assert one.fleet is None and many.fleet is not None
    assert many.fleet.fleet.n == 3


def test_deferred_accounting_gives_the_same_state():
    _, _, a = _pair()
    cfg, _, b = _pair()
    idx, _ = a.index([r.id for r in cfg.robots])
    idx_b, _ = b.index([r.id for r in cfg.robots])
    xs = np.array([cfg.x0(r) for r in cfg.robots]).T
    ok = np.ones(len(cfg.robots), bool)
    for k in range(300):
        cap, now = 1000.0 + k / 120, 5.0 + k / 120
        oa = a.on_frame(cap, idx, xs[0], xs[1], xs[2], ok, now)
        W_before = b.W.copy()  # k even: the last frame's accounting was done (k odd below)
        ob = b.on_frame(cap, idx_b, xs[0], xs[1], xs[2], ok, now, defer=True)
        assert (oa.v == ob.v).all() and (oa.w == ob.w).all()
        if k % 2 == 0:  # the fused step's weight update waits for finish: W the commands used
            assert np.array_equal(b.W, W_before)
        if k % 2:
            b.finish()  # or left to the next frame
            assert np.array_equal(a.W, b.W)
    b.finish()
    for name in ("Jc", "Je", "last_e", "last_z", "ref", "m_prev", "m_err", "m_n", "W"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
