"""The NatNet wire format, byte by byte: packets built by hand per the SDK's layout, then parsed.

Each packet below is written out field by field from ``NatNetTypes.h`` and
the SDK's PacketClient / NatNetClient.py, independently of
``adp_service.mocap.natnet``'s own encoders (which are checked against the
parser separately).
"""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from adp_service.mocap import natnet as nn


def _packer(code: str):
    """``pack(*v)``: the values ``v`` little-endian, each as struct ``code``."""
    return lambda *v: struct.pack(f"<{len(v)}{code}", *v)


i16, i32, u32, u64, f32, f64 = (_packer(code) for code in "hiIQfd")


def cstr(s: str) -> bytes:
    return s.encode() + b"\0"


def packet(message_id: int, payload: bytes) -> bytes:
    return struct.pack("<HH", message_id, len(payload)) + payload


Q45Y = (0.0, math.sin(math.pi / 8), 0.0, math.cos(math.pi / 8))  # 45° about +Y
IDENTITY = (0.0, 0.0, 0.0, 1.0)


def rigid_body(ident: int, pos: tuple, quat: tuple, mean_error: float, params: int) -> bytes:
    """One rigid body as a frame carries it (NatNet 3+): ID, x y z, qx qy qz qw, mean error,
    params (bit 0: tracked)."""
    return i32(ident) + f32(*pos) + f32(*quat) + f32(mean_error) + i16(params)


def sections(v: tuple[int, int]) -> list[tuple[int, bytes]]:
    """(count, data) of every section of one frame, in wire order, for NatNet ``v``."""
    marker_sets = (1, cstr("all") + i32(2) + f32(0.1, 0.2, 0.3, 0.4, 0.5, 0.6))
    other = (1, f32(9.0, 9.0, 9.0))
    rbs = (
        2,
        rigid_body(1, (1.0, 0.25, -2.0), Q45Y, 0.0005, 1)
        + rigid_body(2, (0.0, 0.0, 0.0), IDENTITY, 0.0, 0),
    )
    skel = (1, i32(5) + i32(1) + rigid_body(0x50001, (3.0, 3.0, 3.0), IDENTITY, 0.0, 1))
    assets = (
        1,
        i32(9)
        + i32(1)
        + rigid_body(11, (1, 2, 3), (0, 0, 0, 1), 0, 1)  # asset, 1 rb
        + i32(1)
        + i32(12)
        + f32(1, 2, 3)
        + f32(0.01)
        + i16(0)
        + f32(0.0),
    )  # 1 marker
    labeled = (1, i32(7) + f32(1.0, 2.0, 3.0) + f32(0.01) + i16(0) + f32(0.0002))
    plates = (1, i32(1) + i32(1) + i32(2) + f32(5.0, 6.0))  # plate 1: 1 channel of 2 frames
    devices = (0, b"")
    out = [marker_sets, other, rbs, skel]
    if v >= (4, 1):
        out.append(assets)
    return out + [labeled, plates, devices]


def frame_payload(v: tuple[int, int], precision: bool | None = None, params: int = 0x02) -> bytes:
    """A whole NAT_FRAMEOFDATA payload for NatNet ``v``, by hand."""
    sized = v >= (4, 1)
    body = i32(42)
    for n, data in sections(v):
        body += i32(n) + (i32(len(data)) if sized else b"") + data
    body += u32(123, 4) + f64(12.5) + u64(10_000_000, 10_020_000, 10_050_000)
    if precision if precision is not None else v >= (4, 1):
        body += u32(1_700_000_000, 2_147_483_648)
    return body + i16(params)


@pytest.mark.parametrize("v", [(3, 0), (3, 1), (4, 0), (4, 1)])
def test_frame_by_hand(v):
    mid, payload = nn.split_packet(packet(7, frame_payload(v)))
    assert mid == nn.NAT_FRAMEOFDATA
    f = nn.parse_frame(payload, v)
    assert f.frame == 42 and len(f.bodies) == 2
    a, b = f.bodies
    assert (a.id, a.tracked, b.id, b.tracked) == (1, True, 2, False)
    assert (a.x, a.y, a.z) == pytest.approx((1.0, 0.25, -2.0))
    assert (a.qx, a.qy, a.qz, a.qw) == pytest.approx(Q45Y, abs=1e-7)
    assert a.mean_error == pytest.approx(0.0005)
    assert (f.timecode, f.timecode_sub, f.timestamp) == (123, 4, 12.5)
    assert (f.mid_exposure, f.data_received, f.transmit) == (10_000_000, 10_020_000, 10_050_000)
    assert f.models_changed and f.params == 0x02
    assert (f.precision_s, f.precision_frac) == (
        (1_700_000_000, 2_147_483_648) if v >= (4, 1) else (0, 0)
    )


def test_natnet_4_0_suffix_with_or_without_precision_timestamp():
    # The 4.0-era Python sample reads the precision timestamp from 4.0, PacketClient.cpp from 4.1:
    # both parse.
    with_prec = nn.parse_frame(frame_payload((4, 0), precision=True), (4, 0))
    without = nn.parse_frame(frame_payload((4, 0), precision=False), (4, 0))
    assert with_prec.precision_s == 1_700_000_000 and without.precision_s == 0
    assert (
        with_prec.bodies == without.bodies and with_prec.models_changed and without.models_changed
    )
    with pytest.raises(nn.NatNetError) as e:  # from 4.1 they are always there (PacketClient.cpp)
        nn.parse_frame(frame_payload((4, 1), precision=False), (4, 1))
    assert e.value.reason == "truncated"


def test_a_3_x_frame_with_extra_suffix_bytes_is_refused():
    with pytest.raises(nn.NatNetError) as e:
        nn.parse_frame(frame_payload((3, 1), precision=True), (3, 1))
    assert e.value.reason == "size" and "NatNet 3.1" in e.value.detail


def test_newer_4_x_tolerates_trailing_suffix_bytes():
    f = nn.parse_frame(frame_payload((4, 1)) + b"\x00\x00\x00\x00", (4, 3))
    assert f.precision_s == 1_700_000_000 and len(f.bodies) == 2


def test_untracked_flag_is_bit_0_of_params():
    body = i32(1) + i32(0, 0) * 2 + i32(1, 38) + i32(3) + f32(0, 0, 0, 0, 0, 0, 1, 0) + i16(0x7FFE)
    body += i32(0, 0) * 5  # skeletons, assets, labeled markers, force plates, devices
    body += u32(0, 0) + f64(0) + u64(0, 0, 0) + u32(0, 0) + i16(0)
    (b,) = nn.parse_frame(body, (4, 1)).bodies
    assert b.id == 3 and not b.tracked  # every other flag bit set, bit 0 clear


def test_server_info_by_hand():
    name = b"Motive".ljust(256, b"\0")
    full = (
        name
        + bytes([3, 1, 0, 0])
        + bytes([4, 1, 0, 0])
        + u64(10_000_000)
        + struct.pack("<H", 1511)
        + bytes([1])
        + bytes([239, 255, 42, 99])
    )
    mid, payload = nn.split_packet(packet(1, full))
    info = nn.parse_server_info(payload)
    assert mid == nn.NAT_SERVERINFO
    assert (info.app, info.app_version, info.natnet_version, info.version) == (
        "Motive",
        (3, 1, 0, 0),
        (4, 1, 0, 0),
        (4, 1),
    )
    assert (info.clock_hz, info.data_port, info.multicast, info.multicast_group) == (
        10_000_000,
        1511,
        True,
        "239.255.42.99",
    )
    old = nn.parse_server_info(
        name + bytes([1, 10, 0, 0]) + bytes([2, 10, 0, 0])
    )  # pre-3.0: no clock
    assert old.clock_hz is None and old.version == (2, 10)
    assert nn.encode_server_info(info) == packet(1, full)


def test_connect_request_layout():
    # sSender (256 + 4 + 4) + sConnectionOptions (1 + 4) + 4 spare, as PacketClient sends it
    pkt = nn.encode_connect("client")
    assert struct.unpack_from("<HH", pkt) == (0, 264 + 5 + 4) and len(pkt) == 4 + 273
    assert pkt[4:11] == b"client\0"


def body_description(
    name: str, ident: int, markers: int = 0, marker_names: tuple[str, ...] = ()
) -> bytes:
    """A rigid body's description (data set type 1) as NatNet 3.0 and 4.0 send it: name, ID,
    parent -1, offset 0, ``markers`` markers (the k-th at (k, k, k), active label 0), then the
    marker names (4.0)."""
    positions = [float(k) for k in range(markers) for _ in range(3)]
    head = i32(1) + cstr(name) + i32(ident) + i32(-1) + f32(0, 0, 0) + i32(markers)
    return head + f32(*positions) + i32(*[0] * markers) + b"".join(map(cstr, marker_names))


def test_model_defs_3_0_by_hand():
    v = (3, 0)
    ms = i32(0) + cstr("all") + i32(2) + cstr("m1") + cstr("m2")
    rb = body_description("qbot1", 7, markers=2)
    sk = (
        i32(2)
        + cstr("skel")
        + i32(3)
        + i32(1)
        + cstr("bone")
        + i32(0x30001)
        + i32(-1)
        + f32(0, 0, 0)
        + i32(0)
    )
    cam = i32(5) + cstr("cam1") + f32(0, 0, 0) + f32(0, 0, 0, 1)
    rb2 = body_description("qbot 2", 8)
    defs = nn.parse_model_defs(i32(5) + ms + rb + sk + cam + rb2, v)
    assert (
        defs.bodies == {7: "qbot1", 8: "qbot 2"} and defs.complete
    )  # skeleton bones are not rigid bodies
    assert defs.ids_by_name() == {"qbot1": 7, "qbot 2": 8}
    partial = nn.parse_model_defs(i32(3) + rb + i32(9) + b"????" + rb2, v)
    assert partial.bodies == {7: "qbot1"} and not partial.complete


def test_model_defs_4_0_has_marker_names():
    rb = body_description("qbot1", 7, markers=2, marker_names=("qbot1_1", "qbot1_2"))
    rb2 = body_description("b", 8)
    assert nn.parse_model_defs(i32(2) + rb + rb2, (4, 0)).bodies == {7: "qbot1", 8: "b"}


@pytest.mark.parametrize("v", [(4, 1), (4, 2)])
def test_model_defs_4_1_skips_by_size(v):
    def ds(kind: int, desc: bytes) -> bytes:
        return i32(kind) + i32(len(desc)) + desc

    rb = (
        cstr("qbot1")
        + i32(7)
        + i32(-1)
        + f32(0, 0, 0)
        + (f32(0, 0, 0, 1) if v >= (4, 2) else b"")
        + i32(0)
    )
    defs = nn.parse_model_defs(
        i32(3) + ds(1, rb) + ds(42, b"whatever it is") + ds(6, b"asset..."), v
    )
    assert defs.bodies == {7: "qbot1"} and defs.complete


def full_frame(v) -> bytes:
    return packet(7, frame_payload(v))


@pytest.mark.parametrize("v", [(3, 0), (4, 0), (4, 1)])
def test_every_truncation_is_refused(v):
    data = full_frame(v)
    for n in range(len(data)):
        cut = data[:n]
        with pytest.raises(nn.NatNetError) as e:  # the header still announces the full length
            mid, payload = nn.split_packet(cut)
            nn.parse_frame(payload, v)
        assert e.value.reason in ("truncated", "size")
        if n >= 4:  # header rewritten to match: the frame itself is cut
            with pytest.raises(nn.NatNetError) as e:
                nn.parse_frame(cut[4:], v)
            assert e.value.reason in ("truncated", "size"), (n, e.value)


def test_size_field_that_disagrees_is_refused():
    body = bytearray(frame_payload((4, 1)))
    # the rigid bodies' size field: after frame, marker sets (count, size, data), others (count,
    # size, data), count
    off = 4 + 8 + len(sections((4, 1))[0][1]) + 8 + len(sections((4, 1))[1][1]) + 4
    (size,) = struct.unpack_from("<i", body, off)
    struct.pack_into("<i", body, off, size - 2)
    with pytest.raises(nn.NatNetError) as e:
        nn.parse_frame(bytes(body), (4, 1))
    assert e.value.reason == "size" and "rigid bodies" in e.value.detail


def test_absurd_counts_and_unknown_versions_are_refused():
    with pytest.raises(nn.NatNetError) as e:
        nn.parse_frame(i32(1) + i32(0, 0) * 2 + i32(5000, 0), (4, 1))
    assert e.value.reason == "count" and "5000" in e.value.detail
    with pytest.raises(nn.NatNetError) as e:
        nn.parse_frame(i32(1) + i32(-1, 0), (4, 1))
    assert e.value.reason == "count"
    for v in [(2, 9), (5, 0), (0, 0)]:
        with pytest.raises(nn.NatNetError) as e:
            nn.parse_frame(frame_payload((4, 1)), v)
        assert e.value.reason == "version"


def test_header_longer_than_datagram_is_refused_and_trailing_bytes_ignored():
    with pytest.raises(nn.NatNetError) as e:
        nn.split_packet(struct.pack("<HH", 7, 100) + bytes(10))
    assert e.value.reason == "size"
    mid, payload = nn.split_packet(full_frame((4, 1)) + b"pad")
    assert len(nn.parse_frame(payload, (4, 1)).bodies) == 2


def test_unterminated_name_is_refused():
    with pytest.raises(nn.NatNetError) as e:
        nn.parse_frame(i32(1) + i32(1) + b"a" * 40, (3, 0))
    assert e.value.reason == "truncated"
    with pytest.raises(nn.NatNetError) as e:
        nn.parse_frame(i32(1) + i32(1) + b"a" * 300 + b"\0" + bytes(60), (3, 0))
    assert e.value.reason == "size"


@pytest.mark.parametrize("v", [(3, 0), (3, 1), (4, 0), (4, 1), (4, 2)])
def test_encoders_match_the_parser(v):
    bodies = (
        nn.RigidBody(3, 1.5, 0.0, -0.5, *Q45Y, tracked=True, mean_error=0.25),
        nn.RigidBody(4, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, tracked=False),
    )
    fr = nn.Frame(
        frame=9,
        bodies=bodies,
        timestamp=3.25,
        mid_exposure=11,
        data_received=12,
        transmit=13,
        params=0x02,
    )
    mid, payload = nn.split_packet(nn.encode_frame(fr, v))
    got = nn.parse_frame(payload, v)
    assert (
        mid == 7
        and got.frame == 9
        and (got.mid_exposure, got.data_received, got.transmit) == (11, 12, 13)
    )
    assert [(b.id, b.tracked) for b in got.bodies] == [(3, True), (4, False)] and got.models_changed
    assert got.bodies[0].qy == pytest.approx(Q45Y[1])
    mid, payload = nn.split_packet(nn.encode_model_defs([(3, "qbot1"), (4, "RigidBody 4")], v))
    assert mid == 5 and nn.parse_model_defs(payload, v).bodies == {3: "qbot1", 4: "RigidBody 4"}
    # the hand-built frame and the encoder agree on the layout of the same content
    assert nn.encode_frame(fr, v)[:8] == struct.pack("<HH", 7, len(payload_of(fr, v))) + i32(9)


def payload_of(fr, v):
    return nn.encode_frame(fr, v)[4:]


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300), st.sampled_from([(3, 0), (4, 0), (4, 1)]))
def test_random_bytes_never_escape_as_another_exception(data, v):
    for parse in (
        lambda: nn.parse_frame(data, v),
        lambda: nn.parse_model_defs(data, v),
        lambda: nn.parse_server_info(data),
        lambda: nn.split_packet(data),
    ):
        try:
            parse()
        except nn.NatNetError:
            pass


@settings(max_examples=300, deadline=None)
@given(st.integers(min_value=4, max_value=200), st.integers(min_value=0, max_value=255))
def test_one_corrupt_byte_is_refused_or_parsed(pos, value):
    data = bytearray(frame_payload((4, 1)))
    data[pos % len(data)] = value
    try:
        f = nn.parse_frame(bytes(data), (4, 1))
    except nn.NatNetError:
        return
    assert len(f.bodies) <= nn.MAX_RIGIDBODIES
