"""The controller's per-robot loop, driven without a network: closed loop, stale poses, ordering."""

import math
import threading

import pytest

from adp_service.config import load_config
from adp_service.controller import RobotLoop, make_reference
from adp_service.core import DiffDrive, make_law, unicycle_step
from adp_service.messages import MessageRejected, Pose, encode

T0 = 1_700_000_000.0


def make_loop(law="bc", duration=60.0):
    cfg = load_config(None)
    adp, bc = cfg.gains()
    return RobotLoop(
        cfg.robots[0], make_law(law, adp, bc), make_reference(cfg), duration, cfg, adp.R, adp.Q
    ), cfg


def pose(x, y, th, t, stamp=None):
    """qbot1 at (x, y, th) captured at ``t``, stamped ``stamp`` (default: ``t``)."""
    return Pose(
        schema=1,
        robot="qbot1",
        seq=1,
        stamp=t if stamp is None else stamp,
        x=x,
        y=y,
        theta=th,
        capture_time=t,
    )


def drive(loop, cfg, seconds, rate=120.0, t0=T0, state=None):
    """Close the loop with an exact unicycle at the mocap rate; returns the final state and time."""
    x, y, th = state or cfg.x0(cfg.robots[0])
    dt = 1.0 / rate
    t = t0
    for _ in range(int(seconds * rate)):
        v, w, wl, wr, stop = loop.on_pose(pose(x, y, th, t), t)
        if stop:
            v = w = 0.0
        x, y, th = unicycle_step(x, y, th, v, w, dt)
        t += dt
    return (x, y, th), t


def test_closed_loop_settles_and_respects_limits():
    loop, cfg = make_loop("bc", duration=30.0)
    drive(loop, cfg, 30.0)
    s = loop.summary()
    assert s["settle_s"] is not None and s["settle_s"] < 20
    assert abs(loop.last_cmd[0]) <= cfg.robots[0].limits.v_max + 1e-12
    assert s["Jc"][0] > 0 and s["Je"][0] > 0


def test_wheel_speeds_match_body_command():
    loop, cfg = make_loop("adp_fxt")
    v, w, wl, wr, stop = loop.on_pose(pose(0.5, 0.0, math.pi / 2, T0), T0)
    assert not stop
    assert DiffDrive().to_wheels(v, w) == pytest.approx((wl, wr))


def test_out_of_order_pose_rejected_and_changes_nothing():
    loop, cfg = make_loop()
    loop.on_pose(pose(0.5, 0.0, math.pi / 2, T0 + 0.1), T0 + 0.1)
    W, cmd, n = loop.W, loop.last_cmd, loop.steps
    with pytest.raises(MessageRejected) as e:
        loop.on_pose(pose(0.6, 0.0, math.pi / 2, T0), T0 + 0.11)
    assert e.value.reason == "order"
    assert (loop.W, loop.last_cmd, loop.steps) == (W, cmd, n)


def test_stale_pose_stops_freezes_and_pauses_trajectory():
    loop, cfg = make_loop("adp_uub")
    (x, y, th), t = drive(loop, cfg, 2.0)
    assert loop.mode == "tracking"
    assert not loop.check_stale(t - 1 / 120 + 0.1)  # within pose_timeout
    assert loop.check_stale(t + 0.5)  # stale: exactly one stop
    assert not loop.check_stale(t + 0.6)
    assert loop.mode == "stale" and loop.last_cmd == (0.0, 0.0)
    t_traj, W = loop.t, loop.W
    # Poses come back 1 s later: the trajectory clock did not run during the gap.
    loop.on_pose(pose(x, y, th, t + 1.0), t + 1.0)
    assert loop.mode == "tracking"
    assert loop.t == pytest.approx(t_traj, abs=0.02)
    # The weights take one step of the nominal 1/120 s, not of the 1 s gap.
    z = loop.last_z
    r = loop.reference.sample(loop.t)
    dW = loop.law(*z, r.v, r.w, W).dW
    assert loop.W == pytest.approx([a + b / 120.0 for a, b in zip(W, dW)], rel=1e-9, abs=1e-15)


def test_done_after_duration_commands_stop():
    loop, cfg = make_loop("bc", duration=1.0)
    drive(loop, cfg, 1.5)
    assert loop.mode == "done"
    assert loop.on_pose(pose(0, 0, 0, T0 + 10), T0 + 10)[4] is True


def test_capture_time_window():
    from adp_service.controller import check_capture_time

    now = T0 + 100
    check_capture_time(pose(0, 0, 0, now - 0.1), now, 1.0)
    for t, why in ((now + 5, "future"), (now - 5, "stale")):
        with pytest.raises(MessageRejected) as e:
            check_capture_time(pose(0, 0, 0, t), now, 1.0)
        assert e.value.reason == why


@pytest.mark.parametrize("law", ["bc", "adp_fxt", "adp_fxt_nh"])
@pytest.mark.parametrize("accel", [False, True])
def test_loop_under_an_exact_unicycle_is_simulate_sampled(law, accel):
    # The node's per-pose loop and the sampled simulator run the same step: with poses
    # every 1/128 s (a power of two, so capture-time differences are exactly dt) and the
    # plant integrated exactly, they produce the same commands and weights.
    import msgspec

    from adp_service.core import Limits, paper_sim_reference, simulate_sampled

    rate = 128.0
    cfg = load_config(None)
    ctl = msgspec.structs.replace(cfg.controller, rate_hz=rate)
    cfg = msgspec.structs.replace(cfg, controller=ctl)
    robot = cfg.robots[0]
    if accel:
        robot = msgspec.structs.replace(robot, limits=Limits(a_max=2.0, alpha_max=8.0))
    adp, bc = cfg.gains()
    law_ = make_law(law, adp, bc, cfg.controller.nh)
    duration = 20.0  # on paper-sim's reference: the start, its jump at 15 s
    loop = RobotLoop(robot, law_, paper_sim_reference(), duration, cfg, adp.R, adp.Q)
    x0 = (-2.1, -1.6, math.pi / 20)
    sim = simulate_sampled(
        law_,
        paper_sim_reference(),
        x0,
        duration,
        rate,
        R=adp.R,
        Q=adp.Q,
        limits=robot.limits,
        drive=robot.drive,
    )
    assert not sim.diverged
    x, y, th = x0
    dt = 1.0 / rate
    worst_u = worst_W = 0.0
    for k in range(len(sim.t) - 1):
        v, w, _, _, stop = loop.on_pose(pose(x, y, th, k * dt), k * dt)
        assert not stop
        worst_u = max(worst_u, abs(v - sim.u[k, 0]), abs(w - sim.u[k, 1]))
        if law != "bc":
            worst_W = max(worst_W, max(abs(a - b) for a, b in zip(loop.W, sim.W[k + 1])))
        assert loop.last_z == pytest.approx(tuple(sim.z[k]), abs=1e-12)
        x, y, th = unicycle_step(x, y, th, v, w, dt)
    assert worst_u <= 1e-12 and worst_W <= 1e-12
    assert (x, y, th) == pytest.approx(tuple(sim.pose[-1]), abs=1e-12)
    assert max(abs(sim.u[-64:, 1])) > 0.15  # past the jump at 15 s: the comparison covers the turn


class Clocks:
    """The controller host's two clocks, set by the test: wall (Unix s) and monotonic (s)."""

    def __init__(self, wall=T0, mono=5000.0):
        self.wall, self.mono = wall, mono

    def tick(self, dt):
        self.wall += dt
        self.mono += dt


def feed(loop, clocks, seconds, source, rate=120.0, may_stop=False):
    """Poses at ``rate`` captured by ``source()`` (a clock), received now; counts what was taken."""
    from adp_service.controller import intake_pose

    taken = 0
    for _ in range(int(seconds * rate)):
        clocks.tick(1 / rate)
        c = source()
        data = encode(pose(0.5, 0.0, 1.5, c))
        try:
            intake_pose(loop, data, "qbot1", clocks.wall, clocks.mono, 1.0)
            taken += 1
        except MessageRejected:
            pass
        assert not loop.check_stale(clocks.mono) or may_stop
    return taken


@pytest.mark.parametrize("step", [-3600.0, +3600.0])
def test_a_wall_clock_step_neither_fakes_nor_delays_the_stop(step):
    loop, cfg = make_loop("bc")
    clocks = Clocks()
    assert feed(loop, clocks, 1.0, lambda: clocks.wall) == 120
    clocks.wall += step  # NTP, a laptop resuming: the poses stop at the same moment
    assert not loop.check_stale(clocks.mono + cfg.controller.pose_timeout - 0.01)  # not faked
    assert loop.check_stale(clocks.mono + cfg.controller.pose_timeout + 0.01)  # not delayed
    assert loop.mode == "stale"


def test_a_wall_clock_step_with_poses_flowing_does_not_fake_a_stop():
    # the watchdog runs on the monotonic clock: a step of the wall clock between two poses is no gap
    loop, cfg = make_loop("bc")
    clocks = Clocks()
    feed(loop, clocks, 1.0, lambda: clocks.wall)
    clocks.wall += 3600.0
    clocks.tick(1 / 120)
    assert not loop.check_stale(clocks.mono)


@pytest.mark.parametrize("step", [-3600.0, +3600.0])
def test_a_step_of_the_sources_clock_stops_the_robot_at_most_briefly(step):
    # the source shares the host's clock, so its capture times step too: a new stream, taken once
    # the old one is gone: GONE (0.5 s) for a step back, AHEAD_GONE (3 s) for a step ahead (a
    # forger's poses run ahead); the robot stops meanwhile, and tracks again after
    from adp_service.pose_streams import AHEAD_GONE, GONE

    loop, cfg = make_loop("bc")
    clocks = Clocks()
    feed(loop, clocks, 1.0, lambda: clocks.wall)
    clocks.wall += step
    gap = GONE if step < 0 else AHEAD_GONE
    taken = feed(loop, clocks, gap + 1.0, lambda: clocks.wall, may_stop=True)
    assert loop.mode == "tracking"
    assert taken >= (1.0 - 0.05) * 120


def test_a_burst_of_future_stamps_does_not_lock_out_the_real_poses():
    loop, cfg = make_loop("bc")
    clocks = Clocks()
    from adp_service.controller import intake_pose

    real_taken = fake_taken = 0
    for k in range(600):
        clocks.tick(1 / 120)
        for fake in (False, True) if k % 6 == 3 else (False,):
            c = clocks.wall + (0.45 if fake else -0.002)
            data = encode(pose(0.5 + 0.3 * fake, 0.0, 1.5, c, stamp=clocks.wall))
            try:
                intake_pose(loop, data, "qbot1", clocks.wall, clocks.mono, 1.0)
                fake_taken += fake
                real_taken += not fake
            except MessageRejected as e:
                assert fake and e.reason == "outlier", (k, fake, e)
    assert (real_taken, fake_taken) == (600, 0)
    assert loop.mode == "tracking" and loop.conflicts == 0


def test_two_streams_claiming_the_robot_stop_it_until_one_is_left():
    from adp_service.controller import StreamConflict, intake_pose

    loop, cfg = make_loop("bc")
    clocks = Clocks()
    feed(loop, clocks, 1.0, lambda: clocks.wall)
    stops = []
    for _ in range(240):  # a second source 0.3 s ahead at the same rate, for 2 s
        clocks.tick(1 / 120)
        for c in (clocks.wall, clocks.wall + 0.3):
            data = encode(pose(0.5, 0.0, 1.5, c, stamp=clocks.wall))
            try:
                intake_pose(loop, data, "qbot1", clocks.wall, clocks.mono, 1.0)
            except StreamConflict as e:
                stops.append(e.stopped)
            except MessageRejected:
                pass
    assert stops.count(True) == 1 and len(stops) > 100
    assert loop.mode == "stale" and loop.last_cmd == (0.0, 0.0) and loop.conflicts == 1
    feed(loop, clocks, 1.5, lambda: clocks.wall)  # the second source went away
    assert loop.mode == "tracking"


def test_running_summary_equals_the_figures_from_the_whole_history():
    import random

    from adp_service.core.metrics import PAPER_PERIODS, RunningSummary, period_integral, settle_time

    rng = random.Random(7)
    for trial in range(20):
        rs = RunningSummary(PAPER_PERIODS, 0.05)
        t, jc, je, hist = rng.uniform(-1, 5), 0.0, 0.0, []
        for _ in range(rng.choice([1, 2, 50, 4000, 9000])):
            t += rng.choice([1 / 120, 1 / 60, 0.3, 1.0])
            jc += rng.uniform(0, 0.01)
            je += rng.uniform(0, 0.02)
            e = rng.choice([0.01, 0.04, 0.06, 0.5]) if rng.random() < 0.3 else 0.01
            hist.append((t, jc, je, e))
            rs.add(t, jc, je, e)
        s = rs.summary()
        if len(hist) < 2:
            assert s["settle_s"] is None and s["Jc"] == [0.0, 0.0]
            continue
        h = list(zip(*hist))
        assert s["Jc"] == [period_integral(h[0], h[1], p) for p in PAPER_PERIODS.values()], trial
        assert s["Je"] == [period_integral(h[0], h[2], p) for p in PAPER_PERIODS.values()], trial
        assert s["settle_s"] == settle_time(h[0], h[3], 0.05), trial
        assert (s["final_err"], s["t_end"]) == (hist[-1][3], hist[-1][0])


class Pub:
    """A publisher stand-in that keeps what was put (unit level: no network)."""

    def __init__(self):
        self.items = []

    def put(self, payload):
        self.items.append(payload)


def controller_with_clocks(tmp_path):
    from adp_service.controller import Controller

    cfg = load_config(None)
    clocks = Clocks()
    ctl = Controller(
        cfg, tmp_path, threading.Event(), 30.0, wall=lambda: clocks.wall, mono=lambda: clocks.mono
    )
    ctl.pubs = {r: (Pub(), Pub(), Pub()) for r in ctl.loops}
    return ctl, cfg, clocks


@pytest.mark.parametrize("step", [-3600.0, +3600.0])
def test_the_controllers_watchdog_runs_on_its_monotonic_clock(tmp_path, step):
    # the node's own wiring, clocks injected: poses in through intake, the watchdog through tick
    from adp_service.messages import WheelCommand, decode

    ctl, cfg, clocks = controller_with_clocks(tmp_path)
    cmd = ctl.pubs["qbot1"][0]
    for _ in range(120):
        clocks.tick(1 / 120)
        c = clocks.wall
        ctl.intake("adp/robots/qbot1/pose", encode(pose(0.5, 0.0, 1.5, c)))
        ctl.tick()
    assert len(cmd.items) == 120 and not any(decode(b).stop for b in cmd.items)
    clocks.wall += step  # the wall clock steps as the poses stop
    clocks.mono += cfg.controller.pose_timeout - 0.01
    ctl.tick()
    assert len(cmd.items) == 120  # not faked
    clocks.mono += 0.02
    ctl.tick()
    stops = [decode(b) for b in cmd.items[120:]]
    assert len(stops) == 1 and isinstance(stops[0], WheelCommand) and stops[0].stop  # not delayed
    ctl.node.close()
