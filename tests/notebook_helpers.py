"""Shared helpers of the notebook tests: pairing check, execution, and output access."""

from __future__ import annotations

from pathlib import Path

import pytest

NB_DIR = Path(__file__).resolve().parents[1] / "notebooks"
TIMEOUT_S = 600


def _cells(nb):
    return [(c.cell_type, c.source.strip()) for c in nb.cells]


def assert_paired(stem: str) -> None:
    """notebooks/<stem>.ipynb and its jupytext twin <stem>.py (percent format) hold the same cells."""
    jupytext = pytest.importorskip("jupytext")
    ipynb, paired = NB_DIR / f"{stem}.ipynb", NB_DIR / f"{stem}.py"
    assert _cells(jupytext.read(ipynb)) == _cells(jupytext.read(paired)), (
        f"notebooks/{stem}.{{ipynb,py}} differ: run `jupytext --sync notebooks/{stem}.py`"
    )


def execute(stem: str, cwd: Path):
    """Run notebooks/<stem>.ipynb top to bottom in ``cwd``; fail on any error output."""
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(NB_DIR / f"{stem}.ipynb", as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=TIMEOUT_S, kernel_name="python3", resources={"metadata": {"path": str(cwd)}}
    )
    client.execute()
    assert not [o for o in outputs(nb) if o.get("output_type") == "error"]
    return nb


def outputs(nb):
    return [o for c in nb.cells for o in c.get("outputs", [])]


def images(nb):
    return [o for o in outputs(nb) if "image/png" in o.get("data", {})]
