"""The mirror's file at fleet size, in one process: rows/s, resident memory and chunks over time.

Feeds the mirror's worker (``_Mirror._intake``, then its flushes) the messages of an N-robot
lab of ``deploy/fleet-sim.toml`` (100), as they come on the wire (``messages.encode``), at the
lab's rates: a PoseFrame and a CommandFrame per capture (120 Hz), the controller's
ControllerState and Reference within its budget (``fleet.STATE_BUDGET_HZ``, round robin), the
bridge's LinkStats within its budget (``robot_bridge.fleet.STATS_BUDGET_HZ``).  The messages'
clocks run at the lab's rate, the mirror as fast as it can: ``--seconds`` (120) of lab time,
flushed every ``mirror.FLUSH_INTERVAL`` of it as the worker does.  A real ``.rrd`` is written
to a temporary folder and closed with its footer: as the mirror does, written at the end
(``mirror._write_footer``: the time it took is printed), or, for main's older code, by the file
sink as it went.

Prints, every ``--every`` s of lab time: rows logged, chunks written (``rerun rrd stats``
counts them after the run; here the chunks sent so far, from ``send_columns`` calls), the
process's RSS; then worker CPU per lab second (what the mirror costs at that N, whatever the
host's load) and the RSS growth after the first minute.  Run it with the tree to test and, for
a paired run, with main's code:

    PYTHONPATH=$PWD python bench/mirror_file.py --json new.json
    PYTHONPATH=/work/main python bench/mirror_file.py --json old.json
    python bench/mirror_file.py --compare old.json new.json   # the ratios
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent
# adp_service comes from PYTHONPATH (main's or this tree's), so benchkit, which puts this tree
# first on the path, is not imported
CONFIG = ROOT.parent / "deploy" / "fleet-sim.toml"
RATE_HZ = 120.0
FIRST_MINUTE = 60.0


def rss_mib() -> float:
    with open("/proc/self/status") as f:
        for ln in f:
            if ln.startswith("VmRSS:"):
                return int(ln.split()[1]) / 1024
    return math.nan


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def lab_messages(cfg, seconds: float, t0: float):
    """(key, payload, stamp) of ``seconds`` of an N-robot lab, in stamp order."""
    import numpy as np

    from adp_service import messages as m
    from adp_service.keys import Keys

    try:
        from adp_service.fleet import STATE_BUDGET_HZ
    except ImportError:
        STATE_BUDGET_HZ = 240.0
    stats_budget = 50.0
    keys = Keys(cfg.prefix)
    ids = [r.id for r in cfg.robots]
    n = len(ids)
    bridge = cfg.bridge.name
    rng = np.random.default_rng(1)
    ox = np.array([i % 10 * 3.0 for i in range(n)])
    oy = np.array([i // 10 * 3.0 for i in range(n)])
    state_every = max(1, math.ceil(STATE_BUDGET_HZ / RATE_HZ))  # states per frame
    link_acc = 0.0
    si = li = 0
    for k in range(int(seconds * RATE_HZ)):
        t = t0 + k / RATE_HZ
        a = 0.4 * k / RATE_HZ
        x = (ox + 0.75 * np.cos(a) + 0.01 * rng.standard_normal(n)).tolist()
        y = (oy + 0.75 * np.sin(a) + 0.01 * rng.standard_normal(n)).tolist()
        th = [a + math.pi / 2] * n
        frame = m.PoseFrame(
            schema=m.SCHEMA_VERSION, robot="mocap", seq=k + 1, stamp=t, frame=k + 1,
            capture_time=t - 0.001, ids=ids, x=x, y=y, theta=th, valid=[True] * n,
        )  # fmt: skip
        yield keys.pose_frame, m.encode(frame), t
        v = (0.3 + 0.01 * rng.standard_normal(n)).tolist()
        w = (0.4 + 0.01 * rng.standard_normal(n)).tolist()
        cmd = m.CommandFrame(
            schema=m.SCHEMA_VERSION, robot=bridge, seq=k + 1, stamp=t + 0.002, pose_frame=k + 1,
            pose_time=t - 0.001, ids=ids, w_left=v, w_right=w, v=v, w=w, stop=[False] * n,
        )  # fmt: skip
        yield f"{cfg.prefix}/bridges/{bridge}/cmd", m.encode(cmd), t + 0.002
        for _ in range(state_every):
            r = ids[si % n]
            si += 1
            st = m.ControllerState(
                schema=m.SCHEMA_VERSION, robot=r, seq=si, stamp=t + 0.002, t=k / RATE_HZ,
                law="adp_fxt", mode="tracking", z=(0.01, -0.02, 0.003), u=(0.3, 0.4),
                W=[0.1 * j for j in range(6)], Jc=1.0 + k, Je=2.0, latency_ms=0.8,
            )  # fmt: skip
            yield keys.state(r), m.encode(st), t + 0.002
            ref = m.Reference(
                schema=m.SCHEMA_VERSION, robot=r, seq=si, stamp=t + 0.002, t=k / RATE_HZ,
                x=x[si % n], y=y[si % n], theta=0.1, v=0.3, w=0.4,
            )  # fmt: skip
            yield keys.reference(r), m.encode(ref), t + 0.002
        link_acc += stats_budget / RATE_HZ
        while link_acc >= 1.0:
            link_acc -= 1.0
            r = ids[li % n]
            li += 1
            ls = m.LinkStats(
                schema=m.SCHEMA_VERSION, robot=r, seq=li, stamp=t + 0.003, sent=k, acked=k,
                lost=0, rejected=0, loss=0.0, rtt_ms_last=0.2, rtt_ms_p50=0.2, rtt_ms_p99=0.4,
            )  # fmt: skip
            yield keys.link(r), m.encode(ls), t + 0.003


class _CountingRec:
    """The RecordingStream, counting ``send_columns`` calls (a chunk each) by entity kind."""

    def __init__(self, rec):
        self._rec = rec
        self.chunks: dict[str, int] = {}

    def send_columns(self, path, *a, **kw):
        kind = "fleet" if "/fleet/" in path else path.split("/")[1]
        self.chunks[kind] = self.chunks.get(kind, 0) + 1
        return self._rec.send_columns(path, *a, **kw)

    def __getattr__(self, name):
        return getattr(self._rec, name)


def run(robots: int, seconds: float, every: float, keep: bool = False) -> dict:
    import rerun as rr

    from adp_service import mirror as mm
    from adp_service.config import load_config
    from adp_service.runtime import Counters, EventLog

    cfg = load_config(CONFIG, robots=robots)
    tmp = Path(tempfile.mkdtemp(prefix="mirror-file-"))
    path = tmp / "recording.rrd"
    rec = rr.RecordingStream("adp-service", recording_id="mirror-file")
    # as the mirror opens it: without the footer, written at the end (main's code: with it)
    footer_at_end = hasattr(mm, "_write_footer")
    rec.save(path, write_footer=not footer_at_end)
    counting = _CountingRec(rec)
    mir = mm._Mirror(cfg, counting, EventLog(tmp, "mirror", echo=False), Counters())
    mir.logger.rec = counting
    t0 = time.time() - seconds - 10.0  # stamps in the past, within check_times' window below
    mir.max_age = math.inf
    samples, rows = [], 0
    next_flush = t0 + mm.FLUSH_INTERVAL
    next_sample = t0 + every
    next_sync = t0 + mm.SYNC_INTERVAL
    due = "due" in inspect.signature(mir._flush).parameters  # main's code: every entity
    wall0, cpu0 = time.perf_counter(), cpu_s()
    encoded_s = 0.0
    gen = lab_messages(cfg, seconds, t0)
    while True:
        e0 = time.perf_counter()
        item = next(gen, None)
        encoded_s += time.perf_counter() - e0
        if item is None:
            break
        key, payload, stamp = item
        mir._intake(key, payload, stamp)
        rows += 1
        if stamp >= next_flush:
            if due:
                mir._flush(due=True)
                mir._give_back()
            else:
                mir._flush()
            next_flush += mm.FLUSH_INTERVAL
        if stamp >= next_sync:
            mir._sync()
            next_sync += mm.SYNC_INTERVAL
        if stamp >= next_sample:
            samples.append(
                {
                    "t": round(stamp - t0, 1),
                    "messages": rows,
                    "chunks": sum(counting.chunks.values()),
                    "rss_mib": round(rss_mib(), 1),
                    "wall_s": round(time.perf_counter() - wall0 - encoded_s, 2),
                }
            )
            next_sample += every
    mir._flush()
    rec.flush(timeout_sec=60)
    rec.disconnect()
    footer_s = None
    if footer_at_end:
        f0 = time.perf_counter()
        why = mm._write_footer(path)
        footer_s = round(time.perf_counter() - f0, 2) if why is None else why
    wall = time.perf_counter() - wall0 - encoded_s
    cpu = cpu_s() - cpu0 - encoded_s
    size = path.stat().st_size
    if not keep:
        shutil.rmtree(tmp)
    after = [s for s in samples if s["t"] >= FIRST_MINUTE]
    growth = None
    if len(after) >= 2:
        growth = {
            "rss_at_60s": after[0]["rss_mib"],
            "rss_end": after[-1]["rss_mib"],
            "mib_per_lab_minute": round(
                (after[-1]["rss_mib"] - after[0]["rss_mib"])
                / (after[-1]["t"] - after[0]["t"])
                * 60,
                2,
            ),
            "pct": round((after[-1]["rss_mib"] / after[0]["rss_mib"] - 1) * 100, 1),
        }
    return {
        "code": os.path.dirname(os.path.dirname(os.path.abspath(mm.__file__))),
        "robots": robots,
        "seconds": seconds,
        "messages": rows,
        "chunks_by_kind": counting.chunks,
        "chunks": sum(counting.chunks.values()),
        "chunks_per_lab_s": round(sum(counting.chunks.values()) / seconds, 1),
        "file_mb": round(size / 1e6, 1),
        "file_mb_per_lab_minute": round(size / 1e6 / seconds * 60, 1),
        "worker_wall_per_lab_s": round(wall / seconds, 4),
        "cpu_per_lab_s": round(cpu / seconds, 4),
        "messages_per_s": round(rows / wall),
        "growth_after_60s": growth,
        "footer_at_end_s": footer_s,
        "samples": samples,
        "file": str(path) if keep else None,
    }


def show(r: dict) -> None:
    print(f"code {r['code']}: {r['robots']} robots, {r['seconds']:g} s of lab time")
    print(f"{'lab s':>6} {'messages':>9} {'chunks':>7} {'RSS MiB':>8} {'worker s':>9}")
    for s in r["samples"]:
        print(
            f"{s['t']:>6.0f} {s['messages']:>9} {s['chunks']:>7} {s['rss_mib']:>8.1f} "
            f"{s['wall_s']:>9.2f}"
        )
    print(f"chunks by kind: {r['chunks_by_kind']} ({r['chunks_per_lab_s']}/lab s)")
    print(
        f"file {r['file_mb']} MB ({r['file_mb_per_lab_minute']} MB per lab minute); worker "
        f"{r['cpu_per_lab_s']} CPU s per lab s, {r['messages_per_s']} messages/s"
    )
    g = r["growth_after_60s"]
    if g:
        print(
            f"RSS after the first minute: {g['rss_at_60s']} -> {g['rss_end']} MiB "
            f"({g['pct']:+.1f} %, {g['mib_per_lab_minute']} MiB per lab minute)"
        )
    if r.get("footer_at_end_s") is not None:
        print(f"footer written at the end: {r['footer_at_end_s']} s")


def compare(old: dict, new: dict) -> None:
    def ratio(a, b):
        return f"{b / a:.3f}" if a else "n/a"

    print(f"{'':<28} {'old':>10} {'new':>10} {'new/old':>8}")
    for label, k in (
        ("chunks per lab s", "chunks_per_lab_s"),
        ("file MB per lab minute", "file_mb_per_lab_minute"),
        ("worker CPU s per lab s", "cpu_per_lab_s"),
        ("worker wall s per lab s", "worker_wall_per_lab_s"),
    ):
        print(f"{label:<28} {old[k]:>10} {new[k]:>10} {ratio(old[k], new[k]):>8}")
    go, gn = old["growth_after_60s"] or {}, new["growth_after_60s"] or {}
    a, b = go.get("mib_per_lab_minute"), gn.get("mib_per_lab_minute")
    if a is not None and b is not None:
        print(f"{'RSS MiB per lab minute':<28} {a:>10} {b:>10} {ratio(a, b):>8}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--json", metavar="PATH", help="write the figures and samples here")
    ap.add_argument("--robots", type=int, default=100, help="fleet size (100)")
    ap.add_argument("--seconds", type=float, default=120.0, help="lab time, s (120)")
    ap.add_argument("--every", type=float, default=10.0, help="lab s between samples (10)")
    ap.add_argument("--keep", action="store_true", help="keep the .rrd (its path is printed)")
    ap.add_argument("--compare", nargs=2, metavar=("OLD", "NEW"), help="ratios of two --json")
    a = ap.parse_args(argv)
    if a.compare:
        old, new = (json.loads(Path(p).read_text()) for p in a.compare)
        compare(old, new)
        return 0
    r = run(a.robots, a.seconds, a.every, a.keep)
    show(r)
    if r["file"]:
        print(f"kept {r['file']}")
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
