"""The mirror's intake: its Zenoh callback only queues, its queue is bounded in bytes, and its
end is bounded in time.

A real in-process Zenoh session (no sockets: local delivery) hands real samples to
``_Mirror.on_sample``; the worker writes a real ``.rrd`` that is read back.
"""

from __future__ import annotations

import time

import pytest

from adp_service import messages as m
from adp_service import mirror as mirror_mod
from adp_service.config import Config
from adp_service.keys import Keys
from adp_service.runtime import Counters, EventLog
from tests.samples import pose


@pytest.fixture
def session():
    import zenoh

    conf = zenoh.Config.from_json5(
        '{mode: "peer", listen: {endpoints: []}, '
        "scouting: {multicast: {enabled: false}, gossip: {enabled: false}}}"
    )
    s = zenoh.open(conf)
    yield s
    s.close()


def _mirror(tmp_path, session):
    """A mirror recording to ``tmp_path/file.rrd``, subscribed on ``session``, worker not
    started."""
    import rerun as rr
    import zenoh

    cfg = Config()
    rec = rr.RecordingStream("adp-service", recording_id="intake")
    rec.save(tmp_path / "file.rrd")
    counters = Counters()
    mir = mirror_mod._Mirror(cfg, rec, EventLog(tmp_path, "mirror", echo=False), counters)
    sub = session.declare_subscriber(
        Keys(cfg.prefix).all, zenoh.handlers.Callback(mir.on_sample, indirect=False)
    )
    return cfg, rec, mir, sub


def _put_poses(session, cfg, n: int) -> int:
    """Publish ``n`` poses of the default robot; the size of one payload."""
    key = Keys(cfg.prefix).pose(cfg.robots[0].id)
    size = 0
    for i in range(n):
        payload = m.encode(pose(time.time(), robot=cfg.robots[0].id, seq=i + 1))
        size = len(payload)
        session.put(key, payload)
    return size


def _received(counters, key):
    return counters.snapshot().get(key, {"received": 0, "dropped": 0, "rejected_by_reason": {}})


def _finish(mir, sub, rec, key):
    """Start the worker if it is not running, stop the mirror, close the file; the key's
    counters."""
    if not mir._worker.is_alive():
        mir.start()
    sub.undeclare()
    mir.stop()
    rec.flush()
    rec.disconnect()
    return _received(mir.counters, key)


def _poses_in(path):
    from rerun.chunk import RrdReader

    n = 0
    for ch in RrdReader(path).stream():
        if not ch.is_static and ch.entity_path == "/world/qbot1/robot":
            n += ch.num_rows
    return n


def test_the_callback_only_queues_and_the_worker_decodes_and_logs(tmp_path, session):
    cfg, rec, mir, sub = _mirror(tmp_path, session)
    key = Keys(cfg.prefix).pose(cfg.robots[0].id)
    _put_poses(session, cfg, 20)
    session.put(key, b"\x01garbage")  # refused by the worker, not by the callback
    assert mir.queue.qsize() == 21
    assert _received(mir.counters, key)["received"] == 0  # nothing decoded or counted yet
    c = _finish(mir, sub, rec, key)
    assert c["received"] == 21 and c["dropped"] == 0
    assert sum(c["rejected_by_reason"].values()) == 1
    assert mir.logger.logged[key] == 20


def test_the_queue_is_bounded_in_bytes_and_what_it_drops_is_counted(tmp_path, session, monkeypatch):
    cfg, rec, mir, sub = _mirror(tmp_path, session)
    key = Keys(cfg.prefix).pose(cfg.robots[0].id)
    size = len(m.encode(pose(time.time(), robot=cfg.robots[0].id)))
    monkeypatch.setattr(mirror_mod, "QUEUE_BYTES", 5 * size + size // 2)
    _put_poses(session, cfg, 12)
    assert mir.queue.qsize() == 5  # 5 payloads fit, the 6th would pass the budget
    mir.start()
    # once the worker has taken them, the budget is free again
    deadline = time.monotonic() + 10.0
    while mir.queue.qsize() and time.monotonic() < deadline:
        time.sleep(0.01)
    _put_poses(session, cfg, 3)
    c = _finish(mir, sub, rec, key)
    assert c["received"] == 15 and c["dropped"] == 7
    assert mir.logger.logged[key] == 8


def test_the_end_drains_for_at_most_the_budget_and_still_closes_the_file(
    tmp_path, session, monkeypatch
):
    cfg, rec, mir, sub = _mirror(tmp_path, session)
    key = Keys(cfg.prefix).pose(cfg.robots[0].id)
    monkeypatch.setattr(mirror_mod, "DRAIN_BUDGET", 0.0)
    _put_poses(session, cfg, 3000)
    sub.undeclare()
    mir.start()
    t0 = time.monotonic()
    mir.stop()
    took = time.monotonic() - t0
    rec.flush()
    rec.disconnect()
    c = _received(mir.counters, key)
    logged = mir.logger.logged.get(key, 0)
    assert c["received"] == 3000
    assert c["dropped"] > 0 and logged + c["dropped"] == 3000  # nothing unaccounted for
    assert took < 5.0  # generous: the worker stops at its first pass over the budget
    assert _poses_in(tmp_path / "file.rrd") == logged  # the file is complete and readable


def test_the_launcher_waits_for_the_mirror_longer_than_the_mirror_may_take():
    from adp_service.launcher import STOP_TIMEOUT, STOP_TIMEOUTS

    join = mirror_mod.DRAIN_BUDGET + 5.0  # _Mirror.stop's default timeout
    flush = 2 * mirror_mod.CLOSE_FLUSH  # the file and the live stream
    assert STOP_TIMEOUTS["mirror"] > join + flush > STOP_TIMEOUT


def test_a_writer_that_does_not_catch_up_is_counted_and_logged_once(tmp_path, session):
    import json

    cfg, rec, mir, sub = _mirror(tmp_path, session)

    class SlowFile:  # the recording's flush timing out, as the SDK raises it
        def flush(self, timeout_sec):
            raise RuntimeError(f"flush timed out after {timeout_sec} s")

    mir.rec = SlowFile()
    mir._sync()
    mir._sync()
    sub.undeclare()
    rec.disconnect()
    assert mir.sync_timeouts == 2
    events = [json.loads(ln) for ln in (tmp_path / "events.jsonl").read_text().splitlines()]
    slow = [e for e in events if e["kind"] == "slow_recording"]
    assert len(slow) == 1 and slow[0]["level"] == "warn" and "timed out" in slow[0]["text"]


def test_the_queues_high_water_mark_is_in_the_stats(tmp_path, session):
    cfg, rec, mir, sub = _mirror(tmp_path, session)
    key = Keys(cfg.prefix).pose(cfg.robots[0].id)
    size = _put_poses(session, cfg, 7)
    assert mir.queue_peak == (7 * size, 7)
    _finish(mir, sub, rec, key)
    stats = mir.stats(cfg, tmp_path / "file.rrd", "intake")
    assert stats["queue_peak"] == {"bytes": 7 * size, "samples": 7}  # a peak, not the level
    assert stats["heap_trim_s"] >= 0.0
