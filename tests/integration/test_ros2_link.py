"""The bridge's ros2 link as real processes: a ROS-2-like peer (sim_robot.ros2_peer) subscribes to
the robot's Twist key, moves a simulated base, publishes Odometry in CDR and the true pose; this
test plays the controller and then the real controller closes the loop.  Both key forms:
zenoh-bridge-ros2dds and rmw_zenoh.
"""

from __future__ import annotations

import json
import math
import re
import time

import pytest

from adp_service.config import load_config
from adp_service.transport import open_session
from robot_bridge.links.ros2 import codec as ros2

from .labkit import (
    LINK_TESTS,
    ROBOT,
    Driver,
    events_of,
    link_config,
    rate,
    settle_through_the_bridge,
    start_ros2_peer,
    wait_for,
    write_config,
)


@pytest.fixture(params=["bridge", "rmw_zenoh"])
def ros2_lab(tmp_path, request, nodes):
    style = request.param
    link = f'{{ kind = "ros2", namespace = "/bot1", key_style = "{style}" }}'
    config = link_config(tmp_path, link)
    start_ros2_peer(nodes, config, "--stats", str(tmp_path / "peer.json"))
    return style, config, nodes


def test_bridge_drives_the_ros2_peer_and_reads_its_odometry(ros2_lab, tmp_path):
    style, config, nodes = ros2_lab
    run_dir = nodes.run_dir
    cfg = load_config(config)
    cmd_key = ros2.topic_key("/bot1", "cmd_vel", style)
    odom_key = ros2.topic_key("/bot1", "odom", style, ros2.ODOMETRY)
    assert nodes.output("peer").startswith(
        f"ros2-peer: {ROBOT} on {cmd_key}, odometry on {odom_key}"
    )
    nodes.start("bridge", config)
    with open_session(cfg, "controller") as session:
        ctl = Driver(cfg, session)
        ctl.wait_replies("poses and odometry feedback")
        ctl.wait_still()
        t0, t1 = ctl.drive(0.2, -0.5, 1.2)
        mid = ctl.poses_between(t0 + 0.3, t1)
        assert math.hypot(rate(mid, lambda p: p.x), rate(mid, lambda p: p.y)) == pytest.approx(
            0.2, rel=0.03
        )
        assert rate(mid, lambda p: p.theta) == pytest.approx(-0.5, rel=0.03)
        # the bridge's stop comes first (0.5 s); the peer's own cmd_vel timeout is the same 0.5 s
        assert ctl.stop_time(t1) - t1 <= 0.5 + 0.15
        # truncated and garbled Odometry samples on the odom key are refused and counted by the
        # bridge
        good = ros2.encode_odometry(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        for bad in (good[:40], good[:3], b"\x07\x07" + good[2:]):
            session.put(odom_key, bad)
        with ctl.lock:
            n = len(ctl.links)
        wait_for(
            lambda: len(ctl.links) > n + 1 and ctl.links[-1].rejected >= 3,
            5,
            "the rejects in LinkStats",
        )
        with ctl.lock:
            link = ctl.links[-1]
        still = ctl.latest()  # odometry frame = world frame here (start pose 0, 0, 0)
        assert link.acked > 50 and (link.odom_x, link.odom_y, link.odom_theta) == pytest.approx(
            (still.x, still.y, still.theta), abs=0.01
        )
    assert nodes.stop("bridge") == 0, nodes.output("bridge")
    stats = json.loads((run_dir / "bridge-stats.json").read_text())
    r = stats["robots"][ROBOT]
    assert r["kind"] == "ros2" and r["address"] == f"ros2 {cmd_key}"
    assert r["link"]["measure"] == "feedback_period" and r["link"]["subscribers"] is True
    assert r["link"]["rejected_by_reason"] == {"truncated": 2, "bad_header": 1}
    assert r["odometry"]["stopped"] is True and r["frames"]["stop_frames"] >= 3
    assert (
        stats["counters"][
            f"ros2/{ros2.topic_key('/bot1', 'odom', style, ros2.ODOMETRY, type_hash='*')}"
        ]["rejected"]
        == 3
    )
    assert ("bridge", "reject") in {(e["node"], e["kind"]) for e in events_of(run_dir)}
    assert nodes.stop("peer") == 0
    peer = json.loads((tmp_path / "peer.json").read_text())
    assert peer["twists"] > 50 and peer["rejected"] == 0


# Non-default link settings, and the keys they give, written by hand from rmw_zenoh's design.md
# (<domain_id>/<fully_qualified_name>/<type_name>/<type_hash>) and zenoh-bridge-ros2dds's naming.
# With rmw_zenoh keys both ends are in the ROS graph: the liveliness tokens of design.md's
# "Graph Cache", @ros2_lv/<domain>/<zid>/<node id>/<entity id>/ and then these chunks
# (enclave, namespace, node, topic, type, hash, QoS).
_TW, _OD = "geometry_msgs::msg::dds_::Twist_", "nav_msgs::msg::dds_::Odometry_"
_NH = "TypeHashNotSupported"
RMW_TOKENS = {
    "bridge": {
        "NN/%/%bot1/adp_bridge_qbot1",
        f"MP/%/%bot1/adp_bridge_qbot1/%bot1%cmd_vel/{_TW}/{_NH}/::,10:,:,:,,",
        f"MS/%/%bot1/adp_bridge_qbot1/%bot1%wheel_odom/{_OD}/{_NH}/2::,10:,:,:,,",
    },
    "peer": {
        "NN/%/%bot1/adp_sim_base_qbot1",
        f"MS/%/%bot1/adp_sim_base_qbot1/%bot1%cmd_vel/{_TW}/{_NH}/::,10:,:,:,,",
        f"MP/%/%bot1/adp_sim_base_qbot1/%bot1%wheel_odom/{_OD}/{_NH}/::,10:,:,:,,",
    },
}
ODD_LINKS = [
    (
        '{ kind = "ros2", namespace = "/bot1", key_style = "rmw_zenoh", domain_id = 2, '
        'type_hash = "unsupported", odom_topic = "wheel_odom" }',
        "2/bot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/TypeHashNotSupported",
        "2/bot1/wheel_odom/nav_msgs::msg::dds_::Odometry_/TypeHashNotSupported",
        RMW_TOKENS,
    ),
    (
        '{ kind = "ros2", namespace = "/bot1", topic = "base/cmd", odom_topic = "base/odom" }',
        "bot1/base/cmd",
        "bot1/base/odom",
        {},
    ),  # zenoh-bridge-ros2dds makes its own DDS entities
]


def graph(session) -> list[set[str]]:
    """The rmw_zenoh graph tokens on domain 2, one set per node: the chunks after the ids."""
    nodes: dict[tuple[str, str], set[str]] = {}
    entities: set[tuple[str, str]] = set()
    for r in session.liveliness().get("@ros2_lv/2/**", timeout=1.0):
        if r.ok is None:
            continue
        key = str(r.ok.key_expr)
        prefix, domain, zid, node, entity, rest = key.split("/", 5)
        # the session id as Zenoh prints it: up to 32 hex digits (no leading zeros)
        assert (prefix, domain) == ("@ros2_lv", "2") and re.fullmatch("[0-9a-f]{1,32}", zid), key
        assert (zid, entity) not in entities, key  # entity ids are unique in a session
        entities.add((zid, entity))
        assert (entity == node) == rest.startswith("NN/"), key  # a node's token: its id twice
        nodes.setdefault((zid, node), set()).add(rest)
    return sorted(nodes.values(), key=sorted)


@pytest.mark.parametrize("link,cmd_key,odom_key,tokens", ODD_LINKS)
def test_peer_and_link_meet_on_the_keys_of_non_default_settings(
    tmp_path, nodes, link, cmd_key, odom_key, tokens
):
    config = link_config(tmp_path, link)
    cfg = load_config(config)
    out = start_ros2_peer(nodes, config, "--stats", str(tmp_path / "peer.json"))
    assert out.startswith(f"ros2-peer: {ROBOT} on {cmd_key}, odometry on {odom_key}"), out
    nodes.start("bridge", config)
    with open_session(cfg, "controller") as session:
        seen = {"cmd": 0, "odom": 0}
        for what, key in (("cmd", cmd_key), ("odom", odom_key)):
            session.declare_subscriber(key, lambda s, w=what: seen.__setitem__(w, seen[w] + 1))
        ctl = Driver(cfg, session)
        ctl.wait_replies("poses and odometry feedback")
        ctl.wait_still()
        t0, t1 = ctl.drive(0.2, 0.0, 0.8)
        moved = ctl.wait_still()
        with ctl.lock:
            link_stats = ctl.links[-1]
        assert graph(session) == sorted(tokens.values(), key=sorted)
        assert nodes.stop("bridge") == 0, nodes.output("bridge")
        time.sleep(0.3)  # the bridge's tokens go with it
        assert graph(session) == ([tokens["peer"]] if tokens else [])
    # the peer got the Twists: driven t1 - t0, then keepalives up to the bridge's 0.5 s timeout
    assert 0.2 * (t1 - t0) - 0.02 <= moved.x <= 0.2 * (t1 - t0 + 0.5 + 0.15)
    assert seen["cmd"] > 20 and seen["odom"] > 20  # both on the hand-written keys
    assert link_stats.odom_x == pytest.approx(moved.x, abs=0.01)  # and the odometry came back
    assert nodes.stop("peer") == 0
    peer = json.loads((tmp_path / "peer.json").read_text())
    assert peer["cmd_key"] == cmd_key and peer["odom_key"] == odom_key and peer["rejected"] == 0


def test_the_peer_refuses_truncated_twists_and_rmw_samples_without_attachment(tmp_path, nodes):
    config = link_config(tmp_path, '{ kind = "ros2", key_style = "rmw_zenoh" }')
    cfg = load_config(config)
    start_ros2_peer(nodes, config, "--stats", str(tmp_path / "p.json"))
    key = ros2.topic_key("", "cmd_vel", "rmw_zenoh")
    att = ros2.rmw_attachment(1, 0, bytes(16))
    with open_session(cfg, "controller") as session:
        pub = session.declare_publisher(key)
        wait_for(lambda: pub.matching_status.matching, 10, "the peer's subscriber")
        pub.put(ros2.encode_twist(0.3, 0.0)[:30], attachment=att)  # truncated
        pub.put(ros2.encode_twist(0.3, 0.0))  # no attachment: rmw_zenoh drops it
        pub.put(ros2.encode_twist(0.0, 0.0), attachment=att)  # a valid stop
        time.sleep(0.5)
    assert nodes.stop("peer") == 0
    peer = json.loads((tmp_path / "p.json").read_text())
    assert (
        peer["rejected_by_reason"] == {"truncated": 1, "no_attachment": 1} and peer["twists"] == 1
    )
    assert peer["final_pose"]["x"] == pytest.approx(0.0, abs=1e-9)  # nothing moved it


def test_controller_settles_through_the_ros2_link(tmp_path, nodes):
    config = write_config(tmp_path, link='{ kind = "ros2", namespace = "/bot1" }', **LINK_TESTS)
    start_ros2_peer(nodes, config)
    link = settle_through_the_bridge(nodes, config)
    assert link["sent"] > 500 and link["acked"] > 300
