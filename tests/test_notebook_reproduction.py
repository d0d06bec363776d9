"""The paper-reproduction notebook runs from top to bottom (with 2 periods), and its .ipynb and
its jupytext twin (.py, percent format) hold the same cells."""

from __future__ import annotations

import json

import pytest

from tests.notebook_helpers import assert_paired, execute, images

PERIODS = 2


def test_ipynb_and_py_are_in_sync():
    assert_paired("paper_reproduction")


@pytest.mark.slow  # a fresh kernel and the quick settings: about a minute
def test_notebook_runs(tmp_path, monkeypatch):
    out = tmp_path / "reproduction"
    monkeypatch.setenv("SMRLC_NOTEBOOK_PERIODS", str(PERIODS))
    monkeypatch.setenv("SMRLC_NOTEBOOK_OUT", str(out))
    nb = execute("paper_reproduction", tmp_path)
    claims = json.loads((out / "claims.json").read_text())
    assert len(claims) == 10
    assert len(images(nb)) >= 10  # the trajectories and the nine figures of the reproduction
