"""The robot end of the link and the mocap model, without sockets."""

from __future__ import annotations

import numpy as np
import pytest

from adp_service.config import SimConfig
from robot_bridge.links.udp.codec import Command, LinkError, decode_reply, encode_command
from robot_bridge.links.udp.robot import CommandGate, LatencyStats
from sim_robot.base import BaseState
from sim_robot.mocap import MocapModel

KEY = b"k" * 32
NOW = 1_700_000_000.0
STATE = BaseState.at(1.0, 2.0, 0.5)


def frame(seq, t=NOW, key=KEY, **kw):
    c = dict(robot="qbot1", seq=seq, send_time=t, pose_time=t - 0.02, w_left=1.0, w_right=2.0)
    c.update(kw)
    return encode_command(Command(**c), key)


def test_accepts_replies_and_records_latency():
    a = CommandGate("qbot1", KEY, cmd_timeout=0.5)
    res = a.handle(frame(1), STATE, NOW + 0.005, 100.0)
    assert res.command.w_right == 2.0
    rep = decode_reply(res.reply, KEY, "qbot1")
    assert rep.seq == 1 and (rep.x, rep.y, rep.theta) == (1.0, 2.0, 0.5) and not rep.stopped
    a.handle(
        frame(2, keepalive=True), STATE, NOW + 0.01, 100.01
    )  # keepalives carry no new decision
    a.handle(frame(3, pose_time=0.0), STATE, NOW + 0.01, 100.01)  # not made from a pose
    s = a.summary()
    assert s["frames_accepted"] == 3
    assert s["latency_ms"]["n"] == 1 and s["latency_ms"]["p50"] == pytest.approx(25.0, abs=1e-3)


def test_rejects_are_counted_by_reason():
    a = CommandGate("qbot1", KEY, cmd_timeout=0.5)
    assert isinstance(a.handle(frame(5, key=b"x" * 32), STATE, NOW, 0.0), LinkError)
    assert isinstance(a.handle(frame(5)[:50], STATE, NOW, 0.0), LinkError)
    a.handle(frame(5), STATE, NOW, 0.0)
    assert isinstance(a.handle(frame(5), STATE, NOW, 0.0), LinkError)
    assert isinstance(a.handle(frame(6, t=NOW - 5), STATE, NOW, 0.0), LinkError)
    assert a.summary()["rejected_by_reason"] == {
        "bad_tag": 1,
        "truncated": 1,
        "replay": 1,
        "stale_time": 1,
    }
    assert a.summary()["frames_accepted"] == 1


def test_frames_older_than_the_watchdog_are_refused():
    # issue 11 item 6: a frame held back 0.8 s by a relay must not restart wheels stopped at 0.5 s
    a = CommandGate("qbot1", KEY, cmd_timeout=0.5)
    inside = a.handle(frame(1), STATE, NOW + 0.45, 0.0)
    assert not isinstance(inside, LinkError)
    late = a.handle(frame(2), STATE, NOW + 0.8, 0.35)
    assert isinstance(late, LinkError) and late.reason == "stale_time"
    ahead = a.handle(frame(3, t=NOW + 1.4), STATE, NOW + 0.8, 0.35)  # the window is both ways
    assert isinstance(ahead, LinkError) and ahead.reason == "stale_time"
    assert a.summary()["rejected_by_reason"] == {"stale_time": 2}
    # a narrower window holds; a wider one than the watchdog is refused, naming both
    narrow = CommandGate("qbot1", KEY, cmd_timeout=0.5, window=0.2)
    assert isinstance(narrow.handle(frame(1), STATE, NOW + 0.3, 0.0), LinkError)
    with pytest.raises(ValueError, match=r"window 0.8 s exceeds the watchdog's cmd_timeout 0.5 s"):
        CommandGate("qbot1", KEY, cmd_timeout=0.5, window=0.8)


@pytest.mark.parametrize("table", ["agent", "sim"])
def test_a_frame_window_wider_than_the_watchdog_is_refused_at_load(tmp_path, table):
    from adp_service.config import ConfigError, load_config

    path = tmp_path / "lab.toml"
    base = '[[robots]]\nid = "qbot1"\n'
    path.write_text(f"[{table}]\ncmd_timeout = 0.4\nframe_window = 0.8\n" + base)
    with pytest.raises(
        ConfigError,
        match=rf"{table}\.frame_window \(0.8 s\) exceeds "
        rf"{table}\.cmd_timeout \(0.4 s\)",
    ):
        load_config(path)
    path.write_text(f"[{table}]\ncmd_timeout = 0.4\nframe_window = 0.4\n" + base)
    assert getattr(load_config(path), table).frame_window == 0.4


def test_watchdog_counts_transitions_only():
    a = CommandGate("qbot1", KEY, cmd_timeout=0.5)
    assert not a.watchdog(10.0)  # never commanded: stopped already, not a watchdog stop
    a.handle(frame(1), STATE, NOW, 10.0)
    assert not a.watchdog(10.5)
    assert a.watchdog(10.51)
    assert not a.watchdog(11.0)  # once per transition
    a.handle(frame(2, t=NOW + 1), STATE, NOW + 1, 11.0)
    assert a.watchdog(11.6)
    assert a.summary()["watchdog_stops"] == 2


def test_latency_stats_reservoir():
    s = LatencyStats(capacity=100)
    assert s.summary() == {"p50": None, "p99": None, "max": None, "n": 0, "p25": None, "p75": None}
    for v in range(1000):
        s.add(float(v))
    out = s.summary()
    assert out["n"] == 1000 and out["max"] == 999.0 and 300 < out["p50"] < 700


def test_mocap_latency_holds_captures():
    m = MocapModel(SimConfig(latency=0.05))
    m.capture(NOW, 1.0, 2.0, 0.1)
    assert m.due(NOW + 0.049) == []
    assert m.next_due() == pytest.approx(NOW + 0.05)
    (cap,) = m.due(NOW + 0.05)
    assert (cap.x, cap.y, cap.theta, cap.time) == (1.0, 2.0, 0.1, NOW)


def test_mocap_noise_is_seeded_and_theta_wrapped():
    def take(seed):
        m = MocapModel(SimConfig(noise=(0.01, 0.02, 0.03), seed=seed))
        return np.array([m.capture(NOW + i, 0.0, 0.0, 3.1)[2:5] for i in range(2000)])

    a, b = take(7), take(7)
    assert np.array_equal(a, b) and not np.array_equal(a, take(8))
    assert np.std(a[:, 0]) == pytest.approx(0.01, rel=0.1) and np.std(a[:, 1]) == pytest.approx(
        0.02, rel=0.1
    )
    assert np.all(np.abs(a[:, 2]) <= np.pi)


def test_mocap_dropout_rate():
    m = MocapModel(SimConfig(dropout=0.2, seed=3))
    for i in range(5000):
        m.capture(NOW + i * 0.01, 0.0, 0.0, 0.0)
    published = m.due(NOW + 100.0)
    assert m.dropped / m.captured == pytest.approx(0.2, abs=0.02)
    assert len(published) == m.captured - m.dropped
    seqs = [c.seq for c in published]
    assert seqs == sorted(seqs) and seqs[-1] >= len(published)  # dropouts show as gaps


@pytest.mark.parametrize(
    "toml,msg",
    [
        (b"[sim]\nenabled = false\n", "sim.enabled is false"),
        # Refused by the typed config itself, with the field's path:
        (b"[sim]\nseed = -1\n", r"Expected `int` >= 0 - at `\$.sim.seed`"),
        (b"[sim]\ndisturbance = [nan, 0.0]\n", r"at `\$.sim.disturbance\[0\]`"),
        (b'[[robots]]\nid = "r1"\nx0 = [inf, 0.0, 0.0]\n', r"at `\$.robots\[0\].x0\[0\]`"),
    ],
)
def test_sim_refuses_configs_it_cannot_run(toml, msg):
    from adp_service.config import ConfigError, decode_config
    from sim_robot.node import check_config

    with pytest.raises(ConfigError, match=msg):
        check_config(decode_config(toml))
    check_config(decode_config(b""))
