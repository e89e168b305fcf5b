"""The elementary functions the core's arithmetic needs, for floats or for numpy arrays.

The laws and the limiter are written once with ``+ - * /`` and these few
functions; ``ops=SCALAR`` runs them on Python floats (a few microseconds a
step, no numpy), ``ops=NUMPY`` element-wise on arrays (the batch over many
robots).  Branches on values (``if ops.any(x > c)``) are the only control
flow, and they skip work that would change nothing.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

__all__ = ["Ops", "SCALAR", "NUMPY", "FloatArray", "Num", "Weights"]

FloatArray = NDArray[np.float64]
"""An array of float64: one entry per robot in the batch."""
Num = Any
"""A float, or (with ``ops=NUMPY``) a :data:`FloatArray`: the core's arithmetic runs on both.

Typed ``Any`` because a union would make every ``+`` and ``math.cos`` an error; the
tests hold the scalar and the array paths equal."""
Weights = tuple[float, ...] | FloatArray
"""Critic weights: a tuple of floats for one robot, an array (n_weights, N) for a batch."""


class Ops(NamedTuple):
    """Element-wise functions for one kind of number (floats or arrays)."""

    sin: Callable[[Any], Any]
    cos: Callable[[Any], Any]
    tanh: Callable[[Any], Any]
    sroot: Callable[[Any, float], Any]
    """``sroot(x, e) = sign(x) |x|^e``."""
    isfinite: Callable[[Any], Any]
    clip: Callable[[Any, float, float], Any]
    """``clip(x, lo, hi)``: x limited to [lo, hi] (lo <= hi, x finite)."""
    maximum: Callable[[Any, Any], Any]
    where: Callable[[Any, Any, Any], Any]
    """``where(cond, a, b)``: a where cond holds, b elsewhere."""
    any: Callable[[Any], bool]
    all: Callable[[Any], bool]


def _sroot_scalar(x: float, e: float) -> float:
    return math.copysign(abs(x) ** e, x)


def _sroot_array(x: Any, e: float) -> Any:
    return np.sign(x) * np.abs(x) ** e


def _clip_scalar(x: float, lo: float, hi: float) -> float:
    return hi if x > hi else (lo if x < lo else x)


def _max_scalar(a: float, b: float) -> float:
    return a if a > b else b


def _where_scalar(c: bool, a: Any, b: Any) -> Any:
    return a if c else b


SCALAR = Ops(
    math.sin,
    math.cos,
    math.tanh,
    _sroot_scalar,
    math.isfinite,
    _clip_scalar,
    _max_scalar,
    _where_scalar,
    bool,
    bool,
)
NUMPY = Ops(
    np.sin,
    np.cos,
    np.tanh,
    _sroot_array,
    np.isfinite,
    np.clip,
    np.maximum,
    np.where,
    np.any,
    np.all,
)
