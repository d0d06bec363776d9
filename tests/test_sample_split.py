"""The samples over several devices (``smrlc_jax.sample_split``, ``tune.Problem.devices``): the
split rule, the map's value and pullback against ``jax.vjp`` of the whole, and the tuning loss's
value and gradient split against one device. In this process the CPU is one device, so the
shares go to that device twice: the same code (threads, scatter, gather, the sum of the
pullbacks) on one device. The run on two real CPU devices, and ``smrlc tune --cpu-devices 2``,
happen in a subprocess (tests/split_worker.py), whose CPU is split before JAX starts."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smrlc_jax import sample_split, tune
from smrlc_jax.cli import main
from tests.test_tune import GROUPED_RTOL_F32, _small_problem

ROOT = Path(__file__).resolve().parents[1]
CPU = jax.devices("cpu")[0]


def test_plan_splits_evenly_with_a_minimum_share():
    m = sample_split.SAMPLES_PER_DEVICE_MIN
    assert m == 8
    sizes = lambda n, k: sample_split.plan(n, [CPU] * k).sizes
    assert sizes(7, 2) == (7,) and sizes(15, 2) == (15,)  # too few for two shares of 8
    assert sizes(16, 2) == (8, 8) and sizes(17, 2) == (8, 9)
    assert sizes(64, 3) == (21, 22, 21) and sizes(1000, 4) == (250,) * 4
    assert sizes(24, 16) == (8, 8, 8)  # three devices of sixteen
    sp = sample_split.plan(17, [CPU] * 2)
    assert sp.cuts == (0, 8, 17) and sp.n == 17 and len(sp) == 2
    assert sample_split.plan(5, [CPU], min_per_device=1).sizes == (5,)


@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(n_samples=0, devices=[CPU]), "at least one sample"),
        (dict(n_samples=4, devices=[]), "devices is empty"),
        (dict(n_samples=4, devices=[CPU], min_per_device=0), "min_per_device = 0"),
    ],
)
def test_plan_rejects_bad_input(kw, msg):
    with pytest.raises(ValueError, match=msg):
        sample_split.plan(**kw)


def _toy(x, share):
    """y_b = (sin(x₀ s_b) + x₁ s_b², cos(x₀) s_b) for share s (B,): per-sample outputs."""
    return {"a": jnp.sin(x["w"][0] * share) + x["w"][1] * share**2, "b": jnp.cos(x["w"][0]) * share}


def test_map_vjp_equals_vjp_of_the_whole():
    n = 19
    s = jnp.linspace(0.1, 2.0, n)
    x = {"w": jnp.array([0.7, -1.3])}
    sp = sample_split.plan(n, [CPU] * 3, min_per_device=4)
    assert sp.sizes == (6, 7, 6)
    shares = sp.scatter(s)
    vjp_fn = jax.jit(lambda x, sh: jax.vjp(lambda x: _toy(x, sh), x))
    pull_fn = jax.jit(lambda pb, c: pb(c)[0])
    y, pullback = sample_split.map_vjp(sp, vjp_fn, pull_fn, x, shares)
    y_ref, pb_ref = jax.vjp(lambda x: _toy(x, s), x)
    np.testing.assert_allclose(y["a"], y_ref["a"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(y["b"], y_ref["b"], rtol=1e-6)
    ct = {"a": jnp.cos(3 * s), "b": s - 1.0}  # any cotangent, not separable into one sum
    np.testing.assert_allclose(pullback(ct)["w"], pb_ref(ct)[0]["w"], rtol=1e-5)
    fwd = sample_split.map_forward(sp, jax.jit(_toy), x, shares)
    np.testing.assert_allclose(fwd["a"], y_ref["a"], rtol=1e-5, atol=1e-6)


def test_run_each_raises_the_first_error_after_all_finish():
    calls = []

    def fn(i):
        calls.append(i)
        if i == 1:
            raise ValueError("share 1 failed")
        return jnp.asarray(i)

    with pytest.raises(ValueError, match="share 1 failed"):
        sample_split.run_each(fn, [(0,), (1,), (2,)])
    assert sorted(calls) == [0, 1, 2]


def test_loss_reads_only_what_the_loss_uses():
    prob = _small_problem(tune.Loss("simulated"), n=2)
    gains = prob.param.to_gains(prob.theta0(), prob.gains)
    fields = lambda stats: (
        [f"metrics.{k}" for k in tune.Metrics._fields]
        + ["diverged"]
        + (["rms_torque", "rms_torque_step"] if stats else [])
    )

    def reads(spec):
        shape = jax.eval_shape(
            lambda g, b: tune.observe(prob.train_exp, g, b, spec.torque_stats), gains, prob.batch
        )
        return [
            f
            for f, r in zip(fields(spec.torque_stats), tune._loss_reads(spec, shape), strict=True)
            if r
        ]

    assert reads(tune.SimLoss()) == ["metrics.rms_error"]
    assert reads(tune.SimLoss(error="ee_max")) == ["metrics.ee_max_error"]
    spec = tune.SimLoss(error="max", torque_rms=0.1, saturation=1.0, torque_limit=(5.0,) * 3)
    assert reads(spec.validate(3, 2)) == [
        "metrics.max_abs_error", "metrics.max_abs_torque", "rms_torque",
    ]  # fmt: skip


@pytest.mark.parametrize(
    "sim",
    [
        # the plain mean: also split over two real devices (slow suite) and in evaluate's check
        pytest.param(tune.SimLoss(), marks=pytest.mark.slow, id="mean-rms"),
        # the gradient of 16 samples twice (~40 s of CPU); the split's pullback is checked on a
        # toy map (test_map_vjp_equals_vjp_of_the_whole) and its forward on the tuning loss
        # (test_evaluate_split_equals_one_device) in the default suite
        pytest.param(
            tune.SimLoss(error="ee_max", reduce="cvar", alpha=0.25, torque_rms=0.05),
            marks=pytest.mark.slow,
            id="cvar-ee-torque",
        ),
    ],
)
def test_split_value_and_grad_equal_one_device(sim):
    """16 samples as two shares of 8 (on the one CPU twice) against one device: the loss and
    every gradient entry; CVaR is not a sum over samples, so this checks the two-pass form."""
    prob = _small_problem(tune.Loss("simulated", simulated=sim), n=16)
    split = dataclasses.replace(prob, devices=(CPU, CPU))
    assert split.sample_split()[0].sizes == (8, 8)
    theta = prob.theta0()
    (v1, a1), g1 = tune.value_and_grad(prob, has_aux=True)(theta)
    (v2, a2), g2 = tune.value_and_grad(split, has_aux=True)(theta)
    assert a1.keys() == a2.keys()
    np.testing.assert_allclose(float(v2), float(v1), rtol=GROUPED_RTOL_F32)
    for k in g1:
        assert np.all(np.asarray(g1[k]) != 0), k
        np.testing.assert_allclose(np.asarray(g2[k]), np.asarray(g1[k]), rtol=1e-4, atol=1e-9)
    f1, f2 = tune.objective_value(prob, theta)[0], tune.objective_value(split, theta)[0]
    np.testing.assert_allclose(float(f2), float(f1), rtol=GROUPED_RTOL_F32)
    np.testing.assert_allclose(float(f1), float(v1), rtol=GROUPED_RTOL_F32)


def test_evaluate_split_equals_one_device():
    prob = _small_problem(tune.Loss("simulated"), n=16)
    split = dataclasses.replace(prob, devices=[CPU, CPU])
    gains = prob.param.to_gains(prob.theta0(), prob.gains)
    e1, e2 = tune.evaluate(prob, gains), tune.evaluate(split, gains)
    np.testing.assert_allclose(e2.loss, e1.loss, rtol=GROUPED_RTOL_F32)
    np.testing.assert_allclose(e2.metrics.rms_error, e1.metrics.rms_error, rtol=GROUPED_RTOL_F32)
    assert e2.metrics.rms_error.shape == e1.metrics.rms_error.shape == (16, 2, 3)
    np.testing.assert_array_equal(e2.diverged, e1.diverged)


def test_problem_rejects_no_devices():
    with pytest.raises(ValueError, match="devices = \\(\\)"):
        dataclasses.replace(_small_problem(tune.Loss("simulated"), n=2), devices=())


def test_tune_help_names_the_minimum_share():
    import argparse

    from smrlc_jax import cli_tune

    p = argparse.ArgumentParser()
    cli_tune.add_arguments(p)
    help_text = " ".join(p.format_help().split())
    assert f"get {sample_split.SAMPLES_PER_DEVICE_MIN} samples each" in help_text


def test_tune_cpu_devices_must_be_positive(capsys):
    assert main(["tune", "--config", "no-such.toml", "--cpu-devices", "0"]) == 2
    assert "--cpu-devices = 0 must be ≥ 1" in capsys.readouterr().err


@pytest.fixture(scope="module")
def two_devices(tmp_path_factory) -> dict:
    tmp = tmp_path_factory.mktemp("split")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "tests" / "split_worker.py"), str(tmp)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # a subprocess compiles the split gradient anew: two minutes
def test_gradient_over_two_cpu_devices_equals_one(two_devices):
    r = two_devices
    assert r["devices"] == ["cpu:0", "cpu:1"] and r["sizes"] == [8, 9]
    assert r["grad_nonzero"]
    assert r["value_rel"] <= GROUPED_RTOL_F32
    assert r["grad_max_rel"] <= 1e-4


@pytest.mark.slow  # a subprocess compiles the split gradient anew: two minutes
def test_tune_command_splits_the_training_samples(two_devices):
    r = two_devices
    assert r["cli_rc"] == 0
    assert r["cli_sample_devices"] == ["cpu:0", "cpu:1"]
    assert 0 < r["cli_loss_after"] < float("inf")
