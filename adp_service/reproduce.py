"""Reproduce the paper's Section IV: run the three controllers, tabulate, judge the claims.

:func:`run_reproduction` is pure computation (it calls the core's
simulators); :func:`claims` checks each of the paper's prose claims against
the numbers; :func:`format_table` and :func:`format_claims` render them;
:func:`write_plots` draws the Fig. 3/5 panels.  The CLI in :mod:`.cli` does
the file handling.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .core import (
    LAW_NAMES,
    Limits,
    Scenario,
    SimResult,
    make_law,
    simulate_continuous,
    simulate_sampled,
)

__all__ = [
    "LABELS",
    "Reproduction",
    "Claim",
    "run_reproduction",
    "summarize",
    "claims",
    "format_table",
    "format_claims",
    "write_plots",
]

LABELS = {
    "bc": "BC",
    "adp_uub": "ADP-UUB",
    "adp_fxt": "ADP-FxT (proposed)",
    "adp_fxt_nh": "ADP-FxT-NH (variant)",
}
SETTLE_THRESHOLD = 0.05


class Reproduction(NamedTuple):
    """The three runs of one scenario and how they were made."""

    scenario: Scenario
    mode: str
    rate: float | None
    saturate: bool
    results: dict[str, SimResult]


class Claim(NamedTuple):
    """One of the paper's prose claims and whether this run supports it."""

    id: str
    text: str
    supported: bool | None  # None: cannot be judged (e.g. a run diverged)
    evidence: str


def run_reproduction(
    scenario: Scenario,
    mode: str = "continuous",
    rate: float = 100.0,
    saturate: bool = False,
    controllers=LAW_NAMES,
) -> Reproduction:
    """Run each controller on ``scenario`` with the scenario's gains."""
    if mode not in ("continuous", "sampled"):
        raise ValueError(f"unknown mode {mode!r}; expected continuous or sampled")
    limits = Limits() if saturate else None
    results = {}
    for name in controllers:
        law = make_law(name, scenario.adp, scenario.bc, scenario.nh)
        common = dict(R=scenario.adp.R, Q=scenario.adp.Q, limits=limits)
        ref = scenario.make_reference()
        if mode == "continuous":
            r = simulate_continuous(
                law, ref, scenario.x0, scenario.duration, periods=scenario.periods, **common
            )
        else:
            r = simulate_sampled(law, ref, scenario.x0, scenario.duration, rate, **common)
        results[name] = r
    return Reproduction(scenario, mode, rate if mode == "sampled" else None, saturate, results)


def _f(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def summarize(rep: Reproduction) -> dict:
    """The JSON document of a reproduction (the shape the README documents)."""
    out = {
        "scenario": rep.scenario.name,
        "mode": rep.mode,
        "rate_hz": rep.rate,
        "saturate": rep.saturate,
        "periods": {k: list(v) for k, v in rep.scenario.periods.items()},
        "settle_threshold": SETTLE_THRESHOLD,
        "controllers": {},
    }
    for name, r in rep.results.items():
        ix = r.indexes(rep.scenario.periods)
        out["controllers"][name] = {
            "Jc": [_f(ix[k][0]) for k in rep.scenario.periods],
            "Je": [_f(ix[k][1]) for k in rep.scenario.periods],
            "settle_s": r.settle_time(SETTLE_THRESHOLD),
            "peak_v": _f(r.peak_v),
            "peak_w": _f(r.peak_w),
            "W_final": [float(w) for w in r.W[-1]] if r.W.size else [],
            "final_err": _f(float(r.err_norm[-1])),
            "diverged": r.diverged,
            "t_end": float(r.t[-1]),
        }
    out["claims"] = [c._asdict() for c in claims(rep)]
    return out


def _settle(r: SimResult) -> float:
    s = r.settle_time(SETTLE_THRESHOLD)
    return math.inf if s is None else s


def _fmt_s(s: float) -> str:
    return "never" if math.isinf(s) else f"{s:.2f} s"


def claims(rep: Reproduction) -> list[Claim]:
    """Judge the paper's prose claims for this scenario by the numbers of this run.

    The tables of the paper were images and are lost; docs/paper.md lists
    the claims its text makes, and each is turned into a test on the indexes:
    "faster" is an earlier settle time (|z| < 0.05 for good), "more
    accurately" a smaller mean |z| over the last 10 s, "converge to
    constants" a weight drift below 1 % of |W| over the last 10 s.
    """
    res = rep.results
    if not all(k in res for k in LAW_NAMES):
        return []
    bc, uub, fxt = (res[k] for k in LAW_NAMES)
    per = list(rep.scenario.periods)
    ix = {k: r.indexes(rep.scenario.periods) for k, r in res.items()}
    s = {k: _settle(r) for k, r in res.items()}
    div = [k for k, r in res.items() if r.diverged]
    out: list[Claim] = []
    if div:
        out.append(
            Claim(
                "diverged",
                "all three closed loops stay bounded",
                False,
                f"{', '.join(LABELS[k] for k in div)} diverged (state beyond 1e6 at t = "
                + ", ".join(f"{res[k].t[-1]:.2f} s" for k in div)
                + ")",
            )
        )

    def tail_err(r: SimResult) -> float:
        m = r.t >= r.t[-1] - 10.0
        return float(np.mean(r.err_norm[m])) if not r.diverged else math.inf

    def settle_claim(cid, text, a, others):
        ok = all(s[a] < s[o] for o in others)
        ev = ", ".join(f"{LABELS[k]} {_fmt_s(s[k])}" for k in [a, *others])
        return Claim(cid, text, ok, "settle time " + ev)

    def error_cost_claims(cid, text, holds):
        """One claim ``{cid}.{j}`` on the error cost J_e per period: ``holds(je)`` by law."""
        for j, p in enumerate(per):
            je = {k: ix[k][p][1] for k in LAW_NAMES}
            ev = ", ".join(f"{LABELS[k]} {je[k]:.4g}" for k in LAW_NAMES)
            out.append(Claim(f"{cid}.{j + 1}", text.format(p=p), holds(je), f"J_e {p}: " + ev))

    if rep.scenario.name == "paper-sim":
        out.append(
            settle_claim(
                "S1",
                "the proposed law converges faster than BC and ADP-UUB",
                "adp_fxt",
                ["bc", "adp_uub"],
            )
        )
        te = {k: tail_err(r) for k, r in res.items()}
        out.append(
            Claim(
                "S2",
                "the proposed law tracks more accurately than BC and ADP-UUB (steady state)",
                te["adp_fxt"] < min(te["bc"], te["adp_uub"]),
                "mean |z| over the last 10 s: "
                + ", ".join(f"{LABELS[k]} {te[k]:.2e}" for k in LAW_NAMES),
            )
        )
        jc0 = {k: ix[k][per[0]][0] for k in LAW_NAMES}
        out.append(
            Claim(
                "S3",
                f"the proposed law spends more control cost in {per[0]} than the other two",
                jc0["adp_fxt"] > max(jc0["bc"], jc0["adp_uub"]),
                f"J_c {per[0]}: " + ", ".join(f"{LABELS[k]} {jc0[k]:.4g}" for k in LAW_NAMES),
            )
        )
        error_cost_claims(
            "S4",
            "the proposed law has the lowest error cost J_e in {p}",
            lambda je: je["adp_fxt"] < min(je["bc"], je["adp_uub"]),
        )
        out.append(_weights_claim("S5", "all critic weights converge to constants", [uub, fxt]))
    else:
        out.append(
            Claim(
                "E1",
                "the proposed law and ADP-UUB follow the trajectory rapidly, BC does not",
                max(s["adp_fxt"], s["adp_uub"]) < s["bc"],
                "settle time " + ", ".join(f"{LABELS[k]} {_fmt_s(s[k])}" for k in LAW_NAMES),
            )
        )
        out.append(
            settle_claim(
                "E2", "the proposed law converges faster than ADP-UUB", "adp_fxt", ["adp_uub"]
            )
        )
        jc = {k: sum(ix[k][p][0] for p in per) for k in LAW_NAMES}
        out.append(
            Claim(
                "E3",
                "the proposed law spends more control cost than ADP-UUB",
                jc["adp_fxt"] > jc["adp_uub"],
                "J_c over 0-60 s: "
                + ", ".join(f"{LABELS[k]} {jc[k]:.4g}" for k in ("adp_uub", "adp_fxt")),
            )
        )
        error_cost_claims(
            "E4",
            "both ADP laws have a lower error cost J_e than BC in {p}",
            lambda je: max(je["adp_fxt"], je["adp_uub"]) < je["bc"],
        )
        out.append(
            _weights_claim("E5", "the critic weights converge to a stable state", [uub, fxt])
        )
    return out


def _weights_claim(cid: str, text: str, runs: list[SimResult]) -> Claim:
    parts, ok = [], True
    for r in runs:
        if r.diverged:
            ok = False
            parts.append(f"{LABELS[r.controller]} diverged")
            continue
        m = r.t >= r.t[-1] - 10.0
        Wt = r.W[m]
        drift = float(np.max(np.linalg.norm(Wt - Wt[-1], axis=1)))
        scale = float(np.linalg.norm(Wt[-1]))
        good = drift <= max(0.01 * scale, 1e-6)
        ok &= good
        note = " (the critic barely leaves its zero start)" if scale < 1e-3 else ""
        parts.append(
            f"{LABELS[r.controller]} |W| = {scale:.3g}, drift over last 10 s {drift:.2g}{note}"
        )
    return Claim(cid, text, ok, "; ".join(parts))


def _num(x: float | None, w: int = 9) -> str:
    if x is None:
        return "never".rjust(w)
    if not math.isfinite(x):
        return "inf".rjust(w)
    return " " + f"{x:.4g}".rjust(w - 1)


def format_table(summary: dict) -> str:
    """The paper's Table I/II as text, plus settle time, peaks and final weights."""
    per = list(summary["periods"])
    head = (
        f"{'controller':<20}"
        + "".join(f"{'Jc ' + p:>12}" for p in per)
        + "".join(f"{'Je ' + p:>12}" for p in per)
        + f"{'settle':>9}{'peak|v|':>9}{'peak|w|':>9}  W_final"
    )
    lines = [head, "-" * len(head)]
    for name, c in summary["controllers"].items():
        w = "[" + ", ".join(f"{x:.3g}" for x in c["W_final"]) + "]" if c["W_final"] else "-"
        settle = None if c["settle_s"] is None else c["settle_s"]
        row = (
            f"{LABELS.get(name, name):<20}"
            + "".join(_num(x, 12) for x in c["Jc"])
            + "".join(_num(x, 12) for x in c["Je"])
            + _num(settle)
            + _num(c["peak_v"])
            + _num(c["peak_w"])
            + "  "
            + w
            + (f"  DIVERGED at {c['t_end']:.2f} s" if c["diverged"] else "")
        )
        lines.append(row)
    return "\n".join(lines)


def format_claims(summary: dict) -> str:
    """One line per claim: verdict, claim, numbers."""
    lines = []
    for c in summary["claims"]:
        verdict = {True: "SUPPORTED", False: "NOT SUPPORTED", None: "UNDECIDED"}[c["supported"]]
        lines.append(f"  [{verdict:^13}] {c['id']}: {c['text']}\n                  {c['evidence']}")
    return "\n".join(lines)


def write_plots(rep: Reproduction, out_dir) -> list:
    """Draw the paper's Fig. 3/5 panels (a)-(d) as four PNG files in ``out_dir``."""
    import matplotlib

    matplotlib.use("Agg")
    from pathlib import Path

    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    colors = {
        "bc": "tab:green",
        "adp_uub": "tab:blue",
        "adp_fxt": "tab:red",
        "adp_fxt_nh": "tab:purple",
    }
    rate = f", {rep.rate:g} Hz" if rep.rate else ""
    saturated = ", saturated" if rep.saturate else ""
    title = f"{rep.scenario.name} ({rep.mode}{rate}{saturated})"
    files = []

    def save(fig, name):
        p = out_dir / name
        fig.savefig(p, dpi=110)
        plt.close(fig)
        files.append(p)

    fig, ax = plt.subplots(figsize=(6.5, 6))
    first = next(iter(rep.results.values()))
    for k, r in rep.results.items():
        ax.plot(r.pose[:, 0], r.pose[:, 1], color=colors.get(k), lw=1.2, label=LABELS.get(k, k))
    ax.plot(first.ref[:, 0], first.ref[:, 1], "k--", lw=1.2, label="reference", zorder=5)
    ax.plot(*first.pose[0, :2], "ko", ms=5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set(xlabel="x (m)", ylabel="y (m)", title=f"(a) tracking: {title}")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    save(fig, "a_tracking.png")

    fig, axs = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for i, lab in enumerate(("z_x (m)", "z_y (m)", "z_theta (rad)")):
        for k, r in rep.results.items():
            axs[i].plot(r.t, r.z[:, i], color=colors.get(k), lw=1, label=LABELS.get(k, k))
        axs[i].set_ylabel(lab)
        axs[i].grid(alpha=0.3)
    axs[0].legend(fontsize=8)
    axs[0].set_title(f"(b) tracking error: {title}")
    axs[-1].set_xlabel("t (s)")
    save(fig, "b_errors.png")

    adp = [(k, r) for k, r in rep.results.items() if r.W.size]
    fig, axs = plt.subplots(
        max(len(adp), 1), 1, figsize=(8, 3 + 2 * len(adp)), sharex=True, squeeze=False
    )
    for ax, (k, r) in zip(axs[:, 0], adp):
        for i in range(r.W.shape[1]):
            ax.plot(r.t, r.W[:, i], lw=1, label=f"W{i + 1}")
        ax.set_ylabel(LABELS.get(k, k))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=6)
    axs[0, 0].set_title(f"(c) critic weights: {title}")
    axs[-1, 0].set_xlabel("t (s)")
    save(fig, "c_weights.png")

    fig, axs = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for i, lab in enumerate(("v (m/s)", "w (rad/s)")):
        for k, r in rep.results.items():
            axs[i].plot(r.t, r.u[:, i], color=colors.get(k), lw=1, label=LABELS.get(k, k))
        axs[i].set_ylabel(lab)
        axs[i].grid(alpha=0.3)
        lo, hi = np.percentile(
            np.concatenate([r.u[:, i] for r in rep.results.values()]), [0.5, 99.5]
        )
        pad = 0.1 * (hi - lo + 1e-9)
        axs[i].set_ylim(lo - pad, hi + pad)
    axs[0].legend(fontsize=8)
    axs[0].set_title(f"(d) inputs (y range: 0.5-99.5 percentile): {title}")
    axs[-1].set_xlabel("t (s)")
    save(fig, "d_inputs.png")
    return files
