"""A pose's capture time judged against its source's stream: outliers, two sources, clock steps."""

import random

import pytest

from adp_service.pose_streams import AHEAD_GONE, CaptureStreams

RATE = 120.0
TOL = 4 / RATE
OFFSET = 1_700_000_000.0  # the source's clock minus our monotonic clock


def real(k, rng, latency=0.001):
    """The k-th real frame: (capture time, receive time), 0.5-3 ms jitter on top of ``latency``."""
    rx = 100.0 + k / RATE
    return rx + OFFSET - latency - rng.uniform(0.0005, 0.003), rx


def run(cs, frames):
    """Judge (capture, receive) pairs, taking what may be taken; the verdicts."""
    out = []
    for c, rx in frames:
        v = cs.judge(c, rx)
        if v.take:
            cs.taken(c, rx)
        out.append(v)
    return out


def test_a_burst_of_future_stamps_is_refused_and_real_poses_are_taken():
    rng = random.Random(1)
    cs = CaptureStreams(TOL)
    real_v, fake_v = [], []
    for k in range(600):  # 5 s at 120 Hz, with a fake every 6th frame (20/s), 0.45 s ahead
        real_v += run(cs, [real(k, rng)])
        if k % 6 == 3:
            rx = 100.0 + k / RATE + 0.0001
            fake_v += run(cs, [(rx + OFFSET + 0.45, rx)])
    assert all(v.take and not v.conflict for v in real_v)
    assert [v.take for v in fake_v[1:]] == [False] * (
        len(fake_v) - 1
    )  # the first came before 5 poses
    assert not any(v.conflict for v in fake_v)
    assert fake_v[-1].ahead_s == pytest.approx(0.45, abs=0.005)


def test_late_poses_and_a_recovery_from_lag_stay_with_the_source():
    rng = random.Random(2)
    cs = CaptureStreams(TOL)
    assert all(v.take for v in run(cs, [real(k, rng) for k in range(240)]))
    # a 300 ms stall of the receiver: 36 frames delivered at once, late by up to 0.3 s
    stall_end = 100.0 + 276 / RATE
    assert all(
        v.take and not v.conflict
        for v in run(cs, [(real(k, rng)[0], stall_end) for k in range(240, 276)])
    )
    # then 1.5 s of every pose 60 ms late, then back to 1 ms
    lagged = run(cs, [real(k, rng, latency=0.06) for k in range(276, 456)])
    back = run(cs, [real(k, rng) for k in range(456, 600)])
    assert all(v.take and not v.conflict for v in lagged + back)


def test_a_second_source_ahead_at_a_like_rate_is_a_conflict():
    rng = random.Random(3)
    cs = CaptureStreams(TOL)
    out = []
    for k in range(240):
        c, rx = real(k, rng)
        out += [(False, v) for v in run(cs, [(c, rx)])]
        if k >= 120:  # a second source, 0.3 s ahead, at the same rate, from 1 s on
            out += [(True, v) for v in run(cs, [(c + 0.3, rx)])]
    assert not any(v.conflict for _, v in out[:121])
    assert all(v.conflict for _, v in out[-80:])  # every pose, either source's, while both send
    assert not any(v.take for second, v in out[1:] if second)
    rest = run(cs, [real(k, rng) for k in range(240, 480)])  # the second source stopped
    assert not any(v.conflict for v in rest[int(0.8 * RATE) :])


def test_a_forward_step_of_the_sources_clock_is_taken_only_after_a_long_gap():
    rng = random.Random(4)
    cs = CaptureStreams(TOL)
    run(cs, [real(k, rng) for k in range(240)])
    frames = [real(k, rng) for k in range(240, 240 + int(4 * RATE))]
    after = run(cs, [(c + 3600.0, rx) for c, rx in frames])
    first = next(i for i, v in enumerate(after) if v.take)
    assert AHEAD_GONE * RATE <= first <= AHEAD_GONE * RATE + 2
    assert all(v.take and not v.conflict for v in after[first:])


def test_a_stall_of_the_true_source_does_not_hand_the_robot_to_a_forger():
    # the forger sends 20/s, 0.45 s ahead, all along; the true source stalls for 1.5 s
    rng = random.Random(6)
    cs = CaptureStreams(TOL)
    real_v, fake_v = [], []
    for k in range(int(6 * RATE)):
        rx = 100.0 + k / RATE
        if not 2 * RATE <= k < 3.5 * RATE:
            real_v += run(cs, [real(k, rng)])
        if k % 6 == 3:
            fake_v += run(cs, [(rx + OFFSET + 0.45, rx + 0.0001)])
    assert not any(v.take for v in fake_v[1:])
    assert all(v.take for v in real_v)


def test_the_first_pose_an_outlier_is_let_go_in_hindsight():
    rng = random.Random(5)
    cs = CaptureStreams(TOL)
    c0, rx0 = real(0, rng)
    assert cs.judge(c0 + 0.45, rx0).take  # nothing to judge it against yet: taken
    cs.taken(c0 + 0.45, rx0)
    last, taken = c0 + 0.45, []
    for k in range(
        1, 9
    ):  # the caller's order check: not before the last pose taken, unless that one misfit
        c, rx = real(k, rng)
        v = cs.judge(c, rx)
        if v.take and (c > last or not v.last_ok):
            cs.taken(c, rx)
            last = c
            taken.append(k)
    # refused as out of order until the source is learned (5 poses), then taken
    assert taken == [4, 5, 6, 7, 8]


def test_memory_is_bounded_by_the_window_and_the_cap():
    cs = CaptureStreams(TOL, max_samples=64)
    for k in range(10_000):
        cs.judge(k * 1e-4 + OFFSET, k * 1e-4)
    assert len(cs) == 64
    with pytest.raises(ValueError):
        CaptureStreams(0.0)
