"""Server clock to Unix time from frame arrivals: the sliding-window minimum of arrival minus
transmit."""

from __future__ import annotations

import random

import pytest

from adp_service.mocap.clock import ServerClock

OFFSET = 1.7e9 - 1000.0  # Unix time when the server clock read 0


def feed(clock, t0, n, rate=120.0, delay=lambda i: 0.0005, drift=0.0):
    for i in range(n):
        t_tx = t0 + i / rate
        clock.update(t_tx, t_tx * (1 + drift) + OFFSET + delay(i))


def test_offset_is_the_least_delayed_arrival():
    rng = random.Random(1)
    c = ServerClock()
    feed(c, 1000.0, 600, delay=lambda i: 0.0002 + rng.expovariate(1 / 0.002))
    assert c.offset == pytest.approx(OFFSET + 0.0002, abs=5e-5)
    assert c.to_unix(1004.0) == pytest.approx(OFFSET + 1004.0, abs=3e-4)


def test_a_late_burst_does_not_move_the_estimate():
    c = ServerClock()
    feed(c, 1000.0, 100, delay=lambda i: 0.05 if 40 <= i < 60 else 0.0003)
    assert c.offset == pytest.approx(OFFSET + 0.0003)


def test_old_minima_expire_so_drift_is_followed():
    c = ServerClock(window=2.0)
    feed(c, 1000.0, 120 * 30, drift=50e-6)  # 50 ppm: the offset grows 1.5 ms over 30 s
    true_now = 1000.0 * 50e-6 + OFFSET + 30 * 50e-6
    assert c.offset == pytest.approx(true_now + 0.0005, abs=2.0 * 50e-6 + 1e-5)


def test_server_clock_restarting_resets_the_window():
    c = ServerClock()
    feed(c, 1000.0, 50)
    c.update(0.5, 1000.0 + OFFSET + 0.5)  # server time back to 0.5 s: the offset jumped by +1000 s
    assert c.resets == 1 and c.offset == pytest.approx(1000.0 + OFFSET)


def test_needs_an_arrival_and_valid_parameters():
    c = ServerClock()
    assert not c.ready
    with pytest.raises(RuntimeError):
        _ = c.offset
    with pytest.raises(ValueError):
        ServerClock(window=0)
