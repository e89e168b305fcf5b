"""The controller's frame path in-process: ``FleetNode.intake`` on N robots, paired with main's.

A :class:`~adp_service.controller.Controller` and its
:class:`~adp_service.fleet.FleetNode` for ``--robots`` (1000) robots on frames, with a publisher
and a session that keep nothing, fed fresh PoseFrames ``1 / --rate`` s apart (sleeping between
them, as the caches are between real frames) for ``--frames`` frames after ``--warm``.  Per
frame: ``pre`` (intake's start to the CommandFrame's put: what the frame-to-command latency
sees) and ``intake`` (the whole call, the accounting and state messages after the put
included), wall time p50 / p99 / max, and the thread's CPU time (``*_cpu``, median): the
figure a loaded host disturbs least.  The robots move as unicycles under their own commands,
so the law works as in a run.

With ``--against PATH`` (a checkout, e.g. /work/main) each run is a fresh process, alternately
with this tree's code and with PATH's, ``--repeat`` times each, and the table gives both and the
ratio ours / theirs of the medians: the figure that holds on a loaded host.

    python bench/fleet_intake.py [--robots 1000] [--frames 600] [--rate 120]
                                 [--against /work/main] [--repeat 3] [--json out.json]
"""

from __future__ import annotations

import atexit
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def _pct(a: list[float], q: float) -> float:
    s = sorted(a)
    return s[min(len(s) - 1, int(round(q / 100.0 * (len(s) - 1))))]


def worker(n: int, frames: int, warm: int, rate: float) -> dict:
    """One run in this process (whichever ``adp_service`` is first on the path)."""
    import numpy as np

    from adp_service.config import load_config
    from adp_service.controller import Controller
    from adp_service.core.plant import unicycle_step
    from adp_service.frames import CommandFrameDecoder, encode_pose_frame

    d = Path(tempfile.mkdtemp(prefix="bench-intake-"))
    atexit.register(shutil.rmtree, d, True)  # the worker's process ends after one run
    p = d / "c.toml"
    p.write_text(
        f'prefix = "bench"\nrun_dir = "{d}/runs"\n[controller]\nlaw = "adp_fxt"\n'
        'rate_check = false\nduration = 3600\n[sim]\nenabled = false\n[mirror]\nmode = "off"\n'
        f'[fleet]\ncount = {n}\nframes = "on"\nper_robot_keys = "off"\nlink = {{ port = 20000 }}\n'
    )
    cfg = load_config(p)
    ctl = Controller(cfg, d / "run", threading.Event())
    fn = ctl.fleet
    put_at: list[tuple[float, float]] = []
    last: list[bytes] = []

    class Pub:
        def put(self, b: bytes) -> None:
            put_at.append((time.perf_counter(), time.thread_time()))
            last.append(b)

    class Sess:
        def put(self, k, b) -> None:
            pass

    fn.cmd_pub, fn.session, fn._key = Pub(), Sess(), "bench/mocap/frame"
    ctl.node.counters.reserve([fn._key])
    ids = [r.id for r in cfg.robots]
    x, y, th = (np.array(c, float) for c in np.array([cfg.x0(r) for r in cfg.robots]).T)
    valid = [True] * n
    dec = CommandFrameDecoder()
    dt = 1.0 / rate
    pre, whole, pre_cpu, whole_cpu = [], [], [], []
    for k in range(1, warm + frames + 1):
        t = time.time()
        pl = encode_pose_frame("mocap", k, t, k, t, ids, x, y, th, valid)
        put_at.clear()
        last.clear()
        c0, t0 = time.thread_time(), time.perf_counter()
        fn.intake(pl)
        t1, c1 = time.perf_counter(), time.thread_time()
        if k > warm and put_at:
            pre.append((put_at[0][0] - t0) * 1e3)
            whole.append((t1 - t0) * 1e3)
            pre_cpu.append((put_at[0][1] - c0) * 1e3)
            whole_cpu.append((c1 - c0) * 1e3)
        if last:
            c = dec.columns(last[0])
            v, w = np.asarray(c.v), np.asarray(c.w)
            x, y, th = unicycle_step(x, y, th, v, w, dt)
        time.sleep(max(0.0, dt - (time.perf_counter() - t0)))
    out = {"frames": len(pre)}
    for name, a in (("pre", pre), ("intake", whole)):
        out.update({f"{name}_p50": _pct(a, 50), f"{name}_p99": _pct(a, 99), f"{name}_max": max(a)})
    out.update(pre_cpu=_pct(pre_cpu, 50), intake_cpu=_pct(whole_cpu, 50))
    return out


KEYS = (
    "pre_p50",
    "pre_p99",
    "pre_max",
    "intake_p50",
    "intake_p99",
    "intake_max",
    "pre_cpu",
    "intake_cpu",
)


def run_one(path: Path, args) -> dict:
    env = dict(os.environ, PYTHONPATH=str(path))
    cmd = [
        sys.executable,
        str(HERE / "fleet_intake.py"),
        "--worker",
        "--robots",
        str(args.robots),
        "--frames",
        str(args.frames),
        "--warm",
        str(args.warm),
        "--rate",
        str(args.rate),
    ]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600, check=False)
    if r.returncode != 0:
        raise SystemExit(f"worker with {path} failed:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--robots", type=int, default=1000)
    ap.add_argument("--frames", type=int, default=600, help="measured frames per run")
    ap.add_argument("--warm", type=int, default=120, help="frames before the measured ones")
    ap.add_argument("--rate", type=float, default=120.0)
    ap.add_argument("--against", type=Path, default=None, help="a checkout to pair with")
    ap.add_argument("--repeat", type=int, default=3, help="runs per code, interleaved")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--json", metavar="PATH")
    a = ap.parse_args(argv)
    if a.worker:
        print(json.dumps(worker(a.robots, a.frames, a.warm, a.rate)))
        return 0
    codes = [("this tree", ROOT)] + ([("against", a.against)] if a.against else [])
    runs: dict[str, list[dict]] = {name: [] for name, _ in codes}
    for _ in range(a.repeat):
        for name, path in codes:
            r = run_one(path, a)
            runs[name].append(r)
            print(f"  {name:<10} " + " ".join(f"{k} {r[k]:.3f}" for k in KEYS), flush=True)
    print(
        f"\nFleetNode.intake, N={a.robots} at {a.rate:g} Hz, {a.frames} frames per run, "
        f"median [min..max] of {a.repeat} runs (ms)"
    )
    print(f"{'code':<10} " + " ".join(f"{k:>22}" for k in KEYS))
    med = {}
    for name, rs in runs.items():
        cells = []
        for k in KEYS:
            vals = [r[k] for r in rs]
            med[(name, k)] = statistics.median(vals)
            cells.append(f"{med[(name, k)]:.3f} [{min(vals):.3f}..{max(vals):.3f}]")
        print(f"{name:<10} " + " ".join(f"{c:>22}" for c in cells))
    if a.against:
        print(
            "ratio this tree / against: "
            + ", ".join(f"{k} {med[('this tree', k)] / med[('against', k)]:.2f}x" for k in KEYS)
        )
    if a.json:
        Path(a.json).write_text(json.dumps(runs, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
