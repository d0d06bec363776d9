"""The closed loop: against the independent NumPy reference, jit/no-jit, vmap/loop,
float32/float64, banded/dense, nodal/Messner, learning on the default experiment, divergence,
gradients and recompilation."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import numpy_reference as npref
from smrlc_jax import config
from smrlc_jax.sim import simulate, simulate_jit
from smrlc_jax.trajectory import reference
from tests.conftest import small_config

REF_RTOL_F64 = 1e-9  # JAX float64 against the NumPy float64 reference (same algorithm)
F32_RTOL = 3e-3  # float32 against float64 per-period max errors (θ ≈ 1.3 rad: ulp 1.2e-7 rad)
NODAL_MESSNER_RTOL = 0.05  # nodal interpolation of Î against Î on the full grid


def _run(cfg, exp=None, **kw):
    exp = exp or cfg.experiment
    return simulate_jit(
        exp,
        cfg.gains,
        cfg.plant_params,
        cfg.nominal_params,
        cfg.disturbance,
        jax.random.key(0),
        **kw,
    )


@pytest.fixture(scope="module")
def small():
    return small_config()


def _np_dict(params):
    return {k: np.asarray(v, np.float64) for k, v in params._asdict().items()}


@pytest.mark.parametrize(
    "controller,law,extra",
    [
        ("smrlc", "nodal", {}),
        ("smrlc", "messner", {}),
        ("smrlc", "direct", {}),
        ("smc", "nodal", {"smc_scaling": "literal"}),
        ("smc", "nodal", {"smc_scaling": "normalized"}),
        ("pd", "nodal", {}),
        ("smrlc", "nodal", {"reaching": "boundary"}),
    ],
)
def test_matches_numpy_reference_float64(controller, law, extra):
    cfg = small_config(
        experiment={"controller": controller}, learning={"law": law}, controller=extra
    )
    with jax.enable_x64(True):
        exp = dataclasses.replace(cfg.experiment, dtype="float64")
        res = _run(cfg, exp)
        ref = reference(exp.path, exp.plant, exp.dt)
        tables = npref.learning_tables(
            law, exp.T, exp.dt, exp.a, exp.learning.N, exp.learning.kernel_slope
        )
        out = npref.simulate_loop(
            ref.q,
            ref.qd,
            ref.qdd,
            _np_dict(cfg.plant_params),
            _np_dict(cfg.nominal_params),
            {k: np.asarray(v) for k, v in cfg.gains._asdict().items()},
            controller=controller,
            law_tables=tables,
            periods=exp.periods,
            dt=exp.dt,
            a=exp.a,
            substeps=exp.substeps,
            delay=exp.delay,
            reaching=exp.reaching,
            smc_scaling="normalised" if exp.smc_scaling == "normalized" else "literal",
        )
    for name in ("max_abs_error", "rms_error", "rms_s", "max_abs_torque"):
        np.testing.assert_allclose(
            getattr(res.metrics, name), out[name], rtol=REF_RTOL_F64, err_msg=name
        )
    np.testing.assert_allclose(
        np.asarray(res.metrics.ee_max_error) * 1e3, out["ee_max_error_mm"], rtol=REF_RTOL_F64
    )


def test_jit_equals_no_jit():
    """One 0.25 s period at 200 Hz (50 steps, 10 shape functions of span 0.1 s, so learning
    acts), compiled and run op by op (op by op costs ~0.1 s per step: kept short)."""
    tiny = small_config(
        experiment={"periods": 1},
        timing={"dt": 0.005},
        trajectory={"T": 0.25, "v_max": 3.2},
        learning={"N": 10, "kernel_span": 0.1, "kernel_slope": 20.0},
    )
    r1 = _run(tiny)
    with jax.disable_jit():
        r2 = simulate(tiny.experiment, tiny.gains, tiny.plant_params, tiny.nominal_params)
    # float32: XLA fuses the compiled loop differently (FMA); allow 4 ulps of θ ≈ 1.3 rad
    np.testing.assert_allclose(
        r1.metrics.max_abs_error, r2.metrics.max_abs_error, rtol=1e-5, atol=5e-7
    )


def test_vmap_equals_loop(small):
    scales = jnp.array([0.5, 1.0, 2.0])
    batch = jax.vmap(lambda s: small.plant_params._replace(b=small.plant_params.b * s))(scales)
    f = jax.jit(
        jax.vmap(lambda p: simulate(small.experiment, small.gains, p, small.nominal_params))
    )
    rb = f(batch)
    for i, s in enumerate(scales):
        ri = _run(
            small.__class__(
                **{
                    **small.__dict__,
                    "plant_params": small.plant_params._replace(b=small.plant_params.b * s),
                }
            )
        )
        np.testing.assert_allclose(rb.metrics.max_abs_error[i], ri.metrics.max_abs_error, rtol=1e-5)


def test_float32_matches_float64(small):
    r32 = _run(small)
    with jax.enable_x64(True):
        r64 = _run(small, dataclasses.replace(small.experiment, dtype="float64"))
    np.testing.assert_allclose(r32.metrics.max_abs_error, r64.metrics.max_abs_error, rtol=F32_RTOL)
    np.testing.assert_allclose(r32.metrics.ee_max_error, r64.metrics.ee_max_error, rtol=F32_RTOL)


def test_banded_equals_dense(small):
    assert small.experiment.learning_layout().banded
    rb = _run(small)
    rd = _run(small, dataclasses.replace(small.experiment, banded=False))
    np.testing.assert_allclose(rb.metrics.max_abs_error, rd.metrics.max_abs_error, rtol=1e-4)
    np.testing.assert_allclose(rb.coeffs, rd.coeffs, rtol=1e-4, atol=1e-6)


def test_nodal_close_to_messner(small):
    rn = _run(small)
    rm = _run(
        small,
        dataclasses.replace(
            small.experiment, learning=dataclasses.replace(small.experiment.learning, law="messner")
        ),
    )
    np.testing.assert_allclose(
        rn.metrics.ee_max_error, rm.metrics.ee_max_error, rtol=NODAL_MESSNER_RTOL
    )


def test_default_experiment_learns():
    """Paper's experiment: SMRLC's end-effector max error in period 8 ≤ a third of period 1's."""
    cfg = config.load()
    res = _run(cfg)
    ee = np.asarray(res.metrics.ee_max_error)
    assert not bool(res.diverged)
    assert ee[7] <= ee[0] / 3, ee


def test_divergence_is_flagged(small):
    bad = small.gains._replace(K_L=small.gains.K_L * 1e6)
    res = simulate_jit(small.experiment, bad, small.plant_params, small.nominal_params)
    assert bool(res.diverged)
    assert not bool(_run(small).diverged)


def test_no_recompilation_when_values_change(small):
    _run(small)
    before = simulate_jit._cache_size()
    for k in (0.5, 2.0):
        simulate_jit(
            small.experiment,
            small.gains._replace(K=small.gains.K * k),
            small.plant_params._replace(M4=small.plant_params.M4 * k),
            small.nominal_params,
            small.disturbance,
            jax.random.key(1),
        )
    assert simulate_jit._cache_size() == before


def test_gradient_matches_finite_differences():
    """d(last-period rms e)/dK with the boundary layer, float64, against central differences."""
    cfg = small_config(experiment={"periods": 2}, controller={"reaching": "boundary"})
    with jax.enable_x64(True):
        exp = dataclasses.replace(cfg.experiment, dtype="float64")

        def loss(kscale):
            g = cfg.gains._replace(K=cfg.gains.K * kscale, K_L=cfg.gains.K_L * kscale)
            return jnp.sum(
                simulate(exp, g, cfg.plant_params, cfg.nominal_params).metrics.rms_error[-1]
            )

        x = jnp.asarray(1.0)
        g = jax.jit(jax.grad(loss))(x)
        h = 1e-4
        f = jax.jit(loss)
        fd = (f(x + h) - f(x - h)) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-4)


def test_rolled_equals_unrolled(small):
    rr = _run(small, dataclasses.replace(small.experiment, loop="rolled"))
    ru = _run(small, dataclasses.replace(small.experiment, loop="unrolled"))
    np.testing.assert_allclose(rr.metrics.max_abs_error, ru.metrics.max_abs_error, rtol=1e-5)


def test_trace_consistent_with_metrics(small):
    """Full-rate traces reproduce the per-period metrics (same float32 numbers)."""
    res = _run(small, dataclasses.replace(small.experiment, trace=True))
    P, S, n = res.trace.e.shape
    assert (P, S, n) == (small.experiment.periods, small.experiment.steps_per_period, 3)
    np.testing.assert_allclose(
        np.abs(res.trace.e).max(axis=1), res.metrics.max_abs_error, rtol=1e-6
    )
    np.testing.assert_allclose(
        np.abs(res.trace.u).max(axis=1), res.metrics.max_abs_torque, rtol=1e-6
    )
    np.testing.assert_allclose(np.sqrt((res.trace.s**2).mean(axis=1)), res.metrics.rms_s, rtol=1e-4)


def test_robust_modifications_off_by_default_and_active_when_set(small):
    """Leakage, dead zone, projection, low-pass and torque limit: zero values give the paper's
    method exactly; set, each changes the run in the direction it should."""
    base = _run(small)
    law = small.experiment.learning

    def with_law(**kw):
        return _run(
            small, dataclasses.replace(small.experiment, learning=dataclasses.replace(law, **kw))
        )

    zero = with_law(leakage=0.0, dead_zone=0.0, projection=0.0, lowpass_hz=0.0)
    np.testing.assert_array_equal(zero.metrics.max_abs_error, base.metrics.max_abs_error)
    leak = with_law(leakage=5.0)
    assert float(jnp.abs(leak.coeffs).max()) < float(jnp.abs(base.coeffs).max())
    proj = with_law(projection=1.0)
    assert float(jnp.abs(proj.coeffs).max()) <= 1.0 + 1e-6
    dz = with_law(dead_zone=1e3)  # a dead zone wider than any s: nothing is learned
    assert float(jnp.abs(dz.coeffs).max()) == 0.0
    lp = with_law(lowpass_hz=0.5)
    assert not np.allclose(lp.metrics.max_abs_error, base.metrics.max_abs_error)
    limit = (1.0, 5.0, 20.0)
    sat = _run(small, dataclasses.replace(small.experiment, torque_limit=limit))
    assert np.all(np.asarray(sat.metrics.max_abs_torque) <= np.asarray(limit) * (1 + 1e-6))
