"""The paper-reproduction notebook runs from top to bottom (with 2 periods), and its .ipynb and
its jupytext twin (.py, percent format) hold the same cells."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

NB_DIR = Path(__file__).resolve().parents[1] / "notebooks"
IPYNB = NB_DIR / "paper_reproduction.ipynb"
PAIRED = NB_DIR / "paper_reproduction.py"
PERIODS = 2
TIMEOUT_S = 600


def _cells(nb):
    return [(c.cell_type, c.source.strip()) for c in nb.cells]


def test_ipynb_and_py_are_in_sync():
    jupytext = pytest.importorskip("jupytext")
    assert _cells(jupytext.read(IPYNB)) == _cells(jupytext.read(PAIRED)), (
        "notebooks/paper_reproduction.{ipynb,py} differ: run "
        "`jupytext --sync notebooks/paper_reproduction.py`"
    )


def test_notebook_runs(tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    out = tmp_path / "reproduction"
    monkeypatch.setenv("SMRLC_NOTEBOOK_PERIODS", str(PERIODS))
    monkeypatch.setenv("SMRLC_NOTEBOOK_OUT", str(out))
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
    claims = json.loads((out / "claims.json").read_text())
    assert len(claims) == 10
    images = [o for c in nb.cells for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
    assert len(images) >= 10  # the trajectories and the nine figures of the reproduction
