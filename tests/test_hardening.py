"""No traceback reaches a user: a full disk, an output that cannot be written and an internal
error each exit with their status and a one-line message; results files are atomic; robust
learning options reach the law; ``smrlc show`` prints a results file's table again.

The simulations run the small config of tests/conftest.py for 2 periods (the same program as
tests/test_config.py's CLI test, compiled once per session).
"""

from __future__ import annotations

import errno
import json
import os
import re
import tempfile
import tomllib

import pytest

from smrlc_jax import config, results
from smrlc_jax.cli import format_table, main
from tests.conftest import SMALL, small_config

BASE = tomllib.loads(config.DEFAULT_CONFIG.read_text())


@pytest.fixture(autouse=True)
def _private_temp(tmp_path, monkeypatch):
    """Internal-error logs go to the test's folder, not the shared temp folder."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))


@pytest.fixture
def small_toml(tmp_path):
    import tomli_w

    raw = {k: dict(v) for k, v in BASE.items()}
    for sec, table in SMALL.items():
        raw[sec].update(table)
    p = tmp_path / "small.toml"
    p.write_bytes(tomli_w.dumps(raw).encode())
    return p


def _simulate(cfg_path, out, *extra):
    return main(
        ["simulate", "--config", str(cfg_path), "--periods", "2", "--out", str(out), *extra]
    )


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


class _FullDiskFile:
    """A file whose write puts half the bytes on disk, then fails with ENOSPC."""

    def __init__(self, f):
        self._f = f

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()
        return False

    def write(self, data):
        self._f.write(data[: len(data) // 2])
        self._f.flush()
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __getattr__(self, name):
        return getattr(self._f, name)


class _Proxy:
    """A module as smrlc_jax.results sees it, with some functions replaced (nothing else in
    the process sees the change)."""

    def __init__(self, module, **replace):
        self._module, self._replace = module, replace

    def __getattr__(self, name):
        return self._replace.get(name) or getattr(self._module, name)


def _full_disk_on_write(monkeypatch):
    real = os.fdopen
    monkeypatch.setattr(
        results, "os", _Proxy(os, fdopen=lambda fd, *a, **k: _FullDiskFile(real(fd, *a, **k)))
    )


def _full_disk_on_fsync(monkeypatch):
    def fsync(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(results, "os", _Proxy(os, fsync=fsync))


@pytest.mark.parametrize("where", ["write", "fsync"])
def test_full_disk_exits_2_and_leaves_no_partial_file(
    where, small_toml, tmp_path, capsys, monkeypatch
):
    out = tmp_path / "res" / "r.json"
    (_full_disk_on_write if where == "write" else _full_disk_on_fsync)(monkeypatch)
    assert _simulate(small_toml, out) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("smrlc simulate: error: disk full while writing")
    assert not out.exists()
    assert _leftovers(out.parent) == []


def test_full_disk_keeps_the_older_file(small_toml, tmp_path, capsys, monkeypatch):
    out = tmp_path / "r.json"
    out.write_text('{"older": true}\n')
    _full_disk_on_write(monkeypatch)
    assert _simulate(small_toml, out, "--force") == 2
    assert "disk full" in _one_line(capsys.readouterr().err)
    assert json.loads(out.read_text()) == {"older": True}
    assert _leftovers(tmp_path) == []


def test_output_under_a_file_exits_2(small_toml, tmp_path, capsys):
    """Also a row of docs/inputs.md; here with a config that would otherwise run."""
    (tmp_path / "afile").write_text("x")
    assert _simulate(small_toml, tmp_path / "afile" / "r.json") == 2
    assert "cannot write output" in _one_line(capsys.readouterr().err)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_folder_exits_2(small_toml, tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        assert _simulate(small_toml, ro / "r.json") == 2
        assert "cannot write" in _one_line(capsys.readouterr().err)
        assert list(ro.iterdir()) == []
    finally:
        ro.chmod(0o700)


def test_permission_denied_at_write_exits_2(small_toml, tmp_path, capsys, monkeypatch):
    """A folder that turns unwritable between the check and the write (or root squash)."""

    def mkstemp(*a, **k):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(tmp_path))

    monkeypatch.setattr(results, "tempfile", _Proxy(tempfile, mkstemp=mkstemp))
    assert _simulate(small_toml, tmp_path / "r.json") == 2
    assert "cannot write output" in _one_line(capsys.readouterr().err)


def test_read_only_file_system_exits_2(small_toml, tmp_path, capsys, monkeypatch):
    def mkstemp(*a, **k):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(tmp_path))

    monkeypatch.setattr(results, "tempfile", _Proxy(tempfile, mkstemp=mkstemp))
    assert _simulate(small_toml, tmp_path / "r.json") == 2
    assert "cannot write output" in _one_line(capsys.readouterr().err)


def _boom(*args, **kwargs):
    raise RuntimeError("boom")


def test_internal_error_exits_1_with_a_log(small_toml, tmp_path, capsys, monkeypatch):
    import smrlc_jax.sim as sim

    monkeypatch.setattr(sim, "simulate_jit", _boom)
    out = tmp_path / "r.json"
    assert _simulate(small_toml, out) == 1
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("smrlc simulate: internal error: RuntimeError: boom")
    m = re.search(r"\(traceback in (.+)\)$", line)
    assert m, line
    log = m.group(1)
    assert os.path.isfile(log)
    text = open(log).read()
    assert "Traceback" in text and "RuntimeError: boom" in text
    assert not out.exists()


def test_internal_error_when_no_log_can_be_written(small_toml, tmp_path, capsys, monkeypatch):
    import smrlc_jax.sim as sim

    (tmp_path / "afile").write_text("x")
    monkeypatch.setattr(sim, "simulate_jit", _boom)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "afile"))
    assert _simulate(small_toml, tmp_path / "r.json") == 1
    assert "internal error: RuntimeError: boom" in _one_line(capsys.readouterr().err)


def test_existing_results_need_force(small_toml, tmp_path, capsys):
    out = tmp_path / "r.json"
    out.write_text("{}\n")
    assert _simulate(small_toml, out) == 2
    assert "--force" in _one_line(capsys.readouterr().err)
    assert out.read_text() == "{}\n"


# --- robust learning options and the torque limit -------------------------------------------


def test_robust_learning_options_reach_the_law():
    opts = {"leakage": 1e-3, "dead_zone": 0.01, "projection": 150.0, "lowpass_hz": 2.0}
    cfg = small_config(learning=opts)
    law = cfg.experiment.learning
    assert {k: getattr(law, k) for k in opts} == opts
    assert {k: cfg.resolved["learning"][k] for k in opts} == opts


def test_torque_limit_reaches_the_experiment_and_the_record():
    cfg = small_config(controller={"torque_limit": [5.0, 30.0, 80.0]})
    assert cfg.experiment.torque_limit == (5.0, 30.0, 80.0)
    assert cfg.resolved["controller"]["torque_limit"] == [5.0, 30.0, 80.0]
    assert small_config(controller={"torque_limit": 50.0}).experiment.torque_limit == (50.0,) * 3


# --- smrlc show -------------------------------------------------------------------------------


def test_show_prints_the_simulate_table_again(small_toml, tmp_path, capsys):
    out = tmp_path / "r.json"
    assert _simulate(small_toml, out) == 0
    printed = capsys.readouterr().out
    assert main(["show", str(out)]) == 0
    shown = capsys.readouterr().out
    table = format_table(json.loads(out.read_text()))
    assert table in printed and table in shown
    assert "provenance:" in shown and "jax" in shown


def _sweep_summary():
    stat = {"p5": [0.1], "p50": [0.2], "p95": [0.3], "max": [0.4], "mean": [0.2], "n": 3}
    return {
        "name": "mc",
        "seed": 0,
        "samples": 4,
        "diverged": 1,
        "grid_points": 1,
        "periods": 1,
        "period_s": 2.0,
        "controller": "smrlc",
        "dtype": "float32",
        "joint_names": ["theta", "R", "Z"],
        "joint_units": ["rad", "m", "m"],
        "grid": {"axes": [], "shape": []},
        "points": [
            {"index": [], "scales": {}, "samples": 4, "diverged": 1, "ee_max_error_mm": stat}
        ],
        "provenance": {"jax": "x", "seed": 0},
    }


def _tune_summary():
    ev = {"loss": 1.0, "per_period_mean": {"rms_error": [[1e-3, 2e-3, 3e-3]]}, "diverged": 0,
          "samples": 8}  # fmt: skip
    return {
        "command": "smrlc tune",
        "name": "t",
        "status": "converged",
        "steps": 3,
        "loss_kind": "simulated",
        "report_batch": "train",
        "evaluations": {"train": {"before": ev, "after": {**ev, "loss": 0.5}}},
        "bound_before": {"ultimate_bound": 3e-3, "unit": "joint units (rad and m mixed)"},
        "bound_after": {"ultimate_bound": None},
        "loss_ratio_after_over_before": 0.5,
        "wall_s": {"tune": 1.5, "total": 2.0},
        "gradient_mode": "reverse",
        "gradient_cost_multiple": 3.0,
        "baseline": None,
        "baselines": None,
        "provenance": {"jax": "x"},
    }


def _claims():
    return [
        {"id": "1", "claim": "falls", "summary": "0.4 of period 1", "passed": True,
         "evaluable": True},
        {"id": "2", "claim": "corners", "summary": "needs 10 periods", "passed": False,
         "evaluable": False},
    ]  # fmt: skip


def test_show_reads_sweep_tune_and_reproduce_files(small_toml, tmp_path, capsys):
    """Files shaped as those commands write them (the keys cli_sweep, cli_tune, cli_reproduce
    put in), so the test needs no sweep, tuning or reproduction run."""
    from smrlc_jax.cli_reproduce import format_claims
    from smrlc_jax.cli_sweep import format_summary

    sweep = tmp_path / "sweep"
    results.write_json(sweep / "summary.json", _sweep_summary())
    assert main(["show", str(sweep)]) == 0
    assert format_summary(_sweep_summary()) in capsys.readouterr().out

    results.write_json(tmp_path / "tune" / "summary.json", _tune_summary())
    assert main(["show", str(tmp_path / "tune" / "summary.json")]) == 0
    shown = capsys.readouterr().out
    assert "before 1, tuned 0.5 (ratio 0.500)" in shown
    assert "before 0.003 joint units (rad and m mixed), after none" in shown
    assert "status converged after 3 steps (1.5 s; reverse-mode gradient ≈ 3.0× a forward" in shown

    sim_out = tmp_path / "r.json"
    assert _simulate(small_toml, sim_out) == 0
    capsys.readouterr()
    record = json.loads(sim_out.read_text())
    rep = tmp_path / "rep"
    results.write_json(rep / "claims.json", _claims())
    results.write_json(
        rep / "summary.json",
        {
            "command": "smrlc reproduce",
            "periods": 2,
            "runs": [{"trajectory": "circle", "run": "smrlc", "description": "SMRLC", **record}],
            "claims": {"passed": 1, "total": 2, "file": "claims.json"},
            "provenance": record["versions"],
        },
    )
    assert main(["show", str(rep)]) == 0
    shown = capsys.readouterr().out
    assert format_claims(_claims()) in shown and "circle/smrlc" in shown
    assert main(["show", str(rep / "summary.json"), "--run", "circle/smrlc"]) == 0
    assert format_table(record) in capsys.readouterr().out
    assert main(["show", str(rep / "claims.json")]) == 0
    assert format_claims(_claims()) in capsys.readouterr().out
    assert main(["show", str(rep), "--run", "square/pd"]) == 2
    assert "is not in" in _one_line(capsys.readouterr().err)
