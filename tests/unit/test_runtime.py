"""Shared node pieces (adp_service.runtime): angle wrap, throttled reject logs, run folders."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from adp_service.core.geometry import wrap_angle as wrap_pi
from adp_service.runtime import Counters, EventLog, RejectLog, new_run_dir


@given(st.floats(min_value=-1e4, max_value=1e4))
def test_wrap_pi_range_and_equivalence(a):
    r = wrap_pi(a)
    assert -math.pi < r <= math.pi
    assert math.cos(r) == pytest.approx(math.cos(a), abs=1e-9) and math.sin(r) == pytest.approx(
        math.sin(a), abs=1e-9
    )


def test_wrap_pi_keeps_values_inside_exactly():
    for a in (0.1, -3.0, math.pi, 1e-300):
        assert wrap_pi(a) == a
    assert wrap_pi(-math.pi) == math.pi and wrap_pi(3 * math.pi) == pytest.approx(math.pi)


class Recorder(EventLog):
    def __init__(self):
        super().__init__(None, "test", echo=False)
        self.records = []

    def log(self, kind, text, level="info", robot="", **fields):
        self.records.append((kind, text, level, robot))


def test_reject_log_counts_all_logs_few():
    log, counters = Recorder(), Counters()
    rl = RejectLog(log, counters, interval=60.0)
    for _ in range(50):
        rl.reject("k", "bad_tag", "tag does not match", robot="r1")
    rl.reject("k", "replay", "old", robot="r1")
    snap = counters.snapshot()["k"]
    assert snap["rejected"] == 51 and snap["rejected_by_reason"] == {"bad_tag": 50, "replay": 1}
    assert [r[0] for r in log.records] == ["reject", "reject"]
    rl.interval = 0.0
    rl.reject("k", "bad_tag", "again")
    assert "(+49 more not logged)" in log.records[-1][1]


def test_new_run_dir_is_fresh(tmp_path):
    a, b = new_run_dir(tmp_path, "bridge"), new_run_dir(tmp_path, "bridge")
    assert a != b and a.is_dir() and b.is_dir() and a.name.endswith("-bridge")


def test_counters_ok_each_counts_as_ok_key_by_key():
    """Many keys counted in one call: the same counts, and the same keys folded into
    OTHER_KEYS past max_keys (in the order given), as ok() one key at a time."""
    keys = {f"udp/10.0.0.{k}:9000": 1 + k % 3 for k in range(8)}
    one, each = Counters(max_keys=5), Counters(max_keys=5)
    for c in (one, each):
        c.reserve(["udp/10.0.0.7:9000"])
        c.ok("udp/shared")
    for key, n in keys.items():
        one.ok(key, n)
    each.ok_each(keys)
    each.ok_each({})
    assert each.snapshot() == one.snapshot()
    assert "udp/10.0.0.7:9000" in each.snapshot() and len(each.snapshot()) == 7
