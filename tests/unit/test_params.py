"""Gains files: apply_params validates the merged gains whole and names the bad field."""

import math

import msgspec
import pytest

from adp_service.core import SCENARIOS, ADPGains, BCGains, ParamsError, apply_params, get_scenario


def test_the_two_scenarios_carry_the_papers_values():
    sim, exp = get_scenario("paper-sim"), get_scenario("paper-exp")
    assert sim.x0 == (-2.1, -1.6, math.pi / 20) and exp.x0 == (0.5, 0.0, math.pi / 2)
    assert sim.duration == exp.duration == 60.0
    assert sim.adp.lam == sim.adp.mu == sim.adp.alpha == (1.0, 1.0, 0.4)
    assert sim.adp.beta == (1e5, 1e5, 1.0) and sim.adp.rho == 10.0
    assert exp.adp.lam == exp.adp.mu == exp.adp.alpha == (0.1, 0.1, 0.2)
    assert exp.adp.beta == (200.0, 200.0, 0.3) and exp.adp.rho == 1.0
    assert (sim.bc.xi1, sim.bc.xi2, sim.bc.xi3) == (3.0, 8.0, 8.0)
    assert (exp.bc.xi1, exp.bc.xi2, exp.bc.xi3) == (1.5, 1.5, 1.5)
    for sc in (
        sim,
        exp,
    ):  # shared values: p = 17, q = 19, R = 2 I_2, Q = 10 I_3, Gamma = 2 I_6, k1 = k2 = 0.1
        g = sc.adp
        assert (g.p, g.q, g.R, g.Q, g.Gamma, g.k1, g.k2, g.W0) == (
            17,
            19,
            (2.0, 2.0),
            (10.0,) * 3,
            (2.0,) * 6,
            0.1,
            0.1,
            (0.0,) * 6,
        )
    assert set(SCENARIOS) == {"paper-sim", "paper-exp"}
    with pytest.raises(ValueError, match="paper-sim"):
        get_scenario("nope")


def test_overrides_apply_and_the_rest_is_kept():
    base = get_scenario("paper-sim")
    sc = apply_params(
        base, '[adp]\nlam = [0.5, 0.6, 0.7]\nrho = 2.0\ncube = "elementwise"\n[bc]\nxi1 = 4.5\n'
    )
    assert sc.adp.lam == (0.5, 0.6, 0.7) and sc.adp.rho == 2.0 and sc.adp.cube == "elementwise"
    assert sc.bc.xi1 == 4.5 and sc.bc.xi2 == base.bc.xi2
    assert sc.adp.beta == base.adp.beta and sc.adp.p == 17
    assert sc.x0 == base.x0 and sc.name == base.name
    assert base.adp.lam == (1.0, 1.0, 0.4)  # the scenario itself is untouched
    assert apply_params(base, b"") == base
    assert apply_params(base, "[adp]\np = 3\nq = 5\n").adp.p == 3
    nh = apply_params(base, "[nh]\nky = 16\n").nh
    assert nh.ky == 16 and nh.ktheta == base.nh.ktheta == 20.0
    with pytest.raises(ParamsError, match=r"\$\.nh\.w_bound"):
        apply_params(base, "[nh]\nw_bound = 0\n")


@pytest.mark.parametrize(
    "toml, path",
    [
        ("[adp]\nlamda = [1.0, 1.0, 1.0]\n", "`$.adp`"),  # misspelt field
        ("[bc]\nxi4 = 1.0\n", "`$.bc`"),
        ("[adp]\nlam = [1.0, 1.0, 0.0]\n", "`$.adp.lam[2]`"),  # zero gain
        ("[adp]\nbeta = [1.0, -5.0, 1.0]\n", "`$.adp.beta[1]`"),  # negative gain
        ("[adp]\nrho = 0.0\n", "`$.adp.rho`"),
        ("[adp]\nk1 = -0.1\n", "`$.adp.k1`"),
        ("[bc]\nxi2 = 0\n", "`$.bc.xi2`"),
        ("[adp]\nR = [2.0, 2.0, 2.0]\n", "`$.adp.R`"),  # the paper's "2 I_3" misprint
        ("[adp]\nGamma = [2.0, 2.0, 2.0, 2.0, 2.0, 1e13]\n", "`$.adp.Gamma[5]`"),  # too large
        ('[adp]\ncube = "cubic"\n', "`$.adp.cube`"),
        ('[adp]\nrho = "ten"\n', "`$.adp.rho`"),
        ("adp = 3\n", "`$.adp`"),
    ],
)
def test_bad_values_name_the_field_path(toml, path):
    with pytest.raises(ParamsError) as e:
        apply_params(get_scenario("paper-sim"), toml)
    assert path in str(e.value)


def test_misspelt_field_names_the_field():
    with pytest.raises(ParamsError, match="lamda"):
        apply_params(get_scenario("paper-sim"), "[adp]\nlamda = [1.0, 1.0, 1.0]\n")
    with pytest.raises(ParamsError, match="adpp"):
        apply_params(get_scenario("paper-sim"), "[adpp]\nlam = [1.0, 1.0, 1.0]\n")


@pytest.mark.parametrize(
    "toml, words",
    [
        ("[adp]\np = 18\n", ["odd", "p=18"]),  # p even
        ("[adp]\nq = 20\n", ["odd", "q=20"]),
        ("[adp]\np = 19\n", ["smaller", "p=19"]),  # p == q
        ("[adp]\np = 21\n", ["smaller", "p=21"]),  # p > q
        ("[adp]\np = 0\n", ["`$.adp.p`"]),
    ],
)
def test_p_and_q_cross_checks(toml, words):
    with pytest.raises(ParamsError) as e:
        apply_params(get_scenario("paper-exp"), toml)
    msg = str(e.value)
    assert "`$.adp" in msg
    for w in words:
        assert w in msg


@pytest.mark.parametrize(
    "toml", ["[adp\nlam = 1\n", "adp = [\n", "[adp]\nlam = [1.0, 1.0,, 1.0]\n", "= 3\n"]
)
def test_bad_toml_is_a_params_error(toml):
    with pytest.raises(ParamsError, match="not valid TOML"):
        apply_params(get_scenario("paper-sim"), toml)


def test_params_error_is_a_value_error_and_nothing_is_half_applied():
    base = get_scenario("paper-sim")
    with pytest.raises(ValueError):
        apply_params(base, "[adp]\nrho = 3.0\n[bc]\nxi1 = -1\n")
    assert base.adp.rho == 10.0


def test_gain_structs_are_frozen_and_forbid_unknown_fields():
    g = ADPGains()
    with pytest.raises(AttributeError):
        g.rho = 1.0  # type: ignore[misc]
    with pytest.raises(msgspec.ValidationError):
        msgspec.convert({"xi1": 1.0, "xi9": 2.0}, BCGains)
    with pytest.raises(msgspec.ValidationError):
        msgspec.convert({"W0": [0, 0, 0, 0, 0, float("nan")]}, ADPGains)
