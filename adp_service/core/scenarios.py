"""The paper's two scenarios (Section IV) as data, and the gains file they take.

A gains file is TOML with optional ``[adp]``, ``[bc]`` and ``[nh]`` (the variant's) tables whose
fields override the scenario's values; :func:`apply_params` validates the merged
result whole, so a misspelt field or a non-positive gain is refused with the
path to the field.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, TypeVar

import msgspec

from .gains import ADPGains, BCGains, NHGains
from .metrics import PAPER_PERIODS
from .reference import Trajectory, paper_exp_reference, paper_sim_reference

__all__ = [
    "Scenario",
    "SCENARIOS",
    "get_scenario",
    "ParamsError",
    "apply_params",
    "decode_toml",
    "merge_gains",
]

_G = TypeVar("_G", bound=msgspec.Struct)
_T = TypeVar("_T")


class Scenario(msgspec.Struct, frozen=True, kw_only=True):
    """A closed-loop experiment: reference, initial robot pose, gains, horizon."""

    name: str
    description: str
    x0: tuple[float, float, float]
    duration: float
    adp: ADPGains
    bc: BCGains
    make_reference: Callable[[], Trajectory]
    periods: dict[str, tuple[float, float]] = msgspec.field(
        default_factory=lambda: dict(PAPER_PERIODS)
    )
    nh: NHGains = msgspec.field(default_factory=NHGains)
    """Gains of the variant adp_fxt_nh (not the paper's; the same in both scenarios)."""


SCENARIOS: dict[str, Scenario] = {
    "paper-sim": Scenario(
        name="paper-sim",
        description="Section IV-A simulation: straight and turning segments, w_r from (34)",
        x0=(-2.1, -1.6, math.pi / 20),
        duration=60.0,
        adp=ADPGains(
            lam=(1.0, 1.0, 0.4),
            mu=(1.0, 1.0, 0.4),
            alpha=(1.0, 1.0, 0.4),
            beta=(1e5, 1e5, 1.0),
            rho=10.0,
        ),
        bc=BCGains(xi1=3.0, xi2=8.0, xi3=8.0),
        make_reference=paper_sim_reference,
    ),
    "paper-exp": Scenario(
        name="paper-exp",
        description="Section IV-B experiment (QBot 3): 0.3 m/s on a 0.75 m circle",
        x0=(0.5, 0.0, math.pi / 2),
        duration=60.0,
        adp=ADPGains(
            lam=(0.1, 0.1, 0.2),
            mu=(0.1, 0.1, 0.2),
            alpha=(0.1, 0.1, 0.2),
            beta=(200.0, 200.0, 0.3),
            rho=1.0,
        ),
        bc=BCGains(xi1=1.5, xi2=1.5, xi3=1.5),
        make_reference=paper_exp_reference,
    ),
}


def get_scenario(name: str) -> Scenario:
    """The scenario called ``name``; ValueError listing the known ones otherwise."""
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ValueError(
            f"unknown scenario {name!r}; expected one of {', '.join(SCENARIOS)}"
        ) from None


class ParamsError(ValueError):
    """A gains file that cannot be applied; the message names the field."""


class _Params(msgspec.Struct, forbid_unknown_fields=True):
    adp: dict[str, Any] = {}
    bc: dict[str, Any] = {}
    nh: dict[str, Any] = {}


def decode_toml(text: bytes | str, cls: type[_T]) -> _T:
    """``text`` decoded as TOML into ``cls``; :class:`ParamsError` with msgspec's located message
    (or "not valid TOML: ...") otherwise."""
    try:
        return msgspec.toml.decode(text, type=cls)
    except msgspec.ValidationError as e:
        raise ParamsError(str(e)) from None
    except msgspec.DecodeError as e:
        raise ParamsError(f"not valid TOML: {e}") from None


def merge_gains(base: msgspec.Struct, override: dict[str, Any], cls: type[_G], table: str) -> _G:
    """``base`` with the fields of ``override`` replaced, validated whole as ``cls``."""
    try:
        return msgspec.convert({**msgspec.to_builtins(base), **override}, cls)
    except msgspec.ValidationError as e:
        # convert() reports paths from the table's root (`$.lam[2]`): name the table.
        msg = str(e)
        msg = (
            msg.replace("`$", f"`$.{table}", 1) if " - at `$" in msg else f"{msg} - at `$.{table}`"
        )
        raise ParamsError(msg) from None


def apply_params(scenario: Scenario, toml_text: bytes | str) -> Scenario:
    """Return ``scenario`` with the gains of a TOML gains file applied.

    Raises :class:`ParamsError` with msgspec's located message
    (e.g. ``Expected `float` > 0.0 - at `$.adp.lam[2]```).
    """
    p = decode_toml(toml_text, _Params)
    adp = merge_gains(scenario.adp, p.adp, ADPGains, "adp")
    bc = merge_gains(scenario.bc, p.bc, BCGains, "bc")
    nh = merge_gains(scenario.nh, p.nh, NHGains, "nh")
    return msgspec.structs.replace(scenario, adp=adp, bc=bc, nh=nh)
