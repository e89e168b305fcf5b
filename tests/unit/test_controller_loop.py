"""The controller's per-robot loop, driven without a network: closed loop, stale poses, ordering."""

import math

import pytest

from adp_service.config import load_config
from adp_service.controller import RobotLoop, make_reference
from adp_service.core import DiffDrive, make_law, unicycle_step
from adp_service.messages import MessageRejected, Pose

T0 = 1_700_000_000.0


def make_loop(law="bc", duration=60.0):
    cfg = load_config(None)
    adp, bc = cfg.gains()
    return RobotLoop(cfg.robots[0], make_law(law, adp, bc), make_reference(cfg), duration, cfg, adp.R, adp.Q), cfg


def pose(x, y, th, t):
    return Pose(schema=1, robot="qbot1", seq=1, stamp=t, x=x, y=y, theta=th, capture_time=t)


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
    W, cmd, n = loop.W, loop.last_cmd, len(loop.hist)
    with pytest.raises(MessageRejected) as e:
        loop.on_pose(pose(0.6, 0.0, math.pi / 2, T0), T0 + 0.11)
    assert e.value.reason == "order"
    assert (loop.W, loop.last_cmd, len(loop.hist)) == (W, cmd, n)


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
    sim = simulate_sampled(law_, paper_sim_reference(), x0, duration, rate, R=adp.R, Q=adp.Q,
                           limits=robot.limits, drive=robot.drive)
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
