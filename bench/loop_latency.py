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
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

NODES = ("controller", "bridge", "sim", "mirror")


def free_ports(n, kind):
    socks = [socket.socket(socket.AF_INET, kind) for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def run_lab(tmp: Path, mirror: str, duration: float, law: str) -> dict:
    tcp = free_ports(4, socket.SOCK_STREAM)
    (udp,) = free_ports(1, socket.SOCK_DGRAM)
    eps = ", ".join(f'{n} = "tcp/127.0.0.1:{p}"' for n, p in zip(NODES, tcp))
    cfg = tmp / f"bench-{mirror}.toml"
    cfg.write_text(
        f'prefix = "bench"\nrun_dir = "{tmp}"\n[zenoh]\nendpoints = {{ {eps} }}\n'
        f'[controller]\nlaw = "{law}"\n[mirror]\nmode = "{mirror}"\n'
        f'[[robots]]\nid = "qbot1"\nlink = {{ kind = "udp", host = "127.0.0.1", port = {udp} }}\n'
    )
    run_dir = tmp / f"run-{mirror}-{time.time_ns()}"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "adp_service.cli",
            "--config",
            str(cfg),
            "--duration",
            str(duration),
            "--run-dir",
            str(run_dir),
        ],
        capture_output=True,
        text=True,
        timeout=duration + 120,
    )
    if r.returncode != 0:
        raise SystemExit(f"lab run failed ({r.returncode}):\n{r.stdout}\n{r.stderr}")
    sim = json.loads((run_dir / "sim-stats.json").read_text())["robots"]["qbot1"]["latency_ms"]
    ctl = json.loads((run_dir / "controller-stats.json").read_text())["robots"]["qbot1"][
        "latency_ms"
    ]
    return {"e2e": sim, "controller": ctl}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=30.0, help="seconds per run (default 30)")
    ap.add_argument(
        "--repeat", type=int, default=1, help="runs per mirror setting, interleaved (default 1)"
    )
    ap.add_argument("--law", default="adp_fxt", help="controller law (default adp_fxt)")
    ap.add_argument("--check", action="store_true", help="exit 1 when a target is missed")
    a = ap.parse_args(argv)
    res = {"off": [], "record": []}
    with tempfile.TemporaryDirectory() as d:
        for _ in range(a.repeat):
            for m in ("off", "record"):  # interleaved, so drift in machine load hits both
                res[m].append(run_lab(Path(d), m, a.duration, a.law))
    print(
        "loop latency, pose capture -> command applied at the robot end; "
        f"{a.duration:g} s at 120 Hz, "
        f"law {a.law}, {a.repeat} run(s) per setting\n"
    )
    print(
        f"{'mirror':<8}{'n':>7}{'p50 ms':>9}{'IQR ms':>16}{'p99 ms':>9}{'max ms':>9}{'ctl p50':>9}"
    )
    p50 = {}
    p99 = {}
    for m, runs in res.items():
        for r in runs:
            e = r["e2e"]
            iqr = f"{e['p25']:.3f}-{e['p75']:.3f}"
            print(
                f"{m:<8}{e['n']:>7}{e['p50']:>9.3f}{iqr:>16}{e['p99']:>9.3f}"
                f"{e['max']:>9.3f}{r['controller']['p50']:>9.3f}"
            )
        p50[m] = sorted(r["e2e"]["p50"] for r in runs)[len(runs) // 2]
        p99[m] = sorted(r["e2e"]["p99"] for r in runs)[len(runs) // 2]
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
