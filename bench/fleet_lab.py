"""The whole simulated lab at fleet size: sim fleet, controller, bridge and mirror recording.

For each N, ``adp-service`` runs the lab of ``[fleet] count = N`` (grid 3 m, udp links on
fresh loopback ports, law ``adp_fxt``, paper-exp, the lab's default real-time scheduling) for
``duration`` s, twice where it can: with frames on (one PoseFrame per capture, one CommandFrame
per frame, one bridge socket) and with today's per-robot keys (``frames = "off"``), side by
side so that drift in the machine's load hits both.  Per row:

* pose-to-robot latency (capture to command arrival at the robot end), pooled over every
  robot: p50 / p99 / max, and the worst robot's p99;
* commands dropped on the control path (controller, bridge, sim counters);
* CPU seconds per robot-second: every node's user + system time from 5 s after start to the
  end of the trajectory (start-up excluded), over N times that span;
* settling: how many robots settled, and the slowest one's settle time against the one-robot
  run of this invocation (the same start pose, moved);
* the frames path against the per-robot path at the same N, as ratios (p99, CPU).

``fleet.py`` prints these rows beside the controller-alone rows; alone:

    python bench/fleet_lab.py [--sizes 1,10,30,100] [--per-robot 1,10,30] [--duration 20]
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchkit import counts, parser, print_targets, ratio, write_json  # noqa: E402
from benchkit import fmt_or_na as _f  # noqa: E402

from tests.integration.labkit import end, free_ports, free_udp_run  # noqa: E402

NODES = ("controller", "bridge", "sim", "mirror")
SIZES = (1, 10, 30, 100)
PER_ROBOT_SIZES = (
    1,
    10,
)  # today's path at the sizes it can hold on 2 cores (the issue: 25 breaks it)
_WARMUP = 5.0  # s after the start before the CPU is counted


X0 = (0.5, -0.1, 1.5707963267948966)
"""Every robot's start pose before its offset: paper-exp's, 10 cm off the edge where the faithful
law's first turn is decided by start-up timing (README), so every run takes the same branch and
settle times compare."""


def write_config(
    tmp: Path, name: str, n: int, frames: bool, mirror: str = "record", extra: str = ""
) -> Path:
    """A fleet lab of ``n`` robots on fresh loopback ports (frames on, or today's per-robot
    keys): ``[[robots]]`` tables with the offsets ``[fleet]`` gives a 3 m grid, each starting
    at :data:`X0` moved by its offset; ``extra``: TOML tables added at the end (``--extra``)."""
    from adp_service.config import FleetConfig

    eps = ", ".join(f'{k} = "tcp/127.0.0.1:{p}"' for k, p in zip(NODES, free_ports(len(NODES))))
    keys = '"on"' if frames else '"off"'
    per = '"off"' if frames else '"on"'
    port = free_udp_run(n)
    text = (
        f'prefix = "flb"\nrun_dir = "{tmp}"\n[zenoh]\nendpoints = {{ {eps} }}\n'
        f'[controller]\nlaw = "adp_fxt"\nscenario = "paper-exp"\n[mirror]\nmode = "{mirror}"\n'
        f"[fleet]\nframes = {keys}\nper_robot_keys = {per}\n"
    )
    for i, (ox, oy) in enumerate(FleetConfig(count=n, spacing=3.0).offsets()):
        text += (
            f'[[robots]]\nid = "bot{i + 1:03d}"\nx0 = {list(X0)}\noffset = [{ox!r}, {oy!r}]\n'
            f'link = {{ kind = "udp", host = "127.0.0.1", port = {port + i} }}\n'
        )
    cfg = tmp / f"{name}.toml"
    cfg.write_text(text + (f"\n{extra}\n" if extra else ""))
    return cfg


def _children(pid: int) -> list[int]:
    out = []
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{tid}/children") as f:
                out += [int(c) for c in f.read().split()]
    except OSError:
        pass
    return out


def _cpu(pid: int) -> float | None:
    """User + system CPU seconds of ``pid`` so far (threads included), or None once gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            st = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(st[11]) + int(st[12])) / os.sysconf("SC_CLK_TCK")


def _read(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def lab_row(
    tmp: Path, n: int, frames: bool, duration: float, mirror: str = "record", extra: str = ""
) -> dict:
    """One whole-lab run of ``n`` robots; its figures (see the module docstring)."""
    name = f"n{n}-{'frames' if frames else 'keys'}"
    cfg = write_config(tmp, name, n, frames, mirror, extra)
    run_dir = tmp / f"run-{name}-{time.time_ns()}"
    summary = run_dir.with_suffix(".json")
    argv = [sys.executable, "-m", "adp_service.cli", "--config", str(cfg)]
    argv += ["--duration", str(duration), "--run-dir", str(run_dir), "--summary-json", str(summary)]
    log = open(tmp / f"{name}.log", "w")
    lab = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    cpu0: dict[int, float] = {}
    cpu1: dict[int, float] = {}
    t_cpu0 = t_cpu1 = None
    last: dict[int, float] = {}
    try:
        t_start = time.time()
        while lab.poll() is None and time.time() < t_start + duration + 180:
            time.sleep(0.5)
            for pid in _children(lab.pid):
                c = _cpu(pid)
                if c is not None:
                    last[pid] = c
            done = (run_dir / "controller-stats.json").exists()
            if t_cpu0 is None and _trajectory_running(run_dir, _WARMUP):
                t_cpu0, cpu0 = time.time(), dict(last)
            elif t_cpu0 is not None and not done:  # until the trajectory ends
                t_cpu1, cpu1 = time.time(), dict(last)
        lab.wait(max(1.0, t_start + duration + 180 - time.time()))
    finally:
        end(lab, 30.0, group=True)
        log.close()
    s = _read(summary)
    sim = _read(run_dir / "sim-stats.json")
    ctl = _read(run_dir / "controller-stats.json")
    if lab.returncode != 0 or not s:
        tail = (tmp / f"{name}.log").read_text()[-3000:]
        raise SystemExit(f"{name}: lab run failed ({lab.returncode}):\n{tail}")
    bridge_fleet = _read(run_dir / "bridge-stats.json").get("fleet")
    lat = sim.get("latency_ms") or {}
    robots = sim.get("robots", {})
    p99s = [r["latency_ms"]["p99"] for r in robots.values() if r["latency_ms"]["p99"] is not None]
    settles = [r.get("settle_s") for r in ctl.get("robots", {}).values()]
    span = (t_cpu1 - t_cpu0) if t_cpu0 and t_cpu1 else None
    cpu = sum(cpu1.get(p, 0.0) - cpu0.get(p, 0.0) for p in cpu1) if span else None
    names = _node_pids(run_dir)
    by_node = (
        {names.get(p, str(p)): round((cpu1[p] - cpu0.get(p, 0.0)) / span, 3) for p in cpu1}
        if span
        else {}
    )
    return {
        "n": n,
        "path": "frames" if frames else "per-robot keys",
        "p50": lat.get("p50"),
        "p99": lat.get("p99"),
        "max": lat.get("max"),
        "samples": lat.get("n"),
        "p99_worst_robot": max(p99s) if p99s else None,
        "dropped": s.get("dropped"),
        "cpu_per_robot_s": cpu / (n * span) if span else None,
        "cpu_window_s": span,
        "settled": sum(1 for x in settles if x is not None),
        "settle_max": max((x for x in settles if x is not None), default=None),
        "settle_min": min((x for x in settles if x is not None), default=None),
        "physics_late_ticks": (sim.get("physics") or {}).get("late_ticks"),
        "cpu_by_node": by_node,  # CPU s per s of each node
        # where the commands were dropped: node -> key -> count (the control path's nodes)
        "dropped_by": {
            node: {k: v["dropped"] for k, v in ks.items() if v.get("dropped")}
            for node, ks in (s.get("keys") or {}).items()
            if node != "mirror" and any(v.get("dropped") for v in ks.values())
        },
        "bridge": bridge_fleet,
    }


def _node_pids(run_dir: Path) -> dict[int, str]:
    """pid -> node name, from the launcher's start events."""
    out = {}
    try:
        for ln in (run_dir / "events.jsonl").read_text().splitlines():
            e = json.loads(ln)
            if e.get("node") == "launcher" and e.get("kind") == "start" and e.get("node_name"):
                out[int(e["text"].split("pid ")[1].rstrip(")"))] = e["node_name"]
    except (OSError, ValueError, IndexError):
        pass
    return out


def _trajectory_running(run_dir: Path, warmup: float) -> bool:
    """True ``warmup`` s after the controller's first command (from the event log)."""
    p = run_dir / "events.jsonl"
    try:
        for ln in p.read_text().splitlines():
            e = json.loads(ln)
            if e.get("node") == "controller" and e.get("kind") == "start":
                return time.time() - e["t"] >= warmup
    except (OSError, ValueError):
        pass
    return False


def table(rows: list[dict]) -> str:
    """The whole-lab rows, with the frames path's ratios to today's path at the same N and its
    slowest settle against the one-robot frames run."""
    keys = {r["n"]: r for r in rows if r["path"] != "frames"}
    one = next((r for r in rows if r["n"] == 1 and r["path"] == "frames"), None)
    out = [
        f"{'N':>4} {'path':<15}{'p50 ms':>8}{'p99 ms':>8}{'max ms':>8}{'p99 worst':>10}"
        f"{'dropped':>8}{'cpu s/robot-s':>14}{'settled':>9}{'settle max':>11}{'x 1 robot':>10}"
        f"{'p99 x keys':>11}{'cpu x keys':>11}"
    ]
    for r in rows:
        k = keys.get(r["n"]) if r["path"] == "frames" else None
        r99, rc = ratio(r, k, "p99"), ratio(r, k, "cpu_per_robot_s")
        rs = ratio(r, one, "settle_max") if r["path"] == "frames" else None
        out.append(
            f"{r['n']:>4} {r['path']:<15}{_f(r['p50'], '{:.3f}'):>8}{_f(r['p99'], '{:.3f}'):>8}"
            f"{_f(r['max'], '{:.1f}'):>8}{_f(r['p99_worst_robot'], '{:.3f}'):>10}"
            f"{_f(r['dropped'], '{:d}'):>8}{_f(r['cpu_per_robot_s'], '{:.4f}'):>14}"
            f"{r['settled']:>5}/{r['n']:<3}{_f(r['settle_max']):>11}{_f(rs):>10}"
            f"{_f(r99):>11}{_f(rc):>11}"
        )
    for r in rows:
        out += where(r)
    return "\n".join(out)


def where(r: dict) -> list[str]:
    """Where a row's time and drops went: each node's CPU (cores) and the drops by node, key
    and (for the fleet bridge) cause."""
    lines = []
    cpu = r.get("cpu_by_node") or {}
    if cpu:
        parts = ", ".join(f"{k} {v:.2f}" for k, v in sorted(cpu.items(), key=lambda kv: -kv[1]))
        lines.append(f"  N={r['n']} {r['path']}: CPU by node (cores) {parts}")
    drops = [
        f"{node} {k} {n}" for node, ks in (r.get("dropped_by") or {}).items() for k, n in ks.items()
    ]
    b = r.get("bridge") or {}
    if drops or b.get("dropped_unsent") or b.get("dropped_capped"):
        lines.append(
            f"  N={r['n']} {r['path']}: dropped {', '.join(drops) or 0} (bridge: replaced unsent "
            f"{b.get('dropped_unsent', 0)}, within the rate cap {b.get('dropped_capped', 0)}); "
            f"sim physics late ticks {r.get('physics_late_ticks')}"
        )
    return lines


def checks(rows: list[dict]) -> list[tuple[str, bool]]:
    """The issue's whole-lab targets, for the largest frames row."""
    fr = [r for r in rows if r["path"] == "frames"]
    if not fr:
        return []
    big = max(fr, key=lambda r: r["n"])
    one = next((r for r in fr if r["n"] == 1), None)
    n = big["n"]
    out = [
        (f"N={n}: no command dropped on the control path", big["dropped"] == 0),
        (f"N={n}: pose-to-robot p99 < 8.3 ms", big["p99"] is not None and big["p99"] < 8.3),
        (f"N={n}: every robot settled", big["settled"] == n),
    ]
    if one is not None and one["settle_max"]:
        out.append(
            (
                f"N={n}: every robot settles within 10 % of the one-robot run",
                big["settled"] == n
                and big["settle_max"] <= 1.1 * one["settle_max"]
                and big["settle_min"] >= 0.9 * one["settle_max"],
            )
        )
    return out


def run(
    sizes,
    per_robot_sizes,
    duration: float,
    mirror: str = "record",
    log=sys.stderr,
    keep=None,
    extra: str = "",
):
    """Every row, frames and per-robot keys side by side at each N (the one-robot run first);
    the run folders are kept under ``keep`` when given; ``extra`` TOML goes into every lab's
    config."""
    rows = []
    if keep is not None:
        Path(keep).mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="fleet-lab-", dir=keep) as d:
        if keep is not None:
            d = tempfile.mkdtemp(prefix="fleet-lab-", dir=keep)
        for n in sizes:
            for frames in (True, False):
                if not frames and n not in per_robot_sizes:
                    continue
                what = "frames" if frames else "per-robot keys"
                print(f"  whole lab, N={n}, {what} ({duration:g} s)...", file=log, flush=True)
                rows.append(lab_row(Path(d), n, frames, duration, mirror, extra))
    return rows


def main(argv=None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--sizes", type=counts, default=",".join(map(str, SIZES)))
    ap.add_argument("--per-robot", type=counts, default=",".join(map(str, PER_ROBOT_SIZES)))
    ap.add_argument("--duration", type=float, default=20.0, help="trajectory seconds per row")
    ap.add_argument("--check", action="store_true", help="exit 1 when a target is missed")
    ap.add_argument("--keep", metavar="DIR", help="keep every run folder under DIR")
    ap.add_argument(
        "--extra",
        metavar="TOML",
        default="",
        help='TOML tables added to every lab\'s config, e.g. "[realtime.sim]\\npriority = 20"',
    )
    a = ap.parse_args(argv)
    load = os.getloadavg()
    t0 = time.time()
    rows = run(a.sizes, a.per_robot, a.duration, keep=a.keep, extra=a.extra.replace("\\n", "\n"))
    print(
        f"whole simulated lab (sim fleet, controller, bridge, mirror recording), adp_fxt, "
        f"paper-exp, {a.duration:g} s per row, host load average {load[0]:.1f} at the start, "
        f"{time.time() - t0:.0f} s in all\n"
    )
    print(table(rows))
    met = print_targets(checks(rows), "\ntargets:")
    write_json(a.json, {"duration": a.duration, "rows": rows})
    return 1 if a.check and not met else 0


if __name__ == "__main__":
    sys.exit(main())
