"""Why the lab stopped, when the controller exits 0 by itself: its own word, from its stats.

A terminal's Ctrl-C reaches the controller and the launcher together; the controller may be gone
before the launcher's handler has run, and the run must still say SIGINT, not that the trajectory
finished (seen once in CI)."""

from __future__ import annotations

import json

from adp_service.launcher import _stopped_by


def test_the_controllers_reason_is_taken(tmp_path):
    stats = tmp_path / "controller-stats.json"
    for why in ("SIGINT", "SIGHUP", "trajectory finished", "launcher gone"):
        stats.write_text(json.dumps({"node": "controller", "stopped_by": why}))
        assert _stopped_by(stats) == why


def test_no_reason_on_record_is_the_trajectory_ending(tmp_path):
    stats = tmp_path / "controller-stats.json"
    assert _stopped_by(stats) == "trajectory finished"  # no file
    stats.write_text("{not json")
    assert _stopped_by(stats) == "trajectory finished"
    stats.write_text(json.dumps({"node": "controller"}))
    assert _stopped_by(stats) == "trajectory finished"
    stats.write_text(json.dumps(["a list"]))
    assert _stopped_by(stats) == "trajectory finished"
