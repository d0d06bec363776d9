"""Sizes that cannot fit are refused before any compute (exit 2, the estimate and a size that
fits); long runs show their progress with an estimate; a chunk that cannot be honoured is said
so on stderr; more CPU devices than cores is warned about, far more refused.

Memory is made deterministic by patching ``limits.available_bytes``; the simulations are the
conftest circle for 2 periods.
"""

from __future__ import annotations

import re
import time

import pytest

from smrlc_jax import cli, limits, progress
from smrlc_jax.config import ConfigError
from tests.conftest import small_config
from tests.test_sweep import _small_sweep, _sweep, _write

GIB = 2**30


@pytest.fixture
def small_toml(tmp_path):
    import tomli_w

    p = tmp_path / "small.toml"
    p.write_bytes(tomli_w.dumps(small_config().resolved).encode())
    return p


@pytest.fixture
def two_gib(monkeypatch):
    monkeypatch.setattr(limits, "available_bytes", lambda: 2 * GIB)


def _one_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("smrlc")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_simulate_too_long_for_memory_is_refused_with_a_size_that_fits(
    small_toml, tmp_path, two_gib, capsys
):
    out = tmp_path / "sim.json"
    argv = ["simulate", "--config", str(small_toml), "--no-figures", "--out", str(out)]
    t0 = time.perf_counter()
    assert cli.main([*argv, "--periods", "1000000000"]) == 2
    assert time.perf_counter() - t0 < 30  # refused before compute (the run would take days)
    line = _one_line(capsys.readouterr().err)
    assert "this simulation with 1000000000 periods needs about" in line, line
    assert "2.0 GiB are available" in line, line
    fit = int(re.search(r"give at most --periods (\d+)", line).group(1))
    exp = small_config().experiment
    grown = limits.simulation(exp).per_period * fit
    assert 0.5 * limits.MEMORY_FRACTION * 2 * GIB < grown + limits.BASE_BYTES
    assert grown + limits.BASE_BYTES <= limits.MEMORY_FRACTION * 2 * GIB
    assert not out.exists()


def test_reproduce_too_long_for_memory_is_refused(tmp_path, two_gib, capsys):
    assert cli.main(["reproduce", "--periods", "100000", "--out", str(tmp_path / "r")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "reproduce with 100000 periods needs about" in line and "full-rate trace" in line
    assert "give at most --periods" in line
    assert not (tmp_path / "r" / "claims.json").exists()


def test_sweep_too_large_for_memory_is_refused(tmp_path, two_gib, capsys):
    config = _write(tmp_path, _small_sweep())
    assert _sweep(config, tmp_path / "out", "--samples", "10000000", "--chunk", "128") == 2
    line = _one_line(capsys.readouterr().err)
    assert "10000000 samples × 4 grid point(s) of 3 periods need about" in line, line
    fit = int(re.search(r"give at most --samples (\d+)", line).group(1))
    exp = small_config().experiment
    need, _ = limits.sweep(exp, fit, 4)
    assert need <= limits.MEMORY_FRACTION * 2 * GIB < limits.sweep(exp, 2 * fit, 4)[0]
    assert not (tmp_path / "out").exists()


def test_estimate_grows_with_the_periods_and_the_trace():
    exp = small_config().experiment
    a, b = (
        limits.simulation(exp),
        limits.simulation(exp.__class__(**{**exp.__dict__, "periods": 2 * exp.periods})),
    )
    assert b.bytes - limits.BASE_BYTES == pytest.approx(2 * (a.bytes - limits.BASE_BYTES))
    assert b.steps == 2 * a.steps and b.seconds > a.seconds
    traced = limits.simulation(exp.__class__(**{**exp.__dict__, "trace": True}))
    # 1000 steps × 3 joints × 5 signals × 4 bytes, twice, per period
    assert traced.per_period - a.per_period == 1000 * 3 * 5 * 4 * 2


def test_expected_seconds_measures_one_period_when_long():
    """A run of 0.02 s a period for 500 periods: calibrated to ≈ 10 s, where the benchmark
    estimate (given here as 100 s) is only the trigger."""
    exp = small_config(experiment={"periods": 500}).experiment
    est = limits.Estimate(0, 0, 100.0, 0, {})
    calls = []

    def run(e):
        calls.append(e.periods)
        time.sleep(0.02 * e.periods)

    s = limits.expected_seconds(exp, est, run)
    assert calls == [1, 1]  # compiled, then timed; the 500 periods are not run
    assert 9.0 < s < 14.0
    short = limits.Estimate(0, 0, 1.0, 0, {})
    assert limits.expected_seconds(exp, short, run) == 1.0 and calls == [1, 1]


def test_long_simulate_shows_elapsed_time_and_estimate(small_toml, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(limits, "expected_seconds", lambda exp, est, run: 60.0)
    argv = ["simulate", "--config", str(small_toml), "--periods", "2", "--no-figures"]
    assert cli.main([*argv, "--out", str(tmp_path / "a.json")]) == 0
    err = capsys.readouterr().err
    assert "simulate: " in err and "elapsed (estimated 60 s)" in err, err
    assert cli.main([*argv, "--out", str(tmp_path / "b.json"), "--quiet"]) == 0
    assert "elapsed" not in capsys.readouterr().err


def test_progress_without_tqdm_prints_lines(monkeypatch, capsys):
    import builtins

    real = builtins.__import__

    def no_tqdm(name, *a, **k):
        if name == "tqdm":
            raise ImportError(name)
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_tqdm)
    with progress.Progress(20, "job", "run") as bar:
        for _ in range(20):
            bar.update(1, {"loss": "0.5"})
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "job: 1/20 runs loss 0.5" and err[-1] == "job: 20/20 runs loss 0.5"
    assert len(err) == 11
    progress.Progress(None, "simulate", estimate_s=4000)
    assert capsys.readouterr().err == "simulate: estimated 66.7 min\n"


# --- item 4: what the user asked for, or why not ----------------------------------------


def test_cpu_devices_beyond_the_cores_warn_and_far_beyond_are_refused(capsys):
    cli.check_cpu_devices(2, cores=2)
    assert capsys.readouterr().err == ""
    cli.check_cpu_devices(4, cores=2)
    err = capsys.readouterr().err
    assert "warning: --cpu-devices = 4 but this process may use 2 CPU core(s)" in err
    with pytest.raises(ConfigError, match=r"--cpu-devices = 64 on 2 CPU core\(s\): at most 16"):
        cli.check_cpu_devices(64, cores=2)


def test_tune_with_64_cpu_devices_on_2_cores_exits_2(monkeypatch, capsys):
    monkeypatch.setattr(cli, "cpu_cores", lambda: 2)
    assert cli.main(["tune", "--config", "no-such.toml", "--cpu-devices", "64"]) == 2
    assert "at most 16 (8 per core)" in _one_line(capsys.readouterr().err)


def test_chunk_note_says_why_the_chunk_is_not_the_one_asked_for():
    from types import SimpleNamespace

    from smrlc_jax.cli_sweep import chunk_note

    runner = SimpleNamespace(chunk=256, group=128, n_devices=2)
    note = chunk_note(3, "--chunk", runner)
    assert note.startswith("--chunk = 3 runs as a chunk of 256 samples: each of the 2 device(s)")
    assert "whole groups of 128 samples" in note
    assert (
        chunk_note(256, "--chunk", runner) is None and chunk_note(None, "--chunk", runner) is None
    )


@pytest.mark.slow
def test_a_chunk_that_is_rounded_up_is_said_so(tmp_path, capsys):
    config = _write(tmp_path, _small_sweep(grid=None, bound=None))
    assert _sweep(config, tmp_path / "out", "--samples", "8", "--chunk", "3", "--no-plots") == 0
    err = capsys.readouterr().err
    assert "note: --chunk = 3 runs as a chunk of 128 samples" in err, err
    assert "whole groups of 128 samples" in err, err
