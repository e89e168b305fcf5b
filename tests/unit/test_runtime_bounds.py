"""Per-key state of a node stays bounded however many keys arrive."""

from adp_service.runtime import OTHER_KEYS, Counters, EventLog, RejectLog


def test_counters_keep_reserved_and_the_first_keys_and_fold_the_rest():
    c = Counters(max_keys=3)
    c.reserve(["lab/robots/r1/pose"])
    for i in range(10_000):
        c.reject(f"lab/junk/{i}", "malformed")
    c.ok("lab/robots/r1/pose")  # reserved: counted on its own although it came after the flood
    c.drop("lab/junk/0")
    snap = c.snapshot()
    assert sorted(snap) == sorted(
        [OTHER_KEYS, "lab/junk/0", "lab/junk/1", "lab/junk/2", "lab/robots/r1/pose"]
    )
    assert snap[OTHER_KEYS]["rejected_by_reason"] == {"malformed": 9_997}
    assert snap["lab/junk/0"] == {
        "received": 1,
        "rejected": 1,
        "rejected_by_reason": {"malformed": 1},
        "dropped": 1,
    }
    assert snap["lab/robots/r1/pose"]["received"] == 1
    assert sum(v["received"] for v in snap.values()) == 10_001


def test_reject_log_throttles_folded_keys_together(tmp_path):
    log = EventLog(tmp_path, "t", echo=False)
    rl = RejectLog(log, Counters(max_keys=2), interval=60.0)
    for i in range(5_000):
        rl.reject(f"lab/junk/{i}", "malformed", "bad")
    log.close()
    lines = (tmp_path / "events.jsonl").read_text().splitlines()
    assert len(lines) == 3  # junk/0, junk/1, then everything else as one throttled key
    assert len(rl._last) == 3
