"""The bound-check notebook runs from top to bottom in its fast mode, reaches the verdicts it
states, and its .ipynb and its jupytext twin (.py, percent format) hold the same cells."""

from __future__ import annotations

import json

import pytest

from tests.notebook_helpers import NB_DIR, assert_paired, execute, images

IPYNB = NB_DIR / "bound_check.ipynb"


def test_ipynb_and_py_are_in_sync():
    assert_paired("bound_check")


def _summary(nb) -> dict:
    for cell in nb.cells:
        for out in cell.get("outputs", []):
            text = out.get("text", "")
            if out.get("output_type") == "stream" and text.lstrip().startswith('{\n "fast"'):
                return json.loads(text)
    raise AssertionError("the summary cell printed no JSON")


def _check_verdicts(s: dict) -> None:
    # 1. with Condition 3 fitted freely, no convention gives a bound for the paper's gains
    assert s["bound_with_fitted_free"] == {"paper": None, "typofix": None, "sound": None}
    assert s["fitted_free"]["L1"] > 50  # λ_min(K)/2 = 50
    # 2. with L1 = L2 = 0.1 held, every convention's bound holds on every sample
    assert all(v is not None for v in s["bound_held_no_disturbance_mm"].values())
    assert s["mc_violations"] == {"paper": 0, "typofix": 0, "sound": 0}
    # 3. the printed γ exceeds the slow sliding pole, the sound one does not; the simulated
    #    transient decays at the pole
    pole = s["slow_pole_rate"]
    assert pole == pytest.approx(1.0358, abs=1e-3)
    assert s["gamma_held"]["paper"] > pole and s["gamma_held"]["typofix"] > pole
    assert 0 < s["gamma_held"]["sound"] < pole
    assert s["simulated_rate"] == pytest.approx(pole, rel=0.1)
    # 4. V_S stays below its bound
    assert s["V_S_max_ratio_to_bound_after_0.5s"] < 1
    assert s["V_S_decay_fraction_failed"] == 0.0


def test_saved_outputs_state_the_verdicts():
    nbformat = pytest.importorskip("nbformat")
    s = _summary(nbformat.read(IPYNB, as_version=4))
    assert s["fast"] is False  # the saved outputs are the full run
    _check_verdicts(s)


@pytest.mark.slow  # a fresh kernel and the quick settings: about a minute
def test_notebook_runs(tmp_path, monkeypatch):
    monkeypatch.setenv("SMRLC_NOTEBOOK_FAST", "1")
    nb = execute("bound_check", NB_DIR)
    s = _summary(nb)
    assert s["fast"] is True
    _check_verdicts(s)
    assert len(images(nb)) == 3
