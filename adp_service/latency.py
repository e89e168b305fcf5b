"""Latency figures (ms) of a run: the one stats type every node keeps, and their pooling.

* :class:`LatencyStats` keeps one stream of values (one robot's pose-to-command latencies in
  the controller, pose-to-arrival ones at a robot's end of the link, a fleet's frame
  latencies): exact count and max, a seeded uniform reservoir sample for the percentiles
  (exact while fewer than ``capacity`` values were added), memory fixed however long the run.
  :meth:`LatencyStats.pooled` makes one stream of several (the robots of a fleet).
* :func:`pool_summaries` pools what other processes wrote (their summaries only, no
  sample): bounds, marked ``approx``.

No I/O, no clock.
"""

from __future__ import annotations

import random
from array import array
from collections.abc import Iterable

import numpy as np

__all__ = ["LatencyStats", "pool_summaries"]


class LatencyStats:
    """Percentiles of a stream of values: exact count and max, a uniform reservoir sample for
    p50/p99 (and p25/p75).

    Exact while fewer than ``capacity`` values were added (16 minutes at 100 Hz with the
    default), a uniform random sample of all of them after.

    Parameters
    ----------
    capacity : int
        Reservoir size (values kept, 8 bytes each).
    seed : int
        Seed of the reservoir's replacement choices.
    quartiles : bool
        Whether :meth:`summary` also gives ``p25`` and ``p75``.
    """

    def __init__(self, capacity: int = 100_000, seed: int = 0, quartiles: bool = True):
        self.capacity = capacity
        self.quartiles = quartiles
        self.n = 0
        self.max: float | None = None
        self._sample = array("d")  # 8 bytes a value (a list of floats takes 32)
        self._rng = random.Random(seed)
        self._random = self._rng.random

    def add(self, value: float) -> None:
        """Add one value."""
        self.n += 1
        if self.max is None or value > self.max:
            self.max = value
        if len(self._sample) < self.capacity:
            self._sample.append(value)
        else:
            j = int(self._random() * self.n)  # uniform in [0, n): randrange costs 0.4 us more
            if j < self.capacity:
                self._sample[j] = value

    @classmethod
    def pooled(cls, stats: Iterable[LatencyStats]) -> LatencyStats:
        """One stream of every value of ``stats`` (the robots of a fleet): exact count and max,
        percentiles over their samples together, exact while each was.

        A stream whose sample stands for fewer values a kept value than the sparsest one's is
        thinned to that rate, so the pooled sample stays uniform over all the values."""
        stats = list(stats)
        kept = [len(s._sample) for s in stats]
        out = cls(capacity=max(1, sum(kept)), quartiles=all(s.quartiles for s in stats))
        per = max((s.n / k for s, k in zip(stats, kept) if k), default=1.0)
        for s, k in zip(stats, kept):
            out.n += s.n
            if s.max is not None:
                out.max = s.max if out.max is None else max(out.max, s.max)
            take = min(k, round(s.n / per))
            if take < k:
                out._sample.extend(out._rng.sample(list(s._sample), take))
            else:
                out._sample.extend(s._sample)
        return out

    def summary(self) -> dict:
        """``{"p50", "p99", "max", "n"}`` (ms, to 0.1 us) and, with ``quartiles``, ``"p25"`` and
        ``"p75"``; all but n are None before any value."""
        qs = (25, 50, 75, 99) if self.quartiles else (50, 99)
        if self._sample:
            p: dict[int, float | None] = {
                q: round(float(x), 4)
                for q, x in zip(qs, np.percentile(np.asarray(self._sample), qs))
            }
        else:
            p = dict.fromkeys(qs)
        mx = None if self.max is None else round(float(self.max), 4)
        out = {"p50": p[50], "p99": p[99], "max": mx, "n": self.n}
        if self.quartiles:
            out.update(p25=p[25], p75=p[75])
        return out


def pool_summaries(lats: Iterable[dict]) -> dict:
    """Latencies of many robots together from their ``{p50, p99, max, n}`` alone (figures of
    other processes, no sample): ``n`` and ``max`` exact, ``p50`` the n-weighted median of the
    robots' medians, ``p99`` the worst robot's (an upper bound); marked ``approx``."""
    lats = [d for d in lats if d and d.get("n")]
    if not lats:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    med = sorted((d["p50"], d["n"]) for d in lats if d.get("p50") is not None)
    half, acc, p50 = sum(n for _, n in med) / 2.0, 0, None
    for v, n in med:
        acc += n
        if acc >= half:
            p50 = v
            break
    p99s = [d["p99"] for d in lats if d.get("p99") is not None]
    maxes = [d["max"] for d in lats if d.get("max") is not None]
    return {
        "p50": p50,
        "p99": max(p99s) if p99s else None,
        "max": max(maxes) if maxes else None,
        "n": sum(d["n"] for d in lats),
        "approx": True,
    }
