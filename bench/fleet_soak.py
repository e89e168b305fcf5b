"""The fleet's memory over a long run: is every node's resident memory flat after the first minute?

Runs the whole simulated lab of ``deploy/fleet-sim.toml`` (sim fleet, controller, bridge,
mirror recording) with ``--robots N`` (100) for ``--seconds`` (600) on fresh loopback ports and
a temporary run folder, and samples every node's resident memory (``VmRSS`` of
``/proc/<pid>/status``; the pids are the launcher's children, named from its start events in
``events.jsonl``) every ``--every`` s (5).  Prints per node: the RSS at 60 s, at the end, the
maximum, and the change after the first minute (end against 60 s, and the largest departure
from the 60 s figure at any later sample; the verdict), the trend after the minute (a
least-squares slope in MiB a minute, of the RSS and of its anonymous part, the heap, alone:
a slope is a growth, where one late sample may land on the top of a cycle), the CPU cores it
used after the first minute, and
the recording's size, with the verdict against the issue's target (issue 13: "ten minutes at
N = 100: every node's resident memory flat within 10 % after the first minute").  The lab runs
the ``adp_service`` of ``PYTHONPATH`` (run it from outside a tree, as ``python -m`` puts the
current folder first): ``cd /tmp && PYTHONPATH=/work/main python .../fleet_soak.py`` for a
baseline.

    python bench/fleet_soak.py [--robots 100] [--seconds 600] [--every 5] [--json out.json]
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from benchkit import parser, write_json  # noqa: E402
from fleet_lab import NODES, _children, _cpu, _node_pids  # noqa: E402

from tests.integration.labkit import end, free_ports, free_udp_run  # noqa: E402

CONFIG = ROOT / "deploy" / "fleet-sim.toml"
FIRST_MINUTE = 60.0
TARGET = 10.0  # %


def write_config(tmp: Path, n: int) -> Path:
    """``deploy/fleet-sim.toml`` with fresh loopback ports and its run folder under ``tmp``."""
    text = CONFIG.read_text()
    eps = ", ".join(f'{k} = "tcp/127.0.0.1:{p}"' for k, p in zip(NODES, free_ports(len(NODES))))
    text, k1 = re.subn(r"^endpoints = \{.*\}$", f"endpoints = {{ {eps} }}", text, flags=re.M)
    text, k2 = re.subn(r"port = 9100\b", f"port = {free_udp_run(n)}", text)
    text, k3 = re.subn(r'^run_dir = ".*"$', f'run_dir = "{tmp}"', text, flags=re.M)
    if (k1, k2, k3) != (1, 1, 1):
        raise SystemExit(f"{CONFIG}: cannot find its endpoints, link port or run_dir line")
    p = tmp / "fleet-soak.toml"
    p.write_text(text)
    return p


def rss_kib(pid: int) -> int | None:
    """``VmRSS`` of ``pid`` in KiB, or None once it is gone."""
    return status_kib(pid).get("VmRSS")


def status_kib(pid: int) -> dict[str, int]:
    """``VmRSS``, ``RssAnon`` (the heap), ``RssFile`` and ``RssShmem`` of ``pid`` in KiB
    (empty once it is gone)."""
    out = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for ln in f:
                if ln.startswith(("VmRSS:", "RssAnon:", "RssFile:", "RssShmem:")):
                    name, kib = ln.split()[:2]
                    out[name[:-1]] = int(kib)
    except OSError:
        return {}
    return out


def soak(n: int, seconds: float, every: float, keep: bool = False) -> dict:
    """One run; ``{"samples": {node: [[t, kib], ...]}, "summary": {...}, ...}``.  Its temporary
    folder (config, run folder, recording: some 250 MB at N = 100 for 600 s) is removed at the
    end unless ``keep``."""
    tmp = Path(tempfile.mkdtemp(prefix="fleet-soak-"))
    try:
        return _soak(tmp, n, seconds, every)
    finally:
        if not keep:
            shutil.rmtree(tmp, ignore_errors=True)


def _soak(tmp: Path, n: int, seconds: float, every: float) -> dict:
    cfg = write_config(tmp, n)
    run_dir = tmp / "run"
    summary = tmp / "summary.json"
    argv = [sys.executable, "-m", "adp_service.cli", "--config", str(cfg), "--robots", str(n)]
    argv += ["--duration", str(seconds), "--run-dir", str(run_dir), "--summary-json", str(summary)]
    log_path = tmp / "lab.log"
    log = open(log_path, "w")
    t0 = time.time()
    lab = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    samples: dict[str, list[list[float]]] = {}  # per node: [t, VmRSS KiB]
    anon: dict[str, list[list[float]]] = {}  # per node: [t, RssAnon KiB]
    cpu_s: dict[str, list[list[float]]] = {}  # per node: [t, CPU s so far]
    load: list[float] = []
    try:
        next_t = t0
        while lab.poll() is None and time.time() < t0 + seconds + 240:
            next_t += every
            time.sleep(max(0.0, next_t - time.time()))
            names = _node_pids(run_dir)
            names[lab.pid] = "launcher"
            t = round(time.time() - t0, 1)
            for pid in [lab.pid, *_children(lab.pid)]:
                st, cpu = status_kib(pid), _cpu(pid)
                if "VmRSS" in st:
                    name = names.get(pid, f"pid {pid}")
                    samples.setdefault(name, []).append([t, st["VmRSS"]])
                    anon.setdefault(name, []).append([t, st.get("RssAnon", 0)])
                    if cpu is not None:
                        cpu_s.setdefault(name, []).append([t, cpu])
            load.append(os.getloadavg()[0])
        lab.wait(max(1.0, t0 + seconds + 240 - time.time()))
    finally:
        end(lab, 30.0, group=True)
        log.close()
    try:
        s = json.loads(summary.read_text())
    except (OSError, ValueError):
        s = {}
    if lab.returncode != 0 or not s:
        raise SystemExit(f"lab failed ({lab.returncode}):\n{log_path.read_text()[-3000:]}")
    return {
        "robots": n,
        "seconds": seconds,
        "every": every,
        "run_dir": str(run_dir),
        "samples": samples,
        "anon": anon,
        "cpu_s": cpu_s,
        "recording_mb": _size_mb(run_dir / "recording.rrd"),
        "mirror": _mirror_stats(run_dir),
        "pythonpath": os.environ.get("PYTHONPATH", ""),
        "load_avg_1min": {"min": min(load), "max": max(load)} if load else None,
        "lab": {
            k: s.get(k)
            for k in ("robots_count", "settled_count", "dropped", "latency_ms", "stopped_by")
        },
    }


def _mirror_stats(run_dir: Path) -> dict:
    """The mirror's totals, queue high-water mark and heap trims (``mirror-stats.json``)."""
    try:
        s = json.loads((run_dir / "mirror-stats.json").read_text())
    except (OSError, ValueError):
        return {}
    return {k: s.get(k) for k in ("totals", "queue_peak", "heap_trim_s", "sync_timeouts")}


def _size_mb(path: Path) -> float | None:
    try:
        return path.stat().st_size / 1e6
    except OSError:
        return None


def cores(cpu: list[list[float]]) -> float | None:
    """CPU cores a node used after the first minute (CPU s over wall s between samples)."""
    after = [(t, c) for t, c in cpu if t >= FIRST_MINUTE]
    if len(after) < 2 or after[-1][0] <= after[0][0]:
        return None
    return (after[-1][1] - after[0][1]) / (after[-1][0] - after[0][0])


def figures(samples: list[list[float]]) -> dict:
    """RSS (MiB) at the first minute, at the end and its max; the changes after the minute."""
    after = [kib for t, kib in samples if t >= FIRST_MINUTE]
    if not after:
        return {"at_60s": None}
    base = after[0]
    end_ = after[-1]
    dev = max(abs(k - base) for k in after) / base * 100.0
    return {
        "slope_mib_per_min": slope(samples),
        "at_60s": base / 1024,
        "end": end_ / 1024,
        "max": max(kib for _, kib in samples) / 1024,
        "change_end_pct": (end_ - base) / base * 100.0,
        "max_departure_pct": dev,
        "flat": dev <= TARGET,
    }


def slope(samples: list[list[float]]) -> float | None:
    """The least-squares trend after the first minute, MiB a minute: a growth, as against a
    single late sample that lands on the top of a cycle."""
    after = [(t, kib) for t, kib in samples if t >= FIRST_MINUTE]
    if len(after) < 3:
        return None
    t, kib = zip(*after)
    tm, km = sum(t) / len(t), sum(kib) / len(kib)
    var = sum((x - tm) ** 2 for x in t)
    cov = sum((x - tm) * (y - km) for x, y in zip(t, kib))
    return cov / var / 1024 * 60 if var > 0 else None


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__, "write the samples and figures here")
    ap.add_argument("--robots", type=int, default=100, help="fleet size (100)")
    ap.add_argument("--seconds", type=float, default=600.0, help="run length, s (600)")
    ap.add_argument("--every", type=float, default=5.0, help="sampling period, s (5)")
    ap.add_argument("--keep", action="store_true", help="keep the run folder (default: removed)")
    a = ap.parse_args(argv)
    if a.seconds <= FIRST_MINUTE:
        ap.error("--seconds must be longer than the first minute (60 s)")
    r = soak(a.robots, a.seconds, a.every, a.keep)
    r["figures"] = {node: figures(s) for node, s in r["samples"].items()}
    for node, f in r["figures"].items():
        f["cores"] = cores(r["cpu_s"].get(node, []))
        f["anon_slope_mib_per_min"] = slope(r["anon"].get(node, []))
    lab = r["lab"]
    print(
        f"fleet soak: {a.robots} robots, {a.seconds:g} s, RSS every {a.every:g} s "
        + (f"(run folder {r['run_dir']})" if a.keep else "(run folder removed; --keep keeps it)")
    )
    la = r["load_avg_1min"]
    if la:
        print(f"load average (1 min) during the run: {la['min']:.1f} .. {la['max']:.1f}")
    lat = lab.get("latency_ms") or {}
    print(
        f"lab: {lab.get('settled_count')}/{lab.get('robots_count')} settled, dropped "
        f"{lab.get('dropped')}, pose-to-robot p50 {lat.get('p50')} p99 {lat.get('p99')} ms, "
        f"stopped by {lab.get('stopped_by')}"
    )
    size = r["recording_mb"]
    print(
        f"code: PYTHONPATH={r['pythonpath'] or '(unset)'}; recording "
        f"{'(none)' if size is None else f'{size:.0f} MB'}"
    )
    ms = r["mirror"]
    if ms.get("queue_peak"):
        print(
            f"mirror: logged {ms['totals']['logged']}, dropped {ms['totals']['dropped']}; queue "
            f"peak {ms['queue_peak']['bytes'] / 2**20:.1f} MiB ({ms['queue_peak']['samples']} "
            f"samples); heap trims {ms.get('heap_trim_s')} s"
        )
    print(
        f"{'node':<11} {'RSS@60s MiB':>11} {'end MiB':>8} {'max MiB':>8} "
        f"{'end vs 60s':>10} {'max dev':>8} {'MiB/min':>7} {'anon':>6} {'cores':>6}  "
        f"verdict (<= {TARGET:g} %)"
    )
    ok = True
    for node, f in sorted(r["figures"].items()):
        if f["at_60s"] is None:
            print(f"{node:<11} {'(gone before 60 s)':>40}")
            continue
        verdict = "flat" if f["flat"] else "NOT flat"
        if node != "launcher":
            ok &= f["flat"]
        c = "n/a" if f["cores"] is None else f"{f['cores']:.2f}"
        sl, sa = f["slope_mib_per_min"], f["anon_slope_mib_per_min"]
        print(
            f"{node:<11} {f['at_60s']:>11.1f} {f['end']:>8.1f} {f['max']:>8.1f} "
            f"{f['change_end_pct']:>+9.1f}% {f['max_departure_pct']:>7.1f}% "
            f"{_num(sl):>7} {_num(sa):>6} {c:>6}  {verdict}"
        )
    print(f"target (every node flat within {TARGET:g} % after 60 s): {'met' if ok else 'NOT met'}")
    write_json(a.json, r, indent=1)
    return 0


def _num(x: float | None) -> str:
    return "n/a" if x is None else f"{x:+.2f}"


if __name__ == "__main__":
    sys.exit(main())
