"""A plain-TCP Zenoh router for tests on loopback: ``python -m tests.integration.plain_router
LISTEN [CONNECT ...]``.

It listens on ``LISTEN`` (``tcp/127.0.0.1:PORT``) and connects to every ``CONNECT`` endpoint
(another router: two of them make the two hosts of a lab), multicast scouting off, until
SIGTERM or SIGINT; it prints ``listening`` once open.  No TLS and no access list: the secure
routers of ``deploy/zenoh`` are tested in ``test_zenoh_security.py``; here only the topology
matters.
"""

from __future__ import annotations

import json
import signal
import sys
import threading


def main(argv: list[str]) -> int:
    import zenoh

    listen, connect = argv[0], argv[1:]
    conf = {
        "mode": "router",
        "scouting": {"multicast": {"enabled": False}},
        "listen": {"endpoints": [listen]},
        "connect": {
            "endpoints": connect,
            "retry": {"period_init_ms": 100, "period_max_ms": 200, "period_increase_factor": 1.5},
        },
    }
    stop = threading.Event()
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, lambda *_: stop.set())
    with zenoh.open(zenoh.Config.from_json5(json.dumps(conf))):
        print("listening", flush=True)
        while not stop.wait(0.2):
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
