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
        (["ctl", "status", "--timeout", "-1"], "must be a positive number of seconds"),
        (["ctl", "watch", "qbot1", "--timeout", "nan"], "must be a positive number of seconds"),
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
    assert "--duration: " in err, err  # the field named as the option, not by its index


@pytest.mark.parametrize("cmd", [[], ["follow"], ["pause"], ["stop"], ["status"], ["watch"]])
def test_help_tells_the_exit_codes(cmd, capsys):
    with pytest.raises(SystemExit) as e:
        main(["ctl", *cmd, "--help"])
    assert e.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "0 the request was accepted" in out and "2 a usage or connection error" in out, out


def test_busy_names_the_option_that_takes_over(capsys):
    from adp_service.ctl import _verdict
    from adp_service.messages import MissionReply

    r = MissionReply(
        schema=1,
        robot="qbot1",
        seq=1,
        stamp=0.0,
        accepted=False,
        reason="busy",
        detail="mission 'a' is following: set replace to take over",
        mission="a",
        state="following",
        progress=0.5,
        error=0.0,
    )
    assert _verdict([r], None) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--replace" in err, err


def test_duration_is_refused_in_service_mode(tmp_path, capsys):
    cfg = tmp_path / "svc.toml"
    cfg.write_text('[controller]\nmode = "service"\n', encoding="utf-8")
    assert main(["--config", str(cfg), "--duration", "5", "--run-dir", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "--duration does not apply in service mode" in err and err.count("\n") == 1, err
    assert not (tmp_path / "r").exists()  # nothing started
