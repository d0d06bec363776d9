"""Determinism and provenance: the same config and seed give bit-identical results on the same
device (twice in one process, and in a fresh process); float32 and float64 agree on the
per-period metrics to a stated tolerance; a results file records the full resolved config, the
seed, the package and JAX versions, the device and the git commit.

Small config of tests/conftest.py (2 s period at 500 Hz) throughout.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import jax
import numpy as np
import pytest

from smrlc_jax import __version__, config
from smrlc_jax.cli import main
from smrlc_jax.sim import simulate_jit
from tests.conftest import SMALL, small_config

ROOT = Path(__file__).resolve().parents[1]

F32_F64_ERROR_RTOL = 5e-3
"""float32 against float64, per-period max |e|, RMS e, RMS s and ee max error (relative).

Observed on the small config (SMRLC, sgn reaching law): ≤ 1.7e-3 (RMS e), 7e-4 (max |e|),
9e-4 (RMS s), 2e-5 (ee). The sgn(s) law is discontinuous: float32 rounding flips the sign at
other samples than float64 does, so the chattering decorrelates within a period and only the
per-period statistics agree, not the samples."""

F32_F64_TORQUE_RTOL = 3e-2
"""float32 against float64, per-period max |u| (relative). Observed ≤ 8.6e-3: the peak torque
of a chattering sgn law depends on which sample switches, the same reason at a larger scale."""


def _metrics(res) -> dict:
    return {k: np.asarray(v) for k, v in res.metrics._asdict().items()}


def _assert_bit_identical(a: dict, b: dict) -> None:
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert a[k].tobytes() == b[k].tobytes(), k


def _run(cfg, exp=None, key=0):
    return simulate_jit(
        exp or cfg.experiment,
        cfg.gains,
        cfg.plant_params,
        cfg.nominal_params,
        cfg.disturbance,
        jax.random.key(key),
    )


def test_same_config_and_seed_twice_in_one_process(small):
    a = _metrics(_run(small))
    b = _metrics(_run(small_config()))  # the config read again: a new but equal Experiment
    _assert_bit_identical(a, b)


NOISE = {
    "torque_noise_std": [0.1, 0.5, 1.0],
    "step_times": [1.3, 3.7],
    "step_torques": [[0.3, 2.0, 4.0], [-0.5, -3.0, 2.0]],
}


def test_noise_disturbance_same_key_bit_identical_other_key_differs():
    cfg = small_config(disturbance=NOISE)
    a, b = _metrics(_run(cfg, key=7)), _metrics(_run(cfg, key=7))
    _assert_bit_identical(a, b)
    c = _metrics(_run(cfg, key=8))
    assert not np.array_equal(a["rms_s"], c["rms_s"])


def test_measurement_noise_same_key_bit_identical():
    cfg = small_config(disturbance={**NOISE, "meas_noise_std": [1e-5, 1e-5, 1e-5]})
    a, b = _metrics(_run(cfg, key=7)), _metrics(_run(cfg, key=7))
    _assert_bit_identical(a, b)


def test_float32_and_float64_agree_on_per_period_metrics(small):
    m32 = _metrics(_run(small))
    with jax.enable_x64(True):
        exp64 = dataclasses.replace(small.experiment, dtype="float64")
        m64 = _metrics(_run(small, exp64))
    assert m64["max_abs_error"].dtype == np.float64 and m32["max_abs_error"].dtype == np.float32
    for k in ("max_abs_error", "rms_error", "rms_s", "ee_max_error"):
        np.testing.assert_allclose(m32[k], m64[k], rtol=F32_F64_ERROR_RTOL, err_msg=k)
    np.testing.assert_allclose(
        m32["max_abs_torque"], m64["max_abs_torque"], rtol=F32_F64_TORQUE_RTOL
    )


@pytest.fixture(scope="module")
def small_toml(tmp_path_factory):
    import tomli_w

    raw = tomllib.loads(config.DEFAULT_CONFIG.read_text())
    for sec, table in SMALL.items():
        raw[sec].update(table)
    raw["experiment"]["seed"] = 3
    p = tmp_path_factory.mktemp("det") / "small.toml"
    p.write_bytes(tomli_w.dumps(raw).encode())
    return p


def _per_period(path: Path) -> dict:
    return json.loads(path.read_text())["per_period"]


@pytest.mark.slow  # a fresh interpreter compiles anew (~17 s of CPU); in one process the same
# config and seed are checked bit for bit by test_same_config_and_seed_twice_in_one_process
def test_cli_records_are_bit_identical_in_and_across_processes(small_toml, tmp_path, capsys):
    """Twice through ``smrlc simulate`` here, once in a fresh interpreter: the same JSON numbers
    (JSON holds float64 repr of the float32 results: exact)."""
    args = ["simulate", "--config", str(small_toml), "--periods", "2"]
    a, b, c = (tmp_path / f"{x}.json" for x in "abc")
    assert main([*args, "--out", str(a)]) == 0
    assert main([*args, "--out", str(b)]) == 0
    capsys.readouterr()
    cmd = [sys.executable, "-m", "smrlc_jax", *args, "--out", str(c)]
    # a fresh compilation too: not the executable of the test session's cache (conftest.py)
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300, env=env)
    assert r.returncode == 0, r.stderr
    assert _per_period(a) == _per_period(b) == _per_period(c)


def test_results_record_provenance(small_toml, tmp_path, capsys):
    out = tmp_path / "r.json"
    assert main(["simulate", "--config", str(small_toml), "--periods", "2", "--out", str(out)]) == 0
    capsys.readouterr()
    rec = json.loads(out.read_text())
    cfg = config.load(small_toml, experiment={"periods": 2})
    assert rec["config"] == json.loads(json.dumps(cfg.resolved))  # the full resolved config
    assert rec["seed"] == 3 == rec["config"]["experiment"]["seed"]
    v = rec["versions"]
    assert v["smrlc_jax"] == __version__
    assert v["jax"] == jax.__version__ and v["jaxlib"]
    dev = jax.devices()[0]
    assert v["device"] == f"{dev.platform}:{dev.device_kind}"
    head = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True
    )
    if head.returncode == 0:
        assert v["git_commit"].split("-")[0] == head.stdout.strip()
    else:
        assert v["git_commit"] is None  # not a checkout
