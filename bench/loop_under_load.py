"""The control loop's timing while the host does other work, real-time scheduling on and off.

One invocation runs the simulated lab (``deploy/sim.toml``'s lab on fresh loopback ports, law
``adp_fxt``, paper-exp) under three host loads, each with ``[realtime]`` on (the defaults:
controller, bridge and sim at SCHED_FIFO 20, the mirror at nice 10) and off
(``enabled = false``):

* ``quiet``: nothing else started (the mirror records);
* ``busy``: two processes spinning at normal priority beside the lab;
* ``browser``: the live dashboard (``mirror.mode = "live"``) open in headless Chromium on the
  same host (:class:`adp_service.viewer.Viewer`), whose lag behind real time is sampled every
  5 s from what the viewer holds.

Per row: settle time, pose-to-robot latency p50/p99/max (capture to command applied at the
robot end), commands dropped on the control path, stale-pose stops, the viewer's lag (last and
worst sample) and frames a second (median sample), and the ratios of settle time and p99 to
the quiet run with the same scheduling in this invocation (figures from different machines or
loads do not compare).  Then the issue's targets for real-time on.  Every process it starts it
ends (the busy ones, the browser, the lab).

    python bench/loop_under_load.py [--duration 60] [--quick] [--json out.json]
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from benchkit import end, lab_argv, parser, print_targets, ratio, start, write_config, write_json
from benchkit import fmt_or_na as _f

LOADS = ("quiet", "busy", "browser")


def spin_processes(n: int) -> list[subprocess.Popen]:
    """``n`` processes that spin at normal priority (a compile, a ROS tool...)."""
    return [start([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def run_row(tmp: Path, load: str, realtime: bool, duration: float) -> dict:
    name = f"{load}-{'rt' if realtime else 'nort'}"
    cfg = write_config(
        tmp, name, mirror="live" if load == "browser" else "record", realtime=realtime
    )
    run_dir = tmp / f"run-{name}-{time.time_ns()}"
    summary = run_dir.with_suffix(".json")
    busy = spin_processes(2) if load == "busy" else []
    lags: list[float] = []
    fps: list[float] = []
    viewer_error = None
    others = _other_rt()
    lab, lines, url, reader = start_lab(cfg, duration, run_dir, summary)
    try:
        if load == "browser":
            if not url.wait(60.0):
                raise SystemExit(f"{name}: no web viewer URL:\n{''.join(lines)}")
            viewer_error = _watch(_url_of(lines), lab, lags, fps, duration)
        lab.wait(duration + 120)
    finally:
        end(lab)
        for p in busy:
            end(p)
        reader.join(5)
    others |= _other_rt()
    if lab.returncode != 0:
        raise SystemExit(f"{name}: lab run failed ({lab.returncode}):\n{''.join(lines)[-3000:]}")
    s = json.loads(summary.read_text())
    lat = s.get("latency_ms") or {}
    events = [json.loads(x) for x in (run_dir / "events.jsonl").read_text().splitlines()]
    return {
        "load": load,
        "realtime": realtime,
        "settle_s": s.get("settle_s"),
        "p50": lat.get("p50"),
        "p99": lat.get("p99"),
        "max": lat.get("max"),
        "n": lat.get("n"),
        "dropped": s.get("dropped"),
        "stale_stops": sum(1 for e in events if e.get("kind") == "stale_pose"),
        "viewer_lag_last": lags[-1] if lags else None,
        "viewer_lag_max": max(lags) if lags else None,
        "viewer_samples": len(lags),
        "viewer_fps": round(sorted(fps)[len(fps) // 2], 2) if fps else None,
        "viewer_error": viewer_error,
        "other_rt": sorted(others),
    }


def _other_rt() -> set[str]:
    """Other processes on the host with a thread at real-time priority (kernel threads left
    out), at one moment: another lab at SCHED_FIFO takes the CPU from this one's on equal
    terms (docs/realtime.md, bench/rt_probe.py), so a row run beside one is not comparable.
    (Taken before a row's lab starts and after it has ended.)"""
    from rt_probe import rt_processes

    out = set()
    for pid, (cmd, _) in rt_processes({os.getpid()}).items():
        words = cmd.split()
        if not words:
            continue
        name = words[words.index("-m") + 1] if "-m" in words[:-1] else Path(words[-1]).name
        if len(words) > 1 and "-m" not in words:
            name = Path(words[1]).name
        out.add(f"{name} ({pid})")
    return out


def start_lab(cfg: Path, duration: float, run_dir: Path, summary: Path):
    """One lab run started, its output read by a thread: (process, the lines so far, an event
    set once the web viewer's URL is printed, the reader thread)."""
    lab = start(
        lab_argv(cfg, duration, run_dir, summary),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []
    url = threading.Event()
    reader = threading.Thread(target=_read_lines, args=(lab, lines, url), daemon=True)
    reader.start()
    return lab, lines, url, reader


def _read_lines(p: subprocess.Popen, lines: list[str], url: threading.Event) -> None:
    for line in p.stdout:
        lines.append(line)
        if "mirror: web viewer http" in line:
            url.set()


def _url_of(lines: list[str]) -> str:
    line = next(ln for ln in lines if "mirror: web viewer http" in ln)
    return next(w for w in line.split() if w.startswith("http://"))


def _watch(
    url: str, lab: subprocess.Popen, lags: list[float], fps: list[float], duration: float
) -> str | None:
    """Hold the viewer open until the lab ends, sampling its lag and frame rate every 5 s; an
    error, or None."""
    from adp_service.viewer import Viewer

    try:
        with Viewer(url) as v:
            t0 = time.time()
            f0, tf0 = v.frames(), time.time()
            while lab.poll() is None and time.time() - t0 < duration + 60:
                v.wait(5.0)
                fps.append((v.frames() - f0) / (time.time() - tf0))
                got = v.lag()
                if got is not None and got[0] is not None:
                    lags.append(round(got[0], 2))
                f0, tf0 = v.frames(), time.time()
    except Exception as e:  # the loop's figures still count; say why the lag is missing
        return f"{type(e).__name__}: {e}"[:200]
    return None


def table(rows: list[dict]) -> str:
    quiet = {r["realtime"]: r for r in rows if r["load"] == "quiet"}
    out = [
        f"{'load':<9}{'rt':<5}{'settle s':>9}{'x quiet':>8}{'p50 ms':>8}{'p99 ms':>8}"
        f"{'x quiet':>8}{'max ms':>8}{'dropped':>8}{'stale':>6}{'lag s':>7}{'lag max':>8}"
        f"{'fps':>6}"
    ]
    for r in rows:
        q = quiet.get(r["realtime"])
        rs, r99 = ratio(r, q, "settle_s"), ratio(r, q, "p99")
        on = "on" if r["realtime"] else "off"
        out.append(
            f"{r['load']:<9}{on:<5}{_f(r['settle_s']):>9}{_f(rs):>8}"
            f"{_f(r['p50'], '{:.3f}'):>8}{_f(r['p99'], '{:.3f}'):>8}{_f(r99):>8}"
            f"{_f(r['max'], '{:.1f}'):>8}{_f(r['dropped'], '{:d}'):>8}{r['stale_stops']:>6}"
            f"{_f(r['viewer_lag_last'], '{:.1f}'):>7}{_f(r['viewer_lag_max'], '{:.1f}'):>8}"
            f"{_f(r.get('viewer_fps'), '{:.1f}'):>6}"
        )
    return "\n".join(out)


def checks(rows: list[dict]) -> list[tuple[str, bool]]:
    """The issue's targets, real-time on, under both loads, against the quiet run with it on."""
    q = next((r for r in rows if r["load"] == "quiet" and r["realtime"]), None)
    out = []
    for r in rows:
        if not r["realtime"] or r["load"] == "quiet" or q is None:
            continue
        L = r["load"]
        out += [
            (
                f"{L}: settle within 5 % of quiet",
                r["settle_s"] is not None
                and q["settle_s"] is not None
                and abs(r["settle_s"] / q["settle_s"] - 1.0) <= 0.05,
            ),
            (f"{L}: no stale-pose stop", r["stale_stops"] == 0),
            (f"{L}: p99 <= 2x quiet", r["p99"] is not None and r["p99"] <= 2 * q["p99"]),
            (f"{L}: max < 100 ms", r["max"] is not None and r["max"] < 100.0),
        ]
        if L == "browser":
            out.append(
                (
                    f"{L}: viewer lag < 1 s (worst sample)",
                    r["viewer_lag_max"] is not None and r["viewer_lag_max"] < 1.0,
                )
            )
    return out


def main(argv=None) -> int:
    ap = parser(__doc__)
    ap.add_argument(
        "--duration", type=float, default=60.0, help="trajectory seconds per row (default 60)"
    )
    ap.add_argument(
        "--quick", action="store_true", help="20 s rows, to try the bench (figures are rough)"
    )
    ap.add_argument(
        "--loads", default=",".join(LOADS), help=f"comma-separated subset of {','.join(LOADS)}"
    )
    ap.add_argument("--check", action="store_true", help="exit 1 when a target is missed")
    a = ap.parse_args(argv)
    duration = 20.0 if a.quick else a.duration
    loads = [x for x in a.loads.split(",") if x]
    rows = []
    t_start = time.time()
    load_avg = os.getloadavg()
    with tempfile.TemporaryDirectory() as d:
        for load in loads:
            for realtime in (True, False):  # side by side: drift in machine load hits both
                on = "on" if realtime else "off"
                print(
                    f"  running {load}, real time {on} ({duration:g} s)...",
                    file=sys.stderr,
                    flush=True,
                )
                rows.append(run_row(Path(d), load, realtime, duration))
    print(
        f"loop under load: sim lab, adp_fxt, paper-exp, {duration:g} s per row, "
        f"host load average {load_avg[0]:.1f} at the start, "
        f"{time.time() - t_start:.0f} s in all\n"
    )
    print(table(rows))
    beside = [
        f"{r['load']}/{'on' if r['realtime'] else 'off'}: {'; '.join(r['other_rt'])}"
        for r in rows
        if r["other_rt"]
    ]
    if beside:
        print("\nother real-time processes on the host at a row's start or end:")
        print("\n".join(f"  {b}" for b in beside))
    errs = [
        f"{r['load']}/{'on' if r['realtime'] else 'off'}: {r['viewer_error']}"
        for r in rows
        if r["viewer_error"]
    ]
    if errs:
        print("\nviewer: " + "; ".join(errs))
    met = print_targets(checks(rows), "\ntargets, real-time on:")
    write_json(a.json, {"duration": duration, "load_avg": load_avg, "rows": rows})
    return 1 if a.check and not met else 0


if __name__ == "__main__":
    sys.exit(main())
