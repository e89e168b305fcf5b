"""``adp-service ctl`` without a service: usage errors are one line and exit 2, before any
network."""

from __future__ import annotations

import pytest

from adp_service.cli import main


@pytest.mark.parametrize(
    "argv, words",
    [
        (["ctl"], "required"),
        (["ctl", "follow"], "robot"),
        (["ctl", "follow", "qbot1"], "one of the arguments"),
        (["ctl", "follow", "qbot1", "--trajectory", "spiral"], "invalid choice"),
        (
            ["ctl", "follow", "qbot1", "--trajectory", "figure-eight", "--csv", "a.csv"],
            "not allowed",
        ),
        (
            ["ctl", "follow", "qbot1", "--csv", "/nonexistent/path.csv"],
            "--csv /nonexistent/path.csv",
        ),
        (["ctl", "follow", "qbot1", "--waypoints", "1,2"], "waypoint 0 '1,2' is not x,y,v"),
        (["ctl", "follow", "qbot1", "--waypoints", ";"], "no waypoint"),
        (["ctl", "stop"], "name a robot or --all"),
        (["ctl", "stop", "qbot1", "--all"], "name a robot or --all"),
        (["ctl", "status", "--config", "/nonexistent.toml"], "config file not found"),
    ],
)
def test_usage_errors_are_one_line_and_exit_2(argv, words, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("adp-service ctl: error: ") and words in err, err
    assert err.count("\n") == 1, err


def test_a_request_out_of_bounds_is_refused_before_it_is_sent(tmp_path, capsys):
    # a duration of two days: the message's bounds (at most a day) refuse it, naming the field
    argv = ["ctl", "follow", "qbot1", "--trajectory", "figure-eight", "--duration", "172800"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "bad request" in err and "86400" in err, err
