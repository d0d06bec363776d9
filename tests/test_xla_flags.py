"""The small-loop XLA flag (smrlc_jax/xla_flags.py), set by the smrlc command and by
``smrlc_jax.use_fast_cpu_loops()``, never by the import: when it is set, what it leaves alone, that it reaches the compiled program, and that results agree with a run without it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from smrlc_jax import xla_flags

ROOT = Path(__file__).resolve().parents[1]

PROBE = """
import json, sys
import smrlc_jax
smrlc_jax.use_fast_cpu_loops()
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from smrlc_jax import sim, xla_flags
from tests.conftest import small_config
cfg = small_config(experiment={"periods": 2, "dtype": "float64"})
args = (cfg.experiment, cfg.gains, cfg.plant_params, cfg.nominal_params)
hlo = sim.simulate_jit.lower(*args).compile().as_text()
res = sim.simulate_jit(*args)
print(json.dumps({
    "status": xla_flags.status(),
    "small_calls": hlo.count("xla_cpu_small_call"),
    "max_abs_error": np.asarray(res.metrics.max_abs_error).tolist(),
    "rms_error": np.asarray(res.metrics.rms_error).tolist(),
    "max_abs_torque": np.asarray(res.metrics.max_abs_torque).tolist(),
}))
"""


def _run(code: str, **env) -> list[str]:
    """``code`` in a fresh Python whose environment is ours without XLA_FLAGS and the opt-out,
    plus ``env``; its stdout lines."""
    full = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", xla_flags.OPT_OUT)}
    full.update(env)
    full["PYTHONPATH"] = str(ROOT) + os.pathsep + full.get("PYTHONPATH", "")
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=full, cwd=ROOT
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.strip().splitlines()


def _probe(**env) -> dict:
    return json.loads(_run(PROBE, **env)[-1])


def test_decide_sets_the_flag_on_a_clean_environment():
    new, status = xla_flags.decide({}, backends_initialised=False)
    assert status == "set" and new == xla_flags.FLAG


def test_decide_appends_to_the_users_other_flags():
    user = "--xla_force_host_platform_device_count=8"
    new, status = xla_flags.decide({"XLA_FLAGS": user}, backends_initialised=False)
    assert status == "set" and new.split() == [user, xla_flags.FLAG]


@pytest.mark.parametrize(
    "environ, initialised, why",
    [
        ({xla_flags.OPT_OUT: "0"}, False, "SMRLC_JAX_XLA_FLAGS=0"),
        ({"XLA_FLAGS": "--xla_backend_extra_options=foo=1"}, False, "its own"),
        ({}, True, "backend was initialised"),
    ],
)
def test_decide_leaves_the_environment_alone(environ, initialised, why):
    new, status = xla_flags.decide(environ, backends_initialised=initialised)
    assert new is None
    assert status.startswith("not set") and why in status


def test_decide_recognises_an_inherited_flag():
    new, status = xla_flags.decide({"XLA_FLAGS": xla_flags.FLAG}, backends_initialised=True)
    assert new is None and status == "set"
    # the opt-out cannot take back a flag that is already in effect: the status says so
    env = {"XLA_FLAGS": xla_flags.FLAG, xla_flags.OPT_OUT: "0"}
    assert xla_flags.decide(env, backends_initialised=False) == (None, "set")


@pytest.fixture(scope="module")
def probes():
    return _probe(), _probe(**{xla_flags.OPT_OUT: "0"})


def test_flag_reaches_the_compiled_simulation(probes):
    on, off = probes
    assert on["status"] == "set"
    assert off["status"] == f"not set: {xla_flags.OPT_OUT}=0"
    # XLA marks each loop it compiles as one function; with the flag every loop qualifies,
    # without it only those touching < 1 KiB.
    assert on["small_calls"] > off["small_calls"]


def test_flag_changes_results_only_by_rounding(probes):
    on, off = probes
    for key in ("max_abs_error", "rms_error", "max_abs_torque"):
        a, b = np.asarray(on[key]), np.asarray(off[key])
        assert a.shape == b.shape and np.all(np.isfinite(a))
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-15)


def test_users_extra_options_are_not_overwritten():
    user = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=2048"
    code = (
        "import os, smrlc_jax; smrlc_jax.use_fast_cpu_loops(); print(os.environ['XLA_FLAGS']); "
        "print(smrlc_jax.xla_flags.status())"
    )
    flags, status = _run(code, XLA_FLAGS=user)[-2:]
    assert flags == user
    assert "its own" in status


def test_import_changes_no_environment_the_command_does():
    code = (
        "import os, smrlc_jax\n"
        "from smrlc_jax import sim, xla_flags\n"
        "print('R', repr(os.environ.get('XLA_FLAGS', '')), xla_flags.status())\n"
        "from smrlc_jax import cli\n"
        "try:\n    cli.main(['--version'])\nexcept SystemExit:\n    pass\n"
        "print('R', repr(os.environ.get('XLA_FLAGS', '')), xla_flags.status())\n"
    )
    before, after = [line for line in _run(code) if line.startswith("R ")]
    assert before == "R '' not applied"
    assert after == f"R {xla_flags.FLAG!r} set"
