"""Faults injected for real into the running lab over loopback, each with its measured outcome.

Two lab runs serve the module:

``crash_lab`` (the launcher as a real process, two robots, law adp_fxt,
checkpoints every 0.5 s) goes through these phases in order, recording what
it measured; the tests below then assert on the record:

1. start with a corrupt checkpoint for qbot1 and a foreign one for qbot2;
2. SIGSTOP the sim robot for 1 s (poses stop), then SIGCONT; at least twice,
   and again (up to MAX_GAPS) until the sim robot is seen to misbehave
   across one (its stall handling is a race between its threads);
3. SIGKILL the controller; the launcher restarts it from the checkpoints;
4. SIGKILL the bridge; the launcher restarts it, nobody else restarts;
5. SIGTERM the launcher mid-run.

``lossy_lab`` (the nodes started by the test, the bridge talking to the
sim robot through :class:`relay.Relay`: 20 % loss each way, 50 ms jitter,
10 % duplicates) runs one trajectory and is judged on its stats.

Every measured figure is printed as a ``RELIABILITY {json}`` line (``pytest -s``)
and appended to ``$ADP_RELIABILITY_JSON`` when set; docs/reliability.md shows them.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
import traceback
from pathlib import Path

import numpy as np
import pytest

from adp_service import checkpoint
from adp_service.config import load_config
from adp_service.core import make_law
from adp_service.messages import ControllerState, LinkStats, Pose, WheelCommand

from .labkit import (
    Lab,
    Nodes,
    Watcher,
    events_of,
    query_state,
    read_json,
    record,
    report,
    speeds,
    stopped_at,
    text_rows,
    write_config,
    write_key,
)
from .labkit import wait_for as wait_until
from .relay import Relay

ROBOTS = ("qbot1", "qbot2")
CMD_TIMEOUT = 0.5  # bridge.cmd_timeout, s (the default)
SIM_CMD_TIMEOUT = 0.5  # sim.cmd_timeout, s (the default)
POSE_TIMEOUT = 0.2  # controller.pose_timeout, s (the default)
CHECKPOINT_INTERVAL = 0.5  # s
FOREIGN_W = 5.0  # every weight of the foreign checkpoint
MIN_GAPS, MAX_GAPS = (
    2,
    4,
)  # pose gaps per run: at least 2; more until the sim robot misbehaves in one (it is a race)
SPIKE_FLOOR = 0.02  # m/s or rad/s, see test_pose_gap_resumes_without_a_command_spike
JITTER_M = (
    0.035  # what 50 ms of scheduling delay between stamping and sampling a capture adds at v_max
)


def moving(track_of, robot: str, window: float = 0.3, above: float = 0.05) -> bool:
    """The robot drove faster than ``above`` m/s throughout the last ``window`` s of poses."""
    sp = speeds(track_of(robot, time.time() - window - 0.1), time.time() - window)
    return len(sp) > 10 and min(v for _, v in sp) > above


def vw_step(a: WheelCommand, b: WheelCommand) -> float:
    return max(abs(a.v - b.v), abs(a.w - b.w))


def first_checkable_state(
    o: dict, robot: str, t0: float, t1: float = math.inf
) -> tuple[float, ControllerState]:
    """The first state received in [t0, t1) whose command (same sequence number, published just
    before it) was received in [t0, t1) too: a link that has just come up may carry one and not yet
    the other. [t0, t1) must lie within one controller's life (its sequence numbers start at 1)."""
    seqs = {m.seq for t, m in o["cmds"][robot].all() if t0 <= t < t1}
    for t, s in o["states"][robot].all():
        if t0 <= t < t1 and s.seq in seqs:
            return t, s
    raise AssertionError(f"no state of {robot} in [{t0}, {t1}) with its command")


def replay_weights(o: dict, robot: str, t_rx: float, state: ControllerState, W_start) -> tuple:
    """The weights a controller that started from ``W_start`` must report in ``state`` (received at
    ``t_rx``).

    The command published just before the state (same sequence number)
    names the pose of the controller's ``state.seq``-th step; its trajectory
    clock started at its first pose, ``state.t`` earlier, so the poses it
    stepped through are the ``state.seq`` consecutive poses from that one to
    this.  The law is run over them exactly as the controller does (first
    step 1 / rate_hz, then the capture-time differences).  Returns
    (weights, number of steps).
    """
    from adp_service.controller import make_reference
    from adp_service.core import hold_sample
    from adp_service.core.step import control_step

    cfg = o["cfg"]
    adp, bc = cfg.gains()
    law = make_law("adp_fxt", adp, bc)
    ref = make_reference(cfg)
    cmd = min(
        (
            m
            for t, m in o["cmds"][robot].all()
            if m.seq == state.seq and abs(m.stamp - state.stamp) < 0.1
        ),
        key=lambda m: abs(m.stamp - state.stamp),
        default=None,
    )
    assert cmd is not None, f"the command before state {state.seq} was not received"
    poses = sorted((m for _, m in o["poses"][robot].all()), key=lambda m: m.capture_time)
    j = next(i for i, p in enumerate(poses) if p.capture_time == cmd.pose_time)
    run = poses[j - state.seq + 1 : j + 1]
    assert len(run) == state.seq and cmd.pose_time - run[0].capture_time == state.t, (
        state,
        run[:2],
    )
    W, t0 = tuple(W_start), run[0].capture_time
    for n, p in enumerate(run):
        dt = 1.0 / cfg.controller.rate_hz if n == 0 else p.capture_time - run[n - 1].capture_time
        W = control_step(law, (p.x, p.y, p.theta), hold_sample(ref, p.capture_time - t0), W, dt).W
    return W, state.seq


# --- the crash lab ----------------------------------------------------------------------------


class Phase:
    """One phase of a scenario: its observations, or the error that stopped it."""

    def __init__(self, obs: dict, name: str):
        self.obs, self.name = obs, name

    def __enter__(self):
        self.obs[self.name] = {}
        return self.obs[self.name]

    def __exit__(self, typ, exc, tb):
        if exc is not None and not isinstance(exc, (KeyboardInterrupt, SystemExit)):
            self.obs.setdefault("errors", {})[self.name] = "".join(
                traceback.format_exception(typ, exc, tb)
            )
            return True
        return False


def need(obs: dict, *phases: str) -> None:
    """Fail (not error) a test whose phase did not run to the end, with the phase's traceback."""
    for p in phases:
        err = obs.get("errors", {}).get(p)
        if err:
            pytest.fail(f"phase {p!r} of the scenario failed:\n{err}", pytrace=False)


@pytest.fixture(scope="module")
def crash_lab(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("crash")
    run = tmp / "run"
    run.mkdir()
    cfg_path = write_config(
        tmp, robots=ROBOTS, controller=f"checkpoint_interval = {CHECKPOINT_INTERVAL}"
    )
    cfg = load_config(cfg_path)
    adp, bc = cfg.gains()
    law = make_law("adp_fxt", adp, bc)
    # Phase 1's faults are on disk before anything starts.
    checkpoint.path_for(run, "qbot1").write_text(
        '{"format": "adp-service-checkpoint", "schema": 1, "robot": "qb'
    )
    uub = make_law("adp_uub", adp, bc)
    checkpoint.save(run, "qbot2", "adp_uub", adp, [FOREIGN_W] * uub.n_weights, 12.0, time.time())
    obs: dict = {
        "run": run,
        "cfg": cfg,
        "W0": list(law.initial_weights()),
        "n_weights": law.n_weights,
    }
    lab = Lab(cfg_path, run, duration=120.0)
    w = Watcher(cfg_path, retry_ms=100)
    poses = {r: record(w, f"e2e/robots/{r}/pose", Pose) for r in ROBOTS}
    cmds = {r: record(w, f"e2e/robots/{r}/wheels/cmd", WheelCommand) for r in ROBOTS}
    states = {r: record(w, f"e2e/robots/{r}/state", ControllerState) for r in ROBOTS}
    alive: list[tuple[float, str, str]] = []
    obs["alive_sub"] = w.session.liveliness().declare_subscriber(
        "e2e/alive/**",
        lambda s: alive.append((time.time(), str(s.key_expr).rsplit("/", 1)[1], str(s.kind))),
        history=True,
    )
    obs.update(poses=poses, cmds=cmds, states=states, alive=alive, lab=lab)

    def track_of(robot, t0=0.0):
        return poses[robot].track(t0)

    sim_pid = None
    try:
        with Phase(obs, "start") as o:
            w.wait_for_poses(120, timeout=30)
            w.wait_for_node("controller")
            for r in ROBOTS:
                wait_until(lambda r=r: moving(track_of, r), 20, f"{r} tracking")
            o["started"] = time.time()
            # Steady tracking before the first fault: long enough for the checkpoint, the command
            # steps and the error to be those of normal running.
            time.sleep(3.0)

        with Phase(obs, "pose_gap") as o:
            sim_pid = lab.pid_of("sim")
            o["gaps"] = []
            for n in range(MAX_GAPS):
                t_stop = time.time()
                os.kill(sim_pid, signal.SIGSTOP)
                queried = []
                try:
                    for delay in (0.45, 0.3, 0.2):  # W through the queryable, during the gap
                        time.sleep(delay)
                        queried.append(
                            (time.time(), query_state(w, "e2e/robots/*/state", timeout=1.0))
                        )
                    time.sleep(max(0.0, t_stop + 1.0 - time.time()))
                finally:
                    t_cont = time.time()  # before the signal: nothing the sim causes can precede it
                    os.kill(sim_pid, signal.SIGCONT)
                g = {"t_stop": t_stop, "t_cont": t_cont, "queried": queried}
                o["gaps"].append(g)
                for r in ROBOTS:
                    wait_until(
                        lambda r=r: moving(track_of, r), 10, f"{r} tracking after the pose gap"
                    )
                time.sleep(1.5)  # steady again: the next gap's reference window
                g["sim_misbehaved"] = any(
                    stall_violations(stall_figures(obs, r, _gap(obs, r, g)), obs) for r in ROBOTS
                )
                if n + 1 >= MIN_GAPS and any(x["sim_misbehaved"] for x in o["gaps"]):
                    break

        with Phase(obs, "controller_kill") as o:
            for r in ROBOTS:  # a checkpoint of learned (non-initial) weights is on disk
                wait_until(
                    lambda r=r: checkpoint.load(run, r, "adp_fxt", adp, law.n_weights),
                    5,
                    f"{r} checkpoint",
                )
            pid = lab.pid_of("controller")
            t_kill = time.time()
            os.kill(pid, signal.SIGKILL)
            o["ckpt"] = {
                r: checkpoint.load(run, r, "adp_fxt", adp, law.n_weights)[0] for r in ROBOTS
            }
            o.update(t_kill=t_kill, old_pid=pid)
            new = wait_until(
                lambda: (p := lab.pid_of("controller")) != pid and p, 15, "controller restart"
            )
            o["new_pid"] = new
            for r in ROBOTS:
                wait_until(
                    lambda r=r: states[r].since(t_kill), 20, f"{r} state from the new controller"
                )
                wait_until(lambda r=r: moving(track_of, r), 15, f"{r} tracking after the restart")
            o["t_tracking"] = time.time()
            time.sleep(1.0)

        with Phase(obs, "bridge_kill") as o:
            pids = {n: lab.pid_of(n) for n in ("controller", "sim", "mirror", "bridge")}
            t_kill = time.time()
            os.kill(pids["bridge"], signal.SIGKILL)
            o.update(t_kill=t_kill, pids_before=pids)
            new = wait_until(
                lambda: (p := lab.pid_of("bridge")) != pids["bridge"] and p, 15, "bridge restart"
            )
            o["new_pid"] = new
            for r in ROBOTS:
                wait_until(
                    lambda r=r: moving(track_of, r), 15, f"{r} driving after the bridge restart"
                )
            o["t_moving"] = time.time()
            o["pids_after"] = {n: lab.pid_of(n) for n in ("controller", "sim", "mirror")}

        with Phase(obs, "settle") as o:  # tracking settles again before the shutdown
            for r in ROBOTS:
                wait_until(
                    lambda r=r: (
                        (s := states[r].all()) and math.sqrt(sum(z * z for z in s[-1][1].z)) < 0.04
                    ),
                    20,
                    f"{r} |z| < 0.04",
                )
            o["t_settled"] = time.time()
            time.sleep(0.5)

        with Phase(obs, "sigterm") as o:
            t_term = time.time()
            lab.proc.send_signal(signal.SIGTERM)  # the launcher only, as a service manager would
            o["rc"] = lab.wait(60)
            o["t_term"], o["t_exit"] = t_term, time.time()
            time.sleep(0.3)  # the last samples in flight
    finally:
        if sim_pid is not None:
            try:
                os.kill(sim_pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
        w.close()
        lab.close()
    obs["events"] = events_of(run)
    obs["output"] = lab.output()
    return obs


def test_crash_lab_ran(crash_lab):
    """The scenario itself ran to the end (the tests below assert what it measured)."""
    assert not crash_lab.get("errors"), "\n".join(crash_lab["errors"].values())


def _last_before(items, t):
    return [x for x in items if x[0] < t]


def _gap(o: dict, r: str, g: dict) -> dict:
    """What the records show around pose gap ``g`` for robot ``r``, as the controller saw it.

    Anchored on the controller's commands, not on the pose stream: a pose in
    flight when the sim froze reaches the test's peer after the gap, and
    the controller too (which takes it if it is younger than max_pose_age,
    and rejects it as stale if not).  ``t_last`` is the capture time of the
    last pose the controller answered before its stop; the resume pose is
    the one its first command after the stop answers.
    """
    cmds = [m for _, m in o["cmds"][r].all()]
    i_stop = next(i for i, m in enumerate(cmds) if m.stop and g["t_stop"] < m.stamp < g["t_cont"])
    before = [m for m in cmds[:i_stop] if not m.stop and m.pose_time > 0]
    after = [m for m in cmds[i_stop + 1 :] if not m.stop and m.pose_time > 0]
    t_last = before[-1].pose_time
    poses = sorted((m for _, m in o["poses"][r].all()), key=lambda m: m.capture_time)
    at = {m.capture_time: m for m in poses}
    resume = at[after[0].pose_time]
    return {
        "t_last": t_last,
        "g": g,
        "stop": cmds[i_stop],
        "last_pose": at[t_last],
        "resume_pose": resume,
        "poses_from_resume": [m for m in poses if m.capture_time >= resume.capture_time],
        "cmds": cmds,
        "before": before,
        "after": after,
        "steady": [m for m in before if m.pose_time >= t_last - 1.5],
    }


def _each_gap(o: dict):
    for n, g in enumerate(o["pose_gap"]["gaps"]):
        for r in ROBOTS:
            yield f"gap{n + 1}/{r}", r, _gap(o, r, g)


def test_pose_gap_stops_the_robot_and_freezes_the_weights(crash_lab):
    """Fault: the sim robot (poses and robot) frozen with SIGSTOP for 1 s, then SIGCONT (twice).

    Within pose_timeout + 50 ms of the last pose the controller publishes a
    stop command and a ``stale`` state; the weights it reports through the
    queryable during the gap are those of the stale state (frozen), and the
    trajectory clock does not move.
    """
    o = crash_lab
    need(o, "start", "pose_gap")
    figures = {}
    for name, r, d in _each_gap(o):
        stop = d["stop"]
        stale = next(
            m for _, m in o["states"][r].all() if m.mode == "stale" and m.stamp > d["t_last"]
        )
        to_stop, to_stale = stop.stamp - d["t_last"], stale.stamp - d["t_last"]
        figures[name] = {
            "stop_cmd_after_last_pose_s": round(to_stop, 4),
            "stale_state_after_last_pose_s": round(to_stale, 4),
        }
        assert to_stop <= POSE_TIMEOUT + 0.05, (name, to_stop)
        assert to_stale <= POSE_TIMEOUT + 0.05, (name, to_stale)
        during = [s for _, replies in d["g"]["queried"] for k, s in replies if s.robot == r]
        assert len(during) == 3, during
        assert all(s.mode == "stale" and s.W == stale.W and s.t == stale.t for s in during), during
        assert stale.W != o["W0"]
        resumed = [
            e
            for e in o["events"]
            if e["kind"] == "resume"
            and e["node"] == "controller"
            and e["robot"] == r
            and e["t"] > d["g"]["t_stop"]
        ]
        assert resumed and resumed[0]["t"] > d["g"]["t_cont"]
    report("pose_gap_stop", pose_timeout_s=POSE_TIMEOUT, gaps=figures)


def test_pose_gap_resumes_without_a_command_spike(crash_lab):
    """After each 1 s pose gap, the first commands show no spike.

    (The premise below, a robot that does not move while frozen, is the sim
    robot's to keep: see the next two tests for what it does instead.)

    The bound, and why: during the gap the weights are frozen and the
    trajectory clock paused, and the frozen robot does not move, so the
    first pose after the gap gives the law the same error, reference and
    weights as the last pose before it.  The first command after the gap
    may therefore differ from the last one before it by no more than the
    law changes its command from one pose to the next in steady tracking:
    the largest step between consecutive commands over the 1.5 s before the
    gap, doubled (the law's step scales with the capture interval, which
    varies from 5 to 12 ms under load), plus SPIKE_FLOOR (0.02 m/s or
    rad/s, 3 % of v_max, 0.6 % of w_max: what a few millimetres of
    pose-sampling jitter move the command by once tracking has converged and
    the steady steps are near zero; measured steps after a gap: up to
    0.011).  The next five commands are held to the same bound, and every
    command to the robot's limits.  A real spike, as a robot that moved
    while frozen causes, is a reversal of about 1 m/s.
    """
    o = crash_lab
    need(o, "start", "pose_gap")
    limits = o["cfg"].robots[0].limits
    figures = {}
    for name, _r, d in _each_gap(o):
        before, after, steady = d["before"], d["after"], d["steady"]
        bound = 2 * max(vw_step(a, b) for a, b in zip(steady, steady[1:])) + SPIKE_FLOOR
        steps = [vw_step(before[-1], after[0])] + [
            vw_step(a, b) for a, b in zip(after[:5], after[1:6])
        ]
        figures[name] = {
            "bound": round(bound, 4),
            "steps_after": [round(x, 4) for x in steps],
            "last_cmd_before": (round(before[-1].v, 4), round(before[-1].w, 4)),
            "first_cmds_after": [(round(m.v, 4), round(m.w, 4)) for m in after[:3]],
        }
        for m in after[:6]:
            assert abs(m.v) <= limits.v_max + 1e-9 and abs(m.w) <= limits.w_max + 1e-9, m
    report("pose_gap_resume", gaps=figures)
    for name, f in figures.items():
        assert max(f["steps_after"]) <= f["bound"], (name, f)


def test_pose_gap_resume_is_the_law_at_the_paused_clock_with_the_frozen_weights(crash_lab):
    """The controller's own part of the resume, whatever the robot did meanwhile.

    The first command after each gap must be exactly what the law gives for
    the first pose after the gap at the trajectory time where the clock was
    paused, with the weights frozen at the stop, over one nominal step
    (1 / rate_hz) from a stopped robot; and the first state after the gap
    must show the same trajectory time.
    """
    from adp_service.controller import make_reference
    from adp_service.core import hold_sample, saturate
    from adp_service.core.step import control_step

    o = crash_lab
    need(o, "start", "pose_gap")
    cfg = o["cfg"]
    adp, bc = cfg.gains()
    law = make_law("adp_fxt", adp, bc)
    ref = make_reference(cfg)
    dt = 1.0 / cfg.controller.rate_hz
    figures = {}
    for name, r, d in _each_gap(o):
        stale = next(
            m for _, m in o["states"][r].all() if m.mode == "stale" and m.stamp > d["t_last"]
        )
        resumed = next(
            m for _, m in o["states"][r].all() if m.mode == "tracking" and m.stamp > stale.stamp
        )
        p = d["resume_pose"]
        step = control_step(law, (p.x, p.y, p.theta), hold_sample(ref, stale.t), tuple(stale.W), dt)
        robot = cfg.robots[ROBOTS.index(r)]
        sat = saturate(step.v, step.w, robot.limits, robot.drive, (0.0, 0.0), dt)
        first = d["after"][0]
        figures[name] = {
            "paused_t": stale.t,
            "resumed_t": resumed.t,
            "cmd": (first.v, first.w),
            "law": (sat.v, sat.w),
            "cmd_seq": first.seq,
            "resumed_seq": resumed.seq,
            "stale_seq": stale.seq,
            "pose": (p.seq, p.x, p.y, p.theta),
            "resumed_z": resumed.z,
            "law_z": tuple(step.z),
            "poses_after": [
                (q.seq, round(q.capture_time - d["t_last"], 4)) for q in d["poses_from_resume"][:4]
            ],
            "cmds_after": [
                (m.seq, m.stop, round(m.pose_time - d["t_last"], 4) if m.pose_time else 0)
                for m in d["cmds"]
                if m.stamp > d["t_last"]
            ][:5],
        }
        assert first.pose_time == p.capture_time
        assert resumed.t == stale.t
        assert (first.v, first.w) == (sat.v, sat.w), figures[name]
    report("pose_gap_law_at_paused_clock", gaps=figures)


def stall_figures(o: dict, r: str, d: dict) -> dict:
    """The sim robot's poses across a gap: consecutive jumps, and how far it went."""
    seq = [d["last_pose"]] + d["poses_from_resume"][:4]
    pairs = [
        (round(b.capture_time - a.capture_time, 4), round(math.hypot(b.x - a.x, b.y - a.y), 4))
        for a, b in zip(seq, seq[1:])
    ]
    v_max = o["cfg"].robots[ROBOTS.index(r)].limits.v_max
    a, b = seq[0], seq[-1]
    return {
        "pose_pairs_across_gap_dt_s_dist_m": pairs,
        "largest_jump_beyond_v_max_m": round(max(dist - v_max * dt for dt, dist in pairs), 4),
        "moved_across_gap_m": round(math.hypot(b.x - a.x, b.y - a.y), 4),
        "watchdog_bound_m": round(abs(d["before"][-1].v) * SIM_CMD_TIMEOUT + 0.01, 4),
    }


def stall_violations(f: dict, o: dict) -> list[str]:
    out = []
    if f["largest_jump_beyond_v_max_m"] > JITTER_M:
        out.append("a pose jump faster than v_max")
    if f["moved_across_gap_m"] > f["watchdog_bound_m"]:
        out.append("drove past its watchdog")
    return out


def test_pose_gap_frozen_sim_robot_neither_jumps_nor_drives_past_its_watchdog(crash_lab):
    """What the sim robot reports across its own 1 s stall is something a robot could do.

    * Between consecutive poses across and just after the stall, the robot
      covers at most v_max times their capture-time difference, plus
      JITTER_M (no noise is configured; the allowance is what 50 ms of
      scheduling delay between stamping and sampling a capture can add).
    * Across the stall it moves at most |v| x sim.cmd_timeout + 1 cm, v the
      speed it was commanded before: its watchdog stops it after
      sim.cmd_timeout without a valid frame, stall or no stall (the
      bridge's frames could not reach it).

    Whether it misbehaves is a race between the sim's threads when it
    wakes up, so the scenario repeats the gap (up to MAX_GAPS) until it
    does; a sim that never misbehaves goes through all of them.
    """
    o = crash_lab
    need(o, "start", "pose_gap")
    figures = {name: stall_figures(o, r, d) for name, r, d in _each_gap(o)}
    report(
        "sim_stall",
        gaps_run=len(o["pose_gap"]["gaps"]),
        sim_cmd_timeout_s=SIM_CMD_TIMEOUT,
        gaps=figures,
    )
    bad = {name: stall_violations(f, o) for name, f in figures.items()}
    assert not any(bad.values()), {n: (v, figures[n]) for n, v in bad.items() if v}


def test_controller_sigkill_stops_the_robot_and_the_restart_resumes_from_the_checkpoint(crash_lab):
    """Fault: SIGKILL to the controller (law adp_fxt, learned weights) while it drives."""
    o = crash_lab
    need(o, "start", "controller_kill")
    k = o["controller_kill"]
    ev = o["events"]
    crashes = [e for e in ev if e["kind"] == "crash" and e.get("node_name") == "controller"]
    assert len(crashes) == 1 and "-9" in crashes[0]["text"], crashes
    figures = {}
    for r in ROBOTS:
        still = stopped_at(o["poses"][r].track(k["t_kill"]), k["t_kill"])
        assert still is not None and still - k["t_kill"] < CMD_TIMEOUT + 0.1, (
            r,
            still and still - k["t_kill"],
        )
        resumes = [e for e in ev if e["kind"] == "checkpoint_resume" and e["robot"] == r]
        assert len(resumes) == 1 and resumes[0]["t"] > k["t_kill"], resumes
        assert resumes[0]["W"] == k["ckpt"][r]  # exactly the weights on disk when it was killed
        W_ck = np.array(k["ckpt"][r])
        # From the new controller's resume on: a state and command of the killed one still in
        # flight just after t_kill (seen once: seq 1179 at t = 9.98 s) are not the new one's.
        t_first, first = first_checkable_state(o, r, resumes[0]["t"])
        assert first.mode == "tracking"
        W_first = np.array(first.W)
        # The first state this test received from the new controller is after `seq` control steps;
        # run the law over the same poses from the checkpoint: the weights must agree to the bit.
        W_replayed, steps = replay_weights(o, r, t_first, first, k["ckpt"][r])
        assert list(W_replayed) == first.W, (W_replayed, first.W)
        W_from_zero, _ = replay_weights(o, r, t_first, first, o["W0"])
        assert list(W_from_zero) != first.W
        d_ck = float(np.max(np.abs(W_first - W_ck)))
        d_init = float(np.max(np.abs(W_ck - np.array(o["W0"]))))
        assert d_init > 1e-3  # learned weights, not the initial ones
        figures[r] = {
            "stopped_after_kill_s": round(still - k["t_kill"], 4),
            "first_state_after_kill_s": round(t_first - k["t_kill"], 3),
            "resume_event_after_kill_s": round(resumes[0]["t"] - k["t_kill"], 3),
            "W_checkpoint": [round(x, 5) for x in W_ck],
            "W_first_state": [round(x, 5) for x in W_first],
            "first_state_after_steps": steps,
            "max_W_diff_first_vs_checkpoint": d_ck,
            "max_W_checkpoint_vs_initial": d_init,
        }
    starts = [
        e["t"] - k["t_kill"]
        for e in ev
        if e["node"] == "controller" and e["kind"] == "start" and e["t"] > k["t_kill"]
    ]
    report(
        "controller_sigkill",
        cmd_timeout_s=CMD_TIMEOUT,
        tracking_again_after_kill_s=round(k["t_tracking"] - k["t_kill"], 3),
        new_controller_started_after_kill_s=round(starts[0], 3) if starts else None,
        robots=figures,
    )


def test_corrupt_and_foreign_checkpoints_are_refused_and_the_robots_track(crash_lab):
    """Fault: a truncated checkpoint for qbot1 and one of another law for qbot2 in the run folder
    before start."""
    o = crash_lab
    need(o, "start", "pose_gap", "bridge_kill", "settle", "sigterm")
    ev = o["events"]
    start = next(e for e in ev if e["node"] == "controller" and e["kind"] == "start")
    refused = {e["robot"]: e for e in ev if e["kind"] == "checkpoint_refused"}
    assert set(refused) == set(ROBOTS), refused
    assert all(e["level"] == "warn" and e["t"] < start["t"] for e in refused.values())
    assert "corrupt" in refused["qbot1"]["text"] and "initial weights" in refused["qbot1"]["text"]
    assert "foreign" in refused["qbot2"]["text"] and "adp_uub" in refused["qbot2"]["text"]
    t_kill = o.get("controller_kill", {}).get("t_kill", math.inf)
    assert not [e for e in ev if e["kind"] == "checkpoint_resume" and e["t"] < t_kill]
    figures = {}
    for r in ROBOTS:
        t_first, first = first_checkable_state(o, r, 0.0, o["pose_gap"]["gaps"][0]["t_stop"])
        # Replayed from the initial weights over the same poses, the law gives exactly the weights
        # of the first state received: the controller started from the initial weights.
        W_replayed, steps = replay_weights(o, r, t_first, first, o["W0"])
        assert list(W_replayed) == first.W, (W_replayed, first.W)
        # Tracks: the error of the last state before the first fault is well below the first one.
        z = [
            math.hypot(m.z[0], m.z[1])
            for t, m in o["states"][r].all()
            if t < o["pose_gap"]["gaps"][0]["t_stop"]
        ]
        assert z[-1] < 0.5 * z[0], (z[0], z[-1])
        figures[r] = {
            "refused": refused[r]["text"].split(": ", 1)[1][:80],
            "first_state_after_steps": steps,
            "pos_err_first": round(z[0], 3),
            "pos_err_before_first_fault": round(z[-1], 3),
        }
    s = read_json(o["run"] / "summary.json")
    for r in ROBOTS:
        rs = s["robots"][r]
        figures[r].update(settle_s=rs["settle_s"], final_err=rs["final_err"])
        assert rs["settle_s"] is not None and rs["final_err"] < 0.05, rs
    report(
        "checkpoint_refused",
        settle_phase_s=round(o["settle"]["t_settled"] - o["bridge_kill"]["t_moving"], 2),
        robots=figures,
    )


@pytest.fixture
def bridge_killed(crash_lab):
    """``(observations, the bridge_kill phase, events)`` of the crash lab, whose bridge was
    SIGKILLed and restarted, its run ended (the test fails if a phase did not run)."""
    need(crash_lab, "start", "bridge_kill", "sigterm")
    return crash_lab, crash_lab["bridge_kill"], crash_lab["events"]


def test_bridge_sigkill_robot_stops_itself_and_the_restarted_bridge_takes_over(bridge_killed):
    """Fault: SIGKILL to the bridge; the robot's own watchdog must stop it, the launcher restarts
    the bridge."""
    o, k, ev = bridge_killed
    sim = read_json(o["run"] / "sim-stats.json")
    figures = {}
    for r in ROBOTS:
        still = stopped_at(o["poses"][r].track(k["t_kill"]), k["t_kill"])
        assert still is not None and still - k["t_kill"] < SIM_CMD_TIMEOUT + 0.1, (
            r,
            still and still - k["t_kill"],
        )
        wd = [
            e
            for e in ev
            if e["node"] == "sim"
            and e["kind"] == "watchdog"
            and e["robot"] == r
            and e["t"] > k["t_kill"]
        ]
        assert wd, r
        rs = sim["robots"][r]
        # No replay: the new bridge's sequence numbers start above the old one's.  (Frames that sat
        # in the robot's socket through the pose-gap stall past the frame window may be refused as
        # stale_time.)
        assert rs["rejected_by_reason"].get("replay", 0) == 0, rs["rejected_by_reason"]
        assert set(rs["rejected_by_reason"]) <= {"stale_time"}, rs["rejected_by_reason"]
        assert rs["watchdog_stops"] >= 1
        figures[r] = {
            "stopped_after_kill_s": round(still - k["t_kill"], 4),
            "watchdog_after_kill_s": round(wd[0]["t"] - k["t_kill"], 4),
        }
    assert k["new_pid"] != k["pids_before"]["bridge"]
    report(
        "bridge_sigkill",
        sim_cmd_timeout_s=SIM_CMD_TIMEOUT,
        moving_again_after_kill_s=round(k["t_moving"] - k["t_kill"], 3),
        robots=figures,
    )


def test_peers_notice_the_bridge_leave_and_come_back_and_nobody_else_restarts(bridge_killed):
    """Fault: a Zenoh peer (the bridge) goes away and comes back; the others see it through
    liveliness."""
    o, k, ev = bridge_killed
    assert k["pids_after"] == {n: k["pids_before"][n] for n in ("controller", "sim", "mirror")}
    s = read_json(o["run"] / "summary.json")
    assert s["restarts"] == {"mirror": 0, "sim": 0, "bridge": 1, "controller": 1}, s["restarts"]
    # The test's own peer.
    seen = [(t, kind) for t, n, kind in o["alive"] if n == "bridge" and t > k["t_kill"] - 0.01]
    assert [kind for _, kind in seen][:2] == ["SampleKind.DELETE", "SampleKind.PUT"], seen
    # The controller (its event log).
    left, joined = (
        [
            e
            for e in ev
            if e["node"] == "controller"
            and e["kind"] == kind
            and "bridge" in e["text"]
            and e["t"] > k["t_kill"]
        ]
        for kind in ("peer_left", "peer_joined")
    )
    assert left and joined and left[0]["t"] < joined[0]["t"], (left, joined)
    # The mirror (its text log in the recording, and its stats).
    rows = text_rows(o["run"] / "recording.rrd", "/log/presence")
    bridge_rows = [x for x in rows if x.startswith("bridge ")]
    assert bridge_rows == ["bridge joined", "bridge left", "bridge joined", "bridge left"], (
        rows
    )  # the last: shutdown
    mirror = read_json(o["run"] / "mirror-stats.json")
    assert mirror["presence"].get("bridge") == "gone"  # it went away for good at the shutdown
    report(
        "peer_leaves_and_returns",
        controller_noticed_after_s=round(left[0]["t"] - k["t_kill"], 4),
        test_peer_noticed_after_s=round(seen[0][0] - k["t_kill"], 4),
        bridge_back_after_s=round(seen[1][0] - k["t_kill"], 3),
        presence_rows=bridge_rows,
        pids_unchanged=k["pids_after"],
    )


def test_sigterm_to_the_launcher_stops_everything_cleanly_and_leaves_whole_files(crash_lab):
    """Fault: SIGTERM to the launcher mid-run, as a service manager stops it."""
    o = crash_lab
    need(o, "sigterm")
    st = o["sigterm"]
    run = o["run"]
    assert st["rc"] == 0, o["output"][-2000:]
    s = read_json(run / "summary.json")
    assert s["stopped_by"] == "SIGTERM"
    # Every node exited 0: the launcher logs an `exit` event for any other code than 0 (or death by
    # SIGTERM), and a node that died by SIGTERM would not have written its own last event.
    ev = o["events"]
    assert not [e for e in ev if e["kind"] == "exit"], [e for e in ev if e["kind"] == "exit"]
    last = {"controller": "stop", "bridge": "shutdown", "sim": "shutdown", "mirror": "stopped"}
    for node, kind in last.items():
        assert [
            e for e in ev if e["node"] == node and e["kind"] == kind and e["t"] >= st["t_term"]
        ], node
    text = (run / "events.jsonl").read_bytes()
    assert text.endswith(b"\n") and len(text.splitlines()) == len(
        ev
    )  # whole lines only, each parsed above
    assert (ev[-1]["node"], ev[-1]["kind"], ev[-1]["text"]) == (
        "launcher",
        "stop",
        "lab stopped: SIGTERM",
    )
    for f in ("controller-stats.json", "bridge-stats.json", "sim-stats.json", "mirror-stats.json"):
        read_json(run / f)
    assert (
        read_json(run / "bridge-stats.json")["exit"] == "ok"
        and read_json(run / "sim-stats.json")["exit"] == "ok"
    )
    # The recording reads back whole and verifies.
    from rerun.chunk import RrdReader

    rows = sum(ch.num_rows for ch in RrdReader(run / "recording.rrd").stream() if not ch.is_static)
    mirror = read_json(run / "mirror-stats.json")
    assert rows > 1000 and mirror["totals"]["dropped"] == 0
    verify = subprocess.run(
        [str(Path(sys.executable).with_name("rerun")), "rrd", "verify", str(run / "recording.rrd")],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "CI": "1"},
    )
    assert verify.returncode == 0, verify.stdout + verify.stderr
    # The checkpoint reads back whole: the weights the controller ended with.
    cfg = o["cfg"]
    adp, _ = cfg.gains()
    ctl = read_json(run / "controller-stats.json")
    figures = {}
    for r in ROBOTS:
        W, doc = checkpoint.load(run, r, "adp_fxt", adp, o["n_weights"])
        assert W == ctl["robots"][r]["W_final"]
        # The robot was stopped: the controller's last commands are stops, and the poses go still.
        cmds = [m for _, m in o["cmds"][r].all()]
        assert len(cmds) > 100 and all(m.stop for m in cmds[-3:]), cmds[-3:]
        still = stopped_at(o["poses"][r].track(st["t_term"]), st["t_term"], hold=0.1)
        assert still is not None, r
        figures[r] = {"stopped_after_sigterm_s": round(still - st["t_term"], 4)}
    report(
        "launcher_sigterm",
        exit_s=round(st["t_exit"] - st["t_term"], 3),
        rrd_rows=rows,
        events=len(ev),
        robots=figures,
    )


# --- the lossy link ----------------------------------------------------------------------------

LOSSY_DURATION = 15.0  # s of trajectory
RELAY = {"loss": 0.2, "jitter": 0.05, "duplicate": 0.1, "seed": 20251213}


@pytest.fixture(scope="module")
def lossy_lab(tmp_path_factory):
    """The nodes started by the test; the bridge reaches the sim robot only through the impairing
    relay."""
    from adp_service.launcher import build_summary

    tmp = tmp_path_factory.mktemp("lossy")
    run = tmp / "run"
    sim_cfg = write_config(tmp, mirror="off")
    cfg = load_config(sim_cfg)
    sim_port = cfg.robots[0].link.port
    relay = Relay(sim_port, max_run=LOSSY_DURATION + 60.0, **RELAY).start()
    bridge_cfg = tmp / "bridge.toml"
    text = sim_cfg.read_text()
    assert text.count(f"port = {sim_port} }}") == 1
    bridge_cfg.write_text(text.replace(f"port = {sim_port} }}", f"port = {relay.port} }}"))
    write_key(run)
    nodes = Nodes(run)
    w = Watcher(sim_cfg, retry_ms=100)
    links = record(w, "e2e/robots/qbot1/link", LinkStats)
    out = {"run": run, "cfg": cfg, "relay_port": relay.port, "sim_port": sim_port}
    try:
        nodes.start("sim", sim_cfg)
        nodes.start("bridge", bridge_cfg)
        w.wait_for_node("sim")
        w.wait_for_node("bridge")
        nodes.start("controller", bridge_cfg, "--duration", str(LOSSY_DURATION))
        out["controller_rc"] = nodes.procs["controller"].wait(LOSSY_DURATION + 60)
        out["bridge_rc"] = nodes.stop("bridge")
        out["sim_rc"] = nodes.stop("sim")
    finally:
        w.close()
        nodes.close()
        relay.stop()
    out["truth"] = relay.truth()
    out["links"] = [m for _, m in links.all()]
    out["summary"] = build_summary(run, cfg)
    out["sim"] = read_json(run / "sim-stats.json")
    out["bridge"] = read_json(run / "bridge-stats.json")
    return out


def test_lossy_link_rejects_replays_reports_its_loss_and_still_settles(lossy_lab):
    """Fault: 20 % of frames lost each way, 0-50 ms jitter, 10 % duplicated (so also reordered)."""
    o = lossy_lab
    assert (o["controller_rc"], o["bridge_rc"], o["sim_rc"]) == (0, 0, 0)
    truth = o["truth"]
    robot = o["sim"]["robots"]["qbot1"]
    link = o["bridge"]["robots"]["qbot1"]["link"]
    s = o["summary"]
    last = o["links"][-1]
    report(
        "lossy_link",
        relay=truth,
        robot_rejected_by_reason=robot["rejected_by_reason"],
        robot_accepted=robot["frames_accepted"],
        bridge_link=link,
        linkstats_last_loss=last.loss,
        settle_s=s["settle_s"],
        final_err=s["robots"]["qbot1"]["final_err"],
        latency_ms=s["latency_ms"],
    )
    # The relay really impaired both ways, about as configured.
    for d in ("commands", "replies"):
        assert abs(truth[d]["loss"] - RELAY["loss"]) < 0.04 and truth[d]["duplicated"] > 0, truth[d]
    # Duplicates and frames overtaken by newer ones are refused by sequence at the robot end.
    assert robot["rejected_by_reason"].get("replay", 0) > 0, robot
    assert set(robot["rejected_by_reason"]) <= {"replay", "stale_time"}, (
        robot
    )  # nothing else was wrong with them
    # The bridge's loss is what the relay made of the link: no reply delivered, both directions
    # counted.
    assert link["sent"] == truth["command_frames"]
    # The two can only disagree on frames the bridge had not resolved when it stopped (pending) and
    # on replies that came after its reply_timeout (late, beyond the duplicated replies).
    slack = (link["pending"] + max(0, link["late"] - truth["replies"]["duplicated"])) / link[
        "sent"
    ] + 0.005
    assert abs(link["loss"] - truth["expected_loss"]) <= slack, (link, truth)
    assert abs(last.loss - link["loss"]) < 0.02, (last, link)  # LinkStats on Zenoh says the same
    assert link["late"] > 0  # duplicated replies, counted as late, not as acks
    # And the robot still tracks.
    assert s["settle_s"] is not None and s["robots"]["qbot1"]["final_err"] < 0.05, s["robots"][
        "qbot1"
    ]
