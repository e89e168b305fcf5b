"""The fleet bridge with its own threads, in process: how long a CommandFrame's batch takes to
go out while replies come back, and the process's CPU per frame.

:mod:`bench.bridge_fleet` times each step on one thread; here the steps run as in the bridge
node: an intake thread calls :meth:`~robot_bridge.fleet.FleetBridge.take_frame` at ``--hz``
(the Zenoh callback's part), :meth:`~robot_bridge.fleet.FleetBridge.send_loop` and
:meth:`~robot_bridge.fleet.FleetBridge.service` run on their own threads, and N robots answer
every command from a child process (signed replies, loopback), so the sender and the reply
drain share the GIL as they do in a lab.  Printed, as JSON on one line:

* ``batch_wall_us`` (median, p90) and ``batch_cpu_us`` (median): a 100-entry batch's
  :meth:`~robot_bridge.fleet.FleetBridge.send_batch`, wall and the sender thread's CPU; the gap
  is time the sender waited (for the GIL, or the CPU);
* ``cpu_us_per_frame``: the bridge process's user + system time per CommandFrame (all its
  threads, the intake's frame encoding included);
* ``p50_ms``/``p99_ms``: a frame's hand-over to the intake to the end of its batch.

The code under test is whatever ``PYTHONPATH`` points at; run from a folder without a
``robot_bridge`` and alternate two trees::

    cd /tmp && PYTHONPATH=<tree> python <tree>/bench/bridge_threads.py --seconds 4
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import selectors
import socket
import statistics
import threading
import time

KEY = b"k" * 32


def _answer(ports_fd: int, n: int) -> None:
    """The robots (in the child): every command answered with a signed reply."""
    from robot_bridge.links.udp.codec import Reply, decode_command, encode_reply

    sel = selectors.DefaultSelector()
    socks = []
    for i in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ, f"bot{i + 1:03d}")
        socks.append(s)
    os.write(ports_fd, json.dumps([s.getsockname()[1] for s in socks]).encode() + b"\n")
    while True:
        for key, _ in sel.select(1.0):
            s, rid = key.fileobj, key.data
            while True:
                try:
                    data, addr = s.recvfrom(2048)  # type: ignore[union-attr]
                except BlockingIOError:
                    break
                cmd = decode_command(data, KEY, rid)
                rep = Reply(rid, cmd.seq, time.time(), 0.1, 0.2, 0.3, 1.0, 2.0)
                s.sendto(encode_reply(rep, KEY), addr)  # type: ignore[union-attr]


def main(n: int, seconds: float, hz: float) -> dict:
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        os.close(r)
        try:
            _answer(w, n)
        finally:
            os._exit(0)
    os.close(w)
    ports = json.loads(os.fdopen(r).readline())

    from adp_service.config import BridgeConfig, RobotConfig, UdpLinkConfig
    from adp_service.messages import SCHEMA_VERSION, CommandFrame, encode
    from adp_service.runtime import Counters, EventLog, RejectLog
    from robot_bridge.channel import RobotChannel
    from robot_bridge.fleet import FleetBridge
    from robot_bridge.links.udp.host import SharedSocket, UdpLink

    class _Pub:
        def put(self, data) -> None:
            pass

    log = EventLog(None, "bridge", echo=False)
    counters = Counters()
    rejects = RejectLog(log, counters)
    bridge = BridgeConfig()
    shared = SharedSocket(rejects)
    chans = []
    for i, port in enumerate(ports):
        rid = f"bot{i + 1:03d}"
        robot = RobotConfig(id=rid, link=UdpLinkConfig(host="127.0.0.1", port=port))
        link = UdpLink(robot, KEY, bridge.reply_timeout, rejects, shared)
        chans.append(
            RobotChannel(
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
        )
    fb = FleetBridge(
        "bridge", "b/bridges/bridge/cmd", chans, shared, counters, rejects, log,
        bridge.cmd_timeout, bridge.stats_rate_hz,
    )  # fmt: skip
    ids = [c.id for c in chans]
    arrived: dict[float, float] = {}  # pose_time -> monotonic hand-over to the intake
    lat: list[float] = []
    walls: list[float] = []
    cpus: list[float] = []
    send_batch = fb.send_batch

    def timed(go) -> None:
        w0, c0 = time.monotonic(), time.thread_time()
        send_batch(go)
        if len(go) == n:
            walls.append(time.monotonic() - w0)
            cpus.append(time.thread_time() - c0)
        if go:
            a = arrived.pop(go[0][1].pose_time, None)
            if a is not None:
                lat.append(time.monotonic() - a)

    fb.send_batch = timed  # type: ignore[method-assign]
    stopping = threading.Event()
    sender = threading.Thread(target=fb.send_loop)
    service = threading.Thread(target=fb.service, args=(stopping,))
    sender.start()
    service.start()
    frames, period = 0, 1.0 / hz
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    nxt = time.monotonic()
    end = nxt + seconds
    while time.monotonic() < end:
        nxt += period
        if (d := nxt - time.monotonic()) > 0:
            time.sleep(d)
        frames += 1
        now = time.time()
        pose_time = now - 0.002 + frames * 1e-9  # unique: the batch's key back to its frame
        payload = encode(
            CommandFrame(
                schema=SCHEMA_VERSION, robot="bridge", seq=frames, stamp=now,
                pose_frame=frames, pose_time=pose_time, ids=ids,
                w_left=[2.0 + 0.001 * j for j in range(n)], w_right=[2.5] * n,
                v=[0.07] * n, w=[0.0] * n, stop=[False] * n,
            )
        )  # fmt: skip
        arrived[pose_time] = time.monotonic()
        fb.take_frame(payload)
    ru1 = resource.getrusage(resource.RUSAGE_SELF)
    stopping.set()
    fb.close()
    sender.join()
    service.join()
    os.kill(pid, 9)
    os.waitpid(pid, 0)
    shared.close()
    cpu = ru1.ru_utime + ru1.ru_stime - ru0.ru_utime - ru0.ru_stime
    lat.sort()
    walls.sort()
    return {
        "frames": frames,
        "cpu_us_per_frame": round(cpu / frames * 1e6, 1),
        "batch_wall_us": round(statistics.median(walls) * 1e6, 1),
        "batch_wall_p90_us": round(walls[int(len(walls) * 0.9)] * 1e6, 1),
        "batch_cpu_us": round(statistics.median(cpus) * 1e6, 1),
        "p50_ms": round(lat[len(lat) // 2] * 1e3, 3),
        "p99_ms": round(lat[int(len(lat) * 0.99)] * 1e3, 3),
        "sent": sum(c.link.meter.sent for c in chans),
        "acked": sum(c.link.meter.acked for c in chans),
        "dropped_unsent": fb.summary()["dropped_unsent"],
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=100, help="robots")
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--hz", type=float, default=120.0, help="CommandFrames per second")
    args = ap.parse_args()
    print(json.dumps(main(args.n, args.seconds, args.hz)))
