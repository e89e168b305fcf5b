"""The ``adp-service`` command.

``adp-service [--config FILE] [--duration S] [--summary-json PATH]``
    runs the lab: with no config (or ``deploy/sim.toml``) the whole simulated
    lab on this machine; with ``deploy/lab.toml`` the controller, bridge and
    live dashboard for a real robot.
``adp-service reproduce --scenario {paper-sim,paper-exp} ...``
    reproduces the paper's Section IV offline.
``adp-service ctl {follow,pause,resume,stop,status,watch} ...``
    mission requests to a running service (:mod:`adp_service.ctl`).

Errors a user can fix (bad arguments, config, paths, ports) print one line
``adp-service: error: ...`` and exit with code 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from .argtypes import add_config, positive_float

__all__ = ["main", "UsageError"]


class UsageError(Exception):
    """A problem the user can fix; printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not usage + traceback
        raise UsageError(message)


def _count(s: str) -> int:
    try:
        n = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {s}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {s}")
    return n


def _add_scenario(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scenario", default="paper-exp", help="paper-sim or paper-exp (default paper-exp)"
    )


def _add_rate(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--rate",
        type=positive_float,
        default=100.0,
        metavar="HZ",
        help="controller rate of the sampled mode (default 100)",
    )


def _add_saturate(p: argparse.ArgumentParser, detail: str = "") -> None:
    p.add_argument(
        "--saturate", action="store_true", help=f"saturate inputs to a Kobuki/QBot 3 base{detail}"
    )


def _add_outputs(p: argparse.ArgumentParser, results: str, folder: str | None = None) -> None:
    """``--json PATH`` (help: ``results``) and, with ``folder`` (its help), ``--out DIR``."""
    p.add_argument("--json", metavar="PATH", help=results)
    if folder is not None:
        p.add_argument("--out", metavar="DIR", help=folder)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="adp-service",
        description=(
            "ADP fixed-time trajectory tracking for differential-drive robots (Wang et al., RA-L "
            "2025). With no command: run the lab from --config (default: the simulated lab on this "
            "machine, controller + bridge + sim robot + Rerun recording, all on loopback)."
        ),
    )
    add_config(p, "lab config TOML")
    p.add_argument(
        "--duration",
        type=positive_float,
        metavar="S",
        help="run for S seconds (default: the trajectory's length, 60 s); run mode only: refused "
        'with [controller] mode = "service", which runs until Ctrl-C',
    )
    p.add_argument(
        "--summary-json", metavar="PATH", help="also write the run summary as JSON to PATH"
    )
    p.add_argument(
        "--robots",
        type=_count,
        metavar="N",
        help="run N robots: overrides fleet.count (the config needs a [fleet] table)",
    )
    p.add_argument(
        "--run-dir",
        metavar="DIR",
        help=(
            "folder for this run's recording, events and stats (default: a new folder under the "
            "config's run_dir)"
        ),
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    r = sub.add_parser(
        "reproduce",
        help=(
            "reproduce the paper's simulation or experiment offline (Table I/II, claims, Fig. 3/5)"
        ),
        description=(
            "Run BC, ADP-UUB and the proposed ADP fixed-time law on one of the paper's scenarios "
            "with its parameters; print Table I/II (J_c, J_e per period, settle time, peak inputs, "
            "final weights) and each of the paper's claims with whether this run supports it; "
            "write the Fig. 3/5 panels as PNG and the runs as a Rerun .rrd to --out."
        ),
    )
    r.add_argument(
        "--scenario", required=True, help="paper-sim (Section IV-A) or paper-exp (Section IV-B)"
    )
    r.add_argument(
        "--mode",
        default="continuous",
        help=(
            "continuous (adaptive stiff ODE solver, the paper's reading; default) or sampled (the "
            "live loop: zero-order hold at --rate)"
        ),
    )
    _add_rate(r)
    _add_saturate(r, " (0.7 m/s, pi rad/s, 20 rad/s per wheel)")
    r.add_argument(
        "--params",
        metavar="FILE",
        help=(
            "TOML file overriding gains: [adp], [bc] and [nh] (the variant) tables, as in the "
            "README"
        ),
    )
    _add_outputs(
        r,
        "write the results as JSON to PATH",
        "folder for the PNG panels and the .rrd (default: out/<scenario>-<mode>)",
    )
    r.add_argument("--no-plots", action="store_true", help="skip the PNG panels and the .rrd")
    r.add_argument(
        "--with-variant",
        action="store_true",
        help=(
            "also run the named variant adp_fxt_nh (docs/variant.md) as a fourth row; the claims "
            "still judge the paper's three"
        ),
    )

    ro = sub.add_parser(
        "router",
        help="run the lab's Zenoh router (TLS, user/password, access control) until Ctrl-C",
        description=(
            "Run a Zenoh router from a JSON5 file (deploy/zenoh/router.json5); it refuses a file "
            "that listens without TLS, has no user dictionary or does not deny by default. See "
            "docs/security.md."
        ),
    )
    ro.add_argument("router_config", metavar="FILE", help="router JSON5 file")
    from .transport import add_router_arguments

    add_router_arguments(ro)

    st = sub.add_parser(
        "study",
        help="studies of the fixed-time claim and of the critic: fixed-time, gains, rate, critic",
        description=(
            "Monte Carlo, gain and loop-rate studies of the three laws and the variant adp_fxt_nh."
        ),
    )
    ss = st.add_subparsers(dest="study", metavar="STUDY", required=True)
    f = ss.add_parser(
        "fixed-time",
        help="settle time over random initial poses, per bin of initial error",
        description=(
            "Monte Carlo over initial robot poses around the reference's start; reports, per bin "
            "of |z(0)|, the settle time (median, p95, max) and the fraction that never settles."
        ),
    )
    _add_scenario(f)
    f.add_argument(
        "--samples", type=int, default=1000, metavar="N", help="initial poses (default 1000)"
    )
    f.add_argument(
        "--max-offset",
        type=positive_float,
        default=1.0,
        metavar="METRES",
        help="largest position offset, any direction (default 1)",
    )
    f.add_argument(
        "--max-heading",
        type=positive_float,
        default=1.5707963267948966,
        metavar="RAD",
        help="largest heading offset (default pi/2)",
    )
    f.add_argument(
        "--mode",
        default="sampled",
        help="sampled (default, fast: all runs vectorised) or continuous (slow)",
    )
    _add_rate(f)
    _add_saturate(f)
    f.add_argument(
        "--horizon",
        type=positive_float,
        default=30.0,
        metavar="S",
        help="simulated seconds per run (default 30)",
    )
    f.add_argument("--seed", type=int, default=0, help="seed of the initial poses (default 0)")
    f.add_argument(
        "--controllers",
        default=",".join(("bc", "adp_uub", "adp_fxt", "adp_fxt_nh")),
        help="comma-separated (default: all four)",
    )
    f.add_argument(
        "--search-rounds",
        type=int,
        default=4,
        metavar="N",
        help="rounds of the worst-case search per bin, for controllers that always settled "
        "(sampled mode; default 4, 0: off)",
    )
    f.add_argument(
        "--min-time",
        type=int,
        default=0,
        metavar="K",
        help=(
            "also estimate, for the first K starts, the shortest time any controller within the "
            "base's limits needs to reach |z| < 0.05 (optimal control, 3-4 s per start and core; "
            "needs --saturate; default 0: off)"
        ),
    )
    _add_outputs(
        f,
        "write the results as JSON (also on Ctrl-C, with what was done)",
        "folder for the settle-time plot (default out/study-<scenario>)",
    )
    g = ss.add_parser("gains", help="Table III style sweep of gains from a TOML grid")
    g.add_argument(
        "--grid",
        required=True,
        metavar="FILE",
        help="TOML: scenario, controller, mode, rate, saturate, and [grid] name = [values]",
    )
    _add_outputs(g, "write the results as JSON", "folder for the heat map (default out/gains)")
    c = ss.add_parser(
        "critic",
        help="what the critic learns: the paper's update and the HJB law "
        "against the Riccati solution W*",
    )
    c.add_argument(
        "--scenario",
        default="paper-exp",
        help="whose gains: paper-sim or paper-exp (default paper-exp)",
    )
    c.add_argument(
        "--reference", default="line", help="line (w_r = 0) or circle (the scenario's turn rate)"
    )
    c.add_argument("--starts", type=int, default=8, metavar="N", help="initial errors (default 8)")
    c.add_argument(
        "--radius",
        type=positive_float,
        default=0.02,
        metavar="R",
        help="|z(0)| of every start, m and rad (default 0.02: W* is the linearisation's)",
    )
    c.add_argument(
        "--duration",
        type=positive_float,
        default=60.0,
        metavar="S",
        help="simulated s (default 60)",
    )
    c.add_argument(
        "--rate", type=positive_float, default=100.0, metavar="HZ", help="loop rate (default 100)"
    )
    _add_saturate(c)
    c.add_argument("--seed", type=int, default=0, help="seed of the initial errors (default 0)")
    c.add_argument(
        "--params",
        metavar="FILE",
        help="gains TOML ([adp] critic_rate, vi_rate, probe_*) as for reproduce",
    )
    c.add_argument(
        "--probe-until",
        type=float,
        metavar="S",
        help="switch the probing off at S s (default: probe for the whole run)",
    )
    c.add_argument(
        "--with-improvement",
        action="store_true",
        help="also run the named improvements hjb_vi (value iteration) and "
        "ls_vi (least-squares value iteration), each with and without probing",
    )
    _add_outputs(
        c,
        "write reference, W_star and runs as JSON",
        "folder for the weights plot (default out/critic-<reference>)",
    )
    ra = ss.add_parser(
        "rate", help="lowest loop rate that stays stable and within 5%% of continuous time"
    )
    _add_scenario(ra)
    _add_saturate(ra)
    ra.add_argument(
        "--params", metavar="FILE", help="gains TOML ([adp], [bc], [nh]) as for reproduce"
    )
    _add_outputs(ra, "write the results as JSON")

    sub.add_parser(
        "ctl",
        help="mission requests to a running service: follow, pause, resume, stop, status, watch "
        "(adp-service ctl --help)",
        add_help=False,
    )
    return p


def _check_writable_file(path: str, what: str) -> Path:
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        raise UsageError(f"{what} {path} is a directory")
    if not parent.is_dir():
        raise UsageError(f"{what} {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise UsageError(f"{what} {path} is not writable")
    return p


def _make_dir(path: str, what: str) -> Path:
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"cannot create {what} {path}: {e.strerror}") from None
    if not os.access(p, os.W_OK):
        raise UsageError(f"{what} {path} is not writable")
    return p


def _write_json(p: Path, obj) -> None:
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, p)


def cmd_reproduce(a) -> int:
    import warnings

    from . import reproduce as rp

    sc = _scenario_with_params(a.scenario, a.params)
    if a.mode not in ("continuous", "sampled"):
        raise UsageError(f"unknown mode {a.mode!r}; expected continuous or sampled")
    json_path = _check_writable_file(a.json, "--json") if a.json else None
    out = None
    if not a.no_plots:
        out = _make_dir(a.out or f"out/{sc.name}-{a.mode}", "--out folder")

    t0 = time.perf_counter()
    with warnings.catch_warnings():
        # A diverging closed loop makes numpy/scipy warn about overflow; the
        # divergence itself is detected and reported in the table.
        warnings.simplefilter("ignore", RuntimeWarning)
        laws = (*rp.LAW_NAMES, "adp_fxt_nh") if a.with_variant else rp.LAW_NAMES
        rep = rp.run_reproduction(sc, a.mode, a.rate, a.saturate, laws)
    elapsed = time.perf_counter() - t0
    summary = rp.summarize(rep)
    summary["elapsed_s"] = round(elapsed, 3)
    how = a.mode + (f" at {a.rate:g} Hz" if a.mode == "sampled" else ", LSODA rtol 1e-8")
    print(
        f"{sc.description}\n{sc.name}, {how}{', saturated' if a.saturate else ''} "
        f"({elapsed:.1f} s)\n"
    )
    print(rp.format_table(summary))
    print("\nThe paper's claims, checked against this run:")
    print(rp.format_claims(summary))
    if out is not None:
        files = rp.write_plots(rep, out)
        try:
            from .recording import write_reproduction

            rrd = out / "reproduction.rrd"
            write_reproduction(rrd, sc.name, list(rep.results.values()))
            files.append(rrd)
            summary["recording"] = str(rrd)
        except ImportError as e:  # rerun-sdk missing: say so, keep the rest
            print(f"adp-service: note: no .rrd written ({e})", file=sys.stderr)
        print("\nwrote " + ", ".join(str(f) for f in files))
    if json_path is not None:
        _write_json(json_path, summary)
        print(f"wrote {json_path}")
    return 0


class _Progress:
    """A one-line progress bar with the time left, on stderr (only on a terminal or in CI logs every
    10 %)."""

    def __init__(self, label: str):
        self.label, self.t0, self.last = label, time.perf_counter(), -1
        self.tty = sys.stderr.isatty()

    def __call__(self, done: int, total: int) -> None:
        el = time.perf_counter() - self.t0
        left = el / done * (total - done) if done else 0.0
        pct = int(100 * done / total)
        if not self.tty and pct // 10 == self.last // 10 and done != total:
            return
        self.last = pct
        bar = "#" * (pct // 4) + "." * (25 - pct // 4)
        end = "\n" if done == total or not self.tty else ""
        print(
            f"\r{self.label} [{bar}] {pct:3d}% {done}/{total}, {el:.0f} s, about {left:.0f} s left",
            end=end,
            file=sys.stderr,
            flush=True,
        )


def _scenario_with_params(name: str, params: str | None):
    from .core import ParamsError, apply_params, get_scenario

    try:
        sc = get_scenario(name)
    except ValueError as e:
        raise UsageError(str(e)) from None
    if params:
        try:
            text = Path(params).read_bytes()
        except OSError as e:
            raise UsageError(f"cannot read params file {params}: {e.strerror}") from None
        try:
            sc = apply_params(sc, text)
        except ParamsError as e:
            raise UsageError(f"params file {params}: {e}") from None
    return sc


def cmd_study(a) -> int:
    import signal
    import warnings

    from . import study as sd

    warnings.simplefilter("ignore", RuntimeWarning)  # diverging runs are detected and reported

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    # Ctrl-C (even when started from a shell that ignores it) and SIGTERM stop the
    # study with its partial results written.
    signal.signal(signal.SIGINT, interrupt)
    signal.signal(signal.SIGTERM, interrupt)
    if a.study == "fixed-time":
        sc = _scenario_with_params(a.scenario, None)
        if a.mode not in ("sampled", "continuous"):
            raise UsageError(f"unknown mode {a.mode!r}; expected sampled or continuous")
        if a.samples < 1:
            raise UsageError("--samples must be at least 1")
        names = [c.strip() for c in a.controllers.split(",") if c.strip()]
        bad = [c for c in names if c not in sd.STUDY_LAWS]
        if bad:
            raise UsageError(
                f"unknown controller(s) {', '.join(bad)}; expected {', '.join(sd.STUDY_LAWS)}"
            )
        json_path = _check_writable_file(a.json, "--json") if a.json else None
        out = _make_dir(a.out or f"out/study-{sc.name}", "--out folder")
        if a.search_rounds < 0:
            raise UsageError("--search-rounds must be 0 or more")
        if a.min_time < 0:
            raise UsageError("--min-time must be 0 or more")
        if a.min_time and not a.saturate:
            raise UsageError(
                "--min-time needs --saturate: without the base's limits any time can be beaten"
            )
        res = sd.run_fixed_time(
            sc,
            a.samples,
            a.max_offset,
            a.max_heading,
            a.mode,
            a.rate,
            a.saturate,
            a.seed,
            a.horizon,
            names,
            progress=_Progress("fixed-time"),
        )
        searched, minimum = {}, {}
        try:
            if res.complete and a.search_rounds:
                searched = sd.search_worst(
                    res, sc, a.search_rounds, progress=_Progress("worst-case search")
                )
            if res.complete and a.min_time:
                minimum = sd.physical_minimum(
                    res, sc, a.min_time, progress=_Progress("minimum time")
                )
        except KeyboardInterrupt:  # the Monte Carlo is whole: write it with what was added so far
            print(
                "adp-service: interrupted after the Monte Carlo; reporting it "
                f"{'with' if searched else 'without'} the worst-case search",
                file=sys.stderr,
            )
            res = res._replace(complete=False)
        d = sd.summarize_fixed_time(res, sc, searched, minimum)
        print(sd.format_fixed_time(d))
        if any(z.size for z in res.z0.values()):
            sd.plot_fixed_time(res, out / "settle_vs_initial_error.png", searched, minimum)
            print(f"\nwrote {out / 'settle_vs_initial_error.png'}")
        if json_path:
            _write_json(json_path, d)
            print(f"wrote {json_path}")
        if not res.complete:
            print("adp-service: interrupted: partial results written", file=sys.stderr)
            return 130
        return 0
    if a.study == "gains":
        from .core import ParamsError

        try:
            text = Path(a.grid).read_bytes()
        except OSError as e:
            raise UsageError(f"cannot read grid file {a.grid}: {e.strerror}") from None
        try:
            g = sd.parse_grid(text)
            sc = _scenario_with_params(g.scenario, None)
            json_path = _check_writable_file(a.json, "--json") if a.json else None
            out = _make_dir(a.out or "out/gains", "--out folder")
            d = sd.run_gains(g, sc, progress=_Progress("gains"))
        except ParamsError as e:
            raise UsageError(f"grid file {a.grid}: {e}") from None
        print(sd.format_gains(d))
        sd.plot_gains(d, out / "gains_heatmap.png")
        print(f"\nwrote {out / 'gains_heatmap.png'}")
        if json_path:
            _write_json(json_path, d)
        return 0
    if a.study == "critic":
        sc = _scenario_with_params(a.scenario, a.params)
        if a.reference not in ("line", "circle"):
            raise UsageError(f"unknown reference {a.reference!r}; expected line or circle")
        if a.starts < 1:
            raise UsageError("--starts must be at least 1")
        json_path = _check_writable_file(a.json, "--json") if a.json else None
        out = _make_dir(a.out or f"out/critic-{a.reference}", "--out folder")
        runs = sd.CRITIC_RUNS + (sd.CRITIC_IMPROVED if a.with_improvement else ())
        st = sd.run_critic(
            sc,
            a.reference,
            a.starts,
            a.radius,
            a.duration,
            a.rate,
            a.saturate,
            a.seed,
            progress=_Progress("critic"),
            runs=runs,
            probe_until=a.probe_until,
        )
        d = sd.summarize_critic(st)
        print(sd.format_critic(d))
        sd.plot_critic(st, d, out / "critic_weights.png")
        print(f"\nwrote {out / 'critic_weights.png'}")
        if json_path:
            _write_json(json_path, sd.critic_json(d))
            print(f"wrote {json_path}")
        return 0
    sc = _scenario_with_params(a.scenario, a.params)
    json_path = _check_writable_file(a.json, "--json") if a.json else None
    rows = []
    for name in sd.STUDY_LAWS:
        r = sd.min_stable_rate(name, sc, a.saturate)
        rows.append(r)
        lo = r["min_rate_hz"]
        fails = [
            f"{x['rate_hz']:g}{'(div)' if x['diverged'] else ''}" for x in r["rates"] if not x["ok"]
        ]
        print(
            f"{name:<12} lowest rate within 5% of continuous time: "
            f"{'none tried' if lo is None else f'{lo:g} Hz':>10}   failing rates: "
            f"{', '.join(fails) or '-'}"
        )
    if json_path:
        _write_json(json_path, {"scenario": sc.name, "saturate": a.saturate, "controllers": rows})
    return 0


def cmd_router(a) -> int:
    from .config import ConfigError
    from .runtime import stop_on_signals
    from .transport import TransportError, router_overrides, serve_router

    try:
        return serve_router(a.router_config, stop_on_signals(), **router_overrides(a))
    except (ConfigError, TransportError) as e:
        raise UsageError(str(e)) from None


def cmd_run(a) -> int:
    from .config import ConfigError, load_config
    from .launcher import LaunchError, run_lab

    try:
        cfg = load_config(a.config, robots=a.robots)
    except ConfigError as e:
        raise UsageError(str(e)) from None
    if a.duration is not None and cfg.controller.mode == "service":
        raise UsageError(
            '--duration does not apply in service mode ([controller] mode = "service" runs until '
            "SIGINT/SIGTERM; a mission's length is ctl follow --duration)"
        )
    summary_path = (
        _check_writable_file(a.summary_json, "--summary-json") if a.summary_json else None
    )
    try:
        return run_lab(cfg, a.config, a.duration, summary_path, a.run_dir, a.robots)
    except LaunchError as e:
        raise UsageError(str(e)) from None
    finally:
        _ignore_stop_signals()


def _ignore_stop_signals() -> None:
    """The run is over: a late Ctrl-C (or SIGTERM, SIGHUP) must not change the exit code.

    Python's own handlers would not do: at finalization CPython puts back the default action
    (death by the signal, exit -2) for every signal with a Python handler, but leaves SIG_IGN.
    """
    import signal

    from .runtime import STOP_SIGNALS

    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    if args[:1] == ["ctl"]:  # its own parser and exit codes (0 accepted, 1 refused, 2 usage)
        from .ctl import main as ctl_main

        return ctl_main(args[1:])
    parser = build_parser()
    try:
        a = parser.parse_args(argv)
        if a.command == "reproduce":
            return cmd_reproduce(a)
        if a.command == "study":
            return cmd_study(a)
        if a.command == "router":
            return cmd_router(a)
        return cmd_run(a)
    except UsageError as e:
        print(f"adp-service: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # before the lab's own handlers (or outside the run command)
        import signal

        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut this line short
        print("adp-service: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
