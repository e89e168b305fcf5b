"""bench/fleet.py's baseline as real processes: the zero-work echo (bench/fleet_echo.py) answers
every frame of the replayer (adp_service/replay.py) over Zenoh on loopback, and the bench's row
carries its figures."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def bench():
    sys.path.insert(0, str(ROOT / "bench"))
    spec = importlib.util.spec_from_file_location("bench_fleet", ROOT / "bench" / "fleet.py")
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def test_the_echo_answers_every_frame_of_the_replayer(bench, tmp_path):
    out = bench.controller_alone(tmp_path, 30, True, 3.0, 120.0, 1.0, echo=True)
    assert out["sent"] >= 120  # 3 s at 120 Hz, on a loaded host at least a third of them
    # every frame is answered (a few may be lost to a stall of this loaded host, not more)
    assert out["skipped"] <= max(3, 0.05 * out["sent"]), out
    assert out["p50"] is not None and 0.0 < out["p50"] < out["max"] + 1e-9
    assert out["ctl_p50"] is None  # the echo writes no controller stats


def test_the_table_sets_the_controller_beside_the_echo(bench):
    run = {"p50": 2.0, "p99": 3.0, "max": 5.0, "skipped": 0, "sent": 100, "cpu_per_robot_s": 1e-3}
    echo = dict(run, p50=0.5, p99=1.0, cpu_per_robot_s=1e-4)
    rows = [bench.Row("frames", 1000, [run]), bench.Row("echo", 1000, [echo])]
    text = bench.table(rows, 120.0, 10.0)
    assert "controller / zero-work echo at N=1000: p50 2.00 / 0.50 ms = 4.00x (+1.50 ms)" in text
    assert "p99 3.00 / 1.00 ms = 3.00x (+2.00 ms)" in text
    assert "target N=1000 at 120 Hz (no frame skipped, p99 < 2 ms): NOT met" in text
