"""The controller's pose intake and every node's per-key state, attacked with real processes.

* A burst of future-stamped poses for the real robot id (20/s, the true pose + 0.3 m, captured
  0.45 s ahead), over the first 9 s of a 12 s run (the robot settles in about 7.6 s): every one
  is refused as ``outlier``, no real pose is refused, and the robot settles within 5 % of a
  clean run beside it.
* A flood of new keys (5 000/s for 4 s) leaves the nodes' memory and files within fixed bounds.
"""

from __future__ import annotations

import threading
import time

import msgspec

from adp_service.messages import Pose, encode

from .. import samples
from .labkit import launch_watched, read_json, report

ROBOT = "qbot1"
PREFIX = "e2e"
POSE_KEY = f"{PREFIX}/robots/{ROBOT}/pose"
DURATION = 12.0  # s of trajectory per run


def _run_lab(tmp, attack: bool) -> dict:
    """One launcher run; with ``attack``, the future-stamped burst from the test's peer."""
    # Off the knife-edge of paper-exp's start z = (0, -1, 0): there the faithful law's turn takes
    # the sign of the first, tiny z_x, which a few ms of start-up timing decide, and the robot
    # settles in 7.6 s or in 4.5 s (README). 10 cm along the path fixes z_x = +0.1 for both runs.
    x0 = "x0 = [0.5, -0.1, 1.5707963267948966]"
    run, lab, w = launch_watched(tmp, DURATION, mirror="off", x0=x0)
    sent = [0]
    stop = threading.Event()
    latest: list[Pose] = []

    def on_pose(sample):
        try:
            p = msgspec.msgpack.decode(sample.payload.to_bytes(), type=Pose)
        except msgspec.DecodeError:
            return
        if p.seq != 0:  # the sim's, not ours
            latest[:] = [p]

    def burst():
        pub = w.session.declare_publisher(POSE_KEY)
        end = (
            time.monotonic() + DURATION - 3.0
        )  # over the settling, and ended while the controller runs
        while not stop.wait(0.05) and time.monotonic() < end:  # 20 per second
            if not latest:
                continue
            p, now = latest[0], time.time()
            pub.put(
                encode(
                    msgspec.structs.replace(
                        p, seq=0, stamp=now, x=p.x + 0.3, capture_time=now + 0.45
                    )
                )
            )
            sent[0] += 1

    w.session.declare_subscriber(POSE_KEY, on_pose)
    t = threading.Thread(target=burst, daemon=True)
    try:
        w.wait_for_node("controller")
        if attack:
            t.start()
        rc = lab.wait(DURATION + 60)
    finally:
        stop.set()
        if t.is_alive():
            t.join(5)
        w.close()
        lab.close()
    ctl = read_json(run / "controller-stats.json")
    return {"rc": rc, "summary": lab.summary(), "ctl": ctl, "sent": sent[0], "events": lab.events()}


def test_a_burst_of_future_stamped_poses_neither_locks_out_nor_slows_the_robot(tmp_path):
    clean = _run_lab(tmp_path / "clean", attack=False)
    hit = _run_lab(tmp_path / "attack", attack=True)
    figures = {}
    for name, r in (("clean", clean), ("attack", hit)):
        rob = r["ctl"]["robots"][ROBOT]
        figures[name] = {
            "settle_s": rob["settle_s"],
            "final_err": rob["final_err"],
            "t_end": rob["t_end"],
            "sent": r["sent"],
            "rejected": r["ctl"]["counters"][POSE_KEY]["rejected_by_reason"],
            "stale_events": rob["stale_events"],
            "conflicts": rob["stream_conflicts"],
        }
    report("future_stamp_burst", **figures)
    for r in (clean, hit):
        assert r["rc"] == 0
        rob = r["ctl"]["robots"][ROBOT]
        assert rob["t_end"] > DURATION - 0.5 and rob["settle_s"] is not None, rob
        assert rob["stale_events"] == 0 and rob["stream_conflicts"] == 0, rob
    assert hit["sent"] >= 0.8 * 20 * (DURATION - 3.0)
    # every forged pose refused as ahead of the sim's stream, and not one real pose refused
    assert hit["ctl"]["counters"][POSE_KEY]["rejected_by_reason"] == {"outlier": hit["sent"]}
    assert clean["ctl"]["counters"][POSE_KEY]["rejected_by_reason"] == {}
    s_clean = clean["ctl"]["robots"][ROBOT]["settle_s"]
    s_hit = hit["ctl"]["robots"][ROBOT]["settle_s"]
    assert abs(s_hit - s_clean) <= 0.05 * s_clean, (s_clean, s_hit)
    assert not [e for e in hit["events"] if e["kind"] == "two_streams"]


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmRSS for {pid}")


FLOOD_RATE = 5000  # new keys per second
FLOOD_S = 4.0
NODES = ("controller", "bridge", "sim", "mirror")


def test_a_flood_of_new_keys_leaves_memory_and_files_within_fixed_bounds(tmp_path):

    run, lab, w = launch_watched(tmp_path, DURATION)  # the mirror records
    try:
        w.wait_for_node("mirror")
        w.wait_for_node("controller")
        pids = {n: lab.pid_of(n) for n in NODES}
        time.sleep(1.5)
        before = {n: _rss_mb(p) for n, p in pids.items()}
        sent, t0 = 0, time.monotonic()
        while time.monotonic() - t0 < FLOOD_S:
            for _ in range(FLOOD_RATE // 100):  # 50 every 10 ms
                i, now = sent, time.time()
                if i % 3 == 0:  # a valid pose of a robot nobody knows
                    w.put(
                        f"{PREFIX}/robots/r{i}/pose",
                        encode(samples.pose(now, f"r{i}", x=0.1, y=0.2)),
                    )
                elif i % 3 == 1:  # a valid event of a node nobody knows
                    w.put(
                        f"{PREFIX}/events/n{i}",
                        encode(
                            samples.event(
                                now, ROBOT, node=f"n{i}", level="warn", kind="x", text="flood"
                            )
                        ),
                    )
                else:  # garbage
                    w.put(f"{PREFIX}/junk/{i}", b"\xc1")
                sent += 1
            time.sleep(max(0.0, t0 + sent / FLOOD_RATE - time.monotonic()))
        rate = sent / (time.monotonic() - t0)
        time.sleep(1.5)  # let the mirror's queue drain
        after = {n: _rss_mb(p) for n, p in pids.items()}
        rc = lab.wait(DURATION + 60)
        summary_lines = lab.output().count("\n")  # what the launcher printed, summary included
    finally:
        w.close()
        lab.close()
    files = {f.name: f.stat().st_size for f in run.rglob("*") if f.is_file()}
    mstats = read_json(run / "mirror-stats.json")
    report(
        "new_key_flood",
        keys_sent=sent,
        rate_per_s=round(rate),
        rss_mb_before=before,
        rss_mb_after=after,
        files_bytes=files,
        mirror_keys=len(mstats["keys"]),
        mirror_totals=mstats["totals"],
        launcher_out_lines=summary_lines,
    )
    assert rc == 0
    assert sent >= 0.9 * FLOOD_RATE * FLOOD_S and rate >= 0.9 * FLOOD_RATE
    # every key's message was counted, the unknown ones together
    # (64 other keys on their own, 5 robot keys, 6 node event keys, the text log, the rest together)
    assert mstats["totals"]["received"] >= sent
    assert len(mstats["keys"]) <= 64 + 5 + 6 + 2, len(mstats["keys"])
    # bounds a regression breaks: unbounded, 20 000 keys grew the mirror by tens of MB and the event
    # log by megabytes (issue 11: 155 -> 203 MB and 2.9 KB -> 10.8 MB for 50 000 keys)
    for n in NODES:
        assert after[n] - before[n] <= 15.0, (n, before[n], after[n])
    assert files["events.jsonl"] <= 300_000, files["events.jsonl"]
    assert files["mirror-stats.json"] <= 60_000, files["mirror-stats.json"]
    assert files["controller-stats.json"] <= 20_000 and summary_lines <= 200
