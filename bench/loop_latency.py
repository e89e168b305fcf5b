"""Pose capture to command arrival at the robot, through Zenoh and the UDP link, mirror on and off.

Runs the simulated lab (``adp-service`` with the sim robot, the bridge, the
controller and, in one of the two runs, the Rerun mirror recording) for
``--duration`` seconds at the default 120 Hz motion-capture rate, on fresh
loopback ports, and reads the latency the robot end measured for every
command it applied (arrival wall time minus the capture time of the pose the
command answers).  Prints median, IQR, p99 and max for both runs and the
ratio mirror-on / mirror-off, against the targets p50 < 1 ms, p99 < 3 ms,
mirror cost <= 20 %.

    python bench/loop_latency.py [--duration 30] [--repeat 1] [--check]

The controller's collector pauses (count and max per generation, start-up included) are printed
beside each run.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from benchkit import ROBOT, run_lab, write_config


def lab_latency(tmp: Path, mirror: str, duration: float, law: str) -> dict:
    """One lab run: the robot end's and the controller's latency figures, and the controller's
    garbage-collector pauses."""
    cfg = write_config(tmp, f"bench-{mirror}", mirror=mirror, law=law)
    run_dir = tmp / f"run-{mirror}-{time.time_ns()}"
    run_lab(cfg, duration, run_dir)
    sim = json.loads((run_dir / "sim-stats.json").read_text())["robots"][ROBOT]["latency_ms"]
    ctl = json.loads((run_dir / "controller-stats.json").read_text())["robots"][ROBOT]
    rt = run_dir / "controller-realtime.json"
    gc_pauses = json.loads(rt.read_text()).get("gc_pauses") if rt.exists() else None
    return {"e2e": sim, "controller": ctl["latency_ms"], "gc": gc_pauses}


def _row(name: str, r: dict) -> str:
    e = r["e2e"]
    iqr = f"{e['p25']:.3f}-{e['p75']:.3f}"
    g = r.get("gc") or {}
    gcs = "/".join(str(c) for c in g.get("count", [])) or "n/a"
    gmax = "/".join(f"{x:.1f}" for x in g.get("max_ms", [])) or "n/a"
    return (
        f"{name:<8}{e['n']:>7}{e['p50']:>9.3f}{iqr:>16}{e['p99']:>9.3f}"
        f"{e['max']:>9.3f}{r['controller']['p50']:>9.3f}  {gcs:>12} {gmax:>14}"
    )


HEADER = (
    f"{'run':<8}{'n':>7}{'p50 ms':>9}{'IQR ms':>16}{'p99 ms':>9}{'max ms':>9}{'ctl p50':>9}"
    f"  {'gc count 0/1/2':>12} {'gc max ms':>14}"
)


def _median(runs: list[dict], key: str) -> float:
    return sorted(r["e2e"][key] for r in runs)[len(runs) // 2]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=30.0, help="seconds per run (default 30)")
    ap.add_argument(
        "--repeat", type=int, default=1, help="runs per mirror setting, interleaved (default 1)"
    )
    ap.add_argument("--law", default="adp_fxt", help="controller law (default adp_fxt)")
    ap.add_argument("--check", action="store_true", help="exit 1 when a target is missed")
    a = ap.parse_args(argv)
    res: dict[str, list] = {"off": [], "record": []}
    with tempfile.TemporaryDirectory() as d:
        for _ in range(a.repeat):
            for m in ("off", "record"):  # interleaved, so drift in machine load hits both
                res[m].append(lab_latency(Path(d), m, a.duration, a.law))
    print(
        "loop latency, pose capture -> command applied at the robot end; "
        f"{a.duration:g} s at 120 Hz, "
        f"law {a.law}, {a.repeat} run(s) per setting\n"
    )
    print(HEADER)
    p50 = {}
    p99 = {}
    for m, runs in res.items():
        for r in runs:
            print(_row(m, r))
        p50[m] = _median(runs, "p50")
        p99[m] = _median(runs, "p99")
    ratio50 = p50["record"] / p50["off"]
    ratio99 = p99["record"] / p99["off"]
    checks = [
        ("p50 < 1 ms (mirror on)", p50["record"] < 1.0),
        ("p99 < 3 ms (mirror on)", p99["record"] < 3.0),
        ("mirror costs <= 20 % at p50", ratio50 <= 1.2),
    ]
    print(f"\nmirror on / off: p50 x{ratio50:.2f}, p99 x{ratio99:.2f}")
    for name, ok in checks:
        print(f"  {'PASS' if ok else 'MISS'}  {name}")
    return 1 if a.check and not all(ok for _, ok in checks) else 0


if __name__ == "__main__":
    sys.exit(main())
