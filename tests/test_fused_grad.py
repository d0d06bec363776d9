"""Reverse mode through the fused kernel (``smrlc_jax.fused_adjoint``) against ``jax.grad``
through the XLA backend, and against central finite differences of the fused forward.

float64 in interpret mode on the CPU (the adjoint kernel's body evaluated by XLA). The losses
are the tuner's own (``tune.simulated_loss``): the last-period RMS error averaged over the batch,
its CVaR, and the RMS error with the torque penalties (RMS torque, chattering, saturation), for
the R-θ-Z robot and the two-link arm, with and without disturbances. The derivative is taken
with respect to every gain (Λ, Γ, K, Q, K_L, δ) and every plant parameter (batched b, F_c and
the shared rest). The reaching law is the boundary layer (what tuning differentiates; sgn has a
zero derivative), and the sensor is not quantised (a rounding count flips with the last bit).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smrlc_jax import config, tune
from smrlc_jax.disturbance import Disturbance
from smrlc_jax.fused_adjoint import memory_per_rollout, unsupported_gradient
from tests.conftest import small_config

GRAD_RTOL_F64 = 1e-9  # fused vs XLA reverse mode, float64, relative to the largest entry
FD_RTOL_F64 = 1e-5  # gradient · v against the central difference, h = FD_STEP
FD_STEP = 1e-6
BATCH = 3  # with block size 2: two programs, one padded rollout

LOSSES = {
    "rms": tune.SimLoss(error="rms", last_periods=1),
    "cvar": tune.SimLoss(error="rms", reduce="cvar", alpha=0.5),
    "torque": tune.SimLoss(
        error="rms",
        torque_rms=0.3,
        chattering=0.2,
        saturation=1.0,
        torque_limit=0.5,  # per joint (validate broadcasts it)
    ),
}


def _experiment(plant: str):
    """A 0.4 s period at 500 Hz (200 steps, 5 blocks of 8 learning steps), 2 periods."""
    over = dict(
        experiment={"periods": 2},
        timing={"dt": 0.002, "substeps": 2},
        trajectory={"T": 0.4, "v_max": 2.0},
        learning={"N": 10, "kernel_slope": 20.0, "kernel_span": 0.1},
        controller={"reaching": "boundary"},
    )
    path = None if plant == "rtz" else "data/experiments/planar2_circle.toml"
    cfg = config.load(path, **over)
    return cfg, dataclasses.replace(cfg.experiment, dtype="float64")


def _batch(cfg, exp, disturbed: bool):
    n = exp.plant.n_dof
    s = jnp.linspace(0.6, 1.4, BATCH)[:, None]
    lift = lambda t: jax.tree_util.tree_map(
        lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.float64), (BATCH,) + np.shape(x)), t
    )
    p = lift(cfg.plant_params)  # every leaf batched (XLA's observe maps axis 0 of each)
    params = p._replace(b=p.b * s, Fc=p.Fc * s)
    r = np.linspace(0.5, 1.5, BATCH)[:, None]
    dist = Disturbance()
    if disturbed:
        dist = Disturbance(
            q0_offset=jnp.asarray(1e-3 * r * np.ones(n)),
            periodic_cos=jnp.asarray(r[:, :, None] * np.full((2, n), 0.3)),
            periodic_sin=jnp.asarray(r[:, :, None] * np.full((2, n), -0.2)),
            torque_noise_std=jnp.asarray(np.full((BATCH, n), 0.05)),
            step_times=jnp.asarray(r * np.array([0.3, 0.6])),
            step_torques=jnp.asarray(r[:, :, None] * np.full((2, n), 0.2)),
            meas_noise_std=jnp.asarray(np.full((BATCH, n), 1e-5)),
        )
    dist = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (BATCH,) + x.shape[1:]), dist)
    keys = jax.random.split(jax.random.key(3), BATCH)
    return tune.SampleBatch(params, lift(cfg.nominal_params), dist, keys)


def _observer(exp, batch, backend: str):
    """(gains, plant params) ↦ (metrics and torque statistics), diverged."""

    def f(gains, params):
        b = batch._replace(plant_params=params)
        if backend == "fused":
            o = tune.observe_fused(exp, gains, b, torque_stats=True)
        else:
            o = tune.observe(exp, gains, b, torque_stats=True)
        return (o.metrics, o.rms_torque, o.rms_torque_step), o.diverged

    return f


@jax.jit
def _pull(pullback, ct):
    return pullback(ct)


def _loss(spec, n_dof: int = 3):
    spec = spec.validate(n_dof, 2)

    def loss(vals, diverged):
        metrics, u_rms, du_rms = vals
        return tune.simulated_loss(spec, tune.Observation(metrics, diverged, u_rms, du_rms))[0]

    return loss


def _grads(exp, gains, batch, backend, specs):
    """{loss name: (value, (∂/∂gains, ∂/∂plant params))} from one forward and one pullback per
    loss."""
    with jax.enable_x64(True):
        vals, pullback, diverged = jax.vjp(
            _observer(exp, batch, backend), gains, batch.plant_params, has_aux=True
        )
        assert not np.any(np.asarray(diverged))
        out = {}
        for name in specs:
            loss = _loss(LOSSES[name], exp.plant.n_dof)
            value, ct = jax.value_and_grad(loss)(vals, diverged)
            out[name] = (float(value), jax.tree_util.tree_map(np.asarray, _pull(pullback, ct)))
        return out


def _assert_same_gradient(got, want, rtol):
    flat_g, _ = jax.tree_util.tree_flatten(got)
    flat_w, _ = jax.tree_util.tree_flatten(want)
    scale = max(float(np.max(np.abs(w))) for w in flat_w)
    assert scale > 0
    for g, w in zip(flat_g, flat_w, strict=True):
        np.testing.assert_allclose(g, w, rtol=rtol, atol=rtol * scale)


def _check(plant, disturbed, specs):
    with jax.enable_x64(True):
        _check_x64(plant, disturbed, specs)


def _check_x64(plant, disturbed, specs):
    cfg, exp = _experiment(plant)
    batch = _batch(cfg, exp, disturbed)
    gains = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), cfg.gains)
    fused = _grads(exp, gains, batch, "fused", specs)
    xla = _grads(exp, gains, batch, "xla", specs)
    for name in specs:
        np.testing.assert_allclose(fused[name][0], xla[name][0], rtol=1e-10)
        # every gain entry moves the loss: the comparison is not of zeros
        for k, v in fused[name][1][0]._asdict().items():
            assert np.all(np.abs(v) > 0), (name, k)
        _assert_same_gradient(fused[name][1], xla[name][1], GRAD_RTOL_F64)


@pytest.mark.slow
@pytest.mark.parametrize("plant", ["rtz", "planar2"])
@pytest.mark.parametrize("disturbed", [False, True])
def test_fused_gradient_equals_xla_every_loss(plant, disturbed):
    _check(plant, disturbed, ["rms", "cvar", "torque"])


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["smc", "pd"])
def test_fused_gradient_equals_xla_without_learning(controller):
    """The controllers without learning (the adjoint re-blocks their period into short blocks)."""
    with jax.enable_x64(True):
        cfg, exp = _experiment("rtz")
        exp = dataclasses.replace(exp, controller=controller)
        batch = _batch(cfg, exp, True)
        gains = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), cfg.gains)
        fused = _grads(exp, gains, batch, "fused", ["torque"])
        xla = _grads(exp, gains, batch, "xla", ["torque"])
    np.testing.assert_allclose(fused["torque"][0], xla["torque"][0], rtol=1e-10)
    _assert_same_gradient(fused["torque"][1], xla["torque"][1], GRAD_RTOL_F64)


@pytest.mark.slow
def test_fused_gradient_equals_central_differences():
    """∇L · v of the kernel's reverse mode against (L(g + hv) − L(g − hv)) / 2h of the kernel's
    forward, in three directions of the gains (relative steps)."""
    cfg, exp = _experiment("planar2")
    loss = _loss(LOSSES["cvar"], exp.plant.n_dof)
    with jax.enable_x64(True):
        batch = _batch(cfg, exp, True)
        gains = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), cfg.gains)
        obs = _observer(exp, batch, "fused")

        @jax.jit
        def L(g):
            vals, div = obs(g, batch.plant_params)
            return loss(vals, div)

        grad = jax.jit(jax.grad(L))(gains)
        rng = np.random.default_rng(0)
        for _ in range(3):
            v = jax.tree_util.tree_map(lambda x: jnp.asarray(rng.normal(size=x.shape) * x), gains)
            plus = jax.tree_util.tree_map(lambda x, d: x + FD_STEP * d, gains, v)
            minus = jax.tree_util.tree_map(lambda x, d: x - FD_STEP * d, gains, v)
            fd = (float(L(plus)) - float(L(minus))) / (2 * FD_STEP)
            ad = sum(float(jnp.sum(a * b)) for a, b in zip(grad, v, strict=True))
            np.testing.assert_allclose(ad, fd, rtol=FD_RTOL_F64)


def test_dense_learning_layouts_are_refused_with_the_reason():
    cfg = small_config(learning={"law": "direct", "shape": "fourier", "n_harmonics": 3})
    problems = unsupported_gradient(cfg.experiment)
    assert problems and "dense layout" in problems[0]
    _, exp = _experiment("rtz")
    assert unsupported_gradient(exp) == []
    # the checkpoints grow with the periods, the replay buffers do not
    one, two = memory_per_rollout(exp), memory_per_rollout(dataclasses.replace(exp, periods=4))
    assert two - one == 2 * (7 * 3 + 3 * 10)  # 2 more periods × (carry + the store)


@pytest.mark.slow  # the adjoint kernel in interpret mode, 3 steps twice (~48 s of CPU)
def test_tune_with_the_fused_gradient_gives_the_xla_history():
    """``tune.tune`` with gradient 'fused' (the kernel's reverse mode) against 'reverse' (XLA):
    the same losses, gradient norms and accepted steps, float64, with the surrogate, a CVaR and
    the torque penalties."""
    from smrlc_jax.disturbance import spec_from_dict

    with jax.enable_x64(True):
        cfg, exp = _experiment("rtz")
        spec = spec_from_dict(
            {"plant": {"b": {"dist": "lognormal", "median": 1.0, "sigma": 0.2}}},
            plant=exp.plant,
            horizon=exp.periods * exp.T,
        )
        exp = dataclasses.replace(exp, reaching="sign")
        bexp, batch = tune.make_batch(
            exp, cfg.plant_params, cfg.nominal_params, spec, n_samples=3, seed=0
        )
        param = tune.make_parametrization(cfg.gains, ["Lambda", "K", "Q", "K_L"])
        sim = dataclasses.replace(LOSSES["torque"], reduce="cvar", alpha=0.5)
        loss = tune.Loss("simulated", simulated=sim)
        runs = {}
        for gradient in ("fused", "reverse"):
            problem = tune.Problem(
                exp, cfg.gains, param, loss, tune.Surrogate(), batch, bexp, gradient=gradient
            )
            assert problem.gradient_mode == gradient and problem.uses_surrogate
            runs[gradient] = tune.tune(problem, tune.OptimizerSpec(), steps=3, select_every=None)
    f, x = runs["fused"].history, runs["reverse"].history
    assert len(f) == len(x) == 3
    for a, b in zip(f, x, strict=True):
        assert a["accepted"] == b["accepted"]
        np.testing.assert_allclose(a["loss"], b["loss"], rtol=1e-9)
        np.testing.assert_allclose(a["grad_norm"], b["grad_norm"], rtol=1e-8)


def test_tune_refuses_a_fused_gradient_that_cannot_fit(tmp_path, monkeypatch, capsys):
    """Before any simulation: exit 2, the estimate, and the training batch that fits."""
    from smrlc_jax import limits
    from smrlc_jax.cli import main
    from tests.test_tune import _tiny_tuning

    cfg, _ = _tiny_tuning(tmp_path, steps=1)
    _, per = limits.fused_gradient(small_config().experiment, 2, False)
    monkeypatch.setattr(limits, "device_bytes", lambda: limits.BASE_BYTES)
    args = ["tune", "--config", str(cfg), "--out", str(tmp_path / "o"), "--backend", "fused"]
    assert main([*args, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "fused kernel of 2 samples" in err and "[tune.batch].train = 0" in err, err
    assert not (tmp_path / "o" / "summary.json").exists()
    # with room for one sample more than the batch, it is the suggestion
    room = int((limits.BASE_BYTES + 3 * per) / limits.MEMORY_FRACTION) + 1
    monkeypatch.setattr(limits, "device_bytes", lambda: room)
    with pytest.raises(limits.TooLarge, match=r"train = 3 "):
        limits.check_fused_gradient(small_config().experiment, 200, False)


@pytest.mark.slow
def test_adjoint_kernel_lowers_to_triton():
    """The adjoint kernel (the step's vjp in the kernel body) lowers to Triton IR: every
    primitive of the transposed step has a Triton rule (lowering for CUDA without a GPU)."""
    from smrlc_jax.fused import FusedOptions, _simulate_fused
    from tests.test_fused import _cross_lowering_available

    if not _cross_lowering_available():
        pytest.skip("needs a GPU or jaxlib ≤ 0.10.2 (later jaxlibs compile while lowering)")
    cfg, exp = _experiment("rtz")
    exp = dataclasses.replace(exp, dtype="float32")
    batch = jax.tree_util.tree_map(
        lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x,
        _batch(cfg, exp, True),
    )
    opt = FusedOptions(block_size=128, interpret=False)
    loss = _loss(LOSSES["torque"])

    def L(g):
        res, u, du = _simulate_fused(
            exp, opt, g, batch.plant_params, batch.nominal_params, batch.disturbance,
            batch.keys, None, True,
        )  # fmt: skip
        return loss((res.metrics, u, du), res.diverged)

    text = jax.jit(jax.grad(L)).trace(cfg.gains).lower(lowering_platforms=("cuda",)).as_text()
    assert "smrlc_fused_adjoint" in text and "triton" in text
