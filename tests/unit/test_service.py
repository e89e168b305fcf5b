"""The controller's mission side without a network: a real Controller in service mode, its
MissionService fed request payloads, poses and LinkStats on injected clocks.  A request while
the controller stops, for a robot it does not own, or on a robot whose UDP link is silent is
refused and changes nothing; a silent link fails the running mission; fuzzed payloads never
raise and never disturb a running mission."""

from __future__ import annotations

import threading

import msgspec
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from adp_service.config import decode_config
from adp_service.controller import Controller
from adp_service.core import unicycle_step
from adp_service.messages import (
    SCHEMA_VERSION,
    MissionFollow,
    MissionPause,
    MissionStatus,
    MissionStop,
    decode_request,
)
from adp_service.service import WILDCARD_ROBOT, LinkWatch

from .. import samples

T0 = 1_700_000_000.0
KEY = "adp/robots/qbot1/mission"


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def wall(self) -> float:
        return T0 + self.t

    def mono(self) -> float:
        return self.t


def make(tmp_path):
    clock = Clock()
    cfg = decode_config(b'[controller]\nmode = "service"\nrate_check = false\n')
    ctl = Controller(cfg, tmp_path, threading.Event(), wall=clock.wall, mono=clock.mono)
    assert ctl.service is not None
    return ctl, ctl.service, ctl.loops["qbot1"], clock


def req(cls, clock, **kw) -> bytes:
    return msgspec.msgpack.encode(cls(**samples.header(stamp=clock.wall()), **kw))


def follow(clock, mission="m1", **kw) -> bytes:
    kw.setdefault("trajectory", "figure-eight")
    kw.setdefault("start", "here")
    return req(MissionFollow, clock, mission=mission, **kw)


def pose(svc, loop, clock, dt=0.0) -> None:
    """One pose of the robot (an exact unicycle driven by the loop's last command over ``dt``)."""
    x, y, th = unicycle_step(*loop_state.setdefault(id(loop), (0.0, 0.0, 0.0)), *loop.last_cmd, dt)
    loop_state[id(loop)] = (x, y, th)
    p = samples.pose(clock.wall(), x=x, y=y, theta=th)
    with svc.ctl.locks["qbot1"]:
        loop.on_pose(p, clock.mono())
        svc.after_pose("qbot1", loop)


loop_state: dict[int, tuple[float, float, float]] = {}


def run(svc, loop, clock, seconds, rate=50.0) -> None:
    for _ in range(max(1, int(round(seconds * rate)))):
        clock.t += 1.0 / rate
        pose(svc, loop, clock, 1.0 / rate)
        svc.tick(clock.mono())


def one(svc, payload, key=KEY):
    (got,) = svc.handle("qbot1", key, payload)
    return got[1]


def test_a_request_during_shutdown_is_refused_and_the_running_mission_is_in_the_summary(
    tmp_path,
):
    ctl, svc, loop, clock = make(tmp_path)
    pose(svc, loop, clock)
    assert one(svc, follow(clock)).accepted
    run(svc, loop, clock, 1.0)
    svc.close("SIGTERM")
    assert loop.machine.state == "done"
    (m,) = ctl.summary()["robots"]["qbot1"]["missions"]
    assert m["outcome"] == "stopped" and "SIGTERM" in m["why"] and m["t_end"] > 0.5
    for payload in (follow(clock, "m2"), req(MissionStop, clock), req(MissionPause, clock)):
        r = one(svc, payload)
        assert not r.accepted and r.reason == "shutting_down", r
    assert loop.machine.state == "done" and loop.machine.mission == "m1"
    assert one(svc, req(MissionStatus, clock)).accepted  # status still answers
    assert len(ctl.summary()["robots"]["qbot1"]["missions"]) == 1


def test_a_robot_not_owned_here_refuses_what_would_change_it(tmp_path):
    _, svc, loop, clock = make(tmp_path)
    pose(svc, loop, clock)
    owned = {"qbot1": False}
    svc.owns = lambda r: owned[r]
    r = one(svc, follow(clock))
    assert not r.accepted and r.reason == "not_owned" and "qbot1" in r.detail, r
    assert loop.machine.state == "idle"
    assert one(svc, req(MissionStatus, clock)).accepted
    owned["qbot1"] = True
    assert one(svc, follow(clock)).accepted and loop.machine.state == "following"
    owned["qbot1"] = False
    r = one(svc, req(MissionStop, clock))
    assert r.reason == "not_owned" and loop.machine.state == "following"


def link(svc, clock, sent, acked, lost=0) -> None:
    msg = samples.link_stats(clock.wall(), sent=sent, acked=acked, lost=lost)
    svc.on_link("qbot1", msgspec.msgpack.encode(msg))


def test_a_silent_udp_link_fails_the_mission_and_refuses_follow_until_it_is_back(tmp_path):
    _, svc, loop, clock = make(tmp_path)
    pose(svc, loop, clock)
    link(svc, clock, 100, 100)
    assert one(svc, follow(clock)).accepted
    sent = 100
    for _ in range(10):  # acked all along: the mission goes on
        run(svc, loop, clock, 0.5)
        sent += 25
        link(svc, clock, sent, sent)
    assert loop.machine.state == "following"
    start = clock.t
    while loop.machine.state == "following" and clock.t - start < 10:
        run(svc, loop, clock, 0.5)
        sent += 25
        link(svc, clock, sent, 350, lost=sent - 350)  # nothing acknowledged any more
    assert loop.machine.state == "failed" and "link lost" in loop.machine.why
    limit = svc.link_limit  # mission_stale_limit, 2 s by default
    assert limit == 2.0 and limit < clock.t - start < limit + 1.5
    (res,) = loop.history
    assert res["outcome"] == "failed" and "link lost" in res["why"]
    r = one(svc, follow(clock, "m2"))
    assert not r.accepted and r.reason == "no_link" and "acknowledged no frame" in r.detail, r
    assert loop.machine.state == "failed"
    link(svc, clock, sent + 25, 351, lost=sent - 350)  # one acknowledged: the link is back
    assert one(svc, follow(clock, "m2")).accepted


def test_link_watch_starts_afresh_when_the_bridge_restarts():
    w = LinkWatch()
    w.update(10, 10, 0, 0.0)
    w.update(30, 10, 20, 1.0)
    assert w.lost_for(3.0) == 2.0
    w.update(5, 0, 0, 3.5)  # counts went down: another bridge
    assert w.lost_for(10.0) == 0.0
    w.update(20, 0, 0, 4.0)  # sent, none acked yet: silent from here
    assert w.lost_for(5.0) == 1.0
    w.update(40, 18, 0, 5.0)
    assert w.lost_for(9.0) == 0.0
    w.update(40, 18, 0, 9.5)  # nothing sent: not silent
    assert w.lost_for(12.0) == 0.0


FIELDS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.floats(allow_nan=True),
    st.text(max_size=40),
    st.binary(max_size=40),
    st.lists(st.floats(allow_nan=True), max_size=4),
)
TAGS = st.sampled_from(["follow", "pause", "resume", "stop", "status", "mission_reply", "x"])


@st.composite
def payloads(draw, clock):
    kind = draw(st.integers(0, 3))
    if kind == 0:
        return draw(st.binary(max_size=200))
    head = [
        draw(TAGS),
        draw(st.sampled_from([SCHEMA_VERSION, SCHEMA_VERSION + 1, 0, -1])),
        draw(st.sampled_from(["qbot1", "qbot2", WILDCARD_ROBOT, "", "q" * 40])),
        draw(st.integers(-5, 2**40)),
        clock.wall() + draw(st.sampled_from([0.0, -100.0, 10.0, float("nan")])),
    ]
    if kind == 1:
        return msgspec.msgpack.encode(head + draw(st.lists(FIELDS, max_size=12)))
    if kind == 2:  # a follow with one field changed
        base = msgspec.msgpack.decode(follow(clock, "fz", replace=draw(st.booleans())))
        i = draw(st.integers(0, len(base) - 1))
        base[i] = draw(FIELDS)
        return msgspec.msgpack.encode(base)
    return msgspec.msgpack.encode(draw(FIELDS))


def test_fuzzed_requests_never_raise_and_leave_a_running_mission_alone(tmp_path):
    _, svc, loop, clock = make(tmp_path)
    pose(svc, loop, clock)
    assert one(svc, follow(clock)).accepted
    run(svc, loop, clock, 1.0)
    seen: dict[str, int] = {}

    @settings(
        max_examples=300,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(data=st.data())
    def check(data):
        payload = data.draw(payloads(clock))
        key = data.draw(st.sampled_from([KEY, "adp/robots/*/mission", "adp/robots/qbot2/mission"]))
        robot = {"adp/robots/*/mission": "*", "adp/robots/qbot2/mission": "qbot2"}.get(key, "qbot1")
        before = (loop.machine.state, loop.machine.mission, loop.t, loop.W, loop.plan)
        replies = svc.handle(robot, key, payload)  # never raises
        assert replies
        for _, r in replies:
            msgspec.msgpack.encode(r)  # every reply encodes
            seen[r.reason] = seen.get(r.reason, 0) + 1
        after = (loop.machine.state, loop.machine.mission, loop.t, loop.W, loop.plan)
        if after != before:  # only a well-formed, accepted request that changes state may
            assert robot == "qbot1" and all(r.accepted for _, r in replies)
            assert not isinstance(decode_request(payload), MissionStatus)
            changed.append(after[:2])
        run(svc, loop, clock, 0.04)
        assert loop.machine.state != "failed", loop.machine.why

    changed: list = []
    check()
    assert len(changed) < 20, changed
    assert sum(v for k, v in seen.items() if k) > 200, seen  # mostly refused


def test_the_summary_says_whose_figures_the_robot_lines_are_and_lists_every_mission(tmp_path):
    from adp_service.launcher import format_summary

    ctl, svc, loop, clock = make(tmp_path)
    pose(svc, loop, clock)
    for m in ("trial1", "trial2"):
        assert one(svc, follow(clock, m, duration=1.0)).accepted
        run(svc, loop, clock, 1.5)
    assert one(svc, follow(clock, "trial3")).accepted
    run(svc, loop, clock, 0.5)
    svc.close("SIGTERM")
    robot = ctl.summary()["robots"]["qbot1"]
    robot.update(Jc=[1.0, 0.0], Je=[0.1, 0.0])
    text = format_summary(
        {
            "run_dir": "r",
            "robots": {"qbot1": robot},
            "periods": ["0-30s", "30-60s"],
            "keys": {},
            "rejected": 0,
            "dropped": 0,
        }
    )
    assert "J_c (mission trial3)" in text and "settle time (mission trial3, |z| < 0.05" in text, (
        text
    )
    got = [ln.split(":")[0].strip() for ln in text.splitlines() if "    mission " in ln]
    assert got == ["mission trial1", "mission trial2", "mission trial3"], text
    assert "trial1: completed" in text and "trial3: stopped (controller stopping (SIGTERM))" in text


def test_with_a_standby_in_the_lab_only_the_owner_takes_missions(tmp_path):
    """A service that stands by for a robot refuses missions for it (not_owned) until it owns
    it: the hook is the controller's ownership, not a stand-in."""
    clock = Clock()
    cfg = decode_config(
        b'[controller]\nmode = "service"\nrate_check = false\nname = "standby"\n'
        b'owns = []\nstandby_for = ["qbot1"]\n'
    )
    ctl = Controller(cfg, tmp_path, threading.Event(), wall=clock.wall, mono=clock.mono)
    svc, loop = ctl.service, ctl.loops["qbot1"]
    assert svc.owns is not None and not ctl.own.drives("qbot1")
    pose(svc, loop, clock)
    r = one(svc, follow(clock))
    assert not r.accepted and r.reason == "not_owned", r
    assert loop.machine.state == "idle"
    single = Controller(
        decode_config(b'[controller]\nmode = "service"\nrate_check = false\n'),
        tmp_path / "one",
        threading.Event(),
        wall=clock.wall,
        mono=clock.mono,
    )
    assert single.service.owns is None  # one controller: every robot it serves is its own
