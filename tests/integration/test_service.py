"""The service end to end: ``adp-service`` in service mode (the launcher, sim robots, bridge,
controller and mirror as real processes), missions sent with ``adp-service ctl`` (a real process
each), and the test's own Zenoh peer watching commands, states, feedback and results.

One session: two robots idle; a figure-eight (moved to start where the robot is) on one and a CSV
arc (with a lead-in) on the other; a pause and resume of the first mid-way (its clock holds, its
weights freeze, its command does not jump); the second stopped while the first goes on; a second
mission on the first once its first ended, fuzzed mission requests (Hypothesis) sent while it
runs; every completed mission's result against the sampled simulation of the same mission.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from adp_service.config import load_config
from adp_service.core import make_law, simulate_sampled
from adp_service.messages import (
    SCHEMA_VERSION,
    ControllerState,
    MissionFeedback,
    MissionFollow,
    MissionReply,
    MissionResult,
    MissionStop,
    Pose,
    WheelCommand,
    decode_as,
)
from adp_service.missions import plan_follow

from .labkit import (
    Watcher,
    events_of,
    read_json,
    record,
    report,
    run_module,
    stopped_at,
    text_rows,
    wait_for,
    write_config,
)

PREFIX = "e2e"
RATE = 120.0  # the sim robot's pose rate and the controller's nominal rate
FUZZ = settings(
    max_examples=120,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=list(HealthCheck),
)


def arc_csv(x0=0.3, r=0.8, v=0.2, seconds=30.0, step=0.2) -> str:
    """A CSV arc (t, x, y, theta, v, w) of radius ``r`` at ``v`` from (x0, 0) heading 0."""
    w = v / r
    rows = ["t,x,y,theta,v,w"]
    for k in range(int(round(seconds / step)) + 1):
        t = k * step
        rows.append(
            f"{t:.3f},{x0 + r * math.sin(w * t):.6f},{r * (1 - math.cos(w * t)):.6f},"
            f"{w * t:.6f},{v},{w}"
        )
    return "\n".join(rows) + "\n"


def ctl(config, *args, timeout=60.0):
    return run_module("adp_service.cli", "ctl", *args, "--config", str(config), timeout=timeout)


def direct(w, robot, cls, **fields) -> MissionReply:
    """One request from the watcher's own session (what ctl sends, without its start-up)."""
    from adp_service.ctl import make_request

    got = [
        rp.ok
        for rp in w.session.get(
            f"{PREFIX}/robots/{robot}/mission",
            payload=make_request(robot, cls, **fields),
            timeout=10.0,
        )
        if rp.ok
    ]
    assert len(got) == 1, got
    return decode_as(MissionReply, got[0].payload.to_bytes())


def follow_args(robot, fields):
    """``ctl follow`` arguments for a request's ``fields`` (mission, trajectory, start, t_offset,
    duration)."""
    args = ["follow", robot, "--mission", fields["mission"], "--trajectory", fields["trajectory"]]
    for f in ("start", "t_offset", "duration"):
        if f in fields:
            args += [f"--{f.replace('_', '-')}", str(fields[f])]
    return args


def last_pose(poses, robot):
    with poses.lock:
        p = [m for _, m in poses.items if m.robot == robot]
    return (p[-1].x, p[-1].y, p[-1].theta)


def sampled(cfg, robot_id, fields, pose, W0=None):
    """The sampled simulation of a mission: the plan of the same request from ``pose``, the
    configured law and gains, the robot's limits, at the pose rate."""
    robot = next(r for r in cfg.robots if r.id == robot_id)
    req = MissionFollow(schema=SCHEMA_VERSION, robot=robot_id, seq=1, stamp=time.time(), **fields)
    plan = plan_follow(req, pose, robot.limits, robot.drive, [cfg.controller.law], time.time())
    adp, bc = cfg.gains()
    law = make_law(cfg.controller.law, adp, bc)
    return simulate_sampled(
        law,
        plan.reference,
        pose,
        plan.length,
        RATE,
        R=adp.R,
        Q=adp.Q,
        W0=W0,
        limits=robot.limits,
        drive=robot.drive,
    )


def matches(res: MissionResult, sim, what: str) -> dict:
    """The tolerances of the lab tests (settled, final error under 5 cm), and the indexes near the
    simulation's: J_c within 10 %, J_e within 0.1 of it."""
    fig = dict(
        what=what,
        Jc=res.Jc,
        Jc_sim=float(sim.Jc[-1]),
        Je=res.Je,
        Je_sim=float(sim.Je[-1]),
        settle=res.settle_s,
        settle_sim=sim.settle_time(),
        final_err=res.final_err,
        final_err_sim=float(sim.err_norm[-1]),
    )
    assert res.outcome == "completed", res
    assert res.settle_s is not None and res.settle_s < 12 and res.final_err < 0.05, fig
    assert sim.settle_time() is not None and sim.err_norm[-1] < 0.05, fig
    assert res.Jc == pytest.approx(sim.Jc[-1], rel=0.10), fig
    assert abs(res.Je - sim.Je[-1]) < 0.1, fig
    assert res.t_end == pytest.approx(res.length, abs=0.05), fig
    return fig


def bad_requests():
    """Mission requests for qbot1, each refused whatever its mission's state: broken bytes,
    a follow with one field out of range or of the wrong type, a wrong schema or robot, a request
    that does not apply (follow without replace while one runs, resume while following), and a
    replacing follow with a bad CSV."""
    now = time.time()
    head = ["qbot1", 1, now]
    good = ["follow", 1, *head, "fz", "figure-eight", "", [], "here", 0.0, 3.0, 0.0, "", False]
    enc = msgspec.msgpack.encode
    bad_values = [math.nan, math.inf, -1.0, 1e300, "x", None, [1, 2], {"a": 1}, 2**63 + 5, -(2**63)]
    one_bad = st.tuples(st.integers(5, len(good) - 1), st.sampled_from(bad_values)).map(
        lambda iv: enc(good[: iv[0]] + [iv[1]] + good[iv[0] + 1 :])
    )
    return st.one_of(
        st.binary(max_size=64),
        st.binary(max_size=8).map(lambda b: enc(good)[: len(b) % 20]),
        one_bad,
        st.sampled_from(
            [
                enc(["follow", 2, *head, "fz", "figure-eight"]),
                enc(["follow", 1, "qbot9", 1, now, "fz", "figure-eight"]),
                enc(["follow", 1, *head, "fz", "figure-eight"]),  # busy: no replace
                enc(["resume", 1, *head]),  # not paused
                enc(
                    [
                        "follow",
                        1,
                        *head,
                        "fz",
                        "",
                        "t,x,y\n0,0,0\n1,nan,0\n",
                        [],
                        "here",
                        0.0,
                        0.0,
                        0.0,
                        "",
                        True,
                    ]
                ),
                enc(["follow", 1, *head, "fz", "figure-eight", "", [], "warp"]),
                enc(["stop", 1, *head, "extra"]),
                enc(["pause", 1, "qbot1", -1, now]),
                enc(["pause", 1, "qbot1", 1, now - 3600]),
                enc({"type": "stop", "schema": 1}),
            ]
        ),
    )


def start_service(cfg_path, tmp_path, nodes):
    """``adp-service --config cfg_path`` in service mode (no duration: it runs until the test
    ends it), and a Watcher on it: (run folder, watcher)."""
    run = tmp_path / "run"
    nodes.spawn(
        "launcher",
        "adp_service.cli",
        "--config",
        str(cfg_path),
        "--run-dir",
        str(run),
        group=True,
        timeout=20.0,
    )
    return run, Watcher(cfg_path, retry_ms=100)


def one_robot_service(tmp_path, nodes):
    """One robot at the origin, no mirror: (config, run folder, watcher), the controller and the
    bridge up; mission_stale_limit 15 s (a loaded host starves the sim for seconds)."""
    cfg_path = write_config(
        tmp_path,
        controller='mode = "service"\nrate_check = false\nmission_stale_limit = 15.0',
        x0="x0 = [0.0, 0.0, 0.0]",
        mirror="off",
    )
    run, w = start_service(cfg_path, tmp_path, nodes)
    try:
        w.wait_for_node("controller", timeout=40)
        w.wait_for_node("bridge", timeout=20)
    except BaseException:
        w.close()
        raise
    return cfg_path, run, w


@pytest.fixture
def service(tmp_path, nodes):
    csv = tmp_path / "arc.csv"
    csv.write_text(arc_csv(seconds=50.0))  # long enough to be running when it is stopped
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x,y\n0,0,0\n2,0.2,0\n1,0.3,0\n")
    cfg_path = write_config(
        tmp_path,
        robots=("qbot1", "qbot2"),
        # a loaded host (load 30 seen) starves the sim for 2 s: no mission fails of that here
        controller='mode = "service"\nrate_check = false\nmission_stale_limit = 15.0',
        x0="x0 = [0.0, 0.0, 0.0]",
    )
    run, w = start_service(cfg_path, tmp_path, nodes)
    try:
        yield cfg_path, run, w, csv, bad, nodes
    finally:
        w.close()


def test_a_session_of_missions(service):
    cfg_path, run, w, csv, bad, nodes = service
    cfg = load_config(cfg_path)
    poses = record(w, f"{PREFIX}/robots/*/pose", Pose)
    cmds = record(w, f"{PREFIX}/robots/qbot1/wheels/cmd", WheelCommand)
    states = record(w, f"{PREFIX}/robots/qbot1/state", ControllerState)
    feedback = record(w, f"{PREFIX}/robots/*/mission/state", MissionFeedback)
    results = record(w, f"{PREFIX}/robots/*/mission/result", MissionResult)
    w.wait_for_node("controller", timeout=40)
    wait_for(lambda: len(feedback.all()) >= 4, 20, "feedback from both robots")

    # Two robots idle; status as JSON.
    r = ctl(cfg_path, "status", "--json")
    assert r.returncode == 0, r.stderr
    st0 = json.loads(r.stdout)["robots"]
    assert {k: v["state"] for k, v in st0.items()} == {"qbot1": "idle", "qbot2": "idle"}
    # Idle means still: zero commands only.
    wait_for(lambda: len(cmds.all()) > 50, 10, "idle commands")
    assert all(m.v == 0 and m.w == 0 for _, m in cmds.all())

    # Refusals, one line each, exit 1, nothing changes.
    r = ctl(cfg_path, "follow", "qbot2", "--csv", str(bad))
    assert r.returncode == 1 and "bad_trajectory" in r.stderr and "line 4" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    r = ctl(cfg_path, "pause", "qbot7")
    assert r.returncode == 1 and "unknown_robot" in r.stderr, r.stderr
    r = ctl(cfg_path, "resume", "qbot1")
    assert r.returncode == 1 and "not_paused" in r.stderr, r.stderr

    # qbot1: the figure-eight from where it is; qbot2: the CSV arc with a lead-in.
    # 40 s: long enough for three ctl processes, a 2.5 s pause and a stop on a loaded host
    f1 = dict(mission="fig1", trajectory="figure-eight", start="here", duration=40.0)
    pose1 = last_pose(poses, "qbot1")
    r = ctl(cfg_path, *follow_args("qbot1", f1))
    assert r.returncode == 0 and "accepted" in r.stdout, r.stderr
    t_follow1 = time.time()
    r = ctl(cfg_path, "follow", "qbot2", "--csv", str(csv), "--mission", "arc1")
    assert r.returncode == 0, r.stderr
    # (from the test's own session: a ctl process can take 10 s to start at load 20+)
    busy = direct(w, "qbot1", MissionFollow, mission="fig9", trajectory="paper-exp")
    assert not busy.accepted and busy.reason == "busy", busy

    # Pause qbot1 mid-way, for 2 s; then resume.
    wait_for(
        lambda: any(m.robot == "qbot1" and m.t > 4.0 for _, m in feedback.since(t_follow1)),
        30,
        "qbot1 4 s into its mission",
    )
    r = ctl(cfg_path, "pause", "qbot1")
    assert r.returncode == 0, r.stderr
    t_paused = time.time()
    time.sleep(2.5)
    t_resume = time.time()
    r = ctl(cfg_path, "resume", "qbot1")
    assert r.returncode == 0, r.stderr
    time.sleep(1.0)
    during = [m for t, m in states.since(t_paused + 0.3) if t < t_resume]
    assert len(during) > 20 and all(m.mode == "idle" for m in during), {m.mode for m in during}
    assert len({m.t for m in during}) == 1 and len({tuple(m.W) for m in during}) == 1
    held_t = during[0].t
    assert all(
        m.stop or (m.v == 0 and m.w == 0) for t, m in cmds.since(t_paused + 0.3) if t < t_resume
    )
    before = [m for t, m in cmds.since(t_follow1) if t < t_paused and not m.stop]
    after = [m for t, m in cmds.since(t_resume) if not m.stop]
    assert before and after
    assert abs(after[0].v - before[-1].v) < 0.1 and abs(after[0].w - before[-1].w) < 0.3
    resumed = [m for t, m in states.since(t_resume) if m.mode == "tracking"]
    assert resumed and resumed[0].t == pytest.approx(held_t, abs=0.15), (held_t, resumed[0].t)
    assert math.sqrt(sum(z * z for z in resumed[0].z)) < 0.05

    # Stop qbot2 while qbot1 goes on.
    stop2 = direct(w, "qbot2", MissionStop)
    assert stop2.accepted and stop2.state == "done", stop2
    t_stop2 = time.time()
    wait_for(lambda: [m for _, m in results.all() if m.robot == "qbot2"], 10, "qbot2's result")
    (res2,) = [m for _, m in results.all() if m.robot == "qbot2"]
    assert res2.outcome == "stopped" and res2.mission == "arc1" and 0 < res2.t_end < res2.length
    time.sleep(1.0)
    fb1 = [m for t, m in feedback.since(t_stop2) if m.robot == "qbot1"]
    assert fb1 and all(m.state == "following" for m in fb1) and fb1[-1].t > fb1[0].t + 0.5
    fb2 = [m for t, m in feedback.since(t_stop2 + 0.5) if m.robot == "qbot2"]
    assert fb2 and all(m.state == "done" and m.why == "stopped" for m in fb2)

    # qbot1's first mission ends; a second one at once (the figure-eight from t = 10 s on).
    wait_for(lambda: [m for _, m in results.all() if m.robot == "qbot1"], 80, "qbot1's result")
    (res1,) = [m for _, m in results.all() if m.robot == "qbot1"]
    time.sleep(0.3)
    pose2 = last_pose(poses, "qbot1")
    f2 = dict(mission="fig2", trajectory="figure-eight", start="here", t_offset=10.0, duration=12.0)
    r = ctl(cfg_path, *follow_args("qbot1", f2))
    assert r.returncode == 0, r.stderr
    t_follow2 = time.time()

    # Fuzzed requests while it runs: every one refused, the service still answering.
    replies = []
    key = f"{PREFIX}/robots/qbot1/mission"

    @FUZZ
    @given(payload=bad_requests())
    def send(payload):
        got = [rp for rp in w.session.get(key, payload=payload, timeout=5.0) if rp.ok]
        assert len(got) == 1, payload
        rep = decode_as(MissionReply, got[0].ok.payload.to_bytes())
        assert not rep.accepted and rep.reason, (payload, rep)
        replies.append(rep.reason)

    t_fuzz = time.time()
    send()
    fuzz_s = time.time() - t_fuzz
    time.sleep(max(0.0, t_follow2 + 1.5 - time.time()))
    fb = [m for t, m in feedback.since(t_follow2 + 0.5) if m.robot == "qbot1"]
    assert fb and all(m.state == "following" and m.mission == "fig2" for m in fb), fb[-1:]
    wait_for(
        lambda: len([1 for _, m in results.all() if m.robot == "qbot1"]) == 2,
        40,
        "qbot1's second result",
    )
    res1b = [m for _, m in results.all() if m.robot == "qbot1"][1]
    assert res1b.mission == "fig2"

    # Each completed mission against the sampled simulation of the same mission.
    figs = [
        matches(res1, sampled(cfg, "qbot1", f1, pose1), "fig1 (paused 2.5 s)"),
        matches(res1b, sampled(cfg, "qbot1", f2, pose2, W0=res1.W), "fig2 (fuzzed)"),
    ]

    # Every transition is an event, and in the recording (the dashboard's text log).
    ev = [e for e in events_of(run) if e["kind"] == "mission"]
    seq1 = [e["state"] for e in ev if e["robot"] == "qbot1"]
    seq2 = [e["state"] for e in ev if e["robot"] == "qbot2"]
    assert seq1 == ["following", "paused", "following", "done", "following", "done"], seq1
    assert seq2 == ["following", "done"], seq2

    assert nodes.stop("launcher") == 0, nodes.output("launcher")
    out = nodes.output("launcher")
    assert "mission fig1: completed" in out and "mission arc1: stopped" in out, out
    stats = read_json(run / "controller-stats.json")
    counts = stats["counters"][key]
    # the refusals: three by ctl (resume, busy... on qbot1), and each fuzzed one
    assert counts["rejected"] == 2 + len(replies), counts
    rrd = run / "recording.rrd"
    texts = text_rows(rrd, "/log/controller")
    recorded = sum("[mission]" in t for t in texts)
    # every one, but for those the mirror refused as late (its callback queue delivers late on a
    # loaded host: docs/protocol.md, "Time window"), which it counts
    late = read_json(run / "mirror-stats.json")["keys"][f"{PREFIX}/events/controller"]["rejected"]
    assert len(ev) - late <= recorded <= len(ev), (recorded, late, texts[-5:])
    report(
        "service_session",
        missions=figs,
        fuzzed=len(replies),
        fuzz_s=round(fuzz_s, 2),
        reasons=sorted(set(replies)),
        mission_events=len(ev),
        recorded=recorded,
        stopped_arc_t=res2.t_end,
        held_t=held_t,
    )


def test_a_lost_link_fails_the_mission_and_a_new_one_starts_once_it_is_back(tmp_path, nodes):
    """SIGKILL the bridge mid-mission: the mission fails (link lost) and the robot stops; follow
    is refused (no_link) until the launcher has restarted the bridge, then accepted."""
    cfg_path, run, w = one_robot_service(tmp_path, nodes)
    try:
        results = record(w, f"{PREFIX}/robots/qbot1/mission/result", MissionResult)
        long = dict(mission="long", trajectory="figure-eight", start="here", duration=30.0)
        r = ctl(cfg_path, *follow_args("qbot1", long))
        assert r.returncode == 0, r.stderr
        fb = record(w, f"{PREFIX}/robots/qbot1/mission/state", MissionFeedback)
        wait_for(lambda: any(m.t > 2.0 for _, m in fb.all()), 20, "2 s into the mission")
        starts = [
            e for e in events_of(run) if e["kind"] == "start" and e.get("node_name") == "bridge"
        ]
        pid = int(starts[-1]["text"].split("pid ")[1].rstrip(")"))
        os.kill(pid, signal.SIGKILL)
        wait_for(lambda: results.all(), 10, "the mission's result")
        (res,) = [m for _, m in results.all()]
        assert res.outcome == "failed" and "link lost" in res.why, res
        assert 0 < res.t_end < res.length
        # refused while the bridge is away (at once: its restart takes a backoff and a start-up),
        # accepted once it is back (the launcher restarts it)
        req = MissionFollow(
            schema=SCHEMA_VERSION,
            robot="qbot1",
            seq=1,
            stamp=time.time(),
            mission="early",
            trajectory="figure-eight",
        )
        got = [
            rp.ok
            for rp in w.session.get(
                f"{PREFIX}/robots/qbot1/mission", payload=msgspec.msgpack.encode(req), timeout=5.0
            )
            if rp.ok
        ]
        early = decode_as(MissionReply, got[0].payload.to_bytes())
        assert not early.accepted and early.reason == "no_link", early
        codes = []

        def again():
            r = ctl(cfg_path, *follow_args("qbot1", {**long, "mission": "again", "duration": 5}))
            codes.append((r.returncode, r.stderr.strip()))
            return r.returncode == 0

        wait_for(again, 40, "a follow accepted after the bridge's restart", step=0.2)
        assert all(c == 1 and "no_link" in e for c, e in codes[:-1]), codes
        wait_for(lambda: len(results.all()) == 2, 30, "the second mission's result")
        assert results.all()[1][1].outcome == "completed"
    finally:
        w.close()
    report("service_link_lost", refused_while_down=len(codes) - 1, failed_at_t=res.t_end)


def test_sigterm_mid_mission_stops_the_robot_and_the_summary_lists_each_mission(tmp_path, nodes):
    """SIGTERM the service while a mission follows (after one completed): the controller sends
    stop commands, the robot comes to rest, the running mission's result says it was stopped by
    the controller stopping, and the summary has a line per mission."""
    cfg_path, run, w = one_robot_service(tmp_path, nodes)
    try:
        results = record(w, f"{PREFIX}/robots/qbot1/mission/result", MissionResult)
        cmds = record(w, f"{PREFIX}/robots/qbot1/wheels/cmd", WheelCommand)
        poses = record(w, f"{PREFIX}/robots/qbot1/pose", Pose)
        short = dict(mission="short", trajectory="figure-eight", start="here", duration=2.0)
        assert ctl(cfg_path, *follow_args("qbot1", short)).returncode == 0
        wait_for(lambda: results.all(), 30, "the short mission's result")
        long = dict(mission="long", trajectory="figure-eight", start="here", duration=60.0)
        r = ctl(cfg_path, *follow_args("qbot1", long))
        assert r.returncode == 0, r.stderr
        wait_for(
            lambda: any(not m.stop and abs(m.v) > 0.05 for _, m in cmds.since(time.time() - 0.5)),
            20,
            "the long mission driving",
        )
        t_term = time.time()
        assert nodes.stop("launcher") == 0, nodes.output("launcher")
        stops = [m for t, m in cmds.since(t_term) if m.stop and m.v == 0 and m.w == 0]
        assert stops, "no stop command after SIGTERM"
        track = [(m.capture_time, m.x, m.y) for _, m in poses.since(t_term)]
        rest = stopped_at(track, t_term, tol=0.002, hold=0.1) if len(track) > 20 else None
        out = nodes.output("launcher")
    finally:
        w.close()
    assert "mission short: completed" in out, out
    assert "mission long: stopped (controller stopping (SIGTERM))" in out, out
    stats = read_json(run / "controller-stats.json")
    ms = stats["robots"]["qbot1"]["missions"]
    assert [m["mission"] for m in ms] == ["short", "long"], ms
    assert ms[1]["outcome"] == "stopped" and 0 < ms[1]["t_end"] < ms[1]["length"], ms[1]
    report(
        "service_sigterm",
        stop_commands=len(stops),
        rested_after_s=None if rest is None else round(rest - t_term, 3),
    )
