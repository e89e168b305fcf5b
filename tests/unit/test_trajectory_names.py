"""The named trajectories are listed once in code (core.reference.TRAJECTORIES); the config
schema, the mission message and ``ctl follow`` spell the names out for their own users (a TOML
schema, a wire schema, a --help).  These tests hold every list to the one table."""

from __future__ import annotations

import typing

from adp_service.config import ControllerConfig
from adp_service.core.reference import TRAJECTORIES
from adp_service.ctl import build_parser
from adp_service.messages import MissionFollow


def _literal(tp) -> set[str]:
    """The strings of a Literal, looked through Annotated."""
    while typing.get_origin(tp) is typing.Annotated:
        tp = typing.get_args(tp)[0]
    assert typing.get_origin(tp) is typing.Literal, tp
    return set(typing.get_args(tp))


def test_config_trajectories_are_the_named_ones_and_csv():
    hints = typing.get_type_hints(ControllerConfig, include_extras=True)
    assert _literal(hints["trajectory"]) == set(TRAJECTORIES) | {"csv"}


def test_mission_trajectories_are_the_named_ones_or_none():
    hints = typing.get_type_hints(MissionFollow, include_extras=True)
    assert _literal(hints["trajectory"]) == set(TRAJECTORIES) | {""}


def test_ctl_follow_offers_the_named_trajectories():
    ap = build_parser()
    sub = next(a for a in ap._actions if a.choices and "follow" in a.choices)
    follow = sub.choices["follow"]
    opt = next(a for a in follow._actions if "--trajectory" in a.option_strings)
    assert set(opt.choices) == set(TRAJECTORIES)
