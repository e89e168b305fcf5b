"""The Kobuki driver against the emulator over a pseudo-terminal (pyserial on the slave, as on
/dev/ttyUSB0), and the feedback meter's bookkeeping."""

from __future__ import annotations

import os
import threading
import time

import pytest

from robot_bridge.links.kobuki.byte_stream import open_stream
from robot_bridge.links.kobuki.codec import TICK_TO_RAD, base_control_packet
from robot_bridge.links.kobuki.driver import KobukiDriver
from robot_bridge.meter import FeedbackMeter
from sim_robot.base import BaseParams
from sim_robot.kobuki_emulator import KobukiEmulator, PtyPort, serve


@pytest.fixture
def base():
    """An emulated base on a pty, served by a thread; yields (emulator, port)."""
    emu = KobukiEmulator(BaseParams(wheel_max=20.0))
    port = PtyPort()
    stop = threading.Event()
    t = threading.Thread(target=serve, args=(emu, port, stop), daemon=True)
    t.start()
    try:
        yield emu, port
    finally:
        stop.set()
        t.join(2.0)
        port.close()


def driver(port, **kw):
    rejects = []
    d = KobukiDriver(
        lambda: open_stream(device=port.path),
        f"serial {port.path}",
        on_reject=lambda r, detail: rejects.append(r),
        **kw,
    )
    d.connect()
    return d, rejects


def run_for(d, seconds):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        d.poll(0.02)


def test_driving_an_arc_moves_the_base_and_the_encoder_odometry(base):
    emu, port = base
    d, rejects = driver(port)
    try:
        run_for(d, 0.2)  # feedback starts the odometry
        assert d.command(0.2, 0.5) == (257, 400)  # the arc's outer-wheel speed and radius
        run_for(d, 1.0)
        d.stop()
        run_for(d, 0.2)
    finally:
        d.close()
    s = emu.summary()
    assert s["last_command"] == {"speed_mm_s": 0, "radius_mm": 0} and s["rejected"] == 0
    assert s["commands"] >= 10  # repeated every 0.1 s at least, on top of the two explicit ones
    true = s["final_pose"]
    o = d.state()
    assert true["theta"] == pytest.approx(
        0.5, abs=0.06
    )  # 1 s at 0.5 rad/s, give or take the timing
    # the encoder odometry matches the emulator's own wheel odometry within a few ticks
    assert (o.odom_x, o.odom_y, o.odom_theta) == pytest.approx(
        (true["x"], true["y"], true["theta"]), abs=0.01
    )
    snap = d.snapshot()
    assert snap["measure"] == "feedback_period" and snap["acked"] >= 60 and snap["lost"] <= 2
    assert snap["rtt_ms_p50"] == pytest.approx(20.0, abs=2.0)
    assert d.sensor_summary()["battery_v"] == pytest.approx(16.7) and rejects == []


def test_commands_repeat_at_least_every_tenth_of_a_second(base):
    emu, port = base
    d, _ = driver(port, resend_period=0.1)
    try:
        d.command(0.1, 0.0)
        n0 = emu.summary()["commands"]
        run_for(d, 1.0)
        n1 = emu.summary()["commands"]
        d.stop()
    finally:
        d.close()
    assert n1 - n0 >= 9  # >= 5 Hz with margin: a firmware watchdog of 0.2 s would never trip


def test_corrupted_feedback_is_rejected_and_counted(base):
    emu, port = base
    d, rejects = driver(port)
    try:
        run_for(d, 0.1)
        good = emu.feedback()
        bad = bytearray(good)
        bad[10] ^= 0x40  # flip a bit in the encoder field: the checksum no longer matches
        os.write(port.master, bytes(bad) + b"\x13\x37" + good)
        run_for(d, 0.2)
    finally:
        d.close()
    assert "bad_checksum" in rejects and d.snapshot()["rejected_by_reason"]["bad_checksum"] >= 1


def test_the_emulator_refuses_bad_commands_and_its_optional_watchdog_stops_the_base():
    emu = KobukiEmulator(BaseParams(wheel_max=20.0), watchdog=0.2)
    t0 = time.monotonic()
    emu.receive(base_control_packet(200, 0), t0)
    bad = bytearray(base_control_packet(500, 0))
    bad[-1] ^= 1
    emu.receive(bytes(bad), t0 + 0.01)
    assert emu.command == (200, 0) and emu.summary()["rejected_by_reason"] == {"bad_checksum": 1}
    emu.advance(t0 + 0.19)
    assert emu.base.wheels != (0.0, 0.0)
    emu.advance(t0 + 0.25)
    assert emu.base.wheels == (0.0, 0.0) and emu.watchdog_stops == 1
    # by default there is none, as the firmware documents none: the base keeps its last command
    emu2 = KobukiEmulator(BaseParams(wheel_max=20.0))
    emu2.receive(base_control_packet(200, 0), t0)
    emu2.advance(t0 + 5.0)
    assert emu2.base.wheels != (0.0, 0.0) and emu2.base.state.x == pytest.approx(1.0, rel=1e-3)


# Base Control frames built by hand from the specification's table (speed mm/s, radius mm,
# little-endian; checksum the XOR of length and payload), with the body velocity the protocol's
# formulas give for each: radius 0 straight at speed; radius 1 on the spot, w = 2 speed / b; any
# other radius R an arc whose outer wheel runs at speed, w = speed / (R + sign(R) b / 2), v = R w
# (b = 0.23 m).
EMULATOR_FRAMES = [
    ("AA55 06 0104 6400 0000 67", 0.1, 0.0),  # 100 mm/s, radius 0
    ("AA55 06 0104 7300 0100 71", 0.0, 0.115 * 2 / 0.23),  # 115 mm/s, radius 1: 1 rad/s
    ("AA55 06 0104 0101 9001 92", 0.4 * 0.257 / 0.515, 0.257 / 0.515),  # 257 mm/s, radius 400
    ("AA55 06 0104 FFFE 70FE 8C", -0.4 * -0.257 / -0.515, -0.257 / -0.515),  # -257, radius -400
    # 116 mm/s, radius -1, the form kobuki_core sends for (0.0015 m/s, -1 rad/s): an arc, clockwise
    ("AA55 06 0104 7400 FFFF 77", -0.001 * 0.116 / -0.116, 0.116 / -0.116),
    ("AA55 06 0104 6400 FEFF 66", -0.002 * 0.1 / -0.117, 0.1 / -0.117),  # 100 mm/s, radius -2
]


@pytest.mark.parametrize("frame,v,w", EMULATOR_FRAMES)
def test_the_emulator_executes_each_radius_by_the_protocols_formula(frame, v, w):
    emu = KobukiEmulator(BaseParams(wheel_max=20.0))
    t0 = time.monotonic()
    emu.receive(bytes.fromhex(frame), t0)
    assert emu.summary()["rejected"] == 0 and emu.commands == 1
    vv, ww = emu.params.drive.from_wheels(*emu.base.wheels)
    assert vv == pytest.approx(v, abs=1e-9) and ww == pytest.approx(w, abs=1e-9)
    emu.advance(t0 + 1.0)
    assert emu.base.state.theta == pytest.approx(w, abs=1e-9)  # 1 s of the turn, its sign included


def test_encoders_wrap_in_the_feedback_and_the_odometry_unwraps_them():
    emu = KobukiEmulator(BaseParams(wheel_max=20.0))
    t0 = time.monotonic()
    emu.receive(base_control_packet(700, 0), t0)  # 0.7 m/s: 20 rad/s per wheel, 8200 ticks/s
    from robot_bridge.links.kobuki.codec import (
        EncoderOdometry,
        PacketParser,
        decode_basic_sensor_data,
    )

    odo = EncoderOdometry()
    parser = PacketParser()
    for k in range(0, 601):  # 12 s in 20 ms steps: the uint16 counter wraps about once
        (pkt,) = parser.feed(emu.feedback(t0 + 0.02 * k))
        bsd = decode_basic_sensor_data(pkt.find(1))
        odo.update(bsd.left_encoder, bsd.right_encoder)
    assert emu.base.state.pos_left > 65536 * TICK_TO_RAD
    assert odo.pos_left == pytest.approx(emu.base.state.pos_left, abs=2 * TICK_TO_RAD)
    assert odo.x == pytest.approx(emu.base.state.odom_x, abs=1e-3)


def test_a_missing_device_is_one_clear_line():
    with pytest.raises(
        OSError, match=r"^serial /dev/nonexistent-kobuki: No such file or directory$"
    ):
        open_stream(device="/dev/nonexistent-kobuki")


def test_feedback_meter_counts_gaps_from_the_senders_stamps():
    m = FeedbackMeter(0.02, stamp_modulus=65536, stamp_unit=1e-3)
    m.on_feedback(0.00, 65500)
    m.on_feedback(0.02, 65520)
    m.on_feedback(0.08, 44)  # wrapped: 60 ms later, two packets missing
    s = m.snapshot()
    assert (s["acked"], s["lost"]) == (3, 2) and s["loss"] == pytest.approx(2 / 5)
    m.expire(0.29)  # 210 ms of silence: 9 packets overdue so far, counted provisionally
    assert m.snapshot()["lost"] == 11
    m.on_feedback(0.30, 264)  # the stamps settle it: 220 ms, 10 missing in this gap
    assert m.snapshot()["lost"] == 12
    assert m.snapshot()["rtt_ms_p50"] == pytest.approx(60.0)
