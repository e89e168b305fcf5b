"""The fleet bridge's own cost, in process: µs per CommandFrame of N robots over a real socket.

A :class:`~robot_bridge.fleet.FleetBridge` of N ``udp`` robots on one
:class:`~robot_bridge.links.udp.host.SharedSocket` (real :class:`UdpLink` and
:class:`RobotChannel` objects, loopback), the robots' ends plain bound sockets that answer each
command with a signed reply.  Timed, each ``--repeats`` times (median and spread, in µs of the
bench thread's CPU time, so that other processes on a loaded host count less than in wall time):

* ``take``: :meth:`FleetBridge.take_frame` on a recorded CommandFrame payload (decode, checks,
  fence, admit, hand-over to the sender);
* ``send``: :meth:`FleetBridge.send_batch` of N targets (limits, encode, sign, sendto);
* ``drain``: :meth:`SharedSocket.drain` of the N replies queued (recvmsg, verify, decode, RTT);
* ``tick``: :meth:`FleetBridge.tick` (timers of N channels at 200 Hz, and the LinkStats due:
  one robot's every 20 ms, as the budget spreads them).

Run it with main's code and with this tree, interleaved, and compare: the code under test is
whatever ``PYTHONPATH`` points at (this script puts no tree on the path, unlike the benches that
use ``benchkit``; run it from a folder that holds no ``robot_bridge``)::

    PYTHONPATH=/work/main python bench/bridge_fleet.py --n 100
    PYTHONPATH=$PWD      python bench/bridge_fleet.py --n 100
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import time

from adp_service.config import BridgeConfig, RobotConfig, UdpLinkConfig
from adp_service.messages import SCHEMA_VERSION, CommandFrame, encode
from adp_service.runtime import Counters, EventLog, RejectLog
from robot_bridge.channel import RobotChannel
from robot_bridge.fleet import FleetBridge
from robot_bridge.links.udp.codec import Reply, decode_command, encode_reply
from robot_bridge.links.udp.host import SharedSocket, UdpLink

KEY = b"k" * 32
FRAME_KEY = "b/bridges/bridge/cmd"


class _Pub:
    def put(self, data) -> None:
        pass


def build(n: int):
    """A fleet bridge of ``n`` udp robots, and the robots' ends (bound sockets)."""
    log = EventLog(None, "bridge", echo=False)
    counters = Counters()
    rejects = RejectLog(log, counters)
    bridge = BridgeConfig(send_rate_hz=10000.0, keepalive_hz=0.1)
    shared = SharedSocket(rejects)
    ends, chans = [], []
    for i in range(n):
        end = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        end.bind(("127.0.0.1", 0))
        end.setblocking(False)
        port = end.getsockname()[1]
        rid = f"bot{i + 1:03d}"
        robot = RobotConfig(id=rid, link=UdpLinkConfig(host="127.0.0.1", port=port))
        link = UdpLink(robot, KEY, bridge.reply_timeout, rejects, shared)
        ch = RobotChannel(
            bridge,
            robot,
            link,
            f"b/robots/{rid}/wheels/cmd",
            f"b/robots/{rid}/link",
            log,
            counters,
            rejects,
            _Pub(),
        )
        ends.append((end, rid))
        chans.append(ch)
    fb = FleetBridge(
        "bridge", FRAME_KEY, chans, shared, counters, rejects, log, 30.0, bridge.stats_rate_hz
    )
    return fb, chans, ends, shared


def frame_payload(ids: list[str], seq: int) -> bytes:
    n = len(ids)
    now = time.time()
    return encode(
        CommandFrame(
            schema=SCHEMA_VERSION,
            robot="bridge",
            seq=seq,
            stamp=now,
            pose_frame=seq,
            pose_time=now - 0.002,
            ids=list(ids),
            w_left=[2.0 + 0.001 * k for k in range(n)],
            w_right=[2.5 + 0.001 * k for k in range(n)],
            v=[0.07] * n,
            w=[0.0] * n,
            stop=[False] * n,
        )
    )


def answer(ends) -> int:
    """Every robot end reads its commands and answers the newest with a signed reply."""
    n = 0
    for end, rid in ends:
        last = None
        while True:
            try:
                data, addr = end.recvfrom(2048)
            except BlockingIOError:
                break
            last = (decode_command(data, KEY, rid), addr)
        if last is not None:
            cmd, addr = last
            rep = Reply(rid, cmd.seq, time.time(), 0.1, 0.2, 0.3, 1.0, 2.0)
            end.sendto(encode_reply(rep, KEY), addr)
            n += 1
    return n


def summarize(xs: list[float]) -> dict:
    q = statistics.quantiles(xs, n=20)
    return {"median_us": statistics.median(xs), "p5_us": q[0], "p95_us": q[-1], "n": len(xs)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    ap.add_argument("--n", type=int, default=100, help="robots")
    ap.add_argument("--repeats", type=int, default=400)
    args = ap.parse_args()
    fb, chans, ends, shared = build(args.n)
    ids = [ch.id for ch in chans]
    t_take, t_send, t_drain, t_tick = [], [], [], []
    clock = time.thread_time  # CPU time: what other processes take of the host is left out
    for r in range(args.repeats + 20):
        payload = frame_payload(ids, r + 1)
        t0 = clock()
        fb.take_frame(payload)
        t1 = clock()
        with fb._cond:
            batch, fb._pending = fb._pending, {}
        go = [(i, t) for i, (t, _) in batch.items()]
        t2 = clock()
        fb.send_batch(go)
        t3 = clock()
        time.sleep(0.0005)
        answer(ends)
        time.sleep(0.0005)
        t4 = clock()
        got = shared.drain()
        t5 = clock()
        now = time.monotonic()
        t6 = clock()
        fb.tick(now)
        t7 = clock()
        if r >= 20:  # warm-up left out
            t_take.append((t1 - t0) * 1e6)
            t_send.append((t3 - t2) * 1e6)
            t_drain.append((t5 - t4) * 1e6)
            t_tick.append((t7 - t6) * 1e6)
        assert got == args.n, f"{got} replies drained, expected {args.n}"
    acked = sum(ch.link.meter.acked for ch in chans)
    rows = {
        "take": summarize(t_take),
        "send": summarize(t_send),
        "drain": summarize(t_drain),
        "tick": summarize(t_tick),
    }
    print(f"fleet bridge, {args.n} udp robots, {args.repeats} frames; {acked} replies acked")
    print(f"{'step':<6} {'median us':>10} {'p5':>9} {'p95':>9} {'us/robot':>9}")
    for k, s in rows.items():
        print(
            f"{k:<6} {s['median_us']:10.1f} {s['p5_us']:9.1f} {s['p95_us']:9.1f} "
            f"{s['median_us'] / args.n:9.2f}"
        )
    total = sum(s["median_us"] for s in rows.values())
    print(f"total  {total:10.1f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"n": args.n, "rows": rows, "total_us": total}, f, indent=2)
    print(f"code under test: {FleetBridge.__module__} from {__import__('robot_bridge').__file__}")
    shared.close()
    for end, _ in ends:
        end.close()


if __name__ == "__main__":
    main()
