"""A pose's capture time judged against its source's own stream: outliers, two sources, clock steps."""

import random

import pytest

from adp_service.pose_streams import CaptureStreams

RATE = 120.0
TOL = 4 / RATE
OFFSET = 1_700_000_000.0  # the source's clock minus our monotonic clock


def real(k, rng, latency=0.001):
    """The k-th real frame: (capture time, receive time) with 0.5-3 ms of jitter on top of ``latency``."""
    rx = 100.0 + k / RATE
    return rx + OFFSET - latency - rng.uniform(0.0005, 0.003), rx


def test_a_burst_of_future_stamps_is_refused_and_real_poses_are_taken():
    rng = random.Random(1)
    cs = CaptureStreams(TOL)
    taken, refused = 0, 0
    for k in range(600):  # 5 s at 120 Hz, with a fake every 6th frame (20/s), 0.45 s ahead
        c, rx = real(k, rng)
        v = cs.judge(c, rx)
        assert v.main and not v.conflict, k
        cs.taken(c, rx)
        taken += 1
        if k % 6 == 3:
            v = cs.judge(rx + OFFSET + 0.45, rx + 0.0001)
            refused += not v.main
            assert not v.conflict
            assert k < 5 or (not v.main and v.ahead_s == pytest.approx(0.45, abs=0.01))
    assert taken == 600 and refused >= 99


def test_late_poses_of_one_source_stay_in_its_stream():
    # a 300 ms stall of the receiver: 36 frames delivered at once, late by up to 0.3 s
    rng = random.Random(2)
    cs = CaptureStreams(TOL)
    for k in range(240):
        c, rx = real(k, rng)
        assert cs.judge(c, rx).main
    stall_end = 100.0 + 276 / RATE
    for k in range(240, 276):
        c, _ = real(k, rng)
        v = cs.judge(c, stall_end)
        assert v.main and not v.conflict, k


def test_two_sources_of_like_rate_are_a_conflict():
    rng = random.Random(3)
    cs = CaptureStreams(TOL)
    verdicts = []
    for k in range(240):
        c, rx = real(k, rng)
        verdicts.append(cs.judge(c, rx).conflict)
        if k >= 120:  # a second source, 0.3 s ahead, at the same rate, from 1 s on
            verdicts.append(cs.judge(c + 0.3, rx).conflict)
    assert not any(verdicts[:121])
    assert all(verdicts[-40:])


def test_a_step_of_the_sources_clock_is_taken_once_the_old_stream_is_gone():
    rng = random.Random(4)
    cs = CaptureStreams(TOL)
    for k in range(240):
        c, rx = real(k, rng)
        cs.judge(c, rx)
    refused = 0
    for k in range(240, 480):  # the source's clock stepped back by 1 h
        c, rx = real(k, rng)
        v = cs.judge(c - 3600.0, rx)
        refused += not v.main
        if k >= 240 + 0.6 * RATE:
            assert v.main and not v.conflict, k
    assert refused <= 0.5 * RATE + 1  # the old stream counts for 0.5 s after its last pose


def test_the_first_pose_an_outlier_is_let_go_in_hindsight():
    rng = random.Random(5)
    cs = CaptureStreams(TOL)
    c0, rx0 = real(0, rng)
    assert cs.judge(c0 + 0.45, rx0).main  # nothing to judge it against yet: taken
    cs.taken(c0 + 0.45, rx0)
    for k in range(1, 10):
        c, rx = real(k, rng)
        v = cs.judge(c, rx)
        cs.taken(c, rx) if v.main else None
    assert v.main and v.last_in_main
    cs2 = CaptureStreams(TOL)
    cs2.judge(c0 + 0.45, rx0)
    cs2.taken(c0 + 0.45, rx0)
    for k in range(1, 6):
        c, rx = real(k, rng)
        v = cs2.judge(c, rx)
    assert v.main and not v.last_in_main  # so the caller may take a pose captured before that one


def test_memory_is_bounded_by_the_window_and_the_cap():
    cs = CaptureStreams(TOL, max_samples=64)
    for k in range(10_000):
        cs.judge(k * 1e-4 + OFFSET, k * 1e-4)
    assert len(cs) == 64
    with pytest.raises(ValueError):
        CaptureStreams(0.0)
