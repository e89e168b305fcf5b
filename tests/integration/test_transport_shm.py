"""Zenoh's shared-memory transport stays off in the lab's sessions unless the config asks.

Left on (Zenoh's default), a node's first message over 3 KiB sets a 16 MiB pool up inside that
``put``: 8-11 ms of CPU on this host, in the middle of a fleet's first frames, where it made the
bridge replace a whole frame of commands (``bench/zenoh_shm.py``).
"""

from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest

from adp_service.config import decode_config
from adp_service.transport import open_session, zenoh_config
from tests.integration.labkit import free_ports


def _cfg(extra: str = "", ports=None):
    a, b = ports or (7447, 7448)
    text = (
        "[zenoh]\n"
        f'endpoints = {{ controller = "tcp/127.0.0.1:{a}", bridge = "tcp/127.0.0.1:{b}" }}\n'
        + extra
    )
    return decode_config(text.encode())


def _shm(zc) -> bool:
    return json.loads(zc.get_json("transport/shared_memory/enabled"))


def _rss_shmem_kib() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("RssShmem:"):
            return int(line.split()[1])
    pytest.skip("no RssShmem in /proc/self/status")


def test_shared_memory_is_off_unless_the_config_turns_it_on(tmp_path):
    assert _shm(zenoh_config(_cfg(), "controller")) is False
    assert _shm(zenoh_config(_cfg("shared_memory = true\n"), "controller")) is True
    # a Zenoh file that turns it on does not: the lab's field decides
    f = tmp_path / "z.json5"
    f.write_text("{transport: {shared_memory: {enabled: true}}}")
    assert _shm(zenoh_config(_cfg(f'config_file = "{f}"\n'), "bridge")) is False


def test_shared_memory_is_a_checked_bool():
    with pytest.raises(Exception, match="shared_memory"):
        _cfg('shared_memory = "yes"\n')


def test_two_nodes_pass_fleet_sized_frames_without_a_shared_memory_pool():
    """A 45 KB message (a 1000-robot frame) between two nodes' sessions arrives byte for byte,
    and no shared-memory segment is mapped into this process on the way (with Zenoh's default,
    the publisher maps its 16 MiB pool at the first such put)."""
    import zenoh

    cfg = _cfg(ports=free_ports(2))
    payload = bytes(range(256)) * 175  # 44 800 B
    got: list[bytes] = []
    arrived = threading.Event()
    before = _rss_shmem_kib()
    with open_session(cfg, "controller") as a, open_session(cfg, "bridge") as b:

        def on(sample) -> None:
            got.append(sample.payload.to_bytes())
            if len(got) == 5:
                arrived.set()

        sub = b.declare_subscriber("t/frame", on)
        pub = a.declare_publisher(
            "t/frame",
            priority=zenoh.Priority.REAL_TIME,
            express=True,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        for _ in range(50):  # until the two peers have linked and routed the subscriber
            pub.put(payload)
            if arrived.wait(0.1):
                break
        assert arrived.wait(5.0), f"{len(got)} of 5 frames arrived"
        sub.undeclare()
        grew = _rss_shmem_kib() - before
    assert all(g == payload for g in got)
    assert grew < 1024, f"RssShmem grew by {grew} KiB: a shared-memory pool was mapped"
