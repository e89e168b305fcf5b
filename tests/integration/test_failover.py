"""Failover with real processes: the launcher runs two secure routers on loopback (the two hosts
of a lab: ``deploy/zenoh/router.json5`` with test certificates, TLS, users and the access list,
joined to each other) and the lab's nodes as their clients, two controllers (``primary`` owning
the robot, ``standby`` standing by) each a client of a different router.

* SIGKILL the owner mid-run: the standby takes the robot over from the handed-over state (the
  weights it goes on from are bit for bit the last ones the primary handed over), the robot
  never stops (no stop command, no watchdog stop at the bridge or at the robot end), the
  restarted primary stands by, and the run settles.
* SIGSTOP the owner past the takeover timeout, then SIGCONT it: the standby takes over on the
  silent handover stream; none of the woken primary's commands reaches the robot (the bridge
  refuses its stale epoch and counts it), and the primary stands by.

Bounds are generous (the machine is loaded); the handover time is measured in
``bench/failover.py``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from adp_service.messages import Handover, WheelCommand

from .certs import make_server_certs
from .labkit import Lab, Watcher, events_of, free_ports, read_json, record, wait_for, write_config

ROBOT = "qbot1"
PREFIX = "adp"  # the access list's
DURATION = 20.0  # s of trajectory
REPO = Path(__file__).resolve().parents[2]
USERS = ("primary", "standby", "router-a", "router-b")


@pytest.fixture(scope="module")
def secrets(tmp_path_factory) -> Path:
    """The lab's secrets as deploy/zenoh/mksecrets.sh makes them, with the users of two hosts and
    a standby, the certificates from certs.py, and the shipped router file pointing there."""
    d = tmp_path_factory.mktemp("secrets")
    make_server_certs(d)
    users = [a for u in USERS for a in ("-u", u)]
    r = subprocess.run(
        ["bash", str(REPO / "deploy/zenoh/mksecrets.sh"), "-d", str(d), *users],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 0, r.stderr
    text = (REPO / "deploy/zenoh/router.json5").read_text()
    (d / "router.json5").write_text(text.replace("deploy/zenoh/secrets", str(d)))
    return d


def failover_config(tmp: Path, secrets: Path, a: int, b: int, **controller) -> Path:
    ea, eb = f"tls/localhost:{a}", f"tls/localhost:{b}"
    router = str(secrets / "router.json5")
    extra = (
        f'[zenoh.routers.router-a]\nfile = "{router}"\nlisten = ["tls/127.0.0.1:{a}"]\n'
        f'[zenoh.routers.router-b]\nfile = "{router}"\nlisten = ["tls/127.0.0.1:{b}"]\n'
        f'connect = ["{ea}"]\n'
        '[[controller.roles]]\nname = "primary"\nowns = ["*"]\npriority = 10\n'
        '[[controller.roles]]\nname = "standby"\nstandby_for = ["*"]\npriority = 5\n'
    )
    return write_config(
        tmp,
        extra=extra,
        mirror="off",
        prefix=PREFIX,
        # generous for this loaded machine: a stall of a few hundred ms must not stop the robot
        # (pose_timeout, cmd_timeout) nor make a standby take a live owner's robot
        controller={
            "rate_check": False,
            "pose_timeout": 0.4,
            "takeover_timeout": 1.0,
            **controller,
        },
        bridge={"cmd_timeout": 1.0},
        sim={"cmd_timeout": 1.0},
        zenoh={
            "mode": "client",
            "connect": [ea],
            "connect_of": {"standby": [eb]},
            "config_file": f"{secrets}/{{node}}.json5",
        },
        x0="x0 = [0.0, -0.9, 0.0]",
    )


def pid_of(run: Path, node: str) -> int:
    return read_json(run / "nodes.json", 10)[node]["pid"]


def owner_events(run: Path, kind: str) -> list[dict]:
    return [e for e in events_of(run) if e["kind"] == kind]


@pytest.fixture
def lab(tmp_path, nodes, secrets):
    a, b = free_ports(2)
    run = nodes.run_dir  # the harness made it
    made = {}

    def make(**controller):
        cfg = failover_config(tmp_path, secrets, a, b, **controller)
        made["lab"] = Lab(cfg, run, duration=DURATION, nodes=nodes)
        wait_for(lambda: (run / "nodes.json").exists(), 30, "the routers")
        made["watcher"] = w = Watcher(cfg, prefix=PREFIX, session=observer(secrets, a))
        return run, made["lab"], w

    yield make
    if "watcher" in made:
        made["watcher"].close()


def observer(secrets: Path, port: int):
    """A client session of router A as the mirror's user (which may observe everything); it
    retries until the router is up."""
    import zenoh

    zc = zenoh.Config.from_file(str(secrets / "mirror.json5"))
    zc.insert_json5("mode", '"client"')
    zc.insert_json5("scouting/multicast/enabled", "false")
    zc.insert_json5("connect/endpoints", json.dumps([f"tls/localhost:{port}"]))
    end = time.time() + 30
    while True:
        try:
            return zenoh.open(zc)
        except zenoh.ZError:
            if time.time() > end:
                raise
            time.sleep(0.2)


def driving(cmds, owner: str, since: float = 0.0) -> bool:
    return any(m.owner == owner and not m.stop for t, m in cmds.since(since))


def test_sigkill_of_the_owner_hands_the_robot_to_the_standby_without_a_stop(lab):
    run, lab_, w = lab()
    cmds = record(w, f"{PREFIX}/robots/{ROBOT}/wheels/cmd", WheelCommand)
    hos = record(w, f"{PREFIX}/robots/{ROBOT}/handover", Handover)
    wait_for(lambda: driving(cmds, "primary"), 60, "the primary's commands")
    wait_for(lambda: owner_events(run, "standby"), 30, "the standby standing by")
    time.sleep(6.0)  # mid-run, the weights learning
    pid = pid_of(run, "primary")
    os.kill(pid, signal.SIGKILL)
    t_kill = time.time()
    wait_for(lambda: driving(cmds, "standby", t_kill), 20, "the standby's commands")
    assert lab_.wait(DURATION + 60) == 0, lab_.output()
    s = lab_.summary()

    # the standby took over at epoch 2 from the last handover the primary published
    take = owner_events(run, "takeover")
    assert len(take) == 1 and take[0]["node"] == "standby" and take[0]["epoch"] == 2, take
    last = [m for t, m in hos.all() if m.owner == "primary" and t < t_kill + 0.05][-1]
    assert take[0]["handover_seq"] == last.seq
    assert take[0]["W"] == list(last.W)  # bit for bit: JSON floats round-trip exactly
    assert last.W != hos.all()[0][1].W  # it had learned something by then

    # the robot never stopped: no stop command, no watchdog stop at the bridge or the robot end
    assert [h["from"] for h in s["handovers"]] == ["primary"], s["handovers"]
    assert [h["to"] for h in s["handovers"]] == ["standby"]
    gap = s["handovers"][0]["gap_s"]
    assert gap is not None and 0 < gap < 0.9, gap  # under the bridge's timeout
    r = s["robots"][ROBOT]
    assert r["stops_at_robot"] == 0, r
    bridge = json.loads((run / "bridge-stats.json").read_text())["robots"][ROBOT]
    end = read_json(run / "standby-stats.json")["robots"][ROBOT]["finished_at"]
    watchdogs = [
        e
        for e in events_of(run)
        if e["kind"] in ("stop", "watchdog") and e["node"] in ("bridge", "sim") and e["t"] < end
    ]
    assert watchdogs == [], watchdogs  # the bridge's and the robot end's, before the end
    stops_mid_run = [
        m for t, m in cmds.all() if m.stop and t < t_kill + 1.0
    ]  # the trajectory's end is far later
    assert stops_mid_run == [], stops_mid_run

    # the restarted primary stood by: none of its commands reached the robot after the kill
    fence = bridge["fence"]
    assert fence["owner"] == "standby" and fence["epoch"] == 2
    assert fence["last_accepted_by_owner"]["primary"] < t_kill + 0.05
    assert s["restarts"]["primary"] == 1
    assert any(e["node"] == "primary" for e in owner_events(run, "standby"))
    assert pid_of(run, "primary") != pid  # nodes.json names the restarted one

    # the run still settles, from the standby's figures
    assert r["owner"] == "standby"
    assert r["settle_s"] is not None and r["final_err"] < 0.05, r


def test_a_frozen_owner_that_wakes_after_the_takeover_is_fenced(lab):
    # poses up to 3 s old are taken: the woken primary steps on its backlog and commands (at its
    # old epoch) before it hears the standby's handover
    run, lab_, w = lab(max_pose_age=3.0)
    cmds = record(w, f"{PREFIX}/robots/{ROBOT}/wheels/cmd", WheelCommand)
    wait_for(lambda: driving(cmds, "primary"), 60, "the primary's commands")
    wait_for(lambda: owner_events(run, "standby"), 30, "the standby standing by")
    time.sleep(3.0)
    pid = pid_of(run, "primary")
    os.kill(pid, signal.SIGSTOP)
    t_stop = time.time()
    try:
        wait_for(lambda: driving(cmds, "standby", t_stop), 20, "the standby's commands")
        time.sleep(1.0)
    finally:
        os.kill(pid, signal.SIGCONT)
    t_cont = time.time()
    wait_for(
        lambda: any(e["node"] == "primary" for e in owner_events(run, "lost_robot")),
        20,
        "the primary standing by",
    )
    assert lab_.wait(DURATION + 60) == 0, lab_.output()
    s = lab_.summary()
    bridge = json.loads((run / "bridge-stats.json").read_text())["robots"][ROBOT]
    fence = bridge["fence"]
    # none of its commands after waking reached the robot. Under load it steps on its backlog
    # and commands at its old epoch before it hears the standby's handover, and each such command
    # is refused; on a quiet host it often hears the higher epoch first and stands by silently
    woke = [m for t, m in cmds.since(t_cont) if m.owner == "primary"]
    assert all(m.epoch == 1 for m in woke), woke
    if woke:
        assert fence["refused_by_owner"].get("primary", 0) >= 1, fence
        assert fence["refused_by_reason"].get("fenced_epoch", 0) >= 1, fence
    print(f"woken owner sent {len(woke)} stale-epoch commands, all refused")
    assert fence["last_accepted_by_owner"]["primary"] < t_cont, fence
    assert fence["owner"] == "standby" and fence["epoch"] == 2
    assert [(h["from"], h["to"]) for h in s["handovers"]] == [("primary", "standby")]
    assert s["restarts"]["primary"] == 0
    r = s["robots"][ROBOT]
    assert r["owner"] == "standby" and r["settle_s"] is not None, r


def test_a_dead_router_cuts_off_only_its_own_host(lab):
    # router-b (the standby's host) dies: the robot keeps its owner and never stops; router-a
    # (the robot's host) dies for longer than cmd_timeout: the bridge's timeout stops the robot,
    # and the standby, cut off from the bridge, takes nothing; the launcher restarts each router
    # and the owner drives on
    run, lab_, w = lab()
    cmds = record(w, f"{PREFIX}/robots/{ROBOT}/wheels/cmd", WheelCommand)
    wait_for(lambda: driving(cmds, "primary"), 60, "the primary's commands")
    wait_for(lambda: owner_events(run, "standby"), 30, "the standby standing by")
    time.sleep(2.0)

    t_b = time.time()
    os.kill(pid_of(run, "router-b"), signal.SIGKILL)
    cut = wait_for(
        lambda: [e for e in owner_events(run, "cut_off") if e["t"] > t_b], 30, "the cut-off"
    )
    assert cut[0]["node"] == "standby"
    wait_for(lambda: _restarted(run, "router-b"), 30, "router-b back")
    wait_for(
        lambda: [e for e in owner_events(run, "in_sight") if e["t"] > cut[0]["t"]],
        30,
        "the standby seeing the bridge again",
    )
    time.sleep(2.0)
    bridge_stops = [e for e in events_of(run) if e["node"] == "bridge" and e["kind"] == "stop"]
    assert bridge_stops == [], bridge_stops  # the robot never stopped
    assert owner_events(run, "takeover") == []
    assert driving(cmds, "primary", time.time() - 1.0)

    # router-a down for longer than the bridge's cmd_timeout (1 s): killed, and killed again as
    # soon as the launcher restarts it (its second restart waits 1 s); one kill alone leaves a
    # gap of about the timeout (0.5 s restart, then the clients' reconnect), stopped or not
    t_a = time.time()
    first = pid_of(run, "router-a")
    os.kill(first, signal.SIGKILL)
    again = wait_for(lambda: (p := pid_of(run, "router-a")) != first and p, 30, "router-a back")
    os.kill(again, signal.SIGKILL)
    stop = wait_for(
        lambda: [e for e in events_of(run) if e["node"] == "bridge" and e["kind"] == "stop"],
        15,
        "the bridge stopping the robot",
    )
    assert stop[0]["t"] - t_a < 1.0 + 2.0, stop  # cmd_timeout after the first kill, generous
    wait_for(lambda: _restarted(run, "router-a", 2), 30, "router-a back again")
    wait_for(
        lambda: [
            e
            for e in events_of(run)
            if e["node"] == "bridge" and e["kind"] == "resume" and e["t"] > stop[0]["t"]
        ],
        40,
        "the owner driving again",
    )
    assert lab_.wait(DURATION + 90) == 0, lab_.output()
    s = lab_.summary()
    assert owner_events(run, "takeover") == [], owner_events(run, "takeover")
    assert s["handovers"] == []
    fence = json.loads((run / "bridge-stats.json").read_text())["robots"][ROBOT]["fence"]
    assert (fence["owner"], fence["epoch"]) == ("primary", 1)
    assert fence["accepted_by_owner"].get("standby", 0) == 0
    assert s["restarts"]["router-a"] == 2 and s["restarts"]["router-b"] == 1
    assert s["restarts"]["primary"] == 0 and s["restarts"]["standby"] == 0


def _restarted(run: Path, node: str, times: int = 1) -> bool:
    return read_json(run / "nodes.json", 10)[node]["restarts"] >= times
