"""The fleet bridge without a network: CommandFrames judged whole and per entry, entries handed
to the right channel, unsent ones counted dropped, the rate cap kept, LinkStats within the
budget."""

from __future__ import annotations

import threading
import time

import pytest

from adp_service.config import BridgeConfig, RobotConfig
from adp_service.messages import SCHEMA_VERSION, CommandFrame, encode
from adp_service.runtime import Counters, EventLog, RejectLog
from robot_bridge.channel import RobotChannel, Target
from robot_bridge.fleet import STATS_BUDGET_HZ, FleetBridge
from robot_bridge.links.base import RobotLink

KEY = "t/bridges/bridge/cmd"


class _Shared:
    def __init__(self):
        self.polls = 0

    def poll(self, timeout):
        self.polls += 1
        time.sleep(min(timeout, 0.001))
        return 0


class _Link(RobotLink):
    kind = "stub"

    def __init__(self, shared=None):
        self.shared = shared
        self.frames = []
        self.key = "stub"

    def send(self, frame):
        self.frames.append((time.monotonic(), frame))

    def poll(self, timeout):
        pass

    def snapshot(self):
        return {
            "sent": len(self.frames),
            "acked": 0,
            "lost": 0,
            "rejected": 0,
            "loss": 0.0,
            "rtt_ms_last": None,
            "rtt_ms_p50": None,
            "rtt_ms_p99": None,
        }


class _Pub:
    def __init__(self):
        self.n = 0

    def put(self, data):
        self.n += 1


def make(n=4, others=1, bridge=None):
    bridge = bridge or BridgeConfig(send_rate_hz=250.0)
    log = EventLog(None, "bridge", echo=False)
    counters = Counters()
    rejects = RejectLog(log, counters)
    shared = _Shared()
    chans = []
    for i in range(n + others):
        rid = f"bot{i:03d}"
        cls = RobotChannel
        link = _Link(shared if i < n else None)
        chans.append(
            cls(
                bridge,
                RobotConfig(id=rid),
                link,
                f"t/robots/{rid}/wheels/cmd",
                f"t/robots/{rid}/link",
                log,
                counters,
                rejects,
                _Pub(),
            )
        )
    fb = FleetBridge(
        "bridge",
        KEY,
        chans,
        shared,
        counters,
        rejects,
        log,
        bridge.cmd_timeout,
        bridge.stats_rate_hz,
    )
    return fb, chans, counters


def frame(ids, stamp=None, robot="bridge", wheels=2.0, stop=None, owner="", **kw):
    n = len(ids)
    f = dict(
        schema=SCHEMA_VERSION,
        robot=robot,
        seq=1,
        stamp=time.time() if stamp is None else stamp,
        pose_frame=7,
        pose_time=time.time() - 0.002,
        ids=list(ids),
        w_left=[wheels] * n,
        w_right=[wheels] * n,
        v=[0.07] * n,
        w=[0.0] * n,
        stop=stop if stop is not None else [False] * n,
        owner=owner,
    )
    f.update(kw)
    return encode(CommandFrame(**f))


def rejected(counters):
    return counters.snapshot().get(KEY, {}).get("rejected_by_reason", {})


def test_a_bad_frame_is_rejected_whole():
    fb, chans, counters = make()
    ids = [c.id for c in chans]
    assert fb.take_frame(b"\xc1") == 0
    assert fb.take_frame(frame(ids, robot="other")) == 0
    assert fb.take_frame(frame(ids, stamp=time.time() - 5.0)) == 0
    assert fb.take_frame(frame(ids, stamp=time.time() + 5.0)) == 0
    assert fb.take_frame(frame(ids, v=[0.0])) == 0  # a short column
    assert fb.take_frame(frame(["bot000", "bot000"])) == 0  # an id twice
    assert rejected(counters) == {
        "malformed": 1,
        "robot": 1,
        "stale": 1,
        "future": 1,
        "frame": 2,
    }
    assert not fb._pending and all(c.counts["commands"] == 0 for c in chans)
    assert all(c.mailbox.take() is None for c in chans)


def test_entries_go_to_their_robots():
    fb, chans, counters = make(n=4, others=1)
    ids = [c.id for c in chans] + ["ghost", "spook"]
    stop = [False, True, False, False, False, False, False]
    assert fb.take_frame(frame(ids, stop=stop)) == 4  # the udp robots; bot004 has its own
    assert set(fb._pending) == {0, 1, 2, 3}
    t0 = fb._pending[0][0]
    assert t0.stop is False and t0.v == pytest.approx(2.0 * 0.035) and t0.w == pytest.approx(0.0)
    assert fb._pending[1][0].stop is True
    own = chans[4].mailbox.take()
    assert own is not None and own.v == pytest.approx(0.07)
    assert all(c.counts["commands"] == 1 and c.active for c in chans)
    assert rejected(counters) == {"unknown_robot": 1}  # once per frame, for both
    assert counters.snapshot()[KEY]["received"] == 2


def test_a_fenced_entry_is_left_out_and_the_others_go():
    """Each entry goes through its robot's own fence: bot001 has heard an owner at epoch 5, so a
    frame at epoch 1 moves the other two robots and not it (refused, counted as fenced_epoch)."""
    fb, chans, counters = make(n=3, others=0)
    assert not chans[1].fenced("new-owner", 5, KEY)  # bot001 alone is taken over
    assert fb.take_frame(frame([c.id for c in chans], owner="old-owner", epoch=1)) == 2
    assert set(fb._pending) == {0, 2}
    assert chans[1].counts["commands"] == 0 and not chans[1].active
    assert rejected(counters) == {"fenced_epoch": 1}
    assert chans[1].fence.snapshot("bot001")["refused_by_reason"] == {"fenced_epoch": 1}


def test_an_unsent_entry_is_counted_dropped_and_replaced():
    fb, chans, counters = make(n=3, others=0)
    ids = [c.id for c in chans]
    fb.take_frame(frame(ids, wheels=1.0))
    fb.take_frame(frame(ids[:2], wheels=3.0))
    assert counters.snapshot()[KEY]["dropped"] == 2
    assert fb._pending[0][0].v == pytest.approx(3.0 * 0.035)
    assert fb._pending[2][0].v == pytest.approx(1.0 * 0.035)
    stops = [True] * 3
    fb.take_frame(frame(ids, stop=stops))  # a stop replacing a command: that command is lost
    fb.take_frame(frame(ids, stop=stops))  # a stop replacing a stop: nothing is
    assert counters.snapshot()[KEY]["dropped"] == 5
    assert all(t.stop for t, _ in fb._pending.values())


def test_the_sender_sends_every_robot_once_within_its_rate_cap():
    fb, chans, counters = make(n=3, others=0, bridge=BridgeConfig(send_rate_hz=20.0))
    t = threading.Thread(target=fb.send_loop)
    t.start()
    try:
        ids = [c.id for c in chans]
        fb.take_frame(frame(ids, wheels=1.0))
        time.sleep(0.01)
        fb.take_frame(frame(ids, wheels=2.0))  # within the 50 ms cap: held, then sent
        fb.take_frame(frame(ids[:1], stop=[True]))  # a stop is never held
        time.sleep(0.15)
    finally:
        fb.close()
        t.join(2)
    assert not t.is_alive()
    f0 = [f for _, f in chans[0].link.frames]
    assert [f.stop for f in f0] == [False, True]  # the held 2.0 replaced by the stop: dropped
    f1 = chans[1].link.frames
    assert [f.w_left for _, f in f1] == pytest.approx([1.0, 2.0])
    assert f1[1][0] - f1[0][0] >= 0.045  # the cap: 20 Hz
    assert counters.snapshot()[KEY]["dropped"] == 1
    assert fb.summary()["drops"] == [{"kind": "capped", "frame": 3, "entries": 1}]
    assert fb.summary()["dropped_capped"] == 1


def test_linkstats_stay_within_the_budget():
    n = 100
    fb, chans, _ = make(n=n, others=0, bridge=BridgeConfig(stats_rate_hz=5.0))
    assert fb.stats_period == pytest.approx(n / STATS_BUDGET_HZ)
    t0 = time.monotonic()
    for k in range(1001):  # 5 s in 5 ms ticks
        fb.tick(t0 + 0.005 * k)
    total = sum(c.stats_pub.n for c in chans)
    assert total <= STATS_BUDGET_HZ * 5.0 + n * 0.01
    assert all(c.stats_pub.n >= 2 for c in chans)  # every 2 s each
    few, chans2, _ = make(n=3, others=0, bridge=BridgeConfig(stats_rate_hz=5.0))
    t1 = time.monotonic()
    for k in range(201):  # 1 s: each robot at its own rate
        few.tick(t1 + 0.005 * k)
    assert [c.stats_pub.n for c in chans2] == [5, 5, 5]


def test_the_batch_limits_every_robot_as_its_own_channel_would():
    from adp_service.core.plant import Limits

    rng = __import__("random").Random(5)
    fb, chans, _ = make(n=40, others=0)
    solo, chans2, _ = make(n=40, others=0)
    with_acc = Limits(a_max=0.5)  # acceleration limits: each robot on its own (needs its dt)
    for c in (chans[3], chans2[3]):
        c.robot = RobotConfig(id=c.id, limits=with_acc)
    targets = []
    for k in range(40):
        v, w = rng.uniform(-2, 2), rng.uniform(-8, 8)
        if k == 7:
            v = float("nan")  # a stop, flagged clipped
        targets.append((k, Target(v, w, 1.0, k == 9)))
    fb.send_batch(targets)
    for i, t in targets:
        chans2[i].send(t)
    for a, b in zip(chans, chans2):
        fa, fb_ = a.link.frames[0][1], b.link.frames[0][1]
        assert fa == pytest.approx(fb_, abs=1e-12, nan_ok=False), a.id
        assert a.sent_vw == pytest.approx(b.sent_vw, abs=1e-12)
        assert a.counts == b.counts
    assert sum(c.counts["clipped"] for c in chans) > 10


def test_a_drop_is_described_by_how_long_the_target_waited():
    """The summary says when targets were replaced unsent and why: how long the replaced ones had
    waited for the sender and how far apart the two frames' poses were."""
    fb, chans, counters = make(n=3, others=0)
    ids = [c.id for c in chans]
    now = time.time()
    fb.take_frame(frame(ids, pose_time=now - 0.0183))
    time.sleep(0.01)
    fb.take_frame(frame(ids[:2], pose_time=now - 0.01))
    s = fb.summary()
    assert s["dropped_unsent"] == 2 and counters.snapshot()[KEY]["dropped"] == 2
    (note,) = s["drops"]
    assert note["kind"] == "unsent" and note["frame"] == 1 and note["entries"] == 2
    assert 0.0 <= note["age_ms"] < 1000.0
    assert 9.0 <= note["waited_ms"] < 1000.0
    assert note["pose_gap_ms"] == pytest.approx(8.3, abs=1e-6)
    t = threading.Thread(target=fb.send_loop)
    t.start()
    try:
        deadline = time.monotonic() + 5.0
        while fb._pending and time.monotonic() < deadline:
            time.sleep(0.001)
    finally:
        fb.close()
        t.join(5.0)
    assert not fb._pending and fb.summary()["sender_wait_ms_max"] >= note["waited_ms"]
    assert all(len(c.link.frames) == 1 for c in chans)


def test_a_first_frame_leaves_every_robots_resume_to_the_service_thread():
    """The intake hands the entries on and logs nothing: the next frames must not wait behind
    a hundred events; the service thread's next pass logs one resume per robot."""
    fb, chans, counters = make(n=12, others=1)
    seen = []
    fb.log.log = lambda kind, text, **kw: seen.append((kind, kw.get("robot")))
    fb.take_frame(frame([c.id for c in chans]))
    assert seen == [] and len(fb._pending) == 12 and all(c.active for c in chans)
    fb.tick(time.monotonic())
    assert seen == [("resume", c.id) for c in chans[:8]]  # a few a pass, not all at once
    fb.take_frame(frame([c.id for c in chans]))
    fb.tick(time.monotonic())
    fb.tick(time.monotonic())
    assert seen == [("resume", c.id) for c in chans]  # none again while commands keep coming


def test_frames_that_come_together_are_all_sent_while_a_sender_runs(monkeypatch):
    """Ten CommandFrames back to back, as a stall on the way delivers them: the intake waits for
    the sender to take each one's entries (here up to 1 s, however loaded the host), so none is
    replaced unsent; a robot's later ones wait out its rate cap and the newest is sent."""
    import robot_bridge.fleet as fleet

    monkeypatch.setattr(fleet, "HANDOFF_WAIT", 1.0)
    fb, chans, counters = make(n=3, others=0, bridge=BridgeConfig(send_rate_hz=1000.0))
    t = threading.Thread(target=fb.send_loop)
    t.start()
    try:
        ids = [c.id for c in chans]
        for k in range(10):
            fb.take_frame(frame(ids, wheels=1.0 + k))
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and any(
            not c.link.frames or c.link.frames[-1][1].w_left != 10.0 for c in chans
        ):
            time.sleep(0.002)
    finally:
        fb.close()
        t.join(5)
    assert not t.is_alive()
    s = fb.summary()
    assert s["dropped_unsent"] == 0 and all(d["kind"] == "capped" for d in s["drops"])
    for c in chans:
        wl = [f.w_left for _, f in c.link.frames]
        assert wl[0] == 1.0 and wl[-1] == 10.0 and wl == sorted(wl)
    assert counters.snapshot()[KEY].get("dropped", 0) == s["dropped_capped"]


def test_without_a_sender_the_intake_never_waits(monkeypatch):
    import robot_bridge.fleet as fleet

    monkeypatch.setattr(fleet, "HANDOFF_WAIT", 5.0)
    fb, chans, counters = make(n=3, others=0)
    t0 = time.monotonic()
    fb.take_frame(frame([c.id for c in chans]))
    fb.take_frame(frame([c.id for c in chans]))
    assert time.monotonic() - t0 < 2.0 and fb.summary()["dropped_unsent"] == 3


def _logged(tick, rid, log):
    def logged(now):
        log.append((now, rid))
        tick(now)

    return logged


def test_the_timers_are_looked_at_only_when_one_may_be_due(monkeypatch):
    """The service pass looks at the channels' timers only once one may be due (a keepalive, a
    command timeout): the same channels ticked at the same passes as a pass over every channel
    every time, far fewer looks."""
    import robot_bridge.channel as channel_mod
    import robot_bridge.fleet as fleet_mod

    clock = [time.monotonic()]

    class _Clock:  # the passes' monotonic times, for the channels and the intake
        monotonic = staticmethod(lambda: clock[0])
        time = staticmethod(time.time)

    monkeypatch.setattr(channel_mod, "time", _Clock)
    monkeypatch.setattr(fleet_mod, "time", _Clock)
    looks = [0]
    due = RobotChannel.due

    def counted(self, now):
        looks[0] += 1
        return due(self, now)

    monkeypatch.setattr(RobotChannel, "due", counted)
    t0 = clock[0]
    runs = []
    for every_pass in (True, False):
        fb, chans, _ = make(n=5, others=0, bridge=BridgeConfig(keepalive_hz=10.0, cmd_timeout=0.3))
        ticked = []
        for c in chans:
            c.tick = _logged(c.tick, c.id, ticked)
        ids = [c.id for c in chans]
        looks[0] = 0
        for k in range(400):  # 2 s in 5 ms passes
            clock[0] = t0 + 0.005 * k
            if k in (0, 20, 21, 22):  # robots 0-2 driven, then silent: keepalives, then stop
                fb.take_frame(frame(ids[:3]))
            if k == 130:  # robot 3 driven once, later
                fb.take_frame(frame(ids[3:4]))
            if fb._pending:
                batch, fb._pending = fb._pending, {}
                fb.send_batch([(i, t) for i, (t, _) in batch.items()])
            if every_pass:
                fb._scan_at = 0.0
            fb.tick(clock[0])
        frames = [[(f.stop, f.keepalive) for _, f in c.link.frames] for c in chans]
        runs.append((ticked, frames, looks[0]))
    (ticked_all, frames_all, looks_all), (ticked, frames_, looks_) = runs
    assert ticked == ticked_all and frames_ == frames_all
    assert frames_all[0][:4] == [(False, False)] * 4 and (True, False) in frames_all[0]
    k3 = frames_all[3].index((False, False))  # its keepalives stopped, driven, then stopped
    assert set(frames_all[3][:k3]) == {(True, True)} and (True, False) in frames_all[3][k3:]
    assert set(frames_all[4]) == {(True, True)} and len(frames_all[4]) >= 15  # idle throughout
    assert looks_all == 400 * 5 and looks_ < looks_all / 4


def test_the_service_thread_keeps_off_while_a_batch_goes_out():
    """While the sender puts a batch on the wire (every robot's link.send within it), the
    service thread neither reads replies nor ticks; a drain under way stops when a batch
    starts; once the batch is out the pass runs; a batch that never ends holds it 20 ms at
    most."""

    class _Drained(_Shared):
        def __init__(self):
            super().__init__()
            self.drains: list[tuple[float, bool]] = []

        def drain(self, go_on=None):
            self.drains.append((time.monotonic(), go_on is not None))
            return 0

    fb, chans, _ = make(n=3, others=0)
    seen = []
    for c in chans:
        c.link.send = lambda f, frames=c.link.frames: (
            seen.append(fb._quiet.is_set()),
            frames.append((time.monotonic(), f)),
        )
    sender = threading.Thread(target=fb.send_loop)
    sender.start()
    try:
        fb.take_frame(frame([c.id for c in chans]))
        deadline = time.monotonic() + 5.0
        while len(seen) < 3 and time.monotonic() < deadline:
            time.sleep(0.001)
        assert seen == [False] * 3  # inside the batch: not quiet
        deadline = time.monotonic() + 5.0
        while not fb._quiet.is_set() and time.monotonic() < deadline:
            time.sleep(0.001)
        assert fb._quiet.is_set()  # the batch is out
    finally:
        fb.close()
        sender.join(5)
    shared = _Drained()
    fb.shared = shared
    stopping = threading.Event()
    fb._quiet.clear()  # a batch going out
    svc = threading.Thread(target=fb.service, args=(stopping,))
    t0 = time.monotonic()
    svc.start()
    try:
        time.sleep(0.005)
        held = list(shared.drains)
        fb._quiet.set()
        deadline = time.monotonic() + 5.0
        while not shared.drains and time.monotonic() < deadline:
            time.sleep(0.001)
        freed = time.monotonic()
        fb._quiet.clear()  # a batch that does not end: the pass goes on 20 ms later
        n = len(shared.drains)
        deadline = time.monotonic() + 5.0
        while len(shared.drains) == n and time.monotonic() < deadline:
            time.sleep(0.001)
    finally:
        stopping.set()
        fb._quiet.set()
        svc.join(5)
    assert held == [] and not svc.is_alive()
    assert shared.drains[0][1]  # a drain told to stop when a batch starts
    late = [t for t, bounded in shared.drains[n:] if not bounded]
    assert late and late[0] - max(freed, t0) >= 0.015  # after the 20 ms wait, read anyway
