"""``smrlc bound``: JSON fields, given vs fitted inputs, and bad input (exit 2, clear message)."""

from __future__ import annotations

import json
import subprocess
import sys

import jax
import numpy as np
import pytest

from smrlc_jax import config, theorem
from smrlc_jax.cli import main
from smrlc_jax.gains import Gains

pytest.importorskip("scipy")

FIT = ["--times", "60", "--samples", "4"]  # a small fit: 240 states
EXAMPLE_INPUTS = ["--L0", "2", "--L1", "0.1", "--L2", "0.1", "--lambda-max-M", "5"]
KEYS = {
    "convention", "R", "R_positive_definite", "sigma_d", "sigma_tau", "sigma_beta", "gamma",
    "epsilon", "ultimate_bound", "inputs", "sigma_s", "fitted", "fit", "note",
}  # fmt: skip
SLOW_POLE = 1.0357599


def _json(capsys, *argv) -> dict:
    assert main(["bound", "--json", *argv]) == 0
    return json.loads(capsys.readouterr().out)


def _bound(convention, L0, L1, L2, lam, **gains):
    cfg = config.load(None)
    g = cfg.gains._replace(**{k: np.asarray(v, np.float64) for k, v in gains.items()})
    with jax.enable_x64(True):
        g64 = Gains(*(np.asarray(x, np.float64) for x in g))
        return theorem.bound_report(
            theorem.bound(g64, theorem.BoundInputs(L0, L1, L2, lam), convention)
        )


@pytest.mark.parametrize("convention", ["sound", "paper"])
def test_json_fitted_default_config_gives_no_bound(capsys, convention):
    rep = _json(capsys, "--convention", convention, *FIT)
    assert KEYS <= set(rep)
    assert rep["convention"] == convention
    assert np.asarray(rep["R"]).shape == (3, 3)
    assert rep["R_positive_definite"] is False
    assert rep["gamma"] == 0 and rep["ultimate_bound"] is None
    assert rep["fitted"] == ["L0", "L1", "L2", "lambda_max_M"]
    for k in ("L0", "L1", "L2", "lambda_max_M"):
        assert rep["inputs"][k]["source"] == "fitted" and rep["inputs"][k]["value"] >= 0
    assert rep["inputs"]["lambda_max_M"]["value"] == pytest.approx(7.0)  # M3 + M4
    for k in ("Lambda", "Gamma", "K", "Q"):
        assert rep["inputs"][k]["source"] == "config"
    assert rep["inputs"]["K"]["value"] == [100.0, 350.0, 380.0]
    assert rep["fit"]["n_samples"] == 240 and rep["fit"]["method"] == "lp"
    assert rep["R"][0][0] < 0  # λ_min(K)/2 − L1: no bound (docs/theory.md §5.3)
    assert ("c" in rep and "rho" in rep) == (convention == "sound")


def test_human_output_says_fitted_and_no_bound(capsys):
    assert main(["bound", *FIT]) == 0
    out = capsys.readouterr().out
    assert "L0, L1, L2 fitted" in out and "fitted: L0, L1, L2, lambda_max_M" in out
    assert "L0 = " in out and " N·m|N," in out and "λ_max(M) fitted (over the trajectory)" in out
    assert "The theorem gives no bound for these gains" in out


@pytest.mark.parametrize("convention", ["sound", "typofix", "paper"])
def test_given_inputs_match_the_theorem_module(capsys, convention):
    rep = _json(capsys, "--convention", convention, *EXAMPLE_INPUTS)
    ref = _bound(convention, 2.0, 0.1, 0.1, 5.0)
    assert rep["fit"] is None and rep["fitted"] == [] and rep["box_check"] is None
    for k in ("L0", "L1", "L2", "lambda_max_M"):
        assert rep["inputs"][k]["source"] == "given"
    assert rep["inputs"]["sigma_s"]["source"] == "optimised"
    assert rep["R_positive_definite"] is True
    for k in ("gamma", "epsilon", "ultimate_bound", "sigma_s", "sigma_d", "sigma_tau"):
        assert rep[k] == pytest.approx(ref[k], rel=1e-12)
    np.testing.assert_allclose(rep["R"], ref["R"], rtol=1e-12)
    if convention == "sound":
        assert rep["ultimate_bound"] == pytest.approx(3.1e-3, rel=0.1)  # docs/theory.md §5.3
        assert 0 < rep["gamma"] < SLOW_POLE
        assert {"c", "rho"} <= set(rep) and rep["inputs"]["c"]["source"] == "optimised"
    else:
        assert rep["gamma"] > SLOW_POLE  # the printed rate is impossible
        assert "c" not in rep


def test_sigma_s_and_gains_given(capsys):
    rep = _json(capsys, *EXAMPLE_INPUTS, "--sigma-s", "100", "--K", "200", "--Q", "1,2,3")
    assert rep["sigma_s"] == 100 and rep["inputs"]["sigma_s"]["source"] == "given"
    assert rep["inputs"]["K"] == {"value": [200.0, 200.0, 200.0], "source": "given"}
    assert rep["inputs"]["Q"] == {"value": [1.0, 2.0, 3.0], "source": "given"}
    assert rep["epsilon"] == pytest.approx((2 - 1) ** 2 / (2 * 200))  # max(0, L0 − q_m)²/2k_m


def test_lambda_and_gamma_change_the_fit_K_does_not(capsys):
    base = _json(capsys, *FIT)
    stiff = _json(capsys, *FIT, "--K", "800,2800,3040")
    soft = _json(capsys, *FIT, "--lambda", "10", "--gamma", "10")
    L = lambda r: [r["inputs"][k]["value"] for k in ("L0", "L1", "L2")]
    assert L(stiff) == pytest.approx(L(base), rel=1e-12)  # K does not enter d
    assert L(soft) != pytest.approx(L(base), rel=1e-3)  # Λ and Γ do
    assert soft["inputs"]["Lambda"] == {"value": [10.0, 10.0, 10.0], "source": "given"}
    assert soft["slow_pole"] == pytest.approx([-1.1270166537925832] * 3)


def test_partly_given_L_fits_the_rest(capsys):
    rep = _json(capsys, *FIT, "--L1", "0.1", "--L2", "0.1")
    assert rep["inputs"]["L1"] == {
        "value": 0.1, "source": "given", "detail": "option", "unit": "N·m s/rad|N s/m"
    }  # fmt: skip
    assert rep["inputs"]["L0"]["source"] == "fitted"
    assert rep["fitted"] == ["L0", "lambda_max_M"]
    assert rep["inputs"]["L0"]["value"] > 10  # the whole ‖d‖ on the box, about 28 N
    assert rep["R_positive_definite"] is True and rep["ultimate_bound"] > 0
    assert rep["box_check"]["bound_inside_box"] is False  # tens of mm against a 5 mm box


def test_large_K_gives_a_bound_from_the_fit(capsys):
    rep = _json(capsys, *FIT, "--K", "16000")
    assert rep["R_positive_definite"] is True
    assert 0 < rep["gamma"] < SLOW_POLE and rep["ultimate_bound"] > 0
    assert rep["box_check"]["bound_inside_box"] == (rep["ultimate_bound"] <= 5e-3)


def test_boundary_layer_offset_enters_epsilon(capsys, tmp_path):
    text = config.DEFAULT_CONFIG.read_text().replace('reaching = "sign"', 'reaching = "boundary"')
    path = tmp_path / "boundary.toml"
    path.write_text(text)
    sign = _json(capsys, *EXAMPLE_INPUTS, "--convention", "typofix")
    layer = _json(capsys, *EXAMPLE_INPUTS, "--convention", "typofix", "--config", str(path))
    assert layer["inputs"]["layer_offset"]["value"] == pytest.approx(0.03)  # Σ q_i δ_i
    assert layer["epsilon"] == pytest.approx(sign["epsilon"] + 0.03)
    assert layer["inputs"]["delta"]["value"] == [0.01, 0.01, 0.01]


def test_config_bound_table_is_used_with_its_sources(capsys, tmp_path):
    """A config's [bound] table (as smrlc tune writes into tuned.toml) gives the constants with
    the sources it records; options win over it and --refit fits instead."""
    table = (
        "\n[bound]\nL0 = 2.0\nL1 = 0.1\nL2 = 0.1\nlambda_max_M = 5.0\n"
        '[bound.source]\nL0 = "illustrative"\nL1 = "illustrative"\nL2 = "given"\n'
        'lambda_max_M = "fitted"\n'
    )
    path = tmp_path / "with_bound.toml"
    path.write_text(config.DEFAULT_CONFIG.read_text() + table)
    by_options = _json(capsys, *EXAMPLE_INPUTS)
    rep = _json(capsys, "--config", str(path))
    assert rep["ultimate_bound"] == by_options["ultimate_bound"] and rep["fit"] is None
    sources = {k: rep["inputs"][k]["source"] for k in ("L0", "L1", "L2", "lambda_max_M")}
    assert sources == {"L0": "illustrative", "L1": "illustrative", "L2": "given",
                       "lambda_max_M": "fitted"}  # fmt: skip
    over = _json(capsys, "--config", str(path), "--L0", "3")
    assert over["inputs"]["L0"] == {"value": 3.0, "source": "given", "detail": "option",
                                    "unit": "N·m|N"}  # fmt: skip
    assert over["inputs"]["L1"]["source"] == "illustrative"
    refit = _json(capsys, "--config", str(path), "--refit", *FIT)
    assert refit["fitted"] == ["L0", "L1", "L2", "lambda_max_M"]
    bad = tmp_path / "bad_bound.toml"
    for source, message in (
        ('"guessed"', "[bound].source = 'guessed'; allowed"),
        ('{L0 = "guessed"}', "[bound].source.L0 = 'guessed'; allowed"),
    ):
        bad.write_text(
            config.DEFAULT_CONFIG.read_text() + f"\n[bound]\nL0 = 2.0\nsource = {source}\n"
        )
        assert main(["bound", "--config", str(bad)]) == 2
        assert message in capsys.readouterr().err


BAD = [
    (["--K=-100,350,380"], "--K"),
    (["--K", "0,350,380"], "--K"),
    (["--lambda", "30,30"], "--lambda has 2 entries"),
    (["--gamma", "30,30,30,30"], "--gamma has 4 entries"),
    (["--Q", "1,,1"], "--Q"),
    (["--K", "a,b,c"], "not a number"),
    (["--L0", "-1"], "--L0"),
    (["--L1", "-0.5"], "--L1"),
    (["--L2", "nan"], "--L2"),
    (["--lambda-max-M", "0"], "--lambda-max-M"),
    (["--sigma-s", "-2"], "--sigma-s"),
    (["--box-e", "1e-3,1e-3"], "--box-e has 2 entries"),
    (["--samples", "0"], "--samples"),
    (["--config", "/nonexistent.toml"], "does not exist"),
]


@pytest.mark.parametrize("argv,message", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_exits_2_with_a_clear_message(capsys, argv, message):
    assert main(["bound", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("smrlc bound: error:") and message in err
    assert len(err.strip().splitlines()) == 1


def test_option_like_value_is_an_argparse_error(capsys):
    with pytest.raises(SystemExit) as info:
        main(["bound", "--K", "-100,350,380"])  # write --K=-100,... for a leading '-'
    assert info.value.code == 2
    assert "--K" in capsys.readouterr().err


@pytest.mark.slow  # two fresh interpreters (~7 s of CPU); the command runs in-process above
def test_console_script_exit_codes():
    cmd = [sys.executable, "-m", "smrlc_jax", "bound"]
    ok = subprocess.run([*cmd, *EXAMPLE_INPUTS, "--json"], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["ultimate_bound"] == pytest.approx(3.1e-3, rel=0.1)
    bad = subprocess.run([*cmd, "--L1", "-1"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--L1 = '-1' must be ≥ 0" in bad.stderr
