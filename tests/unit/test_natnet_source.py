"""NatNet frames to poses without sockets: body matching, tracking, capture times; and the pose
sink."""

from __future__ import annotations

import math

import pytest

from adp_service.config import ConfigError, MocapConfig, RobotConfig
from adp_service.messages import Pose, decode_as
from adp_service.mocap import natnet as nn
from adp_service.mocap.frames import FloorPose, body_quaternion, world_position
from adp_service.mocap.natnet_source import NatNetSource, body_targets
from adp_service.mocap.sink import PoseSink
from adp_service.runtime import Counters, EventLog, RejectLog

HZ = 10_000_000
OFFSET = 1.7e9  # Unix time minus server time


class Rig:
    """A NatNetSource on a fake clock, publishing into a list."""

    def __init__(self, robots, clock_hz=HZ, event_interval=0.0, frames=None, per_robot=True):
        self.events = []
        self.log = EventLog(None, "mocap", publish=lambda **e: self.events.append(e), echo=False)
        self.counters = Counters()
        self.now = OFFSET + 1000.0
        self.sent = []
        self.sink = PoseSink(
            {r.id: r.mocap_body or r.id for r in robots},
            (lambda robot, payload: self.sent.append(decode_as(Pose, payload)))
            if per_robot
            else None,
            RejectLog(self.log, self.counters, interval=0.0),
            clock=lambda: self.now,
            event_interval=event_interval,
        )
        self.src = NatNetSource(
            MocapConfig(kind="natnet", multicast=""), robots, "y", self.sink, self.log, frames
        )
        self.src.client.info = nn.ServerInfo(
            "Motive", (3, 1, 0, 0), (4, 1, 0, 0), clock_hz=clock_hz
        )
        self.src.client.version = (4, 1)
        self.t = 1000.0

    def body(self, rid, x, y, theta, tracked=True):
        return nn.RigidBody(
            rid, *world_position(x, y, "y", 0.1), *body_quaternion(theta, "y"), tracked=tracked
        )

    def frame(self, *bodies, latency=0.004, delay=0.0002, params=0, hires=True, number=1):
        """A frame captured at server time self.t, sent ``latency`` later, arriving ``delay`` after
        that."""
        tx = self.t + latency
        f = nn.Frame(
            frame=number,
            bodies=bodies,
            timestamp=self.t - 1000.0,
            mid_exposure=round(self.t * HZ) if hires else 0,
            data_received=0,
            transmit=round(tx * HZ) if hires else 0,
            params=params,
        )
        self.now = tx + OFFSET + delay
        self.src._on_frame(f, self.now)
        self.t += 1 / 120


def robots(*specs):
    return [RobotConfig(id=rid, mocap_body=body) for rid, body in specs]


def test_bodies_match_by_streaming_id_at_once_and_by_name_after_the_model_definitions():
    rig = Rig(robots(("qbot1", None), ("qbot2", "7")))
    rig.src.client._want_models = False
    rig.frame(rig.body(1, 0.5, 0.0, 0.0), rig.body(7, 1.0, 2.0, 0.5))
    assert [p.robot for p in rig.sent] == ["qbot2"] and rig.sink.unmatched_bodies == 1
    assert (
        rig.src.client._want_models
    )  # an unknown ID while names are to be matched: ask for the names
    rig.src._on_models(nn.ModelDefs({1: "qbot1", 7: "RigidBody7", 9: "wand"}))
    rig.frame(rig.body(1, 0.5, 0.0, 0.0), rig.body(7, 1.0, 2.0, 0.5), rig.body(9, 0, 0, 0))
    assert [p.robot for p in rig.sent[1:]] == ["qbot1", "qbot2"] and rig.sink.unmatched_bodies == 2
    assert any(
        "tracking qbot1 = rigid body 1; qbot2 = rigid body 7" in e["text"] for e in rig.events
    )


def test_pose_values_seq_and_capture_time():
    rig = Rig(robots(("qbot1", "3")))
    rig.frame(rig.body(3, 1.25, -0.5, 2.0), latency=0.004, delay=0.0002)
    (p,) = rig.sent
    assert (p.x, p.y, p.theta) == pytest.approx((1.25, -0.5, 2.0), abs=1e-6)
    assert p.seq == 1 and p.schema == 1
    # mid-exposure on the server clock, mapped with the offset seen on arrival (which includes the
    # 0.2 ms delay)
    assert p.capture_time == pytest.approx(OFFSET + 1000.0 + 0.0002, abs=1e-6)
    rig.frame(rig.body(3, 1.25, -0.5, 2.0), delay=0.00005)  # a faster arrival tightens the offset
    assert rig.sent[1].seq == 2 and rig.sent[1].capture_time == pytest.approx(
        OFFSET + 1000.0 + 1 / 120 + 0.00005, abs=1e-6
    )
    assert rig.src.time_mode == "mid_exposure"


def test_software_timestamps_when_there_is_no_host_clock():
    rig = Rig(robots(("qbot1", "3")), clock_hz=None)
    rig.frame(rig.body(3, 0, 0, 0), hires=False)
    assert rig.src.time_mode == "software"
    # the offset absorbs the server's latency: the capture time is the arrival of the best frame
    assert rig.sent[0].capture_time == pytest.approx(rig.now, abs=1e-6)


def test_time_mode_change_restarts_the_clock_and_says_so():
    rig = Rig(robots(("qbot1", "3")))
    rig.frame(rig.body(3, 0, 0, 0))
    rig.frame(rig.body(3, 0, 0, 0), hires=False)
    assert rig.src.time_mode == "software"
    assert any("capture times now from software" in e["text"] for e in rig.events)


def test_untracked_bodies_are_skipped_and_reported_once_per_loss():
    rig = Rig(robots(("qbot1", "3")))
    rig.frame(rig.body(3, 0, 0, 0))
    for _ in range(5):
        rig.frame(rig.body(3, 0, 0, 0, tracked=False))
    rig.frame(rig.body(3, 0, 0, 0))
    s = rig.sink.stats()
    assert s["untracked_skipped"] == 5 and s["bodies_published"] == 2 and s["frames"] == 7
    kinds = [e["text"] for e in rig.events if e["kind"] == "tracking"]
    assert kinds == [
        "qbot1 (3): tracked, publishing poses",
        "qbot1 (3): tracking lost; poses withheld until it is back",
        "qbot1 (3): tracked, publishing poses",
    ]


def test_a_flickering_body_does_not_flood_the_event_log():
    rig = Rig(robots(("qbot1", "3")), event_interval=1.0)
    for i in range(40):
        rig.frame(rig.body(3, 0, 0, 0, tracked=i % 2 == 0))
    assert len([e for e in rig.events if e["kind"] == "tracking"]) == 2
    assert rig.sink.stats()["untracked_skipped"] == 20


def test_tilted_body_is_refused_per_body_not_per_packet():
    rig = Rig(robots(("qbot1", "3")))
    q = (0.0, 0.0, math.sin(math.radians(40)), math.cos(math.radians(40)))  # nose 80° up (Y-up)
    rig.frame(nn.RigidBody(3, 0, 0, 0, *q))
    s = rig.sink.stats()
    assert (
        s["rejected"] == {"tilt": 1}
        and s["robots"]["qbot1"]["rejected"] == {"tilt": 1}
        and not rig.sent
    )
    c = rig.counters.snapshot()["natnet/127.0.0.1:1510"]
    assert c["received"] == 1 and c["rejected"] == 0  # the frame itself was fine


def test_models_changed_flag_asks_for_the_names_again():
    rig = Rig(robots(("qbot1", "3")))
    rig.src.client._want_models = False
    rig.frame(rig.body(3, 0, 0, 0), params=0x02)
    assert rig.src.client._want_models


def test_a_configured_body_missing_from_motive_is_reported():
    rig = Rig(robots(("qbot1", None)))
    rig.src._on_models(nn.ModelDefs({1: "RigidBody 1"}))
    assert any(
        e["level"] == "warn" and "qbot1 (qbot1)" in e["text"] and "mocap_body" in e["text"]
        for e in rig.events
    )


def test_body_targets():
    by_id, by_name, labels = body_targets(robots(("a", None), ("b", "12"), ("c", "Robot C")))
    assert by_id == {12: "b"} and by_name == {"a": "a", "Robot C": "c"}
    assert labels == {"a": "a", "b": "rigid body 12", "c": "Robot C"}
    with pytest.raises(ConfigError, match="both track mocap body"):
        body_targets(robots(("a", "x"), ("b", "x")))


def test_bad_multicast_group_is_a_config_error():
    with pytest.raises(ConfigError, match="not an IPv4 multicast group"):
        NatNetSource(
            MocapConfig(kind="natnet", multicast="10.0.0.1"), robots(("a", None)), "y", None, None
        )


class TestSink:
    def make(self, now=100.0):
        self.now = now
        self.sent = []
        log = EventLog(None, "mocap", echo=False)
        self.counters = Counters()
        return PoseSink(
            {"r": "r"},
            lambda robot, payload: self.sent.append(decode_as(Pose, payload)),
            RejectLog(log, self.counters),
            clock=lambda: self.now,
        )

    def test_order_and_clock_checks(self):
        s = self.make()
        assert s.publish("k", "r", FloorPose(0, 0, 0), 99.99)
        assert not s.publish("k", "r", FloorPose(0, 0, 0), 99.99)  # not after the last one
        assert not s.publish("k", "r", FloorPose(0, 0, 0), 98.5)  # 1.5 s old: clocks out of sync
        assert not s.publish("k", "r", FloorPose(0, 0, 0), 101.5)  # 1.5 s ahead
        assert s.publish("k", "r", FloorPose(1, 2, 3), 100.0)
        st = s.stats()
        assert st["rejected"] == {"order": 1, "clock": 2} and st["bodies_published"] == 2
        assert [p.seq for p in self.sent] == [1, 2] and self.sent[1].stamp == 100.0
        assert st["robots"]["r"]["capture_to_publish_ms"]["n"] == 2

    def test_packet_rejects_are_counted_per_key(self):
        s = self.make()
        s.reject("k", "truncated", "cut")
        s.frame("k")
        c = self.counters.snapshot()["k"]
        assert (c["received"], c["rejected"], c["rejected_by_reason"]) == (2, 1, {"truncated": 1})
        assert s.stats()["rejected_total"] == 1
