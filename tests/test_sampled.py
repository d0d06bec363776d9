"""The sampled loop's Floquet check (``smrlc_jax.sampled``): it flags gains that the
continuous-time bound accepts but that diverge when simulated at Δt = 1 ms, passes the paper's
gains, and its Jacobians agree with central differences."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np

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
