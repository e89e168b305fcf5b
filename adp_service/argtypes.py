"""What the command-line parsers of ``adp-service`` and ``adp-service ctl`` share: the type of a
positive number and the ``--config`` option."""

from __future__ import annotations

import argparse
import math

__all__ = ["positive_float", "add_config"]


def positive_float(text: str, what: str = "number") -> float:
    """``text`` as a positive, finite float (an argparse ``type``); otherwise
    :class:`argparse.ArgumentTypeError` saying it must be a positive ``what``."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"must be a positive {what}, got {text}")
    return v


def add_config(p: argparse.ArgumentParser, what: str) -> None:
    """``--config FILE``: ``what`` (a config TOML), by default the embedded ``deploy/sim.toml``."""
    p.add_argument(
        "--config", metavar="FILE", help=f"{what} (default: the embedded deploy/sim.toml)"
    )
