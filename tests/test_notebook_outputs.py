"""The notebooks are stored executed: each .ipynb holds the outputs of a top-to-bottom run of
its current jupytext source (notebooks/execute.py --check), with the figures and the texts its
cells make. Re-executing them (quick settings) is the slow suite's (tests/test_notebook_*.py)."""

from __future__ import annotations

import importlib.util

import pytest

from tests.notebook_helpers import NB_DIR, images, outputs

nbformat = pytest.importorskip("nbformat")
pytest.importorskip("jupytext")

_spec = importlib.util.spec_from_file_location("nb_execute", NB_DIR / "execute.py")
nb_execute = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(nb_execute)


@pytest.mark.parametrize("stem", nb_execute.STEMS)
def test_stored_outputs_are_from_the_current_source(stem):
    assert nb_execute.problems(stem) == [], (
        f"notebooks/{stem}.ipynb is stale: python notebooks/execute.py {stem}"
    )


def _stored(stem):
    return nbformat.read(NB_DIR / f"{stem}.ipynb", as_version=4)


def _stdout(nb) -> str:
    return "".join(o.get("text", "") for o in outputs(nb) if o.get("name") == "stdout")


def test_stored_reproduction_is_the_full_run():
    nb = _stored("paper_reproduction")
    assert "10 periods; results in results/notebook_reproduction" in _stdout(nb)
    assert len(images(nb)) >= 10  # the trajectories and the nine figures of the reproduction
    tables = [o for o in outputs(nb) if "text/markdown" in o.get("data", {})]
    assert any("|" in o["data"]["text/markdown"] for o in tables)  # the claims table


def test_stored_tuning_is_the_full_budget():
    nb = _stored("tuning")
    text = _stdout(nb)
    assert "budget 'full'" in text
    assert "held-out loss" in text and "bound: paper's gains" in text
    assert len(images(nb)) >= 2


def test_check_names_a_stale_notebook(tmp_path, monkeypatch):
    """--check fails (exit 1, naming the notebook) when a source changed after execution."""
    for stem in ("tuning",):
        (tmp_path / f"{stem}.ipynb").write_bytes((NB_DIR / f"{stem}.ipynb").read_bytes())
        src = (NB_DIR / f"{stem}.py").read_text()
        (tmp_path / f"{stem}.py").write_text(src + "\n# %%\nprint('a new cell')\n")
    monkeypatch.setattr(nb_execute, "NB_DIR", tmp_path)
    assert nb_execute.main(["--check", "tuning"]) == 1
    assert any("not from executing" in p for p in nb_execute.problems("tuning"))
