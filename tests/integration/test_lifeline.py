"""The launcher's death and its stop signals (issue 11 item 2), with real processes on loopback.

* SIGKILL to the launcher: every node sees its lifeline pipe close, stops its robot, writes its
  stats and exits; none is left after 1 s.
* SIGHUP to the launcher is a stop like SIGTERM: ordered, summary printed, exit 0.
* Ctrl-C twice, as a terminal sends it (SIGINT to the whole process group): the second during
  the stop, or held down from the summary to the launcher's exit: exit 0 with the whole summary.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest

from .labkit import Lab, Watcher, report, write_config

NODES = ("mirror", "sim", "bridge", "controller")


def running(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie waiting for its reaper counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


def start_lab(tmp_path: Path, duration: float = 40.0) -> tuple[Lab, Watcher, dict[str, int]]:
    cfg = write_config(tmp_path)
    lab = Lab(cfg, tmp_path / "run", duration=duration)
    w = Watcher(cfg)
    w.wait_for_poses(120, timeout=30)
    w.wait_for_node("controller")
    pids = {n: lab.pid_of(n) for n in NODES}
    time.sleep(1.0)  # the robot is driving
    return lab, w, pids


def events(run: Path) -> list[dict]:
    return [json.loads(ln) for ln in (run / "events.jsonl").read_text().splitlines()]


def test_sigkill_to_the_launcher_stops_every_node_and_robot(tmp_path):
    lab, w, pids = start_lab(tmp_path)
    try:
        t0 = time.time()
        os.kill(lab.proc.pid, signal.SIGKILL)
        gone: dict[str, float] = {}
        while len(gone) < len(pids) and time.time() - t0 < 5.0:
            for n, pid in pids.items():
                if n not in gone and not running(pid):
                    gone[n] = time.time() - t0
            time.sleep(0.005)
        left = [n for n in pids if n not in gone]
        assert not left, f"still running 5 s after the launcher's SIGKILL: {left}"
        last = max(gone.values())
        ev = events(lab.run_dir)
        after = [e for e in ev if e["t"] >= t0]

        def at(node: str, kind: str) -> float:
            hits = [e["t"] - t0 for e in after if e["node"] == node and e["kind"] == kind]
            assert hits, f"no {kind} event from {node} after the kill"
            return hits[0]

        wheels_zeroed = at("sim", "shutdown")
        stop_frames = at("bridge", "shutdown")
        controller_stop = at("controller", "stop")
        report(
            "launcher_sigkill",
            last_node_gone_s=round(last, 3),
            gone_s={n: round(v, 3) for n, v in gone.items()},
            sim_wheels_zeroed_s=round(wheels_zeroed, 3),
            bridge_stop_frames_s=round(stop_frames, 3),
            controller_stop_s=round(controller_stop, 3),
        )
        assert last <= 1.0, gone
        assert wheels_zeroed <= 1.0 and stop_frames <= 1.0 and controller_stop <= 1.0
        for n in ("sim", "bridge", "mirror"):  # each says why it stopped
            assert any(
                e["node"] == n and e["kind"] == "stopping" and e.get("why") == "launcher gone"
                for e in after
            ), n
        for n in NODES:  # nothing recorded is lost
            stats = json.loads((lab.run_dir / f"{n}-stats.json").read_text())
            assert stats, n
        assert json.loads((lab.run_dir / "sim-stats.json").read_text())["exit"] == "ok"
        assert (lab.run_dir / "recording.rrd").stat().st_size > 0
    finally:
        w.close()
        lab.close()


def whole(summary: dict) -> None:
    assert all(summary["nodes"][n] for n in NODES), summary["nodes"]  # every node's stats are in
    r = summary["robots"]["qbot1"]
    assert r["Jc"] and r["final_err"] is not None and r["link"], r
    assert summary["recording"], summary


def test_sighup_to_the_launcher_stops_cleanly_with_a_summary(tmp_path):
    lab, w, _ = start_lab(tmp_path)
    try:
        t0 = time.time()
        os.kill(lab.proc.pid, signal.SIGHUP)
        assert lab.wait(30) == 0, lab.output()
        report("launcher_sighup", exit_s=round(time.time() - t0, 3))
        s = lab.summary()
        assert s["stopped_by"] == "SIGHUP", s["stopped_by"]
        whole(s)
        assert "run summary" in lab.output() and "stopped by: SIGHUP" in lab.output()
    finally:
        w.close()
        lab.close()


@pytest.mark.parametrize("second", ["during the stop", "after the summary"])
def test_double_ctrl_c_exits_0_with_the_whole_summary(tmp_path, second):
    lab, w, _ = start_lab(tmp_path)
    try:
        t0 = time.time()
        os.killpg(lab.proc.pid, signal.SIGINT)  # a terminal's Ctrl-C: the whole foreground group
        if second == "during the stop":
            time.sleep(0.15)
            os.killpg(lab.proc.pid, signal.SIGINT)
        else:  # the nodes stopped on the first one; once the summary is written, Ctrl-C held
            deadline = time.time() + 20  # down: a SIGINT every 5 ms until the launcher is gone,
            while not (lab.run_dir / "summary.json").exists() and time.time() < deadline:
                time.sleep(0.005)  # through its printing and Python's own teardown
            while lab.proc.poll() is None and time.time() < deadline:
                try:
                    os.killpg(lab.proc.pid, signal.SIGINT)
                except ProcessLookupError:
                    break
                time.sleep(0.005)
        assert lab.wait(30) == 0, lab.output()
        report("launcher_double_sigint", second=second, exit_s=round(time.time() - t0, 3))
        s = lab.summary()
        assert s["stopped_by"] == "SIGINT", s["stopped_by"]
        if second == "during the stop":  # counted (a later one comes after summary.json)
            assert s["signals"] == 2, s.get("signals")
        whole(s)
        out = lab.output()
        assert "run summary" in out and "Traceback" not in out, out
    finally:
        w.close()
        lab.close()
