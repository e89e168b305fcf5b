"""A motion-capture relay for the fleet tests, as a process of its own: every PoseFrame on
``--src`` is put on ``--dst``, robot ``--absent`` left out of every frame and robot ``--lost``
sent invalid (its body lost) from a SIGUSR1 to a SIGUSR2.

It runs on the frame path between the sim and the controller, so it is scheduled as the lab's
nodes are (SCHED_FIFO 20 when allowed, as ``[realtime]`` does): a test process at normal
priority on a busy host would stall the frames of every robot.  Stopped by SIGTERM.

    python -m tests.integration.frame_relay --connect tcp/127.0.0.1:7447 ... \\
        --src truth/mocap/frame --dst fleet/mocap/frame --absent bot012 --lost bot005
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time

from adp_service.messages import SCHEMA_VERSION, PoseFrame, decode_as, encode

from .labkit import open_peer


def relay_frame(f: PoseFrame, absent: str, lost: str | None) -> PoseFrame:
    """``f`` without robot ``absent``, robot ``lost`` (if given) marked invalid."""
    keep = [i for i, r in enumerate(f.ids) if r != absent]
    return PoseFrame(
        schema=SCHEMA_VERSION,
        robot="relay",
        seq=f.seq,
        stamp=time.time(),
        frame=f.frame,
        capture_time=f.capture_time,
        ids=[f.ids[i] for i in keep],
        x=[f.x[i] for i in keep],
        y=[f.y[i] for i in keep],
        theta=[f.theta[i] for i in keep],
        valid=[f.valid[i] and f.ids[i] != lost for i in keep],
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--connect", nargs="+", required=True)
    ap.add_argument("--src", required=True)
    ap.add_argument("--dst", required=True)
    ap.add_argument("--absent", required=True)
    ap.add_argument("--lost", required=True)
    a = ap.parse_args(argv)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))  # threads started later too
    except (PermissionError, AttributeError, OSError):
        pass
    sys.setswitchinterval(5e-4)
    stop = threading.Event()
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, lambda *_: stop.set())
    lost = {"on": False}

    def control(signum, frame):
        lost["on"] = signum == signal.SIGUSR1
        print(f"relay: {'lose' if lost['on'] else 'find'} at {time.time():.6f}", flush=True)

    signal.signal(signal.SIGUSR1, control)
    signal.signal(signal.SIGUSR2, control)
    session = open_peer(a.connect, retry_ms=100)
    try:
        pub = session.declare_publisher(a.dst)

        def on_frame(sample):
            f = decode_as(PoseFrame, sample.payload.to_bytes())
            pub.put(encode(relay_frame(f, a.absent, a.lost if lost["on"] else None)))

        session.declare_subscriber(a.src, on_frame)
        print("relay: up", flush=True)
        while not stop.wait(0.1):
            pass
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
