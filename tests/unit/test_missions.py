"""Missions without a network: the state machine, request validation, lead-ins, and the service
loop closed around an exact unicycle (follow, pause/resume, stop, a second mission), checked
against the sampled simulation of the same mission."""

from __future__ import annotations

import math

import msgspec
import pytest

from adp_service.config import decode_config
from adp_service.core import DiffDrive, Limits, make_law, simulate_sampled, unicycle_step
from adp_service.messages import MissionFollow, Pose
from adp_service.missions import (
    MissionMachine,
    MissionRefused,
    named_trajectory,
    plan_follow,
    route,
)
from adp_service.service import MissionLoop

T0 = 1_700_000_000.0
LIMITS = Limits(v_max=0.7, w_max=3.14159, wheel_max=20.0)
DRIVE = DiffDrive()
HERE = (0.5, -0.2, 0.3)


def follow(**kw) -> MissionFollow:
    kw.setdefault("mission", "m1")
    return MissionFollow(schema=1, robot="qbot1", seq=1, stamp=T0, **kw)


def plan(req, pose=HERE, laws=("adp_fxt",)):
    return plan_follow(req, pose, LIMITS, DRIVE, laws, T0)


# --- the state machine ----------------------------------------------------------------------------


def test_transitions_follow_the_table_and_refusals_change_nothing():
    m = MissionMachine()
    for refused, reason in (
        ("pause", "no_mission"),
        ("resume", "not_paused"),
        ("stop", "no_mission"),
    ):
        with pytest.raises(MissionRefused) as e:
            getattr(m, refused)()
        assert e.value.reason == reason and m.state == "idle" and m.mission == ""
    assert m.follow("a") == ("idle", "following") and m.mission == "a"
    with pytest.raises(MissionRefused) as e:
        m.follow("b")
    assert e.value.reason == "busy" and "'a'" in e.value.detail and m.mission == "a"
    with pytest.raises(MissionRefused):
        m.resume()
    assert m.pause() == ("following", "paused")
    with pytest.raises(MissionRefused):
        m.pause()
    assert m.resume() == ("paused", "following")
    assert m.complete() == ("following", "done") and m.why == "completed"
    with pytest.raises(MissionRefused):
        m.stop()
    assert m.follow("b") == ("done", "following")
    assert m.fail("stale") == ("following", "failed") and m.why == "stale"
    assert m.follow("c") == ("failed", "following")
    m.pause()
    assert m.follow("d", replace=True) == ("paused", "following") and m.mission == "d"
    assert m.stop() == ("following", "done")


# --- validation -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kw, reason, words",
    [
        ({}, "bad_request", "exactly one"),
        (
            {"trajectory": "figure-eight", "csv": "t,x,y\n0,0,0\n1,1,0\n"},
            "bad_request",
            "exactly one",
        ),
        ({"trajectory": "figure-eight", "law": "bc"}, "bad_request", "law 'bc'"),
        ({"trajectory": "figure-eight", "t_offset": 40.0}, "bad_request", "t_offset"),
        ({"trajectory": "figure-eight", "start_at": T0 + 7200}, "bad_request", "ahead"),
        ({"csv": "t,x,y\n0,0,0\n2,0.2,0\n1,0.3,0\n"}, "bad_trajectory", "line 4"),
        ({"csv": "t,x,y\n0,0,0\n1,nan,0\n"}, "bad_trajectory", "line 3"),
        ({"csv": "t,x,y\n0,0,0\n1,0.1,0\n# fast\n2,1.1,0\n"}, "bad_trajectory", "line 3: v = 1"),
        ({"csv": "t,x,y,theta,v,w\n0,0,0,0,0.3,0\n1,0.3,0,0,0.3,4\n"}, "bad_trajectory", "line 3"),
        ({"csv": "t,x,y,theta,v,w\n0,0,0,0,0.6,2.5\n"}, "bad_trajectory", "two rows"),
        (
            {"csv": "t,x,y,theta,v,w\n0,0,0,0,0.6,2.5\n1,0.6,0,0,0.6,2.5\n"},
            "bad_trajectory",
            "line 2",
        ),
        ({"waypoints": [(1.0, 0.0, 0.3), (1.0, 1.0, 0.9)]}, "bad_trajectory", "waypoint 1"),
        ({"waypoints": [(1.0, 0.0, 0.0)]}, "bad_trajectory", "waypoint 0"),
        ({"waypoints": [(0.5, -0.2, 0.3)]}, "bad_trajectory", "where the robot is"),
    ],
)
def test_bad_follow_requests_are_refused_naming_what_is_wrong(kw, reason, words):
    with pytest.raises(MissionRefused) as e:
        plan(follow(**kw))
    assert e.value.reason == reason and words in e.value.detail, e.value


def test_no_pose_yet_is_refused():
    with pytest.raises(MissionRefused) as e:
        plan_follow(follow(trajectory="figure-eight"), None, LIMITS, DRIVE, ("adp_fxt",), T0)
    assert e.value.reason == "no_pose"


def test_a_named_trajectory_beyond_a_small_robots_limits_is_refused_with_its_time():
    slow = Limits(v_max=0.1, w_max=3.0, wheel_max=20.0)
    with pytest.raises(MissionRefused) as e:
        plan_follow(
            follow(trajectory="paper-exp", start="here"), HERE, slow, DRIVE, ("adp_fxt",), T0
        )
    assert e.value.reason == "bad_trajectory" and "at trajectory time 0.00 s" in e.value.detail


# --- trajectories that start where the robot is ---------------------------------------------


def close(a, b, tol=1e-9):
    return all(abs(p - q) <= tol for p, q in zip(a, b))


def test_here_moves_the_trajectory_onto_the_robot():
    p = plan(follow(trajectory="figure-eight", start="here", t_offset=5.0, duration=10.0))
    r = p.reference.sample(0.0)
    assert close((r.x, r.y, r.theta), HERE) and p.length == pytest.approx(10.0) and p.lead_in == 0
    # rigid: distances between points are those of the original
    fe = named_trajectory("figure-eight")
    a, b = p.reference.sample(3.0), p.reference.sample(7.0)
    c, d = fe.sample(8.0), fe.sample(12.0)
    assert math.hypot(a.x - b.x, a.y - b.y) == pytest.approx(math.hypot(c.x - d.x, c.y - d.y))
    assert (a.v, a.w) == pytest.approx((c.v, c.w))


@pytest.mark.parametrize("name", ["figure-eight", "paper-exp"])
def test_lead_in_starts_at_the_robot_and_ends_on_the_trajectory(name):
    p = plan(follow(trajectory=name, duration=12.0))
    ref = named_trajectory(name)
    r0, end = p.reference.sample(0.0), ref.sample(0.0)
    assert close((r0.x, r0.y, r0.theta), HERE) and (r0.v, r0.w) != (0.0, 0.0)
    t = p.lead_in
    assert t > 0 and p.length == pytest.approx(t + 12.0)
    before, after = p.reference.sample(t - 1e-9), p.reference.sample(t)
    assert close((before.x, before.y), (end.x, end.y), 1e-6)
    assert math.cos(before.theta - end.theta) == pytest.approx(1.0)
    assert close((after.x, after.y, after.theta), (end.x, end.y, end.theta))
    # speeds of the lead-in within half the robot's limits
    k = 0
    while k * 0.01 < t:
        s = p.reference.sample(k * 0.01)
        assert abs(s.v) <= 0.5 * LIMITS.v_max + 1e-12 and abs(s.w) <= 0.5 * LIMITS.w_max + 1e-12
        k += 1


def test_a_waypoint_route_visits_each_point_and_holds_at_the_last():
    pts = [(1.0, -0.2, 0.3), (1.0, 0.8, 0.2)]
    p = plan(follow(waypoints=pts))
    legs = 0.5 / 0.3 + 1.0 / 0.2
    turns = abs(math.atan2(0, 1) - 0.3) + math.pi / 2
    assert p.length == pytest.approx(legs + turns / 1.0)
    seen = [p.reference.sample(k * 0.01) for k in range(int(p.length * 100) + 1)]
    for x, y, _ in pts:
        assert min(math.hypot(s.x - x, s.y - y) for s in seen) < 2e-3
    last = p.reference.sample(p.length + 5)
    assert close((last.x, last.y), (1.0, 0.8), 1e-9) and (last.v, last.w) == (0.0, 0.0)


def test_route_skips_legs_the_robot_is_on():
    ref, t = route((0.0, 0.0, 0.0), [(0.001, 0.0, 0.2)], 1.0)
    assert ref is None and t == 0.0


# --- the service loop, closed around an exact unicycle -------------------------------------

CFG = decode_config(b'[controller]\nmode = "service"\nlaw = "adp_fxt"\n')


def make_loop():
    adp, bc = CFG.gains()
    law = make_law("adp_fxt", adp, bc)
    return MissionLoop(CFG.robots[0], law, CFG, adp.R, adp.Q), law


class Plant:
    """The robot: an exact unicycle at the pose rate, fed the loop's commands."""

    def __init__(self, loop, x0=HERE, rate=100.0):
        self.loop, self.state, self.dt, self.t = loop, x0, 1.0 / rate, T0
        self.cmds: list[tuple[float, float, float]] = []  # (time, v, w)
        self.ts: list[float] = []  # the loop's trajectory time after each pose

    def run(self, seconds):
        for _ in range(int(round(seconds / self.dt))):
            x, y, th = self.state
            p = Pose(
                schema=1,
                robot="qbot1",
                seq=1,
                stamp=self.t,
                x=x,
                y=y,
                theta=th,
                capture_time=self.t,
            )
            v, w, _, _, stop = self.loop.on_pose(p, self.t)
            v, w = (0.0, 0.0) if stop else (v, w)
            self.cmds.append((self.t, v, w))
            self.ts.append(self.loop.t)
            self.state = unicycle_step(x, y, th, v, w, self.dt)
            self.t += self.dt


def test_idle_holds_still_and_a_mission_completes_like_its_sampled_simulation():
    loop, law = make_loop()
    plant = Plant(loop)
    plant.run(0.5)
    assert loop.machine.state == "idle" and all((v, w) == (0, 0) for _, v, w in plant.cmds)
    W0 = loop.W
    loop.follow(follow(trajectory="figure-eight", start="here", duration=10.0), T0)
    x0, ref, length = loop.last_pose, loop.plan.reference, loop.plan.length
    plant.run(11.0)
    assert loop.machine.state == "done" and loop.mode == "idle"
    (res,) = loop.results
    assert res.outcome == "completed" and res.mission == "m1"
    sim = simulate_sampled(
        law,
        ref,
        x0,
        length,
        100.0,
        R=loop.R,
        Q=loop.Q,
        W0=W0,
        limits=CFG.robots[0].limits,
        drive=CFG.robots[0].drive,
    )
    assert res.Jc == pytest.approx(sim.Jc[-1], rel=0.01)
    assert res.Je == pytest.approx(sim.Je[-1], rel=0.05, abs=1e-6)
    assert res.final_err == pytest.approx(sim.err_norm[-1], abs=1e-3)
    # after the end: still, and a second mission may start at once
    assert all((v, w) == (0, 0) for t, v, w in plant.cmds[-50:])
    loop.follow(follow(mission="m2", csv="t,x,y\n0,1,0\n5,1.5,0\n10,1.5,0.5\n"), T0)
    assert loop.machine.state == "following" and loop.machine.mission == "m2"


def following(seconds):
    """A loop and its plant, ``seconds`` into a 10 s figure-eight started where the robot is."""
    loop, _ = make_loop()
    plant = Plant(loop)
    plant.run(0.2)
    loop.follow(follow(trajectory="figure-eight", start="here", duration=10.0), T0)
    plant.run(seconds)
    return loop, plant


def test_pause_holds_the_clock_and_the_weights_and_resume_goes_on_without_a_jump():
    loop, plant = following(3.0)
    t_pause, W_pause, Jc_pause = loop.t, loop.W, loop.cost.Jc
    v_before = plant.cmds[-1][1]
    loop.pause()
    assert loop.machine.state == "paused"
    n = len(plant.cmds)
    plant.run(2.0)
    assert all((v, w) == (0, 0) for _, v, w in plant.cmds[n:])
    assert loop.t == t_pause and loop.W == W_pause and loop.cost.Jc == Jc_pause
    loop.resume(plant.t)
    n = len(plant.cmds)
    plant.run(0.5)
    # the clock goes on from where it held: its first step after resume is at t_pause
    assert plant.ts[n] == pytest.approx(t_pause, abs=1e-9)
    assert plant.ts[n + 10] == pytest.approx(t_pause + 0.1, abs=1e-6)
    # no jump: the command after resume is within one step of where it was before the pause
    v_after = plant.cmds[n][1]
    assert abs(v_after - v_before) < 0.05, (v_before, v_after)
    assert loop.error() < 0.02


def test_stop_ends_the_mission_and_stale_poses_fail_it():
    loop, plant = following(1.0)
    loop.stop()
    assert loop.machine.state == "done" and loop.results[-1].outcome == "stopped"
    loop.follow(follow(mission="m2", trajectory="figure-eight", start="here"), T0)
    plant.run(1.0)
    assert loop.check_stale(plant.t + 0.5)  # no pose for 0.5 s: held
    assert not loop.check_mission(plant.t + 1.0)
    assert loop.check_mission(plant.t + 0.6 + CFG.controller.mission_stale_limit)
    assert loop.machine.state == "failed" and loop.results[-1].outcome == "failed"
    assert "stale" in loop.results[-1].why


def test_an_error_above_the_limit_fails_the_mission():
    loop, _ = make_loop()
    plant = Plant(loop, x0=(3.0, 3.0, 0.0))
    plant.run(0.1)
    loop.follow(follow(trajectory="figure-eight", start="absolute"), T0)
    plant.run(0.1)
    assert loop.machine.state == "failed" and "error" in loop.machine.why
    assert plant.cmds[-1][1:] == (0.0, 0.0)


def test_start_at_holds_until_then():
    loop, _ = make_loop()
    plant = Plant(loop)
    plant.run(0.1)
    loop.follow(follow(trajectory="figure-eight", start="here", start_at=T0 + 1.0), T0)
    plant.run(0.8)
    assert loop.t_start is None and all((v, w) == (0, 0) for _, v, w in plant.cmds)
    plant.run(0.5)
    assert loop.t_start is not None and loop.t_start >= T0 + 1.0 and loop.t > 0.1


def test_requests_are_msgpack_arrays_with_defaults_and_bounds():
    enc = msgspec.msgpack.encode
    from adp_service.messages import MessageRejected, decode_request

    r = decode_request(enc(["follow", 1, "qbot1", 1, T0, "m1", "figure-eight"]))
    assert isinstance(r, MissionFollow) and r.start == "lead_in" and not r.replace
    for bad, reason in (
        (enc(["follow", 2, "qbot1", 1, T0, "m1"]), "schema"),
        (enc(["follow", 1, "qbot1", 1, T0, "m 1"]), "invalid"),
        (enc(["follow", 1, "qbot1", 1, T0, "m1", "", "", [[0.0, math.nan, 0.1]]]), "invalid"),
        (enc(["warp", 1, "qbot1", 1, T0]), "invalid"),
        (b"\xc1", "malformed"),
    ):
        with pytest.raises(MessageRejected) as e:
            decode_request(bad)
        assert e.value.reason == reason


def test_replace_ends_the_running_mission_as_replaced_and_starts_the_new_one():
    loop, plant = following(2.0)
    with pytest.raises(MissionRefused):
        loop.follow(follow(mission="m2", trajectory="paper-exp"), T0)
    assert loop.machine.mission == "m1" and not loop.results
    t_before = loop.t
    loop.follow(follow(mission="m2", trajectory="figure-eight", start="here", replace=True), T0)
    (old,) = loop.results
    assert old.outcome == "replaced" and old.mission == "m1" and old.t_end == t_before
    assert loop.machine.state == "following" and loop.machine.mission == "m2"
    plant.run(1.0)
    assert 0.9 < loop.t < 1.1 and loop.error() < 0.02


def test_a_bad_replacing_request_leaves_the_running_mission_alone():
    loop, plant = following(1.0)
    with pytest.raises(MissionRefused) as e:
        loop.follow(follow(mission="m2", csv="t,x,y\n0,0,0\n1,nan,0\n", replace=True), T0)
    assert e.value.reason == "bad_trajectory"
    assert loop.machine.state == "following" and loop.machine.mission == "m1" and not loop.results
    t = loop.t
    plant.run(0.5)
    assert loop.t == pytest.approx(t + 0.5, abs=0.02)


def test_a_mission_may_run_another_configured_law_and_each_law_keeps_its_weights():
    cfg = decode_config(
        b'[controller]\nmode = "service"\nlaw = "adp_fxt"\nmission_laws = ["bc", "adp_uub"]\n'
    )
    adp, bc = cfg.gains()
    loop = MissionLoop(cfg.robots[0], make_law("adp_fxt", adp, bc), cfg, adp.R, adp.Q)
    plant = Plant(loop)
    plant.run(0.2)
    loop.follow(follow(trajectory="figure-eight", start="here", duration=3.0), T0)
    plant.run(3.5)
    W_fxt = loop.W
    assert loop.results[-1].law == "adp_fxt" and any(W_fxt)
    loop.follow(
        follow(mission="m2", trajectory="figure-eight", start="here", duration=5.0, law="adp_uub"),
        T0,
    )
    x0, ref = loop.last_pose, loop.plan.reference
    assert loop.law.name == "adp_uub" and loop.W == tuple(loop.law.initial_weights())
    assert loop.weights_of("adp_fxt") == W_fxt  # the checkpoint keeps the configured law's
    plant.run(5.5)
    res = loop.results[-1]
    assert res.law == "adp_uub" and res.outcome == "completed"
    sim = simulate_sampled(
        make_law("adp_uub", adp, bc),
        ref,
        x0,
        5.0,
        100.0,
        R=adp.R,
        Q=adp.Q,
        limits=cfg.robots[0].limits,
        drive=cfg.robots[0].drive,
    )
    assert res.Jc == pytest.approx(sim.Jc[-1], rel=0.01)
    loop.follow(follow(mission="m3", trajectory="figure-eight", start="here"), T0)
    assert loop.law.name == "adp_fxt" and loop.W == W_fxt  # back, with its own weights
    with pytest.raises(MissionRefused) as e:
        loop.follow(
            follow(mission="m4", trajectory="paper-exp", law="adp_fxt_nh", replace=True), T0
        )
    assert e.value.reason == "bad_request" and "served: adp_fxt, bc, adp_uub" in e.value.detail


def test_every_named_trajectory_has_a_mission_length_and_no_other():
    from adp_service.core import TRAJECTORIES
    from adp_service.missions import NAMED

    assert set(NAMED) == set(TRAJECTORIES)
