"""Execute the notebooks from their jupytext sources and store them with their outputs.

    python notebooks/execute.py                 # all three, full settings (tens of minutes)
    python notebooks/execute.py bound_check     # one of them
    python notebooks/execute.py --check         # are the stored outputs those of the sources?

Each notebook is edited as ``notebooks/<stem>.py`` (jupytext, percent format). This script
reads that file, runs it top to bottom in a fresh ``python3`` kernel (nbclient) with the
notebook's full settings (the ``SMRLC_NOTEBOOK_*`` variables that the tests set for their
quick runs are removed), with the repository root as the working directory, and writes
``notebooks/<stem>.ipynb`` with every output. It records in the notebook's metadata
(``smrlc.source_sha256``) a digest of the cells it ran, so that ``--check`` (and
tests/test_notebook_outputs.py) can tell when a source changed after its outputs were stored.
``--check`` executes nothing; it exits 1 and names the notebooks to refresh.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path

NB_DIR = Path(__file__).resolve().parent
ROOT = NB_DIR.parent
STEMS = ("paper_reproduction", "bound_check", "tuning")
TIMEOUT_S = 3600  # per cell: the full tuning run takes minutes on a 2-core CPU
QUICK_SETTINGS = (
    "SMRLC_NOTEBOOK_FAST",
    "SMRLC_NOTEBOOK_BUDGET",
    "SMRLC_NOTEBOOK_PERIODS",
    "SMRLC_NOTEBOOK_OUT",
)
FULL_SETTINGS = {"SMRLC_NOTEBOOK_OUT": "results/notebook_reproduction"}  # relative to ROOT


def source_digest(nb) -> str:
    """SHA-256 (hex) of the notebook's cells as (type, stripped source): outputs, metadata and
    trailing whitespace do not count."""
    cells = [[c.cell_type, c.source.strip()] for c in nb.cells]
    return hashlib.sha256(json.dumps(cells, ensure_ascii=False).encode()).hexdigest()


def execute(stem: str) -> Path:
    """Run notebooks/<stem>.py with full settings; write notebooks/<stem>.ipynb; its path."""
    import jupytext
    import nbclient
    import nbformat

    nb = jupytext.read(NB_DIR / f"{stem}.py")
    env = {k: v for k, v in os.environ.items() if k not in QUICK_SETTINGS} | FULL_SETTINGS
    saved = dict(os.environ)
    os.environ.clear()
    os.environ.update(env)  # the kernel inherits this process's environment
    try:
        client = nbclient.NotebookClient(
            nb,
            timeout=TIMEOUT_S,
            kernel_name="python3",
            resources={"metadata": {"path": str(ROOT)}},
        )
        client.execute()
    finally:
        os.environ.clear()
        os.environ.update(saved)
    nb.metadata["smrlc"] = {"source_sha256": source_digest(nb)}
    out = NB_DIR / f"{stem}.ipynb"
    nbformat.write(nb, out)
    return out


def problems(stem: str) -> list[str]:
    """What is wrong with the stored notebooks/<stem>.ipynb against notebooks/<stem>.py: empty
    when its outputs are those of a top-to-bottom run of the current source."""
    import jupytext
    import nbformat

    src = jupytext.read(NB_DIR / f"{stem}.py")
    nb = nbformat.read(NB_DIR / f"{stem}.ipynb", as_version=4)
    out = []
    if source_digest(nb) != source_digest(src):
        out.append("its cells differ from the .py (edit the .py, then execute)")
    if nb.metadata.get("smrlc", {}).get("source_sha256") != source_digest(src):
        out.append("its outputs are not from executing the current .py")
    code = [c for c in nb.cells if c.cell_type == "code"]
    counts = [c.get("execution_count") for c in code]
    if counts != list(range(1, len(code) + 1)):
        out.append(f"its code cells were not run once each, in order (counts {counts})")
    errors = [o for c in code for o in c.get("outputs", []) if o.get("output_type") == "error"]
    if errors:
        out.append(f"{len(errors)} cell(s) stored an error")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("stems", nargs="*", help=f"any of {', '.join(STEMS)} (default: all)")
    ap.add_argument("--check", action="store_true", help="check the stored outputs, run nothing")
    args = ap.parse_args(argv)
    unknown = [s for s in args.stems if s not in STEMS]
    if unknown:
        ap.error(f"no notebook {', '.join(unknown)}: choose from {', '.join(STEMS)}")
    stems = args.stems or list(STEMS)
    if args.check:
        bad = {s: p for s in stems if (p := problems(s))}
        for s, p in bad.items():
            print(f"notebooks/{s}.ipynb: " + "; ".join(p), file=sys.stderr)
        if bad:
            print("refresh with: python notebooks/execute.py " + " ".join(bad), file=sys.stderr)
        return 1 if bad else 0
    for s in stems:
        t0 = time.perf_counter()
        path = execute(s)
        print(f"{path.relative_to(ROOT)}: executed in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
