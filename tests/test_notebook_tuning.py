"""The tuning notebook runs from top to bottom on the small budget, and its .ipynb and its
jupytext twin (.py, percent format) hold the same cells."""

from __future__ import annotations

import pytest

from tests.notebook_helpers import assert_paired, execute, images, outputs


def test_ipynb_and_py_are_in_sync():
    assert_paired("tuning")


@pytest.mark.slow  # a fresh kernel and the quick settings: about a minute
def test_notebook_runs_on_the_small_budget(tmp_path, monkeypatch):
    monkeypatch.setenv("SMRLC_NOTEBOOK_BUDGET", "small")
    nb = execute("tuning", tmp_path)
    text = "".join(o.get("text", "") for o in outputs(nb) if o.get("name") == "stdout")
    assert "held-out loss" in text and "bound: paper's gains" in text
    assert len(images(nb)) >= 2
