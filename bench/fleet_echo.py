"""A zero-work stand-in for the controller on frames: the baseline of ``bench/fleet.py``.

``python bench/fleet_echo.py --config FILE --run-dir DIR`` opens the session the controller
would (its endpoint, its ``[realtime]`` scheduling, its GIL switch interval, its liveliness
token) and answers every PoseFrame on ``{prefix}/mocap/frame`` with one CommandFrame of every
robot of the config, all zero, naming the frame it answers: only the frame's header is read,
and the answer is the same bytes but for the header.  The replayer's frame-to-command latency
against it is what the transport and the replayer itself cost; the controller's row minus this
one is the controller's own share, measured in the same run on the same host.

Runs until SIGTERM or SIGINT.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import msgspec  # noqa: E402
import numpy as np  # noqa: E402

from adp_service.config import load_config  # noqa: E402
from adp_service.fleet import CommandFrameEncoder  # noqa: E402
from adp_service.frames import PoseFrameHead  # noqa: E402
from adp_service.keys import Keys  # noqa: E402

_head = msgspec.msgpack.Decoder(PoseFrameHead)  # the columns are skipped


def serve(cfg, run_dir: Path, stop: threading.Event) -> int:
    """Answer frames until ``stop``: the controller's session, a zero-work answer."""
    import zenoh

    from adp_service import realtime, transport

    sched = realtime.start(cfg, "controller", run_dir)
    keys = Keys(cfg.prefix)
    ids = [r.id for r in cfg.robots]
    z = np.zeros(len(ids))
    stops = [False] * len(ids)
    bridge = cfg.bridge.name
    session = transport.open_session(cfg, "controller")
    pub = session.declare_publisher(
        keys.bridge_cmd(bridge),
        priority=zenoh.Priority.REAL_TIME,
        express=True,
        congestion_control=zenoh.CongestionControl.DROP,
    )
    seq = [0]
    encode = CommandFrameEncoder()  # the controller's encoder, its caches included

    def answer(sample) -> None:
        try:
            h = _head.decode(sample.payload.to_bytes())
        except msgspec.MsgspecError:
            return
        seq[0] += 1
        pub.put(
            encode(bridge, seq[0], time.time(), h.frame, h.capture_time, ids, (z, z, z, z), stops)
        )

    sub = session.declare_subscriber(keys.pose_frame, answer)
    token = session.liveliness().declare_token(keys.alive("controller"))
    try:
        while not stop.wait(0.2):
            pass
    finally:
        token.undeclare()
        sub.undeclare()
        pub.undeclare()
        session.close()
        sched.finish()
    return 0


def main(argv=None) -> int:
    import signal

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--run-dir", required=True)
    a = ap.parse_args(argv)
    sys.setswitchinterval(5e-4)  # as every node (adp_service.runtime.run_cli)
    stop = threading.Event()
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, lambda *_: stop.set())
    run_dir = Path(a.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    return serve(load_config(a.config), run_dir, stop)


if __name__ == "__main__":
    sys.exit(main())
