"""The controller on pose frames, as a real process: a frame replayer in the test (exact unicycles
driven by the CommandFrames that come back) feeds ``python -m adp_service.controller`` over
Zenoh on loopback."""

from __future__ import annotations

import json
import threading

from adp_service import checkpoint
from adp_service.config import load_config
from adp_service.replay import FrameDriver

from .labkit import Watcher, events_of, report, run_module, write_config

FLEET = """
[fleet]
count = 6
spacing = 3.0
"""


def _absent(k: int, r: str) -> bool:
    # bot004 is never in a frame; bot003 leaves for 1 s (120 frames) from frame 240 on
    return r == "bot004" or (r == "bot003" and 240 <= k < 360)


def _invalid(k: int, r: str) -> bool:
    return r == "bot006" and 100 <= k < 112  # flagged invalid for 0.1 s: 12 rejects, not stale


def test_every_robot_of_the_frames_is_driven_and_an_absent_one_is_stopped(tmp_path, nodes):
    config = write_config(
        tmp_path,
        FLEET,
        robots=(),
        mirror=None,
        controller={"rate_check": False, "pose_timeout": 0.2, "checkpoint_interval": 1.0},
        nodes=("controller",),
    )
    cfg = load_config(config)
    assert cfg.use_frames() and len(cfg.robots) == 6
    duration = 9.0
    ctl = nodes.start("controller", config, "--duration", str(duration))
    w = Watcher(config)
    try:
        w.wait_for_node("controller")
        drv = FrameDriver(
            w.session,
            "e2e",
            [(r.id, cfg.x0(r)) for r in cfg.robots],
            absent=_absent,
            invalid=_invalid,
        )
        stop = threading.Event()
        th = drv.start(duration + 20.0, stop)
        # the controller ends by itself once every robot that was seen finished its trajectory
        assert ctl.wait(duration + 40.0) == 0, nodes.output("controller")
        stop.set()
        th.join(5)
        drv.close()
    finally:
        w.close()
    st = drv.stats
    s = st.summary()
    stats = json.loads((nodes.run_dir / "controller-stats.json").read_text())
    report(
        "fleet_controller_frames",
        driver=s,
        controller_latency_ms=stats["latency_ms"],
        settle_s={r: v["settle_s"] for r, v in stats["robots"].items()},
    )
    assert stats["stopped_by"] == "trajectory finished", stats["stopped_by"]
    robots = stats["robots"]
    # CommandFrames came back for (nearly) every frame, each robot of the frames in them
    assert s["answered"] >= 0.9 * min(s["sent"], duration * 120), s
    for r in ("bot001", "bot002", "bot005"):
        assert st.commands[r] >= 0.8 * duration * 120, (r, st.commands[r])
        assert robots[r]["mode"] == "done", robots[r]
        # the robot tracked its own offset copy of the trajectory
        assert robots[r]["final_err"] is not None and robots[r]["final_err"] < 0.1, robots[r]
    # the absent robot: stopped in the frames (stop entries only) and reported
    assert st.commands["bot004"] > 0 and st.stops["bot004"] == st.commands["bot004"]
    assert robots["bot004"]["absent"] is True and robots["bot004"]["steps"] == 0
    ev = events_of(nodes.run_dir)
    assert any(e["kind"] == "absent" and e["robot"] == "bot004" for e in ev), ev[-5:]
    # the robot that left: stale once, stopped, then back on track; the others undisturbed
    assert robots["bot003"]["stale_events"] >= 1, robots["bot003"]
    assert any(e["kind"] == "stale_pose" and e["robot"] == "bot003" for e in ev)
    assert any(e["kind"] == "resume" and e["robot"] == "bot003" for e in ev)
    assert st.stops["bot003"] >= 1
    # invalid bodies are rejects of that robot alone
    # (a frame refused whole, after a stall of the machine, would count for both alike)
    assert robots["bot006"]["rejected"] - robots["bot005"]["rejected"] == 12
    assert robots["bot006"]["stale_events"] == robots["bot005"]["stale_events"]
    assert stats["frames"] >= s["answered"]  # one CommandFrame per frame stepped
    lat = stats["latency_ms"]
    assert lat["n"] > 0 and lat["p50"] is not None and lat["p50"] < 50.0, lat
    # the weights of every robot were checkpointed, in the fleet's one file, and load back as
    # the robots' final weights
    assert checkpoint.fleet_path(nodes.run_dir).exists()
    assert not any(checkpoint.path_for(nodes.run_dir, r.id).exists() for r in cfg.robots)
    adp, _ = cfg.gains()
    for r in cfg.robots:
        got = checkpoint.load(nodes.run_dir, r.id, "adp_fxt", adp, 6)
        assert got is not None and got[0] == robots[r.id]["W_final"], (r.id, got)


def test_every_node_takes_the_robots_override_and_refuses_it_without_a_fleet(tmp_path):
    plain = write_config(tmp_path, mirror=None, nodes=("controller",), name="plain.toml")
    for module in ("adp_service.controller", "sim_robot", "robot_bridge", "adp_service.mirror"):
        r = run_module(module, "--config", str(plain), "--robots", "3", "--run-dir", str(tmp_path))
        assert r.returncode == 2, (module, r.stdout, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and "[fleet]" in lines[0], (module, r.stderr)
