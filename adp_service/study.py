"""Studies of the fixed-time claim: Monte Carlo over initial poses, gain sweeps, loop rates.

Pure computation over the core's simulators, plus small renderers; the CLI
(:mod:`.cli`) handles files, progress and Ctrl-C.  Every study is seeded and
deterministic: the same arguments give the same table.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from typing import NamedTuple

import msgspec
import numpy as np

from .core import (
    LAW_NAMES,
    VARIANT,
    ADPGains,
    BCGains,
    Limits,
    Scenario,
    make_law,
    simulate_continuous,
    simulate_sampled,
    tracking_error,
)
from .core.batch import simulate_batch
from .core.scenarios import ParamsError, decode_toml, merge_gains

__all__ = [
    "STUDY_LAWS",
    "sample_initial_poses",
    "t_max_bound",
    "FixedTimeStudy",
    "run_fixed_time",
    "summarize_fixed_time",
    "format_fixed_time",
    "envelope",
    "ENVELOPE_TOL",
    "bin_edges",
    "search_worst",
    "physical_minimum",
    "plot_fixed_time",
    "GridSpec",
    "parse_grid",
    "run_gains",
    "format_gains",
    "plot_gains",
    "min_stable_rate",
    "rate_check",
]

STUDY_LAWS = (*LAW_NAMES, VARIANT)
N_BINS = 5
ENVELOPE_TOL = 0.05
"""How much the largest settle time of the two largest-error bins may exceed that of the
bins below them (relative) and still count as a flat bound: a margin for what is left of
the sampling noise after the worst-case search (docs/variant.md)."""


def sample_initial_poses(
    scenario: Scenario, n: int, max_offset: float, max_heading: float, seed: int
) -> np.ndarray:
    """``n`` robot start poses around the reference's start, shape (n, 3).

    Position offsets uniform over the disc of radius ``max_offset`` (m), in
    every direction; heading offsets uniform in [-max_heading, max_heading] (rad).
    """
    rng = np.random.default_rng(seed)
    r = max_offset * np.sqrt(rng.uniform(size=n))
    a = rng.uniform(0.0, 2 * math.pi, n)
    h = rng.uniform(-max_heading, max_heading, n)
    r0 = scenario.make_reference().sample(0.0)
    return np.stack([r0.x + r * np.cos(a), r0.y + r * np.sin(a), r0.theta + h], axis=1)


def t_max_bound(g: ADPGains, eps: float = 0.5) -> float:
    """The bound (27), T_max = 2q/(delta eps (q-p)) + 1/(phi eps), as optimistically as the paper
    allows.

    delta2 = 2^((p+q)/2q) min(alpha) and phi2 = 4 min(beta) come from (25);
    delta1 and phi1 depend on the unknown ideal weights and the Young
    constants of the appendix, so they are taken as not binding
    (delta = delta2, phi = 2 phi2).  The true bound is at least this.
    """
    p, q = g.p, g.q
    delta = 2 ** ((p + q) / (2 * q)) * min(g.alpha)
    phi = 2 * 4 * min(g.beta)
    return 2 * q / (delta * eps * (q - p)) + 1 / (phi * eps)


def _law(name: str, sc: Scenario):
    return make_law(name, sc.adp, sc.bc, sc.nh)


def _nominal(sim, law, sc: Scenario, *rate: float, **kw):
    """``sim(law, reference, x0, duration, *rate, R=..., Q=..., **kw)`` on the scenario's reference,
    nominal start, horizon and weights (``rate`` for the sampled simulators only)."""
    return sim(law, sc.make_reference(), sc.x0, sc.duration, *rate, R=sc.adp.R, Q=sc.adp.Q, **kw)


def _worker_init() -> None:
    import signal

    # Ctrl-C goes to the whole process group: the parent decides, workers carry on or are ended.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextmanager
def _pool(workers: int):
    """A process pool (None for one worker) whose workers are ended, not waited for, on
    KeyboardInterrupt."""
    ex = ProcessPoolExecutor(max_workers=workers, initializer=_worker_init) if workers > 1 else None
    try:
        yield ex
    except KeyboardInterrupt:
        if ex:
            procs = list(getattr(ex, "_processes", {}).values())
            ex.shutdown(wait=False, cancel_futures=True)
            for p in procs:  # do not leave a chunk computing for nobody
                p.terminate()
            ex = None
        raise
    finally:
        if ex:
            ex.shutdown()


def _run_chunk(args):
    name, sc, x0, horizon, mode, rate, saturate = args
    law = _law(name, sc)
    limits = Limits() if saturate else None
    if mode == "sampled":
        b = simulate_batch(
            law,
            sc.make_reference(),
            x0,
            horizon,
            rate,
            R=sc.adp.R,
            Q=sc.adp.Q,
            limits=limits,
            periods={"all": (0.0, horizon)},
        )
        return b.z0, b.settle_s
    z0 = np.empty(len(x0))
    settle = np.empty(len(x0))
    for i, p in enumerate(x0):
        r = simulate_continuous(
            law,
            sc.make_reference(),
            p,
            horizon,
            R=sc.adp.R,
            Q=sc.adp.Q,
            limits=limits,
            periods={"all": (0.0, horizon)},
        )
        z0[i] = r.err_norm[0]
        s = r.settle_time()
        settle[i] = np.nan if s is None else s
    return z0, settle


class FixedTimeStudy(NamedTuple):
    """Raw results: per controller, |z(0)| and settle time (NaN: never) of each sample done."""

    scenario: str
    mode: str
    rate: float | None
    saturate: bool
    horizon: float
    samples: int
    max_offset: float
    max_heading: float
    seed: int
    z0: dict
    settle: dict
    complete: bool


def run_fixed_time(
    sc: Scenario,
    samples: int = 1000,
    max_offset: float = 1.0,
    max_heading: float = math.pi / 2,
    mode: str = "sampled",
    rate: float = 100.0,
    saturate: bool = True,
    seed: int = 0,
    horizon: float = 30.0,
    controllers: Iterable[str] = STUDY_LAWS,
    workers: int | None = None,
    chunk: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> FixedTimeStudy:
    """The Monte Carlo over initial poses, in chunks over ``workers`` processes.

    Stops cleanly on KeyboardInterrupt, returning what was done
    (``complete=False``).
    """
    controllers = list(controllers)
    x0 = sample_initial_poses(sc, samples, max_offset, max_heading, seed)
    if chunk is None:  # big chunks vectorise well; four per controller keep the progress bar moving
        chunk = max(25, -(-samples // 4)) if mode == "sampled" else 2
    c = chunk
    jobs = [(name, i) for name in controllers for i in range(0, samples, c)]
    z0 = {n: np.full(samples, np.nan) for n in controllers}
    settle = {n: np.full(samples, np.nan) for n in controllers}
    done_mask = {n: np.zeros(samples, bool) for n in controllers}
    workers = workers or min(2, os.cpu_count() or 1)
    complete = True
    total = len(jobs) * c
    finished = 0
    args = [(n, sc, x0[i : i + c], horizon, mode, rate, saturate) for n, i in jobs]
    try:
        with _pool(workers) as ex:
            results = ex.map(_run_chunk, args) if ex else map(_run_chunk, args)
            for (name, i), (zz, ss) in zip(jobs, results):
                z0[name][i : i + c] = zz
                settle[name][i : i + c] = ss
                done_mask[name][i : i + c] = True
                finished += c
                if progress:
                    progress(min(finished, total), total)
    except KeyboardInterrupt:
        complete = False
    for n in controllers:
        m = done_mask[n]
        z0[n], settle[n] = z0[n][m], settle[n][m]
    return FixedTimeStudy(
        sc.name,
        mode,
        rate if mode == "sampled" else None,
        saturate,
        horizon,
        samples,
        max_offset,
        max_heading,
        seed,
        z0,
        settle,
        complete,
    )


def _stats(s: np.ndarray) -> dict:
    ok = s[~np.isnan(s)]
    if ok.size == 0:
        return {"median": None, "p95": None, "max": None}
    return {
        "median": float(np.median(ok)),
        "p95": float(np.percentile(ok, 95)),
        "max": float(np.max(ok)),
    }


def envelope(bins: list[dict], tol: float = ENVELOPE_TOL, key: str = "max") -> dict:
    """Does the settle-time upper bound grow with the initial error?

    Compares the largest settle time (``key``: the sampled ``max`` or the
    searched ``max_searched``) of the two largest-error bins with the
    largest of the bins below them.  ``flat`` is None when some run never
    settled (the bound is then the horizon, not a measurement) or a side is
    empty; otherwise True when the upper maximum exceeds the lower one by at
    most ``tol`` of it.
    """
    lower = [b[key] for b in bins[:-2] if b["n"]]
    upper = [b[key] for b in bins[-2:] if b["n"]]
    never = any(b["never"] or b.get("searched_never") for b in bins if b["n"])
    basis = "searched" if key == "max_searched" else "sampled"
    if never or not lower or not upper or None in lower or None in upper:
        return {
            "basis": basis,
            "lower_max_s": None,
            "upper_max_s": None,
            "growth_s": None,
            "flat": None,
        }
    lo, up = max(lower), max(upper)
    return {
        "basis": basis,
        "lower_max_s": lo,
        "upper_max_s": up,
        "growth_s": up - lo,
        "flat": bool(up <= (1.0 + tol) * lo),
    }


def bin_edges(st: FixedTimeStudy) -> np.ndarray:
    """The N_BINS + 1 edges of the |z(0)| bins: equal widths from 0 to the largest |z(0)| of any
    controller."""
    done = [z for z in st.z0.values() if z.size]  # none when interrupted before the first chunk
    allz = np.concatenate(done) if done else np.zeros(0)
    return np.linspace(0.0, float(allz.max()) if allz.size else 1.0, N_BINS + 1)


def search_worst(
    st: FixedTimeStudy,
    sc: Scenario,
    rounds: int = 4,
    keep: int = 6,
    per: int = 30,
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Per controller and |z(0)| bin, the largest settle time found by a local search from the worst
    samples.

    Returns ``{name: [{"max": seconds, "never": bool, "x0": [x, y, theta]}, ...]}``,
    one entry per bin, ``x0`` the start pose that took longest (None: an
    empty bin); ``never``: the search found a start that does not settle
    within the horizon (``max`` is then None).

    A bin's maximum over 200-400 random poses is a noisy estimate of its
    upper bound: the worst starts are rare.  Each round perturbs the
    ``keep`` worst poses of every bin ``per`` times (steps shrinking by 0.6
    a round), keeps the perturbed poses that stay inside the sampled set and
    inside their bin, and keeps the worst.  The result is a lower bound on
    each bin's supremum, and at least the sampled maximum.  Only for
    controllers that settled from every sample of a complete sampled-mode
    study (otherwise the bound is the horizon).  Deterministic for a seed.
    """
    names = [n for n in st.z0 if st.z0[n].size and not np.isnan(st.settle[n]).any()]
    if st.mode != "sampled" or not st.complete or not names or rounds < 1:
        return {}
    edges = bin_edges(st)
    x0 = sample_initial_poses(sc, st.samples, st.max_offset, st.max_heading, st.seed)
    r0 = sc.make_reference().sample(0.0)
    rng = np.random.default_rng([st.seed, 1])
    workers = workers or min(2, os.cpu_count() or 1)
    out = {}
    with _pool(workers) as ex:
        for ni, name in enumerate(names):
            z0, settle = st.z0[name], st.settle[name]
            which = np.clip(np.searchsorted(edges, z0, side="right") - 1, 0, N_BINS - 1)
            best = []
            for j in range(N_BINS):
                idx = np.flatnonzero(which == j)
                top = idx[np.argsort(-settle[idx], kind="stable")][:keep]
                best.append((x0[top], settle[top]))
            step = np.array([0.1 * st.max_offset, 0.1 * st.max_offset, 0.1 * st.max_heading])
            for r in range(rounds):
                P = np.concatenate([np.repeat(b[0], per, axis=0) for b in best])
                B = np.concatenate([np.full(len(b[0]) * per, j) for j, b in enumerate(best)])
                P = P + rng.normal(size=P.shape) * step
                inside = (np.hypot(P[:, 0] - r0.x, P[:, 1] - r0.y) <= st.max_offset) & (
                    np.abs(P[:, 2] - r0.theta) <= st.max_heading
                )
                P, B = P[inside], B[inside]
                parts = np.array_split(np.arange(len(P)), workers)
                args = [
                    (name, sc, P[i], st.horizon, st.mode, st.rate, st.saturate)
                    for i in parts
                    if i.size
                ]
                res = list(ex.map(_run_chunk, args) if ex else map(_run_chunk, args))
                z = np.concatenate([a for a, _ in res])
                s = np.concatenate([b for _, b in res])
                s = np.where(
                    np.isnan(s), np.inf, s
                )  # a start that never settles is the worst there is
                ok = (z >= edges[B]) & ((z < edges[B + 1]) | ((B == N_BINS - 1) & (z <= edges[-1])))
                for j in range(N_BINS):
                    m = ok & (B == j)
                    X, S = np.concatenate([best[j][0], P[m]]), np.concatenate([best[j][1], s[m]])
                    o = np.argsort(-S, kind="stable")[:keep]
                    best[j] = (X[o], S[o])
                step = step * 0.6
                if progress:
                    progress(ni * rounds + r + 1, len(names) * rounds)
            out[name] = [
                {"max": None, "never": False, "x0": None}
                if not b[1].size
                else {
                    "max": None if math.isinf(b[1][0]) else float(b[1][0]),
                    "never": bool(math.isinf(b[1][0])),
                    "x0": [float(v) for v in b[0][0]],
                }
                for b in best
            ]
    return out


def _min_time_one(args):
    sc, x0, horizon = args
    from .core.min_time import guess_from_run, min_reach_time

    limits = Limits()
    guesses = []
    for name in (VARIANT, "bc"):  # real laws' first entries are feasible, good starting points
        r = simulate_sampled(
            _law(name, sc),
            sc.make_reference(),
            tuple(x0),
            horizon,
            100.0,
            R=sc.adp.R,
            Q=sc.adp.Q,
            limits=limits,
        )
        inside = np.flatnonzero(r.err_norm < 0.05)
        if inside.size:
            guesses.append(guess_from_run(r.t, r.u, max(float(r.t[inside[0]]), 0.05), 40, limits))
    return min_reach_time(sc.make_reference(), tuple(x0), guesses, limits) if guesses else None


def physical_minimum(
    st: FixedTimeStudy,
    sc: Scenario,
    k: int,
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Per |z(0)| bin, the shortest time any controller within the base's limits needs to first
    reach |z| < 0.05.

    Computed by direct optimal control (:mod:`adp_service.core.min_time`)
    for the first ``k`` starts of the Monte Carlo; no settle time can be
    shorter than a start's reach time.  Only for saturated studies (without
    limits the time is as short as one likes).  3-4 s per start and core.
    """
    if not st.saturate or k < 1:
        return {}
    k = min(k, st.samples)
    x0 = sample_initial_poses(sc, st.samples, st.max_offset, st.max_heading, st.seed)[:k]
    r0 = sc.make_reference().sample(0.0)
    z0 = np.array(
        [math.sqrt(sum(c * c for c in tracking_error(*p, r0.x, r0.y, r0.theta))) for p in x0]
    )
    T = np.full(k, np.nan)
    workers = workers or min(2, os.cpu_count() or 1)
    args = [(sc, p, st.horizon) for p in x0]
    with _pool(workers) as ex:
        for i, t in enumerate(ex.map(_min_time_one, args) if ex else map(_min_time_one, args)):
            T[i] = np.nan if t is None else t
            if progress:
                progress(i + 1, k)
    edges = bin_edges(st)
    bins = []
    for j, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
        m = (z0 >= a) & ((z0 < b) if j < N_BINS - 1 else (z0 <= b))
        ok = T[m][~np.isnan(T[m])]
        bins.append(
            {
                "n": int(m.sum()),
                "never": 0.0,
                "max": float(ok.max()) if ok.size else None,
                "median": float(np.median(ok)) if ok.size else None,
            }
        )
    return {
        "samples": k,
        "unsolved": int(np.isnan(T).sum()),
        "steps": 40,
        "bins": bins,
        "envelope": envelope(bins),
        "starts": [
            {"z0_norm": float(z), "time_s": None if np.isnan(t) else float(t)}
            for z, t in zip(z0, T)
        ],
    }


def summarize_fixed_time(
    st: FixedTimeStudy, sc: Scenario, searched: dict | None = None, minimum: dict | None = None
) -> dict:
    """The study's JSON document: per controller and per bin of |z(0)|.

    ``searched`` (from :func:`search_worst`) adds each bin's ``max_searched``,
    and the envelope is then judged on it; ``minimum`` (from
    :func:`physical_minimum`) is stored as ``minimum_time``.
    """
    edges = bin_edges(st)
    searched = searched or {}
    out = {
        "scenario": st.scenario,
        "variant": VARIANT,
        "mode": st.mode,
        "rate_hz": st.rate,
        "saturate": st.saturate,
        "horizon_s": st.horizon,
        "samples": st.samples,
        "max_offset_m": st.max_offset,
        "max_heading_rad": st.max_heading,
        "seed": st.seed,
        "complete": st.complete,
        "settle_threshold": 0.05,
        "envelope_tol": ENVELOPE_TOL,
        "T_max_bound_s": t_max_bound(sc.adp),
        "bins": [[float(a), float(b)] for a, b in zip(edges[:-1], edges[1:])],
        "controllers": {},
    }
    for name in st.z0:
        z0, s = st.z0[name], st.settle[name]
        bins = []
        for j, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
            m = (z0 >= a) & ((z0 < b) if j < N_BINS - 1 else (z0 <= b))
            bins.append(
                {
                    "n": int(m.sum()),
                    "never": float(np.mean(np.isnan(s[m]))) if m.any() else None,
                    **_stats(s[m]),
                }
            )
            if name in searched:
                bins[-1]["max_searched"] = searched[name][j]["max"]
                bins[-1]["searched_never"] = searched[name][j]["never"]
                bins[-1]["worst_x0"] = searched[name][j]["x0"]
        out["controllers"][name] = {
            "runs": int(z0.size),
            "settled_fraction": float(np.mean(~np.isnan(s))) if s.size else 0.0,
            "settle_s": _stats(s),
            "bins": bins,
            "envelope": envelope(bins, key="max_searched" if name in searched else "max"),
        }
    if minimum:
        out["minimum_time"] = minimum
    return out


def _n(x, w=7):
    return ("-" if x is None else f"{x:.2f}").rjust(w)


def format_fixed_time(d: dict) -> str:
    """Table: per controller, overall and per bin of initial error."""
    from .reproduce import LABELS

    labels = {**LABELS, VARIANT: "ADP-FxT-NH (variant)"}
    rate = f" at {d['rate_hz']:g} Hz" if d["rate_hz"] else ""
    saturated = ", saturated" if d["saturate"] else ""
    lines = [
        f"{d['scenario']}, {d['mode']}{rate}{saturated}: "
        f"{d['samples']} initial poses (offset <= {d['max_offset_m']:g} m, heading <= "
        f"{d['max_heading_rad']:.3g} rad), horizon {d['horizon_s']:g} s, seed {d['seed']}"
        + ("" if d["complete"] else "  [PARTIAL: interrupted]"),
        f"settle: |z| < {d['settle_threshold']} to the end of the horizon.  Bound (27), "
        f"optimistic: T_max >= {d['T_max_bound_s']:.1f} s",
        "",
        "bound: the largest settle time of the two largest-|z(0)| bins against the bins below "
        f"(flat: at most {100 * d['envelope_tol']:g} % more), on the worst-case search where it "
        "ran",
        "",
        f"{'controller':<22}{'runs':>6}{'settled':>9}{'median':>8}{'p95':>8}{'max':>8}  "
        f"{'bound':<14}   per |z(0)| bin: max settle (never %)",
    ]
    bins = "  ".join(f"[{a:.2f},{b:.2f})" for a, b in d["bins"])
    lines.append(" " * 85 + bins)
    for name, c in d["controllers"].items():
        s = c["settle_s"]
        per = "  ".join(
            (f"{_n(b['max'], 5)} ({100 * b['never']:.0f}%)" if b["n"] else "   n/a    ").ljust(13)
            for b in c["bins"]
        )
        env = c["envelope"]
        bound = (
            "n/a (never)"
            if env["flat"] is None
            else f"{'flat' if env['flat'] else 'grows'} {env['growth_s']:+.2f} s"
        )
        lines.append(
            f"{labels.get(name, name):<22}{c['runs']:>6}{100 * c['settled_fraction']:>8.1f}%"
            f"{_n(s['median'], 8)}{_n(s['p95'], 8)}{_n(s['max'], 8)}  {bound:<14}   {per}"
        )
        if c["bins"] and "max_searched" in c["bins"][0]:
            per = "  ".join(
                ("never" if b.get("searched_never") else _n(b.get("max_searched"), 5))
                .rjust(5)
                .ljust(13)
                for b in c["bins"]
            )
            lines.append(f"{'  worst-case search':<85}{per}")
    m = d.get("minimum_time")
    if m:
        env = m["envelope"]
        bound = (
            "n/a"
            if env["flat"] is None
            else f"{'flat' if env['flat'] else 'grows'} {env['growth_s']:+.2f} s"
        )
        per = "  ".join(_n(b["max"], 5).ljust(13) for b in m["bins"])
        lines.append(
            f"{'any law (minimum)':<22}{m['samples']:>6}{'':>9}{'':>24}  {bound:<14}   {per}"
        )
        lines.append(
            "  the shortest time to first reach |z| < 0.05 within the base's limits, by optimal "
            f"control, for the first {m['samples']} starts ({m['unsolved']} unsolved)"
        )
    return "\n".join(lines)


def _pyplot():
    """matplotlib's pyplot on the Agg backend (imported here: plotting is optional)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path) -> None:
    """Lay ``fig`` out, write it to ``path`` (110 dpi) and close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_fixed_time(
    st: FixedTimeStudy, path, searched: dict | None = None, minimum: dict | None = None
) -> None:
    """Settle time against |z(0)|, one panel per controller; never-settled runs drawn at the
    horizon.

    With ``searched``, each bin's worst case found by :func:`search_worst` is drawn as a step;
    with ``minimum`` (:func:`physical_minimum`), the shortest possible worst case per bin, dashed.
    """
    plt = _pyplot()

    from .reproduce import LABELS

    labels = {**LABELS, VARIANT: "ADP-FxT-NH (variant)"}
    names = list(st.z0)
    fig, axs = plt.subplots(
        1, len(names), figsize=(4 * len(names), 3.8), sharey=True, squeeze=False
    )
    for ax, n in zip(axs[0], names):
        z0, s = st.z0[n], st.settle[n]
        ok = ~np.isnan(s)
        ax.scatter(z0[ok], s[ok], s=4, alpha=0.5, label="settled")
        ax.scatter(
            z0[~ok],
            np.full((~ok).sum(), st.horizon),
            s=8,
            marker="x",
            color="tab:red",
            label="never",
        )
        ax.axhline(st.horizon, color="0.6", lw=0.8, ls=":")
        top = [b["max"] for b in (searched or {}).get(n, [])]
        if top and None not in top:
            ax.stairs(top, bin_edges(st), color="black", lw=1.0, label="worst found, per bin")
        low = [b["max"] for b in (minimum or {}).get("bins", [])]
        if low and None not in low:
            ax.stairs(
                low,
                bin_edges(st),
                color="tab:red",
                lw=1.0,
                ls="--",
                label="fastest possible worst, per bin",
            )
        ax.set_title(labels.get(n, n), fontsize=10)
        ax.set_xlabel("|z(0)|")
        ax.grid(alpha=0.3)
    axs[0, 0].set_ylabel("settle time (s)")
    axs[0, 0].legend(fontsize=7, loc="upper left")
    fig.suptitle(
        f"{st.scenario}: settle time vs initial error ({st.mode}"
        f"{f', {st.rate:g} Hz' if st.rate else ''}{', saturated' if st.saturate else ''})",
        fontsize=10,
    )
    _save(fig, path)


# ---------------------------------------------------------------- gain sweeps


class GridSpec(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """A gain grid: ``[grid]`` maps a gain name to the list of values to try.

    ``scenario``, ``controller`` (adp_fxt, adp_uub, adp_fxt_nh, bc), ``mode``,
    ``rate`` and ``saturate`` as for reproduce.  Each value of a diagonal gain
    may be a number (the same on every axis) or the full diagonal.
    """

    scenario: str = "paper-exp"
    controller: str = "adp_fxt"
    mode: str = "sampled"
    rate: float = 100.0
    saturate: bool = True
    grid: dict[str, list] = {}


def parse_grid(text: bytes | str) -> GridSpec:
    """Decode a grid file; ParamsError naming the field otherwise."""
    g = decode_toml(text, GridSpec)
    if g.controller not in STUDY_LAWS:
        raise ParamsError(f"unknown controller {g.controller!r} - at `$.controller`")
    if g.mode not in ("sampled", "continuous"):
        raise ParamsError(f"unknown mode {g.mode!r} - at `$.mode`")
    if not g.grid:
        raise ParamsError("the [grid] table is empty - at `$.grid`")
    for k, vals in g.grid.items():
        if not vals:
            raise ParamsError(f"no values - at `$.grid.{k}`")
    return g


def _cells(sc: Scenario, g: GridSpec):
    is_bc = g.controller == "bc"
    base = sc.bc if is_bc else sc.adp
    cls = BCGains if is_bc else ADPGains
    names = list(g.grid)
    for combo in itertools.product(*(g.grid[n] for n in names)):
        over = {}
        for n, v in zip(names, combo):
            cur = getattr(base, n, None)
            if isinstance(cur, tuple) and not isinstance(v, list):
                v = [v] * len(cur)
            over[n] = v
        gains = merge_gains(base, over, cls, "grid")
        yield (
            dict(zip(names, combo)),
            (
                msgspec.structs.replace(sc, bc=gains)
                if is_bc
                else msgspec.structs.replace(sc, adp=gains)
            ),
        )


def run_gains(g: GridSpec, scenario: Scenario, progress=None) -> dict:
    """One closed-loop run per cell of the grid on the scenario's nominal start."""
    cells = list(_cells(scenario, g))
    rows = []
    limits = Limits() if g.saturate else None
    for i, (vals, sc) in enumerate(cells):
        law = _law(g.controller, sc)
        if g.mode == "sampled":
            r = _nominal(simulate_sampled, law, sc, g.rate, limits=limits)
        else:
            r = _nominal(simulate_continuous, law, sc, limits=limits)
        ix = r.indexes(sc.periods)
        rows.append(
            {
                "gains": vals,
                "Jc": [ix[k][0] for k in sc.periods],
                "Je": [ix[k][1] for k in sc.periods],
                "settle_s": r.settle_time(),
                "diverged": r.diverged,
            }
        )
        if progress:
            progress(i + 1, len(cells))
    return {
        "scenario": scenario.name,
        "controller": g.controller,
        "mode": g.mode,
        "rate_hz": g.rate if g.mode == "sampled" else None,
        "saturate": g.saturate,
        "periods": list(scenario.periods),
        "axes": {k: v for k, v in g.grid.items()},
        "cells": rows,
    }


def format_gains(d: dict) -> str:
    names = list(d["axes"])
    per = d["periods"]
    head = (
        "".join(f"{n:>18}" for n in names)
        + "".join(f"{'Jc ' + p:>12}" for p in per)
        + "".join(f"{'Je ' + p:>12}" for p in per)
        + f"{'settle':>9}"
    )
    rate = f" at {d['rate_hz']:g} Hz" if d["rate_hz"] else ""
    saturated = ", saturated" if d["saturate"] else ""
    lines = [
        f"{d['scenario']}, {d['controller']}, {d['mode']}{rate}{saturated}",
        head,
        "-" * len(head),
    ]
    for c in d["cells"]:
        st = c["settle_s"]
        lines.append(
            "".join(f"{str(c['gains'][n]):>18}" for n in names)
            + "".join(f"{x:>12.4g}" for x in c["Jc"])
            + "".join(f"{x:>12.4g}" for x in c["Je"])
            + ("    never" if st is None else f"{st:>9.2f}")
            + ("  DIVERGED" if c["diverged"] else "")
        )
    return "\n".join(lines)


def plot_gains(d: dict, path) -> None:
    """Heat map of total J_e over the first two swept gains (other gains at their first value)."""
    plt = _pyplot()

    names = list(d["axes"])
    a = names[0]
    b = names[1] if len(names) > 1 else None
    av = [str(v) for v in d["axes"][a]]
    bv = [str(v) for v in d["axes"][b]] if b else [""]
    M = np.full((len(bv), len(av)), np.nan)
    for c in d["cells"]:
        if any(str(c["gains"][n]) != str(d["axes"][n][0]) for n in names[2:]):
            continue
        i = bv.index(str(c["gains"][b])) if b else 0
        j = av.index(str(c["gains"][a]))
        M[i, j] = sum(c["Je"])
    fig, ax = plt.subplots(figsize=(1.6 + 1.2 * len(av), 1.4 + 0.8 * len(bv)))
    im = ax.imshow(np.log10(M), cmap="viridis", aspect="auto")
    ax.set_xticks(range(len(av)), av, fontsize=7, rotation=30)
    ax.set_yticks(range(len(bv)), bv, fontsize=7)
    ax.set_xlabel(a)
    if b:
        ax.set_ylabel(b)
    for i in range(M.shape[0]):
        for j in range(M.shape[1]):
            ax.text(j, i, f"{M[i, j]:.3g}", ha="center", va="center", color="w", fontsize=7)
    fig.colorbar(im, label="log10 J_e (0-60 s)")
    ax.set_title(f"{d['scenario']} {d['controller']}: total J_e", fontsize=9)
    _save(fig, path)


# ---------------------------------------------------------------- loop rates

RATES = (10.0, 20.0, 25.0, 50.0, 60.0, 100.0, 120.0, 200.0, 250.0, 500.0, 1000.0, 2000.0)


def _close(a: float, b: float, tol: float) -> bool:
    return abs(a - b) <= tol * max(abs(b), 1e-9)


def min_stable_rate(
    name: str,
    sc: Scenario,
    saturate: bool = False,
    tol: float = 0.05,
    rates=RATES,
    reference_result=None,
    limits: Limits | None = None,
) -> dict:
    """Lowest rate at which the sampled loop stays bounded and within ``tol`` of the continuous
    indexes.

    The comparison is on J_c and J_e over the whole horizon (per-period
    values near zero make relative tolerances meaningless).  Every rate of
    ``rates`` is tried; the answer is the lowest rate from which all higher
    rates pass too.
    """
    law = _law(name, sc)
    if saturate and limits is None:
        limits = Limits()
    elif not saturate:
        limits = None
    cont = reference_result or _nominal(simulate_continuous, law, sc, limits=limits)
    J = (float(cont.Jc[-1]), float(cont.Je[-1]))
    rows = []
    for rate in rates:
        r = _nominal(simulate_sampled, law, sc, rate, limits=limits)
        ok = (
            (not r.diverged)
            and _close(float(r.Jc[-1]), J[0], tol)
            and _close(float(r.Je[-1]), J[1], tol)
        )
        rows.append(
            {
                "rate_hz": rate,
                "ok": ok,
                "diverged": r.diverged,
                "Jc": float(r.Jc[-1]),
                "Je": float(r.Je[-1]),
            }
        )
    lowest = None
    for row in reversed(rows):
        if not row["ok"]:
            break
        lowest = row["rate_hz"]
    return {
        "controller": name,
        "scenario": sc.name,
        "saturate": saturate,
        "continuous": {"Jc": J[0], "Je": J[1]},
        "min_rate_hz": lowest,
        "rates": rows,
        "tol": tol,
    }


def rate_check(
    name: str, sc: Scenario, rate: float, limits: Limits | None, tol: float = 0.05
) -> tuple[bool, str]:
    """The start-up form of :func:`min_stable_rate`: does the loop at ``rate`` stay within ``tol``
    of continuous time?

    Runs the scenario's nominal start once continuous and once sampled at
    ``rate`` (with ``limits`` as the live loop saturates); about a second.
    Returns (ok, one line with the numbers).
    """
    from .core.sim import rate_check as _rate_check

    r = _nominal(_rate_check, _law(name, sc), sc, rate, limits=limits, tol=tol)
    return r.ok, r.describe(name, sc.name)


# ---------------------------------------------------------------- the critic

CRITIC_RUNS = ("paper", "paper_probe", "hjb", "hjb_probe")
"""The four runs of the critic study: each critic tuning law, without and with probing."""
CRITIC_IMPROVED = ("hjb_vi", "hjb_vi_probe", "ls_vi", "ls_vi_probe")
"""The named improvement's runs (``--with-improvement``): value iteration on the HJB residual."""
CRITIC_PROBE = (0.01, 0.02)
"""Probing amplitude per sinusoid (m/s on v, rad/s on w) when the gains set none."""


class CriticStudy(NamedTuple):
    """Raw results of :func:`run_critic`: per run, the weights over time of every start."""

    scenario: str
    reference: str
    v_r: float
    w_r: float
    rate: float
    duration: float
    saturate: bool
    z0: np.ndarray  # (starts, 3)
    t: np.ndarray  # (n,)
    W: dict  # name -> (starts, n, 6), NaN after a divergence
    diverged: dict  # name -> (starts,) bool
    gains: dict  # name -> ADPGains


def critic_reference(sc: Scenario, kind: str) -> tuple[float, float]:
    """(v_r, w_r) of the study's reference: ``line`` (w_r = 0) or ``circle`` (the scenario's)."""
    segs = sc.make_reference().segments
    v_r = segs[0].v
    if kind == "line":
        return v_r, 0.0
    if kind == "circle":
        return v_r, max((s.w for s in segs), key=abs)
    raise ValueError(f"unknown reference {kind!r}; expected line or circle")


def critic_starts(n: int, radius: float, seed: int) -> np.ndarray:
    """``n`` initial errors z(0) (m, m, rad), uniform on the sphere |z| = ``radius``, seeded."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    return radius * d / np.linalg.norm(d, axis=1)[:, None]


def _pose_for_error(z: np.ndarray) -> tuple[float, float, float]:
    """The robot pose with tracking error z to a reference at the origin heading along x."""
    th = -float(z[2])
    c, s = math.cos(th), math.sin(th)
    return (-(c * z[0] - s * z[1]), -(s * z[0] + c * z[1]), th)


def run_critic(
    sc: Scenario,
    reference: str = "line",
    starts: int = 8,
    radius: float = 0.02,
    duration: float = 60.0,
    rate: float = 100.0,
    saturate: bool = False,
    seed: int = 0,
    probe_amp: tuple[float, float] | None = None,
    progress: Callable[[int, int], None] | None = None,
    runs: Iterable[str] = CRITIC_RUNS,
    probe_until: float | None = None,
) -> CriticStudy:
    """The proposed law (adp_fxt) with each critic, with and without probing, from small errors.

    The reference is a unicycle at constant (v_r, w_r) from the origin; each
    start is a robot pose whose tracking error is one of :func:`critic_starts`.
    The gains are the scenario's, with ``critic`` set per run; the probing
    runs use the gains' probe, or ``probe_amp`` (default :data:`CRITIC_PROBE`
    when the gains set none), for the whole run unless ``probe_until`` says
    otherwise.  The starts (0.02) and the probe are small because the target
    W* is the linearisation's: the best quadratic fit of the nonlinear HJB
    equation is about 3 % from W* at |z| = 0.02, 14 % at 0.05.
    """
    from .core import PiecewiseReference, Segment

    v_r, w_r = critic_reference(sc, reference)
    z0 = critic_starts(starts, radius, seed)
    amp = probe_amp or (sc.adp.probe_amp if any(sc.adp.probe_amp) else CRITIC_PROBE)
    limits = Limits() if saturate else None
    n = int(round(duration * rate)) + 1
    t = np.arange(n) / rate
    W, div, gains = {}, {}, {}
    done = 0
    runs = list(runs)
    for name in runs:
        critic, probed = name.removesuffix("_probe"), name.endswith("_probe")
        g = msgspec.structs.replace(
            sc.adp,
            critic=critic,
            probe_amp=amp if probed else (0.0, 0.0),
            probe_until=duration if probe_until is None else probe_until,
        )
        gains[name] = g
        law = make_law("adp_fxt", g, sc.bc)
        W[name] = np.full((starts, n, 6), np.nan)
        div[name] = np.zeros(starts, bool)
        for i, z in enumerate(z0):
            ref = PiecewiseReference((0.0, 0.0, 0.0), [Segment(duration, v_r, w_r)])
            r = simulate_sampled(
                law, ref, _pose_for_error(z), duration, rate, R=g.R, Q=g.Q, limits=limits
            )
            W[name][i, : len(r.t)] = np.asarray(r.W)[:, :6]  # ls_vi carries its moments after
            div[name][i] = r.diverged
            done += 1
            if progress:
                progress(done, starts * len(runs))
    return CriticStudy(sc.name, reference, v_r, w_r, rate, duration, saturate, z0, t, W, div, gains)


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def summarize_critic(st: CriticStudy, every: float = 1.0, cost_horizon: float = 30.0) -> dict:
    """The study's numbers: W*, and per run the final weights, errors, residuals and policy costs.

    ``W_final``: mean over the starts of the weights at the end;
    ``rel_error_final``: the largest over the starts of ``|W - W*| / |W*|``;
    ``residual_final``: the largest over the starts of the relative HJB
    residual (:func:`~adp_service.core.lqr.relative_hjb_residual`, radius
    0.01); ``cost_ratio``: the cost (9) of the policy the final weights imply,
    ``u = u_f + u_hat(W)`` frozen, summed over the starts, over that of the
    LQR policy from the same starts (``cost_horizon`` s, nonlinear error
    system, no saturation).  A diverged start counts as infinitely wrong.
    ``series`` (for the plot and the table) holds the same per ``every`` s.
    """
    from .core.lqr import lqr_benchmark, policy_cost, relative_hjb_residual

    g0 = next(iter(st.gains.values()))
    sol = lqr_benchmark(st.v_r, st.w_r, g0.Q, g0.R)
    Ws = sol.W_star
    nW = float(np.linalg.norm(Ws))
    idx = np.arange(0, len(st.t), max(1, int(round(every * st.rate))))
    if idx[-1] != len(st.t) - 1:
        idx = np.append(idx, len(st.t) - 1)
    lqr = sum(
        policy_cost("lqr", z, st.v_r, st.w_r, g0.Q, g0.R, K=sol.K, horizon=cost_horizon)
        for z in st.z0
    )
    runs, series = {}, {}
    for name, Wn in st.W.items():
        rel = (
            np.linalg.norm(Wn[:, idx] - Ws, axis=2) / nW
        )  # (starts, len(idx)), NaN after divergence
        res = np.array(
            [
                [
                    relative_hjb_residual(Wn[i, k], st.v_r, st.w_r, g0.Q, g0.R, 0.01)
                    if np.all(np.isfinite(Wn[i, k]))
                    else math.nan
                    for k in idx
                ]
                for i in range(len(st.z0))
            ]
        )
        final = Wn[:, -1]
        bad = st.diverged[name] | ~np.all(np.isfinite(final), axis=1)
        cost = (
            math.inf
            if bad.any()
            else sum(
                policy_cost(
                    "critic", z, st.v_r, st.w_r, g0.Q, g0.R, W=final[i], horizon=cost_horizon
                )
                for i, z in enumerate(st.z0)
            )
        )
        runs[name] = {
            "W_final": [_finite_or_none(x) for x in np.nanmean(final, axis=0)]
            if not bad.all()
            else None,
            "rel_error_final": None if bad.any() else float(np.max(rel[:, -1])),
            "residual_final": None if bad.any() else float(np.max(res[:, -1])),
            "cost_ratio": _finite_or_none(cost / lqr),
        }
        series[name] = {
            "t": st.t[idx].tolist(),
            "rel_error_mean": np.nanmean(rel, axis=0).tolist(),
            "rel_error_max": np.max(rel, axis=0).tolist(),
            "residual_mean": np.nanmean(res, axis=0).tolist(),
            "diverged": int(st.diverged[name].sum()),
        }
    return {
        "reference": st.reference,
        "W_star": [float(x) for x in Ws],
        "runs": runs,
        "_series": series,
        "_lqr": {
            "P": sol.P.tolist(),
            "K": sol.K.tolist(),
            "poles": [[float(p.real), float(p.imag)] for p in sol.poles],
            "cost": lqr,
        },
        "_setup": {
            "scenario": st.scenario,
            "v_r": st.v_r,
            "w_r": st.w_r,
            "rate_hz": st.rate,
            "duration_s": st.duration,
            "saturate": st.saturate,
            "starts": len(st.z0),
            "radius": float(np.linalg.norm(st.z0[0])),
            "cost_horizon_s": cost_horizon,
            "probe_amp": list(max((g.probe_amp for g in st.gains.values()), key=sum)),
            "probe_until_s": g0.probe_until,
            "critic_rate": g0.critic_rate,
            "critic_nu": g0.critic_nu,
            "vi_rate": g0.vi_rate,
            "vi_nu": g0.vi_nu,
            "ls_rate": g0.ls_rate,
            "ls_forget": g0.ls_forget,
        },
    }


def critic_json(d: dict) -> dict:
    """The ``--json`` document: exactly ``reference``, ``W_star`` and ``runs``."""
    return {"reference": d["reference"], "W_star": d["W_star"], "runs": d["runs"]}


def format_critic(d: dict) -> str:
    """Table: W*, and per run the weight error and residual over time, final weights and costs."""
    s, ser = d["_setup"], d["_series"]

    def f(x, w=9, p=3):
        return ("-" if x is None else (f"{x:.{p}g}" if abs(x) < 1e4 else f"{x:.2e}")).rjust(w)

    poles = ", ".join(f"{a:.3g}{b:+.3g}j" if b else f"{a:.3g}" for a, b in d["_lqr"]["poles"])
    lines = [
        f"{s['scenario']} gains, {d['reference']} (v_r {s['v_r']:g} m/s, w_r {s['w_r']:g} rad/s), "
        f"{s['starts']} starts |z(0)| = {s['radius']:g}, {s['duration_s']:g} s at "
        f"{s['rate_hz']:g} Hz{', saturated' if s['saturate'] else ''}",
        f"probing: {s['probe_amp'][0]:g} m/s and {s['probe_amp'][1]:g} rad/s per sinusoid, off "
        f"after {s['probe_until_s']:g} s; hjb critic a = {s['critic_rate']:g}, "
        f"nu = {s['critic_nu']:g}"
        + (f"; hjb_vi a = {s['vi_rate']:g}, nu = {s['vi_nu']:g}" if "hjb_vi" in d["runs"] else "")
        + (f"; ls_vi a = {s['ls_rate']:g}, f = {s['ls_forget']:g}" if "ls_vi" in d["runs"] else ""),
        "W* (LQR of the linearised error system, Q, R of the gains): "
        + ", ".join(f"{w:.4g}" for w in d["W_star"]),
        f"closed-loop LQR poles: {poles} 1/s; policy cost over {s['cost_horizon_s']:g} s, "
        f"summed over the starts: LQR {d['_lqr']['cost']:.4g}",
        "",
        "rel error |W - W*| / |W*|, worst start, at t (s); residual: relative HJB residual, "
        "worst start",
    ]
    marks = [10.0, 20.0, 30.0, 45.0, s["duration_s"]]
    head = (
        f"{'run':<12}"
        + "".join(f"{'t=' + format(m, 'g'):>9}" for m in marks)
        + f"{'residual':>10}{'cost/LQR':>11}  W_final (mean over starts)"
    )
    lines += [head, "-" * len(head)]
    for name, r in d["runs"].items():
        t = np.array(ser[name]["t"])
        rel = ser[name]["rel_error_max"]
        row = [rel[int(np.argmin(np.abs(t - m)))] for m in marks]
        Wf = r["W_final"]
        lines.append(
            f"{name:<12}"
            + "".join(f(x) for x in row)
            + f(r["residual_final"], 10)
            + f(r["cost_ratio"], 11)
            + "  "
            + ("-" if Wf is None else "[" + ", ".join(f"{w:.3g}" for w in Wf) + "]")
            + (f"  DIVERGED {ser[name]['diverged']}/{s['starts']}" if ser[name]["diverged"] else "")
        )
    return "\n".join(lines)


def plot_critic(st: CriticStudy, d: dict, path) -> None:
    """The six weights over time, mean over the starts, one line per run, W* dashed."""
    plt = _pyplot()

    names = [
        "W1 (z_x^2)",
        "W2 (z_y^2)",
        "W3 (z_th^2)",
        "W4 (z_x z_y)",
        "W5 (z_y z_th)",
        "W6 (z_x z_th)",
    ]
    fig, axs = plt.subplots(2, 3, figsize=(12, 6), sharex=True)
    for j, ax in enumerate(axs.flat):
        for name, Wn in st.W.items():
            ax.plot(st.t, np.nanmean(Wn[:, :, j], axis=0), lw=1.0, label=name)
        ax.axhline(d["W_star"][j], color="black", ls="--", lw=0.9, label="W* (LQR)")
        ax.set_title(names[j], fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axs[1]:
        ax.set_xlabel("t (s)")
    axs[0, 0].legend(fontsize=7)
    fig.suptitle(
        f"{st.scenario} gains, {st.reference}: critic weights (mean over {len(st.z0)} starts) "
        f"against W*",
        fontsize=10,
    )
    _save(fig, path)
