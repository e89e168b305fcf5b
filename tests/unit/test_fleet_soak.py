"""bench/fleet_soak.py's pieces: the fleet config it runs and its memory verdict."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import pytest

from adp_service.config import load_config

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def soak():
    spec = importlib.util.spec_from_file_location("fleet_soak", ROOT / "bench" / "fleet_soak.py")
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_soak_runs_fleet_sim_on_fresh_ports_in_its_own_run_folder(soak, tmp_path):
    cfg = load_config(soak.write_config(tmp_path, 100))
    ship = load_config(ROOT / "deploy" / "fleet-sim.toml")
    assert cfg.run_dir == str(tmp_path)
    assert set(cfg.zenoh.endpoints) == set(ship.zenoh.endpoints)
    assert not set(cfg.zenoh.endpoints.values()) & set(ship.zenoh.endpoints.values())
    assert cfg.fleet.link.port != ship.fleet.link.port
    # everything else is the shipped lab: the mirror records, the same law and fleet layout
    assert cfg.mirror.mode == "record" and cfg.controller.law == ship.controller.law
    assert cfg.fleet.spacing == ship.fleet.spacing


def test_rss_of_this_process_is_read_and_a_gone_pid_is_none(soak):
    assert soak.rss_kib(os.getpid()) > 1000
    assert soak.rss_kib(2**22 + 1) is None


def test_the_verdict_judges_every_sample_after_the_first_minute(soak):
    # 100 MiB at 60 s; a peak of 115 MiB at 300 s back to 101 MiB at the end: not flat
    kib = 1024
    samples = [[5.0, 50 * kib], [60.0, 100 * kib], [300.0, 115 * kib], [600.0, 101 * kib]]
    f = soak.figures(samples)
    assert f["at_60s"] == 100 and f["end"] == 101 and f["max"] == 115
    assert f["change_end_pct"] == pytest.approx(1.0)
    assert f["max_departure_pct"] == pytest.approx(15.0)
    assert not f["flat"]
    # growth during the first minute does not count
    flat = soak.figures([[5.0, 50 * kib], [60.0, 100 * kib], [600.0, 109 * kib]])
    assert flat["flat"] and flat["max_departure_pct"] == pytest.approx(9.0)
    assert soak.figures([[5.0, 50 * kib]]) == {"at_60s": None}
