"""Scheduling of a node process: policy, priority, nice, CPUs, memory locking, and its GC.

:func:`apply` gives the calling process the ``[realtime]`` settings of one
node (:class:`~adp_service.config.NodeRealtime`): every thread it already has
(listed in ``/proc/self/task``) gets the policy, priority, nice value and CPU
set, so threads created later (Zenoh's runtime, the node's workers) inherit
them.  Call it before the Zenoh session opens.  :func:`~adp_service.runtime.run_cli`
does, for every node.

What the process is not allowed (SCHED_FIFO without CAP_SYS_NICE or a large
enough RLIMIT_RTPRIO, a negative nice value, ``mlockall`` over
RLIMIT_MEMLOCK) is skipped: the node runs on at normal priority, and
:attr:`Applied.warning` is one line saying what was refused and how to grant
it (docs/realtime.md).  :func:`probe` tells the launcher beforehand, from a
throw-away thread, whether a policy and priority would be allowed.

:func:`freeze_gc` moves everything allocated at start-up (the imported
modules: some 60 000 objects with numpy, zenoh and rerun loaded) out of the
collector's reach, so that a full collection, 110-160 ms on this 2-core host
before, no longer stops the hot path; :class:`GcWatch` measures the pauses
that are left.
"""

from __future__ import annotations

import errno
import gc
import os
import threading
import time
from dataclasses import dataclass, field
from typing import ClassVar

__all__ = [
    "Applied",
    "OsLayer",
    "apply",
    "probe",
    "freeze_gc",
    "GcWatch",
    "GRANT_HINT",
    "NodeScheduling",
    "start",
    "settled",
    "reapply",
]

GRANT_HINT = (
    "grant it with LimitRTPRIO=99 (and CPUSchedulingPolicy=fifo) in the systemd unit, "
    "`setcap cap_sys_nice+ep <python>`, or run with real-time disabled: "
    "[realtime] enabled = false (docs/realtime.md)"
)
"""How to grant real-time scheduling, in the warning line."""

_MCL_CURRENT, _MCL_FUTURE = 1, 2
_CAP_SYS_NICE = 23


class OsLayer:
    """The system calls :func:`apply` uses, in one place so that a test can fake them."""

    POLICIES = {"fifo": os.SCHED_FIFO, "rr": os.SCHED_RR, "other": os.SCHED_OTHER}

    def threads(self) -> list[int]:
        """Thread ids of this process."""
        try:
            return sorted(int(t) for t in os.listdir("/proc/self/task"))
        except OSError:
            return [threading.get_native_id()]

    def set_scheduler(self, tid: int, policy: str, priority: int) -> None:
        param = os.sched_param(priority if policy != "other" else 0)
        os.sched_setscheduler(tid, self.POLICIES[policy], param)

    def get_scheduler(self, tid: int) -> tuple[str, int]:
        """(policy name, priority) of thread ``tid``; ``"?"`` for a policy not in POLICIES."""
        pol = os.sched_getscheduler(tid)
        name = next((k for k, v in self.POLICIES.items() if v == pol), "?")
        return name, os.sched_getparam(tid).sched_priority

    def set_nice(self, tid: int, nice: int) -> None:
        os.setpriority(os.PRIO_PROCESS, tid, nice)  # per thread on Linux

    def set_affinity(self, tid: int, cpus: list[int]) -> None:
        os.sched_setaffinity(tid, cpus)

    def lock_memory(self) -> None:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
            e = ctypes.get_errno()
            raise OSError(e, os.strerror(e))

    def rtprio_limit(self) -> int:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
        return 99 if soft == resource.RLIM_INFINITY else int(soft)

    def has_cap_sys_nice(self) -> bool:
        try:
            for line in open("/proc/self/status"):
                if line.startswith("CapEff:"):
                    return bool(int(line.split()[1], 16) >> _CAP_SYS_NICE & 1)
        except (OSError, ValueError):
            pass
        return False


@dataclass
class Applied:
    """What :func:`apply` did for one node.

    ``policy``/``priority``/``nice``/``cpus``/``lock_memory``: what was asked;
    ``threads``: how many threads got it; ``denied``: one phrase per setting the
    process was not allowed (empty when everything applied); ``seconds``: the time
    it took.
    """

    ASKED: ClassVar[tuple[str, ...]] = ("policy", "priority", "nice", "cpus", "lock_memory")
    """The fields that say what was asked."""

    node: str
    policy: str
    priority: int
    nice: int
    cpus: list[int] | None
    lock_memory: bool
    threads: int = 0
    denied: list[str] = field(default_factory=list)
    why_denied: str = ""
    seconds: float = 0.0

    @property
    def realtime(self) -> bool:
        """Whether the process now runs under the real-time policy it asked for."""
        refused = any(d.startswith("SCHED_") for d in self.denied)
        return self.policy in ("fifo", "rr") and not refused

    @property
    def warning(self) -> str | None:
        """One line for stderr when something was refused, else None."""
        if not self.denied:
            return None
        why = f", {self.why_denied}" if self.why_denied else ""
        return (
            f"{self.node}: warning: scheduling not allowed ({'; '.join(self.denied)}{why}): "
            f"running without it; {GRANT_HINT}"
        )

    def describe(self) -> str:
        """One line for the event log: what the node runs under."""
        what = (
            f"SCHED_{self.policy.upper()} {self.priority}"
            if self.policy != "other"
            else f"SCHED_OTHER nice {self.nice}"
        )
        if self.denied:
            what += f" (refused: {'; '.join(self.denied)})"
        cpus = "all CPUs" if self.cpus is None else f"CPUs {self.cpus}"
        memory = "locked" if self.lock_memory else "not locked"
        return f"{self.node} scheduling: {what}, {cpus}, memory {memory}, {self.threads} thread(s)"


def _why(osl: OsLayer, priority: int) -> str:
    try:
        limit, cap = osl.rtprio_limit(), osl.has_cap_sys_nice()
    except OSError:
        return ""
    if cap or limit >= priority:
        return "the kernel refused it (a cgroup without real-time runtime?)"
    return f"RLIMIT_RTPRIO is {limit} and no CAP_SYS_NICE"


def apply(rt, node: str, osl: OsLayer | None = None) -> Applied:
    """Give the calling process's threads the settings ``rt`` (a NodeRealtime); never raises.

    Parameters
    ----------
    rt : NodeRealtime
        ``policy``, ``priority``, ``nice``, ``cpus``, ``lock_memory``.
    node : str
        The node's name, for the messages.
    osl : OsLayer
        The system calls (a fake in tests).

    Returns
    -------
    Applied
        What was applied and what was refused (``warning`` is the line to print).
    """
    osl = osl or OsLayer()
    t0 = time.perf_counter()
    cpus = list(rt.cpus) if rt.cpus is not None else None
    out = Applied(node, rt.policy, rt.priority, rt.nice, cpus, rt.lock_memory)
    denied: dict[str, OSError] = {}
    tids = osl.threads()
    for tid in tids:
        steps = [("scheduler", lambda tid=tid: osl.set_scheduler(tid, rt.policy, rt.priority))]
        steps.append(("nice", lambda tid=tid: osl.set_nice(tid, rt.nice)))
        if rt.cpus is not None:
            steps.append(("cpus", lambda tid=tid: osl.set_affinity(tid, list(rt.cpus))))
        for what, fn in steps:
            if what in denied:
                continue
            try:
                fn()
            except ProcessLookupError:  # the thread ended meanwhile
                break
            except OSError as e:
                denied[what] = e
        out.threads += 1
    if rt.lock_memory:
        try:
            osl.lock_memory()
        except OSError as e:
            denied["memory"] = e
    for what, e in denied.items():
        reason = e.strerror or errno.errorcode.get(e.errno, str(e))
        if what == "scheduler":
            out.denied.append(f"SCHED_{rt.policy.upper()} priority {rt.priority}: {reason}")
            out.why_denied = _why(osl, rt.priority)
        elif what == "nice":
            out.denied.append(f"nice {rt.nice}: {reason}")
        elif what == "cpus":
            out.denied.append(f"CPUs {list(rt.cpus)}: {reason}")
        else:
            out.denied.append(f"mlockall: {reason}")
    out.seconds = time.perf_counter() - t0
    return out


def reapply(rt, osl: OsLayer | None = None) -> list[int]:
    """Give ``rt``'s policy and priority to every thread of the process not under them yet.

    Threads inherit their creator's scheduling, so after :func:`apply` every later thread
    should have it; this catches one that did not (a library that sets its threads' policy
    itself, a thread started by one :func:`apply` had not reached).  Returns the ids of the
    threads it moved; never raises (a refusal was reported by :func:`apply` already).
    """
    osl = osl or OsLayer()
    want = (rt.policy, rt.priority if rt.policy != "other" else 0)
    moved = []
    for tid in osl.threads():
        try:
            if osl.get_scheduler(tid) == want:
                continue
            osl.set_scheduler(tid, rt.policy, rt.priority)
            osl.set_nice(tid, rt.nice)
            if rt.cpus is not None:
                osl.set_affinity(tid, list(rt.cpus))
        except OSError:  # ended meanwhile, or refused
            continue
        moved.append(tid)
    return moved


def probe(policy: str, priority: int, osl: OsLayer | None = None) -> str | None:
    """Whether this process may use ``policy`` at ``priority``: None if so, else why not.

    Tried for real on a throw-away thread (which then ends), so that the
    caller's own threads keep their scheduling.
    """
    osl = osl or OsLayer()
    if policy == "other":
        return None
    result: list[str | None] = []

    def run():
        try:
            osl.set_scheduler(0, policy, priority)
            result.append(None)
        except OSError as e:
            why = _why(osl, priority)
            tail = f", {why}" if why else ""
            result.append(f"SCHED_{policy.upper()} priority {priority}: {e.strerror}{tail}")

    t = threading.Thread(target=run, name="rt-probe", daemon=True)
    t.start()
    t.join(5.0)
    return result[0] if result else "the probe did not return"


_settled = True  # until start() runs: a test calling Node.wait must not freeze the runner's heap
_sched: NodeScheduling | None = None  # what start() set up, for settled()


def settled() -> None:
    """The node is set up and takes traffic: freeze what its set-up allocated too (no
    collection: that would pause the first frames), and give the
    node's policy to any thread that does not have it (:func:`reapply`; once, and only in a
    process :func:`start` set up)."""
    global _settled
    if not _settled:
        _settled = True
        # freeze only: start() collected already, and a full collection here runs just as the
        # first frames come (12-17 ms in the one-robot loop's GcWatch; at N = 100 the first
        # CommandFrames then reached the bridge together and it replaced one unsent).  What
        # the set-up left as garbage since start() stays, once.
        gc.freeze()
        a = _sched.applied if _sched is not None else None
        if a is not None and a.realtime and _sched is not None:
            _sched.reapplied = len(reapply(_sched.rt))


def freeze_gc() -> int:
    """Collect once, then freeze what is left (start-up objects are never scanned again).

    Returns how many objects were frozen.
    """
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


class GcWatch:
    """The garbage collector's pauses in this process: count, total and max per generation (ms),
    and when the first 50 of at least :attr:`LONG_MS` happened."""

    LONG_MS = 2.0

    def __init__(self):
        self.count = [0, 0, 0]
        self.total_ms = [0.0, 0.0, 0.0]
        self.max_ms = [0.0, 0.0, 0.0]
        self.long: list[tuple[float, int, float]] = []  # (s since the watch began, generation, ms)
        self._start = time.monotonic()
        self._t0 = 0.0
        gc.callbacks.append(self._on)

    def _on(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
            return
        g = info["generation"]
        ms = (time.perf_counter() - self._t0) * 1e3
        self.count[g] += 1
        self.total_ms[g] += ms
        if ms > self.max_ms[g]:
            self.max_ms[g] = ms
        if ms >= self.LONG_MS and len(self.long) < 50:
            self.long.append((round(time.monotonic() - self._start, 3), g, round(ms, 3)))

    def close(self) -> None:
        if self._on in gc.callbacks:
            gc.callbacks.remove(self._on)

    def summary(self) -> dict:
        return {
            "count": list(self.count),
            "total_ms": [round(x, 3) for x in self.total_ms],
            "max_ms": [round(x, 3) for x in self.max_ms],
            "long": list(self.long),
        }


class NodeScheduling:
    """What :func:`start` set up for one node: the scheduling applied and the GC watch.

    :meth:`finish` writes ``{run_dir}/{node}-realtime.json``: the settings asked for, what was
    refused, the threads the process ended with and their policies, and the GC pauses.
    """

    def __init__(self, node: str, run_dir, applied: Applied | None, frozen: int, rt=None):
        self.node = node
        self.run_dir = run_dir
        self.applied = applied
        self.frozen = frozen
        self.rt = rt
        self.reapplied = 0  # threads settled() found off the policy and moved
        self.gc = GcWatch()

    def finish(self) -> dict:
        from pathlib import Path

        from .runtime import write_json_atomic

        self.gc.close()
        a = self.applied
        out = {
            "node": self.node,
            "enabled": a is not None,
            "frozen_objects": self.frozen,
            "gc_pauses": self.gc.summary(),
            "threads": _thread_policies(),
            "reapplied_threads": self.reapplied,
        }
        if a is not None:
            out.update(
                {k: getattr(a, k) for k in Applied.ASKED},
                realtime=a.realtime,
                denied=a.denied,
                applied_threads=a.threads,
                apply_ms=round(a.seconds * 1e3, 3),
            )
        try:
            write_json_atomic(Path(self.run_dir) / f"{self.node}-realtime.json", out)
        except OSError:
            pass
        return out


def _thread_policies() -> dict[str, int]:
    """How many of this process's threads run under each policy (``fifo 20``, ``other``...)."""
    names = {os.SCHED_FIFO: "fifo", os.SCHED_RR: "rr", os.SCHED_OTHER: "other"}
    out: dict[str, int] = {}
    for tid in OsLayer().threads():
        try:
            pol = os.sched_getscheduler(tid)
            prio = os.sched_getparam(tid).sched_priority
        except OSError:
            continue
        name = names.get(pol, str(pol)) + (f" {prio}" if prio else "")
        out[name] = out.get(name, 0) + 1
    return out


def start(cfg, node: str, run_dir) -> NodeScheduling:
    """Apply ``cfg.realtime``'s settings of ``node`` to this process, freeze the GC, log it.

    Call it before the node opens its Zenoh session.  A refusal is printed as one
    warning line on stderr; what was applied goes to ``{run_dir}/events.jsonl``
    (kind ``realtime``).
    """
    import sys

    from .runtime import EventLog

    rt = cfg.realtime.of(node)
    applied = apply(rt, node) if rt is not None else None
    if applied is not None and applied.warning:
        print(applied.warning, file=sys.stderr, flush=True)
    try:
        log = EventLog(run_dir, node, echo=False)
        try:
            if applied is None:
                log.log("realtime", f"{node} scheduling: as started ([realtime] disabled)")
            else:
                log.log(
                    "realtime",
                    applied.describe(),
                    level="warn" if applied.denied else "info",
                    realtime=applied.realtime,
                )
        finally:
            log.close()
    except OSError:
        pass
    global _settled, _sched
    _settled = False
    _sched = NodeScheduling(node, run_dir, applied, freeze_gc(), rt)
    return _sched
