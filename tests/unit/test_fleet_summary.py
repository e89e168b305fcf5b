"""The run summary at fleet size: today's keys, the fleet's counts, pooled latency, five robots
printed."""

from __future__ import annotations

import json

from adp_service.config import decode_config
from adp_service.launcher import build_summary, format_summary

TODAY = {
    "run_dir",
    "law",
    "periods",
    "Jc",
    "Je",
    "settle_s",
    "latency_ms",
    "rejected",
    "dropped",
    "recording",
    "keys",
    "robots",
    "nodes",
}


def _lat(p50, p99, mx, n):
    return {"p50": p50, "p99": p99, "max": mx, "n": n}


def _write(rd, name, obj):
    (rd / name).write_text(json.dumps(obj))


def _robot(i, settle, err, lat):
    return {
        "Jc": [1.0, 2.0],
        "Je": [0.1, 0.2],
        "settle_s": settle,
        "final_err": err,
        "W_final": [0.0] * 6,
        "periods": ["0-30s", "30-60s"],
        "latency_ms": lat,
    }


def test_a_fleet_summary_keeps_todays_keys_and_adds_the_fleet(tmp_path):
    cfg = decode_config("[fleet]\ncount = 12\n")
    robots = {
        r.id: _robot(
            i, None if i in (3, 7) else 4.0 + i, 0.2 + i / 100, _lat(1.0, 2.0 + i, 3.0 + i, 100)
        )
        for i, r in enumerate(cfg.robots)
    }
    _write(
        tmp_path,
        "controller-stats.json",
        {"law": "adp_fxt", "robots": robots, "latency_ms": _lat(0.9, 12.5, 14.0, 1200)},
    )
    s = build_summary(tmp_path, cfg)
    assert TODAY <= set(s)
    assert s["robots_count"] == 12 and s["settled_count"] == 10
    lat = s["latency_ms"]
    assert (lat["p50"], lat["p99"], lat["max"], lat["n"]) == (0.9, 12.5, 14.0, 1200)
    assert lat["p99_worst_robot"] == 13.0 and lat["worst_robot"] == "bot012"
    s["stopped_by"] = "trajectory finished"
    text = format_summary(s)
    shown = sorted((text.index(f"robot {r}:"), r) for r in robots if f"robot {r}:" in text)
    shown = [r for _, r in shown]
    # the unsettled ones first (the larger final error first), then the latest to settle
    assert shown == ["bot008", "bot004", "bot012", "bot011", "bot010"], shown
    assert "12 robots, 10 settled" in text and "worst robot's p99 13.000 ms (bot012)" in text


def test_the_sims_pooled_latency_wins_and_one_robot_is_as_today(tmp_path):
    cfg = decode_config("[fleet]\ncount = 2\n")
    robots = {r.id: _robot(0, 5.0, 0.01, _lat(1.0, 2.0, 3.0, 10)) for r in cfg.robots}
    _write(tmp_path, "controller-stats.json", {"law": "adp_fxt", "robots": robots})
    sim_robots = {r.id: {"latency_ms": _lat(2.0, 4.0, 5.0, 10)} for r in cfg.robots}
    _write(
        tmp_path, "sim-stats.json", {"robots": sim_robots, "latency_ms": _lat(2.1, 4.2, 5.0, 20)}
    )
    s = build_summary(tmp_path, cfg)
    assert s["latency_ms"]["p50"] == 2.1 and s["latency_ms"]["p99_worst_robot"] == 4.0
    (tmp_path / "sim-stats.json").unlink()
    _write(
        tmp_path,
        "sim-stats.json",
        {
            "robots": {
                "bot001": {"latency_ms": _lat(2.0, 4.0, 5.0, 10)},
                "bot002": {"latency_ms": _lat(3.0, 9.0, 9.5, 30)},
            }
        },
    )
    s = build_summary(tmp_path, cfg)
    lat = s["latency_ms"]  # pooled from the robots' own figures, marked so
    assert lat["approx"] and lat["n"] == 40 and lat["p50"] == 3.0 and lat["p99"] == 9.0
    one = decode_config("")
    _write(
        tmp_path,
        "controller-stats.json",
        {"law": "adp_fxt", "robots": {"qbot1": _robot(0, 5.0, 0.01, _lat(1.0, 2.0, 3.0, 10))}},
    )
    (tmp_path / "sim-stats.json").unlink()
    s = build_summary(tmp_path, one)
    assert s["robots_count"] == 1 and s["latency_ms"]["p99"] == 2.0
    s["stopped_by"] = "x"
    assert "robot qbot1:" in format_summary(s) and "settled;" not in format_summary(s)
