"""The Kobuki serial protocol codec, byte by byte against frames built by hand from the
specification.

The specification (kobuki_documentation ``doc/protocol.rst``) gives the
field tables but no example frames, so the frames below were assembled by
hand from those tables: header ``AA 55``, length, sub-payloads, and the
checksum XOR-ed by hand over the length and payload bytes.
"""

from __future__ import annotations

import math

import pytest

from robot_bridge.links.kobuki import codec as kobuki
from robot_bridge.links.kobuki.codec import (
    BasicSensorData,
    EncoderOdometry,
    FrameReject,
    Packet,
    PacketParser,
    base_control_packet,
    decode_basic_sensor_data,
    encoder_ticks,
    speed_radius,
    velocity_of,
)

# Base Control frames, (v m/s, w rad/s): the frame speed_radius and base_control_packet must give.
BASE_CONTROL = {
    # speed 100 mm/s, radius 0: AA 55 | 06 | 01 04 64 00 00 00 | 06^01^04^64 = 67
    (0.1, 0.0): bytes.fromhex("AA55 06 0104 6400 0000 67"),
    # a turn on the spot at 1 rad/s: speed 1000*0.23*1/2 = 115 (0x73), radius 1:
    # checksum 06^01^04^73^01 = 71
    (0.0, 1.0): bytes.fromhex("AA55 06 0104 7300 0100 71"),
    # an arc: radius 400 mm (0x0190), speed (400 + 115) * 0.5 = 257.5 -> 257 (0x0101)
    (0.2, 0.5): bytes.fromhex("AA55 06 0104 0101 9001 92"),
    # backwards: radius -400 (0xFE70), speed (-400 - 115) * 0.5 = -257.5 -> -257 (0xFEFF), cs 8C
    (-0.2, 0.5): bytes.fromhex("AA55 06 0104 FFFE 70FE 8C"),
    # a near-spin against the turn: 1000 v / w = -1.5 mm, which kobuki_core truncates to the
    # undefined radius -1; sent as pure rotation instead: speed 1000*0.23*(-1)/2 = -115 (0xFF8D),
    # radius 1, checksum 06^01^04^8D^FF^01^00 = 70
    (0.0015, -1.0): bytes.fromhex("AA55 06 0104 8DFF 0100 70"),
}
STRAIGHT_100, SPIN_1 = BASE_CONTROL[0.1, 0.0], BASE_CONTROL[0.0, 1.0]
# Basic Sensor Data: timestamp 0x1234, no bumper/drop/cliff, encoders 0x0102 and 0xFFFE,
# PWM +5 and -5, buttons 0, charger 0 (discharging), battery 167 (16.7 V), no overcurrent;
# length 17; checksum 62.
SENSORS = bytes.fromhex("AA55 11 010F 3412 00 00 00 0201 FEFF 05 FB 00 00 A7 00 62")


def xor(bs: bytes) -> int:
    out = 0
    for b in bs:
        out ^= b
    return out


def test_hand_built_frames_have_valid_checksums():
    for f in (*BASE_CONTROL.values(), SENSORS):
        assert xor(f[2:]) == 0, f.hex()  # the XOR over length, payload and checksum is zero


@pytest.mark.parametrize("vw", BASE_CONTROL)
def test_base_control_bytes_match_the_spec(vw):
    assert base_control_packet(*speed_radius(*vw)) == BASE_CONTROL[vw]


def test_speed_radius_follows_the_official_driver():
    # straight line, with the driver's epsilon of 1e-4 rad/s
    assert speed_radius(0.3, 0.0) == (300, 0) and speed_radius(-0.3, 5e-5) == (-300, 0)
    # on the spot: radius 1, speed b*w/2 with the sign of the turn
    assert speed_radius(0.0, -2.0) == (-230, 1)
    # |radius| <= 1 mm counts as on the spot too
    assert speed_radius(0.0005, 1.0) == (115, 1)
    # an arc: the speed field is the outer wheel's, not the centre's (0.3 m/s at r = 0.75 m)
    sp, r = speed_radius(0.3, 0.4)
    assert r == 750 and sp == int((750 + 115) * 0.4) == 346
    # right turn backwards: radius > 0 (v and w both negative), outer wheel speed negative
    assert speed_radius(-0.3, -0.4) == (-346, 750)
    # saturation to int16, then truncation toward zero as C++'s cast does
    assert speed_radius(40.0, 0.0) == (32767, 0) and speed_radius(-40.0, 0.0) == (-32768, 0)
    assert speed_radius(0.0019, 0.0) == (1, 0) and speed_radius(-0.0019, 0.0) == (-1, 0)


def test_a_near_spin_is_sent_as_pure_rotation_never_as_radius_minus_one():
    # the case: kobuki_core would send (116, -1), which the protocol does not define
    assert base_control_packet(*speed_radius(0.0015, -1.0)) == BASE_CONTROL[0.0015, -1.0]
    # the mirror case: radius 1.5 mm is sent as the spin's own speed, not the arc's 116
    assert base_control_packet(*speed_radius(0.0015, 1.0)) == SPIN_1
    # across the band where 1000 v / w truncates to -1 or 1, the radius bytes are always 01 00
    for r_mm in (-1.999, -1.5, -1.0001, 1.0001, 1.5, 1.999):
        for w in (-3.0, -1.0, -0.2, 0.2, 1.0, 3.0):
            frame = base_control_packet(*speed_radius(r_mm * w / 1000.0, w))
            assert frame[7:9] == b"\x01\x00", (r_mm, w, frame.hex())
    # 2 mm and beyond is an arc with its own radius (-2 = FE FF)
    assert base_control_packet(*speed_radius(-0.002, 1.0))[7:9] == b"\xfe\xff"


def test_velocity_of_reads_every_radius_but_0_and_1_as_the_protocols_arc():
    b = 0.23
    assert velocity_of(115, 1) == (0.0, pytest.approx(1.0))  # radius 1: a spin, speed = w b / 2
    # radius -1 is no spin: the arc formula w = speed / (R - b/2) = 0.116 / (-0.001 - 0.115) = -1
    v, w = velocity_of(116, -1)
    assert w == pytest.approx(-1.0) and v == pytest.approx(0.001)
    # radius -2 mm, speed 100 mm/s: w = 0.1 / (-0.002 - 0.115)
    v, w = velocity_of(100, -2, b)
    assert w == pytest.approx(0.1 / -0.117) and v == pytest.approx(-0.002 * 0.1 / -0.117)


@pytest.mark.parametrize(
    "v,w", [(0.3, 0.4), (-0.3, 0.4), (0.2, -1.0), (0.0, 2.0), (0.5, 0.0), (0.05, 3.0)]
)
def test_velocity_of_inverts_speed_radius(v, w):
    # within the protocol's resolution: 1 mm/s of speed, 1 mm of radius (17 mm here at most: 6 %)
    vv, ww = velocity_of(*speed_radius(v, w))
    assert vv == pytest.approx(v, abs=0.004) and ww == pytest.approx(w, rel=0.01, abs=0.01)


def test_base_control_refuses_out_of_range_fields():
    with pytest.raises(ValueError, match="int16"):
        kobuki.base_control(40000, 0)
    with pytest.raises(ValueError, match="int16"):
        kobuki.base_control(0, 1.5)
    with pytest.raises(ValueError, match="3-255"):
        kobuki.encode_packet(b"\x01")


def test_basic_sensor_data_decodes_and_reencodes_exactly():
    (pkt,) = PacketParser().feed(SENSORS)
    assert isinstance(pkt, Packet)
    bsd = decode_basic_sensor_data(pkt.find(kobuki.BASIC_SENSOR_DATA))
    assert bsd == BasicSensorData(
        timestamp=0x1234,
        left_encoder=0x0102,
        right_encoder=0xFFFE,
        left_pwm=5,
        right_pwm=-5,
        battery=167,
    )
    assert bsd.battery_v == pytest.approx(16.7)
    assert kobuki.encode_packet(bsd.encode()) == SENSORS


def test_parser_takes_several_subpayloads_and_ignores_unknown_ones():
    inertia = bytes.fromhex("0407 1027 0000 000000")  # Inertial Sensor: angle 100.00 deg, rate 0
    gyro = bytes.fromhex("0D08 05 03 0100 0200 0300")  # raw gyro: frame id, length 3, x y z
    pkt = kobuki.encode_packet(SENSORS[3:-1] + inertia + gyro)
    (p,) = PacketParser().feed(pkt)
    assert [s.ident for s in p.subpayloads] == [1, 4, 13]
    assert decode_basic_sensor_data(p.find(1)).timestamp == 0x1234


def test_parser_resyncs_on_noise_split_reads_and_bad_checksums():
    parser = PacketParser()
    bad = bytearray(STRAIGHT_100)
    bad[-1] ^= 0xFF
    stream = b"\x00\x55\xaa" + bytes(bad) + SENSORS + STRAIGHT_100
    out = []
    for i in range(
        0, len(stream), 3
    ):  # three bytes per read: headers and fields split across reads
        out += parser.feed(stream[i : i + 3])
    kinds = [o.reason if isinstance(o, FrameReject) else "packet" for o in out]
    assert kinds == ["bad_checksum", "packet", "packet"]
    assert parser.skipped >= 3


def test_parser_finds_a_header_inside_a_corrupted_packet():
    # a packet claiming 20 payload bytes whose checksum fails, with a good packet inside its span
    corrupt = bytes.fromhex("AA55 14") + STRAIGHT_100 + bytes(11)
    out = PacketParser().feed(corrupt + SPIN_1)
    assert [getattr(o, "reason", "packet") for o in out] == ["bad_checksum", "packet", "packet"]


def test_parser_rejects_short_length_and_overrunning_subpayloads():
    out = PacketParser().feed(bytes.fromhex("AA55 02 0102 03") + STRAIGHT_100)
    assert [getattr(o, "reason", "packet") for o in out] == ["bad_length", "packet"]
    overrun = kobuki.encode_packet(bytes.fromhex("0109 0000 0000"))  # claims 9 data bytes, has 4
    (r,) = PacketParser().feed(overrun)
    assert r.reason == "malformed"
    (p,) = PacketParser().feed(kobuki.encode_packet(bytes.fromhex("0104 0000 0000")))
    assert (
        decode_basic_sensor_data(p.find(1)).reason == "malformed"
    )  # id 1 but 4 bytes: not sensor data


def test_ticks_per_revolution_is_the_drivers_constant():
    assert kobuki.TICKS_PER_REV == pytest.approx(2578.33, abs=0.01)
    assert encoder_ticks(2 * math.pi) == 2578 and encoder_ticks(-kobuki.TICK_TO_RAD) == 0xFFFF


def test_encoder_odometry_handles_uint16_wraparound():
    odo = EncoderOdometry()
    odo.update(65530, 10)  # the first reading is the reference
    assert (odo.pos_left, odo.pos_right) == (0.0, 0.0)
    odo.update(4, 4)  # left wrapped forward by 10 ticks, right went back by 6
    assert odo.pos_left == pytest.approx(10 * kobuki.TICK_TO_RAD)
    assert odo.pos_right == pytest.approx(-6 * kobuki.TICK_TO_RAD)


def test_encoder_odometry_integrates_straight_and_turning():
    odo = EncoderOdometry(0.23, 0.035)
    odo.update(0, 0)
    one_m = 1.0 / (0.035 * kobuki.TICK_TO_RAD)  # ticks for 1 m of wheel travel
    t = 0.0
    for _ in range(100):
        t += one_m / 100
        odo.update(round(t) & 0xFFFF, round(t) & 0xFFFF)
    assert (odo.x, odo.y, odo.theta) == pytest.approx((1.0, 0.0, 0.0), abs=1e-3)
    # turn on the spot by pi/2: each wheel travels b/2 * pi/2
    quarter = (0.23 / 2 * math.pi / 2) / (0.035 * kobuki.TICK_TO_RAD)
    base = round(t)
    for k in range(1, 51):
        d = quarter * k / 50
        odo.update(round(base - d) & 0xFFFF, round(base + d) & 0xFFFF)
    assert odo.theta == pytest.approx(math.pi / 2, abs=2e-3)
    assert (odo.x, odo.y) == pytest.approx((1.0, 0.0), abs=2e-3)
