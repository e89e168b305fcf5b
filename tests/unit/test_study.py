"""The studies are right, not only running: known outcomes, determinism, the variant's promises."""

import math

import numpy as np
import pytest

from adp_service.core import get_scenario
from adp_service.core.scenarios import ParamsError
from adp_service.study import (
    FixedTimeStudy,
    envelope,
    parse_grid,
    physical_minimum,
    rate_check,
    run_fixed_time,
    run_gains,
    sample_initial_poses,
    search_worst,
    summarize_fixed_time,
    t_max_bound,
)

SC = get_scenario("paper-exp")


def study(controllers, n=60, seed=3, **kw):
    kw.setdefault("horizon", 30.0)
    return run_fixed_time(
        SC,
        n,
        1.0,
        math.pi / 2,
        "sampled",
        100.0,
        True,
        seed,
        controllers=controllers,
        workers=1,
        chunk=n,
        **kw,
    )


def test_initial_poses_lie_in_the_requested_set():
    x0 = sample_initial_poses(SC, 2000, 0.5, 0.3, seed=1)
    r0 = SC.make_reference().sample(0.0)
    d = np.hypot(x0[:, 0] - r0.x, x0[:, 1] - r0.y)
    assert d.max() <= 0.5 and d.max() > 0.45
    assert np.all(np.abs(x0[:, 2] - r0.theta) <= 0.3)
    # offsets in every direction, not only one half-plane
    ang = np.arctan2(x0[:, 1] - r0.y, x0[:, 0] - r0.x)
    assert np.histogram(ang, bins=4, range=(-math.pi, math.pi))[0].min() > 300


def test_bc_settles_from_every_sample():
    d = summarize_fixed_time(study(["bc"]), SC)
    c = d["controllers"]["bc"]
    assert c["runs"] == 60 and c["settled_fraction"] == 1.0
    assert 0 < c["settle_s"]["median"] <= c["settle_s"]["p95"] <= c["settle_s"]["max"] < 30


def test_feedforward_only_never_settles():
    d = summarize_fixed_time(study(["feedforward"]), SC)
    c = d["controllers"]["feedforward"]
    assert c["settled_fraction"] == 0.0 and c["settle_s"]["median"] is None
    assert sum(b["n"] for b in c["bins"]) == 60 and all(
        b["never"] in (1.0, None) for b in c["bins"]
    )


def test_same_seed_same_table_other_seed_other_table():
    a = summarize_fixed_time(study(["adp_uub"], seed=7), SC)
    b = summarize_fixed_time(study(["adp_uub"], seed=7), SC)
    c = summarize_fixed_time(study(["adp_uub"], seed=8), SC)
    assert a == b
    assert a["controllers"] != c["controllers"]


def test_parallel_equals_serial():
    s = summarize_fixed_time(study(["bc"], n=40), SC)
    p = summarize_fixed_time(
        run_fixed_time(
            SC,
            40,
            1.0,
            math.pi / 2,
            "sampled",
            100.0,
            True,
            3,
            controllers=["bc"],
            workers=2,
            chunk=10,
        ),
        SC,
    )
    assert s["controllers"] == p["controllers"]


def test_variant_beats_baselines_on_a_sample():
    res = study(["bc", "adp_fxt", "adp_fxt_nh"], n=100, seed=11)
    d = summarize_fixed_time(res, SC)["controllers"]
    assert d["adp_fxt_nh"]["settled_fraction"] == 1.0
    assert d["adp_fxt_nh"]["settle_s"]["p95"] < min(
        d["bc"]["settle_s"]["p95"], d["adp_fxt"]["settle_s"]["p95"]
    )


def _synthetic(z0, settle):
    z0, settle = np.asarray(z0, float), np.asarray(settle, float)
    return FixedTimeStudy(
        "paper-exp",
        "sampled",
        100.0,
        True,
        30.0,
        z0.size,
        1.0,
        math.pi / 2,
        0,
        {"x": z0},
        {"x": settle},
        True,
    )


def test_envelope_tells_a_plateau_from_a_growing_bound():
    z0 = np.linspace(0.01, 1.8, 400)
    growing = summarize_fixed_time(_synthetic(z0, 1.0 + 3.0 * z0), SC)["controllers"]["x"][
        "envelope"
    ]
    assert growing["flat"] is False and growing["growth_s"] == pytest.approx(
        3.0 * (1.8 - 1.08), abs=0.05
    )
    plateau = summarize_fixed_time(_synthetic(z0, np.minimum(4.0 * z0, 4.0)), SC)["controllers"][
        "x"
    ]["envelope"]
    assert plateau["flat"] is True and plateau["growth_s"] == pytest.approx(0.0)
    never = 1.0 + 0.0 * z0
    never[-1] = np.nan
    assert (
        summarize_fixed_time(_synthetic(z0, never), SC)["controllers"]["x"]["envelope"]["flat"]
        is None
    )
    # the tolerance: 5 % above the lower bins is still flat, 6 % is not
    b = [{"n": 1, "never": 0.0, "max": m} for m in (1.0, 2.0, 4.0)]
    assert envelope(b + [{"n": 1, "never": 0.0, "max": 4.2}] * 2)["flat"] is True
    assert envelope(b + [{"n": 1, "never": 0.0, "max": 4.24}] * 2)["flat"] is False
    # a start the worst-case search found that never settles: no bound to judge
    s = [
        {**x, "max_searched": x["max"], "searched_never": False}
        for x in b + [{"n": 1, "never": 0.0, "max": 4.0}] * 2
    ]
    assert envelope(s, key="max_searched")["flat"] is True
    s[1] = {**s[1], "max_searched": None, "searched_never": True}
    assert envelope(s, key="max_searched")["flat"] is None


def test_worst_case_search_only_raises_bin_maxima_and_is_deterministic():
    st = study(["bc", "feedforward"], n=80, seed=4)
    a = search_worst(st, SC, rounds=2, keep=3, per=8, workers=1)
    assert set(a) == {
        "bc"
    }  # feed-forward never settles: its bound is the horizon, nothing to search
    d = summarize_fixed_time(st, SC, a)["controllers"]["bc"]
    sampled = [b["max"] for b in d["bins"] if b["n"]]
    found = [b["max_searched"] for b in d["bins"] if b["n"]]
    assert all(f >= m for f, m in zip(found, sampled)) and any(
        f > m for f, m in zip(found, sampled)
    )
    assert d["envelope"]["basis"] == "searched"
    assert search_worst(st, SC, rounds=2, keep=3, per=8, workers=1) == a


@pytest.mark.parametrize("scn", ["paper-sim", "paper-exp"])
def test_variant_worst_case_found_is_under_five_seconds(scn):
    """The first design's worst cases were 8.7 s (sim) and 7.9 s (exp); searched, the variant's stay
    under 5 s."""
    sc = get_scenario(scn)
    st = run_fixed_time(
        sc, 300, 1.0, math.pi / 2, "sampled", 100.0, True, 5, controllers=["adp_fxt_nh"], workers=2
    )
    c = summarize_fixed_time(st, sc, search_worst(st, sc, rounds=3, keep=4, per=20))["controllers"][
        "adp_fxt_nh"
    ]
    assert c["settled_fraction"] == 1.0
    assert max(b["max_searched"] for b in c["bins"]) < 5.0, c["bins"]


def test_no_law_settles_before_the_physical_minimum():
    st = study(["bc", "adp_fxt_nh"], n=40, seed=2)
    m = physical_minimum(st, SC, 3, workers=1)
    assert m["samples"] == 3 and m["unsolved"] == 0 and sum(b["n"] for b in m["bins"]) == 3
    for i, start in enumerate(m["starts"]):
        assert start["z0_norm"] == pytest.approx(st.z0["bc"][i])
        assert 0 < start["time_s"] <= min(st.settle["bc"][i], st.settle["adp_fxt_nh"][i])
    assert physical_minimum(st._replace(saturate=False), SC, 3, workers=1) == {}


def test_bc_bound_grows_on_the_experiment():
    """The envelope test can say no: BC's worst case rises bin after bin on paper-exp."""
    st = run_fixed_time(
        SC, 300, 1.0, math.pi / 2, "sampled", 100.0, True, 5, controllers=["bc"], workers=2
    )
    c = summarize_fixed_time(st, SC, search_worst(st, SC, rounds=3, keep=4, per=20))["controllers"][
        "bc"
    ]
    assert c["envelope"]["flat"] is False and c["envelope"]["growth_s"] > 0.5


def test_t_max_bound_formula():
    g = SC.adp  # alpha_min = 0.1, beta_min = 0.3, p/q = 17/19
    delta = 2 ** (36 / 38) * 0.1
    assert t_max_bound(g) == pytest.approx(2 * 19 / (delta * 0.5 * 2) + 1 / (8 * 0.3 * 0.5))


def test_gain_grid_runs_each_cell_and_rejects_bad_fields():
    g = parse_grid(
        b'controller = "adp_uub"\n[grid]\nmu = [0.1, 1.0]\nlam = [0.1, [0.2, 0.2, 0.5]]\n'
    )
    d = run_gains(g, SC)
    assert len(d["cells"]) == 4
    je = [sum(c["Je"]) for c in d["cells"]]
    assert len(set(round(x, 9) for x in je)) == 4  # every cell is a different closed loop
    with pytest.raises(ParamsError, match="lamb"):
        run_gains(parse_grid(b"[grid]\nlamb = [1.0]\n"), SC)
    with pytest.raises(ParamsError, match=r"\$.grid.mu"):
        run_gains(parse_grid(b"[grid]\nmu = [-1.0]\n"), SC)
    with pytest.raises(ParamsError, match="controller"):
        parse_grid(b'controller = "pid"\n[grid]\nmu = [1.0]\n')


def test_rate_check_flags_the_stiff_faithful_law_and_passes_bc():
    sim = get_scenario("paper-sim")
    ok, msg = rate_check("adp_fxt", sim, 100.0, None)
    assert not ok and "diverges" in msg
    ok, msg = rate_check("bc", sim, 100.0, None)
    assert ok, msg


def _interrupted_study(tmp_path, args, wait):
    """Run ``study fixed-time ARGS``, SIGINT its whole process group once ``wait(p)`` returns.

    Returns (exit code, stderr, the JSON written); asserts that no process of the group is left.
    """
    import json
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "part.json"
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "adp_service.cli",
            "study",
            "fixed-time",
            *args,
            "--json",
            str(out),
            "--out",
            str(tmp_path),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
        text=True,
    )
    try:
        wait(p)
        assert p.poll() is None, "the study finished before it could be interrupted"
        os.killpg(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    time.sleep(0.5)
    alive = subprocess.run(
        ["pgrep", "-g", str(p.pid)], capture_output=True, text=True
    ).stdout.split()
    assert alive == []
    return p.returncode, err, json.loads(out.read_text())


def test_ctrl_c_leaves_partial_results_written(tmp_path):
    """SIGINT to the whole process group mid-study: exit 130, partial JSON marked incomplete, no
    worker left."""
    import time

    # start-up and the first chunks; the whole study takes far longer
    rc, err, d = _interrupted_study(
        tmp_path, ["--samples", "4000", "--saturate"], lambda p: time.sleep(5.0)
    )
    assert rc == 130, err
    assert d["complete"] is False and d["samples"] == 4000
    assert sum(c["runs"] for c in d["controllers"].values()) < 4 * 4000


def test_ctrl_c_in_the_worst_case_search_keeps_the_monte_carlo(tmp_path):
    """Interrupted after the Monte Carlo, during the search: exit 130, every sample reported, no
    searched maxima."""

    def in_search(p):
        for line in p.stderr:
            if "worst-case search [" in line:
                return

    rc, err, d = _interrupted_study(
        tmp_path,
        ["--samples", "200", "--saturate", "--controllers", "bc", "--search-rounds", "50"],
        in_search,
    )
    assert rc == 130, err
    assert "interrupted after the Monte Carlo" in err
    c = d["controllers"]["bc"]
    assert d["complete"] is False and c["runs"] == 200 and c["settled_fraction"] == 1.0
    assert all("max_searched" not in b for b in c["bins"]) and c["envelope"]["basis"] == "sampled"


def test_critic_study_json_has_exactly_the_issues_keys(tmp_path):
    from adp_service import study as sd
    from adp_service.core.lqr import lqr_benchmark

    sc = get_scenario("paper-exp")
    assert sd.critic_reference(sc, "line") == (0.3, 0.0)
    assert sd.critic_reference(sc, "circle") == (0.3, 0.4)
    st = sd.run_critic(sc, "circle", starts=2, radius=0.05, duration=3.0)
    d = sd.summarize_critic(st, cost_horizon=5.0)
    j = sd.critic_json(d)
    assert set(j) == {"reference", "W_star", "runs"} and j["reference"] == "circle"
    assert j["W_star"] == pytest.approx(list(lqr_benchmark(0.3, 0.4, sc.adp.Q, sc.adp.R).W_star))
    assert list(j["runs"]) == ["paper", "paper_probe", "hjb", "hjb_probe"]
    for r in j["runs"].values():
        assert set(r) == {"W_final", "rel_error_final", "residual_final", "cost_ratio"}
        assert len(r["W_final"]) == 6 and r["cost_ratio"] > 0
    # the starts have the asked error: the first tracking error of every run is z0
    assert np.allclose(np.linalg.norm(st.z0, axis=1), 0.05)
    assert st.gains["paper"].critic == "paper" and st.gains["hjb_probe"].critic == "hjb"
    assert st.gains["hjb"].probe_amp == (0.0, 0.0)
    assert st.gains["hjb_probe"].probe_amp == sd.CRITIC_PROBE
    text = sd.format_critic(d)
    assert all(n in text for n in j["runs"]) and "W*" in text
    sd.plot_critic(st, d, tmp_path / "w.png")
    assert (tmp_path / "w.png").stat().st_size > 1000


def test_a_study_interrupted_before_its_first_chunk_still_summarizes():
    # Under load a Ctrl-C can land before any chunk is back: every controller has 0 runs.
    from adp_service.study import bin_edges

    empty = {"bc": np.zeros(0), "adp_fxt": np.zeros(0)}
    st = FixedTimeStudy(
        "paper-exp", "sampled", 100.0, True, 30.0, 10, 1.0, 1.0, 0, empty, dict(empty), False
    )
    assert list(bin_edges(st)) == pytest.approx(list(np.linspace(0.0, 1.0, 6)))
    d = summarize_fixed_time(st, SC)
    assert d["complete"] is False and all(c["runs"] == 0 for c in d["controllers"].values())
