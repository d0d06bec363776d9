"""Checkpointing (``Experiment.remat``) changes how the gradient is computed, never what: the
forward results are bit-identical, the gradients equal those without checkpointing to float32
roundoff and central finite differences in float64. The cost itself is benchmarks/bench_grad.py."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smrlc_jax.plants.planar2 import PLANAR2
from smrlc_jax.sim import default_remat, simulate, simulate_jit
from tests.conftest import small_config

NESTED = "period+block+acceleration"


def _exp(remat, **sections):
    cfg = small_config(controller={"reaching": "boundary"}, **sections)
    return cfg, dataclasses.replace(cfg.experiment, remat=remat)


def _loss(cfg, exp):
    """Last-period RMS error (all joints) as a function of the gain scales (K, K_L, Q)."""

    def loss(x):
        g = cfg.gains._replace(K=cfg.gains.K * x[0], K_L=cfg.gains.K_L * x[1], Q=cfg.gains.Q * x[2])
        res = simulate(exp, g, cfg.plant_params, cfg.nominal_params)
        return jnp.sum(res.metrics.rms_error[-1])

    return loss


def test_remat_levels_and_validation():
    cfg = small_config()
    e = cfg.experiment
    assert dataclasses.replace(e, remat=False).remat_levels == frozenset()
    assert dataclasses.replace(e, remat=True).remat_levels == {"period", "learning"}
    assert default_remat(e.plant) == "period+learning"  # analytic plants (R-θ-Z here)
    assert default_remat(PLANAR2) == "period+learning"
    assert dataclasses.replace(e, remat="learning").remat_levels == {"learning"}
    assert dataclasses.replace(e, remat="block").remat_levels == {"block"}
    assert dataclasses.replace(e, remat=NESTED).remat_levels == {"period", "block", "acceleration"}
    with pytest.raises(ValueError, match="remat = 'blocks'"):
        dataclasses.replace(e, remat="blocks").validate()


@pytest.mark.parametrize("remat", [True, NESTED])
def test_forward_bit_identical_with_checkpointing(remat):
    cfg, exp = _exp(remat)
    args = (cfg.gains, cfg.plant_params, cfg.nominal_params)
    ref = simulate_jit(dataclasses.replace(exp, remat=False), *args)
    out = simulate_jit(exp, *args)
    for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(out), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@functools.cache
def _grad_f32(remat) -> np.ndarray:
    """∇ of ``_loss`` at x = (1.1, 0.9, 1.2), float32, with ``remat`` (compiled once per level)."""
    cfg, exp = _exp(remat)
    x = jnp.asarray([1.1, 0.9, 1.2], jnp.float32)
    return np.asarray(jax.jit(jax.grad(_loss(cfg, exp)))(x))


@pytest.mark.parametrize(
    "remat",
    # ~14 s of CPU with its reference: slow suite; the default suite checks tune's default
    # (True) against central differences below and the forward bit for bit above
    [pytest.param(r, marks=pytest.mark.slow) for r in (True, NESTED)]
    + [pytest.param(r, marks=pytest.mark.slow) for r in ("block", "learning")],  # 2 compilations
)
def test_gradient_equal_with_and_without_checkpointing_float32(remat):
    ref = _grad_f32(False)
    assert np.all(np.abs(ref) > 0)
    np.testing.assert_allclose(_grad_f32(remat), ref, rtol=2e-4, atol=1e-7, err_msg=str(remat))


@pytest.mark.parametrize("remat", [True, pytest.param(NESTED, marks=pytest.mark.slow)])
def test_gradient_with_checkpointing_matches_central_differences_float64(remat):
    with jax.enable_x64(True):
        cfg, exp = _exp(remat, experiment={"periods": 2})
        exp = dataclasses.replace(exp, dtype="float64")
        f = _loss(cfg, exp)
        x = jnp.asarray([1.1, 0.9, 1.2])
        g = np.asarray(jax.jit(jax.grad(f))(x))
        fj = jax.jit(f)
        h = 1e-5
        fd = np.array(
            [(fj(x.at[i].add(h)) - fj(x.at[i].add(-h))) / (2 * h) for i in range(x.shape[0])]
        )
    assert np.all(np.abs(g) > 0)
    np.testing.assert_allclose(g, fd, rtol=1e-5)
