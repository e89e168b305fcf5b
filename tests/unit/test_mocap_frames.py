"""PoseFrames from the motion-capture sources, without sockets: the assembly of the columns
(:class:`FrameAssembler`), their publication (:class:`FrameSink`) and the NatNet source on
frames."""

from __future__ import annotations

import math

import pytest

from adp_service.messages import PoseFrame, check_frame, decode_as
from adp_service.mocap import natnet as nn
from adp_service.mocap.assemble import FrameAssembler, FrameColumns
from adp_service.mocap.frames import FloorPose
from adp_service.mocap.sink import FrameSink

from .test_natnet_source import OFFSET, Rig, robots

T0 = 1.7e9


class TestAssemblerOnCaptures:
    """NatNet: the source updates a frame's bodies, then takes it with its capture time."""

    def test_columns_follow_the_ids_and_a_body_not_brought_is_invalid(self):
        a = FrameAssembler(["a", "b", "c"], 0.2)
        a.update("c", 3.0, 3.5, -1.0, T0)
        a.update("a", 1.0, 1.5, 0.5, T0)
        f = a.take(T0, 41)
        assert f.frame == 41 and f.capture_time == T0 and f.ids == ["a", "b", "c"]
        assert (f.x, f.y, f.theta) == ([1.0, 0.0, 3.0], [1.5, 0.0, 3.5], [0.5, 0.0, -1.0])
        assert f.valid == [True, False, True]
        # next capture: only b is brought; a and c keep their coordinates, sent invalid
        a.update("b", 2.0, 2.5, 0.25, T0 + 0.01)
        f = a.take(T0 + 0.01, 42)
        assert f.valid == [False, True, False] and f.x == [1.0, 2.0, 3.0]
        assert a.stats()["valid"] == {"a": 1, "b": 1, "c": 1}

    def test_a_capture_not_after_the_last_gives_no_frame_and_uses_its_poses_up(self):
        a = FrameAssembler(["a"], 0.2)
        a.update("a", 1.0, 0.0, 0.0, T0)
        assert a.take(T0, 1) is not None
        a.update("a", 9.0, 0.0, 0.0, T0)
        assert a.take(T0, 2) is None and a.held == 1
        f = a.take(T0 + 0.01, 3)  # nothing new came with this capture
        assert f.valid == [False] and f.x == [9.0]

    def test_frame_numbers_count_when_the_source_has_none(self):
        a = FrameAssembler(["a"], 0.2)
        assert [a.take(T0 + i).frame for i in range(3)] == [1, 2, 3]

    def test_bad_arguments(self):
        with pytest.raises(ValueError, match="unique"):
            FrameAssembler(["a", "a"], 0.2)
        with pytest.raises(ValueError, match="pose_timeout"):
            FrameAssembler(["a"], 0.0)
        with pytest.raises(KeyError):
            FrameAssembler(["a"], 0.2).update("zz", 0, 0, 0, T0)


class TestAssemblerOnTicks:
    """ROS 2: one topic per body, a frame per tick with the newest capture time."""

    def test_newest_pose_sets_the_capture_time_and_no_new_pose_is_invalid(self):
        a = FrameAssembler(["a", "b"], 0.2)
        assert a.take() is None and a.empty == 1  # nothing yet: no frame
        a.update("a", 1.0, 0.0, 0.0, T0)
        a.update("b", 2.0, 0.0, 0.0, T0 + 0.002)
        f = a.take()
        assert f.capture_time == T0 + 0.002 and f.valid == [True, True] and f.frame == 1
        a.update("b", 2.1, 0.0, 0.0, T0 + 0.010)
        f = a.take()
        assert f.capture_time == T0 + 0.010 and f.valid == [False, True] and f.x == [1.0, 2.1]
        assert a.take() is None and a.empty == 2

    def test_a_pose_more_than_pose_timeout_older_than_the_frame_is_stale(self):
        a = FrameAssembler(["a", "b"], 0.2)
        a.update("a", 1.0, 0.0, 0.0, T0 + 0.5)
        a.update("b", 2.0, 0.0, 0.0, T0 + 0.25)  # 0.25 s behind: beyond the timeout
        f = a.take()
        assert f.capture_time == T0 + 0.5 and f.valid == [True, False] and a.stale == 1
        a.update("b", 2.0, 0.0, 0.0, T0 + 0.35)  # 0.15 s behind the newest: within it
        a.update("a", 1.0, 0.0, 0.0, T0 + 0.51)
        assert a.take().valid == [True, True]

    def test_a_late_pose_waits_for_a_newer_one_and_goes_with_it(self):
        # one capture delivered in two ticks: b's pose of the capture already framed arrives
        # after that frame; alone it cannot make a frame (not after the last), so it waits
        a = FrameAssembler(["a", "b"], 0.2)
        a.update("a", 1.0, 0.0, 0.0, T0)
        assert a.take().valid == [True, False]
        a.update("b", 2.0, 0.0, 0.0, T0)
        assert a.take() is None and a.held == 1
        a.update("a", 1.1, 0.0, 0.0, T0 + 1 / 120)
        f = a.take()
        assert f.capture_time == T0 + 1 / 120 and f.valid == [True, True]

    def test_a_pose_stamped_ahead_of_the_others_is_dropped_not_followed(self):
        a = FrameAssembler(["a", "b", "c"], 0.2)
        for r in "abc":
            a.update(r, 0.0, 0.0, 0.0, T0)
        assert a.take(now=100.0).valid == [True, True, True]
        a.update("a", 1.0, 0.0, 0.0, T0 + 0.01)
        a.update("b", 9.0, 0.0, 0.0, T0 + 0.9)  # a glitched stamp, 0.9 s ahead
        a.update("c", 3.0, 0.0, 0.0, T0 + 0.01)
        f = a.take(now=100.01)
        assert f.capture_time == T0 + 0.01 and f.valid == [True, False, True] and a.ahead == 1
        for r in "ac":  # the frames go on at the others' pace
            a.update(r, 0.0, 0.0, 0.0, T0 + 0.02)
        assert a.take(now=100.02).capture_time == T0 + 0.02
        assert a.stats()["ahead_bodies"] == 1

    def test_the_frames_follow_when_every_new_pose_is_ahead_or_time_has_passed(self):
        a = FrameAssembler(["a", "b"], 0.2)
        a.update("a", 0.0, 0.0, 0.0, T0)
        a.take(now=100.0)
        a.update("a", 0.0, 0.0, 0.0, T0 + 2.0)  # two seconds later by the caller's clock too
        assert a.take(now=102.0).valid == [True, False]
        a.update("a", 0.0, 0.0, 0.0, T0 + 3.0)  # the source's clock stepped: every pose agrees
        a.update("b", 0.0, 0.0, 0.0, T0 + 3.0)
        f = a.take(now=102.01)
        assert f.capture_time == T0 + 3.0 and f.valid == [True, True] and a.ahead == 0

    def test_capture_times_strictly_increase_over_any_arrival_order(self):
        import random

        seed = random.randrange(2**32)
        rng = random.Random(seed)
        ids = [f"r{i}" for i in range(5)]
        a = FrameAssembler(ids, 0.2)
        last = -math.inf
        stamps = dict.fromkeys(ids, T0)
        for _ in range(2000):
            r = rng.choice(ids)
            stamps[r] += rng.uniform(0.0001, 0.02)
            a.update(r, 0.0, 0.0, 0.0, stamps[r])
            if rng.random() < 0.4:
                f = a.take()
                if f is not None:
                    assert f.capture_time > last, seed
                    last = f.capture_time
        assert a.frames > 100, seed


class TestFrameSink:
    def test_the_columns_are_poseframes_fields_after_the_header(self):
        assert FrameColumns._fields == PoseFrame.__struct_fields__[4:]

    def test_publishes_a_checked_poseframe_per_take(self):
        got = []
        s = FrameSink(["a", "b"], 0.2, got.append, clock=lambda: T0 + 0.003)
        s.update("b", FloorPose(0.5, -0.25, 1.0), T0)
        assert s.emit(T0, 7) and not s.emit(T0, 8)  # the second is not after the first
        (m,) = [decode_as(PoseFrame, p) for p in got]
        check_frame(m)
        assert (m.robot, m.seq, m.frame, m.capture_time, m.stamp) == ("mocap", 1, 7, T0, T0 + 0.003)
        assert m.ids == ["a", "b"] and m.valid == [False, True] and m.x == [0.0, 0.5]
        st = s.stats()
        assert st["published"] == 1 and st["held"] == 1 and st["valid"] == {"a": 0, "b": 1}
        assert st["capture_to_publish_ms"]["p50"] == pytest.approx(3.0, abs=1e-3)

    def test_an_eager_frame_waits_out_the_minimum_gap_then_goes_overdue(self):
        now = [T0]
        got = []
        s = FrameSink(["a", "b"], 0.2, got.append, clock=lambda: now[0])
        s.min_gap = 0.005
        for k in range(2):  # two complete captures 2 ms apart: a feed too fast
            for r in ("a", "b"):
                s.update(r, FloorPose(k, 0.0, 0.0), T0 + 0.002 * k, eager=True)
            now[0] += 0.002
        assert len(got) == 1  # the second waits: under the minimum gap
        assert not s.emit_overdue(0.01)
        now[0] += 0.01
        assert s.emit_overdue(0.01) and len(got) == 2
        assert decode_as(PoseFrame, got[1]).x == [1.0, 1.0]

    def test_a_negative_source_frame_number_is_replaced_by_the_count(self):
        got = []
        s = FrameSink(["a"], 0.2, got.append, clock=lambda: T0)
        s.emit(T0, -5)
        assert decode_as(PoseFrame, got[0]).frame == 1


class NatNetFrames:
    """The NatNet source's Rig with a FrameSink collecting decoded PoseFrames."""

    def __init__(self, specs, per_robot=True):
        self.frames: list[PoseFrame] = []
        self.rig = None
        sink = FrameSink(
            [rid for rid, _ in specs],
            0.2,
            lambda p: self.frames.append(decode_as(PoseFrame, p)),
            clock=lambda: self.rig.now,
        )
        self.sink = sink
        self.rig = Rig(robots(*specs), frames=sink, per_robot=per_robot)


SPECS = (("qbot1", "1"), ("qbot2", "2"), ("qbot3", "3"))


def test_natnet_frame_columns_match_the_per_body_poses():
    nf = NatNetFrames(SPECS)
    rig = nf.rig
    for k in range(20):
        rig.frame(
            *(rig.body(i, 0.1 * i + 0.01 * k, -0.2 * i, 0.3 * i - 0.5) for i in (3, 1, 2)),
            number=100 + k,
        )
    assert len(nf.frames) == 20 and len(rig.sent) == 60
    for k, f in enumerate(nf.frames):
        check_frame(f)
        assert f.frame == 100 + k and f.seq == k + 1 and f.ids == ["qbot1", "qbot2", "qbot3"]
        assert f.valid == [True, True, True]
        poses = {p.robot: p for p in rig.sent[3 * k : 3 * k + 3]}
        for j, rid in enumerate(f.ids):
            p = poses[rid]
            assert (f.x[j], f.y[j], f.theta[j]) == (p.x, p.y, p.theta)
            assert f.capture_time == p.capture_time  # one capture time, the per-body path's
        assert f.capture_time - OFFSET == pytest.approx(1000.0 + k / 120 + 0.0002, abs=1e-6)


def test_a_lost_body_is_invalid_and_the_others_stay_valid():
    nf = NatNetFrames(SPECS, per_robot=False)
    rig = nf.rig
    rig.frame(rig.body(1, 1.0, 0, 0), rig.body(2, 2.0, 0, 0), rig.body(3, 3.0, 0, 0))
    rig.frame(rig.body(1, 1.1, 0, 0), rig.body(2, 9.0, 0, 0, tracked=False), rig.body(3, 3.1, 0, 0))
    q = (0.0, 0.0, math.sin(math.radians(40)), math.cos(math.radians(40)))  # tilted 80°
    rig.frame(rig.body(2, 2.2, 0, 0), nn.RigidBody(3, 0, 0, 0, *q))  # body 1 missing, 3 tilted
    rig.frame(rig.body(1, 1.3, 0, 0), rig.body(2, 2.3, 0, 0), rig.body(3, 3.3, 0, 0))
    assert [f.valid for f in nf.frames] == [
        [True, True, True],
        [True, False, True],
        [False, True, False],
        [True, True, True],
    ]
    xs = [[1.0, 2.0, 3.0], [1.1, 2.0, 3.1], [1.1, 2.2, 3.1], [1.3, 2.3, 3.3]]
    for f, x in zip(nf.frames, xs, strict=True):
        assert f.x == pytest.approx(x, abs=1e-9)
    st = rig.sink.stats()
    assert not rig.sent and st["bodies_published"] == 0  # per-robot keys off: no Pose
    assert st["untracked_skipped"] == 1 and st["rejected"] == {"tilt": 1}
    assert nf.sink.stats()["valid"] == {"qbot1": 3, "qbot2": 3, "qbot3": 3}


def test_a_frame_outside_the_clock_window_is_not_published():
    nf = NatNetFrames(SPECS[:1])
    rig = nf.rig
    rig.frame(rig.body(1, 0, 0, 0))
    rig.frame(rig.body(1, 0, 0, 0))
    assert len(nf.frames) == 2
    rig.sink.max_skew = 1e-9  # captured 4 ms before it arrives: now judged out of sync
    rig.frame(rig.body(1, 0, 0, 0))
    rig.frame(rig.body(1, 0, 0, 0, tracked=False))  # no tracked body: still not published
    assert len(nf.frames) == 2 and rig.sink.stats()["rejected"] == {"clock": 1}


def test_ros2_samples_feed_the_frames_after_the_per_body_checks():
    pytest.importorskip("rosbags")
    from adp_service.config import RobotConfig
    from adp_service.mocap.frames import body_quaternion, world_position
    from adp_service.mocap.ros2_pose import encode_pose_stamped
    from adp_service.mocap.ros2_source import Ros2Source
    from adp_service.mocap.sink import PoseSink
    from adp_service.runtime import Counters, EventLog, RejectLog

    class Sample:
        def __init__(self, data: bytes):
            self.payload = self
            self._data = data

        def to_bytes(self) -> bytes:
            return self._data

    now = [T0]
    log = EventLog(None, "mocap", echo=False)
    sink = PoseSink({"a": "a", "b": "b"}, None, RejectLog(log, Counters()), clock=lambda: now[0])
    got: list[PoseFrame] = []
    frames = FrameSink(
        ["a", "b"], 0.2, lambda p: got.append(decode_as(PoseFrame, p)), clock=lambda: now[0]
    )
    src = Ros2Source(
        None, "vrpn/{body}/pose", [RobotConfig(id="a"), RobotConfig(id="b")], "z", sink, frames
    )

    def put(robot, x, stamp):
        data = encode_pose_stamped(stamp, world_position(x, 0.0, "z"), body_quaternion(0.0, "z"))
        src._on_sample(Sample(data), robot, src.keys[robot])

    period = 1 / 120
    put("a", 1.0, T0 - 0.002)
    assert not got and not frames.emit_overdue(period)  # waiting for b
    put("b", 2.0, T0 - 0.001)
    assert len(got) == 1  # the capture is complete: out from b's callback, no timer
    put("a", 1.5, T0 - 0.003)  # not after a's last pose: refused (order), not framed
    put("b", 2.5, T0 + 0.007)
    put("a", 9.0, T0 - 5.0)  # 5 s from this host's clock: refused (clock)
    assert len(got) == 1 and not frames.emit_overdue(period)  # b has not waited a period yet
    now[0] += period
    assert frames.emit_overdue(period)  # a is late: b goes out without it
    assert not frames.emit_overdue(period)  # nothing new
    assert [f.valid for f in got] == [[True, True], [False, True]]
    assert [f.capture_time for f in got] == [T0 - 0.001, T0 + 0.007]
    assert got[1].x == pytest.approx([1.0, 2.5])
    assert sink.stats()["rejected"] == {"order": 1, "clock": 1}
