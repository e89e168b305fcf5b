"""The whole simulated lab, end to end: ``adp-service`` starts the real processes over real Zenoh
and real UDP on loopback; the test watches and interferes from its own Zenoh peer."""

from __future__ import annotations

import collections
import math
import os
import signal
import socket
import time

import msgspec
import pytest

from adp_service.messages import encode

from .. import samples
from .labkit import Lab, Watcher, run_module, stopped_at, write_config


@pytest.fixture
def lab_dir(tmp_path):
    (tmp_path / "run").mkdir()
    return tmp_path


def bad_payloads(now: float):
    good = samples.pose(now, "qbot1")
    raw = msgspec.msgpack.encode
    return [
        b"\x00\xff garbage",
        encode(good)[:-4],
        raw(["pose", 1, "qbot1", 7, now, math.nan, 0.0, 0.0, now]),
        raw(["pose", 1, "qbot1", 8, now, 0.0, math.inf, 0.0, now]),
        raw(["pose", 1, "qbot1", 9, now, 1e308, 0.0, 0.0, now]),
        raw(["pose", 2, "qbot1", 10, now, 0.0, 0.0, 0.0, now]),  # wrong schema
        raw(["pose", 1, "intruder", 11, now, 0.0, 0.0, 0.0, now]),  # wrong robot id for the key
        raw(["pose", 1, "qbot1", 12, now - 3600, 0.0, 0.0, 0.0, now - 3600]),  # an hour old
        raw(["pose", 1, "qbot1", 13, now + 3600, 0.0, 0.0, 0.0, now + 3600]),  # an hour ahead
    ]


def test_sim_lab_tracks_rejects_garbage_and_records(lab_dir):
    cfg = write_config(lab_dir)
    lab = Lab(cfg, lab_dir / "run", duration=15.0)
    w = Watcher(cfg)
    try:
        w.wait_for_poses(120, timeout=20)
        w.wait_for_node("controller")
        sent = 0
        for _ in range(5):  # garbage and NaN while the robot is being driven
            for p in bad_payloads(time.time()):
                w.put("e2e/robots/qbot1/pose", p)
                sent += 1
            time.sleep(0.3)
        assert lab.wait(60) == 0, lab.output()
    finally:
        w.close()
        lab.close()
    s = lab.summary()
    out = lab.output()
    assert "run summary" in out and "pose-to-command latency" in out
    # Tracks and settles (the saturated faithful law on the experiment circle settles in
    # about 5-8 s).
    assert s["settle_s"] is not None and s["settle_s"] < 12, s
    assert s["robots"]["qbot1"]["final_err"] < 0.05
    # Every bad payload was rejected by the controller, and nothing else was.
    ctl = s["keys"]["controller"]["e2e/robots/qbot1/pose"]
    assert ctl["rejected"] == sent, ctl
    assert s["rejected"] >= sent
    # Latency measured at the robot end for every command it applied.
    lat = s["latency_ms"]
    assert lat["n"] > 1000 and 0 < lat["p50"] < 20 and lat["p50"] <= lat["p99"] <= lat["max"]
    assert set(("Jc", "Je", "settle_s", "latency_ms", "rejected", "dropped", "recording")) <= set(s)
    # The recording holds the run: read it back.
    from rerun.chunk import RrdReader

    rd = RrdReader(s["recording"])
    rows = collections.Counter()
    for ch in rd.stream():
        rows[ch.entity_path] += 0 if ch.is_static else ch.num_rows
    import json

    mirror = json.loads((lab.run_dir / "mirror-stats.json").read_text())["keys"]
    assert rows["/world/qbot1/robot"] == mirror["e2e/robots/qbot1/pose"]["logged"] > 1000
    assert mirror["e2e/robots/qbot1/pose"]["rejected"] >= 5 * 5  # the undecodable ones
    assert rows["/plots/qbot1/cmd"] == mirror["e2e/robots/qbot1/wheels/cmd"]["logged"] > 1000
    assert rows["/plots/qbot1/error"] > 100 and rows["/plots/qbot1/weights"] > 100
    assert rows["/plots/qbot1/link/loss"] >= 10
    logs = [p for p in rows if p.startswith("/log/")]
    assert logs and sum(rows[p] for p in logs) >= 5
    # The event log says what happened.
    kinds = {(e["node"], e["kind"]) for e in lab.events()}
    assert ("controller", "reject") in kinds and ("launcher", "stop") in kinds


def test_controller_sigkill_stops_the_robot_within_cmd_timeout(lab_dir):
    cfg = write_config(lab_dir, law="bc")
    lab = Lab(cfg, lab_dir / "run", duration=30.0)
    w = Watcher(cfg)
    try:
        w.wait_for_poses(120, timeout=20)
        deadline = time.time() + 20  # the controller checks its rate first, then drives
        while time.time() < deadline:
            moving = [v for _, v in w.speed_after(time.time() - 0.5)]
            if moving and min(moving) > 0.1:
                break
            time.sleep(0.2)
        else:
            pytest.fail(f"the robot never drove steadily: {moving[-10:]}")
        pid = lab.pid_of("controller")
        t_kill = time.time()
        os.kill(pid, signal.SIGKILL)
        time.sleep(1.5)
        with w.lock:
            track = [(t, x, y) for t, x, y, _ in w.poses]
        stopped = stopped_at(track, t_kill)  # rest to within 1 mm, to one mocap period
        assert stopped is not None, track[-20:]
        # bridge cmd_timeout is 0.5 s; the robot must be still within 0.6 s of the kill
        assert stopped - t_kill < 0.5 + 0.1, stopped - t_kill
        # The launcher restarts the controller, which drives again.
        lab.pid_of("controller")
        deadline = time.time() + 10
        while time.time() < deadline:
            sp2 = w.speed_after(time.time() - 0.3)
            if sp2 and min(v for _, v in sp2) > 0.05:
                break
            time.sleep(0.2)
        else:
            pytest.fail("tracking did not resume after the controller restart")
    finally:
        w.close()
        lab.close()
    crashes = [e for e in lab.events() if e["kind"] == "crash"]
    assert crashes and "controller" in crashes[0]["text"]
    assert lab.proc.returncode == 0, lab.output()


def test_port_taken_is_one_line_exit_2(lab_dir):
    cfg = write_config(lab_dir)
    from adp_service.config import load_config

    ep = load_config(cfg).zenoh.endpoints["controller"]
    port = int(ep.rsplit(":", 1)[1])
    s = socket.socket()
    s.bind(("127.0.0.1", port))
    s.listen()
    try:
        r = run_module("adp_service.cli", "--config", str(cfg), "--duration", "5", timeout=60)
    finally:
        s.close()
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and str(port) in lines[0] and "not available" in lines[0], r.stderr
