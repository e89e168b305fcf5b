"""The reproduce command: shape of its JSON, and one-line errors with exit code 2."""

import json
import subprocess
import sys

import pytest

from adp_service.cli import main


def run(*args):
    return subprocess.run(
        [sys.executable, "-m", "adp_service.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.parametrize(
    "args, needle",
    [
        (["reproduce", "--scenario", "paper-moon"], "unknown scenario"),
        (["reproduce", "--scenario", "paper-sim", "--mode", "discrete"], "unknown mode"),
        (["reproduce", "--scenario", "paper-sim", "--rate", "-5"], "--rate"),
        (
            ["reproduce", "--scenario", "paper-sim", "--json", "/nonexistent-dir/x.json"],
            "does not exist",
        ),
        (["reproduce", "--scenario", "paper-sim", "--out", "/proc/forbidden"], "cannot create"),
        (
            ["reproduce", "--scenario", "paper-sim", "--params", "/nonexistent.toml"],
            "cannot read params",
        ),
        (["reproduce"], "--scenario"),
        (["--config", "/nonexistent.toml"], "not found"),
        (["--bogus"], "unrecognized"),
    ],
)
def test_errors_are_one_line_exit_2(args, needle):
    r = run(*args)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("adp-service: error:") and needle in lines[0], (
        r.stderr
    )
    assert "Traceback" not in r.stderr


def test_bad_params_file_names_the_field(tmp_path, capsys):
    p = tmp_path / "g.toml"
    p.write_text("[adp]\nmu = [1.0, 0.0, 1.0]\n")
    assert main(["reproduce", "--scenario", "paper-sim", "--params", str(p), "--no-plots"]) == 2
    err = capsys.readouterr().err
    assert "$.adp.mu[1]" in err


def test_sampled_reproduction_json_shape(tmp_path, capsys):
    out = tmp_path / "r.json"
    rc = main(
        [
            "reproduce",
            "--scenario",
            "paper-exp",
            "--mode",
            "sampled",
            "--saturate",
            "--json",
            str(out),
            "--no-plots",
        ]
    )
    assert rc == 0
    d = json.loads(out.read_text())
    assert d["scenario"] == "paper-exp" and d["mode"] == "sampled"
    assert set(d["controllers"]) == {"bc", "adp_uub", "adp_fxt"}
    for name, c in d["controllers"].items():
        assert len(c["Jc"]) == 2 and len(c["Je"]) == 2
        assert c["settle_s"] is None or c["settle_s"] >= 0
        assert c["peak_v"] <= 0.7 + 1e-9  # saturated to the base's limit
        assert len(c["W_final"]) == (0 if name == "bc" else 6)
    text = capsys.readouterr().out
    assert "ADP-FxT" in text and "E2" in text  # table and claims printed


def test_params_change_the_result(tmp_path):
    base, tuned = tmp_path / "a.json", tmp_path / "b.json"
    g = tmp_path / "g.toml"
    g.write_text("[bc]\nxi1 = 0.5\nxi2 = 0.5\nxi3 = 0.5\n")
    for out, extra in ((base, []), (tuned, ["--params", str(g)])):
        argv = ["reproduce", "--scenario", "paper-exp", "--mode", "sampled", "--json", str(out)]
        assert main([*argv, "--no-plots", *extra]) == 0
    a, b = (json.loads(p.read_text())["controllers"]["bc"] for p in (base, tuned))
    assert a["Je"][0] != b["Je"][0]
    # ADP gains untouched by a [bc]-only file
    assert (
        json.loads(base.read_text())["controllers"]["adp_uub"]["Je"]
        == json.loads(tuned.read_text())["controllers"]["adp_uub"]["Je"]
    )
