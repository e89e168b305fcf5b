"""The argument type and option shared by ``adp-service`` and ``adp-service ctl``."""

import argparse

import pytest

from adp_service.argtypes import add_config, positive_float
from adp_service.cli import build_parser
from adp_service.ctl import build_parser as ctl_parser


@pytest.mark.parametrize("text, value", [("1.5", 1.5), ("1e-9", 1e-9), (" 3 ", 3.0)])
def test_positive_float_accepts(text, value):
    assert positive_float(text) == value


@pytest.mark.parametrize(
    "text, message",
    [
        ("0", "must be a positive number, got 0"),
        ("-2", "must be a positive number, got -2"),
        ("nan", "must be a positive number, got nan"),
        ("inf", "must be a positive number, got inf"),
        ("five", "not a number: 'five'"),
    ],
)
def test_positive_float_refuses_naming_the_text(text, message):
    with pytest.raises(argparse.ArgumentTypeError) as e:
        positive_float(text)
    assert str(e.value) == message


def test_positive_float_names_what_it_wants():
    with pytest.raises(argparse.ArgumentTypeError) as e:
        positive_float("-1", "number of seconds")
    assert str(e.value) == "must be a positive number of seconds, got -1"


def test_add_config():
    p = argparse.ArgumentParser()
    add_config(p, "the thing's TOML")
    assert p.parse_args([]).config is None
    assert p.parse_args(["--config", "x.toml"]).config == "x.toml"
    assert "the thing's TOML (default: the embedded deploy/sim.toml)" in p.format_help()


def test_both_parsers_take_config_and_ctl_timeouts_keep_their_defaults():
    assert build_parser().parse_args(["--config", "a.toml"]).config == "a.toml"
    ctl = ctl_parser()
    assert ctl.parse_args(["status"]).timeout == 5.0
    assert ctl.parse_args(["watch", "r1"]).timeout == 3600.0
    watch = ctl.parse_args(["watch", "r1", "--config", "b.toml", "--timeout", "7"])
    assert (watch.config, watch.timeout) == ("b.toml", 7.0)
    follow = ctl.parse_args(["follow", "r1", "--trajectory", "paper-exp", "--start-at", "12.5"])
    assert (follow.t_offset, follow.duration, follow.start_at) == (0.0, 0.0, 12.5)
