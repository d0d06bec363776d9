"""One entry point, two backends (``smrlc_jax.backend``): the choice, its errors, and that a
Monte-Carlo sweep gives the same samples on either backend, for any chunking and device count."""

import dataclasses

import jax
import numpy as np
import pytest

from smrlc_jax import backend, montecarlo
from smrlc_jax.disturbance import spec_from_dict
from tests.conftest import small_config
from tests.test_fused import _user_plant

TINY = dict(experiment={"periods": 1}, trajectory={"T": 1.0, "v_max": 0.9})
MC = {
    "plant": {"b": {"dist": "lognormal", "median": 1.0, "sigma": 0.3}},
    "payload": {"dist": "uniform", "low": 0.0, "high": 1.0},
    "q0_offset": {"dist": "normal", "mean": 0.0, "std": [1e-3, 1e-3, 1e-3]},
    "stribeck": {"ratio": {"dist": "uniform", "low": 0.0, "high": 0.5}, "speed": 0.02},
    "periodic": {"harmonics": 2, "amplitude": {"dist": "uniform", "low": 0.0, "high": 1.0}},
    "torque_noise": {"std": [0.1, 1.0, 1.0]},
    "steps": {"count": 1, "torque": {"dist": "normal", "mean": 0.0, "std": 1.0}},
    "meas_noise": [1e-5, 1e-6, 1e-6],
}
"""Every sampled model but the quantised encoder (which turns last-bit differences between
the two compilers into whole counts; tests/test_fused.py judges it in counts)."""


@pytest.fixture(scope="module")
def tiny():
    return small_config(**TINY)


def test_choice_and_its_errors(tiny):
    exp = tiny.experiment
    assert backend.choose(exp, backend="xla").backend == "xla"
    assert backend.choose(exp, backend="fused").backend == "fused"
    auto = backend.choose(exp, batch=10**6, backend="auto")
    if backend.on_gpu():
        assert auto.backend == "fused"
    else:
        assert auto.backend == "xla" and "no GPU" in auto.reason
    user = dataclasses.replace(exp, plant=_user_plant())  # an M(q) not written per joint
    with pytest.raises(ValueError, match=r"backend = 'fused'.*user_rtz.*Use backend = 'xla'"):
        backend.choose(user, backend="fused")
    fell = backend.choose(user, backend="auto")
    assert fell.backend == "xla" and fell.reason.startswith("fell back")
    with pytest.raises(ValueError, match="allowed"):
        backend.choose(exp, backend="gpu")


@pytest.mark.slow  # three sweeps, two of them in Pallas interpret mode (~16 s of CPU); the default
# suite compares the backends on test_simulate_batch_on_either_backend
def test_sweep_samples_agree_across_backends_chunks_and_devices(tiny):
    """Samples 0..7 of a spec with every model on: the fused backend equals XLA (float32, to the
    float32 spread of the sgn law), and on the fused backend chunks of 8 and 4 give the same bits."""
    exp = tiny.experiment
    spec = spec_from_dict(MC, plant=exp.plant, horizon=exp.periods * exp.T)
    args = (exp, tiny.gains, tiny.plant_params, tiny.nominal_params, spec)
    runs = {}
    for be, chunk in (("xla", 8), ("fused", 8), ("fused", 4)):
        runs[be, chunk] = montecarlo.run_batch(
            *args, n_samples=8, chunk=chunk, backend=be, group=4, devices=jax.devices()[:1]
        )
    a, b = runs["fused", 8].metrics, runs["fused", 4].metrics
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    ref = runs["xla", 8].metrics
    np.testing.assert_allclose(a.rms_error, ref.rms_error, rtol=2e-2)
    np.testing.assert_allclose(a.max_abs_error, ref.max_abs_error, rtol=2e-2)
    assert not runs["fused", 8].diverged.any()


@pytest.mark.slow
def test_tune_on_the_fused_backend_gives_the_xla_history(tmp_path):
    """`smrlc tune --backend fused`: the gradient (reverse mode through the kernel) and the
    held-out and random-search evaluations run on the kernel (recorded in summary.json), and the
    history and the results equal --backend xla's to float32 rounding (the loop's float32
    spread: XLA and the kernel round differently)."""
    import json

    from smrlc_jax.cli import main
    from tests.test_tune import _tiny_tuning

    cfg, _ = _tiny_tuning(tmp_path, steps=2)
    out, hist = {}, {}
    for be in ("fused", "xla"):
        args = ["tune", "--config", str(cfg), "--out", str(tmp_path / be), "--quiet"]
        assert main([*args, "--backend", be]) == 0
        out[be] = json.loads((tmp_path / be / "summary.json").read_text())
        hist[be] = json.loads((tmp_path / be / "history.json").read_text())
    assert out["fused"]["forward_backend"]["backend"] == "fused"
    assert out["fused"]["forward_backend"]["gradient"] == "fused"
    assert out["fused"]["gradient_mode"] == "fused"
    assert out["xla"]["forward_backend"]["backend"] == "xla"
    assert out["xla"]["gradient_mode"] == "reverse"
    assert len(hist["fused"]) == len(hist["xla"]) == 2
    for a, b in zip(hist["fused"], hist["xla"], strict=True):
        assert a["accepted"] == b["accepted"]
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-3)
        assert a["grad_norm"] == pytest.approx(b["grad_norm"], rel=1e-2)
    f, x = out["fused"]["evaluations"], out["xla"]["evaluations"]
    for split in f:
        for k in ("before", "after"):
            if k in f[split]:
                assert f[split][k]["loss"] == pytest.approx(x[split][k]["loss"], rel=1e-2), (
                    split,
                    k,
                )
    assert out["fused"]["loss_ratio_after_over_before"] == pytest.approx(
        out["xla"]["loss_ratio_after_over_before"], rel=1e-2
    )


SWEEP = """
[sweep]
name = "backends"
experiment = "{exp}"
samples = 8
seed = 1
[overrides.experiment]
periods = 1
[overrides.timing]
dt = 0.002
substeps = 2
[overrides.trajectory]
T = 1.0
v_max = 0.9
[overrides.learning]
N = 20
[montecarlo]
q0_offset = {{ dist = "normal", mean = 0.0, std = 1e-3 }}
meas_noise = [1e-5, 1e-6, 1e-6]
[montecarlo.torque_noise]
std = [0.1, 1.0, 1.0]
[montecarlo.periodic]
harmonics = 1
amplitude = {{ dist = "uniform", low = 0.0, high = 1.0 }}
"""


@pytest.mark.slow
@pytest.mark.parametrize("be", ["fused", "xla"])
def test_sweep_bits_do_not_depend_on_device_count_or_chunk(tmp_path, be):
    """`smrlc sweep --backend BE` over 1 and 4 CPU devices, chunks 8 and 4: the same samples,
    bit for bit (the in-loop noise is keyed by sample, step and joint, not by the layout)."""
    import subprocess
    import sys
    from pathlib import Path

    exp = Path(__file__).resolve().parents[1] / "data" / "experiments" / "rtz_circle.toml"
    cfg = tmp_path / "sweep.toml"
    cfg.write_text(SWEEP.format(exp=exp))
    runs = {}
    for devices, chunk in ((1, 8), (4, 8), (4, 4)):
        out = tmp_path / f"d{devices}_c{chunk}"
        cmd = [sys.executable, "-m", "smrlc_jax", "sweep", "--config", str(cfg), "--out", str(out),
               "--backend", be, "--cpu-devices", str(devices), "--chunk", str(chunk), "--no-plots",
               "--quiet"]  # fmt: skip
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr
        with np.load(out / "samples.npz") as z:
            runs[devices, chunk] = {k: z[k] for k in z.files}
    ref = runs[1, 8]
    for key, run in runs.items():
        for name, arr in ref.items():
            np.testing.assert_array_equal(run[name], arr, err_msg=f"{key} {name}")


def test_simulate_batch_on_either_backend(tiny):
    """The one entry point: a batch over a friction scale and per-run keys with torque noise,
    the same runs on 'xla' and 'fused' (float32 spread), and the choice returned."""
    import jax.numpy as jnp

    from smrlc_jax.disturbance import Disturbance

    p = tiny.plant_params
    params = p._replace(b=jnp.asarray(p.b) * jnp.asarray([[0.8], [1.2]]))
    dist = Disturbance(torque_noise_std=jnp.asarray([0.1, 1.0, 1.0]))
    keys = jax.random.split(jax.random.key(2), 2)
    args = (tiny.experiment, tiny.gains, params, tiny.nominal_params, dist, keys)
    x, cx = backend.simulate_batch(*args, backend="xla")
    f, cf = backend.simulate_batch(*args, backend="fused")
    assert (cx.backend, cf.backend) == ("xla", "fused")
    assert x.metrics.rms_error.shape == f.metrics.rms_error.shape == (2, 1, 3)
    np.testing.assert_allclose(f.metrics.rms_error, x.metrics.rms_error, rtol=2e-2)
    assert not np.allclose(x.metrics.rms_error[0], x.metrics.rms_error[1])  # the batch differs
