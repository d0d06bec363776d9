"""Every row of the tables in docs/inputs.md: its bad example exits 2 with the row's message.

The rows are parsed from docs/inputs.md itself, so the table and the tests cannot drift apart: a
row is any table line whose third cell is a backticked example and whose fourth cell is a
backticked message. Examples take four forms (see the "How the tests read this page" section of
docs/inputs.md):

- ``smrlc ARGS``: the command line, run in a scratch folder that holds the fixture files below;
- ``[section].key = VALUE`` (or ``[section] = VALUE``, ``del [section].key``): one change to the
  embedded experiment config rtz_circle.toml, run as ``smrlc simulate --config c.toml``;
- ``sweep: [section].key = VALUE``: one change to data/sweeps/rtz_circle_mc.toml, run as
  ``smrlc sweep``;
- ``tune: [section].key = VALUE``: one change to tuning/configs/rtz_circle_sim.toml, run as
  ``smrlc tune``.

A row passes when the exit status is 2, the message is in stderr, no traceback is printed and,
apart from argparse's usage lines, stderr is one line. The heavy entry points
(simulation, sweep compile, Condition-3 fit, tune build, the reproduction) are replaced by a
sentinel, so a bad value that slips through fails fast instead of computing. Rows whose last
cell starts with "no" are known gaps: they are ``xfail(strict=True)`` and flip when fixed.
"""

from __future__ import annotations

import copy
import json
import re
import shlex
import tempfile
import tomllib
from pathlib import Path

import pytest

from smrlc_jax import config

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "inputs.md"
SWEEP_BASE = ROOT / "data" / "sweeps" / "rtz_circle_mc.toml"
TUNE_BASE = ROOT / "tuning" / "configs" / "rtz_circle_sim.toml"

_CELL = re.compile(r"^`(.*)`$")


def _cells(line: str) -> list[str]:
    body = line.strip().strip("|")
    parts = re.split(r"(?<!\\)\|", body)
    return [p.strip().replace("\\|", "|") for p in parts]


def rows() -> list[tuple[str, str, str, str]]:
    """(input, example, message, checked) of every testable row of docs/inputs.md."""
    out = []
    for line in DOC.read_text(encoding="utf-8").splitlines():
        if not line.startswith("|"):
            continue
        c = _cells(line)
        if len(c) < 5:
            continue
        ex, msg = _CELL.match(c[2]), _CELL.match(c[3])
        if ex and msg:
            out.append((c[0], ex.group(1), msg.group(1), c[4]))
    return out


ROWS = rows()


def _params():
    out = []
    for i, (_input, ex, msg, checked) in enumerate(ROWS):
        marks = []
        if checked.lower().startswith("no"):
            marks.append(pytest.mark.xfail(strict=True, reason=f"docs/inputs.md: {checked}"))
        out.append(pytest.param(ex, msg, marks=marks, id=f"{i:03d}-{ex[:60]}"))
    return out


class _ReachedCompute(Exception):
    """A bad input got past validation into the compute (the sentinel)."""


def _sentinel(*args, **kwargs):
    raise _ReachedCompute("a bad input reached the computation")


FIXTURES = {
    "afile": "not a folder\n",
    "bad.toml": "[gains\nK = 1\n",
    "bad.json": "{x\n",
    "other.json": '{"a": 1}\n',
    "existing.json": "{}\n",
    "record.json": json.dumps({"per_period": {}, "joint_names": ["q"], "periods": 1}),
}


@pytest.fixture
def scratch(tmp_path, monkeypatch):
    """A scratch working folder with the fixture files, the compute replaced by a sentinel."""
    import smrlc_jax.cli_reproduce as rep
    import smrlc_jax.cli_tune as ct
    import smrlc_jax.condition3 as c3
    import smrlc_jax.sim as sim
    import smrlc_jax.sweep as sw

    for name, text in FIXTURES.items():
        (tmp_path / name).write_text(text)
    (tmp_path / "emptydir").mkdir()
    for name in ("data", "tuning"):  # the shipped sweep and tuning files, by relative path
        (tmp_path / name).symlink_to(ROOT / name)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # the internal-error log
    for mod, name in (
        (sim, "simulate_jit"),
        (rep, "simulate_all"),
        (sw, "make_runner"),
        (c3, "fit_config"),
        (c3, "lambda_max_M_trajectory"),
        (ct, "build"),
    ):
        monkeypatch.setattr(mod, name, _sentinel)
    return tmp_path


def _toml(path: Path, raw: dict) -> None:
    import tomli_w

    path.write_bytes(tomli_w.dumps(raw).encode())


def _apply(raw: dict, change: str) -> dict:
    """Apply one change (``[sec].key = VALUE``, ``[sec] = VALUE`` or ``del [sec].key``)."""
    raw = copy.deepcopy(raw)
    m = re.fullmatch(r"del \[([\w.]+)\]\.(\w+)", change)
    if m:
        _table(raw, m.group(1)).pop(m.group(2))
        return raw
    m = re.fullmatch(r"\[([\w.]+)\](?:\.(\w+))? = (.*)", change)
    assert m, f"cannot read the example {change!r}"
    section, key, value = m.groups()
    v = tomllib.loads(f"v = {value}")["v"]
    if key is None:
        *parents, last = section.split(".")
        _table(raw, ".".join(parents))[last] = v
    else:
        _table(raw, section)[key] = v
    return raw


def _table(raw: dict, dotted: str) -> dict:
    t = raw
    for part in filter(None, dotted.split(".")):
        t = t.setdefault(part, {})
    return t


def argv_for(example: str, where: Path) -> list[str]:
    """The ``smrlc`` arguments that run ``example`` (config files written into ``where``)."""
    if example.startswith("smrlc "):
        return shlex.split(example)[1:]
    if example.startswith("sweep: "):
        raw = tomllib.loads(SWEEP_BASE.read_text())
        raw["sweep"]["experiment"] = "rtz_circle"
        _toml(where / "s.toml", _apply(raw, example[len("sweep: ") :]))
        return ["sweep", "--config", "s.toml", "--out", "sweep_out", "--quiet", "--no-plots"]
    if example.startswith("tune: "):
        raw = tomllib.loads(TUNE_BASE.read_text())
        raw["tune"]["experiment"] = str(config.DEFAULT_CONFIG)
        _toml(where / "t.toml", _apply(raw, example[len("tune: ") :]))
        return ["tune", "--config", "t.toml", "--out", "tune_out", "--quiet"]
    base = tomllib.loads(config.DEFAULT_CONFIG.read_text())
    _toml(where / "c.toml", _apply(base, example))
    return ["simulate", "--config", "c.toml", "--out", "o.json"]


def test_the_table_has_rows():
    assert len(ROWS) >= 100, "docs/inputs.md lost its tables?"
    examples = [r[1] for r in ROWS]
    assert len(examples) == len(set(examples)), "two rows with the same example"


@pytest.mark.parametrize("example, message", _params())
def test_row(example, message, scratch, capsys):
    from smrlc_jax.cli import main

    argv = argv_for(example, scratch)
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse
        rc = exc.code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert rc == 2, err
    assert message in err, err
    own = [ln for ln in err.strip().splitlines() if not ln.startswith(("usage:", " "))]
    assert len(own) == 1, err  # one line of our own (argparse adds its usage lines)
