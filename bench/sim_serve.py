"""The sim fleet's serve loop at the lab's timing: CPU per datagram of the live thread, against a
baseline tree measured in the same run.

Each measurement runs in a child process with ``PYTHONPATH`` set to one tree (this one, and
``--baseline``), the two interleaved ``--repeats`` times.  A child runs
:func:`sim_robot.fleet.serve_fleet` over N robot ends on N loopback sockets (as ``run_fleet``
starts it, with the mocap thread encoding one PoseFrame per capture, published nowhere, unless
``--no-mocap``), fed by a sender process shaped as the fleet bridge: every 1/120 s one signed
command per robot, sent ``--gap`` us apart (the bridge's pace; the sender spins between them),
its replies read by a thread waiting in ``select`` and reading the socket until empty.

Per run, over ``--seconds`` after a 1.5 s warm-up: the serve thread's CPU time per datagram
answered (``/proc/self/task/<tid>/schedstat``: on-CPU time, kernel time included), its
voluntary context switches per datagram (its sleeps: epoll waits that blocked, waits for the
interpreter lock), the mocap thread's CPU, and the frame latency the robot ends record (the
sender's frame start to each command's answer, ms, p50 / p99 over every robot), with the
replies the sender got back.  ``--fifo`` runs the child and the sender at SCHED_FIFO 20, as the
lab does.

Alone::

    python bench/sim_serve.py [--robots 100] [--repeats 3] [--seconds 8] [--baseline DIR]
"""

from __future__ import annotations

import json
import os
import select
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve()
TREE = HERE.parents[1]
RATE = 120.0  # frames per second, the mocap rate
WARMUP = 1.5  # s


def _schedstat(tid: int) -> tuple[float, int]:
    """(on-CPU s, voluntary context switches) of thread ``tid`` of this process."""
    with open(f"/proc/self/task/{tid}/schedstat") as f:
        cpu = int(f.read().split()[0]) * 1e-9
    vol = 0
    with open(f"/proc/self/task/{tid}/status") as f:
        for line in f:
            if line.startswith("voluntary_ctxt_switches"):
                vol = int(line.split()[1])
    return cpu, vol


def _child(n: int, seconds: float, gap_us: float, mocap: bool, fifo: bool) -> None:
    sys.setswitchinterval(5e-4)  # as every node sets it (adp_service.runtime)
    sys.path.insert(0, str(HERE.parent))
    from sim_fleet import _fleet

    import sim_robot.fleet as sf
    from adp_service.latency import LatencyStats
    from sim_robot.mocap import FrameMocapModel, run_frame_capture

    cfg, fleet, ends, physics, socks, keys = _fleet(n)
    halt = threading.Event()
    tids: dict[str, int] = {}

    def named(name, body, *args):
        def run():
            tids[name] = threading.get_native_id()
            body(*args)

        return threading.Thread(target=run, name=name)

    class _Nowhere:
        def put(self, payload):
            pass

    threads = [named("serve", sf.serve_fleet, ends, socks, physics, halt)]
    if mocap:
        model = FrameMocapModel(cfg.sim, n)
        threads.append(
            named(
                "mocap",
                run_frame_capture,
                fleet.ids,
                fleet.true_poses,
                model,
                _Nowhere(),
                cfg.sim.mocap_rate_hz,
                halt,
            )
        )
    if fifo:  # this thread's policy: the threads started here and the sender inherit it
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
    spec = {
        "ids": fleet.ids,
        "keys": [k.hex() for k in keys],
        "ports": [s.getsockname()[1] for s in socks],
        "seconds": WARMUP + seconds + 0.5,
        "gap_us": gap_us,
    }
    sender = subprocess.Popen(
        [sys.executable, str(HERE), "--sender"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    for t in threads:
        t.start()
    sender.stdin.write(json.dumps(spec))
    sender.stdin.close()
    time.sleep(WARMUP)
    for e in ends:
        e.gate.latency = LatencyStats(capacity=4096)
    a0 = sum(e.gate.accepted for e in ends)
    t0 = physics.ticks
    s0 = {k: _schedstat(v) for k, v in tids.items()}
    w0 = time.monotonic()
    time.sleep(seconds)
    s1 = {k: _schedstat(v) for k, v in tids.items()}
    w1 = time.monotonic()
    a1 = sum(e.gate.accepted for e in ends)
    t1 = physics.ticks
    sender.wait(timeout=seconds + 60)
    halt.set()
    for t in threads:
        t.join(timeout=5)
    got = json.loads(sender.stdout.read())
    lat = LatencyStats.pooled([e.gate.latency for e in ends]).summary()
    dgrams = a1 - a0
    serve_cpu, serve_vol = (s1["serve"][j] - s0["serve"][j] for j in (0, 1))
    out = {
        "serve_us": serve_cpu / max(1, dgrams) * 1e6,
        "serve_cores": serve_cpu / (w1 - w0),
        "sleeps_per_dgram": serve_vol / max(1, dgrams),
        "dgrams_per_s": dgrams / (w1 - w0),
        "ticks_per_s": (t1 - t0) / (w1 - w0),
        "p50_ms": lat.get("p50"),
        "p99_ms": lat.get("p99"),
        "reply_frac": got["replies"] / max(1, got["sent"]),
        "rejected": sum(sum(e.gate.rejected.values()) for e in ends),
    }
    print(
        dict(sum((e.gate.rejected for e in ends), start=__import__("collections").Counter())),
        file=sys.stderr,
    )
    if mocap:
        out["mocap_cores"] = (s1["mocap"][0] - s0["mocap"][0]) / (w1 - w0)
    print(json.dumps(out))


def _sender() -> None:
    """The bridge's side: every 1/120 s one signed command per robot, ``gap_us`` apart (the
    frame's commands signed first), the replies read by a thread (select, then until empty)."""
    from robot_bridge.links.udp.codec import Command, encode_command

    spec = json.loads(sys.stdin.read())
    keys = [bytes.fromhex(k) for k in spec["keys"]]
    gap = spec["gap_us"] * 1e-6
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    tx.bind(("127.0.0.1", 0))
    tx.setblocking(False)
    addrs = [("127.0.0.1", p) for p in spec["ports"]]
    sent = 0
    replies = [0]
    done = threading.Event()

    def read() -> None:
        while not done.is_set():
            if select.select([tx], [], [], 0.05)[0]:
                while True:
                    try:
                        tx.recv(2048)
                    except BlockingIOError:
                        break
                    replies[0] += 1

    reader = threading.Thread(target=read)
    reader.start()
    seq = time.time_ns()
    period = 1.0 / RATE
    nxt = time.monotonic()
    end = nxt + spec["seconds"]
    pc = time.perf_counter
    while time.monotonic() < end:
        now = time.time()
        seq += 1
        frames = [
            encode_command(Command(rid, seq, now, now, 2.0, 2.4), key)
            for rid, key in zip(spec["ids"], keys)
        ]
        t = pc()
        for j, (data, addr) in enumerate(zip(frames, addrs)):
            while pc() < t + j * gap:
                pass
            tx.sendto(data, addr)
            sent += 1
        nxt += period
        time.sleep(max(0.0, nxt - time.monotonic()))
    time.sleep(0.1)
    done.set()
    reader.join()
    print(json.dumps({"sent": sent, "replies": replies[0]}))


def _run_child(tree: str, a) -> dict:
    from benchkit import run_in_tree

    return run_in_tree(HERE, tree, [json.dumps(vars(a))], a.seconds + 120)


def main() -> None:
    sys.path.insert(0, str(TREE / "bench"))
    from benchkit import parser, write_json

    ap = parser(__doc__)
    ap.add_argument("--robots", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--gap", type=float, default=20.0, help="us between a frame's datagrams")
    ap.add_argument("--no-mocap", action="store_true", help="without the mocap thread")
    ap.add_argument("--fifo", action="store_true", help="at SCHED_FIFO 20, as the lab's nodes")
    ap.add_argument("--baseline", default="/work/main", help="the tree to compare against")
    ap.add_argument("--tree", default=str(TREE), help="the tree measured against the baseline")
    a = ap.parse_args()
    runs: dict[str, list[dict]] = {"baseline": [], "this": []}
    for _ in range(a.repeats):
        runs["baseline"].append(_run_child(a.baseline, a))
        runs["this"].append(_run_child(a.tree, a))
    keys = list(runs["this"][0])
    print(f"sim serve loop, N = {a.robots}, gap {a.gap:g} us, {a.repeats} interleaved runs each")
    print("median [min-max] of each tree's runs; ratio: median of the paired runs' ratios")
    print(f"{'figure':<17}{'baseline':>22}{'this tree':>22}{'ratio':>7}")
    med = {}
    for k in keys:
        cells = []
        for w in ("baseline", "this"):
            xs = sorted(r[k] for r in runs[w] if r.get(k) is not None)
            m = statistics.median(xs) if xs else None
            med.setdefault(w, {})[k] = m
            cells.append(f"{m:.4g} [{xs[0]:.3g}-{xs[-1]:.3g}]" if xs else "-")
        pairs = [
            t[k] / b[k] for b, t in zip(runs["baseline"], runs["this"]) if b.get(k) and t.get(k)
        ]
        r = f"{statistics.median(pairs):.2f}" if pairs else "-"
        print(f"{k:<17}{cells[0]:>22}{cells[1]:>22}{r:>7}")
    write_json(a.json, {"args": vars(a), "runs": runs, "median": med})


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        o = json.loads(sys.argv[2])
        _child(o["robots"], o["seconds"], o["gap"], not o["no_mocap"], o["fifo"])
    elif len(sys.argv) > 1 and sys.argv[1] == "--sender":
        _sender()
    else:
        main()
