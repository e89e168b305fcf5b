"""adp_service.realtime: the scheduling a node asks for, applied or refused with one line.

The refused path runs against a fake system layer; the allowed path for real, as root here,
on a thread of its own that only sleeps (a thread spinning at a real-time priority would
starve this 2-core host), bounded in time.
"""

from __future__ import annotations

import errno
import gc
import os
import threading

import pytest

from adp_service import realtime
from adp_service.config import NodeRealtime, decode_config, load_config


class FakeOs(realtime.OsLayer):
    """Three threads; real-time and negative nice refused with EPERM, as for a normal user."""

    def __init__(self, rtprio: int = 0, cap: bool = False, allow: bool = False):
        self.calls: list[tuple] = []
        self.rtprio, self.cap, self.allow = rtprio, cap, allow

    def threads(self):
        return [101, 102, 103]

    def set_scheduler(self, tid, policy, priority):
        self.calls.append(("sched", tid, policy, priority))
        if policy != "other" and not self.allow:
            raise PermissionError(errno.EPERM, "Operation not permitted")

    def set_nice(self, tid, nice):
        self.calls.append(("nice", tid, nice))
        if nice < 0 and not self.allow:
            raise PermissionError(errno.EACCES, "Permission denied")

    def set_affinity(self, tid, cpus):
        self.calls.append(("cpus", tid, tuple(cpus)))

    def lock_memory(self):
        self.calls.append(("mlock",))
        if not self.allow:
            raise OSError(errno.ENOMEM, "Cannot allocate memory")

    def rtprio_limit(self):
        return self.rtprio

    def has_cap_sys_nice(self):
        return self.cap


def test_defaults_real_time_on_the_control_path_low_for_the_mirror():
    rt = load_config(None).realtime
    for n in ("controller", "bridge", "sim", "mocap", "agent"):
        assert (rt.of(n).policy, rt.of(n).priority) == ("fifo", 20), n
    assert (rt.of("mirror").policy, rt.of("mirror").nice) == ("other", 10)
    assert rt.of("launcher") is None
    off = decode_config(b"[realtime]\nenabled = false\n").realtime
    assert off.of("controller") is None


def test_a_partial_table_keeps_the_nodes_defaults():
    rt = decode_config(
        b"[realtime.controller]\npriority = 40\ncpus = [1]\n[realtime.mirror]\nnice = 5\n"
    ).realtime
    assert rt.of("controller") == NodeRealtime(policy="fifo", priority=40, nice=0, cpus=[1])
    assert rt.of("mirror").policy == "other" and rt.of("mirror").nice == 5


@pytest.mark.parametrize(
    "bad, where",
    [
        (b"priority = 0", "priority"),
        (b"priority = 100", "priority"),
        (b"nice = -21", "nice"),
        (b'policy = "batch"', "policy"),
        (b"cpus = [-1]", "cpus"),
    ],
)
def test_bounds_name_the_field(bad, where):
    from adp_service.config import ConfigError

    with pytest.raises(ConfigError, match=rf"realtime\.bridge\.{where}"):
        decode_config(b"[realtime.bridge]\n" + bad + b"\n")


def test_refused_real_time_is_one_warning_line_and_the_rest_still_applies():
    osl = FakeOs()
    ask = NodeRealtime(policy="fifo", priority=20, nice=0, cpus=[0, 1], lock_memory=True)
    a = realtime.apply(ask, "controller", osl)
    # the scheduler is tried once (not once per thread), nice and CPUs go to every thread
    assert [c for c in osl.calls if c[0] == "sched"] == [("sched", 101, "fifo", 20)]
    assert [c[1] for c in osl.calls if c[0] == "cpus"] == [101, 102, 103]
    assert [c[1] for c in osl.calls if c[0] == "nice"] == [101, 102, 103]
    assert a.threads == 3 and not a.realtime
    line = a.warning
    assert "\n" not in line
    assert line.startswith(
        "controller: warning: scheduling not allowed (SCHED_FIFO priority 20: "
        "Operation not permitted; mlockall: Cannot allocate memory, "
        "RLIMIT_RTPRIO is 0 and no CAP_SYS_NICE)"
    )
    assert "LimitRTPRIO=" in line and "setcap cap_sys_nice+ep" in line
    assert "docs/realtime.md" in line


def test_refused_with_the_capability_blames_the_kernel_not_the_limit():
    a = realtime.apply(
        NodeRealtime(policy="rr", priority=50, nice=0), "bridge", FakeOs(rtprio=0, cap=True)
    )
    assert "SCHED_RR priority 50" in a.warning and "cgroup" in a.warning


def test_a_negative_nice_refused_and_allowed_settings_silent():
    a = realtime.apply(NodeRealtime(policy="other", nice=-5), "mirror", FakeOs())
    assert a.denied == ["nice -5: Permission denied"] and a.warning.startswith("mirror: warning:")
    ok = realtime.apply(
        NodeRealtime(policy="fifo", priority=20, nice=0, lock_memory=True),
        "sim",
        FakeOs(allow=True),
    )
    assert ok.denied == [] and ok.warning is None and ok.realtime
    assert "SCHED_FIFO 20" in ok.describe() and "memory locked" in ok.describe()


def test_a_thread_ending_meanwhile_is_skipped():
    class Gone(FakeOs):
        def set_scheduler(self, tid, policy, priority):
            if tid == 102:
                raise ProcessLookupError(errno.ESRCH, "No such process")

    a = realtime.apply(NodeRealtime(policy="other", nice=3), "mirror", Gone(allow=True))
    assert a.denied == [] and a.threads == 3


def test_probe_refused_says_why():
    assert realtime.probe("other", 1, FakeOs()) is None
    why = realtime.probe("fifo", 20, FakeOs(rtprio=10))
    assert why == (
        "SCHED_FIFO priority 20: Operation not permitted, RLIMIT_RTPRIO is 10 and no CAP_SYS_NICE"
    )


needs_rt = pytest.mark.skipif(
    realtime.probe("fifo", 10) is not None, reason="no real-time scheduling here"
)


@needs_rt
def test_applied_for_real_to_every_thread_and_inherited_by_later_ones():
    """As root: a process of its own (the test runner's threads keep their scheduling), whose
    threads only sleep; applied, then a new thread inherits it; bounded by the timeout."""
    import subprocess
    import sys

    code = r"""
import os, threading, time
from adp_service import realtime
from adp_service.config import NodeRealtime
ev = threading.Event()
t = threading.Thread(target=ev.wait, args=(5,)); t.start()
a = realtime.apply(NodeRealtime(policy="fifo", priority=10, nice=0, cpus=[0]), "test")
got = []
def later():
    got.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority,
                os.sched_getaffinity(0)))
l = threading.Thread(target=later); l.start(); l.join()
print(a.threads == len(os.listdir("/proc/self/task")) >= 2, a.denied, a.realtime,
      os.sched_getscheduler(t.native_id) == os.SCHED_FIFO,
      got[0] == (os.SCHED_FIFO, 10, {0}), os.sched_getscheduler(0) == os.SCHED_FIFO)
ev.set(); t.join()
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["True", "[]", "True", "True", "True", "True"]


def test_freeze_gc_takes_start_up_objects_out_of_collections():
    watch = realtime.GcWatch()
    try:
        before = gc.get_freeze_count()
        n = realtime.freeze_gc()
        assert n >= before and n > 1000
        gc.collect()
        s = watch.summary()
        assert s["count"][2] >= 2 and s["max_ms"][2] >= 0.0
    finally:
        watch.close()
        gc.unfreeze()


def test_settled_freezes_without_collecting():
    """The first traffic must not wait for a full collection: settled() only freezes."""
    junk = [[i] for i in range(5000)]  # tracked objects made after start-up
    watch = realtime.GcWatch()
    realtime._settled = False
    try:
        before = gc.get_freeze_count()
        realtime.settled()
        s = watch.summary()
        assert gc.get_freeze_count() >= before + len(junk)
        assert s["count"] == [0, 0, 0]  # no collection of any generation ran
    finally:
        watch.close()
        gc.unfreeze()
        realtime._settled = True


def test_start_logs_writes_and_warns_once(tmp_path, capsys, monkeypatch):
    """The run_cli hook: an event, one stderr line on refusal, the stats file at the end."""
    import json

    monkeypatch.setattr(realtime, "OsLayer", FakeOs)
    cfg = load_config(None)
    realtime.settled()
    assert gc.get_freeze_count() == 0  # not a node: Node.wait in a test freezes nothing
    try:
        sched = realtime.start(cfg, "controller", tmp_path)
        realtime.settled()
        out = sched.finish()
    finally:
        gc.unfreeze()
        realtime._settled = True
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("controller: warning: scheduling not allowed")
    ev = [json.loads(x) for x in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert [(e["kind"], e["level"], e["realtime"]) for e in ev] == [("realtime", "warn", False)]
    saved = json.loads((tmp_path / "controller-realtime.json").read_text())
    assert saved == json.loads(json.dumps(out))
    assert saved["policy"] == "fifo" and not saved["realtime"]
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # the fake changed nothing here
    assert threading.active_count() >= 1


def test_reapply_moves_only_the_threads_off_the_policy():
    class Mixed(FakeOs):
        def __init__(self):
            super().__init__(allow=True)
            self.now = {101: ("fifo", 20), 102: ("other", 0), 103: ("fifo", 20)}

        def get_scheduler(self, tid):
            return self.now[tid]

    osl = Mixed()
    moved = realtime.reapply(NodeRealtime(policy="fifo", priority=20, nice=0, cpus=[1]), osl)
    assert moved == [102]
    assert osl.calls == [("sched", 102, "fifo", 20), ("nice", 102, 0), ("cpus", 102, (1,))]
    refused = FakeOs()  # refused: nothing moved, nothing raised
    refused.get_scheduler = lambda tid: ("other", 0)  # type: ignore[method-assign]
    assert realtime.reapply(NodeRealtime(policy="fifo", priority=20, nice=0), refused) == []
