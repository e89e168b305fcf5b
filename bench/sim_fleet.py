"""The sim fleet's own cost at N robots: us per datagram answered, us per physics tick, and the
fleet's link and physics threads live, against a baseline tree measured in the same run.

Each measurement runs in a child process with ``PYTHONPATH`` set to one tree (this one, and
``--baseline``, main's by default), the two interleaved ``--repeats`` times so that drift in the
machine's load hits both:

* **answer**: N robot ends (:class:`~robot_bridge.links.udp.robot.RobotEnd` in front of a
  :class:`~sim_robot.fleet.FleetRobots`, ``sim`` defaults) on N real loopback UDP sockets; each
  round one signed command per robot is queued on its socket (untimed), then each socket's
  datagram is read and answered as the fleet's link thread does on an epoll wake-up (read,
  verify, drive the base, sign and send the reply, feed the watchdog): us per datagram, median
  over the rounds and its 10-90 % spread;
* **tick**: one physics tick of the N robots (watchdogs judged, every robot stepped), us;
  each after a command to one robot (its wheels changed: the terms of every robot's step
  recomputed, as in a live fleet, where some 24 commands arrive between two ticks);

Both are the thread's CPU time (``time.thread_time``), not the wall clock: on a shared host
the other processes' time slices stay out of them.
* **live**: the fleet's threads as ``run_fleet`` starts them (physics and links, and a mocap
  thread encoding one PoseFrame per capture, published nowhere) for ``--live`` s, fed by a
  sender process at 120 Hz per robot: the child's CPU (cores, sender excluded), its physics
  ticks late (the fraction of 500 Hz deadlines missed) and the replies the sender got back;
  ``--fifo`` runs it at SCHED_FIFO 20 as the lab does (on a shared host, without it the figures
  are mostly the other processes' load).

Alone::

    python bench/sim_fleet.py [--robots 100] [--repeats 2] [--live 8] [--fifo] [--baseline DIR]
"""

from __future__ import annotations

import json
import os
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve()
TREE = HERE.parents[1]
RATE = 120.0  # commands per second per robot, the mocap rate


def _fleet(n: int):
    """A fleet of ``n`` simulated udp robots and their ends, on fresh loopback sockets."""
    from adp_service.config import decode_config
    from adp_service.runtime import Counters, EventLog, RejectLog
    from robot_bridge.links.udp.robot import RobotEnd
    from sim_robot.fleet import FleetPhysics, FleetRobots

    text = '[fleet]\nframes = "on"\n'
    for i in range(n):
        text += (
            f'[[robots]]\nid = "bot{i + 1:03d}"\noffset = [{3.0 * (i % 10)}, {3.0 * (i // 10)}]\n'
            f'link = {{ kind = "udp", host = "127.0.0.1", port = {40000 + i} }}\n'
        )
    cfg = decode_config(text)
    fleet = FleetRobots(cfg, cfg.robots)
    log = EventLog(None, "sim", echo=False)
    counters = Counters()
    rejects = RejectLog(log, counters)
    keys = [os.urandom(32) for _ in cfg.robots]
    ends = [
        RobotEnd(
            r.id,
            k,
            cfg.sim.cmd_timeout,
            v,
            f"udp/{i}",
            log,
            counters,
            rejects,
            cfg.sim.frame_window,
        )
        for i, (r, k, v) in enumerate(zip(cfg.robots, keys, fleet.views))
    ]
    physics = FleetPhysics(fleet, cfg.sim.physics_rate_hz, ends)
    socks = []
    for _ in ends:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        socks.append(s)
    return cfg, fleet, ends, physics, socks, keys


def _drain(sock: socket.socket) -> int:
    """Read a non-blocking socket until empty; how many datagrams it held."""
    n = 0
    while True:
        try:
            sock.recv(2048)
        except BlockingIOError:
            return n
        n += 1


def _spread(name: str, xs: list[float]) -> dict:
    """``{name}_us`` (the median of ``xs``), ``{name}_p10`` and ``{name}_p90``."""
    xs = sorted(xs)
    at = [xs[min(len(xs) - 1, int(q * len(xs)))] for q in (0.1, 0.9)]
    return {f"{name}_us": statistics.median(xs), f"{name}_p10": at[0], f"{name}_p90": at[1]}


def _answer_bench(n: int, rounds: int) -> dict:
    """us per datagram answered, on queued datagrams."""
    import sim_robot.fleet as sf
    from robot_bridge.links.udp.codec import Command, encode_command
    from robot_bridge.links.udp.robot import recv_datagram

    cfg, fleet, ends, physics, socks, keys = _fleet(n)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    tx.bind(("127.0.0.1", 0))
    tx.setblocking(False)
    addrs = [s.getsockname() for s in socks]
    if hasattr(sf._Answer, "handler"):  # this tree: the fleet's own per-robot answers
        handlers = [
            sf._Answer(fleet, physics).handler(i, e, s) for i, (e, s) in enumerate(zip(ends, socks))
        ]

        def serve(i, end, sock):
            data, addr = sock.recvfrom(2048)
            handlers[i](data, addr)
    else:  # the baseline's _Answer, as its serve_fleet calls it
        fast = sf._Answer(fleet, physics)

        def serve(i, end, sock):
            fast(i, end, sock, *recv_datagram(sock))

    seq = 1000
    per = []
    for _ in range(rounds):
        seq += 1
        now = time.time()
        for i, end in enumerate(ends):
            cmd = Command(end.id, seq, now, now - 0.005, 2.0 + 0.01 * i, 2.5, False, False)
            tx.sendto(encode_command(cmd, keys[i]), addrs[i])
        t0 = time.thread_time()
        for i, end in enumerate(ends):
            serve(i, end, socks[i])
        per.append((time.thread_time() - t0) / n * 1e6)
        _drain(tx)
    accepted = sum(e.gate.accepted for e in ends)
    if accepted != n * rounds:
        raise SystemExit(f"answer bench: {accepted} of {n * rounds} frames accepted")
    return _spread("answer", per)


def _tick_bench(n: int, ticks: int) -> dict:
    """us per physics tick (watchdogs judged, every robot stepped)."""
    cfg, fleet, ends, physics, socks, keys = _fleet(n)
    for i in range(n):
        fleet.base.set_wheels(i, 2.0 + 0.01 * i, 2.5)
        physics.arrived(i, time.monotonic())
    has_tick = hasattr(physics, "tick")
    per = []
    physics.start()
    for j in range(ticks):
        fleet.base.set_wheels(j % n, 2.0 + 0.001 * j, 2.5)
        now = max(time.monotonic(), physics.next_t)
        t0 = time.thread_time()
        if has_tick:
            physics.tick(now)
        else:  # the baseline: the body of FleetPhysics.run
            k, n_ = 1, 1
            stalled = physics.check_watchdogs(now, k)
            with fleet.lock:
                for _ in range(n_):
                    fleet.base.step(physics.period)
                fleet.step_mono = physics.stands_for(k)
            physics._seen = physics.last_valid.copy()
            physics.advance(k)
            del stalled
        per.append((time.thread_time() - t0) * 1e6)
    return _spread("tick", per)


def _live_bench(n: int, seconds: float, fifo: bool = False) -> dict:
    """The fleet's threads for ``seconds`` under a sender process at :data:`RATE` per robot; with
    ``fifo``, both at SCHED_FIFO 20, as the lab runs its nodes (every thread sleeps between its
    frames or ticks: none spins)."""
    import sim_robot.fleet as sf
    from sim_robot.mocap import FrameMocapModel, run_frame_capture

    cfg, fleet, ends, physics, socks, keys = _fleet(n)
    halt = threading.Event()

    class _Nowhere:
        def put(self, payload):
            pass

    model = FrameMocapModel(cfg.sim, n)
    threads = [
        threading.Thread(
            target=run_frame_capture,
            args=(fleet.ids, fleet.true_poses, model, _Nowhere(), cfg.sim.mocap_rate_hz, halt),
        )
    ]
    if hasattr(sf, "serve_fleet"):
        threads.append(threading.Thread(target=sf.serve_fleet, args=(ends, socks, physics, halt)))
    else:
        threads.append(threading.Thread(target=physics.run, args=(halt,)))
        threads.append(threading.Thread(target=sf.serve_ends, args=(ends, socks, physics, halt)))
    spec = {
        "ids": fleet.ids,
        "keys": [k.hex() for k in keys],
        "ports": [s.getsockname()[1] for s in socks],
        "seconds": seconds,
    }
    if fifo:  # this thread's policy: the threads started here and the sender inherit it
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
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
    time.sleep(1.0)  # warm-up: the sender starting, the first frames
    ticks0, late0 = physics.ticks, physics.late_ticks
    physics.max_late_ms = 0.0  # the start-up's own lateness not counted
    c0, w0 = time.process_time(), time.monotonic()
    sender.wait(timeout=seconds + 60)
    c1, w1 = time.process_time(), time.monotonic()
    ticks, late = physics.ticks - ticks0, physics.late_ticks - late0
    halt.set()
    for t in threads:
        t.join(timeout=5)
    got = json.loads(sender.stdout.read())
    return {
        "live_cpu": (c1 - c0) / (w1 - w0),
        "late_frac": late / max(1, ticks),
        "max_late_ms": physics.max_late_ms,
        "sent": got["sent"],
        "replies": got["replies"],
    }


def _sender() -> None:
    """The bridge's side for :func:`_live_bench`: one signed command per robot at 120 Hz."""
    from robot_bridge.links.udp.codec import Command, encode_command

    spec = json.loads(sys.stdin.read())
    keys = [bytes.fromhex(k) for k in spec["keys"]]
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    tx.bind(("127.0.0.1", 0))
    tx.setblocking(False)
    addrs = [("127.0.0.1", p) for p in spec["ports"]]
    sent = replies = 0
    seq = time.time_ns()
    period = 1.0 / RATE
    nxt = time.monotonic()
    end = nxt + 1.0 + spec["seconds"]
    while time.monotonic() < end:
        now = time.time()
        seq += 1
        for rid, key, addr in zip(spec["ids"], keys, addrs):
            tx.sendto(encode_command(Command(rid, seq, now, now - 0.003, 2.0, 2.4), key), addr)
            sent += 1
        nxt += period
        replies += _drain(tx)
        time.sleep(max(0.0, nxt - time.monotonic()))
    time.sleep(0.1)
    replies += _drain(tx)
    print(json.dumps({"sent": sent, "replies": replies}))


def _child(n: int, live: float, fifo: bool) -> None:
    sys.setswitchinterval(5e-4)  # as every node sets it (adp_service.runtime)
    out = {**_answer_bench(n, 200), **_tick_bench(n, 3000)}
    if live > 0:
        out.update(_live_bench(n, live, fifo))
    print(json.dumps(out))


def _run_child(tree: str, n: int, live: float, fifo: bool) -> dict:
    from benchkit import run_in_tree

    args = [str(n), str(live), "fifo" if fifo else "other"]
    return run_in_tree(HERE, tree, args, live + 300)


def main() -> None:
    sys.path.insert(0, str(TREE / "bench"))
    from benchkit import parser, write_json

    ap = parser(__doc__)
    ap.add_argument("--robots", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--live", type=float, default=8.0, help="seconds of the live run (0: none)")
    ap.add_argument("--baseline", default="/work/main", help="the tree to compare against")
    ap.add_argument(
        "--fifo", action="store_true", help="the live run at SCHED_FIFO 20, as the lab's nodes"
    )
    a = ap.parse_args()
    runs: dict[str, list[dict]] = {"baseline": [], "this": []}
    for _ in range(a.repeats):
        runs["baseline"].append(_run_child(a.baseline, a.robots, a.live, a.fifo))
        runs["this"].append(_run_child(str(TREE), a.robots, a.live, a.fifo))
    keys = list(runs["this"][0])
    med = {w: {k: statistics.median(r[k] for r in rs) for k in keys} for w, rs in runs.items()}
    print(f"sim fleet, N = {a.robots}, {a.repeats} interleaved runs each (medians)")
    print(f"{'figure':<14}{'baseline':>12}{'this tree':>12}{'ratio':>8}")
    for k in keys:
        b, t = med["baseline"][k], med["this"][k]
        r = f"{t / b:.2f}" if b else "-"
        print(f"{k:<14}{b:>12.4g}{t:>12.4g}{r:>8}")
    write_json(a.json, {"robots": a.robots, "runs": runs, "median": med})


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        _child(int(sys.argv[2]), float(sys.argv[3]), sys.argv[4] == "fifo")
    elif len(sys.argv) > 1 and sys.argv[1] == "--sender":
        _sender()
    else:
        main()
