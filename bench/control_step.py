"""Benchmark of the control core: one step, the batch step, and whole simulations.

Run ``python bench/control_step.py`` (``--quick`` skips the slow continuous
reproductions, ``--check`` exits 1 when a target is missed).  Every figure is
the median over repeated timed batches (``time.perf_counter_ns``, after a
warm-up, with the garbage collector paused) and its spread as the
inter-quartile range p25-p75.  Each fast path is timed next to its baseline
in the same run, so the ratio does not depend on the machine.

Rows
----
1. ``control_step``: one ADP fixed-time step for one robot with the paper-sim
   gains (tracking error + law + forward-Euler weight update), us; and the
   same for the variant adp_fxt_nh, with its ratio to the faithful step;
   and with the HJB critic (``critic = "hjb"``), alone and with its probing
   signal (the step given the time), with their ratios to the paper's critic;
   and the least-squares critic (``critic = "ls_vi"``, 33 weights) with probing.
2. The naive numpy version of the same step (tracking error with numpy
   arrays, ``matrix_form.adp_matrix``, numpy weight update), us, and the
   ratio naive / fast.
3. ``batch_step`` over N = 1000 robots, us per robot, against a scalar loop of
   ``control_step`` over the same 1000 robots; and the batch step with the HJB
   critic and probing.
4. ``simulate_sampled`` of the 60 s paper-sim scenario at 100 Hz for BC,
   ADP-UUB, ADP fixed-time and the variant (both with ``Limits()``:
   unsaturated the fixed-time law diverges at 100 Hz), s per run.
5. ``simulate_continuous`` of paper-sim and paper-exp, three controllers each,
   default tolerances, total s.
"""

from __future__ import annotations

import argparse
import gc
import math
import sys
import time
from collections.abc import Callable
from typing import NamedTuple

import msgspec
import numpy as np

from adp_service.core import (
    LAW_NAMES,
    VARIANT,
    ADPFixedTime,
    Limits,
    batch_step,
    control_step,
    get_scenario,
    make_law,
    simulate_continuous,
    simulate_sampled,
)
from adp_service.core.matrix_form import adp_matrix

DT = 0.01  # controller period of the single-step rows, s


class Row(NamedTuple):
    """One line of the report: a median with its IQR, in ``unit``, against ``target``."""

    name: str
    median: float
    p25: float
    p75: float
    unit: str
    target: float | None = None  # the median must be at most this
    note: str = ""

    @property
    def status(self) -> str:
        if self.target is None:
            return ""
        return "PASS" if self.median <= self.target else "MISS"


def _timed(fn: Callable[[], object], batches: int, warmup: int = 2) -> np.ndarray:
    """Wall time of ``fn()`` in ns, once per batch, after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    out = np.empty(batches)
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        for i in range(batches):
            t0 = time.perf_counter_ns()
            fn()
            out[i] = time.perf_counter_ns() - t0
    finally:
        if was_enabled:
            gc.enable()
    return out


def _row(name, samples, unit, target=None, note=""):
    p25, med, p75 = np.percentile(samples, [25, 50, 75])
    return Row(name, float(med), float(p25), float(p75), unit, target, note)


# --------------------------------------------------------------------------- the naive baseline


def naive_step(gains, pose, ref, W, dt):
    """The same step as :func:`control_step`, written the obvious numpy way."""
    p = np.asarray(pose, dtype=float)
    r = np.asarray(ref, dtype=float)
    c, s = np.cos(p[2]), np.sin(p[2])
    rot = np.array([[c, s], [-s, c]])
    exy = rot @ (r[:2] - p[:2])
    et = np.pi - np.mod(np.pi - (r[2] - p[2]), 2 * np.pi)
    z = np.array([exy[0], exy[1], et])
    W = np.asarray(W, dtype=float)
    u, dW = adp_matrix(gains, z, r[3], r[4], W, fixed_time=True)
    return u, W + dt * dW, z


# --------------------------------------------------------------------------- the rows


def _robots(n: int, seed: int = 0):
    """n robots near a reference: poses (3, n), references (5, n), weights (6, n)."""
    rng = np.random.default_rng(seed)
    pose = np.vstack(
        [rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(-math.pi, math.pi, n)]
    )
    ref = np.vstack(
        [
            pose[0] + rng.normal(0, 0.1, n),
            pose[1] + rng.normal(0, 0.1, n),
            pose[2] + rng.normal(0, 0.1, n),
            np.full(n, 0.3),
            np.full(n, 0.2),
        ]
    )
    W = rng.normal(0, 0.1, (6, n))
    return pose, ref, W


def bench_single(batches: int, per_batch: int) -> list[Row]:
    gains = get_scenario("paper-sim").adp
    law = ADPFixedTime(gains)
    pose_a, ref_a, W_a = _robots(1)
    pose = tuple(float(c) for c in pose_a[:, 0])
    ref = tuple(float(c) for c in ref_a[:, 0])
    W = tuple(float(c) for c in W_a[:, 0])
    # Both paths must compute the same thing, or the comparison is meaningless.
    fast = control_step(law, pose, ref, W, DT)
    u, Wn, _ = naive_step(gains, pose, ref, W, DT)
    assert np.allclose([fast.v, fast.w], u, rtol=1e-9, atol=1e-9) and np.allclose(
        fast.W, Wn, rtol=1e-9, atol=1e-12
    )

    def fast_batch():
        for _ in range(per_batch):
            control_step(law, pose, ref, W, DT)

    def naive_batch():
        for _ in range(per_batch):
            naive_step(gains, pose, ref, W, DT)

    variant = make_law(VARIANT, gains, None)

    def variant_batch():
        for _ in range(per_batch):
            control_step(variant, pose, ref, W, DT)

    hjb_g = msgspec.structs.replace(gains, critic="hjb")
    hjb = ADPFixedTime(hjb_g)
    probed = ADPFixedTime(msgspec.structs.replace(hjb_g, probe_amp=(0.03, 0.06)))

    def hjb_batch():
        for _ in range(per_batch):
            control_step(hjb, pose, ref, W, DT)

    def probed_batch():
        for _ in range(per_batch):
            control_step(probed, pose, ref, W, DT, t=1.0)

    ls = ADPFixedTime(msgspec.structs.replace(gains, critic="ls_vi", probe_amp=(0.01, 0.02)))
    W_ls = tuple(W) + (0.1,) * (ls.n_weights - len(W))

    def ls_batch():
        for _ in range(per_batch):
            control_step(ls, pose, ref, W_ls, DT, t=1.0)

    f = _timed(fast_batch, batches) / per_batch / 1e3
    nh = _timed(variant_batch, batches) / per_batch / 1e3
    hj = _timed(hjb_batch, batches) / per_batch / 1e3
    pr = _timed(probed_batch, batches) / per_batch / 1e3
    lv = _timed(ls_batch, batches) / per_batch / 1e3
    n = _timed(naive_batch, max(batches // 2, 5)) / per_batch / 1e3
    ratio = float(np.median(n) / np.median(f))
    return [
        _row("1 control_step, 1 robot (adp_fxt)", f, "us", 15.0),
        _row(
            f"  control_step, 1 robot ({VARIANT})",
            nh,
            "us",
            15.0,
            f"variant/faithful = {np.median(nh) / np.median(f):.2f}x",
        ),
        _row(
            "  control_step, 1 robot (adp_fxt, critic hjb)",
            hj,
            "us",
            15.0,
            f"hjb/paper critic = {np.median(hj) / np.median(f):.2f}x",
        ),
        _row(
            "  control_step, 1 robot (critic hjb + probe)",
            pr,
            "us",
            15.0,
            f"hjb+probe/paper critic = {np.median(pr) / np.median(f):.2f}x",
        ),
        _row(
            "  control_step, 1 robot (critic ls_vi + probe)",
            lv,
            "us",
            None,
            f"ls_vi+probe/paper critic = {np.median(lv) / np.median(f):.2f}x",
        ),
        _row("2 naive numpy step (baseline)", n, "us", None, f"naive/fast = {ratio:.1f}x"),
    ]


def bench_batch(batches: int, n_robots: int = 1000) -> list[Row]:
    law = ADPFixedTime(get_scenario("paper-sim").adp)
    pose, ref, W = _robots(n_robots, seed=1)
    poses = [tuple(map(float, pose[:, k])) for k in range(n_robots)]
    refs = [tuple(map(float, ref[:, k])) for k in range(n_robots)]
    Ws = [tuple(map(float, W[:, k])) for k in range(n_robots)]
    v, _, Wn, _ = batch_step(law, pose, ref, W, DT)
    s = control_step(law, poses[7], refs[7], Ws[7], DT)
    assert math.isclose(v[7], s.v, rel_tol=1e-9, abs_tol=1e-12) and np.allclose(
        Wn[:, 7], s.W, rtol=1e-9, atol=1e-12
    )

    def scalar_loop():
        for k in range(n_robots):
            control_step(law, poses[k], refs[k], Ws[k], DT)

    g = msgspec.structs.replace(get_scenario("paper-sim").adp, critic="hjb", probe_amp=(0.03, 0.06))
    hjb = ADPFixedTime(g)
    b = _timed(lambda: batch_step(law, pose, ref, W, DT), batches * 4) / n_robots / 1e3
    bh = _timed(lambda: batch_step(hjb, pose, ref, W, DT, t=1.0), batches * 4) / n_robots / 1e3
    ls = ADPFixedTime(msgspec.structs.replace(g, critic="ls_vi", probe_amp=(0.01, 0.02)))
    W_ls = np.vstack([W, np.full((ls.n_weights - W.shape[0], n_robots), 0.1)])
    bl = _timed(lambda: batch_step(ls, pose, ref, W_ls, DT, t=1.0), batches * 4) / n_robots / 1e3
    sc = _timed(scalar_loop, max(batches // 2, 5)) / n_robots / 1e3
    ratio = float(np.median(sc) / np.median(b))
    return [
        _row(f"3 batch_step, N={n_robots} (per robot)", b, "us", 1.0),
        _row(
            f"  batch_step, N={n_robots}, critic hjb + probe",
            bh,
            "us",
            1.0,
            f"hjb+probe/paper = {np.median(bh) / np.median(b):.2f}x",
        ),
        _row(
            f"  batch_step, N={n_robots}, critic ls_vi + probe",
            bl,
            "us",
            None,
            f"ls_vi+probe/paper = {np.median(bl) / np.median(b):.2f}x",
        ),
        _row(
            f"  scalar loop, N={n_robots} (baseline)", sc, "us", None, f"loop/batch = {ratio:.1f}x"
        ),
    ]


def bench_sampled(repeats: int) -> list[Row]:
    sc = get_scenario("paper-sim")
    rows = []
    for name in (*LAW_NAMES, VARIANT):
        law = make_law(name, sc.adp, sc.bc)
        limits = Limits() if name in ("adp_fxt", VARIANT) else None

        def run(law=law, limits=limits):
            return simulate_sampled(
                law,
                sc.make_reference(),
                sc.x0,
                sc.duration,
                100.0,
                R=sc.adp.R,
                Q=sc.adp.Q,
                limits=limits,
            )

        res = run()
        note = "diverged!" if res.diverged else f"settle {res.settle_time()} s"
        if limits is not None:
            note += ", Limits()"
        rows.append(
            _row(
                f"4 sampled 100 Hz paper-sim {name}",
                _timed(run, repeats, warmup=0) / 1e9,
                "s",
                0.1,
                note,
            )
        )
    return rows


def bench_continuous(repeats: int) -> list[Row]:
    runs = []
    for scn in ("paper-sim", "paper-exp"):
        sc = get_scenario(scn)
        for name in LAW_NAMES:
            runs.append((scn, name, sc, make_law(name, sc.adp, sc.bc)))
    simulate_continuous(
        runs[0][3], runs[0][2].make_reference(), runs[0][2].x0, 1.0
    )  # import scipy, warm up
    per_run = {(scn, name): [] for scn, name, _, _ in runs}
    totals = []
    for _ in range(repeats):
        total = 0.0
        for scn, name, sc, law in runs:
            t0 = time.perf_counter_ns()
            simulate_continuous(
                law, sc.make_reference(), sc.x0, sc.duration, R=sc.adp.R, Q=sc.adp.Q
            )
            dt = (time.perf_counter_ns() - t0) / 1e9
            per_run[(scn, name)].append(dt)
            total += dt
        totals.append(total)
    rows = [
        _row(f"  continuous {scn} {name}", np.array(v), "s") for (scn, name), v in per_run.items()
    ]
    rows.append(
        _row("5 continuous, 6 runs total", np.array(totals), "s", 10.0, f"{repeats} repeat(s)")
    )
    return rows


# --------------------------------------------------------------------------- report


def _fmt(x: float) -> str:
    return f"{x:.3g}" if x < 100 else f"{x:.0f}"


def print_table(rows: list[Row]) -> None:
    w = max(len(r.name) for r in rows)
    print(
        f"{'item':<{w}}  {'median':>8}  {'IQR (p25-p75)':>17}  "
        f"{'unit':<4}  {'target':>7}  {'':4}  note"
    )
    print("-" * (w + 62))
    for r in rows:
        spread = f"{_fmt(r.p25)}-{_fmt(r.p75)}" if r.p75 > r.p25 else "-"
        target = f"<= {_fmt(r.target)}" if r.target is not None else ""
        print(
            f"{r.name:<{w}}  {_fmt(r.median):>8}  {spread:>17}  "
            f"{r.unit:<4}  {target:>7}  {r.status:4}  {r.note}"
        )


def main(
    quick: bool = False,
    check: bool = False,
    batches: int = 25,
    per_batch: int = 2000,
    cont_repeats: int = 1,
) -> int:
    """Run the benchmark, print the table and a summary; return the exit code."""
    print(
        f"adp-service control core benchmark  "
        f"(python {sys.version.split()[0]}, numpy {np.__version__})"
    )
    rows = bench_single(batches, per_batch)
    rows += bench_batch(batches)
    rows += bench_sampled(max(batches // 5, 3))
    if not quick:
        rows += bench_continuous(cont_repeats)
    print()
    print_table(rows)
    graded = [r for r in rows if r.target is not None]
    missed = [r.name.strip() for r in graded if r.status == "MISS"]
    print()
    summary = f"summary: {len(graded) - len(missed)}/{len(graded)} targets met"
    if missed:
        summary += "; MISS: " + "; ".join(missed)
    if quick:
        summary += "  (--quick: continuous runs skipped)"
    print(summary)
    return 1 if (check and missed) else 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--quick", action="store_true", help="skip the continuous reproductions (item 5)"
    )
    ap.add_argument("--check", action="store_true", help="exit 1 if any target is missed")
    ap.add_argument(
        "--batches", type=int, default=25, help="timed batches per micro-benchmark (default 25)"
    )
    ap.add_argument(
        "--per-batch", type=int, default=2000, help="single steps per batch (default 2000)"
    )
    ap.add_argument(
        "--cont-repeats", type=int, default=1, help="repeats of the continuous runs (default 1)"
    )
    a = ap.parse_args()
    sys.exit(main(a.quick, a.check, a.batches, a.per_batch, a.cont_repeats))
