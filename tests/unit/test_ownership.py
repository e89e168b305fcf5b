"""Ownership decisions (adp_service.ownership.Claims), the bridge's fence (robot_bridge.fence),
and the handover state a standby goes on from: pure, no network."""

from __future__ import annotations

import threading

import pytest

from adp_service.config import ConfigError, decode_config, load_config
from adp_service.messages import SCHEMA_VERSION, Handover, decode_as, encode
from adp_service.ownership import Claims, adopt, handover_of
from robot_bridge.fence import Fence

ROBOT = "qbot1"


def handover(owner="primary", epoch=1, mode="tracking", priority=10, seq=1) -> Handover:
    return Handover(
        schema=SCHEMA_VERSION,
        robot=ROBOT,
        seq=seq,
        stamp=1000.0,
        owner=owner,
        priority=priority,
        epoch=epoch,
        law="adp_fxt",
        mode=mode,
        t=3.0,
        pose_time=1000.0,
        W=[0.5, 0.25],
        u=(0.1, 0.2),
        Jc=1.0,
        Je=2.0,
        e_last=0.5,
        m_n=3,
        m_first=(0.0, 0.0, 0.0),
        m_prev=(3.0, 1.0, 2.0),
        m_err=0.2,
        m_at=[],
        m_flags=(False, True),
        m_settle=None,
    )


# --- the fence ----------------------------------------------------------------------------------


def test_fence_takes_a_higher_epoch_and_refuses_a_lower_one_or_another_owner():
    f = Fence()
    assert f.accept(ROBOT, "primary", 1, 10.0) is None
    assert f.accept(ROBOT, "primary", 1, 10.1) is None
    assert f.accept(ROBOT, "standby", 2, 10.4) is None  # a takeover
    r = f.accept(ROBOT, "primary", 1, 10.5)  # the old owner wakes up
    assert r is not None and r.reason == "fenced_epoch"
    r = f.accept(ROBOT, "other", 2, 10.6)  # a rival at the same epoch
    assert r is not None and r.reason == "fenced_owner"
    assert f.owner(ROBOT) == ("standby", 2)
    snap = f.snapshot(ROBOT)
    assert snap["refused_by_reason"] == {"fenced_epoch": 1, "fenced_owner": 1}
    assert snap["refused_by_owner"] == {"primary": 1, "other": 1}
    assert snap["accepted_by_owner"] == {"primary": 2, "standby": 1}
    (h,) = snap["handovers"]
    assert (h["from"], h["to"], h["epoch"]) == ("primary", "standby", 2)
    assert h["gap_s"] == pytest.approx(0.3)


def test_fence_counts_stops_applied_to_a_moving_robot_only():
    f = Fence()
    f.watchdog(ROBOT, 1.0)  # never moved: not a stop
    f.accept(ROBOT, "", 0, 2.0, stop=True)  # a stop to a robot at rest
    f.accept(ROBOT, "", 0, 3.0)
    f.accept(ROBOT, "", 0, 4.0, stop=True)
    f.accept(ROBOT, "", 0, 5.0)
    f.watchdog(ROBOT, 6.0)
    f.watchdog(ROBOT, 7.0)  # already stopped
    assert [(s["t"], s["cause"]) for s in f.snapshot(ROBOT)["stops"]] == [
        (4.0, "command"),
        (6.0, "watchdog"),
    ]


def test_fence_lets_a_controller_without_ownership_through_until_an_owner_is_heard():
    f = Fence()
    assert f.accept(ROBOT, "", 0, 1.0) is None
    assert f.accept(ROBOT, "primary", 1, 2.0) is None
    assert f.accept(ROBOT, "", 0, 3.0).reason == "fenced_epoch"
    assert f.accept("qbot2", "", 0, 3.0) is None  # robots are fenced one by one


# --- the decisions ------------------------------------------------------------------------------


def claims(name="standby", priority=5, owns=(), standby_for=("*",), timeout=0.3) -> Claims:
    return Claims(name, priority, owns, standby_for, [ROBOT], timeout)


def test_an_owner_with_no_live_rival_takes_the_robot_at_one_more_than_any_epoch_heard():
    c = claims("primary", 10, owns=("*",), standby_for=())
    assert c.begin({}, {}) == {ROBOT: None}
    assert c.owns_now(ROBOT) and c.epoch(ROBOT) == 1
    c = claims("primary", 10, owns=("*",), standby_for=())
    h = handover("primary", epoch=4)
    assert c.begin({}, {ROBOT: h}) == {ROBOT: h} and c.epoch(ROBOT) == 5


def test_a_restarted_owner_stands_by_while_another_controller_owns_its_robot():
    c = claims("primary", 10, owns=("*",), standby_for=())
    assert c.begin({ROBOT: {"standby"}}, {ROBOT: handover("standby", 2)}) == {}
    assert not c.owns_now(ROBOT) and c.claims[ROBOT].role == "standby"
    c.on_owner_token(ROBOT, "standby", False, 1.0)  # and takes it back only as a standby would
    assert c.due(1.1) == {ROBOT: c.claims[ROBOT].latest} and c.epoch(ROBOT) == 3


def test_the_standby_takes_over_when_the_owner_token_goes_or_its_handovers_fall_silent():
    c = claims()
    c.begin({ROBOT: {"primary"}}, {})
    assert c.due(100.0) == {}  # nothing heard from the owner's handovers yet: no silence rule
    h = handover()
    c.on_handover(h, 10.0)
    assert c.due(10.29) == {}
    assert c.due(10.31) == {ROBOT: h}  # silent past the timeout (frozen, token still there)
    assert c.owns_now(ROBOT) and c.epoch(ROBOT) == 2

    c = claims()
    c.begin({ROBOT: {"primary"}}, {})
    c.on_handover(h, 10.0)
    c.on_owner_token(ROBOT, "primary", False, 10.0)  # died
    assert c.due(10.01) == {}  # the grace: a broken link takes the bridge's token too
    assert c.due(10.06) == {ROBOT: h}


def test_only_the_highest_priority_live_standby_takes_over_and_never_a_finished_robot():
    c = claims("b", 5)
    c.begin({ROBOT: {"primary"}}, {})
    c.on_handover(handover(), 10.0)
    c.on_standby_token(ROBOT, "a", 7, True)
    c.on_owner_token(ROBOT, "primary", False, 10.0)
    assert c.due(10.1) == {}  # "a" outranks us
    c.on_standby_token(ROBOT, "a", 7, False)
    assert list(c.due(10.11)) == [ROBOT]

    c = claims("b", 5)
    c.begin({ROBOT: {"primary"}}, {})
    c.on_standby_token(ROBOT, "a", 5, True)  # a tie: the smaller name wins
    c.on_handover(handover(), 10.0)
    assert c.due(11.0) == {}

    c = claims()
    c.begin({ROBOT: {"primary"}}, {})
    c.on_handover(handover(mode="done"), 10.0)
    c.on_owner_token(ROBOT, "primary", False)
    assert c.due(11.0) == {}


def test_a_standby_cut_off_from_the_bridges_takes_nothing_and_judges_afresh_when_back():
    c = claims()
    c.begin({ROBOT: {"primary"}}, {})
    c.on_handover(handover(), 10.0)
    c.set_reachable(False, 10.1)  # its router died: the owner's token goes, silence follows
    c.on_owner_token(ROBOT, "primary", False)
    assert c.due(12.0) == {}
    c.set_reachable(True, 12.0)  # back: the bridge's token came before the owner's
    assert c.due(12.01) == {}
    c.on_owner_token(ROBOT, "primary", True)
    c.on_handover(handover(seq=2), 12.05)
    assert c.due(12.2) == {}
    c.set_reachable(False, 13.0)
    c.set_reachable(True, 13.1)  # the owner died meanwhile: the silence rule, from now
    assert c.due(13.3) == {} and list(c.due(13.41)) == [ROBOT]


def test_an_owner_that_hears_a_higher_epoch_stands_by_and_ignores_a_lower_one():
    c = claims("primary", 10, owns=("*",), standby_for=())
    c.begin({}, {})
    assert c.on_handover(handover("standby", epoch=1, priority=5), 1.0) == "raise"  # tie, we win
    assert c.raise_epoch(ROBOT) == 2
    assert c.on_handover(handover("standby", epoch=1, priority=5), 1.1) is None  # stale
    assert c.owns_now(ROBOT)
    assert c.on_handover(handover("standby", epoch=3, priority=5), 1.2) == "lost"
    assert not c.owns_now(ROBOT) and c.claims[ROBOT].role == "standby"


# --- the state handed over ----------------------------------------------------------------------


def test_a_standby_goes_on_from_the_handed_over_state_exactly(tmp_path):
    from adp_service.controller import Controller
    from adp_service.messages import Pose

    cfg = load_config(None)
    a = Controller(cfg, tmp_path / "a", threading.Event(), 30.0)
    b = Controller(cfg, tmp_path / "b", threading.Event(), 30.0)
    la, lb = a.loops[ROBOT], b.loops[ROBOT]
    for k in range(300):  # the owner steps; its handover goes over the wire
        p = Pose(
            schema=1,
            robot=ROBOT,
            seq=k,
            stamp=0.0,
            x=0.1,
            y=-0.9,
            theta=0.0,
            capture_time=1000 + k / 120,
        )
        la.on_pose(p, k / 120)
    h = decode_as(Handover, encode(handover_of(la, "primary", 10, 1, a.law.name, 5.0)))
    adopt(lb, h, 0.0)
    assert lb.W == la.W and lb.cost.Jc == la.cost.Jc and lb.cost.Je == la.cost.Je
    assert lb.metrics.summary() == la.metrics.summary()
    nxt = Pose(
        schema=1,
        robot=ROBOT,
        seq=301,
        stamp=0.0,
        x=0.1,
        y=-0.9,
        theta=0.0,
        capture_time=1000 + 300 / 120,
    )
    out_a, out_b = la.on_pose(nxt, 2.5), lb.on_pose(nxt, 2.5)
    assert lb.t == la.t  # the trajectory clock went on as the owner's
    # the same step from the same state (the standby's first step takes the nominal time step)
    assert out_b == pytest.approx(out_a, rel=1e-9, abs=1e-12)
    assert lb.W == pytest.approx(la.W, rel=1e-9, abs=1e-12)


# --- config ---------------------------------------------------------------------------------------


def test_roles_in_the_config_are_checked_and_each_controller_finds_its_own():
    base = 'prefix = "adp"\n[[robots]]\nid = "qbot1"\n'
    roles = (
        '[[controller.roles]]\nname = "primary"\nowns = ["*"]\npriority = 10\n'
        '[[controller.roles]]\nname = "standby"\nstandby_for = ["qbot1"]\n'
    )
    cfg = decode_config(base + roles)
    assert cfg.controller.names() == ["primary", "standby"]
    assert cfg.controller.role("standby").standby_for == ["qbot1"]
    with pytest.raises(ConfigError, match="no controller named 'controller'"):
        cfg.controller.role("controller")
    with pytest.raises(ConfigError, match="owned by"):
        decode_config(base + roles.replace('standby_for = ["qbot1"]', 'owns = ["qbot1"]'))
    with pytest.raises(ConfigError, match="not in the config's robots"):
        decode_config(base + roles.replace('["qbot1"]', '["qbot9"]'))
    with pytest.raises(ConfigError, match="both in owns and standby_for"):
        decode_config(base + '[controller]\nowns = ["qbot1"]\nstandby_for = ["qbot1"]\n')


def test_node_names_on_the_command_line(capsys, tmp_path):
    import gc
    import signal

    from adp_service import realtime
    from adp_service.runtime import STOP_SIGNALS, run_cli

    saved = {sg: signal.getsignal(sg) for sg in STOP_SIGNALS}
    got = {}

    def runner(cfg, run_dir, stop, **extra):
        got.update(extra)
        return 0

    try:
        assert run_cli("prog", "bridge", "d", runner, ["--node", "other"]) == 2
        assert "--node other: this node is named bridge" in capsys.readouterr().err
        assert got == {}
        # a controller is one of several: its name goes to the runner (and picks its role)
        # (real-time scheduling off: run_cli would otherwise move this test process to it)
        cfg = tmp_path / "lab.toml"
        cfg.write_text("[realtime]\nenabled = false\n")
        argv = ["--node", "standby", "--run-dir", str(tmp_path), "--config", str(cfg)]
        assert run_cli("prog", "controller", "d", runner, argv, named=True) == 0
        assert got == {"node": "standby"}
    finally:
        for sg, h in saved.items():
            signal.signal(sg, h)
        gc.unfreeze()  # run_cli froze the heap as a node does; the tests after it expect none
        realtime._settled = True


def test_the_shipped_layouts_of_two_hosts():
    from pathlib import Path

    from adp_service.launcher import lab_nodes
    from adp_service.transport import _endpoints

    deploy = Path(__file__).resolve().parents[2] / "deploy"
    sim = load_config(deploy / "failover-sim.toml")
    assert lab_nodes(sim) == [
        "router-a",
        "router-b",
        "mirror",
        "sim",
        "bridge",
        "primary",
        "standby",
    ]
    assert sim.controller.role("primary").owns == ["*"]
    assert sim.controller.role("standby").standby_for == ["*"]
    # each controller a client of a different router, router-b joined to router-a
    a, b = (sim.zenoh.routers[n] for n in ("router-a", "router-b"))
    assert _endpoints(sim, "primary")[1] == [a.listen[0].replace("127.0.0.1", "localhost")]
    assert _endpoints(sim, "standby")[1] == [b.listen[0].replace("127.0.0.1", "localhost")]
    assert b.connect == _endpoints(sim, "primary")[1]
    two = load_config(deploy / "lab-two-hosts.toml")
    assert lab_nodes(two) == ["router-a", "mirror", "mocap", "bridge", "primary"]  # not standby
    assert two.controller.names() == ["primary", "standby"]
