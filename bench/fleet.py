"""The fleet at size: the controller alone on pose frames, and today's per-robot keys beside it.

Rows ``controller`` (issue 13): N robots in ``--sizes`` (default 100, 300, 1000) of exact
unicycles in this process (:class:`adp_service.replay.FrameDriver`), published as one PoseFrame
per capture at ``--rate`` (120 Hz) over Zenoh on loopback and driven by the CommandFrames of
the real controller process (``python -m adp_service.controller``), for ``--seconds`` (60; 10
with ``--quick``) after a warm-up.  Rows ``per-robot``: today's path at the sizes it can hold
(``--per-robot-sizes``, default 10, 25): one Pose per robot, one WheelCommand back; each is
beside a frame row of the same N, for the ratio.  Rows ``lab`` (the whole simulated lab: sim
fleet, bridge, mirror) come from :func:`lab_rows`, the hook the lab's benchmark fills.

Per row: frame-to-command latency (the driver's put of a frame to its receipt of the answer;
per pose for the per-robot keys) p50, p99, max; frames (poses) sent and left unanswered
("skipped"); the controller's CPU seconds per robot-second (``/proc/<pid>/stat``); the
controller's own latency (frame receipt to CommandFrame put).  With ``--repeat R`` the runs are
interleaved and each figure is the median of R with its spread (min..max).  Targets from the
issue: N = 1000 at 120 Hz, no frame skipped and p99 < 2 ms.

    python bench/fleet.py [--quick] [--seconds 60] [--sizes 100,300,1000]
                          [--per-robot-sizes 10,25] [--rows controller,per-robot,lab]
                          [--repeat 1] [--json out.json]
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchkit import counts, parser, print_targets, write_json  # noqa: E402
from benchkit import fmt_or_na as _f  # noqa: E402

from adp_service.config import load_config  # noqa: E402
from adp_service.replay import FrameDriver  # noqa: E402
from tests.integration.labkit import free_ports, open_peer  # noqa: E402

PREFIX = "bench"


@dataclass
class Row:
    """One measured configuration: what ran, and its figures (one dict per repeat)."""

    kind: str  # "frames", "per-robot", or a lab row's own name
    n: int
    runs: list[dict] = field(default_factory=list)

    def med(self, key: str) -> float | None:
        vals = [r[key] for r in self.runs if r.get(key) is not None]
        return statistics.median(vals) if vals else None

    def spread(self, key: str) -> tuple[float, float] | None:
        vals = [r[key] for r in self.runs if r.get(key) is not None]
        return (min(vals), max(vals)) if vals else None


def write_config(
    tmp: Path, n: int, frames: bool, rate: float, duration: float, ckpt: float | None = None
) -> Path:
    """The controller alone for ``n`` robots on a fresh loopback port (``ckpt``: its
    ``checkpoint_interval`` s, None for the default)."""
    p = tmp / f"fleet-{n}-{'frames' if frames else 'keys'}.toml"
    p.write_text(
        f'prefix = "{PREFIX}"\nrun_dir = "{tmp / "runs"}"\n'
        f'[zenoh]\nendpoints = {{ controller = "tcp/127.0.0.1:{free_ports(1)[0]}" }}\n'
        f'[controller]\nlaw = "adp_fxt"\nrate_check = false\nrate_hz = {rate}\n'
        f"duration = {duration}\n"
        + (f"checkpoint_interval = {ckpt}\n" if ckpt is not None else "")
        + f'[sim]\nenabled = false\n[mirror]\nmode = "off"\n'
        f'[fleet]\ncount = {n}\nframes = "{"on" if frames else "off"}"\n'
        f'per_robot_keys = "{"off" if frames else "on"}"\n'
        f"link = {{ port = {20000} }}\n"
    )
    return p


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` and its threads so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def wait_alive(session, key: str, timeout: float = 30.0) -> None:
    end = time.time() + timeout
    while time.time() < end:
        if any(r.ok is not None for r in session.liveliness().get(key, timeout=1.0)):
            return
        time.sleep(0.2)
    raise SystemExit(f"controller not up in {timeout} s ({key})")


ECHO = Path(__file__).resolve().parent / "fleet_echo.py"


def controller_alone(
    tmp: Path,
    n: int,
    frames: bool,
    seconds: float,
    rate: float,
    warm: float,
    echo: bool = False,
    ckpt: float | None = None,
) -> dict:
    """One run of the real controller process fed by the frame replayer; its figures.  With
    ``echo``, the zero-work stand-in (``bench/fleet_echo.py``) in its place: the baseline."""
    config = write_config(tmp, n, frames, rate, seconds + warm + 600.0, ckpt)
    cfg = load_config(config)
    run_dir = tmp / f"run-{n}-{'frames' if frames else 'keys'}-{time.time_ns()}"
    log = open(tmp / f"controller-{n}.log", "ab")
    node = [str(ECHO)] if echo else ["-m", "adp_service.controller"]
    proc = subprocess.Popen(
        [sys.executable, *node, "--config", str(config), "--run-dir", str(run_dir)],
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        start_new_session=True,
    )
    log.close()
    session = open_peer([cfg.zenoh.endpoints["controller"]])
    try:
        wait_alive(session, f"{PREFIX}/alive/controller")
        drv = FrameDriver(
            session,
            PREFIX,
            [(r.id, cfg.x0(r)) for r in cfg.robots],
            rate_hz=rate,
            bridge=cfg.bridge.name,
            per_robot=not frames,
        )
        drv.run(warm)
        time.sleep(0.05)  # the warm-up's last answers; well inside pose_timeout (0.2 s), so the
        # measured run does not start with every robot stale
        drv.reset_stats()
        c0, t0 = cpu_seconds(proc.pid), time.perf_counter()
        drv.run(seconds)
        c1, t1 = cpu_seconds(proc.pid), time.perf_counter()
        time.sleep(0.5)  # the last answers
        st = drv.stats
        drv.close()
    finally:
        session.close()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
    s = st.summary()
    stats = run_dir / "controller-stats.json"
    ctl = json.loads(stats.read_text()) if not echo else {}
    wall = t1 - t0
    poses = s["sent"] * (n if not frames else 1)
    out = {
        "p50": s["p50"],
        "p99": s["p99"],
        "max": s["max"],
        "sent": s["sent"],
        # frames: frames no CommandFrame answered; per-robot keys: poses no command answered
        "skipped": (poses - s["n"]) if not frames else s["skipped"],
        "driver_late": s["late"],
        "cpu_per_robot_s": (c1 - c0) / (n * wall),
        "cpu_s": c1 - c0,
        "wall_s": wall,
    }
    if frames:
        fl = ctl.get("frame_latency_ms") or {}
        out.update(ctl_p50=fl.get("p50"), ctl_p99=fl.get("p99"), ctl_max=fl.get("max"))
        out["frame_gaps"] = ctl.get("frame_gaps")
        # why frames went unanswered, when the controller refused them (outlier, order, stale...)
        keys = ctl.get("counters") or ctl.get("keys") or {}
        out["refused"] = (keys.get(f"{PREFIX}/mocap/frame") or {}).get("rejected_by_reason") or {}
    else:
        pooled = ctl.get("latency_ms") or {}
        out.update(ctl_p50=pooled.get("p50"), ctl_p99=pooled.get("p99"), ctl_max=pooled.get("max"))
    return out


def _driver_realtime() -> None:
    """This process (and the threads it starts from now on: Zenoh's) at SCHED_FIFO 10, so the
    replayer's frames and its receipt of the answers are not held up by the machine's other
    load; a warning when not allowed.  The controller runs with the lab's own scheduling."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    except (OSError, AttributeError) as e:
        print(f"bench: replayer at normal priority ({e})", file=sys.stderr)


def lab_rows(args, tmp: Path) -> list[Row]:
    """The whole simulated lab (sim fleet, controller, bridge, mirror recording) at N in
    ``--lab-sizes`` (1, 10, 30, 100), today's per-robot keys beside it at ``--lab-per-robot-sizes``
    (1, 10), each ``--lab-seconds`` of trajectory: :mod:`fleet_lab` runs them and prints its own
    table (settling against the one-robot run, ratios) and the issue's targets; the rows come
    back as ``lab`` / ``lab keys`` Rows (``skipped``: commands dropped on the control path)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import fleet_lab

    found = fleet_lab.run(
        args.lab_sizes, args.lab_per_robot_sizes, args.lab_seconds, keep=str(tmp / "lab")
    )
    print(fleet_lab.table(found))
    print_targets(fleet_lab.checks(found))
    return [
        Row("lab" if r["path"] == "frames" else "lab keys", r["n"], [dict(r, skipped=r["dropped"])])
        for r in found
    ]


ROWS: dict[str, Callable[..., list[Row]]] = {}


def controller_rows(args, tmp: Path) -> list[Row]:
    """The controller on frames at each size, and beside each (``--echo``, the default) the
    zero-work echo at the same size, interleaved: the transport's and the replayer's share."""
    rows = []
    for n in args.sizes:
        rows += [Row("frames", n)] + ([Row("echo", n)] if args.echo else [])
    for _ in range(args.repeat):
        for r in rows:
            echo = r.kind == "echo"
            r.runs.append(
                controller_alone(
                    tmp,
                    r.n,
                    True,
                    args.seconds,
                    args.rate,
                    args.warm,
                    echo=echo,
                    ckpt=args.checkpoint_interval,
                )
            )
            print(f"  {r.kind:<9} N={r.n:<5} {_brief(r.runs[-1])}", flush=True)
    return rows


def per_robot_rows(args, tmp: Path) -> list[Row]:
    """Today's per-robot keys and the frames at the same sizes, interleaved (for the ratio)."""
    rows = []
    for n in args.per_robot_sizes:
        rows += [Row("per-robot", n), Row("frames", n)]
    for _ in range(args.repeat):
        for r in rows:
            frames = r.kind == "frames"
            r.runs.append(controller_alone(tmp, r.n, frames, args.seconds, args.rate, args.warm))
            print(f"  {r.kind:<9} N={r.n:<5} {_brief(r.runs[-1])}", flush=True)
    return rows


ROWS.update({"controller": controller_rows, "per-robot": per_robot_rows, "lab": lab_rows})


def _brief(d: dict) -> str:
    return (
        f"p50 {_f(d['p50'])} p99 {_f(d['p99'])} max {_f(d['max'])} ms, skipped {d['skipped']}, "
        f"cpu {d['cpu_per_robot_s'] * 1e3:.3f} ms/robot-s"
        + (f", refused by the controller {d['refused']}" if d.get("refused") else "")
    )


def _ms(row: Row, key: str, scale: float = 1.0, fmt: str = "{:.2f}") -> str:
    m, sp = row.med(key), row.spread(key)
    if m is None or sp is None:
        return "n/a"
    if len(row.runs) == 1:
        return fmt.format(m * scale)
    return f"{fmt.format(m * scale)} [{fmt.format(sp[0] * scale)}..{fmt.format(sp[1] * scale)}]"


def table(rows: list[Row], rate: float, seconds: float) -> str:
    head = (
        f"{'path':<10} {'N':>5}  {'p50 ms':>16} {'p99 ms':>16} {'max ms':>16} "
        f"{'skipped':>8} {'of':>7}  {'cpu ms/robot-s':>16}  {'ctl p50/p99 ms':>16}"
    )
    lines = [
        f"frame-to-command at {rate:g} Hz, {seconds:g} s per run (median [min..max] of "
        f"{max(len(r.runs) for r in rows) if rows else 0} runs)",
        head,
        "-" * len(head),
    ]
    for r in rows:
        sk = r.med("skipped")
        lines.append(
            f"{r.kind:<10} {r.n:>5}  {_ms(r, 'p50'):>16} {_ms(r, 'p99'):>16} "
            f"{_ms(r, 'max'):>16} {_f(sk, '{:.0f}'):>8} {_f(r.med('sent'), '{:.0f}'):>7}  "
            f"{_ms(r, 'cpu_per_robot_s', 1e3, '{:.3f}'):>16}  "
            f"{_f(r.med('ctl_p50'))}/{_f(r.med('ctl_p99'))}"
        )
    # ratios: per-robot keys over frames at the same N
    by = {(r.kind, r.n): r for r in rows}
    for (kind, n), r in by.items():
        f = by.get(("frames", n))
        if kind != "per-robot" or f is None:
            continue
        ratios = []
        for key, what in (("cpu_per_robot_s", "CPU per robot-s"), ("p99", "p99")):
            a, b = r.med(key), f.med(key)
            if a is not None and b:
                ratios.append(f"{what} {a / b:.2f}x")
        lines.append(f"ratio per-robot keys / frames at N={n}: " + ", ".join(ratios))
    for (kind, n), r in by.items():
        e = by.get(("echo", n))
        if kind != "frames" or e is None:
            continue
        parts = []
        for key in ("p50", "p99"):
            a, b = r.med(key), e.med(key)
            if a is not None and b:
                parts.append(f"{key} {a:.2f} / {b:.2f} ms = {a / b:.2f}x ({a - b:+.2f} ms)")
        lines.append(f"controller / zero-work echo at N={n}: " + ", ".join(parts))
    big = by.get(("frames", 1000))
    if big is not None:
        ok = (big.med("skipped") or 0) == 0 and (big.med("p99") or 1e9) < 2.0
        lines.append(
            f"target N=1000 at {rate:g} Hz (no frame skipped, p99 < 2 ms): "
            f"{'met' if ok else 'NOT met'} (skipped {_f(big.med('skipped'), '{:.0f}')}, "
            f"p99 {_f(big.med('p99'))} ms)"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = parser(__doc__, "also write the rows as JSON")
    ap.add_argument("--seconds", type=float, default=None, help="measured s per run (default 60)")
    ap.add_argument("--quick", action="store_true", help="10 s per run, 2 s warm-up")
    ap.add_argument("--warm", type=float, default=None, help="warm-up s per run (default 3)")
    ap.add_argument("--rate", type=float, default=120.0, help="frames per second (default 120)")
    ap.add_argument("--rows", default="controller,per-robot", help=f"which rows: {', '.join(ROWS)}")
    ap.add_argument("--repeat", type=int, default=1, help="runs per row, interleaved (default 1)")
    for flag, default, what in (
        ("--sizes", "100,300,1000", "robots of the controller rows"),
        ("--per-robot-sizes", "10,25", "robots of the per-robot rows"),
        ("--lab-sizes", "1,10,30,100", "robots of the lab rows"),
        ("--lab-per-robot-sizes", "1,10", "robots of the lab rows on per-robot keys"),
    ):
        ap.add_argument(flag, type=counts, default=default, help=f"{what} (default {default})")
    ap.add_argument(
        "--lab-seconds", type=float, default=20.0, help="trajectory s per lab row (default 20)"
    )
    ap.add_argument(
        "--checkpoint-interval",
        type=float,
        default=None,
        help="the controller's checkpoint_interval s (default: the config's default)",
    )
    ap.add_argument(
        "--no-echo",
        dest="echo",
        action="store_false",
        help="no zero-work echo row beside each controller row (the baseline)",
    )
    ap.add_argument(
        "--no-driver-rt",
        dest="driver_rt",
        action="store_false",
        help="run the replayer at normal priority (default: SCHED_FIFO 10, below the "
        "controller's 20, when allowed; it sleeps between frames)",
    )
    a = ap.parse_args(argv)
    a.seconds = a.seconds if a.seconds is not None else (10.0 if a.quick else 60.0)
    a.warm = a.warm if a.warm is not None else (2.0 if a.quick else 3.0)
    kinds = [k for k in a.rows.split(",") if k]
    for k in kinds:
        if k not in ROWS:
            ap.error(f"unknown row kind {k!r}: one of {', '.join(ROWS)}")
    sys.setswitchinterval(5e-4)  # as the nodes: the answers' callback waits less for the GIL
    if a.driver_rt:
        _driver_realtime()
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="bench-fleet-") as d:
        for k in kinds:
            print(f"{k} rows:", flush=True)
            rows += ROWS[k](a, Path(d))
    print()
    print(table(rows, a.rate, a.seconds))
    write_json(a.json, [asdict(r) for r in rows])
    return 0


if __name__ == "__main__":
    threading.current_thread().name = "bench"
    sys.exit(main())
