"""The bridge's kobuki link as real processes on loopback: the Kobuki emulator plays the base (its
serial protocol over TCP, as a ser2net bridge would carry it) and publishes the true pose; this test
plays the controller, then the real controller closes the loop.
"""

from __future__ import annotations

import json
import math

import pytest

from adp_service.config import load_config
from adp_service.transport import open_session

from .labkit import (
    LINK_TESTS,
    ROBOT,
    Driver,
    events_of,
    free_ports,
    link_config,
    rate,
    run_module,
    settle_through_the_bridge,
    start_kobuki_emulator,
    wait_for,
    write_config,
)

# tests --------------------------------------------------------------------------------------------


@pytest.fixture
def kobuki_lab(tmp_path, nodes):
    (emu_port,) = free_ports(1)
    config = link_config(tmp_path, f'{{ kind = "kobuki", tcp = "127.0.0.1:{emu_port}" }}')
    start_kobuki_emulator(
        nodes,
        emu_port,
        "--config",
        str(config),
        "--corrupt-every",
        "25",
        "--stats",
        str(tmp_path / "emulator-stats.json"),
    )
    return config, nodes, emu_port


def test_bridge_drives_the_emulated_kobuki_stops_it_and_counts_bad_packets(kobuki_lab, tmp_path):
    config, nodes, emu_port = kobuki_lab
    run_dir = nodes.run_dir
    cfg = load_config(config)
    nodes.start("bridge", config)
    with open_session(cfg, "controller") as session:
        ctl = Driver(cfg, session)
        wait_for(
            lambda: ctl.latest() and ctl.links,
            20,
            "poses from the emulator and LinkStats from the bridge",
        )
        p0 = ctl.wait_still()
        assert (p0.x, p0.y, p0.theta) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
        t0, t1 = ctl.drive(0.2, 0.5, 1.2)
        mid = ctl.poses_between(t0 + 0.3, t1)
        assert len(mid) > 80
        assert math.hypot(rate(mid, lambda p: p.x), rate(mid, lambda p: p.y)) == pytest.approx(
            0.2, rel=0.03
        )
        assert rate(mid, lambda p: p.theta) == pytest.approx(0.5, rel=0.03)
        # no firmware watchdog in the emulator (the Kobuki documents none): only the bridge can stop
        # it
        assert ctl.stop_time(t1) - t1 <= 0.5 + 0.15
        # far above the base's 0.7 m/s: clipped
        t0, t1 = ctl.drive(3.0, 0.0, 0.8)
        mid = ctl.poses_between(t0 + 0.3, t1)
        assert math.hypot(rate(mid, lambda p: p.x), rate(mid, lambda p: p.y)) == pytest.approx(
            0.7, rel=0.03
        )
        ctl.wait_still()
        with ctl.lock:
            link = ctl.links[-1]
        assert (
            link.acked > 50
            and link.rejected >= 1
            and link.rtt_ms_p50 == pytest.approx(20.0, abs=3.0)
        )
    assert nodes.stop("bridge") == 0, nodes.output("bridge")
    assert "Traceback" not in nodes.output("bridge")
    stats = json.loads((run_dir / "bridge-stats.json").read_text())
    r = stats["robots"][ROBOT]
    assert r["kind"] == "kobuki" and r["address"] == f"kobuki tcp 127.0.0.1:{emu_port}"
    link = r["link"]
    assert link["measure"] == "feedback_period" and link["acked"] > 150 and link["sent"] > 50
    assert link["rejected_by_reason"].get("bad_checksum", 0) >= 5  # every 25th packet was corrupted
    assert link["loss"] < 0.1 and link["rtt_ms_p50"] == pytest.approx(20.0, abs=3.0)
    assert (
        r["frames"]["stop_transitions"] >= 2
        and r["frames"]["stop_frames"] >= 3
        and r["frames"]["clipped"] > 5
    )
    assert (
        r["odometry"]["sensors"]["battery_v"] == pytest.approx(16.7)
        and r["odometry"]["stopped"] is True
    )
    counters = stats["counters"][f"kobuki/tcp/127.0.0.1:{emu_port}"]
    assert counters["received"] == link["acked"] + link["rejected"]
    kinds = {(e["node"], e["kind"]) for e in events_of(run_dir)}
    assert {
        ("bridge", "stop"),
        ("bridge", "resume"),
        ("bridge", "reject"),
        ("bridge", "shutdown"),
    } <= kinds
    assert nodes.stop("emulator") == 0
    emu = json.loads((tmp_path / "emulator-stats.json").read_text())
    assert emu["last_command"] == {"speed_mm_s": 0, "radius_mm": 0} and emu["rejected"] == 0
    assert emu["refused"] == 0 and emu["clients"] == 1


@pytest.mark.parametrize(
    "link,needle",
    [
        ('{ kind = "kobuki", tcp = "127.0.0.1:PORT" }', "Connection refused"),
        ('{ kind = "kobuki", device = "/dev/nonexistent-kobuki" }', "No such file or directory"),
    ],
)
def test_unreachable_kobuki_is_one_line_and_exit_2(tmp_path, link, needle):
    (port,) = free_ports(1)
    config = write_config(tmp_path, link=link.replace("PORT", str(port)), **LINK_TESTS)
    r = run_module("robot_bridge", "--config", str(config), "--run-dir", str(tmp_path / "run"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert (
        r.stderr.startswith(f"robot-bridge: error: robot {ROBOT}: cannot open the Kobuki on ")
        and needle in r.stderr
    )


def test_controller_settles_through_the_kobuki_link(tmp_path, nodes):
    (emu_port,) = free_ports(1)
    config = write_config(
        tmp_path, link=f'{{ kind = "kobuki", tcp = "127.0.0.1:{emu_port}" }}', **LINK_TESTS
    )
    start_kobuki_emulator(nodes, emu_port, "--config", str(config))
    link = settle_through_the_bridge(nodes, config)
    assert link["acked"] > 500 and link["loss"] < 0.05
