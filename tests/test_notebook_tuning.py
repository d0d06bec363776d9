"""The tuning notebook runs from top to bottom on the small budget, and its .ipynb and its
jupytext twin (.py, percent format) hold the same cells."""

from __future__ import annotations

from pathlib import Path

import pytest

NB_DIR = Path(__file__).resolve().parents[1] / "notebooks"
IPYNB = NB_DIR / "tuning.ipynb"
PAIRED = NB_DIR / "tuning.py"
TIMEOUT_S = 600


def _cells(nb):
    return [(c.cell_type, c.source.strip()) for c in nb.cells]


def test_ipynb_and_py_are_in_sync():
    jupytext = pytest.importorskip("jupytext")
    assert _cells(jupytext.read(IPYNB)) == _cells(jupytext.read(PAIRED)), (
        "notebooks/tuning.{ipynb,py} differ: run `jupytext --sync notebooks/tuning.py`"
    )


def test_notebook_runs_on_the_small_budget(tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("SMRLC_NOTEBOOK_BUDGET", "small")
    nb = nbformat.read(IPYNB, as_version=4)
    client = nbclient.NotebookClient(
        nb,
        timeout=TIMEOUT_S,
        kernel_name="python3",
        resources={"metadata": {"path": str(tmp_path)}},
    )
    client.execute()
    errors = [o for c in nb.cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
    text = "".join(
        o.get("text", "")
        for c in nb.cells
        for o in c.get("outputs", [])
        if o.get("name") == "stdout"
    )
    assert "held-out loss" in text and "bound: paper's gains" in text
    images = [o for c in nb.cells for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
    assert len(images) >= 2
