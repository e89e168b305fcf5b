"""Zenoh's shared-memory transport on and off, for a fleet's frames between the lab's nodes.

``python bench/zenoh_shm.py [--rounds 3] [--size 4460] [--rate 1000] [--seconds 6]`` starts three
processes whose sessions are built as the lab's nodes build theirs
(:func:`adp_service.transport.zenoh_config`, ``zenoh.shared_memory`` on or off): one publishes
``--size``-byte messages (a 100-robot PoseFrame is 4.5 KB, a 1000-robot one 45 KB) at ``--rate``
a second on the fleet's settings (REAL_TIME, express, DROP), the other two subscribe. Rounds
alternate on and off. Per round it prints:

* ``first puts``: the most CPU one ``put`` of the first 50 took in the publisher's thread, ms.
  With shared memory on, Zenoh sets its 16 MiB pool up at the first message over its 3 KiB
  threshold, inside that ``put``;
* ``pub`` and ``sub``: CPU per message in the steady window (after the first second), µs, the
  publisher's process and the two subscribers' on average;
* ``shmem``: the publisher's RssShmem at the end, MiB.

Then the median and spread over rounds of each, and off / on as the ratio.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import benchkit  # noqa: E402

FIRST = 50  # puts timed one by one at the start
WARM = 1.0  # s before the steady window


def _config(shm: bool, ports: list[int]):
    from adp_service.config import decode_config

    eps = {n: f"tcp/127.0.0.1:{p}" for n, p in zip(("sim", "controller", "mirror"), ports)}
    text = (
        "[zenoh]\n"
        f"shared_memory = {str(shm).lower()}\n"
        "endpoints = { " + ", ".join(f'{n} = "{e}"' for n, e in eps.items()) + " }\n"
    )
    return decode_config(text.encode())


def _rss_shmem_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("RssShmem:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def role(name: str, shm: bool, ports: list[int], size: int, rate: float, seconds: float) -> None:
    """One process of a round: ``sim`` publishes, ``controller`` and ``mirror`` subscribe; a
    JSON line of its figures on stdout."""
    import zenoh

    from adp_service.transport import zenoh_config

    cfg = _config(shm, ports)
    with zenoh.open(zenoh_config(cfg, name)) as s:
        if name != "sim":
            got = [0, 0]  # messages: all, in the steady window
            steady = [False]

            def on(sample) -> None:
                sample.payload.to_bytes()
                got[0] += 1
                got[1] += steady[0]

            sub = s.declare_subscriber("bench/frame", on)
            time.sleep(1.0 + WARM)
            steady[0] = True
            c0 = time.process_time()
            time.sleep(seconds)
            c1 = time.process_time()
            steady[0] = False
            time.sleep(1.5)
            sub.undeclare()
            print(json.dumps({"cpu_s": c1 - c0, "n": got[1], "all": got[0]}), flush=True)
            return
        time.sleep(1.0)  # the subscribers are declared and routed
        pub = s.declare_publisher(
            "bench/frame",
            priority=zenoh.Priority.REAL_TIME,
            express=True,
            congestion_control=zenoh.CongestionControl.DROP,
        )
        payload = bytes(range(256)) * (size // 256) + bytes(size % 256)
        first = []
        t0 = time.monotonic()
        k = 0
        c0 = c1 = None
        while (now := time.monotonic()) - t0 < WARM + seconds:
            if c0 is None and now - t0 >= WARM:
                c0, k0 = time.process_time(), k
            q = time.thread_time()
            pub.put(payload)
            if k < FIRST:
                first.append((time.thread_time() - q) * 1e3)
            k += 1
            time.sleep(max(0.0, t0 + k / rate - time.monotonic()))
        c1 = time.process_time()
        print(
            json.dumps(
                {
                    "first_max_ms": max(first),
                    "cpu_s": c1 - c0,
                    "n": k - k0,
                    "shmem_mib": _rss_shmem_mib(),
                }
            ),
            flush=True,
        )
        time.sleep(1.0)


def one_round(shm: bool, size: int, rate: float, seconds: float) -> dict:
    ports = benchkit.free_ports(3)
    argv = [sys.executable, __file__, "--role"]
    tail = [str(int(shm)), ",".join(map(str, ports)), str(size), str(rate), str(seconds)]
    procs = {
        n: subprocess.Popen([*argv, n, *tail], stdout=subprocess.PIPE, text=True)
        for n in ("controller", "mirror", "sim")
    }
    out = {}
    for n, p in procs.items():
        text, _ = p.communicate(timeout=60 + seconds)
        if p.returncode:
            raise SystemExit(f"zenoh_shm: the {n} process exited {p.returncode}")
        out[n] = json.loads(text.strip().splitlines()[-1])
    pub, subs = out["sim"], [out["controller"], out["mirror"]]
    return {
        "shm": shm,
        "first_max_ms": pub["first_max_ms"],
        "pub_us": pub["cpu_s"] / pub["n"] * 1e6,
        "sub_us": statistics.mean(s["cpu_s"] / max(1, s["n"]) for s in subs) * 1e6,
        "shmem_mib": pub["shmem_mib"],
        "received": [s["all"] for s in subs],
    }


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--role"]:
        name, shm, ports, size, rate, seconds = argv[1:7]
        role(
            name,
            shm == "1",
            [int(p) for p in ports.split(",")],
            int(size),
            float(rate),
            float(seconds),
        )
        return 0
    ap = benchkit.parser(__doc__)
    ap.add_argument("--rounds", type=int, default=3, help="rounds of each, alternated")
    ap.add_argument("--size", type=int, default=4460, help="bytes per message")
    ap.add_argument("--rate", type=float, default=1000.0, help="messages per second")
    ap.add_argument("--seconds", type=float, default=6.0, help="steady window per round, s")
    a = ap.parse_args(argv)
    rows = []
    print(
        f"zenoh shared memory on/off: {a.size} B at {a.rate:g}/s, one publisher, two subscribers, "
        f"{a.rounds} rounds of each"
    )
    print(f"{'shm':>4} {'first puts ms':>13} {'pub us':>8} {'sub us':>8} {'shmem MiB':>9}")
    for _ in range(a.rounds):
        for shm in (True, False):
            r = one_round(shm, a.size, a.rate, a.seconds)
            rows.append(r)
            print(
                f"{'on' if shm else 'off':>4} {r['first_max_ms']:13.2f} {r['pub_us']:8.1f} "
                f"{r['sub_us']:8.1f} {r['shmem_mib']:9.1f}",
                flush=True,
            )
    print("\nmedian [min, max] over rounds; ratio off / on")
    for key, label in (
        ("first_max_ms", "first puts, ms"),
        ("pub_us", "publisher CPU per message, us"),
        ("sub_us", "subscriber CPU per message, us"),
        ("shmem_mib", "publisher RssShmem, MiB"),
    ):
        on = [r[key] for r in rows if r["shm"]]
        off = [r[key] for r in rows if not r["shm"]]
        m_on, m_off = statistics.median(on), statistics.median(off)
        ratio = f"x{m_off / m_on:.2f}" if m_on else "n/a"
        print(
            f"  {label:32} on {m_on:8.2f} [{min(on):.2f}, {max(on):.2f}]   "
            f"off {m_off:8.2f} [{min(off):.2f}, {max(off):.2f}]   {ratio}"
        )
    benchkit.write_json(a.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
