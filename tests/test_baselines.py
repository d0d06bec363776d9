"""The tune's baselines (smrlc_jax.baselines): the method list is validated before any compute,
a missing package names the extra to install, every method stays within its budget of forward
passes (counted at the loss call, not from its own history), starts from θ0, and the same seed
gives the same candidates; the comparison figure and table are written. The budget and seed
tests replace the training loss by a cheap function of the gains (no simulation); the end to
end `smrlc tune` with all three methods, on the real loss, is slow."""

from __future__ import annotations

import importlib.util
import json
import math

import numpy as np
import pytest

from smrlc_jax import baselines, tune
from smrlc_jax.cli import main
from smrlc_jax.validate import ConfigError
from tests.conftest import small_config
from tests.test_tune import _tiny_tuning

pytest.importorskip("cma", reason="CMA-ES baseline needs cma: pip install 'smrlc-jax[baselines]'")
pytest.importorskip("optuna", reason="BO baseline needs optuna: pip install 'smrlc-jax[baselines]'")

BUDGET = 14  # θ0, one generation of CMA-ES (12 for 15 entries of θ) and a cut one of 1


@pytest.fixture(scope="module")
def problem():
    """What the searches read of a tune.Problem (θ0, the parametrisation, the experiment they
    pass to the loss), over the conftest's gains: Λ, Γ, K, Q, K_L free (15 entries of θ)."""
    from types import SimpleNamespace

    gains = small_config().gains
    param = tune.make_parametrization(
        gains, ["Lambda", "Gamma", "K", "Q", "K_L"], boxes={"K": [5.0, 5000.0]}
    )
    return SimpleNamespace(
        gains=gains,
        param=param,
        theta0=lambda: param.to_theta(gains, "float32"),
        train_exp=SimpleNamespace(periods=2),
        eval_exp=lambda periods=None: ("exp", periods),
    )


@pytest.fixture
def counted(monkeypatch):
    """The training loss replaced by a cheap one of the gains (no simulation), counting the
    calls where they are made: Σ (log g − log 2·g0)², +inf where any K > 4·K0 (a diverged
    candidate, never the best)."""
    calls = []
    g0 = small_config().gains

    def loss(problem, exp, gains):
        assert exp == ("exp", 2)  # the training horizon, as the random search uses
        calls.append(1)
        if np.any(np.asarray(gains.K) > 4 * np.asarray(g0.K)):
            return math.inf
        return float(sum(np.sum((np.log(np.asarray(getattr(gains, k)) / (2 * np.asarray(
            getattr(g0, k))))) ** 2) for k in ("Lambda", "Gamma", "K", "Q", "K_L")))  # fmt: skip

    monkeypatch.setattr(tune, "_training_loss_call", loss)
    return calls


@pytest.mark.parametrize(
    "value,match",
    [
        ("cmaes", "must be a list of names from ['random', 'cmaes', 'bo']"),
        (["random", "nelder"], "unknown ['nelder']; allowed: ['random', 'cmaes', 'bo']"),
        (["bo", "bo"], "lists ['bo'] twice"),
        ([1], "must be a list of names"),
    ],
)
def test_method_list_is_validated(value, match):
    with pytest.raises(ConfigError, match=match.replace("[", r"\[").replace("]", r"\]")):
        baselines.check_methods(value)


def test_methods_default_and_conflict(tmp_path):
    from smrlc_jax import cli_tune

    cfg, _ = _tiny_tuning(tmp_path)
    assert cli_tune.read_setup(cfg).methods == ("random",)
    cfg, _ = _tiny_tuning(tmp_path, baseline={"random_search": False})
    assert cli_tune.read_setup(cfg).methods == ()
    cfg, _ = _tiny_tuning(tmp_path, baseline={"methods": ["cmaes", "bo"]})
    assert cli_tune.read_setup(cfg).methods == ("cmaes", "bo")
    cfg, _ = _tiny_tuning(tmp_path, baseline={"random_search": False, "methods": ["random"]})
    with pytest.raises(ConfigError, match="lists 'random' but random_search = false"):
        cli_tune.read_setup(cfg)


def test_missing_package_names_the_extra(tmp_path, capsys, monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "cma" else real(name, *a)
    )
    with pytest.raises(ConfigError, match=r"'cmaes' needs the package cma, which is not"):
        baselines.require(["random", "cmaes", "bo"])
    baselines.require(["random", "bo"])  # optuna is there
    cfg, _ = _tiny_tuning(tmp_path, baseline={"methods": ["random", "cmaes"]})
    rc = main(["tune", "--config", str(cfg), "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "pip install 'smrlc-jax[baselines]'" in err, err
    assert not (tmp_path / "o").exists()  # refused before any compute or output


@pytest.mark.parametrize("method", ["random", "cmaes", "bo"])
def test_each_method_keeps_to_its_budget_and_its_seed(problem, counted, method):
    run = lambda seed, n=BUDGET: baselines.search(
        method, problem, evaluations=n, radius=0.5, seed=seed
    )
    a = run(3)
    assert len(counted) == len(a.history) <= BUDGET
    if method != "cmaes":  # CMA-ES may stop early on its own criteria, never late
        assert len(a.history) == BUDGET
    assert a.history[0]["loss"] == pytest.approx(5 * 3 * math.log(2) ** 2)  # θ0 first
    losses = [math.inf if h["loss"] is None else h["loss"] for h in a.history]
    assert a.loss == min(losses) <= losses[0] and math.isfinite(a.loss)
    assert [h["best"] for h in a.history] == list(np.minimum.accumulate(losses))
    b = run(3)
    assert [h["loss"] for h in b.history] == [h["loss"] for h in a.history]
    for k in tune.GAIN_NAMES:
        np.testing.assert_array_equal(getattr(a.gains, k), getattr(b.gains, k), err_msg=k)
    c = run(4, 3)
    assert len(c.history) == 3
    assert [h["loss"] for h in c.history][1:] != [h["loss"] for h in a.history][1:3]
    assert np.all(np.asarray(a.gains.K) <= 4 * np.asarray(small_config().gains.K))


def test_seeds_are_drawn_from_the_run_seed():
    s = {m: baselines.method_seed(7, m) for m in baselines.METHODS}
    assert len(set(s.values())) == 3 and all(1 <= v < 2**31 - 1 for v in s.values())
    assert s == {m: baselines.method_seed(7, m) for m in baselines.METHODS}
    assert baselines.method_seed(8, "bo") != s["bo"]


def test_comparison_figure_record_and_table_from_given_histories(tmp_path):
    """The figure, summary.json's record and the printed table from made-up histories (no
    simulation): every method appears with its compute and its losses."""
    from types import SimpleNamespace

    from smrlc_jax import cli_tune

    cfg, _ = _tiny_tuning(tmp_path, baseline={"methods": ["random", "cmaes", "bo"]})
    setup = cli_tune.read_setup(cfg)
    res = SimpleNamespace(
        steps=3,
        history=[
            {"step": i, "accepted": True, "loss": 3.0 - i, "user_law_loss": None} for i in range(3)
        ],  # fmt: skip
    )
    res.history[-1]["user_law_loss"] = 1.5
    gains = tune.Gains(*([np.ones(3)] * len(tune.GAIN_NAMES)))
    hist = lambda ls: [{"loss": v, "best": min(ls[: i + 1])} for i, v in enumerate(ls)]
    searches = {
        "random": tune.SearchResult(gains, 2.0, hist([3.0, 2.0, 2.5, 2.2]), 0.1),
        "cmaes": tune.SearchResult(gains, 1.8, hist([3.0, 2.4, 1.8, 1.9]), 0.1),
        "bo": tune.SearchResult(gains, 1.2, hist([3.0, 1.2, 2.0, 2.1]), 0.1),
    }
    evs = {
        b: {"after": {"loss": 1.0 + d}, "random_search": {"loss": 2.0 + d},
            "cmaes": {"loss": 1.8 + d}, "bo": {"loss": 1.2 + d}}
        for b, d in (("train", 0.0), ("heldout", 0.1))
    }  # fmt: skip
    rec = cli_tune._baselines_record(setup, res, evs, searches, 4.0, 12)
    assert rec["gradient"]["compute_forward_passes"] == 3 * 4.0 + 1  # + its selection pass
    assert rec["budget_forward_passes"] == 12
    assert set(rec["versions"]) == {"cma", "optuna"}
    assert [rec[m]["heldout_loss"] for m in ("random", "cmaes", "bo")] == pytest.approx(
        [2.1, 1.9, 1.3]
    )
    assert rec["cmaes"]["generator_seed"] == baselines.method_seed(setup.baseline_seed, "cmaes")
    text = cli_tune.format_baselines(rec)
    for name, line in zip(
        ("gradient", "random search", "CMA-ES", "BO (TPE)"), text.splitlines()[2:], strict=True
    ):
        assert line.split()[0] == name.split()[0], text
    assert text.splitlines()[-1].split()[-3:] == ["4", "1.2", "1.3"]
    path = cli_tune._search_plot(tmp_path, setup, res, searches, 4.0, "surrogate", True)
    assert path.name == "baselines.png" and path.stat().st_size > 0
    one = cli_tune._search_plot(
        tmp_path, setup, res, {"random": searches["random"]}, 4.0, "x", False
    )
    assert one.name == "random_search.png" and one.stat().st_size > 0


@pytest.mark.slow
def test_tune_with_all_three_baselines_writes_summary_figure_and_table(tmp_path, capsys):
    cfg, _ = _tiny_tuning(tmp_path, baseline={"methods": ["random", "cmaes", "bo"]}, steps=3)
    out = tmp_path / "out"
    assert main(["tune", "--config", str(cfg), "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    s = json.loads((out / "summary.json").read_text())
    rec = s["baselines"]
    budget = rec["budget_forward_passes"]
    assert budget == 3 and rec["budget"] == "evaluations"
    assert rec["gradient"]["compute_forward_passes"] == pytest.approx(
        3 * s["gradient_cost_multiple"] + rec["gradient"]["selection_forward_passes"]
    )
    for m, tag in (("random", "random_search"), ("cmaes", "cmaes"), ("bo", "bo")):
        r = rec[m]
        assert r["compute_forward_passes"] == r["evaluations"] <= budget
        assert r["heldout_loss"] == s["evaluations"]["heldout"][tag]["loss"]
        assert math.isfinite(r["training_loss"]) and math.isfinite(r["best_search_loss"])
        hist = json.loads((out / f"{m}_search.json").read_text())
        assert len(hist) == r["evaluations"]
        assert min(h["loss"] for h in hist if h["loss"] is not None) == r["best_search_loss"]
        assert f"{cli_label(m)}" in printed
    assert s["baseline"]["evaluations"] == budget  # the random search's record as before
    assert (out / "baselines.png").stat().st_size > 0
    assert not (out / "random_search.png").exists()
    assert "baselines at equal compute" in printed


def cli_label(method):
    from smrlc_jax.cli_tune import LABELS, SEARCH_TAGS

    return LABELS[SEARCH_TAGS[method]]
