"""Where a stall of the control loop happens: per node, per thread, in time.

Runs one sim lab (``benchkit``: law ``adp_fxt``, paper-exp, fresh loopback ports), optionally
beside two busy processes or with the live dashboard open in headless Chromium, and records
while it runs:

* **On the wire** (a Zenoh peer of its own in the lab's mesh, at SCHED_FIFO when allowed): every
  pose and command of the robot with its arrival time, so that the worst gaps between
  consecutive poses (by the sim's ``capture_time`` and by arrival) and between consecutive
  commands are placed in time; per command ``stamp - pose_time`` (sim capture to the controller
  making the command: the pose's hop and the controller's work before its put) and ``arrival -
  stamp`` (the put and the command's hop).  A gap in pose capture times is the sim's; poses on
  time but commands late is the controller's.
* **In the kernel** (``/proc``, every ``--every`` s, 0.05 by default, from a process of its
  own at normal priority): each node's threads with their policy and priority (any thread not
  under the node's policy once commands flow is listed, with when it was seen so), the run-queue
  wait of each thread in each interval (``schedstat``: runnable but not running, i.e. the CPU
  was taken by others), the page faults, and in the intervals
  where one of the control path's threads waited more than ``--wait-ms`` (20), which other
  processes of the host ran at real-time priority and how much CPU they took: the culprits.
* RT throttling: ``/proc/sys/kernel/sched_rt_runtime_us`` and the kernel log's "RT throttling
  activated", when readable.

    python bench/rt_probe.py [--load quiet|busy|browser] [--no-rt] [--duration 20] [--json P]

It starts and ends every process it uses.  The figures are this host's, at its load average
(printed): compare a row with another of the same run only.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from benchkit import ROBOT, end, start, write_config
from loop_under_load import _url_of, spin_processes, start_lab

CONTROL_PATH = ("controller", "bridge", "sim")
_TICK = os.sysconf("SC_CLK_TCK")
_POLICY = {0: "other", 1: "fifo", 2: "rr", 3: "batch", 5: "idle"}


def _stat(path: str) -> list[str] | None:
    """The fields of a ``/proc/.../stat`` after the command (field 3 onwards), or None."""
    try:
        raw = open(path).read()
    except OSError:
        return None
    return raw[raw.rfind(")") + 2 :].split()


def _comm(path: str) -> str:
    try:
        return open(path).read().strip()
    except OSError:
        return "?"


def thread_sample(pid: int) -> dict[int, dict]:
    """Per thread of ``pid``: name, policy, priority, nice, run-queue wait (ns), faults."""
    out: dict[int, dict] = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for t in tids:
        base = f"/proc/{pid}/task/{t}"
        f = _stat(f"{base}/stat")
        if f is None:
            continue
        try:
            run_ns, wait_ns, _ = (int(x) for x in open(f"{base}/schedstat").read().split())
        except (OSError, ValueError):
            run_ns = wait_ns = 0
        # fields after the command: 0 state, 7 minflt, 9 majflt, 15 priority, 16 nice,
        # 37 rt_priority, 38 policy (proc(5), counted from field 3)
        out[int(t)] = {
            "name": _comm(f"{base}/comm"),
            "policy": _POLICY.get(int(f[38]), f[38]),
            "rtprio": int(f[37]),
            "nice": int(f[16]),
            "minflt": int(f[7]),
            "majflt": int(f[9]),
            "run_ns": run_ns,
            "wait_ns": wait_ns,
        }
    return out


def rt_processes(exclude: set[int]) -> dict[int, tuple[str, int]]:
    """Every other process with a real-time thread: pid -> (command, CPU ticks of its RT
    threads)."""
    out: dict[int, tuple[str, int]] = {}
    for p in os.listdir("/proc"):
        if not p.isdigit() or int(p) in exclude:
            continue
        try:
            tids = os.listdir(f"/proc/{p}/task")
        except OSError:
            continue
        ticks, rt = 0, False
        for t in tids:
            f = _stat(f"/proc/{p}/task/{t}/stat")
            if f is None or int(f[38]) not in (1, 2):
                continue
            rt = True
            ticks += int(f[11]) + int(f[12])
        if rt:
            try:
                cmd = open(f"/proc/{p}/cmdline").read().replace("\0", " ").strip()
            except OSError:
                cmd = "?"
            out[int(p)] = (cmd[:120], ticks)
    return out


class KernelWatch:
    """Samples the lab's node threads every ``every`` s from ``/proc`` (see the module doc)."""

    def __init__(self, pids: dict[str, int], expect: dict[str, str], every: float, wait_ms: float):
        self.pids, self.expect, self.every, self.wait_ms = pids, expect, every, wait_ms
        self.off_policy: dict[str, dict[str, dict]] = {n: {} for n in pids}
        self.worst_wait: dict[str, dict] = {}
        self.faults: dict[str, dict] = {}
        self.threads_seen: dict[str, int] = {}
        self.culprits: list[dict] = []
        self.stop = threading.Event()

    RESULTS = ("off_policy", "worst_wait", "faults", "threads_seen", "culprits")

    def start(self) -> None:
        """Sample from a process of its own: a sampler thread here would hold this process's
        GIL while the labs' threads preempt it, and delay the wire watch's callbacks (the very
        priority inversion this probe looks for in the nodes)."""
        ctx = multiprocessing.get_context("spawn")
        self.stop, self._q = ctx.Event(), ctx.Queue()
        args = (self.pids, self.expect, self.every, self.wait_ms, self.stop, self._q)
        self._p = ctx.Process(target=_sample_in_child, args=args, daemon=True)
        self._p.start()

    def join(self) -> None:
        self.stop.set()
        try:
            self.__dict__.update(self._q.get(timeout=30))
        except queue.Empty:
            pass
        self._p.join(10)

    def _run(self) -> None:
        prev = {n: thread_sample(p) for n, p in self.pids.items()}
        others = rt_processes(set(self.pids.values()) | {os.getpid()})
        t_prev = time.time()
        while not self.stop.wait(self.every):
            now = time.time()
            cur = {n: thread_sample(p) for n, p in self.pids.items()}
            hit, hit_ms = False, 0.0
            for n, threads in cur.items():
                self.threads_seen[n] = max(self.threads_seen.get(n, 0), len(threads))
                for tid, th in threads.items():
                    want = self.expect.get(n)
                    if want and th["policy"] != want:
                        seen = self.off_policy[n].setdefault(
                            f"{th['name']} {tid}",
                            {"policy": th["policy"], "nice": th["nice"], "first": round(now, 3)},
                        )
                        seen["last"] = round(now, 3)
                    was = prev[n].get(tid)
                    if was is None:
                        continue
                    wait = (th["wait_ns"] - was["wait_ns"]) / 1e6
                    w = self.worst_wait.get(n)
                    if w is None or wait > w["wait_ms"]:
                        self.worst_wait[n] = {
                            "wait_ms": round(wait, 1),
                            "of_ms": round((now - t_prev) * 1e3, 1),
                            "thread": th["name"],
                            "t": round(now, 3),
                        }
                    if n in CONTROL_PATH and wait > self.wait_ms:
                        hit, hit_ms = True, max(hit_ms, wait)
                f = self.faults.setdefault(n, {"minflt": 0, "majflt": 0})
                for tid, th in threads.items():
                    was = prev[n].get(tid)
                    if was is not None:
                        f["minflt"] += th["minflt"] - was["minflt"]
                        f["majflt"] += th["majflt"] - was["majflt"]
            if hit:
                now_rt = rt_processes(set(self.pids.values()) | {os.getpid()})
                took = {
                    p: round((ticks - others.get(p, (c, ticks))[1]) * 1e3 / _TICK)
                    for p, (c, ticks) in now_rt.items()
                }
                top = sorted(((ms, now_rt[p][0]) for p, ms in took.items() if ms > 0), reverse=True)
                self.culprits.append(
                    {
                        "t": round(now, 3),
                        "of_ms": round((now - t_prev) * 1e3, 1),
                        "our_wait_ms": round(hit_ms, 1),
                        "other_rt_cpu_ms": [list(x) for x in top[:4]],
                    }
                )
                self.culprits = sorted(self.culprits, key=lambda c: -c["our_wait_ms"])[:8]
                others = now_rt
            elif int(now / self.every) % 20 == 0:
                others = rt_processes(set(self.pids.values()) | {os.getpid()})
            prev, t_prev = cur, now


def _sample_in_child(pids, expect, every, wait_ms, stop, q) -> None:
    w = KernelWatch(pids, expect, every, wait_ms)
    w.stop = stop
    w._run()
    q.put({k: getattr(w, k) for k in KernelWatch.RESULTS})


class WireWatch:
    """A Zenoh peer in the lab's mesh recording the robot's poses and commands as they arrive."""

    def __init__(self, cfg_path: Path):
        self.poses: list[tuple[float, float]] = []  # (arrival, capture_time)
        self.cmds: list[tuple[float, float, float]] = []  # (arrival, stamp, pose_time)
        self.cfg_path = cfg_path
        self.session = None

    def open(self) -> None:
        import zenoh

        from adp_service import messages as m
        from adp_service.config import load_config
        from adp_service.keys import Keys

        cfg = load_config(self.cfg_path)
        z = zenoh.Config()
        z.insert_json5("mode", '"peer"')
        z.insert_json5("scouting/multicast/enabled", "false")
        z.insert_json5("connect/endpoints", json.dumps(list(cfg.zenoh.endpoints.values())))
        self.session = zenoh.open(z)
        keys = Keys(cfg.prefix)

        def on_pose(s) -> None:
            now = time.time()
            try:
                p = m.decode(s.payload.to_bytes())
                self.poses.append((now, p.capture_time))
            except Exception:
                pass

        def on_cmd(s) -> None:
            now = time.time()
            try:
                c = m.decode(s.payload.to_bytes())
                self.cmds.append((now, c.stamp, c.pose_time))
            except Exception:
                pass

        self._subs = [
            self.session.declare_subscriber(keys.pose(ROBOT), on_pose),
            self.session.declare_subscriber(keys.cmd(ROBOT), on_cmd),
        ]

    def open_from_thread(self, realtime: bool) -> str:
        """:meth:`open` from a thread at SCHED_FIFO 25 when ``realtime`` (and allowed), so that
        Zenoh's threads, created there, inherit it and stamp arrivals on time; the rest of the
        probe (the /proc sampler) stays at normal priority and takes no CPU from the lab."""
        said = ["the probe's Zenoh threads run at normal priority"]

        def run() -> None:
            if realtime:
                try:
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(25))
                    said[0] = "the probe's Zenoh threads run at SCHED_FIFO 25, its sampler normal"
                except OSError as e:
                    said[0] += f" ({e.strerror})"
            self.open()

        t = threading.Thread(target=run, name="wire-open")
        t.start()
        t.join(30)
        return said[0]

    def close(self) -> None:
        if self.session is not None:
            self.session.close()

    def summary(self, top: int = 3) -> dict:
        def gaps(ts: list[float]) -> list[tuple[float, float]]:
            g = sorted(((b - a, a) for a, b in zip(ts, ts[1:])), reverse=True)
            return [(round(d * 1e3, 1), round(t, 3)) for d, t in g[:top]]

        cmds = [c for c in self.cmds if c[2] > 0]
        make = sorted(((c[1] - c[2]) * 1e3, c[1]) for c in cmds)
        hop = sorted(((c[0] - c[1]) * 1e3, c[1]) for c in cmds)
        return {
            "poses": len(self.poses),
            "cmds": len(self.cmds),
            "pose_capture_gaps_ms": gaps([p[1] for p in self.poses]),
            "pose_arrival_gaps_ms": gaps([p[0] for p in self.poses]),
            "cmd_arrival_gaps_ms": gaps([c[0] for c in self.cmds]),
            "capture_to_cmd_ms_worst": [(round(d, 1), round(t, 3)) for d, t in make[-top:]],
            "cmd_hop_ms_worst": [(round(d, 1), round(t, 3)) for d, t in hop[-top:]],
        }


def _after(off_policy: dict[str, dict[str, dict]], wire: WireWatch) -> dict:
    """The threads seen off their node's policy once the controller's commands flowed (a
    node's main thread is under the normal policy during its imports, before it applies its
    own, and the sim sends poses before the controller has started)."""
    t0 = wire.cmds[0][0] if wire.cmds else float("inf")
    return {n: {k: v for k, v in th.items() if v["last"] >= t0} for n, th in off_policy.items()}


def _nodes_file(run_dir: Path, timeout: float) -> dict[str, int]:
    t_end = time.time() + timeout
    while time.time() < t_end:
        try:
            got = json.loads((run_dir / "nodes.json").read_text())
            pids = {n: v["pid"] for n, v in got.items() if v.get("pid")}
            if {"controller", "bridge", "sim"} <= set(pids):
                return pids
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.1)
    raise SystemExit(f"no nodes.json with the control path's pids in {run_dir}")


def _throttled_lines() -> list[str]:
    try:
        out = subprocess.run(["dmesg"], capture_output=True, text=True, timeout=5).stdout
    except (OSError, subprocess.SubprocessError):
        return []
    return [ln for ln in out.splitlines() if "throttl" in ln.lower()][-3:]


_HOLD_VIEWER = """import sys
from adp_service.viewer import Viewer
with Viewer(sys.argv[1]) as v:
    while True:
        v.wait(2.0)
"""
"""The browser, held open by a process of its own: Playwright's sync API runs in its caller's
thread at normal priority, and in this process it would hold the GIL the wire watch needs."""


def run(load: str, realtime: bool, duration: float, every: float, wait_ms: float) -> dict:
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        cfg = write_config(
            tmp, "probe", mirror="live" if load == "browser" else "record", realtime=realtime
        )
        run_dir = tmp / "run"
        summary = tmp / "summary.json"
        busy = spin_processes(2) if load == "busy" else []
        lab, lines, url_said, reader = start_lab(cfg, duration, run_dir, summary)
        wire = WireWatch(cfg)
        watch = None
        viewer = None
        try:
            pids = _nodes_file(run_dir, 60.0)
            expect = {n: ("fifo" if realtime else "other") for n in CONTROL_PATH}
            watch = KernelWatch(pids, expect, every, wait_ms)
            watch.start()
            me = wire.open_from_thread(realtime)
            if load == "browser":
                if not url_said.wait(60.0):
                    raise SystemExit(f"no web viewer URL:\n{''.join(lines)}")
                viewer = start([sys.executable, "-c", _HOLD_VIEWER, _url_of(lines)])
            lab.wait(duration + 120)
        finally:
            if viewer is not None:
                end(viewer)
            wire.close()
            if watch is not None:
                watch.join()
            end(lab)
            for p in busy:
                end(p)
            reader.join(5)
        s = json.loads(summary.read_text()) if summary.exists() else {}
        return {
            "load": load,
            "realtime": realtime,
            "probe": me,
            "load_avg_end": round(os.getloadavg()[0], 1),
            "settle_s": s.get("settle_s"),
            "latency_ms": s.get("latency_ms"),
            "wire": wire.summary(),
            "threads": watch.threads_seen if watch else {},
            "off_policy_after_first_command": _after(watch.off_policy, wire) if watch else {},
            "worst_runqueue_wait": watch.worst_wait if watch else {},
            "faults": watch.faults if watch else {},
            "worst_waits_and_other_rt_cpu": watch.culprits if watch else [],
            "rt_runtime_us": open("/proc/sys/kernel/sched_rt_runtime_us").read().strip(),
            "throttling": _throttled_lines(),
        }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--load", default="quiet", choices=("quiet", "busy", "browser"))
    ap.add_argument("--no-rt", action="store_true", help="[realtime] enabled = false")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--every", type=float, default=0.05, help="s between /proc samples")
    ap.add_argument("--wait-ms", type=float, default=20.0, help="run-queue wait to report")
    ap.add_argument("--json", metavar="PATH")
    a = ap.parse_args(argv)
    load0 = os.getloadavg()[0]
    out = run(a.load, not a.no_rt, a.duration, a.every, a.wait_ms)
    out["load_avg_start"] = round(load0, 1)
    text = json.dumps(out, indent=1)
    print(text)
    if a.json:
        Path(a.json).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
