"""The sampled loop's Floquet check (``smrlc_jax.sampled``): it flags gains that the
continuous-time bound accepts but that diverge when simulated at Δt = 1 ms, passes the paper's
gains, and its Jacobians agree with central differences."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smrlc_jax import config, sampled
from smrlc_jax.cli import main
from smrlc_jax.sim import simulate
from tests.conftest import small_config

FD_RTOL = 1e-3  # ρ from jacfwd against central differences, float64 (measured 1.1e-4)
# h = 1e-9: the boundary layer s/(|s| + δ) bends on the scale of δ, and a step h in q moves s by
# about h/Δt, so h must be well below δ·Δt (1e-6 gave 2.6 % at the layer, 1e-8 2.6e-4)


def _bound_json(capsys, *flags):
    assert main(["bound", "--json", *flags]) == 0
    return json.loads(capsys.readouterr().out)


def test_flags_gains_the_continuous_bound_accepts_but_the_sampled_loop_diverges(capsys):
    """K ten times the paper's: the sound bound is valid, the simulation at 1 ms diverges within
    a period, and the check says unstable; at the paper's K both are fine."""
    cfg = config.load(None, experiment={"periods": 1})
    high = _bound_json(capsys, "--K", "1000,3500,3800")
    assert high["valid"] and high["ultimate_bound"] is not None
    assert high["sampled_loop"]["stable"] is False and high["sampled_loop"]["dt"] == 0.001
    assert high["sampled_loop"]["log10_spectral_radius"] > 10
    paper = _bound_json(capsys)
    assert paper["sampled_loop"]["stable"] is True
    assert paper["sampled_loop"]["spectral_radius"] < 1e-3
    run = jax.jit(lambda g: simulate(cfg.experiment, g, cfg.plant_params, cfg.nominal_params))
    K = jnp.asarray(cfg.gains.K)
    assert bool(run(cfg.gains._replace(K=10 * K)).diverged)
    assert not bool(run(cfg.gains).diverged)
    # the human output says it plainly
    assert main(["bound", "--K", "1000,3500,3800"]) == 0
    out = capsys.readouterr().out
    assert "UNSTABLE" in out and "does not apply at this Δt" in out


def test_jacobians_agree_with_central_differences():
    cfg = small_config()
    with jax.enable_x64(True):
        exp = dataclasses.replace(cfg.experiment, dtype="float64", reaching="boundary")
        cast = lambda t: jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), t)
        args = (exp, cast(cfg.gains), cast(cfg.plant_params), cast(cfg.nominal_params))
        ref = sampled.reference_inputs(exp)
        J_ad = sampled.step_jacobians(*args, *ref)
        J_fd = sampled.step_jacobians(*args, *ref, fd_step=1e-9)
        np.testing.assert_allclose(J_ad, J_fd, rtol=1e-4, atol=1e-4)
        r_ad = sampled.spectral_radius_log10(*sampled.monodromy(J_ad))
        r_fd = sampled.spectral_radius_log10(*sampled.monodromy(J_fd))
    assert np.isfinite(r_ad)
    np.testing.assert_allclose(10.0**r_ad, 10.0**r_fd, rtol=FD_RTOL)


def test_sweep_and_tune_bound_reports_carry_the_sampled_check():
    from smrlc_jax import cli_tune, sweep

    cfg = sweep.load("data/sweeps/rtz_circle_grid.toml")
    rep = sweep.theorem_bound(cfg, cfg.base.gains)
    assert (
        rep["sampled_loop"]["stable"] is True
        and rep["sampled_loop"]["dt"] == cfg.base.experiment.dt
    )
    setup = cli_tune.read_setup("tuning/configs/rtz_circle_robust.toml")
    high = setup.cfg.gains._replace(K=10 * jnp.asarray(setup.cfg.gains.K))
    assert cli_tune._bound_report(setup, high)["sampled_loop"]["stable"] is False


@pytest.mark.slow
def test_tuning_penalty_is_zero_when_stable_and_its_gradient_matches_differences():
    """``[tune].sampled_stability``: the penalty is 0 at the paper's gains and positive past the
    edge of stability; its derivative (through the squared monodromy) equals central
    differences there. Λ × 25 sits just past the edge (penalty ≈ 1): the spectral radius of
    10 000 steps changes by orders of magnitude over a few per cent of a gain, so the
    differences need a relative step of 1e-5 (1e-3 gives the wrong sign)."""

    cfg = config.load(None, experiment={"periods": 1})
    exp = cfg.experiment
    pen = jax.jit(
        lambda L: sampled.sampled_penalty(
            exp, cfg.gains._replace(Lambda=L), cfg.plant_params, cfg.nominal_params, 0.1
        )
    )
    assert float(pen(jnp.asarray(cfg.gains.Lambda, jnp.float32))) == 0.0
    with jax.enable_x64(True):
        L = 25 * jnp.asarray(cfg.gains.Lambda, jnp.float64)
        assert 0.1 < float(pen(L)) < 100
        g = np.asarray(jax.grad(pen)(L))
        h = 1e-5
        fd = np.zeros(3)
        for j in range(3):
            d = jnp.zeros(3).at[j].set(h * L[j])
            fd[j] = (float(pen(L + d)) - float(pen(L - d))) / (2 * h * float(L[j]))
    assert abs(g[0]) > 0
    np.testing.assert_allclose(g, fd, rtol=1e-3, atol=1e-4 * np.max(np.abs(g)))


@pytest.mark.slow  # a simulation of the default experiment (~6 s of CPU)
def test_tuning_penalty_enters_the_loss_past_the_edge():
    """In a tuning loss the term is reported and moves the value, at 10× K (unstable)."""
    from smrlc_jax import tune

    cfg = config.load(None, experiment={"periods": 1})
    exp = cfg.experiment
    base = tune.Loss("bound")
    with_pen = dataclasses.replace(base, sampled_stability=2.0)
    batch = tune.make_batch(exp, cfg.plant_params, cfg.nominal_params, None, n_samples=1, seed=0)[1]
    high = cfg.gains._replace(K=10 * jnp.asarray(cfg.gains.K))
    v0, _, _ = tune.loss_of_gains(base, exp, high, batch, reaching=exp.reaching)
    v1, aux, _ = tune.loss_of_gains(with_pen, exp, high, batch, reaching=exp.reaching)
    assert float(aux["sampled_stability"]) > 0
    np.testing.assert_allclose(float(v1) - float(v0), float(aux["sampled_stability"]), rtol=1e-5)


def test_tuning_config_reads_the_penalty_and_refuses_a_margin_of_one():
    from smrlc_jax import cli_tune
    from smrlc_jax.validate import ConfigError

    raw = config.read_toml("tuning/configs/rtz_circle_robust.toml")
    here = Path("tuning/configs").resolve()
    raw["tune"]["sampled_stability"] = 0.5
    setup = cli_tune.setup_from_dict(raw, base_dir=here, name="t")
    assert setup.loss.sampled_stability == 0.5 and setup.loss.sampled_margin == 0.1
    raw["tune"]["sampled_margin"] = 1.0
    with pytest.raises(ConfigError, match="sampled_margin = 1.0 must be below 1"):
        cli_tune.setup_from_dict(raw, base_dir=here, name="t")
